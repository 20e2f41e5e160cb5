"""The Scan API (docs/node-guide.md "The Scan page") without a browser: frames rendered from the
generated building along a walk, uploaded as the Scan page uploads them (one request per frame,
WebXR's camera-to-world pose with OpenGL camera axes, row-major), give a map that localizes
rendered queries; the caps answer 413 and leave nothing half-written; every route wants a write
token; a re-sent index replaces its frame. (The page itself: tests/web/test_scan_page.py.)"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from openflame.node.bundle import MapBundle
from openflame.node.config import NodeSettings
from openflame.node.localizer import Localizer
from openflame.node.server import create_app
from openflame.protocol.localization import LocalizationRequest
from openflame.protocol.pose import RigidPose

from . import capture_apps as ca
from .conftest import rotation_error_deg
from .helpers import ISSUER, KEY, StubLocalizer, bearer, frame_header, jpeg


def make(tmp_path: Path, **scan) -> TestClient:
    s = NodeSettings(
        service_id="lab", web={"enabled": False},
        access={"issuer_keys": [KEY.public_key.public_hex], "issuer": ISSUER},
        scan={"dir": str(tmp_path / "scans"), "conf": "sift", **scan},
    )  # fmt: skip
    return TestClient(create_app(s, localizer=StubLocalizer(tmp_path / "map")))  # type: ignore[arg-type]


def put(c: TestClient, sid: str, i: int, body: bytes, header: str, auth=None):
    return c.put(
        f"/v1/scans/{sid}/frames/{i}", content=body,
        headers={**(bearer() if auth is None else auth), "Content-Type": "image/jpeg", "X-OpenFLAME-Frame": header},
    )  # fmt: skip


@pytest.fixture(scope="module")
def scene():
    T_ab = ca.T_A_B()  # the phone's XR world: a rotation and an offset from the building's
    return {
        "T_ab": T_ab,
        "map": ca.shots(ca.path_poses(16)),
        "queries": ca.shots(ca.path_poses(3, radius=0.8, phase=0.37, seed=9)),
    }


def wait_build(c: TestClient, sid: str, timeout: float = 300) -> dict:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        job = c.get(f"/v1/scans/{sid}", headers=bearer()).json()["job"]
        if job["state"] in ("done", "failed"):
            return job
        time.sleep(0.5)
    raise AssertionError("the build did not finish")


def test_uploaded_scan_builds_a_map_that_localizes(tmp_path: Path, scene):
    T_ab = scene["T_ab"]
    with make(tmp_path) as c:
        r = c.post("/v1/scans", headers=bearer())
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        shots = scene["map"]
        for i, s in enumerate(shots):
            r = put(c, sid, i, jpeg(s.image), frame_header(T_ab @ s.T_B_C))
            assert r.status_code == 200, r.text
        # a retry of an index the node holds replaces it: still one frame per index
        r = put(c, sid, 3, jpeg(shots[3].image), frame_header(T_ab @ shots[3].T_B_C))
        assert r.json()["frames"] == len(shots)
        st = c.get(f"/v1/scans/{sid}", headers=bearer()).json()
        assert st["frames"] == list(range(len(shots))) and st["job"]["state"] == "recording"
        gps = {"fixes": [{"t": 1.0, "lat": 40.44, "lon": -79.94, "accuracy_m": 8.0}]}
        assert c.put(f"/v1/scans/{sid}/gps", json=gps, headers=bearer()).json() == {"gps_fixes": 1}
        r = c.post(f"/v1/scans/{sid}/build", headers=bearer())
        assert r.status_code == 202, r.text
        assert c.post(f"/v1/scans/{sid}/build", headers=bearer()).status_code == 409  # one build at a time
        job = wait_build(c, sid)
        assert job["state"] == "done", job
        # a built scan takes no more frames
        assert put(c, sid, 0, jpeg(shots[0].image), frame_header(T_ab @ shots[0].T_B_C)).status_code == 409
    out = Path(job["map"])
    assert out == tmp_path / "scans" / sid / "map" and not (tmp_path / "map").exists()  # the served map untouched
    bundle = MapBundle(out)
    assert bundle.meta.metric_scale and bundle.meta.source == "posed"
    loc = Localizer(bundle, NodeSettings())
    k = {"model": "PINHOLE", "width": ca.W, "height": ca.H, "params": [ca.F, ca.F, ca.CX, ca.CY]}
    errs = []
    for q in scene["queries"]:
        res = loc.localize(q.image, LocalizationRequest.model_validate({"intrinsics": k}))
        assert res.status == "ok", res
        p = RigidPose.from_wire(res.pose)
        truth = T_ab @ q.T_B_C  # the query's pose in the phone's XR world, OpenCV axes
        errs.append((float(np.linalg.norm(p.t - truth[:3, 3])), rotation_error_deg(p.R, truth[:3, :3])))
    e = np.array(errs)
    print(
        f"\nscan map: {bundle.meta.num_images} images, {bundle.meta.num_points3D} points; "
        f"query errors (m, deg) {e.round(4).tolist()}"
    )
    assert e[:, 0].max() <= 0.05 and e[:, 1].max() <= 1.0


def test_opencv_axes_instead_of_webxr_axes_give_a_wrong_map(tmp_path: Path, scene):
    """The same upload with the camera axes left in OpenCV's convention: the map does not agree."""
    T_ab = scene["T_ab"]
    with make(tmp_path) as c:
        sid = c.post("/v1/scans", headers=bearer()).json()["id"]
        for i, s in enumerate(scene["map"][:8]):
            assert put(c, sid, i, jpeg(s.image), frame_header(T_ab @ s.T_B_C, flip=True)).status_code == 200
        assert c.post(f"/v1/scans/{sid}/build", headers=bearer()).status_code == 202
        job = wait_build(c, sid)
    if job["state"] == "failed":
        return
    bundle = MapBundle(Path(job["map"]))
    loc = Localizer(bundle, NodeSettings())
    k = {"model": "PINHOLE", "width": ca.W, "height": ca.H, "params": [ca.F, ca.F, ca.CX, ca.CY]}
    q = scene["queries"][0]
    res = loc.localize(q.image, LocalizationRequest.model_validate({"intrinsics": k}))
    if res.status == "ok":
        p = RigidPose.from_wire(res.pose)
        truth = T_ab @ q.T_B_C
        assert np.linalg.norm(p.t - truth[:3, 3]) > 0.05 or rotation_error_deg(p.R, truth[:3, :3]) > 1.0


def test_caps_refuse_with_413_and_leave_nothing(tmp_path: Path, scene):
    s0 = scene["map"][0]
    img = jpeg(s0.image)
    hdr = frame_header(scene["T_ab"] @ s0.T_B_C)
    with make(tmp_path, max_frames=3, max_frame_bytes=len(img) + 10, max_scan_bytes=2 * len(img) + 5, max_scans=2) as c:
        sid = c.post("/v1/scans", headers=bearer()).json()["id"]
        d = tmp_path / "scans" / sid

        def files() -> list[str]:
            return sorted(str(p.relative_to(d)) for p in d.rglob("*") if p.is_file())

        before = files()
        big = img + b"\0" * 64  # past max_frame_bytes
        r = put(c, sid, 0, big, hdr)
        assert r.status_code == 413 and r.json()["error"] == "too_large", r.text
        assert put(c, sid, 3, img, hdr).status_code == 413  # index past max_frames
        assert put(c, sid, 10**9, img, hdr).status_code == 413
        assert put(c, sid, -1, img, hdr).status_code in (413, 422)
        assert files() == before
        assert put(c, sid, 0, img, hdr).status_code == 200
        assert put(c, sid, 1, img, hdr).status_code == 200
        r = put(c, sid, 2, img, hdr)  # past max_scan_bytes
        assert r.status_code == 413 and r.json()["error"] == "scan_too_large", r.text
        assert c.get(f"/v1/scans/{sid}", headers=bearer()).json()["frames"] == [0, 1]
        assert not any(".tmp" in f for f in files()) and "images/00002.jpg" not in files()
        # a cut-down body, another size than the header's, no header, not a JPEG: 422, nothing kept
        assert put(c, sid, 2, img[: len(img) // 2], hdr).status_code == 422
        assert put(c, sid, 2, jpeg(cv2.resize(s0.image, (160, 120))), hdr).status_code == 422
        assert put(c, sid, 2, b"GIF89a" + b"\0" * 100, hdr).status_code == 422
        assert put(c, sid, 2, img, "{").status_code == 422
        bad_pose = json.loads(hdr)
        bad_pose["transform_matrix"][0][0] = math.nan
        assert put(c, sid, 2, img, json.dumps(bad_pose)).status_code == 422
        bad_pose["transform_matrix"] = (2 * np.eye(4)).tolist()
        assert put(c, sid, 2, img, json.dumps(bad_pose)).status_code == 422
        assert c.get(f"/v1/scans/{sid}", headers=bearer()).json()["frames"] == [0, 1]
        assert c.put(f"/v1/scans/{sid}/gps", content=b"[" * 2_000_000, headers=bearer()).status_code == 413
        assert c.post("/v1/scans", headers=bearer()).status_code == 201
        assert c.post("/v1/scans", headers=bearer()).status_code == 409  # max_scans
        assert c.get("/v1/scans/../../etc", headers=bearer()).status_code == 404
        assert c.get("/v1/scans/0123456789abcdef", headers=bearer()).status_code == 404


def test_every_route_wants_a_write_token(tmp_path: Path, scene):
    with make(tmp_path) as c:
        assert c.post("/v1/scans").status_code == 401
        assert c.post("/v1/scans", headers=bearer(scope="waypoints:read")).status_code == 403
        sid = c.post("/v1/scans", headers=bearer()).json()["id"]
        s0 = scene["map"][0]
        assert put(c, sid, 0, jpeg(s0.image), frame_header(s0.T_B_C), auth={}).status_code == 401
        assert c.get(f"/v1/scans/{sid}").status_code == 401
        assert c.post(f"/v1/scans/{sid}/build").status_code == 401
        assert c.post(f"/v1/scans/{sid}/build", headers=bearer()).status_code == 409  # no frames yet
