"""The WebXR example app (client-sdk/ts/examples/webxr) in an emulated immersive-ar session: headless
Chromium, the `iwer` runtime (a Meta Quest 3, mono) installed over its navigator.xr, the demo
federation (registry, CoreDNS with its DoH front, three nodes on the cached demo maps).

Along a scripted path (a slow loop in the lab), Chromium's fake camera plays the path rendered from
the demo building, each frame's number coded in its bottom rows; the harness
(client-sdk/ts/browser/xr-harness.js) reads the number each page frame and puts the headset at that
frame's pose, so an XR frame's viewer pose is the camera pose of the image the app grabs. The app
hands the SDK WebXR's matrices and XRFrame times as they are. It must select the lab's service,
stitch, and draw the lab's known waypoint in XR space within 20 px of its true projection
(the same view's matrices, the waypoint's true position in the XR space)."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import httpx
import numpy as np
import pytest

from openflame.protocol.access import issue_token
from openflame.protocol.keys import SigningKey
from openflame.protocol.pose import matrix_to_quat
from openflame.testbed import building as bld
from openflame.testbed.browser import CHROMIUM, Browser
from openflame.testbed.federation import geo_of
from tests import ts_sdk
from tests.fakecamera import CODE_BITS, CODE_ROWS, camera_args, frame_code, serve_site, walk, write_y4m
from tests.pagefed import page_federation

FPS, FRAMES = 10, 60
ISSUER = "https://id.xr-test.test"
ISSUER_KEY = SigningKey.generate()
GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # camera axes: OpenCV (y down, z forward) <-> OpenGL


@pytest.fixture(scope="module")
def fed(tmp_path_factory, building, demo_maps):
    if not CHROMIUM.is_file():
        pytest.fail("Debian's chromium is not installed (apt-get install chromium; .ci/run does)")
    ts_sdk.build()
    work = tmp_path_factory.mktemp("xr-fed")
    with page_federation(work, building, demo_maps, issuer=ISSUER, issuer_key=ISSUER_KEY) as f:
        yield f


def project(view: dict, p: np.ndarray) -> tuple[float, float]:
    """Where WebXR's view (column-major camera-to-space matrix, projection, viewport) shows ``p``."""
    M = np.array(view["matrix"]).reshape(4, 4).T
    P = np.array(view["projection"]).reshape(4, 4).T
    c = P @ np.linalg.inv(M) @ np.array([*p, 1.0])
    x, y, w, h = view["viewport"]
    return x + (c[0] / c[3] + 1) / 2 * w, y + (1 - c[1] / c[3]) / 2 * h


def test_webxr_example_in_an_emulated_immersive_ar_session(fed, building, tmp_path: Path):
    from openflame.testbed import web as tweb

    lab_sid, lab = fed.sids[0], building.rooms[0]
    T_M_B = np.linalg.inv(lab.T_B_M)
    # the known landmark: a waypoint 3 m ahead of the loop's centre, on the lab's node
    p_B = np.array([*(lab.centre + 3.0 * np.array([math.cos(0.3), math.sin(0.3)])), 1.2, 1.0])
    node = tweb.federation_config(fed)["endpoints"][lab_sid].rstrip("/")
    position = dict(zip("xyz", (T_M_B @ p_B)[:3].tolist(), strict=True))
    token = issue_token(ISSUER_KEY, lab_sid, issuer=ISSUER, scope="waypoints:write")
    r = httpx.post(
        f"{node}/v1/waypoints",
        json={"name": "Known mark", "tags": ["test"], "position": position},
        headers={"Authorization": f"Bearer {token}"},
    )
    assert r.status_code == 201, r.text
    known = r.json()["waypoint"]["id"]
    # the path: rendered, numbered in the bottom rows; its poses in an XR space of their own (a
    # rotation and an offset from the building's), as the headset's, in OpenGL camera axes
    poses = walk(lab, FRAMES)
    frames = []
    for i, T in enumerate(poses):
        img = building.render(T).copy()
        img[-CODE_ROWS:] = frame_code(i, bld.W)
        frames.append(img)
    video = tmp_path / "path.y4m"
    write_y4m(video, frames, FPS)
    c, s = math.cos(0.7), math.sin(0.7)
    T_X_B = np.array([[c, -s, 0, 2.0], [s, c, 0, -1.0], [0, 0, 1, 0.3], [0, 0, 0, 1]])
    gl = [T_X_B @ T @ GL_FROM_CV for T in poses]
    lat, lon = geo_of(np.array([*lab.centre, 0.0]))
    cfg = {
        **tweb.federation_config(fed),
        "fallback_fix": {"lat": lat, "lon": lon, "accuracy_m": 5.0},
        "period_s": 0.5,
        "timeout_s": 20.0,
        "intrinsics": {"model": "PINHOLE", "width": bld.W, "height": bld.H,
                       "params": [bld.FOCAL, bld.FOCAL, bld.W / 2, bld.H / 2]},
        "xr_width": bld.W,
        "xr_height": bld.H,
    }  # fmt: skip
    root = tweb.site(tmp_path / "site", cfg)
    shutil.copy(ts_sdk.TS / "dist" / "xr-harness.min.js", root / "xr-harness.js")
    (root / "xr-path.json").write_text(json.dumps({
        "code": {"bits": CODE_BITS, "rows": CODE_ROWS},
        "poses": [[T[:3, 3].tolist(), matrix_to_quat(T[:3, :3]).tolist()] for T in gl],
    }))  # fmt: skip
    page = (root / "index.html").read_text()
    (root / "index.html").write_text(
        page.replace(
            '<script type="module" src="./app.js">',
            '<script type="module" src="./xr-harness.js"></script>\n<script type="module" src="./app.js">',
        )
    )
    httpd = serve_site(root)
    try:
        with Browser() as b:
            b.open(
                args=camera_args(video, fed.doh_cert),
                viewport=(1280, 900),
            )  # fmt: skip
            b.goto(f"http://127.0.0.1:{httpd.server_address[1]}/index.html")
            b.wait("window.__openflame_result?.ready === true && window.__xr_harness?.ready === true", timeout=60)
            assert b.eval("() => window.__openflame_result.webxr_ar") is True, "iwer offers immersive-ar"
            b.click("#xr")
            b.wait(
                f"(() => {{ const s = window.__openflame_xr; return s && s.selected === '{lab_sid}' && "
                f"s.marks.some((m) => m.id === '{known}'); }})()",
                timeout=180,
            )
            st = b.eval("() => window.__openflame_xr")
            assert st["camera"] == "getUserMedia"  # iwer has no raw camera access
            # the known landmark's true position in the XR space, through the same view's matrices
            p_X = (T_X_B @ p_B)[:3]
            errs, views = [], []
            for _ in range(6):
                st = b.eval("() => window.__openflame_xr")
                mark = next((m for m in st["marks"] if m["id"] == known), None)
                if st["selected"] == lab_sid and mark is not None:
                    u, v = project(st["view"], p_X)
                    errs.append(math.hypot(mark["u"] - u, mark["v"] - v))
                    views.append(np.array(st["view"]["matrix"]).reshape(4, 4).T)
                b.call("eval", js="() => new Promise((r) => setTimeout(r, 400))")
            assert len(errs) >= 3 and max(errs) < 20.0, errs
            # the views moved along the scripted path: each is one of the path's poses (float32)
            dist = [min(np.abs(V - T).max() for T in gl) for V in views]
            assert max(dist) < 1e-4, dist
            assert len({tuple(np.round(V[:3, 3], 4)) for V in views}) >= 2, "the headset moved"
            h = b.eval("() => window.__xr_harness")
            assert h["decoded"] > 0 and h["rejected"] <= h["decoded"], h
            logs = b.call("text", selector="#log")
            assert "error" not in logs.lower(), logs
            print(f"WebXR (iwer): mark error {max(errs):.2f} px max over {len(errs)} samples; harness {h}")
    finally:
        httpd.shutdown()
