"""A local federation of real processes (registry, CoreDNS, nodes) for end-to-end and fault tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from openflame.testbed.federation import DEMO_NODE_ENV, LocalFederation


@pytest.fixture
def federation(tmp_path: Path):
    fed = LocalFederation(tmp_path / "fed", DEMO_NODE_ENV, extra_domains=("mallory.test",)).start()
    try:
        yield fed
    finally:
        fed.stop()
