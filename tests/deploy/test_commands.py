"""Commands and files the deployment uses: every `openflame ...` line parses, every COPY source exists."""

from __future__ import annotations

import subprocess
import sys
from pathlib import PurePosixPath

import pytest
from typer.testing import CliRunner

from tests.deploy.deployfiles import (
    DEPLOY,
    ROOT,
    Dockerfile,
    as_list,
    build_args,
    build_context,
    check_openflame_command,
    copy_sources,
    dockerfiles,
    dockerignore_allows,
    interpolate,
    load_compose,
    parse_dockerfile,
    readme_openflame_commands,
    shell_openflame_commands,
)


def deployment_commands() -> dict[str, list[str]]:
    """Every openflame command line of compose.yaml, the Dockerfiles, the entrypoint and the deployment docs
    (deploy/README.md, docs/registry.md)."""
    out: dict[str, list[str]] = {}
    for name, svc in load_compose()["services"].items():
        argv = [interpolate(a) for a in as_list(svc.get("command"))]
        if argv[:1] == ["openflame"]:
            out[f"compose.yaml: {name}"] = argv
    for df_path in dockerfiles():
        df = parse_dockerfile(df_path)
        cmd = df.exec_form("CMD")
        if cmd and cmd[0] == "openflame":
            out[f"{df_path.relative_to(ROOT)}: CMD"] = cmd
    for sh in sorted(DEPLOY.glob("*/*.sh")):
        for i, argv in enumerate(shell_openflame_commands(sh.read_text(encoding="utf-8"))):
            out[f"{sh.relative_to(ROOT)}: #{i}"] = argv
    for doc in (DEPLOY / "README.md", ROOT / "docs" / "registry.md"):
        for i, argv in enumerate(readme_openflame_commands(doc.read_text(encoding="utf-8"))):
            out[f"{doc.relative_to(ROOT)}: #{i}"] = argv
    return out


def test_the_deployment_uses_the_expected_commands():
    cmds = [" ".join(a[:3]) for a in deployment_commands().values()]
    for expected in ("openflame registry serve", "openflame dns serve", "openflame node serve", "openflame dns init"):
        assert expected in cmds, expected
    assert "openflame registry init" in cmds and "openflame dns keygen" in cmds  # documented first-time steps


@pytest.mark.parametrize("where", sorted(deployment_commands()))
def test_openflame_command_parses(where):
    argv = deployment_commands()[where]
    assert check_openflame_command(argv) == [], where


@pytest.mark.parametrize(
    ("argv", "problem"),
    [
        (["openflame", "registry", "serv"], "no sub-command 'serv'"),
        (["openflame", "dns", "serve", "--zones", "/z", "--prot", "53"], "--prot"),
        (["openflame", "dns", "serve", "--zones", "/z", "--port", "fifty-three"], "fifty-three"),
        (["openflame", "dns", "serve", "--port", "53"], "--zones"),
        (["openflame", "node", "serve", "--map-dir", "/maps/x"], "--map-dir"),
        (["openflame", "registry"], "no sub-command given"),
    ],
)
def test_a_broken_command_is_detected(argv, problem):
    problems = check_openflame_command(argv)
    assert len(problems) == 1 and problem in problems[0], problems


def test_compose_commands_print_help_through_the_cli():
    """The same command lines, run with --help through typer's CliRunner."""
    import typer

    from openflame.cli.main import app

    runner = CliRunner()
    for where, argv in deployment_commands().items():
        if not where.startswith("compose.yaml"):
            continue
        r = runner.invoke(app, [*argv[1:], "--help"])
        assert r.exit_code == 0, f"{where}: {r.output}"
        assert "Usage" in r.output
    assert isinstance(app, typer.Typer)


def test_help_through_python_dash_m():
    """One subprocess per command group, as an operator would run it in the image."""
    for group in ("registry serve", "dns serve", "node serve"):
        r = subprocess.run(
            [sys.executable, "-m", "openflame.cli", *group.split(), "--help"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert r.returncode == 0, r.stderr
        assert "--help" in r.stdout


@pytest.mark.parametrize("dockerfile", [p.parent.name for p in dockerfiles()])
def test_copy_sources_exist_and_reach_the_build(dockerfile):
    path = DEPLOY / dockerfile / "Dockerfile"
    df = parse_dockerfile(path)
    context = build_context(path)
    sources = copy_sources(df)
    assert sources
    for src in sources:
        found = list(context.glob(src)) if "*" in src else [context / src]
        assert found and all(f.exists() for f in found), f"{dockerfile}: COPY {src}: no such path in {context}"
    if context != ROOT:
        assert context == path.parent and sorted(p.name for p in context.iterdir()) == ["Dockerfile", "entrypoint.sh"]
        return
    # BuildKit reads the per-Dockerfile ignore file, the classic builder the root one: both let
    # every COPY source through and keep everything else out.
    for ignore in (DEPLOY / dockerfile / "Dockerfile.dockerignore", ROOT / ".dockerignore"):
        assert ignore.is_file(), ignore
        for src in sources:
            assert dockerignore_allows(ignore, src), f"{dockerfile}: COPY {src} is excluded by {ignore}"
        for junk in ("client-sdk/src/openflame/__pycache__", ".venv", "tests", ".git", "out", "bench", "node_modules",
                     "client-sdk/ts/node_modules", "client-sdk/ts/dist", "client-sdk/ts/test"):  # fmt: skip
            assert not dockerignore_allows(ignore, junk), f"{dockerfile}: {junk} would enter the build context"


def test_the_root_dockerignore_lets_in_only_what_some_dockerfile_copies():
    copied = {
        s.rstrip("/") for p in dockerfiles() if build_context(p) == ROOT for s in copy_sources(parse_dockerfile(p))
    }
    whole = {c for c in copied if "/" not in c}  # copied as a whole: client-sdk, constraints.txt, ...
    for entry in sorted(p.name for p in ROOT.iterdir()):
        if entry == "deploy":  # only single files of it (below)
            continue
        allowed = dockerignore_allows(ROOT / ".dockerignore", entry)
        assert allowed == (entry in whole), f"{entry}: {'let in' if allowed else 'kept out'} by .dockerignore"
    for path in ("deploy/healthcheck.py", "deploy/coredns/entrypoint.sh"):
        assert dockerignore_allows(ROOT / ".dockerignore", path)
    for path in ("deploy/registry.env", "deploy/dns.toml", "deploy/README.md", "vps-node/models"):
        assert not dockerignore_allows(ROOT / ".dockerignore", path), path


def test_a_missing_copy_source_is_detected(tmp_path):
    bad = tmp_path / "Dockerfile"
    text = (DEPLOY / "registry" / "Dockerfile").read_text(encoding="utf-8")
    bad.write_text(text.replace("COPY registry/ registry/", "COPY registri/ registry/"))
    missing = [s for s in copy_sources(parse_dockerfile(bad)) if not (ROOT / s).exists()]
    assert missing == ["registri/"]


def test_copy_from_another_stage_is_not_a_context_path():
    df = parse_dockerfile(DEPLOY / "coredns" / "Dockerfile")
    assert "/out/coredns" not in copy_sources(df)
    assert any(r.startswith("--from=coredns") for r in df.args("COPY"))


def test_coredns_is_built_from_the_repository_go_module():
    df = parse_dockerfile(DEPLOY / "coredns" / "Dockerfile")
    srcs = copy_sources(df)
    for f in ("go.mod", "go.sum"):
        assert f"dns/src/openflame/dns/gobuild/{f}" in srcs
    # Every Go source of the module: main.go and the project's plug-ins in their packages
    # (plugin/ofzones, plugin/dohfront); a COPY of `gobuild/*.go` alone misses the packages.
    gobuild = ROOT / "dns" / "src" / "openflame" / "dns" / "gobuild"
    sources = [p.relative_to(ROOT).as_posix() for p in gobuild.rglob("*.go") if not p.name.endswith("_test.go")]
    assert any("/plugin/" in f for f in sources), sources

    starts = [i for i, (ins, _) in enumerate(df.instructions) if ins == "FROM"]
    go_stage = copy_sources(Dockerfile(df.path, df.instructions[starts[0] : starts[1]]))

    def copied(f: str) -> bool:  # by the Go stage's own COPYs (a later stage's `COPY dns/` does not build)
        return any(
            f.startswith(s) if s.endswith("/") else PurePosixPath(f).match(s) and f.count("/") == s.count("/")
            for s in go_stage
        )

    assert [f for f in sources if not copied(f)] == []
    froms = df.args("FROM")
    assert froms[0] == "${GO_IMAGE} AS coredns" and froms[-1] == "${PYTHON_IMAGE}"
    # The build flags are those of openflame.dns.coredns.build_coredns.
    run = " ".join(df.args("RUN"))
    assert "CGO_ENABLED=0 go build -trimpath -buildvcs=false" in run
    assert '-ldflags "-s -w"' in run


PUBLIC_BASES = {"PYTHON_IMAGE": "python:3.11-slim", "GO_IMAGE": "golang:1.26-bookworm"}


@pytest.mark.parametrize("service", ["registry", "coredns", "node"])
def test_base_images_are_build_arguments_defaulting_to_the_public_images(service):
    """FROM names only ARGs; their defaults are the public images; compose passes exactly those
    ARGs through (unset: the default), and deploy/base-images.sh knows the same defaults."""
    df = parse_dockerfile(DEPLOY / service / "Dockerfile")
    args = build_args(df)
    for line in df.args("FROM"):
        image = line.split()[0]
        assert image.startswith("${") and image.endswith("}"), f"{service}: FROM {image} is not a build argument"
        assert args.get(image[2:-1]) == PUBLIC_BASES[image[2:-1]], f"{service}: {image} default"
    used = {line.split()[0][2:-1] for line in df.args("FROM")}
    assert set(load_compose()["services"][service]["build"]["args"]) == used
    script = (DEPLOY / "base-images.sh").read_text(encoding="utf-8")
    for name in used:
        assert f"usable {PUBLIC_BASES[name]};" in script and f"{name}={PUBLIC_BASES[name]}" in script


def test_base_images_script_defaults_match_compose():
    script = (DEPLOY / "base-images.sh").read_text(encoding="utf-8")
    default = load_compose()["services"]["postgis"]["image"]
    assert default == "${POSTGIS_IMAGE:-postgis/postgis:16-3.5}"
    assert "usable postgis/postgis:16-3.5;" in script and "POSTGIS_IMAGE=postgis/postgis:16-3.5" in script
    df = parse_dockerfile(DEPLOY / "postgis" / "Dockerfile")
    assert build_args(df) == {"DEBIAN_IMAGE": "debian:bookworm-slim"} and df.args("FROM") == ["${DEBIAN_IMAGE}"]


@pytest.mark.parametrize(
    ("dockerfile", "service"), [("registry", "registry"), ("coredns", "coredns"), ("node", "node")]
)
def test_image_defaults_agree_with_compose(dockerfile, service):
    """The image runs the same command and health check when started without compose."""
    df = parse_dockerfile(DEPLOY / dockerfile / "Dockerfile").final_stage()
    svc = load_compose()["services"][service]
    assert df.args("HEALTHCHECK"), f"{dockerfile}: no HEALTHCHECK"
    hc = df.args("HEALTHCHECK")[0]
    assert hc.split("CMD ", 1)[1].strip() == __import__("json").dumps(svc["healthcheck"]["test"][1:])
    cmd = df.exec_form("CMD")
    compose_cmd = [interpolate(a) for a in as_list(svc["command"])]
    assert cmd[:3] == compose_cmd[:3]
    if service == "coredns":
        assert cmd == compose_cmd
        assert df.exec_form("ENTRYPOINT") == ["sh", "/opt/openflame/entrypoint.sh"]


def test_every_python_image_installs_with_the_constraints():
    for path in dockerfiles():
        if path.parent.name == "postgis":
            continue
        installs = [r for r in parse_dockerfile(path).args("RUN") if "pip install" in r]
        assert installs and all("-c constraints.txt" in r for r in installs), path


def test_every_image_runs_as_an_unprivileged_user():
    for path in dockerfiles():
        users = parse_dockerfile(path).final_stage().args("USER")
        assert users and users[-1] not in ("root", "0"), f"{path}: runs as {users[-1:] or 'root'}"
