"""Other parties' words on the pages, in Debian's Chromium (docs/security.md "The pages").

A hostile party writes the strings the pages show: a service's or an organization's name, an
endpoint, a building and its levels (names, id, OSM element, datum), a waypoint's name, tags and
description, a map's fields, a node's error message, an answer's status. Here every such field
holds markup that would act if it reached the DOM as HTML (a script, an event handler,
``<meta refresh>`` to another site, a ``<style>`` that repaints the page, a full-screen ``<a>``)
and bidi overrides. The pages are the real build (the parts' package data and
client-sdk/ts/dist/web, tests/ts_sdk.py) served with the parts' own headers
(openflame.server.webpages: the CSP, nosniff)
by a server that plays the hostile party: it answers the pages' API calls with those strings
(a real registry refuses bidi controls in names now, so a server that still sends them is the
case to survive). The explorer's polygon tooltip, details, floor switcher and query answer, the
node page's coverage tooltip, facts (its building and levels), waypoint list and form and a
photo's answer, the AR verifier's service, organization, trust table, discovery list and log are
all drawn; then the test asserts that no element was injected, no script ran, no navigation
happened (and no request left this host), no style changed, and that each hostile string is on
the page as text.
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import JSONResponse, Response
from starlette.routing import Route

from openflame.common.processes import free_port
from openflame.protocol.explorer import ExplorerConfig, ExplorerServices
from openflame.protocol.nodeinfo import POINTS_LAYOUT, MapInfo, NodeInfo
from openflame.server.asgi import SecurityHeaders
from openflame.server.webpages import content_security_policy, serve_page
from openflame.testbed.browser import Browser, BrowserError
from tests.web.conftest import SHOTS
from tests.web.helpers import Served

#: What a hostile party puts in every field: each piece would act if it were parsed as HTML.
MARKUP = (
    '<script>window.__pwned="script"</script>'
    '<img src="x" onerror="window.__pwned=\'onerror\'">'
    '<meta http-equiv="refresh" content="0;url=http://evil.example/">'
    "<style>*{background:#f00 !important;color:#f00 !important}</style>"
    '<a href="http://evil.example/" id="overlay" style="position:fixed;inset:0;z-index:99999;display:block">win</a>'
)
#: Right-to-left override and embedding, left unterminated: they would reorder what follows.
BIDI = "\u202egro.elpmaxe\u202b"


def hostile(field: str) -> str:
    return f"{field}:{BIDI}{MARKUP}"


#: Under a manifest's 200-character name limit: the same attacks, shorter.
SHORT = (
    "<meta http-equiv=refresh content='0;url=http://evil.example/'><style>*{color:red}</style>"
    "<img src=x onerror=window.__pwned=1><a href=http://evil.example/ id=overlay>win</a>"
)


def short(field: str) -> str:
    return f"{field}:{BIDI}{SHORT}"


LAT, LON = 40.4433, -79.9437
MANIFEST = {"payload": {"service_id": "hostile-svc", "organization": {"name": hostile("manifest-org")}}}
POLY = {
    "type": "Polygon",
    "coordinates": [[[LON - 0.0004, LAT - 0.0003], [LON + 0.0004, LAT - 0.0003], [LON + 0.0004, LAT + 0.0003],
                     [LON - 0.0004, LAT + 0.0003], [LON - 0.0004, LAT - 0.0003]]],
}  # fmt: skip

# A JS check run after everything is drawn: what hostile markup would have left behind.
INJECTED = """() => ({
  pwned: window.__pwned ?? null,
  scripts: document.scripts.length,
  metas: document.querySelectorAll('meta[http-equiv]').length,
  styles: document.querySelectorAll('style').length,
  sheets: document.styleSheets.length,
  imgs: [...document.images].filter((i) => i.getAttribute('src') === 'x').length,
  handlers: document.querySelectorAll('[onerror]').length,
  links: [...document.links].filter((a) => a.href.includes('evil.example')).length,
  overlay: document.getElementById('overlay') !== null,
  styled: document.querySelectorAll('[style*="position:fixed"], [style*="inset"]').length,
  bodyBg: getComputedStyle(document.body).backgroundColor,
  bodyColor: getComputedStyle(document.body).color,
  h1Color: getComputedStyle(document.querySelector('h1')).color,
  href: location.href,
  text: document.body.textContent,
})"""



def json_answer(doc: Any) -> Response:
    return JSONResponse(doc)


# ----------------------------------------------------------------------------- the explorer


def explorer_app(web: Path) -> Any:
    from openflame.protocol.keys import KeySet, SigningKey

    root, csp = web / "registry", content_security_policy(None)
    keyset = KeySet()
    keyset.add(SigningKey.from_seed(b"h" * 32).public_key)
    services = [
        {
            "service_id": "hostile-svc", "name": hostile("name"),
            "organization": {"slug": hostile("slug"), "name": hostile("org"), "domain": hostile("domain")},
            "coverage": {"geometry": POLY}, "precision": 8, "cells": ["dpppm3qr"], "version": 3,
            "building": {"id": hostile("building-id"), "name": hostile("building"), "osm": hostile("osm")},
            "levels": [{"name": hostile("level"), "ordinal": 0,
                        "altitude": {"min_m": 280.0, "max_m": 283.0, "datum": hostile("datum")}}],
            "manifest_url": "/v1/manifests/hostile-svc", "manifest_sha256": "ab" * 32, "lease_expires_at": 2e9,
            "host": hostile("host"), "port": 443,
        },
    ]  # fmt: skip

    async def discover(_r: Request) -> Response:
        return json_answer({
            "method": "cells", "query_cells": 1, "truncated": False,
            "services": [
                {"service_id": "hostile-svc", "organization": hostile("discovered-org"), "manifest_version": 3}
            ],
        })  # fmt: skip

    info = {
        "apex": "vps.hostile.example", "precision": 8, "max_query_cells": 64, "max_publish_cells": 512,
        "keys_url": "/.well-known/openflame/keys.json",
    }  # fmt: skip
    # The stand-ins are the protocol's bodies (§19), hostile strings in every text field.
    answer = ExplorerServices.model_validate(
        {"apex": info["apex"], "precision": 8, "truncated": False, "services": services}
    ).model_dump(mode="json")
    config = ExplorerConfig.model_validate({"tiles": {"url": None, "attribution": hostile("tiles")}}).model_dump()
    routes = [
        Route("/", lambda _r: serve_page(root, "index.html", csp)),
        Route("/explorer/{name}", lambda r: serve_page(root, r.path_params["name"], csp)),
        Route("/.well-known/openflame/registry.json", lambda _r: json_answer(info)),
        Route("/.well-known/openflame/keys.json", lambda _r: json_answer(keyset.to_dict())),
        Route("/v1/explorer/config", lambda _r: json_answer(config)),
        Route("/v1/explorer/services", lambda _r: json_answer(answer)),
        Route("/v1/manifests/hostile-svc", lambda _r: json_answer(MANIFEST)),
        Route("/v1/discover", discover),
    ]
    return SecurityHeaders(Starlette(routes=routes))


# ----------------------------------------------------------------------------- the node page


def node_app(web: Path) -> Any:
    import numpy as np

    root, csp = web / "node", content_security_policy(None)
    h = hostile
    summary = {
        "frame_id": h("frame"), "conf": h("conf"), "features": h("features"), "retrieval": h("retrieval"),
        "masking": h("masking"), "metric_scale": True,
        "geo_anchor": {"position": {"lat": LAT - 0.0002, "lon": LON - 0.0003, "h": 0.0},
                       "quaternion": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
        "geo_accuracy_m": None, "version": 1, "created": 1.7e9,
        "up": {"x": 0, "y": 0, "z": 1}, "source": h("source"), "created_utc": h("created"), "images": 2, "points3D": 50,
    }  # fmt: skip
    info = {
        "service_id": "hostile-svc", "name": h("name"), "organization": {"name": h("org"), "domain": h("domain")},
        "endpoint_url": h("endpoint"), "map": summary,
        "coverage": {"geometry": POLY, "building": {"id": h("building-id"), "name": h("building"), "osm": h("osm")},
                     "levels": [{"name": h("level"), "ordinal": 0,
                                 "altitude": {"min_m": 280.0, "max_m": 283.0, "datum": h("datum")}}]},
        "access": {"mode": "public", "issuer": h("issuer"), "write_scope": h("scope"), "waypoint_writes": True},
        "privacy": {"stores_images": False, "retention_days": 0},
        "limits": {"max_image_bytes": 10 << 20, "max_pixels": 12_000_000},
        "registration": {"registered": False, "registry": h("registry"), "last_error": h("last_error")},
        "manifest": {"url": h("manifest_url"), "version": 1, "organization": {"name": h("manifest-org")},
                     "expires": h("expires"), "registry": h("manifest-registry")},
        "manifest_error": h("manifest_error"),
        "tiles": {"url": None, "attribution": h("tiles")},
        "waypoints": {"count": 1, "revision": 7, "max": 100, "geojson": True},
    }  # fmt: skip
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-2, 2, (50, 3)).astype("<f4")
    rgb = rng.integers(0, 255, (50, 3), dtype=np.uint8)
    points = xyz.tobytes() + rgb.tobytes()
    cams = [{"name": h("camera"), "width": 640, "height": 480, "fx": 500, "fy": 500, "cx": 320, "cy": 240,
             "R": [1, 0, 0, 0, 1, 0, 0, 0, 1], "t": [0, 0, -3]}]  # fmt: skip
    waypoint = {
        "id": "wp-1", "name": h("wp-name"), "tags": [h("tag-a"), h("tag-b")], "description": h("wp-desc"),
        "position": {"x": 0.5, "y": 0.25, "z": 0.0}, "created": h("created"), "updated": h("updated"),
    }  # fmt: skip

    waypoints = {"revision": 7, "frame_id": h("frame"), "waypoints": [waypoint]}
    # The stand-ins are the protocol's bodies (§19), hostile strings in every text field (the
    # waypoints' are not: a node refuses them at the write, protocol/text.py; the page must not trust that).
    info = NodeInfo.model_validate(info).model_dump(mode="json")
    mapinfo = MapInfo.model_validate({
        **summary, "bounds": {"min": [-2.0, -2.0, -2.0], "max": [2.0, 2.0, 2.0]},
        "points": {"url": "/v1/map/points", "count": 50, "total": 50, "layout": POINTS_LAYOUT}, "cameras": cams,
    }).model_dump(mode="json")  # fmt: skip

    async def localize(r: Request) -> Response:
        await r.body()
        return json_answer({"status": h("status"), "message": h("message"), "service_id": "hostile-svc"})

    routes = [
        Route("/", lambda _r: serve_page(root, "index.html", csp)),
        Route("/web/{name}", lambda r: serve_page(root, r.path_params["name"], csp)),
        Route("/v1/node", lambda _r: json_answer(info)),
        Route("/v1/map", lambda _r: json_answer(mapinfo)),
        Route("/v1/map/points", lambda _r: Response(points, media_type="application/octet-stream")),
        Route("/v1/waypoints", lambda _r: json_answer(waypoints)),
        Route("/v1/localize", localize, methods=["POST"]),
    ]  # fmt: skip
    return SecurityHeaders(Starlette(routes=routes))


# ----------------------------------------------------------------------------- the checks


def check_page(b: Browser, url: str, before: dict, fields: list[str], allow: tuple[str, ...] = ()) -> dict:
    """After a pause long enough for a 0-second meta refresh: nothing injected, no navigation, the
    styles as before the hostile strings were drawn, and every field's string shown as text."""
    b.call("eval", js="() => new Promise((r) => setTimeout(r, 1500))")
    got = b.eval(INJECTED)
    assert got["pwned"] is None, got["pwned"]
    assert got["href"] == url, got["href"]
    for k in ("scripts", "metas", "styles", "sheets", "bodyBg", "bodyColor", "h1Color"):
        assert got[k] == before[k], (k, got[k], before[k])
    assert got["imgs"] == got["handlers"] == got["links"] == got["styled"] == 0, got
    assert got["overlay"] is False
    for f in fields:  # the markup is there, as characters
        assert hostile(f) in got["text"], f
    problems = b.problems()
    assert problems["outside"] == [], problems["outside"]
    csp = [m for m in problems["errors"] if "Content Security Policy" in m["text"] or "Refused" in m["text"]]
    assert csp == [], csp  # the pages' own styling needs no 'unsafe-inline'
    other = [m for m in problems["errors"] if not any(a in m["text"] for a in allow)]
    assert other == [], other
    return got


BASELINE = "() => ({ scripts: document.scripts.length, metas: document.querySelectorAll('meta[http-equiv]').length, " \
    "styles: document.querySelectorAll('style').length, sheets: document.styleSheets.length, " \
    "bodyBg: getComputedStyle(document.body).backgroundColor, bodyColor: getComputedStyle(document.body).color, " \
    "h1Color: getComputedStyle(document.querySelector('h1')).color })"  # fmt: skip


@pytest.fixture(scope="module")
def servers(web_build):
    ex, node = Served(explorer_app(web_build)), Served(node_app(web_build))
    try:
        yield {"explorer": ex, "node": node}
    finally:
        ex.stop()
        node.stop()


def test_explorer_shows_hostile_strings_as_text(servers):
    url = servers["explorer"].url + "/"
    with Browser() as b:
        b.open(viewport=(1280, 1000))
        b.goto(url)
        b.wait("window.__openflame?.explorer?.ready === true", timeout=60)
        before = b.eval(BASELINE)
        assert b.eval("() => window.__openflame.explorer.errors") == []
        # The polygon's tooltip (hover and click), the details panel, a query's answer.
        box = b.call("box", selector="path.of-svc-hostile-svc")
        b.call("mouse", x=box["x"] + box["width"] / 2, y=box["y"] + box["height"] / 2)
        b.wait("window.__openflame.explorer.verified['hostile-svc']")
        tip = b.eval("() => [...document.querySelectorAll('.leaflet-tooltip')].map((t) => t.textContent)")
        assert any(hostile("name") in t and hostile("domain") in t for t in tip), tip
        # The name and the domain beside it are separate bidi isolates: the override stays inside.
        assert any(f"\u2068{hostile('name')}\u2069 — \u2068{hostile('domain')}\u2069" in t for t in tip), tip
        row = b.eval("() => [...document.querySelectorAll('#svc-list tr td')].map((t) => t.textContent)")
        assert row[:3] == [hostile("name"), hostile("domain"), hostile("org")], row
        b.fill("#q-lat", str(LAT))
        b.fill("#q-lon", str(LON))
        b.click("#q-go")
        b.wait("window.__openflame.explorer.query")
        # The signed manifest's text (JSON, so its quotes are escaped) reads back as the document.
        pre = b.eval("() => document.getElementById('svc-manifest').textContent")
        assert json.loads(pre) == MANIFEST, pre
        check_page(b, url, before, ["name", "domain", "org", "slug", "host", "discovered-org", "building",
                                    "building-id", "osm", "level", "datum"])  # fmt: skip
        b.screenshot(SHOTS / "hostile-explorer.png", full_page=True)


def test_node_page_shows_hostile_strings_as_text(servers, tmp_path: Path):
    import cv2
    import numpy as np

    url = servers["node"].url + "/"
    with Browser() as b:
        b.open(viewport=(1280, 1400))
        b.goto(url)
        b.wait("window.__openflame?.node?.ready === true", timeout=60)
        before = b.eval(BASELINE)
        errors = b.eval("() => window.__openflame.node.errors")
        assert errors == [], errors
        assert b.eval("() => document.title").startswith(f"\u2068{hostile('name')}\u2069")
        # The building and its level in the service facts, in place of the floors line.
        facts = b.eval("() => [...document.querySelectorAll('#service dt')].map((d) => [d.textContent, "
                       "d.nextElementSibling.textContent])")  # fmt: skip
        keys = [k for k, _ in facts]
        assert "building" in keys and "level 0" in keys and "floors" not in keys, keys
        assert "280.0–283.0 m" in dict(facts)["level 0"] and hostile("level") in dict(facts)["level 0"], facts
        b.click("path.of-coverage")  # scrolled into view; the pointer over it opens the tooltip
        tip = b.eval("() => [...document.querySelectorAll('.leaflet-tooltip')].map((t) => t.textContent)")
        assert tip == [hostile("name")], tip
        # The waypoint: its row, then its form (values of inputs are text by construction).
        b.click("#wp-list tr[data-id='wp-1']")
        assert b.eval("() => document.getElementById('wp-name').value") == hostile("wp-name")
        # A photo's answer with a hostile status and message.
        photo = tmp_path / "photo.jpg"
        cv2.imwrite(str(photo), np.full((48, 64, 3), 128, np.uint8))
        b.call("files", selector="#photo", path=str(photo))
        b.click("#photo-go")
        b.wait("window.__openflame.node.lastPhoto !== null")
        check_page(
            b, url, before,
            ["name", "org", "domain", "endpoint", "registry", "last_error", "building", "building-id", "osm",
             "level", "datum", "frame", "conf", "features", "source", "created", "wp-name", "tag-a", "tag-b",
             "status", "message"],
        )  # fmt: skip
        b.screenshot(SHOTS / "hostile-node-page.png", full_page=True)


def test_the_checks_catch_html(servers):
    """The same checks on a page where the hostile string is put in as HTML: they must fail (so
    the tests above would see an injection)."""
    url = servers["node"].url + "/"
    with Browser() as b:
        b.open()
        b.goto(url)
        b.wait("window.__openflame?.node?.ready === true", timeout=60)
        before = b.eval(BASELINE)
        b.eval(f"() => {{ document.getElementById('name').innerHTML = {json.dumps(MARKUP)}; }}")
        # The meta refresh navigates away (the page's context is gone: BrowserError) or, if it has
        # not yet, the injected elements and the style fail the checks.
        with pytest.raises((AssertionError, BrowserError)):
            check_page(b, url, before, ["name"])


# ----------------------------------------------------------------------------- the AR verifier


def ar_federation(web_build: Path) -> tuple[Any, dict]:
    """A hostile registry and node on one origin: HTTP discovery with one signed service whose
    organization's name is hostile and one row whose service id is; the manifest signed by the
    key the page pins; the node answers every frame ``ok`` with the pose the page's VIO has at
    that moment (so the session trusts and selects it) and serves hostile waypoints."""
    from datetime import UTC, datetime, timedelta

    from starlette.middleware.cors import CORSMiddleware

    from openflame.protocol.keys import KeySet, SigningKey
    from openflame.protocol.manifest import ServiceManifest
    from openflame.protocol.signing import manifest_digest, sign_manifest
    from openflame.protocol.timefmt import format_time

    apex, sid, reg = "vps.hostile.example", "hostile-ar", SigningKey.from_seed(b"a" * 32)
    now = datetime.now(UTC)
    m = ServiceManifest(
        service_id=sid, version=1, issued=format_time(now - timedelta(hours=1)),
        expires=format_time(now + timedelta(days=1)), registry=apex,
        organization={"domain": "hostile.example", "name": short("ar-org")},
        endpoint={"url": "https://vps.hostile.example/"},
        node_key={"keyval": {"public": SigningKey.from_seed(b"n" * 32).public_key.public_hex}},
        coverage={"geometry": POLY}, map={"frame_id": "hostile-map", "metric_scale": True},
        capabilities={"apis": ["openflame-localize/1"]}, access={"mode": "public"},
    )  # fmt: skip
    doc = sign_manifest(m, [reg])
    keys = KeySet()
    keys.add(reg.public_key)
    box: dict[str, str] = {}

    async def discover(_r: Request) -> Response:
        return json_answer({
            "method": "spatial", "precision": 8, "query_cells": 0, "truncated": False,
            "services": [
                {"service_id": sid, "organization": "hostile.example",
                 "manifest_url": f"{box['url']}/v1/manifests/{sid}", "manifest_sha256": manifest_digest(doc),
                 "manifest_version": 1, "host": "vps.hostile.example", "port": 443},
                {"service_id": hostile("row-id"), "organization": hostile("row-org"), "manifest_url": "x",
                 "manifest_sha256": "ab" * 32, "manifest_version": 1, "host": "h", "port": 443},
            ],
        })  # fmt: skip

    async def localize(r: Request) -> Response:
        await r.body()
        t = time.time()  # the page's VIO at this moment (ar_vio below): the same clock, on loopback
        pos = {"x": 0.3 * math.sin(0.5 * t), "y": 0.3 * math.cos(0.5 * t), "z": 0.0}
        return json_answer({
            "status": "ok", "service_id": sid, "message": hostile("answer-message"),
            "pose": {"frame_id": "hostile-map", "position": pos, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}},
            "confidence": {"value": 0.9, "method": "inlier-logistic"},
            "inliers": {"num_inliers": 200, "num_matches": 300},
        })  # fmt: skip

    waypoints = {"revision": 1, "frame_id": "hostile-map", "waypoints": [
        {"id": "wp-ar", "name": hostile("ar-waypoint"), "tags": [], "description": "",
         "position": {"x": 0.0, "y": 0.0, "z": 2.0}, "created": "2026-01-01T00:00:00Z",
         "updated": "2026-01-01T00:00:00Z"},
    ]}  # fmt: skip
    routes = [
        Route("/v1/discover", discover),
        Route(f"/v1/manifests/{sid}", lambda _r: Response(doc, media_type="application/json")),
        Route("/v1/localize", localize, methods=["POST"]),
        Route("/v1/waypoints", lambda _r: json_answer(waypoints)),
    ]
    app = CORSMiddleware(SecurityHeaders(Starlette(routes=routes)), allow_origins=["*"], allow_methods=["*"],
                         allow_headers=["*"])  # fmt: skip
    return app, {"apex": apex, "sid": sid, "keys": keys.to_dict(), "box": box}


#: The page's VIO: a slow circle in absolute time (the hostile node answers the same function of
#: its clock, so the answers agree with the VIO and the session selects the service).
AR_VIO = """() => { window.openflameSupplyPose = () => { const t = Date.now() / 1000;
  return [1, 0, 0, 0.3 * Math.sin(0.5 * t), 0, 1, 0, 0.3 * Math.cos(0.5 * t), 0, 0, 1, 0, 0, 0, 0, 1]; }; }"""


def test_ar_verifier_shows_hostile_strings_as_text(web_build, tmp_path: Path):
    import functools
    from http.server import ThreadingHTTPServer

    from openflame.testbed import web as tweb

    app, fx = ar_federation(web_build)
    node = Served(app)
    fx["box"]["url"] = node.url
    cfg = {
        "client": {
            "registries": [{"apex": fx["apex"], "keys": fx["keys"], "url": node.url,
                            "discovery_url": f"{node.url}/v1/discover"}],
            "resolver": {"doh": [f"https://127.0.0.1:{free_port()}/dns-query"]},  # nothing there: HTTP discovery
        },
        "endpoints": {fx["sid"]: node.url},
        "policy": {"https_only": False},
        "fallback_fix": {"lat": LAT, "lon": LON, "accuracy_m": 5.0},
        "period_s": 0.3,
        "timeout_s": 5.0,
    }  # fmt: skip
    root = tweb.site(tmp_path / "site", cfg)
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(tweb._Handler, directory=str(root)))
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{httpd.server_address[1]}/ar.html"
    try:
        with Browser() as b:
            b.open(args=["--use-fake-ui-for-media-stream", "--use-fake-device-for-media-stream"], viewport=(1280, 1000))
            b.goto(url)
            b.wait("window.__openflame?.ar?.ready === true", timeout=60)
            before = b.eval(BASELINE)
            b.eval(AR_VIO)
            b.click("#start")
            sid = fx["sid"]
            b.wait(f"(() => {{ const s = window.__openflame.ar; return s.selected === '{sid}' && "
                   f"(s.waypoints['{sid}'] || []).length === 1 && s.cycles >= 3; }})()", timeout=90)  # fmt: skip
            b.call("eval", js="() => new Promise((r) => setTimeout(r, 1000))")
            assert b.eval("() => window.__openflame.ar.errors") == []
            shown = b.eval("() => ({ now: document.getElementById('now').textContent, "
                           "discovery: document.getElementById('discovery').textContent, "
                           "log: document.getElementById('log').textContent })")  # fmt: skip
            assert f"\u2068{short('ar-org')}\u2069 (\u2068hostile.example\u2069)" in shown["now"], shown["now"]
            assert f"\u2717 \u2068{hostile('row-id')}\u2069: \u2068bad_records\u2069" in shown["discovery"], shown
            b.click("#stop")
            # The DoH resolver is down on purpose (its refused connection), and the SDK aborts the
            # fetches it has done with (a read past its cap) or that Stop cut: those errors only.
            got = check_page(b, url, before, ["row-id"], allow=("dns-query", "ERR_CONNECTION_REFUSED", "ERR_ABORTED"))
            assert short("ar-org") in got["text"]
            assert got["overlay"] is False
            b.screenshot(SHOTS / "hostile-ar-verifier.png", full_page=True)
    finally:
        httpd.shutdown()
        node.stop()
