"""The explorer's floor switcher in Chromium (docs/registry.md "Buildings and levels"): a
real registry (SQLite, served by uvicorn) with two organizations' services on two floors of one
building, on one footprint, and one service without levels elsewhere. The page groups the four
by their building, stacks its two levels, lists and draws the shown level's services only, and
switching the floor lists and draws the other level's; the service without levels is drawn
throughout, as before; a service picked in the table brings its own floor up, and its manifest's
signature verifies in the page. Screenshots: out/web/registry-explorer-levels*.png."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from openflame.registry.api import create_app
from openflame.registry.db import migrate
from openflame.registry.settings import RegistrySettings
from openflame.registry.store import RegistryStore
from openflame.testbed.browser import Browser
from openflame.testbed.onboarding import admin, make_org, prove_domain_dns, spec
from openflame.testbed.peers import TxtDnsServer

from .conftest import SHOTS

BUILDING = {"id": "mill-19", "name": "Mill 19"}
LAT, LON = 40.4433, -79.9436


def level(name: str, ordinal: int, lo: float, hi: float) -> dict[str, Any]:
    return {"name": name, "ordinal": ordinal, "altitude": {"min_m": lo, "max_m": hi, "datum": "wgs84-ellipsoid"}}


#: (organization, service id, levels or None): two tenants on the same two floors, and a yard.
SERVICES = [
    ("org-a", "lab", [level("Ground", 0, 280.0, 283.5)]),
    ("org-a", "office", [level("First", 1, 283.5, 287.0)]),
    ("org-b", "cafe", [level("G", 0, 280.0, 283.5)]),
    ("org-b", "studio", [level("Upper", 1, 283.5, 287.0)]),
    ("org-a", "yard", None),
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def registry(web_build: Path, tmp_path_factory) -> Iterator[str]:
    import uvicorn
    from sqlalchemy import select

    from openflame.protocol.keys import SigningKey
    from openflame.registry.models import Organization

    dns_server = TxtDnsServer()
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    settings = RegistrySettings(
        data_dir=tmp_path_factory.mktemp("levels-registry"), apex="vps.test.openflame.example", public_url=url,
        publisher="none", explorer_assets_dir=web_build, challenge_resolvers=[dns_server.address],
    )  # fmt: skip
    store = RegistryStore(settings)
    migrate(store.engine)
    app = create_app(settings, store)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 30
        while not server.started:
            assert time.monotonic() < deadline, "the registry did not start"
            time.sleep(0.05)
        with httpx.Client(base_url=url, timeout=30) as c:
            adm = admin(store)
            orgs = {}
            for slug in ("org-a", "org-b"):
                h = make_org(c, adm, slug)
                domain = f"{slug}.example.org"
                prove_domain_dns(c, h, dns_server, domain)
                key = SigningKey.generate()
                r = c.post("/v1/org/node-keys", json={"public_hex": key.public_key.public_hex}, headers=h)
                assert r.status_code == 201, r.text
                orgs[slug] = (h, domain, key.keyid)
            for slug, sid, levels in SERVICES:
                h, domain, keyid = orgs[slug]
                where = (LAT, LON) if levels else (LAT + 0.0008, LON + 0.0008)
                body = spec(sid, domain, lat=where[0], lon=where[1])
                body["coverage"] = {"geometry": body["coverage"]["geometry"]}
                if levels:
                    body["coverage"].update(building=BUILDING, levels=levels)
                r = c.put(f"/v1/org/services/{sid}", json=body, headers=h, params={"node_keyid": keyid})
                assert r.status_code == 200, r.text
        with store._read() as s:
            assert len(list(s.scalars(select(Organization)))) == 2
        yield url
    finally:
        server.should_exit = True
        thread.join(10)
        store.close()
        dns_server.close()


def shown(b: Browser) -> dict[str, Any]:
    return b.eval("""() => ({
      listed: [...document.querySelectorAll('ul.of-floor-services li')].map((li) => li.dataset.id).sort(),
      drawn: ['lab', 'office', 'cafe', 'studio', 'yard'].filter((s) => document.querySelector('path.of-svc-' + s)),
      pressed: [...document.querySelectorAll('button.of-floor[aria-pressed=true]')].map((x) => x.dataset.ordinal),
      current: [...document.querySelectorAll('li.of-level.current')].map((x) => x.dataset.ordinal),
      title: document.querySelector('.of-floor-title').textContent,
    })""")


def test_the_floor_switcher_shows_each_levels_services(registry: str):
    with Browser() as b:
        b.open(viewport=(1280, 1000))
        b.goto(registry + "/")
        b.wait("window.__openflame?.explorer?.ready === true", timeout=60)
        st = b.eval("() => window.__openflame.explorer")
        assert st["errors"] == [], st["errors"]
        assert [s["service_id"] for s in st["services"]] == ["cafe", "lab", "office", "studio", "yard"]
        (g,) = st["buildings"]  # the four on levels in one building; the yard in none
        assert g["id"] == "mill-19" and g["name"] == "Mill 19"
        assert [(lv["ordinal"], sorted(lv["services"]), sorted(lv["names"])) for lv in g["levels"]] == [
            (1, ["office", "studio"], ["First", "Upper"]),
            (0, ["cafe", "lab"], ["G", "Ground"]),
        ]
        # The stack: top floor first, each level's services named on it.
        stack = b.eval("() => [...document.querySelectorAll('li.of-level')].map((x) => x.textContent)")
        assert stack[0].startswith("1 · ") and "room office" in stack[0] and "room studio" in stack[0], stack
        assert stack[1].startswith("0 · ") and "room lab" in stack[1] and "room cafe" in stack[1], stack
        # It opens on the ground floor: its services listed and drawn, the first floor's not drawn.
        now = shown(b)
        assert now["listed"] == ["cafe", "lab"] and now["pressed"] == ["0"] and now["current"] == ["0"], now
        assert sorted(now["drawn"]) == ["cafe", "lab", "yard"], now
        assert "Level 0" in now["title"] and "2 service(s)" in now["title"], now
        b.screenshot(SHOTS / "registry-explorer-levels.png", full_page=True)
        b.click('button.of-floor[data-ordinal="1"]')
        now = shown(b)
        assert now["listed"] == ["office", "studio"] and now["pressed"] == ["1"] and now["current"] == ["1"], now
        assert sorted(now["drawn"]) == ["office", "studio", "yard"], now
        assert b.eval("() => window.__openflame.explorer.floor['id:mill-19']") == 1
        b.screenshot(SHOTS / "registry-explorer-levels-first.png", full_page=True)
        # Picking the lab in the table brings its floor back, and its manifest verifies.
        b.click('#svc-list tr[data-id="lab"]')
        b.wait("window.__openflame.explorer.verified['lab']")
        assert b.eval("() => window.__openflame.explorer.verified['lab'].ok") is True
        now = shown(b)
        assert now["listed"] == ["cafe", "lab"] and sorted(now["drawn"]) == ["cafe", "lab", "yard"], now
        facts = b.eval("() => document.getElementById('svc-facts').textContent")
        assert "Mill 19" in facts and "Ground" in facts and "280.0–283.5 m" in facts, facts
        row = b.eval("() => [...document.querySelectorAll('#svc-list tr[data-id=yard] td')].map((t) => t.textContent)")
        assert row[-1] == "—", row  # the service without levels: as before
        problems = b.problems()
        assert problems["errors"] == [] and problems["outside"] == [], problems
