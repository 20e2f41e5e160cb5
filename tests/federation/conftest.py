"""A local federation of real processes (registry, CoreDNS, nodes) for end-to-end and fault tests."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from openflame.testbed import building as bld
from openflame.testbed.federation import DEMO_NODE_ENV, LocalFederation, build_maps, maps_cache

SEED = 2026


@pytest.fixture(scope="session")
def building() -> bld.Building:
    return bld.Building(SEED)


@pytest.fixture(scope="session")
def demo_maps(building) -> dict[str, Path]:
    """The demo's three room maps (built once per machine, then cached)."""
    logging.getLogger("httpx").setLevel(logging.WARNING)
    return build_maps(building, maps_cache(SEED), "sift", SEED)


@pytest.fixture
def federation(tmp_path: Path):
    fed = LocalFederation(tmp_path / "fed", DEMO_NODE_ENV, extra_domains=("mallory.test",)).start()
    try:
        yield fed
    finally:
        fed.stop()
