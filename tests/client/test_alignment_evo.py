"""Alignment and ATE against evo (GPL, a test oracle only) on the shared real trajectories."""

from __future__ import annotations

import numpy as np
import pytest

# evo is GPL-3: a test oracle only, installed by requirements-dev.txt, never imported by shipped code.
from evo.core import metrics as evo_metrics
from evo.core import sync as evo_sync
from evo.tools import file_interface as evo_fi

from openflame.client.trajectory import associate_trajectories, ate, read_euroc, read_tum
from openflame.protocol.geometry import AlignmentError, Sim3, so3_exp, umeyama
from tests.conftest import SHARED

TRAJ = SHARED / "data" / "trajectories"

CASES = [
    ("fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt", False),
    ("fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt", True),
    ("fr2_desk_groundtruth.txt", "fr2_desk_ORB_kf_mono.txt", True),
    ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam_drift.txt", False),
    ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-ORB_kf_mono.txt", True),
    ("V102_groundtruth.csv", "V102.txt", False),
    ("V102_groundtruth.csv", "V102.txt", True),
]


def _read(name: str):
    return read_euroc(TRAJ / name) if name.endswith(".csv") else read_tum(TRAJ / name)


def _evo_read(name: str):
    p = str(TRAJ / name)
    return evo_fi.read_euroc_csv_trajectory(p) if name.endswith(".csv") else evo_fi.read_tum_trajectory_file(p)


@pytest.mark.parametrize(("ref_name", "est_name", "sim3"), CASES)
def test_alignment_matches_evo(ref_name: str, est_name: str, sim3: bool) -> None:
    if not (TRAJ / ref_name).exists():
        pytest.skip(f"shared data missing: {TRAJ / ref_name}")
    ref, est = _read(ref_name), _read(est_name)
    ev_ref, ev_est = _evo_read(ref_name), _evo_read(est_name)
    np.testing.assert_array_equal(ref.stamps, ev_ref.timestamps)
    np.testing.assert_allclose(ref.positions, ev_ref.positions_xyz, rtol=0, atol=0)

    ir, ie = associate_trajectories(ref, est, 0.01)
    er, ee = evo_sync.associate_trajectories(ev_ref, ev_est, max_diff=0.01)
    assert len(ir) == er.num_poses
    np.testing.assert_array_equal(ref.stamps[ir], er.timestamps)
    np.testing.assert_array_equal(est.stamps[ie], ee.timestamps)

    res = ate(ref, est, align="sim3" if sim3 else "se3")
    r, t, s = ee.align(er, correct_scale=sim3)
    np.testing.assert_allclose(res.transform.R, r, atol=1e-9)
    np.testing.assert_allclose(res.transform.t, t, atol=1e-9)
    assert abs(res.transform.s - s) < 1e-9
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((er, ee))
    assert abs(res.rmse - ape.get_statistic(evo_metrics.StatisticsType.rmse)) < 1e-9
    assert abs(res.median - ape.get_statistic(evo_metrics.StatisticsType.median)) < 1e-9


def test_fr2_desk_orb_ate_is_about_8_mm() -> None:
    if not (TRAJ / "fr2_desk_ORB.txt").exists():
        pytest.skip("shared data missing")
    res = ate(read_tum(TRAJ / "fr2_desk_groundtruth.txt"), read_tum(TRAJ / "fr2_desk_ORB.txt"))
    assert 0.0075 < res.rmse < 0.0087
    mono = ate(read_tum(TRAJ / "fr2_desk_groundtruth.txt"), read_tum(TRAJ / "fr2_desk_ORB_kf_mono.txt"), align="sim3")
    assert 2.1 < mono.transform.s < 2.35


def test_umeyama_recovers_a_known_sim3_and_refuses_degenerate_points() -> None:
    rng = np.random.default_rng(3)
    x = rng.normal(size=(20, 3))
    T = Sim3(so3_exp(rng.normal(size=3)), rng.normal(size=3), 0.37)
    est = umeyama(x, T.apply(x), with_scale=True)
    np.testing.assert_allclose(est.R, T.R, atol=1e-12)
    np.testing.assert_allclose(est.t, T.t, atol=1e-12)
    assert abs(est.s - 0.37) < 1e-12
    with pytest.raises(AlignmentError, match="too little motion"):
        umeyama(np.ones((5, 3)), np.ones((5, 3)))
    with pytest.raises(AlignmentError, match="at least 2"):
        umeyama(x[:1], x[:1])
