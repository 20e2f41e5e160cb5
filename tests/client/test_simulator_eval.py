"""The federation simulator and the evaluations, small (seconds); full runs are `openflame eval`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from openflame.cli.main import app
from openflame.client.evaluation import SimConfig, real_stitching, run_selector, run_stitching
from openflame.client.simulator import Federation, fit_drift_profile
from openflame.client.trajectory import read_trajectory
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
    assert 0.3 < prof.rot_rate_deg_per_sqrt_s < 2.0 and 0.02 < prof.trans_rate_m_per_sqrt_m < 0.3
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
    assert drift["source"].endswith("fr2_desk_ORB.txt") and 0.0 < drift["rot_rate_deg_per_sqrt_s"] < 0.5
    res = runner.invoke(app, ["eval", "stitching", "--trials", "2", "--drift", "none", "--out", str(tmp_path)])
    assert (
        res.exit_code == 0
        and json.loads((tmp_path / "stitching.json").read_text())["config"]["drift"]["source"] == "none"
    )
    res = runner.invoke(app, ["eval", "selector", "--trials", "2", "--drift", "imu", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "--drift must be one of" in res.output


def test_sim_config_is_honoured() -> None:
    r = run_stitching(3, seed=1, after=1, cfg=SimConfig(vps_sigma_t=0.0, vps_sigma_r_deg=0.0))
    assert r["config"]["vps_sigma_r_deg"] == 0.0
