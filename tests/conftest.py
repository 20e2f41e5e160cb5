"""Shared fixtures: where the protocol test vectors and the shared data live."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
VECTORS = ROOT / "tests" / "vectors"
SHARED = Path(os.environ.get("OPENFLAME_SHARED", ROOT.parent / "shared"))


def load_vectors(name: str) -> Any:
    return json.loads((VECTORS / name).read_text(encoding="utf-8"))


@pytest.fixture(scope="session")
def vectors():
    return load_vectors


#: The demo building's seed (the demo, the federation and the page tests share its maps).
DEMO_SEED = 2026


@pytest.fixture(scope="session")
def building():
    """The demo's generated building."""
    from openflame.testbed import building as bld

    return bld.Building(DEMO_SEED)


@pytest.fixture(scope="session")
def demo_maps(building) -> dict[str, Path]:
    """The demo's three room maps (built once into the cache, under a lock per map, then reused)."""
    import logging

    from openflame.testbed.federation import build_maps, maps_cache

    logging.getLogger("httpx").setLevel(logging.WARNING)
    return build_maps(building, maps_cache(DEMO_SEED), "sift", DEMO_SEED)
