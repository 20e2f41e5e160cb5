"""Generated parts of the docs are current: every server part's settings table."""

from __future__ import annotations

import pytest

from openflame.testbed import docgen


@pytest.mark.parametrize("name", sorted(docgen.TABLES))
def test_settings_table_is_current(name: str) -> None:
    committed = docgen.current(name)
    assert committed is not None, f"{docgen.TABLES[name][0]} has no <!-- settings:{name} --> markers"
    assert committed == docgen.rendered(name), f"run `make docs`: {docgen.TABLES[name][0]} is stale"
