"""Generated parts of the docs: each server part's settings table, between markers
``<!-- settings:NAME -->`` and ``<!-- /settings:NAME -->`` in its guide.

``make docs`` (``python -m openflame.testbed.docgen``) rewrites them; ``tests/test_docs.py``
fails while a committed table differs from what the settings classes say.
"""

from __future__ import annotations

import importlib
import re
import sys
from pathlib import Path

from openflame.server.settings import settings_table

ROOT = Path(__file__).resolve().parents[5]
#: name -> (guide, settings class)
TABLES = {
    "registry": ("docs/registry.md", "openflame.registry.settings:RegistrySettings"),
    "dns": ("docs/dns.md", "openflame.dns.settings:DnsSettings"),
    "node": ("docs/node-guide.md", "openflame.node.config:NodeSettings"),
}


def rendered(name: str) -> str:
    module, cls = TABLES[name][1].split(":")
    return settings_table(getattr(importlib.import_module(module), cls))


def _pattern(name: str) -> re.Pattern[str]:
    return re.compile(rf"(<!-- settings:{name} -->\n)(.*?)(<!-- /settings:{name} -->)", re.S)


def current(name: str, root: Path = ROOT) -> str | None:
    """The table committed in the guide, or None when the guide has no markers for it."""
    m = _pattern(name).search((root / TABLES[name][0]).read_text(encoding="utf-8"))
    return None if m is None else m.group(2)


def update(root: Path = ROOT) -> list[str]:
    """Rewrite every table; returns the guides changed."""
    changed = []
    for name, (doc, _cls) in TABLES.items():
        path = root / doc
        text = path.read_text(encoding="utf-8")
        new, n = _pattern(name).subn(lambda m, name=name: m.group(1) + rendered(name) + m.group(3), text)
        if n == 0:
            raise SystemExit(f"{doc}: no <!-- settings:{name} --> markers")
        if new != text:
            path.write_text(new, encoding="utf-8")
            changed.append(doc)
    return changed


if __name__ == "__main__":
    for doc in update():
        print(f"updated {doc}")
    sys.exit(0)
