"""The web pages in Debian's Chromium (headless, through playwright-core: openflame.testbed.browser) against
the demo federation: the node page draws the map (pixels read back), a waypoint placed by a
scripted click is stored through the API, survives a node restart and is drawn again; a photo
tried on the page localizes within 5 cm / 1 deg; the registry explorer draws every service's
polygon and, for a point in the lab, exactly the query cells `openflame geo cells` prints; the
AR verifier, fed a video rendered from the building as its camera, selects the lab's service and
draws a known waypoint within 20 px of its true projection. No page logs a console error or
asks any host but this one. Screenshots go to out/web/."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import httpx
import numpy as np

from openflame.testbed import building as bld
from openflame.testbed.browser import Browser
from openflame.testbed.federation import APEX, geo_of
from tests.fakecamera import CODE_BITS, CODE_ROWS, camera_args, frame_code, serve_site, walk, write_y4m
from tests.web.conftest import SHOTS, write_token
from tests.web.helpers import assert_clean


def node_url(fed, sid: str) -> str:
    return f"http://127.0.0.1:{fed.nodes[sid]['port']}"


def canvas_stats(b: Browser) -> dict:
    """Draw a frame and read the whole canvas back in the same task (before it is composited)."""
    return b.eval(
        """() => {
        const v = window.__openflame.node.viewer;
        v.render();
        const gl = v.renderer.getContext();
        const w = gl.drawingBufferWidth, h = gl.drawingBufferHeight;
        const px = new Uint8Array(w * h * 4);
        gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, px);
        let lit = 0;
        const colours = new Set();
        for (let i = 0; i < px.length; i += 4) {
          if (Math.abs(px[i] - 0x10) + Math.abs(px[i + 1] - 0x14) + Math.abs(px[i + 2] - 0x18) > 24) {
            lit++;
            colours.add((px[i] >> 4) * 256 + (px[i + 1] >> 4) * 16 + (px[i + 2] >> 4));
          }
        }
        return { w, h, lit, colours: colours.size };
    }"""
    )


def rot_err_deg(R: np.ndarray, R_gt: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R.T @ R_gt) - 1) / 2))))


def quat_to_rot(q: dict) -> np.ndarray:
    x, y, z, w = (q[k] for k in "xyzw")
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


# ----------------------------------------------------------------------------- the node page


def test_node_page_waypoints_and_try_a_photo(fed, building, tmp_path: Path):
    lab_sid, lab = fed.sids[0], building.rooms[0]
    base = node_url(fed, lab_sid)
    with Browser() as b:
        b.open(viewport=(1280, 1000))
        load = b.goto(f"{base}/")
        b.wait("window.__openflame?.node?.ready === true", timeout=60)
        assert b.eval("() => window.__openflame.node.errors") == []
        # The service as the manifest says, and the map's statistics.
        assert b.call("text", selector="#name") == f"Robotics Lab: {lab.name}"
        assert "Robotics Lab" in b.call("text", selector="#org")
        facts = b.call("text", selector="#mapstats")
        assert "lab-scan" in facts and "metric" in facts and "sift" in facts, facts
        assert b.eval("() => document.querySelectorAll('path.of-coverage').length") == 1
        # The 3D viewer renders: a real share of the canvas is lit, in many colours.
        px = canvas_stats(b)
        assert px["lit"] > 0.05 * px["w"] * px["h"] and px["colours"] > 50, px
        # A scripted click on a map point, with "Add waypoint" pressed, places a waypoint there.
        b.fill("#token", write_token(lab_sid))
        b.click("#wp-add")
        target = b.eval(
            """() => {
            const v = window.__openflame.node.viewer, xyz = v.xyz;
            const r = v.canvas.getBoundingClientRect();
            // the map point drawn nearest the canvas centre
            let best = null, bd = Infinity;
            for (let i = 0; i < xyz.length / 3; i += 7) {
              const p = { x: xyz[3 * i], y: xyz[3 * i + 1], z: xyz[3 * i + 2] };
              const s = v.project(p);
              const d = Math.hypot(s.x - r.width / 2, s.y - r.height / 2);
              if (s.visible && d < bd) { bd = d; best = { p, s }; }
            }
            return { ...best, left: r.left, top: r.top };
        }"""
        )
        b.call("mouse", x=target["left"] + target["s"]["x"], y=target["top"] + target["s"]["y"])
        pick = b.wait("window.__openflame.node.pick")
        assert pick["kind"] == "point", pick
        b.fill("#wp-name", "Fire exit")
        b.fill("#wp-tags", "exit, safety")
        b.click("#wp-save")
        b.wait("window.__openflame.node.waypoints.length === 1")
        # Stored through the API: the picked map point, with its name and tags.
        doc = httpx.get(f"{base}/v1/waypoints").json()
        assert doc["format"] == "openflame-waypoints/1" and doc["frame_id"] == "lab-scan" and doc["revision"] == 1
        (w,) = doc["waypoints"]
        assert w["name"] == "Fire exit" and w["tags"] == ["exit", "safety"]
        pos = np.array([w["position"][k] for k in "xyz"])
        assert np.allclose(pos, [pick["x"], pick["y"], pick["z"]], atol=1e-5)
        raw = httpx.get(f"{base}/v1/map/points").content
        n = len(raw) // 15
        xyz = np.frombuffer(raw[: n * 12], "<f4").reshape(-1, 3)
        assert np.min(np.linalg.norm(xyz - pos, axis=1)) < 1e-4  # a map point, not a guess
        gj = httpx.get(f"{base}/v1/waypoints.geojson").json()
        lon, lat, _h = gj["features"][0]["geometry"]["coordinates"]
        assert abs(lat - 40.4433) < 0.001 and abs(lon + 79.9436) < 0.001
        # Try a photo: a rendered view in the lab, localized by the node, drawn in the viewer.
        T_B_C = bld.camera_pose(np.array([*lab.centre, 1.5]), 0.3)
        gt = np.linalg.inv(lab.T_B_M) @ T_B_C
        photo = tmp_path / "lab-view.jpg"
        cv2.imwrite(str(photo), cv2.cvtColor(building.render(T_B_C), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])
        b.call("files", selector="#photo", path=str(photo))
        b.fill("#focal", str(bld.FOCAL))
        b.click("#photo-go")
        last = b.wait("window.__openflame.node.lastPhoto", timeout=120)
        a = last["answer"]
        assert a["status"] == "ok", a
        t = np.array([a["pose"]["position"][k] for k in "xyz"])
        err_m = float(np.linalg.norm(t - gt[:3, 3]))
        err_deg = rot_err_deg(quat_to_rot(a["pose"]["orientation"]), gt[:3, :3])
        assert err_m < 0.05 and err_deg < 1.0, (err_m, err_deg)
        assert "Localized" in b.call("text", selector="#photo-status")
        shown = b.call("text", selector="#photo-result")
        assert "inliers" in shown and "confidence" in shown and "GeoPose" in shown, shown
        b.screenshot(SHOTS / "node-page.png", full_page=True)
        assert_clean(b)
        print(f"node page: load {load['ms']} ms, photo error {err_m * 100:.2f} cm / {err_deg:.3f} deg")

    # The waypoint survives a node restart and is drawn again.
    fed.restart_node(lab_sid)
    assert [x["name"] for x in httpx.get(f"{base}/v1/waypoints").json()["waypoints"]] == ["Fire exit"]
    with Browser() as b:
        b.open(viewport=(390, 844))  # a phone's screen: nothing wider than it
        b.goto(f"{base}/")
        b.wait("window.__openflame?.node?.ready === true", timeout=60)
        assert b.eval("() => document.documentElement.scrollWidth <= window.innerWidth + 1")
        assert "Fire exit" in b.call("text", selector="#wp-list")
        drawn = b.eval(
            """() => { const v = window.__openflame.node.viewer; v.render();
            const labels = [...document.querySelectorAll('.viewer-label')].map((e) => e.textContent);
            return [v.markers.children.length, labels]; }"""
        )
        assert drawn == [1, ["Fire exit"]], drawn
        b.screenshot(SHOTS / "node-page-phone.png")
        # Select it in the list and delete it on the page: the API has none left.
        b.fill("#token", write_token(lab_sid))
        b.click("#wp-list tr")
        b.click("#wp-delete")
        b.wait("window.__openflame.node.waypoints.length === 0")
        assert httpx.get(f"{base}/v1/waypoints").json()["waypoints"] == []
        assert_clean(b)


# ----------------------------------------------------------------------------- the registry explorer


def geo_cells(lat: float, lon: float, radius: float) -> list[str]:
    exe = shutil.which("openflame", path=str(Path(sys.executable).parent)) or "openflame"
    r = subprocess.run(
        [exe, "geo", "cells", "--lat", repr(lat), "--lon", repr(lon), "--radius", repr(radius), "--apex", APEX],
        capture_output=True, text=True, timeout=60, check=True,
    )  # fmt: skip
    return json.loads(r.stdout)


def show_floor_of(b: Browser, svc: dict) -> None:
    """Switch the explorer's floor switcher to the service's (first) level; a service without
    levels is drawn on every floor."""
    if not (svc.get("building") and svc.get("levels")):
        return
    bld = svc["building"]
    key = f"osm:{bld['osm']}" if bld.get("osm") else f"id:{bld['id']}"
    ordinal = svc["levels"][0]["ordinal"]
    b.click(f'section.of-building[data-key="{key}"] button.of-floor[data-ordinal="{ordinal}"]')


def test_registry_explorer(fed, building):
    with Browser() as b:
        b.open(viewport=(1280, 1000))
        b.goto(f"{fed.registry_url}/")
        b.wait("window.__openflame?.explorer?.ready === true", timeout=60)
        st = b.eval("() => window.__openflame.explorer")
        assert st["errors"] == [], st["errors"]
        assert sorted(s["service_id"] for s in st["services"]) == sorted(fed.sids)
        by_id = {s["service_id"]: s for s in st["services"]}
        for sid in fed.sids:  # every service's coverage polygon is drawn (on its floor, when it has levels)
            show_floor_of(b, by_id[sid])
            assert b.eval(f"() => document.querySelectorAll('path.of-svc-{sid}').length") == 1, sid
        # A service's manifest, its signature checked in the browser, its published cells.
        lab_sid = fed.sids[0]
        b.click(f"#svc-list tr[data-id='{lab_sid}']")
        b.wait(f"window.__openflame.explorer.verified['{lab_sid}']")
        assert b.eval(f"() => window.__openflame.explorer.verified['{lab_sid}'].ok") is True
        n_cells = b.eval("() => document.querySelectorAll('path.of-pubcell').length")
        assert n_cells == fed.nodes[lab_sid]["cells"] > 0
        # A click on another service's polygon selects that one.
        office = fed.sids[2]
        show_floor_of(b, by_id[office])
        box = b.call("box", selector=f"path.of-svc-{office}")
        b.call("mouse", x=box["x"] + box["width"] / 2, y=box["y"] + box["height"] / 2)
        b.wait(f"window.__openflame.explorer.verified['{office}']")
        assert b.eval("() => window.__openflame.explorer.selected") == office
        # A point in the lab: exactly the names `openflame geo cells` prints, and the lab answers.
        lat, lon = geo_of(np.array([*building.rooms[0].centre, 0.0]))
        b.fill("#q-lat", f"{lat:.7f}")
        b.fill("#q-lon", f"{lon:.7f}")
        b.fill("#q-radius", "30")
        b.click("#q-go")
        q = b.wait("window.__openflame.explorer.query")
        expect = geo_cells(float(f"{lat:.7f}"), float(f"{lon:.7f}"), 30.0)
        assert q["names"] == expect, (q["names"], expect)
        assert lab_sid in q["answering"]
        shown = b.eval("() => [...document.querySelectorAll('#q-names li')].map((e) => e.textContent)")
        assert shown == expect
        b.screenshot(SHOTS / "registry-explorer.png", full_page=True)
        assert_clean(b)


# ----------------------------------------------------------------------------- the AR verifier

FPS, FRAMES = 10, 60





def test_ar_verifier_draws_a_known_waypoint(fed, building, tmp_path: Path):

    from openflame.testbed import web as tweb

    lab_sid, lab = fed.sids[0], building.rooms[0]
    T_M_B = np.linalg.inv(lab.T_B_M)
    # A known waypoint, 3 m ahead of the walk's centre, stored on the lab's node.
    p_B = np.array([*(lab.centre + 3.0 * np.array([math.cos(0.3), math.sin(0.3)])), 1.2, 1.0])
    p_M = (T_M_B @ p_B)[:3]
    r = httpx.post(
        f"{node_url(fed, lab_sid)}/v1/waypoints",
        json={"name": "Known mark", "tags": ["test"], "position": dict(zip("xyz", p_M.tolist(), strict=True))},
        headers={"Authorization": f"Bearer {write_token(lab_sid)}"},
    )
    assert r.status_code == 201, r.text
    known = r.json()["waypoint"]["id"]
    # The video: the walk rendered, each frame's number coded below the image; and its poses in a
    # VIO frame of its own (a rotation and an offset from the building's).
    poses = walk(lab, FRAMES)
    frames = [np.vstack([building.render(T), frame_code(i, bld.W)]) for i, T in enumerate(poses)]
    video = tmp_path / "walk.y4m"
    write_y4m(video, frames, FPS)
    c, s = math.cos(0.7), math.sin(0.7)
    T_V_B = np.array([[c, -s, 0, 2.0], [s, c, 0, -1.0], [0, 0, 1, 0.3], [0, 0, 0, 1]])
    lat, lon = geo_of(np.array([*lab.centre, 0.0]))
    cfg = {
        **tweb.federation_config(fed),
        "fallback_fix": {"lat": lat, "lon": lon, "accuracy_m": 5.0},
        "period_s": 0.5,
        "timeout_s": 20.0,
    }
    root = tweb.site(tmp_path / "site", cfg)
    (root / "replay.json").write_text(
        json.dumps(
            {
                "poses": [(T_V_B @ T).reshape(-1).tolist() for T in poses],
                "image": {"width": bld.W, "height": bld.H},
                "intrinsics": {
                    "model": "PINHOLE",
                    "width": bld.W,
                    "height": bld.H,
                    "params": [bld.FOCAL, bld.FOCAL, bld.W / 2, bld.H / 2],
                },
                "code": {"bits": CODE_BITS, "rows": CODE_ROWS},
            }
        )
    )
    httpd = serve_site(root)
    try:
        with Browser() as b:
            b.open(
                args=camera_args(video, fed.doh_cert),
                viewport=(1280, 900),
            )  # fmt: skip
            b.goto(f"http://127.0.0.1:{httpd.server_address[1]}/ar.html?replay=replay.json")
            b.wait("window.__openflame?.ar?.ready === true", timeout=60)
            b.click("#start")
            b.wait(
                f"(() => {{ const s = window.__openflame.ar, o = s.overlay; return s.selected === '{lab_sid}' && o && "
                f"o.frame !== null && o.marks.some((m) => m.id === '{known}'); }})()",
                timeout=150,
            )
            # Several overlays, each for the frame it was drawn on: the mark sits on the waypoint's
            # true projection (ground-truth camera of that frame) within 20 px.
            errs = []
            for _ in range(5):
                o = b.eval("() => window.__openflame.ar.overlay")
                if o["frame"] is None or o["service"] != lab_sid:
                    continue
                mark = next(m for m in o["marks"] if m["id"] == known)
                T_M_C = T_M_B @ poses[o["frame"]]
                x, y, z = (np.linalg.inv(T_M_C) @ np.array([*p_M, 1.0]))[:3]
                u, v = bld.FOCAL * x / z + bld.W / 2, bld.FOCAL * y / z + bld.H / 2
                errs.append(math.hypot(mark["u"] - u, mark["v"] - v))
                b.call("eval", js="() => new Promise((r) => setTimeout(r, 300))")
            assert len(errs) >= 3 and max(errs) < 20.0, errs
            st = b.eval("() => window.__openflame.ar")
            assert st["errors"] == [], st["errors"]
            assert st["answers"][lab_sid]["ok"] >= 3, st["answers"]
            now = b.call("text", selector="#now")
            assert lab_sid in now and "cm ATE" in now, now
            b.screenshot(SHOTS / "ar-verifier.png", full_page=True)
            b.click("#stop")
            assert_clean(b, stopped=True)
            print(f"AR verifier: mark error {max(errs):.2f} px max over {len(errs)} frames; answers {st['answers']}")
    finally:
        httpd.shutdown()
