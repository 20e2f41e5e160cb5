"""``openflame node align NEW --to OLD`` on the generated building.

OLD is the lab's scan (metric; openflame.testbed.living). NEW is a second scan of the same lab from
other places, expressed in a random frame (any rotation, an offset, scale 0.4) and declared
without metric scale, with its own landmarks placed in that frame. Aligned, NEW must land within
2 cm / 0.2 deg of the truth and its landmarks within 2 cm of where they belong; ``--replace``
serves it as OLD's next version with OLD's anchor and waypoints; a scan of another room is refused.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from openflame.node.align import AlignRefused, align_map, estimate
from openflame.node.bundle import MapBundle
from openflame.node.config import NodeSettings
from openflame.node.localizer import Localizer
from openflame.node.versions import resolve
from openflame.node.waypoints import default_path
from openflame.protocol.geometry import Sim3
from openflame.protocol.localization import LocalizationRequest
from openflame.protocol.pose import GeoPose, RigidPose
from openflame.protocol.waypoints import WaypointDocument, landmark_position, parse_document
from openflame.testbed import living

from .conftest import rotation_error_deg


def _truth_landmarks() -> dict[str, tuple[str, np.ndarray]]:
    """The lab's door (in the building frame) and two other points, in the lab map's frame."""
    b = living.building()
    room = living.lab(b)
    T_M_B = np.linalg.inv(room.T_B_M)
    door_B = np.array([room.door_x, room.y0, 1.0])
    pts = {"door-lab": ("door", door_B), "lift-nw": ("elevator", np.array([room.x0 + 0.5, room.y1 - 0.5, 0.0])),
           "exit-e": ("exit", np.array([room.x1, room.centre[1], 1.1]))}  # fmt: skip
    return {k: (kind, T_M_B[:3, :3] @ p + T_M_B[:3, 3]) for k, (kind, p) in pts.items()}


@pytest.fixture(scope="module")
def maps(tmp_path_factory):
    root = tmp_path_factory.mktemp("align")
    old = living.copy_map(living.base_map(), root / "old")
    new = living.copy_map(living.rescan_map(), root / "new")
    S = living.rescan_frame()
    truth = _truth_landmarks()
    # The re-scan's own landmarks, placed in its frame (where its organization put them).
    in_new = {k: (kind, S[:3, :3] @ p + S[:3, 3]) for k, (kind, p) in truth.items()}
    default_path(new).write_text(json.dumps(living.landmark_document("lab-rescan", in_new)))
    return root, old, new, S, truth


def test_the_rescan_lands_on_the_truth_and_its_landmarks_with_it(maps):
    root, old, new, S, truth = maps
    res = align_map(new, old, out=root / "aligned")
    print(f"\nalign: {json.dumps(res.summary())}")
    assert res.with_scale and res.images_localized >= 10 and res.inliers >= 500
    # The transform found against the truth: NEW -> OLD is S^-1.
    true_fit = Sim3(S[:3, :3] / living.RESCAN_SCALE, S[:3, 3], living.RESCAN_SCALE).inverse()
    assert abs(res.s - true_fit.s) / true_fit.s < 2e-3
    assert rotation_error_deg(res.R, true_fit.R) < 0.2
    # Every camera of the rewritten map against its true pose in the lab's frame.
    aligned, scan = MapBundle(root / "aligned"), MapBundle(new)
    assert aligned.meta.frame_id == "lab-scan" and aligned.meta.metric_scale
    worst_m = worst_deg = 0.0
    for img in scan.rec.images.values():
        T_new = np.eye(4)
        T_new[:3, :3] = img.cam_from_world().rotation.matrix().T
        T_new[:3, 3] = img.projection_center()
        T_true = true_fit.apply_pose(T_new)  # the true pose: the scan's given pose moved by the true transform
        got = aligned.rec.find_image_with_name(img.name)
        worst_m = max(worst_m, float(np.linalg.norm(got.projection_center() - T_true[:3, 3])))
        worst_deg = max(worst_deg, rotation_error_deg(got.cam_from_world().rotation.matrix().T, T_true[:3, :3]))
    print(f"align: worst camera {worst_m * 100:.2f} cm, {worst_deg:.3f} deg")
    assert worst_m < 0.02 and worst_deg < 0.2
    # The landmarks, moved with it: ids and kinds kept, within 2 cm of where they belong.
    doc = parse_document(default_path(root / "aligned").read_bytes())
    assert doc.frame_id == "lab-scan" and res.waypoints_moved == len(truth)
    for k, (kind, p) in truth.items():
        w = next(w for w in doc.waypoints if w.id == k)
        assert w.kind == kind
        assert np.linalg.norm(w.position.array() - p) < 0.02, (k, w.position, p)


def test_replace_serves_the_rescan_as_the_next_version_with_anchor_and_waypoints(maps):
    _, old, new, _, truth = maps
    # OLD is geo-registered and has a waypoint of its own, in its frame.
    meta = json.loads((old / "metadata.json").read_text())
    anchor = {"position": {"lat": 40.4433, "lon": -79.9436, "h": 280.0}, "quaternion": {"x": 0, "y": 0, "z": 0, "w": 1}}
    meta["geo_anchor"] = anchor
    (old / "metadata.json").write_text(json.dumps(meta))
    kiosk = {"kiosk": ("custom", np.array([0.3, -0.2, 0.1]))}
    default_path(old).write_text(json.dumps(living.landmark_document("lab-scan", kiosk, "lab")))
    same = living.cached_views("same")
    before = living.pose_errors(Localizer(MapBundle(old), NodeSettings()), same)
    res = align_map(new, old, replace=True)
    assert res.version == 2 and resolve(old).version == 2
    served = MapBundle(old)
    assert served.meta.frame_id == "lab-scan" and served.meta.version == 2
    assert served.meta.geo_anchor == GeoPose.model_validate(anchor)
    assert {im.name for im in served.images} == {im.name for im in MapBundle(new).images}  # the re-scan's images
    doc = WaypointDocument.model_validate_json(default_path(old).read_bytes())
    ids = {w.id: w for w in doc.waypoints}
    assert set(ids) == {"kiosk", *truth} and np.allclose(ids["kiosk"].position.array(), kiosk["kiosk"][1])
    for k, (_, p) in truth.items():
        assert np.linalg.norm(ids[k].position.array() - p) < 0.02
    # Views of the lab localize on the replaced map in the same frame, as well as on the old one.
    after = living.pose_errors(Localizer(served, NodeSettings()), same)
    print(f"\nreplace: before {before}; after {after}")
    for (s0, _, _), (s1, m1, d1) in zip(before, after, strict=True):
        assert s0 == s1 == "ok" and m1 < 0.03 and d1 < 0.5
    # An app's content anchored to the door, placed from a localized pose: before the replacement
    # (version 1, the door where OLD's organization knows it) and after (version 2, the door as the
    # re-scan carried it), it is drawn at the same place in the camera, within 2 cm of the truth.
    _, img, T = same[0]
    door = truth["door-lab"][1]
    true_cam = np.linalg.inv(T)[:3, :3] @ door + np.linalg.inv(T)[:3, 3]
    for bundle, p_map in ((MapBundle(living.base_map()), door),
                          (served, landmark_position(doc, "door-lab", np.eye(4), frame_id="lab-scan"))):  # fmt: skip
        req = LocalizationRequest.model_validate({"intrinsics": living.INTRINSICS})
        pose = RigidPose.from_wire(Localizer(bundle, NodeSettings()).localize(img, req).pose)
        p_cam = pose.R.T @ (p_map - pose.t)
        assert np.linalg.norm(p_cam - true_cam) < 0.02, (bundle.meta.version, p_cam, true_cam)


def test_maps_of_rooms_that_do_not_overlap_are_refused(maps, tmp_path):
    other = living.other_room_map()
    with pytest.raises(AlignRefused, match="do not overlap"):
        estimate(MapBundle(other), MapBundle(living.base_map()))
    # The command line says why, exits 3, and writes nothing.
    r = subprocess.run(
        [sys.executable, "-m", "openflame.cli", "node", "align", str(other), "--to", str(living.base_map()),
         "--out", str(tmp_path / "x")],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert r.returncode == 3 and "refused" in r.stderr and "overlap" in r.stderr, r.stderr
    assert not (tmp_path / "x").exists()


def test_maps_of_other_features_are_refused(maps, tmp_path):
    _, old, new, _, _ = maps
    meta = json.loads((new / "metadata.json").read_text())
    fake = living.copy_map(new, tmp_path / "fake")
    meta["conf"]["features"]["name"] = "xfeat"
    (fake / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(AlignRefused, match="different local features"):
        estimate(MapBundle(fake), MapBundle(old))
