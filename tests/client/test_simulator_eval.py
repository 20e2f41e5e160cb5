"""The federation simulator and the evaluations, small (seconds); full runs are `openflame eval`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from openflame.cli.main import app
from openflame.client.trajectory import Trajectory, read_trajectory
from openflame.testbed.evaluation import SimConfig, real_stitching, run_selector, run_stitching
from openflame.testbed.simulator import DriftProfile, Federation, fit_drift_profile
from tests.conftest import SHARED

TRAJ = SHARED / "data" / "trajectories"


def test_stitching_from_unknown_frames_to_decimetres() -> None:
    r = run_stitching(12, seed=100, after=3)
    t = [x["p50"] for x in r["translation_m"]]
    a = [x["p50"] for x in r["rotation_deg"]]
    assert t[0] > 3.0 and a[0] > 40.0  # unstitched: random frames
    assert t[1] < 0.6 and a[1] < 5.0  # after one answer in the new map


def test_selector_finds_the_room_service_and_quarantines_the_malicious_one() -> None:
    r = run_selector(40, seed=200, cycles=5)
    assert r["correct_first_fraction"][2] >= 0.95
    assert r["correct_rank"][0]["mean"] > 1.5  # unscored at cycle 1: no early guess
    assert r["malicious_quarantined_within_3_fraction"] >= 0.95
    assert r["false_quarantine_fraction"] == 0.0


def test_drift_fit_recovers_the_profile_it_simulates() -> None:
    """The fit and the simulator describe the same model: fitting simulated VIO gives back its rates."""
    prof = DriftProfile(0.8, 0.4, 0.2, 0.15, 0.05, 0.02, 0.0, "test")
    fits = []
    for seed in range(6):
        fed = Federation(np.random.default_rng(seed), n_rooms=4, drift=prof)
        poses, _ = fed.walk([(0, 60), (1, 60), (2, 60), (3, 60)])
        vio = fed.vio(poses)
        t = np.arange(len(poses), dtype=float)
        g, v = Trajectory.from_poses(t, np.array(poses)), Trajectory.from_poses(t, np.array(vio))
        f = fit_drift_profile(g, v, deltas_s=(1.0, 2.0, 5.0, 10.0))
        fits.append([f.yaw_rate_deg_per_sqrt_s, f.tilt_rate_deg_per_sqrt_s, f.horiz_rate_m_per_sqrt_m,
                     f.vert_rate_m_per_sqrt_m, f.yaw_jitter_deg])  # fmt: skip
    got = np.median(fits, axis=0)
    want = np.array([0.8, 0.2, 0.05, 0.02, 0.4])
    np.testing.assert_allclose(got, want, rtol=0.25)


def test_gravity_aligned_maps_declare_up_and_stitch_about_it() -> None:
    fed = Federation(np.random.default_rng(3), n_rooms=2, maps="gravity")
    for svc in fed.services.values():
        np.testing.assert_allclose(svc.up, [0.0, 0.0, 1.0])
        np.testing.assert_allclose(svc.world_from_map.R @ svc.up, [0.0, 0.0, 1.0], atol=1e-12)
    assert all(s.up is None for s in Federation(np.random.default_rng(3), n_rooms=2).services.values())
    with pytest.raises(ValueError, match="maps must be"):
        Federation(np.random.default_rng(3), maps="flat")  # type: ignore[arg-type]
    g = run_stitching(40, seed=300, after=1, cfg=SimConfig(maps="gravity"))
    r = run_stitching(40, seed=300, after=1, cfg=SimConfig(maps="random"))
    assert g["config"]["maps"] == "gravity"
    # One noisy answer's tilt no longer reaches the stitched rotation.
    assert g["rotation_deg"][1]["p50"] < 0.8 * r["rotation_deg"][1]["p50"]


def test_simulated_vio_drifts_like_its_profile() -> None:
    fed = Federation(np.random.default_rng(0), n_rooms=2)
    poses, rooms = fed.walk([(0, 40), (1, 40)])
    assert {0, 1, None} <= set(rooms)
    vio = fed.vio(poses)
    # Drift: VIO relative to the truth is not rigid; error grows with distance.
    rel = [np.linalg.inv(poses[0]) @ P for P in poses]
    err = [np.linalg.norm(r[:3, 3] - v[:3, 3]) for r, v in zip(rel, vio, strict=True)]
    assert err[5] < err[-1]


@pytest.mark.skipif(not (TRAJ / "V102.txt").exists(), reason="shared trajectories missing")
def test_drift_fit_and_real_trajectory_stitching() -> None:
    g, v = read_trajectory(TRAJ / "V102_groundtruth.csv"), read_trajectory(TRAJ / "V102.txt")
    prof = fit_drift_profile(g, v)
    # Visual-inertial odometry: the heading drifts, the tilt hardly (gravity is observed).
    yaw, tilt = prof.yaw_rate_deg_per_sqrt_s, prof.tilt_rate_deg_per_sqrt_s
    assert 0.4 < yaw < 1.5 and tilt < 0.4 * yaw
    assert 0.005 < prof.horiz_rate_m_per_sqrt_m < 0.1 and prof.vert_rate_m_per_sqrt_m < prof.horiz_rate_m_per_sqrt_m
    g2, v2 = read_trajectory(TRAJ / "fr2_desk_groundtruth.txt"), read_trajectory(TRAJ / "fr2_desk_ORB.txt")
    r = real_stitching(g2, v2, seed=1, after=3)
    assert r["localizations_in_a"] > 50
    assert r["translation_m"][0] < 0.5 and r["rotation_deg"][0] < 5.0


def test_eval_cli_writes_figures_and_json(tmp_path: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(app, ["eval", "selector", "--trials", "5", "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["eval", "stitching", "--trials", "4", "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    for name in ("selector", "stitching"):
        png = (tmp_path / f"{name}.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
        data = json.loads((tmp_path / f"{name}.json").read_text())
        assert data["experiment"] == name and data["seed"] == 0
    s = json.loads((tmp_path / "stitching.json").read_text())
    assert set(s["translation_m"][1]) == {"p5", "p50", "p95", "mean"}
    res = runner.invoke(app, ["eval", "real", str(tmp_path / "absent.txt"), str(tmp_path / "absent2.txt")])
    assert res.exit_code == 2 and "cannot read" in res.output


def test_eval_drift_choice_is_fitted_from_the_named_trajectory(tmp_path: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(app, ["eval", "stitching", "--trials", "2", "--drift", "fr2_desk", "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    drift = json.loads((tmp_path / "stitching.json").read_text())["config"]["drift"]
    assert drift["source"].endswith("fr2_desk_ORB.txt") and 0.0 < drift["yaw_rate_deg_per_sqrt_s"] < 0.5
    # Visual-only SLAM: the tilt drifts as much as the heading.
    assert drift["tilt_rate_deg_per_sqrt_s"] > 0.5 * drift["yaw_rate_deg_per_sqrt_s"]
    res = runner.invoke(app, ["eval", "stitching", "--trials", "2", "--drift", "none", "--out", str(tmp_path)])
    assert (
        res.exit_code == 0
        and json.loads((tmp_path / "stitching.json").read_text())["config"]["drift"]["source"] == "none"
    )
    res = runner.invoke(app, ["eval", "selector", "--trials", "2", "--drift", "imu", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "--drift must be one of" in res.output
    args = ["eval", "stitching", "--trials", "2", "--maps", "gravity", "--half-life", "5", "--out", str(tmp_path)]
    res = runner.invoke(app, args)
    cfg = json.loads((tmp_path / "stitching.json").read_text())["config"]
    assert res.exit_code == 0 and cfg["maps"] == "gravity" and cfg["half_life"] == 5.0
    res = runner.invoke(app, ["eval", "selector", "--trials", "2", "--maps", "flat", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "--maps must be random or gravity" in res.output


def test_sim_config_is_honoured() -> None:
    r = run_stitching(3, seed=1, after=1, cfg=SimConfig(vps_sigma_t=0.0, vps_sigma_r_deg=0.0))
    assert r["config"]["vps_sigma_r_deg"] == 0.0


@pytest.mark.skipif(not (TRAJ / "V102.txt").exists(), reason="shared trajectories missing")
def test_time_offset_auto_recovers_a_50_ms_shift_and_the_stitching_result(tmp_path: Path) -> None:
    from openflame.client.timing import estimate_time_offset, shift
    from openflame.client.trajectory import write_tum

    gt, est = read_trajectory(TRAJ / "V102_groundtruth.csv"), read_trajectory(TRAJ / "V102.txt")
    base = estimate_time_offset(gt, est).offset_s
    late = tmp_path / "V102_late.txt"
    write_tum(late, shift(est, -0.05))  # the estimate's clock now runs 50 ms ahead
    runner = CliRunner()

    def run(path: Path, *extra: str) -> dict:
        args = ["eval", "real", str(TRAJ / "V102_groundtruth.csv"), str(path), "--seeds", "4", "--after", "3"]
        res = runner.invoke(app, [*args, "--out", str(tmp_path), "--json", *extra])
        assert res.exit_code == 0, res.output
        return json.loads(res.output)

    plain, shifted, fixed = run(TRAJ / "V102.txt"), run(late), run(late, "--time-offset", "auto")
    assert abs(fixed["time_offset_s"] - base - 0.05) < 0.010
    assert fixed["time_offset_estimated"]["samples"] > 100
    np.testing.assert_allclose(fixed["rotation_deg_median"], plain["rotation_deg_median"], atol=0.1)
    # Uncorrected, the 50 ms shift costs accuracy: the check above is not vacuous.
    assert np.mean(shifted["rotation_deg_median"]) > np.mean(plain["rotation_deg_median"]) + 0.1
    # Output named after both inputs, a plot beside it.
    assert (tmp_path / "real-V102_groundtruth--V102_late.json").exists()
    png = (tmp_path / "real-V102_groundtruth--V102_late.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_eval_real_without_shared_timestamps_says_so_in_one_line(tmp_path: Path) -> None:
    t = np.arange(50, dtype=float)
    poses = np.tile(np.eye(4), (50, 1, 1))
    poses[:, 0, 3] = t * 0.1
    from openflame.client.trajectory import write_tum

    write_tum(tmp_path / "a.txt", Trajectory.from_poses(t, poses))
    write_tum(tmp_path / "b.txt", Trajectory.from_poses(t + 1000.0, poses))
    res = CliRunner().invoke(app, ["eval", "real", str(tmp_path / "a.txt"), str(tmp_path / "b.txt"), "--seeds", "1"])
    assert res.exit_code == 2
    assert "share no timestamps" in res.output and "Traceback" not in res.output
    assert len(res.output.strip().splitlines()) == 1
    res = CliRunner().invoke(
        app, ["eval", "real", str(tmp_path / "a.txt"), str(tmp_path / "b.txt"), "--time-offset", "soon"]
    )
    assert res.exit_code == 2 and "--time-offset must be" in res.output


def test_eval_prints_a_table_and_takes_a_trajectory_pair_as_drift(tmp_path: Path) -> None:
    runner = CliRunner()
    pair = f"{TRAJ / 'fr2_desk_groundtruth.txt'},{TRAJ / 'fr2_desk_ORB.txt'}"
    res = runner.invoke(app, ["eval", "stitching", "--trials", "2", "--drift", pair, "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert "answers in B" in res.output and "deg p50" in res.output  # the table, not JSON
    drift = json.loads((tmp_path / "stitching.json").read_text())["config"]["drift"]
    assert drift["source"].endswith("fr2_desk_ORB.txt")
    res = runner.invoke(app, ["eval", "stitching", "--trials", "2", "--drift", f"{tmp_path}/x.txt,y.txt"])
    assert res.exit_code == 2 and "cannot read" in res.output
    res = runner.invoke(app, ["eval", "selector", "--trials", "3", "--case", "classic", "--case", "bad-answer",
                              "--out", str(tmp_path)])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "weakest case:" in res.output
    data = json.loads((tmp_path / "selector.json").read_text())
    assert set(data["cases"]) == {"classic", "bad-answer"} and data["weakest_case"] in data["cases"]
    res = runner.invoke(app, ["eval", "selector", "--trials", "2", "--case", "sleepy"])
    assert res.exit_code == 2 and "--case must be one of" in res.output


def test_selector_cases_measure_what_drift_does() -> None:
    """The evaluation responds to drift: the room's service's ATE (the margin against a liar)
    grows under the real VIO drift; and the honest service's one bad answer is no lie."""
    from openflame.testbed.simulator import NO_DRIFT

    drifting = run_selector(60, seed=500, case="subtle-liar")
    still = run_selector(60, seed=500, case="subtle-liar", cfg=SimConfig(drift=NO_DRIFT))
    assert drifting["correct_ate_m"]["p50"] > still["correct_ate_m"]["p50"] + 0.005
    assert drifting["liar_ate_m"]["p50"] > 3 * drifting["correct_ate_m"]["p50"]
    r = run_selector(60, seed=600, case="bad-answer")
    assert r["false_quarantine_fraction"] == 0.0 and r["correct_first_fraction"][-1] >= 0.95
