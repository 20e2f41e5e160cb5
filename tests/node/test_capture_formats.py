"""Phone-app captures, written as each app writes its export from the generated building rendered
along a path: importing gives the true poses (1 mm / 0.01 deg), focal length and up axis; the
map built from it localizes rendered queries (5 cm / 1 deg); one convention flipped in the
export (camera axes, matrix layout, quaternion order) makes the import wrong or refused.

The renders and the maps are shared by the module (a map per format, built once).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from openflame.node.build import build_from_capture
from openflame.node.bundle import MapBundle
from openflame.node.captures import CaptureError, detect, open_capture
from openflame.node.config import NodeSettings
from openflame.node.localizer import Localizer
from openflame.protocol.localization import LocalizationRequest
from openflame.protocol.manifest import MapFrame
from openflame.protocol.pose import RigidPose

from . import capture_apps as ca
from .conftest import rotation_error_deg

N_MAP, N_QUERY, N_DENSE = 20, 4, 60

needs_hevc = pytest.mark.skipif(not ca.have_hevc_encoder(), reason="ffmpeg with libx265 (deploy/dev-setup.sh)")


@pytest.fixture(scope="module")
def scene():
    T_ab = ca.T_A_B()
    return {
        "T_ab": T_ab,
        "map": ca.shots(ca.path_poses(N_MAP)),
        "queries": ca.shots(ca.path_poses(N_QUERY, radius=0.8, phase=0.37, seed=9)),
        "dense": ca.shots(ca.path_poses(N_DENSE, seed=2, jitter=0.1)),
    }


def write(fmt: str, root, scene, flip=None):
    T_ab = scene["T_ab"]
    if fmt == "polycam":
        ca.write_polycam(root, scene["map"], T_ab, flip)
        return root
    if fmt == "record3d":
        return ca.write_r3d(root / "scan.r3d", scene["map"], T_ab, flip)
    if fmt == "record3d-folder":
        return ca.write_record3d_folder(root, scene["map"], T_ab, flip)
    if fmt == "nerfstudio":
        return ca.write_nerfstudio(root, scene["map"], T_ab, flip)
    if fmt == "stray":
        return ca.write_stray(root, scene["dense"], T_ab, flip)
    raise AssertionError(fmt)


FORMATS = ["polycam", "record3d", "record3d-folder", "nerfstudio", pytest.param("stray", marks=needs_hevc)]
FLIPS = {
    "polycam": "opencv_axes",
    "record3d": "wxyz",
    "record3d-folder": "row_major_k",
    "nerfstudio": "opencv_axes",
    "stray": "arkit_axes",
}


def pose_errors(cap, scene, fmt):
    """Per frame (translation m, rotation deg) of the import against the truth."""
    shots = scene["dense"] if fmt == "stray" else scene["map"]
    T_ab = scene["T_ab"]
    errs = []
    for f in cap.frames:
        i = f.index if fmt == "stray" else cap.frames.index(f)
        truth = shots[i].T_A_C(T_ab)
        errs.append(
            (
                float(np.linalg.norm(f.T_world_cam[:3, 3] - truth[:3, 3])),
                rotation_error_deg(f.T_world_cam[:3, :3], truth[:3, :3]),
            )
        )
    return np.array(errs)


@pytest.mark.parametrize("fmt", FORMATS)
def test_import_gives_true_poses_focal_and_up(fmt, scene, tmp_path):
    src = write(fmt, tmp_path / "export", scene)
    cap = open_capture(src, tmp_path / "work")
    assert cap.format == fmt.split("-")[0]
    if fmt == "stray":
        assert 10 <= len(cap.frames) < N_DENSE  # thinned by motion
    else:
        assert len(cap.frames) == N_MAP
    e = pose_errors(cap, scene, fmt)
    print(f"\n{fmt}: max position error {e[:, 0].max() * 1000:.4f} mm, rotation {e[:, 1].max():.5f} deg")
    assert e[:, 0].max() < 1e-3 and e[:, 1].max() < 0.01
    for f in cap.frames:
        assert (f.fx, f.fy) == pytest.approx((ca.F, ca.F), abs=1e-6)
        assert (f.cx, f.cy) == pytest.approx((ca.CX, ca.CY), abs=1e-6)
        assert (f.width, f.height) == (ca.W, ca.H)
    if fmt == "nerfstudio":
        assert cap.up is None  # nerfstudio's world carries no gravity
    else:
        assert cap.up is not None and np.allclose(cap.up, ca.UP_A)
        # The true up: the building's +z, carried into the app's world.
        assert np.allclose(scene["T_ab"][:3, :3] @ [0, 0, 1], cap.up, atol=1e-9)


@pytest.mark.parametrize("fmt", FORMATS)
def test_one_convention_flipped_is_caught(fmt, scene, tmp_path):
    """The same export with one convention the other way: the import is refused or wrong."""
    src = write(fmt, tmp_path / "export", scene, flip=FLIPS[fmt])
    try:
        cap = open_capture(src, tmp_path / "work")
    except CaptureError as e:
        print(f"\n{fmt} with {FLIPS[fmt]}: refused: {e}")
        return
    e = pose_errors(cap, scene, fmt)
    print(f"\n{fmt} with {FLIPS[fmt]}: max errors {e[:, 0].max():.3f} m, {e[:, 1].max():.1f} deg")
    assert e[:, 0].max() > 1e-3 or e[:, 1].max() > 0.01


@pytest.fixture(scope="module")
def maps(scene, tmp_path_factory):
    """One map per format, built on first use (module-wide)."""
    built = {}

    def get(fmt):
        if fmt not in built:
            root = tmp_path_factory.mktemp(f"map-{fmt}")
            src = write(fmt, root / "export", scene)
            built[fmt] = MapBundle(build_from_capture(root / "map", src, "sift", work_dir=root / "work"))
        return built[fmt]

    return get


def localize_errors(bundle, scene):
    loc = Localizer(bundle, NodeSettings())
    k = {"model": "PINHOLE", "width": ca.W, "height": ca.H, "params": [ca.F, ca.F, ca.CX, ca.CY]}
    out = []
    for q in scene["queries"]:
        r = loc.localize(q.image, LocalizationRequest.model_validate({"intrinsics": k}))
        if r.status != "ok":
            out.append((math.inf, math.inf))
            continue
        p = RigidPose.from_wire(r.pose)
        truth = q.T_A_C(scene["T_ab"])
        out.append((float(np.linalg.norm(p.t - truth[:3, 3])), rotation_error_deg(p.R, truth[:3, :3])))
    return np.array(out)


@pytest.mark.parametrize("fmt", ["polycam", "record3d", "nerfstudio", pytest.param("stray", marks=needs_hevc)])
def test_map_from_capture_localizes_rendered_queries(fmt, maps, scene):
    bundle = maps(fmt)
    meta = bundle.meta
    assert meta.metric_scale and meta.source == "posed"
    if fmt == "nerfstudio":
        assert meta.up is None
    else:
        assert np.allclose([meta.up.x, meta.up.y, meta.up.z], ca.UP_A)
        # What the node publishes as the manifest's map.up (registration.service_spec copies it).
        frame = MapFrame.model_validate({"frame_id": meta.frame_id, "metric_scale": True, "up": meta.up.model_dump()})
        assert frame.up_axis() == pytest.approx(tuple(ca.UP_A))
    e = localize_errors(bundle, scene)
    print(f"\n{fmt}: {meta.num_images} images, {meta.num_points3D} points; query errors (m, deg) {e.round(4).tolist()}")
    assert np.isfinite(e).all()
    assert e[:, 0].max() <= 0.05 and e[:, 1].max() <= 1.0


def test_detection_names_each_format(scene, tmp_path):
    for fmt in ("polycam", "record3d-folder", "nerfstudio"):
        root = write(fmt, tmp_path / fmt, scene)
        assert detect(root) == fmt.split("-")[0]
    with pytest.raises(CaptureError, match="not a capture this node reads"):
        (tmp_path / "empty").mkdir()
        detect(tmp_path / "empty")


def test_polycam_uses_the_corrected_poses(scene, tmp_path):
    """Polycam's keyframes/cameras hold ARKit's drifting poses; corrected_cameras the optimised ones."""
    ca.write_polycam(tmp_path / "p", scene["map"], scene["T_ab"])
    cap = open_capture(tmp_path / "p", tmp_path / "work")
    assert cap.image_dir.name == "corrected_images"
    assert pose_errors(cap, scene, "polycam")[:, 0].max() < 1e-3
    for d in ("corrected_cameras", "corrected_images"):
        import shutil

        shutil.rmtree(tmp_path / "p" / "keyframes" / d)
    cap = open_capture(tmp_path / "p", tmp_path / "work")
    assert cap.image_dir.name == "images" and pose_errors(cap, scene, "polycam")[:, 0].max() > 0.01


def test_nerfstudio_up_given_by_the_operator(scene, tmp_path):
    """nerfstudio's file has no gravity: --up names it, and it goes into metadata.json."""
    src = ca.write_nerfstudio(tmp_path / "ns", scene["map"][:8], scene["T_ab"])
    out = build_from_capture(tmp_path / "map", src, "sift", work_dir=tmp_path / "work", up=(0, 2.0, 0))
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["up"] == {"x": 0.0, "y": 1.0, "z": 0.0}


@needs_hevc
def test_stray_portrait_rotation_tag_is_not_applied(scene, tmp_path):
    """Older Stray Scanner versions tag rgb.mp4 with a 90 degree display rotation; OpenCV turns
    such frames by default, and camera_matrix.csv is for the stored frames: the reader takes them
    as stored."""
    import cv2

    root = ca.write_stray(tmp_path / "s", scene["dense"][:12], scene["T_ab"])
    ca.set_track_rotation(root / "rgb.mp4", 90)
    c = cv2.VideoCapture(str(root / "rgb.mp4"))
    ok, img = c.read()
    c.release()
    assert ok and img.shape[:2] == (ca.W, ca.H)  # OpenCV's default: turned to portrait
    cap = open_capture(root, tmp_path / "work")
    assert all((f.width, f.height) == (ca.W, ca.H) for f in cap.frames)
    w, h = ca.W, ca.H
    from PIL import Image

    with Image.open(cap.image_dir / cap.frames[0].name) as im:
        assert im.size == (w, h)


@needs_hevc
def test_stray_per_frame_intrinsics_columns(scene, tmp_path):
    """odometry.csv with fx, fy, cx, cy columns after the pose (named by the header): they win
    over camera_matrix.csv."""
    root = ca.write_stray(tmp_path / "s", scene["dense"][:8], scene["T_ab"])
    rows = (root / "odometry.csv").read_text().splitlines()
    out = [rows[0] + ", fx, fy, cx, cy"] + [
        r + f", {ca.F + i}, {ca.F + i + 0.5}, {ca.CX}, {ca.CY}" for i, r in enumerate(rows[1:])
    ]
    (root / "odometry.csv").write_text("\n".join(out) + "\n")
    cap = open_capture(root, tmp_path / "work", max_frames=8)
    for f in cap.frames:
        assert (f.fx, f.fy) == (ca.F + f.index, ca.F + f.index + 0.5)
