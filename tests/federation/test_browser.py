"""The TypeScript SDK in a real browser (Debian's Chromium, headless, driven by playwright-core)
against the demo federation: the page loads the bundled SDK, discovers the services through the
local DoH endpoint (TLS, the set-up's self-signed certificate pinned by its SPKI hash), verifies
their manifests (rollback store in IndexedDB), drops a manifest tampered with in the zone with
its reason, gives the Python SDK's verdict on every case of the manifest rejection matrix, and
sends a rendered frame to a real node: the pose is within 5 cm / 1° of ground truth, and the
console shows no error."""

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
from tests.conftest import VECTORS
from tests.federation.zonetamper import rewrite_zones

CHROMIUM = Path("/usr/bin/chromium")


class _Quiet(SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:
        pass


def serve_dir(root: Path) -> tuple[ThreadingHTTPServer, str]:
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_Quiet, directory=str(root)))
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    return httpd, f"http://127.0.0.1:{httpd.server_address[1]}"


def tamper_in_zone(fed: LocalFederation, changes: dict[str, tuple[str | None, str]]) -> None:
    """Rewrite services' TXT records in the zone, as an attacker who controls it: ``sid -> (url,
    sha256)``, ``url`` None to keep the registry's."""

    def edit(line: str) -> str:
        sid = line.split(".", 1)[0]
        if sid in changes and " TXT " in line:
            url, digest = changes[sid]
            if url is not None:
                line = re.sub(r'"url=[^"]*"', f'"url={url}"', line)
            line = re.sub(r'"sha256=[0-9a-f]{64}"', f'"sha256={digest}"', line)
        return line

    assert rewrite_zones(fed.zone_dir, edit), "no zone file holds the services' TXT records"
    end = time.time() + 15
    while time.time() < end:  # CoreDNS checks the serial every second
        seen = []
        for sid, (_, digest) in changes.items():
            r = dns_query(fed.dns_port, dnssd.instance_name(sid, APEX) + ".", "TXT")
            seen.append(any(f"sha256={digest}".encode() in x for rrset in r.answer for rr in rrset for x in rr.strings))
        if all(seen):
            return
        time.sleep(0.1)
    raise AssertionError("the tampered TXT records did not reach DNS")


def tampered_copy(fed: LocalFederation, sid: str) -> bytes:
    """The registry's manifest of ``sid`` with its signed body changed (the signature kept)."""
    env = json.loads(fed.api.get(f"/v1/manifests/{sid}").content)
    env["signed"]["organization"]["name"] = "Mallory's copy"
    return canonical_bytes(env)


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
        lab, museum, office = building.rooms[0], sids[1], sids[2]
        web = tmp_path / "web"
        web.mkdir()
        shutil.copy(dist / "openflame.min.js", web)
        shutil.copy(ts_sdk.TS / "browser" / "e2e.html", web)
        httpd, base = serve_dir(web)
        # Two attacks on the zone: the museum's TXT points at a tampered copy elsewhere (with its
        # digest), the office's TXT vouches for a tampered copy's digest at the registry's URL.
        bad = {sid: tampered_copy(fed, sid) for sid in (museum, office)}
        (web / "tampered.json").write_bytes(bad[museum])
        tamper_in_zone(fed, {
            museum: (f"{base}/tampered.json", hashlib.sha256(bad[museum]).hexdigest()),
            office: (None, hashlib.sha256(bad[office]).hexdigest()),
        })  # fmt: skip
        # A rendered frame in the lab and its ground truth in the lab's map (camera-to-map, OpenCV axes).
        T_B_C = bld.camera_pose(np.array([*lab.centre, 1.5]), 0.3)
        gt = np.linalg.inv(lab.T_B_M) @ T_B_C
        rgb = building.render(T_B_C)
        _ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])
        lat, lon = geo_of(np.array([15.0, 1.25, 0.0]))  # the corridor: a 30 m fix meets all three rooms
        scenario = {
            "config": {
                "registries": [{"apex": APEX, "keys": fed.keyset, "url": fed.registry_url,
                                "discovery_url": f"{fed.registry_url}/v1/discover"}],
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
        checks = json.loads((VECTORS / "client_checks.json").read_text())
        scenario["matrix"] = {"now": checks["now"], "cases": checks["manifests"]}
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
        # Seen once, in a CI rehearsal under heavy load (not reproduced alone): Chromium reported the
        # localization's fetch as ERR_ABORTED although the cycle's answer came back. It is allowed
        # only when the answer below is right, and printed.
        aborted = [m for m in errors if m["type"] == "requestfailed" and "/v1/localize" in m["text"]
                   and "ERR_ABORTED" in m["text"]]  # fmt: skip
        assert [m for m in errors if m not in aborted] == [], errors
        assert not aborted or (res.get("reply") or {}).get("ok"), (aborted, res.get("reply"))
        if aborted:
            print(f"chromium reported {aborted} beside an ok answer")
        # The whole manifest rejection matrix gives the Python SDK's verdicts in the browser too.
        assert res["matrix"] == {c["name"]: c["result"] for c in checks["manifests"]}
        # Discovery through DoH: the lab verified; the tampered records dropped with their reasons
        # (the copy elsewhere is never fetched: manifests come only from the pinned registry).
        assert res["methods"] == {APEX: "dns"}
        assert res["services"] == [sids[0]], res
        dropped = {d["name"]: d["reason"] for d in res["dropped"]}
        assert dropped.get(museum) == "bad_records", res["dropped"]
        assert "not under the pinned registry" in next(d["message"] for d in res["dropped"] if d["name"] == museum)
        assert dropped.get(office) == "digest_mismatch", res["dropped"]
        assert res["dns_sent"] > 0 and res["warm_dns_sent"] == 0  # the second discovery came from the cache
        # The session's cycle sent the frame to the lab's node, which answered within 5 cm / 1°.
        assert res["sent_to"] == [sids[0]]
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
