"""The import rules docs/architecture.md states ("The parts"), checked on the source trees with
``ast``: every ``import`` and ``from ... import`` (relative ones resolved, those inside functions
too) of every ``.py`` file under a rule's folder. Imports by name at run time (entry points,
``importlib.import_module``) are not seen; the entry points are declared in the pyproject files.

A rule is data: the folder it holds for, the ``openflame`` modules it may import (``allow``: any
other ``openflame.*`` module is refused), or the modules it must not import (``deny``: a module
and what is under it; ``deny_like``: dotted names matching a shell pattern, ``*`` spanning dots),
and the sentence of docs/architecture.md it checks."""

from __future__ import annotations

import ast
from dataclasses import dataclass
from fnmatch import fnmatchcase
from pathlib import Path

import pytest

from tests.conftest import ROOT

#: The parts' packages (``openflame.<name>``) and where their sources live.
SERVERS = {"registry": "registry/src/openflame/registry", "dns": "dns/src/openflame/dns",
           "node": "vps-node/src/openflame/node"}  # fmt: skip


@dataclass(frozen=True)
class Rule:
    folder: str  # relative to the repository root
    why: str  # the rule as docs/architecture.md states it
    allow: tuple[str, ...] | None = None  # the only openflame.* modules it may import
    deny: tuple[str, ...] = ()  # modules it must not import (any namespace)
    deny_like: tuple[str, ...] = ()  # fnmatch patterns of dotted names it must not import


_SERVER_RULE = (
    "the servers import only the protocol, the shared helpers (openflame.common), the servers' plumbing"
    " (openflame.server), and the one command's host (openflame.cli.main, whose --verbose sets their log level)"
)
RULES: tuple[Rule, ...] = (
    Rule("bench", "benchmarks never import tests (their peers live in the testbed)", deny=("tests",)),
    Rule(
        "tests",
        "a test module imports nothing from another test module: what tests share lives in a conftest,"
        " a helpers module beside them or the testbed",
        deny_like=("tests.test_*", "tests.*.test_*"),
    ),
    Rule(
        "deploy/testbed/src", "the testbed is what tests and benchmarks share: it never imports tests", deny=("tests",)
    ),
    Rule(
        "client-sdk/src/openflame/protocol",
        "the protocol imports no part (only the shared helpers, openflame.common)",
        allow=("openflame.protocol", "openflame.common"),
        deny=("tests",),
    ),
    Rule(
        "client-sdk/src/openflame/common",
        "the shared helpers (atomic writes, the plug-in loader, the resolver override) import nothing else"
        " of openflame",
        allow=("openflame.common",),
        deny=("tests",),
    ),
    Rule(
        "deploy/server/src",
        "the servers' plumbing imports the protocol only (the servers install it, the SDK does not)",
        allow=("openflame.protocol", "openflame.common", "openflame.server"),
        deny=("tests",),
    ),
    Rule(
        "client-sdk/src",
        "the SDK holds nothing an app does not need: no server part, no testbed",
        allow=("openflame.protocol", "openflame.common", "openflame.client", "openflame.cli"),
        deny=("tests",),
    ),
    *(
        Rule(
            folder,
            _SERVER_RULE,
            allow=(
                "openflame.protocol", "openflame.common", "openflame.server", "openflame.cli.main", f"openflame.{name}"
            ),
            deny=("tests",),
        )
        for name, folder in SERVERS.items()
    ),
)


def _module_of(path: Path, root: Path) -> tuple[str, bool]:
    """The dotted module a source file is (under a ``src`` folder, else from the root), and whether
    it is a package's ``__init__``."""
    rel = path.relative_to(root).with_suffix("")
    parts = list(rel.parts)
    if "src" in parts:
        parts = parts[len(parts) - parts[::-1].index("src") :]
    is_pkg = parts[-1] == "__init__"
    if is_pkg:
        parts = parts[:-1]
    return ".".join(parts), is_pkg


def imports_of(path: Path, root: Path) -> list[tuple[int, str]]:
    """(line, module) of every import in ``path``; relative imports resolved against its package."""
    module, is_pkg = _module_of(path, root)
    package = module.split(".") if is_pkg else module.split(".")[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                base = node.module or ""
            else:
                up = package[: len(package) - (node.level - 1)] if node.level > 1 else package
                base = ".".join([*up, *([node.module] if node.module else [])])
            # ``from openflame.client import resolve`` imports openflame.client.resolve
            out += [(node.lineno, f"{base}.{a.name}" if a.name != "*" else base) for a in node.names]
    return out


def _within(module: str, prefixes: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def violations(root: Path, rules: tuple[Rule, ...] = RULES) -> list[str]:
    """``file:line: imports M (rule)`` for every forbidden import under ``root``."""
    out = []
    for rule in rules:
        folder = root / rule.folder
        files = sorted(folder.rglob("*.py"))
        if not files:
            out.append(f"{rule.folder}: no Python files (the rule checks nothing: fix its folder)")
        for path in files:
            if "node_modules" in path.parts:
                continue
            for line, module in imports_of(path, root):
                # ``from openflame.cli.main import x`` gives openflame.cli.main.x: allowed by the prefix
                bad = (
                    _within(module, rule.deny)
                    or any(fnmatchcase(module, p) for p in rule.deny_like)
                    or (rule.allow is not None and _within(module, ("openflame",)) and not _within(module, rule.allow))
                )
                if bad:
                    out.append(f"{path.relative_to(root)}:{line}: imports {module} ({rule.why})")
    return out


def test_the_source_trees_keep_the_import_rules() -> None:
    found = violations(ROOT)
    assert not found, "imports docs/architecture.md forbids:\n" + "\n".join(found)


def test_the_rules_name_folders_that_exist() -> None:
    for rule in RULES:
        assert (ROOT / rule.folder).is_dir(), rule.folder


def _write(root: Path, rel: str, text: str) -> None:
    p = root / rel
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text, encoding="utf-8")


def _tree(tmp_path: Path) -> Path:
    """A tree with every rule's folder and one file that keeps the rules."""
    for rule in RULES:
        common = rule.folder.endswith("common")
        allowed = "openflame.common import files" if common else "openflame.protocol import dnssd"
        _write(tmp_path, f"{rule.folder}/ok.py", f"import json\nfrom {allowed}\n")
    _write(tmp_path, "client-sdk/src/openflame/protocol/__init__.py", "")
    _write(tmp_path, "vps-node/src/openflame/node/__init__.py", "")
    return tmp_path


def test_a_clean_tree_passes(tmp_path: Path) -> None:
    assert violations(_tree(tmp_path)) == []


@pytest.mark.parametrize(
    ("rel", "text", "module"),
    [
        ("bench/web_bench.py", "from tests.browser import Browser\n", "tests.browser.Browser"),
        ("bench/update_bench.py", "def main():\n    from tests.node import living\n", "tests.node.living"),
        ("vps-node/src/openflame/node/cli.py", "def f():\n    from openflame.client.resolve import client\n",
         "openflame.client.resolve.client"),
        ("vps-node/src/openflame/node/web.py", "from openflame.client import resolve\n", "openflame.client.resolve"),
        ("registry/src/openflame/registry/x.py", "import openflame.dns.zones\n", "openflame.dns.zones"),
        ("dns/src/openflame/dns/x.py", "from openflame.testbed import peers\n", "openflame.testbed.peers"),
        ("client-sdk/src/openflame/protocol/x.py", "from ..client import session\n", "openflame.client.session"),
        ("client-sdk/src/openflame/common/x.py", "from openflame.protocol import keys\n", "openflame.protocol.keys"),
        ("client-sdk/src/openflame/client/x.py", "from openflame.node import server\n", "openflame.node.server"),
        ("client-sdk/src/openflame/cli/x.py", "from openflame.server import asgi\n", "openflame.server.asgi"),
        ("deploy/server/src/openflame/server/x.py", "from openflame.client import config\n", "openflame.client.config"),
        ("deploy/testbed/src/openflame/testbed/x.py", "import tests.conftest\n", "tests.conftest"),
        ("tests/node/test_scan.py", "from .test_waypoints import KEY\n", "tests.node.test_waypoints.KEY"),
        ("tests/dns/test_zones.py", "def f():\n    from tests.dns import test_coredns\n", "tests.dns.test_coredns"),
        ("tests/node/helpers.py", "import tests.test_docs\n", "tests.test_docs"),
    ],
)  # fmt: skip
def test_a_planted_violation_is_caught(tmp_path: Path, rel: str, text: str, module: str) -> None:
    root = _tree(tmp_path)
    _write(root, rel, text)
    found = violations(root)
    assert len(found) == 1 and found[0].startswith(f"{rel}:") and f"imports {module} " in found[0], found


def test_what_the_rules_allow_is_not_caught(tmp_path: Path) -> None:
    root = _tree(tmp_path)
    allowed = "from openflame.cli.main import server_log_level\nfrom . import versions\nfrom .images import x\n"
    _write(root, "vps-node/src/openflame/node/cli.py", allowed)
    _write(root, "client-sdk/src/openflame/protocol/x.py", "from . import geocell\nfrom .files import write_atomic\n")
    _write(root, "bench/x.py", "from openflame.testbed import living\nimport testsuite\n")
    _write(root, "tests/node/test_scan.py", "from .helpers import KEY\nfrom tests.conftest import ROOT\n")
    _write(root, "tests/node/test_latest.py", "from tests.node.latest_maps import m\nfrom .conftest import SACRE\n")
    assert violations(root) == []
