"""Content anchored to a landmark, in the AR verifier, before and after a re-scan replaced the map,
in Debian's Chromium with its fake camera (tests/fakecamera.py).

The lab's node serves the lab map (openflame.testbed.living's 18-view scan, copied from the shared
cache) with two landmarks in its waypoints file: the exit sign the app's content is anchored to
and another sign beside it. The verifier (client-sdk/ts/web/ar/) is configured with one piece of
content, ``{"landmark": "exit-sign"}``, and plays a walk rendered from the building; it places the
content through the SDK's ``waypoints.resolveLandmark`` (the selected service, its frame graph).
Then ``openflame node align RESCAN --to LAB --replace`` (the re-scan of the lab in a random frame
without metric scale, the same cached map tests/node/test_align.py aligns) makes the re-scan the
next version of the same service while the verifier runs; the node swaps it in. Before and after:
the content's drawn pixel lies within ``TOLERANCE_PX`` of the landmark's true projection (the
frame's ground-truth camera), after the swap only in frames drawn once the answers come from map
version 2 and the landmarks were fetched again for it. The content lies farther than that from
the other sign's projection in every frame checked: anchored to the wrong landmark, the test
fails."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from openflame.testbed import building as bld
from openflame.testbed import living
from openflame.testbed.browser import Browser
from openflame.testbed.federation import DEMO_NODE_ENV, LocalFederation, geo_of
from tests.fakecamera import CODE_BITS, CODE_ROWS, camera_args, frame_code, serve_site, walk, write_y4m
from tests.web.conftest import SHOTS
from tests.web.helpers import assert_clean

TOLERANCE_PX = 20.0  # as the verifier's waypoint test: the camera image is 640 px wide
FPS, FRAMES = 10, 60


def _landmarks(room: bld.Room) -> dict[str, tuple[str, np.ndarray]]:
    """The exit sign 3 m ahead of the walk's centre and another sign 12 degrees beside it (map frame)."""
    T_M_B = np.linalg.inv(room.T_B_M)
    out = {}
    for k, kind, a, z in (("exit-sign", "exit", 0.3, 1.2), ("other-sign", "custom", 0.09, 1.6)):
        p_B = np.array([*(room.centre + 3.0 * np.array([math.cos(a), math.sin(a)])), z, 1.0])
        out[k] = (kind, (T_M_B @ p_B)[:3])
    return out


@pytest.fixture
def lab_node(tmp_path, building, web_build):
    from openflame.node.waypoints import default_path

    room = building.rooms[0]
    lab = living.copy_map(living.base_map(), tmp_path / "lab")
    rescan = living.copy_map(living.rescan_map(), tmp_path / "rescan")
    frame_id = json.loads((lab / "metadata.json").read_text())["frame_id"]
    marks = _landmarks(room)
    default_path(lab).write_text(json.dumps(living.landmark_document(frame_id, marks)))
    f = LocalFederation(tmp_path / "fed", DEMO_NODE_ENV, doh=True).start()
    try:
        sid = f.add_room(room, lab, node_settings={"map_watch_s": 0.5, "web": {"assets_dir": str(web_build)}})
        f.wait_published(sid, room)
        yield {"fed": f, "sid": sid, "room": room, "lab": lab, "rescan": rescan, "marks": marks}
    finally:
        f.stop()


def _errors(b: Browser, sid: str, poses, T_M_B, marks, version: int | None, n: int) -> list[tuple[float, float]]:
    """(content's distance to the exit sign's true projection, to the other sign's) over ``n``
    overlays of service ``sid``; with ``version``, only overlays drawn once the answers and the
    landmarks are of that map version."""
    out: list[tuple[float, float]] = []
    deadline = time.time() + 120
    while len(out) < n:
        o = b.eval("() => window.__openflame.ar.overlay")
        assert time.time() < deadline, f"only {len(out)} overlays with the content; the last: {o}"
        b.call("eval", js="() => new Promise((r) => setTimeout(r, 250))")
        if o is None or o["frame"] is None or o["service"] != sid or not o["content"]:
            continue
        if version is not None and (o["map_version"] != version or o["landmarks_version"] != version):
            continue
        c = next(c for c in o["content"] if c["id"] == "exit-content")
        T_C_M = np.linalg.inv(T_M_B @ poses[o["frame"]])
        d = []
        for k in ("exit-sign", "other-sign"):
            x, y, z = (T_C_M @ np.array([*marks[k][1], 1.0]))[:3]
            u, v = bld.FOCAL * x / z + bld.W / 2, bld.FOCAL * y / z + bld.H / 2
            d.append(math.hypot(c["u"] - u, c["v"] - v))
        out.append((d[0], d[1]))
    return out


def test_content_on_a_landmark_stays_in_place_when_a_rescan_replaces_the_map(lab_node, building, tmp_path: Path):
    from openflame.testbed import web as tweb

    f, sid, room = lab_node["fed"], lab_node["sid"], lab_node["room"]
    base = f"http://127.0.0.1:{f.nodes[sid]['port']}"
    T_M_B = np.linalg.inv(room.T_B_M)
    poses = walk(room, FRAMES)
    frames = [np.vstack([building.render(T), frame_code(i, bld.W)]) for i, T in enumerate(poses)]
    video = tmp_path / "walk.y4m"
    write_y4m(video, frames, FPS)
    c, s = math.cos(0.7), math.sin(0.7)
    T_V_B = np.array([[c, -s, 0, 2.0], [s, c, 0, -1.0], [0, 0, 1, 0.3], [0, 0, 0, 1]])
    lat, lon = geo_of(np.array([*room.centre, 0.0]))
    cfg = {
        **tweb.federation_config(f),
        "fallback_fix": {"lat": lat, "lon": lon, "accuracy_m": 5.0},
        "period_s": 0.5,
        "timeout_s": 20.0,
        "content": [{"id": "exit-content", "landmark": "exit-sign", "label": "Way out"}],
    }
    root = tweb.site(tmp_path / "site", cfg)
    (root / "replay.json").write_text(json.dumps({
        "poses": [(T_V_B @ T).reshape(-1).tolist() for T in poses],
        "image": {"width": bld.W, "height": bld.H},
        "intrinsics": {"model": "PINHOLE", "width": bld.W, "height": bld.H,
                       "params": [bld.FOCAL, bld.FOCAL, bld.W / 2, bld.H / 2]},
        "code": {"bits": CODE_BITS, "rows": CODE_ROWS},
    }))  # fmt: skip
    httpd = serve_site(root)
    try:
        with Browser() as b:
            b.open(
                args=camera_args(video, f.doh_cert),
                viewport=(1280, 900),
            )  # fmt: skip
            b.goto(f"http://127.0.0.1:{httpd.server_address[1]}/ar.html?replay=replay.json")
            b.wait("window.__openflame?.ar?.ready === true", timeout=60)
            b.click("#start")
            b.wait(
                f"(() => {{ const s = window.__openflame.ar, o = s.overlay; return s.selected === '{sid}' && o && "
                "o.frame !== null && o.content.length > 0 && o.map_version === 1; })()",
                timeout=150,
            )
            before = _errors(b, sid, poses, T_M_B, lab_node["marks"], 1, 4)
            SHOTS.mkdir(parents=True, exist_ok=True)
            b.screenshot(SHOTS / "ar-landmark-before.png", full_page=True)

            # The re-scan replaces the map while the verifier runs.
            r = subprocess.run(
                [sys.executable, "-m", "openflame.cli", "node", "align", str(lab_node["rescan"]), "--to",
                 str(lab_node["lab"]), "--replace", "--json"],
                capture_output=True, text=True, timeout=600,
            )  # fmt: skip
            assert r.returncode == 0, r.stderr
            deadline = time.time() + 120
            while httpx.get(f"{base}/health").json()["map"]["version"] != 2:
                assert time.time() < deadline, "the node did not swap in version 2"
                time.sleep(0.5)
            # Answers from version 2, landmarks fetched again for it; then a few answers more, so
            # that the stitcher's window holds mostly the new map's answers.
            b.wait(
                f"(() => {{ const s = window.__openflame.ar, v = s.map_versions['{sid}']; return v && v.last === 2 && "
                f"(v.counts['2'] ?? 0) >= 8 && s.landmarks['{sid}']?.map_version === 2; }})()",
                timeout=180,
            )
            after = _errors(b, sid, poses, T_M_B, lab_node["marks"], 2, 4)
            b.screenshot(SHOTS / "ar-landmark-after.png", full_page=True)
            st = b.eval("() => window.__openflame.ar")
            print(f"\nAR landmark content: before {[(round(a, 1), round(o, 1)) for a, o in before]} px; "
                  f"after {[(round(a, 1), round(o, 1)) for a, o in after]} px (to the exit sign, to the other "
                  f"sign); answers by map version {st['map_versions'][sid]['counts']}")  # fmt: skip
            for name, errs in (("before", before), ("after", after)):
                assert max(e for e, _ in errs) < TOLERANCE_PX, (name, errs)
                # Anchored to the other sign, the content would be drawn beyond the tolerance.
                assert min(o for _, o in errs) > 2 * TOLERANCE_PX, (name, errs)
            assert st["errors"] == [], st["errors"]
            b.click("#stop")
            assert_clean(b, stopped=True)
    finally:
        httpd.shutdown()
