"""One demo federation for the page tests (docs/node-guide.md "The node page", docs/registry.md
"Explorer"): the registry, CoreDNS with its DoH front and the three rooms' nodes, on the demo's
cached maps; each node accepts waypoint writes from its organization's token issuer, and keeps
its waypoints in this run's folder (never beside the cached map)."""

from __future__ import annotations

from pathlib import Path

import pytest

from openflame.protocol.access import issue_token
from openflame.protocol.keys import SigningKey
from openflame.testbed.browser import CHROMIUM
from tests import ts_sdk
from tests.pagefed import page_federation

ROOT = Path(__file__).resolve().parents[2]
#: Where the tests write the pages' screenshots (linked from docs/node-guide.md and docs/registry.md).
SHOTS = ROOT / "out" / "web"
ISSUER = "https://id.robotics-lab.test"
ISSUER_KEY = SigningKey.generate()


def write_token(sid: str, scope: str = "waypoints:write") -> str:
    return issue_token(ISSUER_KEY, sid, issuer=ISSUER, scope=scope)


@pytest.fixture(scope="session")
def web_build(tmp_path_factory) -> Path:
    """The built pages, copied from where the build writes them (the parts' package data, the SDK's
    dist) into one folder with a subfolder per page (node/, registry/, ar/, bench/): what the parts'
    web assets settings name. A missing Chromium, Node or build fails, never skips."""
    if not CHROMIUM.is_file():
        pytest.fail("Debian's chromium is not installed (apt-get install chromium; .ci/run does)")
    dist = ts_sdk.pages(tmp_path_factory.mktemp("pages") / "web")
    for page in ("node/index.html", "node/scan.html", "registry/index.html", "ar/ar.html", "bench/viewer.html"):
        assert (dist / page).is_file(), f"npm run build wrote no {page}"
    return dist


@pytest.fixture(scope="module")
def fed(tmp_path_factory, building, demo_maps, web_build):
    work = tmp_path_factory.mktemp("web-fed")
    with page_federation(work, building, demo_maps, issuer=ISSUER, issuer_key=ISSUER_KEY, assets_dir=web_build) as f:
        yield f
