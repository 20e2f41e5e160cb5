"""``openflame node update`` on the generated building, with a node serving the map meanwhile.

The lab of the demo building is scanned (posed, metric: tests/node/living.py); then its north
wall is re-papered and a panel stands in front of it. One real run, shared by the tests:

* a registry (``openflame registry serve``) and a node (``openflame node serve``) registered with
  it serve the lab's map; a client localizes continuously, alternating a view of the changed
  wall and a view of an unchanged wall;
* meanwhile ``openflame node update MAP --images DIR`` registers 14 photos of the changed lab;
  the node swaps the new version in and re-registers.

Then: no request failed or got a 5xx; every answer to a request sent after the node reported the
new version came from it (its map-version header) and the changed wall localizes on it; the
manifest's version went up; the changed views, which fail on the old map, localize within 5 cm /
1 deg on the new one; the unchanged views are as accurate as before; the old cameras did not move.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time

import httpx
import numpy as np
import pycolmap
import pytest

from openflame.common.processes import free_port
from openflame.node.bundle import MapBundle
from openflame.node.config import NodeSettings
from openflame.node.localizer import Localizer
from openflame.node.server import MAP_VERSION_HEADER
from openflame.node.versions import known_versions, resolve
from openflame.protocol.keys import SigningKey
from openflame.testbed import living
from openflame.testbed.onboarding import bearer, spec
from openflame.testbed.peers import TxtDnsServer
from openflame.testbed.processes import RegistryProcess

from .helpers import NodeProcess, wait_for

LAT, LON = 40.4433, -79.9436


def _png(img: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


class Client(threading.Thread):
    """Localizes the given views one after the other until stopped; records every answer."""

    def __init__(self, url: str, views) -> None:
        super().__init__(daemon=True)
        self.url, self.views = url, [(n, _png(img), T) for n, img, T in views]
        self.answers: list[dict] = []
        self.stop = threading.Event()

    def run(self) -> None:
        body = json.dumps({"intrinsics": living.INTRINSICS})
        with httpx.Client(timeout=120) as c:
            i = 0
            while not self.stop.is_set():
                name, data, T = self.views[i % len(self.views)]
                i += 1
                sent = time.time()
                try:
                    r = c.post(
                        self.url + "/v1/localize",
                        files={"image": (name, data, "image/png"), "request": (None, body)},
                    )
                    a = {"name": name, "sent": sent, "done": time.time(), "http": r.status_code, "T": T,
                         "version": r.headers.get(MAP_VERSION_HEADER), "body": r.json()}  # fmt: skip
                except (httpx.HTTPError, ValueError) as e:
                    a = {"name": name, "sent": sent, "done": time.time(), "http": None, "error": repr(e)}
                self.answers.append(a)


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    root = tmp_path_factory.mktemp("live")
    base = living.base_map()
    lab = living.copy_map(base, root / "lab")
    update_views = living.cached_views("update")
    changed, same = living.cached_views("changed"), living.cached_views("same")
    photos = living.write_images(root / "photos", update_views)
    before = {"changed": living.pose_errors(Localizer(MapBundle(lab), NodeSettings()), changed),
              "same": living.pose_errors(Localizer(MapBundle(lab), NodeSettings()), same)}  # fmt: skip

    dns = TxtDnsServer()
    reg = RegistryProcess(root / "reg", None, dns.address)
    reg.cli("init")
    org = reg.cli("org", "create", "cmu", "Carnegie Mellon")
    h = bearer(org["token"])
    reg.start()
    node = client = None
    try:
        with httpx.Client(base_url=reg.url, timeout=10) as c:
            ch = c.post("/v1/org/domains", json={"name": "cmu.edu", "method": "dns-01"}, headers=h).json()
            dns.records[ch["challenge"]["name"]] = [ch["challenge"]["value"]]
            assert c.post("/v1/org/domains/cmu.edu/verify", headers=h).json()["status"] == "verified"
            key = SigningKey.generate()
            r = c.post("/v1/org/node-keys", json={"public_hex": key.public_key.public_hex, "label": "lab"}, headers=h)
            assert r.status_code == 201, r.text
        key.save(root / "node.pem")
        port = free_port()
        cfg = {"node": {
            "map": str(lab), "service_id": "lab", "port": port, "map_watch_s": 0.5, "workers_threads": 2,
            "registration": {
                "registry_url": reg.url, "apex": reg.env["OPENFLAME_REGISTRY_APEX"], "key_file": str(root / "node.pem"),
                "name": "CMU lab", "endpoint_url": "https://vps.cmu.edu/",
                "coverage": spec("lab", "cmu.edu", lat=LAT, lon=LON)["coverage"], "timeout_s": 5.0,
            },
        }}  # fmt: skip
        (root / "node.json").write_text(json.dumps(cfg))
        node = NodeProcess(root / "node.json", port)
        wait_for(lambda: node.health()["registration"]["registered"], 90, "the node to register")
        manifest_before = httpx.get(f"{reg.url}/v1/manifests/lab").json()["signed"]
        client = Client(node.url, [changed[0], same[0], changed[2], same[2]])
        client.start()
        wait_for(lambda: len(client.answers) >= 4, 120, "four answers from version 1")
        t0 = time.perf_counter()
        cli = subprocess.run(
            [sys.executable, "-m", "openflame.cli", "node", "update", str(lab), "--images", str(photos),
             "--camera", "PINHOLE:" + ",".join(str(v) for v in living.CAMERA[1]), "--json"],
            capture_output=True, text=True, timeout=900, env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )  # fmt: skip
        update_s = time.perf_counter() - t0
        assert cli.returncode == 0, cli.stderr[-3000:]
        result = json.loads(cli.stdout)
        swapped = wait_for(lambda: node.health()["map"]["version"] == 2 and time.time(), 60, "the swap")
        n = len(client.answers)
        wait_for(lambda: len(client.answers) >= n + 6, 180, "six answers after the swap")
        client.stop.set()
        client.join(timeout=120)
        manifest_after = wait_for(
            lambda: (m := httpx.get(f"{reg.url}/v1/manifests/lab").json()["signed"])["version"]
            > manifest_before["version"] and m,
            30, "the next manifest version",
        )  # fmt: skip
        health = node.health()
    finally:
        if client is not None:
            client.stop.set()
        if node is not None:
            node.stop()
        reg.stop()
        dns.close()
    after = {"changed": living.pose_errors(Localizer(MapBundle(lab), NodeSettings()), changed),
             "same": living.pose_errors(Localizer(MapBundle(lab), NodeSettings()), same)}  # fmt: skip
    print(f"\nupdate: {update_s:.1f} s; before {before}; after {after}")
    return {
        "root": root, "base": base, "lab": lab, "result": result, "answers": client.answers, "swapped": swapped,
        "before": before, "after": after, "manifests": (manifest_before, manifest_after), "health": health,
    }  # fmt: skip


def test_no_request_failed_while_the_map_was_updated_and_swapped(live):
    answers = live["answers"]
    assert len(answers) >= 10
    bad = [a for a in answers if a["http"] != 200]
    assert not bad, bad[:3]
    statuses = {a["body"]["status"] for a in answers}
    assert "failed" in statuses and "ok" in statuses  # the changed wall on version 1, the rest
    assert not [a for a in answers if "internal error" in (a["body"].get("message") or "")]


def test_answers_after_the_swap_come_from_the_new_version(live):
    answers, swapped = live["answers"], live["swapped"]
    assert {a["version"] for a in answers if a["done"] < swapped - 5} == {"1"}
    later = [a for a in answers if a["sent"] > swapped]
    assert len(later) >= 6 and {a["version"] for a in later} == {"2"}
    # The changed wall, which version 1 cannot place, is placed by version 2 over HTTP.
    for a in later:
        assert a["body"]["status"] == "ok", a["body"]
        p = a["body"]["pose"]["position"]
        assert np.linalg.norm(np.array([p["x"], p["y"], p["z"]]) - a["T"][:3, 3]) < 0.05
    assert live["health"]["map"]["version"] == 2


def test_the_node_re_registered_and_the_manifest_version_went_up(live):
    before, after = live["manifests"]
    assert after["version"] > before["version"]
    assert after["map"] == before["map"]  # same frame, same scale, same anchor
    assert live["health"]["registration"]["registered"]


def test_changed_part_fails_on_the_old_map_and_localizes_after_the_update(live):
    for status, _, _ in live["before"]["changed"]:
        assert status in ("failed", "uncertain", "out_of_coverage")
    for status, m, deg in live["after"]["changed"]:
        assert status == "ok" and m < 0.05 and deg < 1.0, (status, m, deg)


def test_unchanged_part_is_as_accurate_as_before(live):
    for (s0, m0, d0), (s1, m1, d1) in zip(live["before"]["same"], live["after"]["same"], strict=True):
        assert s0 == s1 == "ok"
        assert m1 <= max(1.5 * m0, m0 + 0.005) and d1 <= max(1.5 * d0, d0 + 0.1), (m0, m1, d0, d1)


def test_the_frame_is_kept_and_old_cameras_do_not_move(live):
    lab, res = live["lab"], live["result"]
    assert resolve(lab).version == 2 and known_versions(lab) == [1, 2]
    assert res["registered"] == res["new_images"] == 14 and res["max_camera_shift"] < 1e-3
    old = pycolmap.Reconstruction(str(live["base"] / "reconstruction"))
    new = MapBundle(lab)
    assert new.meta.frame_id == "lab-scan" and new.meta.metric_scale and new.meta.version == 2
    worst = 0.0
    for img in old.images.values():
        other = new.rec.find_image_with_name(img.name)
        worst = max(worst, float(np.linalg.norm(other.projection_center() - img.projection_center())))
        R = img.cam_from_world().rotation.matrix().T @ other.cam_from_world().rotation.matrix()
        assert math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1))) < 1e-3
    assert worst < 1e-3
    # Version 1 is still there, untouched: a rollback is a pointer write.
    assert MapBundle(live["base"]).meta.version == 1 and (lab / "metadata.json").is_file()
