"""Generated parts of the docs are current: every server part's settings table; and every test a
document names (``tests/....py::name``, as the threat models cite them) exists."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from openflame.testbed import docgen


@pytest.mark.parametrize("name", sorted(docgen.TABLES))
def test_settings_table_is_current(name: str) -> None:
    committed = docgen.current(name)
    assert committed is not None, f"{docgen.TABLES[name][0]} has no <!-- settings:{name} --> markers"
    assert committed == docgen.rendered(name), f"run `make docs`: {docgen.TABLES[name][0]} is stale"


ROOT = Path(__file__).resolve().parent.parent
_CITED = re.compile(r"(tests/[\w/]+\.py)::(test_\w+)|`::(test_\w+)`")


def test_every_test_a_document_names_exists() -> None:
    """A claim linked to a test that was renamed or removed is a claim without a test. A bare
    ``::name`` continues the file of the citation before it."""
    missing = []
    for doc in sorted((ROOT / "docs").glob("*.md")):
        last: str | None = None
        for m in _CITED.finditer(doc.read_text()):
            path, name = (m.group(1), m.group(2)) if m.group(1) else (last, m.group(3))
            last = path
            if path is None:
                continue
            src = ROOT / path
            if not src.exists() or not re.search(rf"^(async )?def {name}\(", src.read_text(), re.M):
                missing.append(f"{doc.name}: {path}::{name}")
    assert missing == []
