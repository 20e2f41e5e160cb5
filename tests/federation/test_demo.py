"""The README's first command: `openflame demo` runs a whole federation and exits 0."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path


def test_demo_runs_the_federation_end_to_end(tmp_path: Path, demo_maps):
    out = subprocess.run(
        [sys.executable, "-m", "openflame.cli", "demo", "--work-dir", str(tmp_path / "demo")],
        capture_output=True,
        text=True,
        timeout=1200,
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    summary = json.loads(next(line for line in out.stdout.splitlines() if line.startswith("summary: "))[9:])
    services = ["acme-offices-office", "city-museum-museum", "robotics-lab-lab"]
    assert summary["services_selected"] == services
    assert [s[2] for s in summary["switches"]] == ["robotics-lab-lab", "city-museum-museum", "acme-offices-office"]
    assert summary["quarantined"] == {}
    assert len(summary["stitching"]) == 3
    # Per-cycle output and the artefacts.
    assert "cycle  1 [lab" in out.stdout
    assert (tmp_path / "demo" / "trajectory.png").stat().st_size > 10_000
    detail = json.loads((tmp_path / "demo" / "summary.json").read_text())
    assert len(detail["cycles"]) == summary["cycles"]
    # Against ground truth: inside the first map the app frame is the map itself (cm-level on
    # these synthetic rooms); across maps it carries the VIO drift of the corridor walk.
    lab_rows = [r for r in detail["cycles"] if r["selected"] == "robotics-lab-lab" and "app_err_m" in r]
    assert lab_rows and min(r["app_err_m"] for r in lab_rows) < 0.2
    assert summary["app_pose_error_m"]["p50"] < 1.5
    assert all(s["rot_err_deg"] < 10 for s in summary["stitching"])
