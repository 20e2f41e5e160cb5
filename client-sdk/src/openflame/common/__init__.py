"""What every part needs and is not a wire format: the one atomic file write (``files``), the one
plug-in loader of entry points (``plugins``), the development override of name resolution
(``resolve``, curl's ``--resolve``) and local processes (``processes``: a port free for UDP and
TCP, a clean stop). In the SDK's distribution, so an app, the servers and the testbed import the
same code; it imports nothing else of openflame (tests/test_import_rules.py)."""
