"""Posed-capture and COLMAP-import maps, with exact or given ground truth.

* A synthetic textured room (walls, floor, ceiling carrying the shared photos), ray-cast at
  known poses with exact metric ground truth; the map is built from a kapture export of the
  mapping views (known intrinsics and poses: triangulation, metric) and localizes held-out views.
* The maupertuis COLMAP model re-triangulated without one image, which then localizes against
  the model's own pose (same frame: no alignment).
* The berlin kapture capture, geo-registered from its GNSS fixes: the answer's GeoPose lies near
  the image's own fix.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pycolmap
import pytest

from openflame.node.build import build_from_colmap, build_from_kapture
from openflame.node.bundle import MapBundle
from openflame.node.config import NodeSettings
from openflame.node.images import read_image
from openflame.node.localizer import Localizer
from openflame.protocol.localization import LocalizationRequest
from openflame.protocol.pose import RigidPose, geodetic_to_ecef

from . import scenes
from .conftest import SACRE, SHARED, need, rotation_error_deg

W, H, F = 640, 480, 500.0


def render(R_cw: np.ndarray, t_cw: np.ndarray, textures) -> np.ndarray:
    """Ray-cast the room (the shared scene renderer of tests/node/scenes.py, same room)."""
    return scenes.render(R_cw, t_cw, scenes.room_planes(), textures)


look_at = scenes.look_at


def write_kapture(root, views):
    sensors = root / "sensors"
    (sensors / "records_data").mkdir(parents=True)
    (sensors / "sensors.txt").write_text(f"cam, , camera, PINHOLE, {W}, {H}, {F}, {F}, {W / 2}, {H / 2}\n")
    traj, recs = [], []
    for i, (name, R_cw, t_cw, img) in enumerate(views):
        cv2.imwrite(str(sensors / "records_data" / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        qx, qy, qz, qw = pycolmap.Rotation3d(R_cw).quat
        traj.append(f"{i}, cam, {qw}, {qx}, {qy}, {qz}, {t_cw[0]}, {t_cw[1]}, {t_cw[2]}")
        recs.append(f"{i}, cam, {name}")
    (sensors / "trajectories.txt").write_text("\n".join(traj) + "\n")
    (sensors / "records_camera.txt").write_text("\n".join(recs) + "\n")


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    photos = sorted(need(SACRE / "mapping").iterdir())[:4] + sorted((SHARED / "data" / "image_pair").glob("*.JPG"))
    textures = [read_image(p).astype(np.float32) for p in photos[:6]]
    rng = np.random.default_rng(7)
    views = []
    for i in range(24):
        # Cameras inside the room at standing height, looking at varied points on the walls.
        c = np.array([rng.uniform(-1.5, 1.5), rng.uniform(-0.3, 0.3), rng.uniform(-1.2, 1.2)])
        ang = 2 * math.pi * i / 24 + rng.uniform(-0.2, 0.2)
        target = c + np.array([math.sin(ang), rng.uniform(-0.2, 0.3), math.cos(ang)])
        R_cw, t_cw = look_at(c, target)
        views.append((f"v{i:02d}.png", R_cw, t_cw, render(R_cw, t_cw, textures)))
    root = tmp_path_factory.mktemp("room")
    held = {v[0] for v in views[1::4]}  # every 4th view is a query, never in the map
    write_kapture(root / "kapture", views)
    mapping = sorted(v[0] for v in views if v[0] not in held)
    bundle = build_from_kapture(root / "map", root / "kapture", "sift", names=mapping, work_dir=root / "work")
    return MapBundle(bundle), [v for v in views if v[0] in held], root


def test_synthetic_room_metric_accuracy(room):
    bundle, queries, _ = room
    assert bundle.meta.metric_scale and bundle.meta.source == "posed"
    loc = Localizer(bundle, NodeSettings())
    k = {"model": "PINHOLE", "width": W, "height": H, "params": [F, F, W / 2, H / 2]}
    t_err, r_err = [], []
    for name, R_cw, t_cw, img in queries:
        r = loc.localize(img, LocalizationRequest.model_validate({"intrinsics": k}))
        if r.status != "ok":  # counted as an infinite error: the median still has to pass
            print(f"\n{name}: {r.status} {r.message}")
            t_err.append(math.inf)
            r_err.append(math.inf)
            continue
        p = RigidPose.from_wire(r.pose)
        t_err.append(float(np.linalg.norm(p.t - (-R_cw.T @ t_cw))))
        r_err.append(rotation_error_deg(p.R, R_cw.T))
    print(f"\nsynthetic room: translation errors (m) {np.round(t_err, 4)}, rotation errors (deg) {np.round(r_err, 3)}")
    assert np.median(t_err) <= 0.05 and np.median(r_err) <= 1.0
    assert np.isfinite(t_err).sum() >= len(t_err) - 1


def test_pose_verification_keeps_the_matches_the_known_poses_explain(tmp_path):
    """Two posed cameras, 60 true matches and 40 wrong ones: the true ones are kept, not the wrong."""
    from openflame.node.reconstruction import verify_with_poses

    rng = np.random.default_rng(3)
    X = rng.uniform([-2, -1, 4], [2, 1, 8], size=(100, 3))
    cams = {"a.png": pycolmap.Rigid3d(), "b.png": pycolmap.Rigid3d(pycolmap.Rotation3d([0, 0.1, 0]), [-1.0, 0, 0])}
    rec = pycolmap.Reconstruction()
    kps = {}
    with pycolmap.Database.open(tmp_path / "db.db") as db:
        for i, (name, T) in enumerate(cams.items(), start=1):
            cam = pycolmap.Camera(camera_id=i, model="PINHOLE", width=W, height=H, params=[F, F, W / 2, H / 2])
            rec.add_camera_with_trivial_rig(cam)
            rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=i, image_id=i), T)
            Xc = X @ T.rotation.matrix().T + T.translation
            kps[name] = (Xc[:, :2] / Xc[:, 2:] * F + [W / 2, H / 2]).astype(np.float32)
            db.write_camera(cam, use_camera_id=True)
            db.write_rig(rec.rig(i), use_rig_id=True)
            db.write_frame(rec.frame(i), use_frame_id=True)
            db.write_image(rec.image(i), use_image_id=True)
            db.write_keypoints(i, kps[name])
        idx = np.arange(100)
        wrong = np.roll(idx[60:], 7)  # every one of the 40 paired with another point
        db.write_matches(1, 2, np.stack([idx, np.r_[idx[:60], wrong]], axis=1).astype(np.uint32))
    kept = verify_with_poses(tmp_path / "db.db", rec, [("a.png", "b.png")], max_error_px=2.0)
    with pycolmap.Database.open(tmp_path / "db.db") as db:
        inl = db.read_two_view_geometry(1, 2).inlier_matches
    true = inl[:, 0] == inl[:, 1]
    assert kept == {("a.png", "b.png"): len(inl)}
    assert true.sum() == 60  # every true match kept
    assert (~true).sum() <= 3  # a wrong match survives only if it happens to lie on its epipolar line


def test_colmap_import_localizes_held_out_view(tmp_path):
    """The imported model's poses are kept; matches are checked against them (not RANSAC) and
    two-view tracks are triangulated: with 3 map images most tracks are two-view."""
    model = need(SHARED / "data" / "kapture" / "maupertuis" / "colmap")
    ref = pycolmap.Reconstruction(str(model / "reconstruction"))
    by_name = {img.name: img for img in ref.images.values()}
    held = "01.jpg"
    names = sorted(n for n in by_name if n != held)
    out = build_from_colmap(
        tmp_path / "map", model / "reconstruction", model / "images", "sift", names=names, work_dir=tmp_path / "work"
    )
    bundle = MapBundle(out)
    assert bundle.meta.source == "colmap" and not bundle.meta.metric_scale and bundle.meta.num_images == 3
    cam = ref.cameras[by_name[held].camera_id]
    k = {"model": cam.model_name, "width": cam.width, "height": cam.height, "params": list(cam.params)}
    # Three map images give about 30 inliers, below the default confidence floor of an uncalibrated
    # map (the answer would be 'uncertain'): the floor is off here, the pose is what is checked.
    r = Localizer(bundle, NodeSettings(min_confidence=0.0)).localize(
        read_image(model / "images" / held), LocalizationRequest.model_validate({"intrinsics": k})
    )
    assert r.status == "ok", r.message
    T = by_name[held].cam_from_world().inverse()
    p = RigidPose.from_wire(r.pose)
    spacing = np.median(
        [
            np.linalg.norm(a.projection_center() - b.projection_center())
            for a in ref.images.values()
            for b in ref.images.values()
            if a.image_id < b.image_id
        ]
    )
    rot, pos = rotation_error_deg(p.R, T.rotation.matrix()), float(np.linalg.norm(p.t - T.translation))
    print(f"\nmaupertuis held-out {held}: {rot:.3f} deg, {pos:.4f} units (spacing {spacing:.2f})")
    assert rot < 1.0 and pos < 0.02 * spacing


def test_berlin_geo_registration(tmp_path):
    kap = need(SHARED / "data" / "kapture" / "berlin" / "kapture")
    out = build_from_kapture(tmp_path / "map", kap, "sift", work_dir=tmp_path / "work")
    bundle = MapBundle(out)
    assert bundle.meta.geo_anchor is not None and bundle.meta.metric_scale
    from openflame.node.kapture import read_kapture

    cap = read_kapture(kap)
    loc = Localizer(bundle, NodeSettings())
    name = "02.jpg"
    cam = cap.cameras[name]
    rgb = read_image(cap.image_dir / name)
    k = {"model": cam.model_name, "width": cam.width, "height": cam.height, "params": list(cam.params)}
    r = loc.localize(rgb, LocalizationRequest.model_validate({"intrinsics": k}))
    assert r.status == "ok", r.message
    g = r.geopose.position
    lat, lon, h = cap.gnss[name]
    d = float(np.linalg.norm(geodetic_to_ecef(g.lat, g.lon, g.h) - geodetic_to_ecef(lat, lon, h)))
    print(f"\nberlin {name}: GeoPose {d:.2f} m from its GNSS fix; {bundle.meta.notes}")
    # The fixes' DOP is 5: the fitted camera must land within the GNSS error.
    assert d < 10.0


def test_work_dir_features_are_not_reused_under_another_configuration(room, tmp_path):
    """The room's work dir holds sift features: an xfeat build there is refused, nothing lost."""
    _, _, root = room
    work = root / "work"
    before = sorted(p.name for p in (work / "features").iterdir())
    kap = root / "kapture"
    with pytest.raises(ValueError, match="another configuration"):
        build_from_kapture(tmp_path / "map", kap, "sift-gem", work_dir=work)
    assert sorted(p.name for p in (work / "features").iterdir()) == before
    assert not (tmp_path / "map").exists()
