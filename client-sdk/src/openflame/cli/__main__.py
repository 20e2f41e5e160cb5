from openflame.cli.main import main

main()
