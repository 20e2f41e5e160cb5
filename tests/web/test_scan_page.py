"""The node's Scan page (/scan, docs/node-guide.md "The Scan page") on an emulated phone: headless
Chromium with the `iwer` WebXR runtime (client-sdk/ts/browser/xr-harness.js, as
tests/client/test_webxr_iwer.py uses it) and Chromium's fake camera playing a walk through the
generated building's lab, each frame's number coded in its bottom rows so the harness puts the
headset at that frame's pose (in a y-up XR world of its own, OpenGL camera axes) and field of
view. The page records frames with their viewer poses and intrinsics from the projection matrix,
uploads them to the node one by one, asks for the build and polls it; the map the node builds
localizes rendered queries."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from openflame.node.bundle import MapBundle
from openflame.node.config import NodeSettings
from openflame.node.localizer import Localizer
from openflame.node.server import create_app
from openflame.protocol.localization import LocalizationRequest
from openflame.protocol.pose import RigidPose, matrix_to_quat
from openflame.testbed.browser import Browser
from openflame.testbed.building import Building, raycast
from tests import ts_sdk
from tests.fakecamera import CODE_BITS, CODE_ROWS, frame_code, write_y4m
from tests.node import capture_apps as ca
from tests.node.conftest import rotation_error_deg
from tests.node.helpers import ISSUER, KEY, StubLocalizer, bearer

from .helpers import Served

FPS, FRAMES = 2, 16
W, H, F = ca.W, ca.H, ca.F
K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])  # the camera iwer's symmetric projection gives
GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])



def render(b: Building, T: np.ndarray) -> np.ndarray:
    return raycast([(q.origin, q.a, q.b, q.texture) for q in b.quads], T, K, (W, H))


@pytest.fixture(scope="module")
def site(web_build: Path, tmp_path_factory):
    """The built pages, the Scan page with the harness loaded before it, and the path."""
    root = tmp_path_factory.mktemp("scan-site")
    web = root / "web"
    shutil.copytree(web_build, web)
    harness = (ts_sdk.TS / "dist" / "xr-harness.min.js").read_text()
    assert "./xr-path.json" in harness
    (web / "node" / "xr-harness.js").write_text(harness.replace("./xr-path.json", "/web/xr-path.json"))
    page = (web / "node" / "scan.html").read_text()
    tag = '<script type="module" src="/web/scan.js">'
    assert tag in page
    (web / "node" / "scan.html").write_text(
        page.replace(tag, f'<script type="module" src="/web/xr-harness.js"></script>\n{tag}')
    )
    b = Building()
    poses = ca.path_poses(FRAMES)

    def frames():
        for i, T in enumerate(poses):
            img = render(b, T).copy()
            img[-CODE_ROWS:] = frame_code(i, W)
            yield img

    write_y4m(root / "path.y4m", frames(), FPS)
    T_X_B = ca.T_A_B()  # the phone's XR world: y up, rotated and offset from the building's
    gl = [T_X_B @ T @ GL_FROM_CV for T in poses]
    (web / "node" / "xr-path.json").write_text(json.dumps({
        "code": {"bits": CODE_BITS, "rows": CODE_ROWS}, "fovy": 2 * math.atan(H / 2 / F),
        "poses": [[T[:3, 3].tolist(), matrix_to_quat(T[:3, :3]).tolist()] for T in gl],
    }))  # fmt: skip
    return {"root": root, "web": web, "video": root / "path.y4m", "gl": gl, "T_X_B": T_X_B, "building": b}


def test_scan_page_records_uploads_and_the_node_builds_a_map(site, tmp_path: Path):
    s = NodeSettings(
        service_id="lab", access={"issuer_keys": [KEY.public_key.public_hex], "issuer": ISSUER},
        web={"assets_dir": str(site["web"])}, scan={"dir": str(tmp_path / "scans"), "conf": "sift", "max_frames": 60},
    )  # fmt: skip
    srv = Served(create_app(s, localizer=StubLocalizer(tmp_path / "map")))  # type: ignore[arg-type]
    try:
        with Browser() as br:
            br.open(
                args=["--use-fake-ui-for-media-stream", "--use-fake-device-for-media-stream",
                      f"--use-file-for-fake-video-capture={site['video']}"],
                viewport=(800, 900),
            )  # fmt: skip
            br.goto(f"{srv.url}/scan")
            br.wait("window.__xr_harness?.ready === true", timeout=60)
            br.fill("#token", bearer()["Authorization"].removeprefix("Bearer "))
            br.call("eval", js="() => document.getElementById('token').dispatchEvent(new Event('change'))")
            br.click("#start")
            # the page keeps about every other frame of the 2 fps video: two loops of the walk cover it
            br.wait(
                f"(window.__openflame?.scan?.taken ?? 0) >= {2 * FRAMES} || !!window.__openflame?.scan?.error",
                timeout=180,
            )
            st = br.eval("() => window.__openflame.scan")
            assert st["error"] is None and st["camera"] == "getUserMedia", st
            # (iwer's emulator canvas lies over the page once the session runs: the button pressed by script)
            br.call("eval", js="() => document.getElementById('stop').click()")
            br.wait("['done', 'failed'].includes(window.__openflame.scan.state)", timeout=300)
            st = br.eval("() => window.__openflame.scan")
            status = br.call("text", selector="#status")
            print(f"\nScan page: {st}; status {status!r}")
            assert st["state"] == "done", (st, status)
            assert "map built" in status
            problems = br.problems()
            assert not any(problems.values()), problems
    finally:
        srv.stop()
    sid = st["scan"]
    d = tmp_path / "scans" / sid
    # what the page uploaded: each frame's pose one of the path's (float32), the intrinsics the camera's
    tf = json.loads((d / "transforms.json").read_text())
    assert len(tf["frames"]) == st["taken"] >= FRAMES
    for fr in tf["frames"]:
        T = np.array(fr["transform_matrix"])
        assert min(np.abs(T - G).max() for G in site["gl"]) < 1e-4
        assert (fr["w"], fr["h"]) == (W, H)
        assert fr["fl_x"] == pytest.approx(F, rel=1e-4) and fr["fl_y"] == pytest.approx(F, rel=1e-4)
        assert (fr["cx"], fr["cy"]) == pytest.approx((W / 2, H / 2), abs=1e-3)
    bundle = MapBundle(d / "map")
    assert bundle.meta.metric_scale and bundle.meta.source == "posed"
    loc = Localizer(bundle, NodeSettings())
    k = {"model": "PINHOLE", "width": W, "height": H, "params": [F, F, W / 2, H / 2]}
    errs = []
    for T in ca.path_poses(3, radius=0.8, phase=0.37, seed=9):
        res = loc.localize(render(site["building"], T), LocalizationRequest.model_validate({"intrinsics": k}))
        assert res.status == "ok", res
        p = RigidPose.from_wire(res.pose)
        truth = site["T_X_B"] @ T  # the query in the phone's XR world, OpenCV axes
        errs.append((float(np.linalg.norm(p.t - truth[:3, 3])), rotation_error_deg(p.R, truth[:3, :3])))
    e = np.array(errs)
    print(
        f"scan page map: {bundle.meta.num_images} images, {bundle.meta.num_points3D} points; "
        f"errors (m, deg) {e.round(4).tolist()}"
    )
    assert e[:, 0].max() <= 0.05 and e[:, 1].max() <= 1.0
