"""The optional refinement of a posed capture (bundle adjustment with its positions as priors):
it reports the reprojection error before and after, helps a capture whose positions drifted,
and keeps the capture's poses when they are already right."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from openflame.node.build import build_from_capture
from openflame.node.bundle import MapBundle

from . import capture_apps as ca


@pytest.fixture(scope="module")
def scene():
    return ca.T_A_B(), ca.shots(ca.path_poses(16, seed=6))


def centre_errors(bundle: MapBundle, shots, T_ab) -> np.ndarray:
    truth = {}
    for k, s in enumerate(shots):
        truth[f"{1442008525605 + 250_000 * k}.jpg"] = s.T_A_C(T_ab)[:3, 3]
    return np.array([np.linalg.norm(img.projection_center() - truth[img.name]) for img in bundle.rec.images.values()])


def note(bundle: MapBundle) -> str:
    return next(n for n in bundle.meta.notes if n.startswith("refinement"))


def test_refinement_helps_drifted_positions(scene, tmp_path):
    T_ab, shots = scene
    ca.write_polycam(tmp_path / "p", shots, T_ab, drift=True)
    for d in ("corrected_cameras", "corrected_images"):  # only ARKit's drifting poses
        shutil.rmtree(tmp_path / "p" / "keyframes" / d)
    plain = MapBundle(build_from_capture(tmp_path / "plain", tmp_path / "p", work_dir=tmp_path / "w1"))
    refined = MapBundle(build_from_capture(tmp_path / "ref", tmp_path / "p", work_dir=tmp_path / "w2", refine=True))
    e0, e1 = centre_errors(plain, shots, T_ab), centre_errors(refined, shots, T_ab)
    print(f"\n{note(refined)}; camera error to the truth: mean {e0.mean():.4f} -> {e1.mean():.4f} m")
    assert "kept the refined" in note(refined)
    before, after = (float(x) for x in note(refined).split("error ")[1].split(" px")[0].split(" -> "))
    assert after < 0.95 * before
    assert e1.mean() < e0.mean()
    assert refined.meta.metric_scale and refined.meta.up is not None


def test_refinement_keeps_poses_that_are_right(scene, tmp_path):
    T_ab, shots = scene
    ca.write_polycam(tmp_path / "p", shots, T_ab)  # corrected_* hold the true poses
    b = MapBundle(build_from_capture(tmp_path / "map", tmp_path / "p", work_dir=tmp_path / "w", refine=True))
    print(f"\n{note(b)}")
    assert "kept the capture poses" in note(b)
    assert centre_errors(b, shots, T_ab).max() < 1e-6
