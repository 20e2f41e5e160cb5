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


#: What ``make test-quick`` (``pytest -m "not slow"``) leaves out: the tests that build maps, drive
#: Chromium, build the TypeScript SDK, walk a federation of real processes, run the compose stack,
#: fuzz the APIs or compare with NSD and Knot (tens of seconds to minutes each; ``.ci/run``'s
#: ``--durations=30`` lists the longest). ``make test`` runs them all.
SLOW_FOLDERS = ("tests/web/", "tests/federation/", "tests/e2e/")
SLOW_FILES = (
    "tests/deploy/test_stack.py",  # the compose stack
    "tests/test_walkthrough.py",  # docs/walkthrough.md's commands, a map build among them
    "tests/dns/test_differential.py",  # ofzones against NSD and Knot, signed and unsigned
    "tests/dns/test_secondary.py",  # NSD and Knot following the primary through a burst
    "tests/deploy/test_native.py",  # the images' entry points on the host, PostGIS and CoreDNS
    "tests/node/test_registration.py",  # a node through a registry outage (48 s here)
    # the TypeScript SDK built and tested, and the pages in Chromium
    "tests/client/test_ts_sdk.py", "tests/client/test_ts_package.py", "tests/client/test_web_example.py",
    "tests/client/test_webxr_iwer.py",
)  # fmt: skip
#: Node tests that build maps of their own (tests/run_groups.py's NODE_IN_A: capture imports,
#: living maps of update, align and geo-registration).
SLOW_NODE_FILES = ("test_capture_*.py", "test_update*.py", "test_align.py", "test_georegister.py")
#: Fixtures that build maps or start a federation: a test that uses one is slow wherever it is.
SLOW_FIXTURES = frozenset({"demo_maps", "sacre_map", "federation", "fed", "web_build"})


def is_slow(item: pytest.Item) -> bool:
    rel = Path(str(item.path)).resolve().relative_to(ROOT).as_posix()
    return (
        rel.startswith(SLOW_FOLDERS)
        or rel in SLOW_FILES
        or (rel.startswith("tests/node/") and any(Path(rel).match(p) for p in SLOW_NODE_FILES))
        or bool(SLOW_FIXTURES & set(getattr(item, "fixturenames", ())))
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if is_slow(item):
            item.add_marker(pytest.mark.slow)
