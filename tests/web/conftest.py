"""One demo federation for the page tests (docs/node-guide.md "The node page", docs/registry.md
"Explorer"): the registry, CoreDNS with its DoH front and the three rooms' nodes, on the demo's
cached maps; each node accepts waypoint writes from its organization's token issuer, and keeps
its waypoints in this run's folder (never beside the cached map)."""

from __future__ import annotations

from pathlib import Path

import pytest

from openflame.protocol.access import issue_token
from openflame.protocol.keys import SigningKey
from openflame.testbed.federation import DEMO_NODE_ENV, LocalFederation
from tests import ts_sdk
from tests.browser import CHROMIUM

ROOT = Path(__file__).resolve().parents[2]
#: Where the tests write the pages' screenshots (linked from docs/node-guide.md and docs/registry.md).
SHOTS = ROOT / "out" / "web"
ISSUER = "https://id.robotics-lab.test"
ISSUER_KEY = SigningKey.generate()


def write_token(sid: str, scope: str = "waypoints:write") -> str:
    return issue_token(ISSUER_KEY, sid, issuer=ISSUER, scope=scope)


@pytest.fixture(scope="session")
def web_build() -> Path:
    """The built pages (client-sdk/ts/dist/web): a missing Chromium, Node or build fails, never skips."""
    if not CHROMIUM.is_file():
        pytest.fail("Debian's chromium is not installed (apt-get install chromium; .ci/run does)")
    dist = ts_sdk.build() / "web"
    for page in ("node/index.html", "node/scan.html", "registry/index.html", "ar/ar.html", "bench/viewer.html"):
        assert (dist / page).is_file(), f"npm run build wrote no {dist / page}"
    return dist


@pytest.fixture(scope="module")
def fed(tmp_path_factory, building, demo_maps, web_build):
    work = tmp_path_factory.mktemp("web-fed")
    f = LocalFederation(work / "fed", DEMO_NODE_ENV, doh=True).start()
    try:
        sids = []
        for room in building.rooms:
            settings = {
                "access": {"issuer_keys": [ISSUER_KEY.public_key.public_hex], "issuer": ISSUER},
                "waypoints": {"file": str(work / f"{room.name}.waypoints.json")},
                "web": {"assets_dir": str(web_build)},
            }
            sids.append(f.add_room(room, demo_maps[room.name], node_settings=settings))
        for sid, room in zip(sids, building.rooms, strict=True):
            f.wait_published(sid, room)
        f.sids = sids  # type: ignore[attr-defined]
        yield f
    finally:
        f.stop()
