"""The TypeScript SDK in a real browser (Debian's Chromium, headless, driven by playwright-core)
against the demo federation: the page loads the bundled SDK, discovers the services through the
local DoH endpoint (TLS, the set-up's self-signed certificate pinned by its SPKI hash), verifies
their manifests (rollback store in IndexedDB), drops a manifest tampered with in the zone with
its reason, and sends a rendered frame to a real node: the pose is within 5 cm / 1° of ground
truth, and the console shows no error."""

from __future__ import annotations

import base64
import functools
import hashlib
import json
import math
import re
import shutil
import subprocess
import threading
import time
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from openflame.dns.tlscert import spki_sha256_b64
from openflame.protocol import dnssd
from openflame.protocol.canonical import canonical_bytes
from openflame.testbed import building as bld
from openflame.testbed.federation import APEX, DEMO_NODE_ENV, LocalFederation, dns_query, geo_of
from tests import ts_sdk

CHROMIUM = Path("/usr/bin/chromium")


class _Quiet(SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:
        pass


def serve_dir(root: Path) -> tuple[ThreadingHTTPServer, str]:
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_Quiet, directory=str(root)))
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    return httpd, f"http://127.0.0.1:{httpd.server_address[1]}"


def tamper_in_zone(fed: LocalFederation, sid: str, web: Path, base_url: str) -> None:
    """Point ``sid``'s TXT at a copy of its manifest whose signed body was changed (the signature
    kept), with the copy's own digest: what an attacker who controls the zone could publish."""
    doc = fed.api.get(f"/v1/manifests/{sid}").content
    env = json.loads(doc)
    env["signed"]["organization"]["name"] = "Mallory's copy"
    bad = canonical_bytes(env)
    (web / "tampered.json").write_bytes(bad)
    digest = hashlib.sha256(bad).hexdigest()
    path = fed.zone_dir / f"db.{dnssd.SERVICE_TYPE}.{APEX}"
    text = path.read_text()
    serial = int(re.search(r"^; serial: (\d+)$", text, re.M).group(1))
    lines = []
    for line in text.splitlines():
        if line.startswith(f"{sid}.") and " TXT " in line:
            line = re.sub(r'"url=[^"]*"', f'"url={base_url}/tampered.json"', line)
            line = re.sub(r'"sha256=[0-9a-f]{64}"', f'"sha256={digest}"', line)
        elif " SOA " in line:
            line = line.replace(f" {serial} ", f" {serial + 1} ", 1)
        lines.append(line)
    text = "\n".join(lines).replace(f"; serial: {serial}", f"; serial: {serial + 1}") + "\n"
    path.write_text(text)
    name = dnssd.instance_name(sid, APEX) + "."
    end = time.time() + 15
    while time.time() < end:  # CoreDNS checks the serial every second
        r = dns_query(fed.dns_port, name, "TXT")
        if any(f"sha256={digest}".encode() in s for rrset in r.answer for rr in rrset for s in rr.strings):
            return
        time.sleep(0.1)
    raise AssertionError("the tampered TXT did not reach DNS")


def test_browser_discovers_verifies_and_localizes(tmp_path, building, demo_maps):
    if not CHROMIUM.is_file():
        pytest.fail("Debian's chromium is not installed (apt-get install chromium; .ci/run does)")
    dist = ts_sdk.build()
    fed = LocalFederation(tmp_path / "fed", DEMO_NODE_ENV, doh=True).start()
    httpd = None
    try:
        sids = [fed.add_room(room, demo_maps[room.name]) for room in building.rooms]
        for sid, room in zip(sids, building.rooms, strict=True):
            fed.wait_published(sid, room)
        lab, museum = building.rooms[0], sids[1]
        web = tmp_path / "web"
        web.mkdir()
        shutil.copy(dist / "openflame.min.js", web)
        shutil.copy(ts_sdk.TS / "browser" / "e2e.html", web)
        httpd, base = serve_dir(web)
        tamper_in_zone(fed, museum, web, base)
        # A rendered frame in the lab and its ground truth in the lab's map (camera-to-map, OpenCV axes).
        T_B_C = bld.camera_pose(np.array([*lab.centre, 1.5]), 0.3)
        gt = np.linalg.inv(lab.T_B_M) @ T_B_C
        rgb = building.render(T_B_C)
        _ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])
        lat, lon = geo_of(np.array([15.0, 1.25, 0.0]))  # the corridor: a 30 m fix meets all three rooms
        scenario = {
            "config": {
                "registries": [{"apex": APEX, "keys": fed.keyset, "discovery_url": f"{fed.registry_url}/v1/discover"}],
                "resolver": {"doh": [fed.doh_url], "timeout_s": 5.0},
            },
            "lat": lat, "lon": lon, "radius_m": 30.0,
            "localize": {
                "service_id": sids[0], "jpeg_b64": base64.b64encode(jpg.tobytes()).decode(),
                "intrinsics": {"model": "PINHOLE", "width": bld.W, "height": bld.H,
                               "params": [bld.FOCAL, bld.FOCAL, bld.W / 2, bld.H / 2]},
                "vio_pose": np.eye(4).reshape(-1).tolist(),
            },
        }  # fmt: skip
        (web / "scenario.json").write_text(json.dumps(scenario))
        run = subprocess.run(
            ["node", "scripts/browser.mjs", "--url", f"{base}/e2e.html", "--spki", spki_sha256_b64(fed.doh_cert),
             "--timeout", "240"],
            cwd=ts_sdk.TS, capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
        out = json.loads(run.stdout.strip().splitlines()[-1])
        res = out["result"]
        assert "error" not in res, res
        errors = [m for m in out["console"] if m["type"] in ("error", "pageerror", "requestfailed")]
        assert errors == [], errors
        # Discovery through DoH: the lab and the office verified; the museum's tampered manifest dropped.
        assert res["methods"] == {APEX: "dns"}
        assert res["services"] == sorted([sids[0], sids[2]]), res
        dropped = {d["name"]: d["reason"] for d in res["dropped"]}
        assert dropped.get(museum) == "bad_signature", res["dropped"]
        assert res["dns_sent"] > 0 and res["warm_dns_sent"] == 0  # the second discovery came from the cache
        # The session's cycle sent the frame to the lab's node, which answered within 5 cm / 1°.
        assert sids[0] in res["sent_to"] and museum not in res["sent_to"]
        assert res["reply"]["ok"] and res["reply"]["geopose"], res["reply"]
        R, t = np.array(res["pose"]["R"]).reshape(3, 3), np.array(res["pose"]["t"])
        assert res["pose"]["axes"] == "opencv"
        err_m = float(np.linalg.norm(t - gt[:3, 3]))
        err_deg = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R.T @ gt[:3, :3]) - 1) / 2))))
        assert err_m < 0.05 and err_deg < 1.0, (err_m, err_deg)
        print(
            f"browser {out['browser']}: webcrypto ed25519 {res['webcrypto_ed25519']}, "
            f"discovery {res['discovery_ms']:.1f} ms cold / {res['warm_discovery_ms']:.1f} ms warm, "
            f"pose error {err_m * 100:.2f} cm / {err_deg:.3f} deg, "
            f"dropped {dropped}, events {res['events']}"
        )
        # The registry and the node answered the page's cross-origin requests (CORS), DoH too.
        r = httpx.get(f"{fed.registry_url}/v1/discover", params={"lat": lat, "lon": lon}, headers={"Origin": base})
        assert r.headers["access-control-allow-origin"] == "*"
    finally:
        if httpd is not None:
            httpd.shutdown()
        fed.stop()
