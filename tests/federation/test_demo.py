"""The README's first command: `openflame demo` runs a whole federation and exits 0.

The building has two storeys (issue 28): three organizations' rooms on the ground floor, a
fourth organization's studio upstairs above the office (the same polygon, the same geohash
cells), a staircase between them. The demo's own checks are asserted here from its summary, and
each is recomputed from the per-cycle record so that a check that passes by saying so fails."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

GROUND = ["robotics-lab-lab", "city-museum-museum", "acme-offices-office"]
UPSTAIRS = ["design-studio-studio"]
ROOM = {"robotics-lab-lab": "lab", "city-museum-museum": "museum", "acme-offices-office": "office",
        "design-studio-studio": "studio"}  # fmt: skip


def test_demo_runs_the_federation_end_to_end(tmp_path: Path, demo_maps):
    out = subprocess.run(
        [sys.executable, "-m", "openflame.cli", "demo", "--work-dir", str(tmp_path / "demo")],
        capture_output=True,
        text=True,
        timeout=1800,
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    summary = json.loads(next(line for line in out.stdout.splitlines() if line.startswith("summary: "))[9:])
    assert summary["floors"] == 2
    assert summary["services_selected"] == sorted(GROUND + UPSTAIRS)
    assert [s[2] for s in summary["switches"]] == GROUND + UPSTAIRS
    assert summary["quarantined"] == {}
    # The switch of floor and service: from the office (floor 0) to the studio (floor 1), once.
    assert [f[1:] for f in summary["floor_switches"]] == [[0, 1]]
    checks = summary["checks"]
    assert checks["ok"] and all(checks[k]["ok"] for k in (
        "every_room_selected_on_its_floor", "no_images_upstairs_while_downstairs", "stitched",
        "stitched_across_the_stairs"))  # fmt: skip
    # Per-cycle output and the artefacts.
    assert "cycle   1 [lab      L0]" in out.stdout
    assert "-- the walker is on floor 1 now (it was on floor 0) --" in out.stdout
    assert "images per service, by the walker's floor" in out.stdout
    assert (tmp_path / "demo" / "trajectory.png").stat().st_size > 10_000
    detail = json.loads((tmp_path / "demo" / "summary.json").read_text())
    rows = detail["cycles"]
    assert len(rows) == summary["cycles"]

    # Every room's service selected while the walker is in that room.
    for sid, room in ROOM.items():
        assert any(r["where"] == room and r["selected"] == sid for r in rows), sid
    # Downstairs (every cycle has an altitude): no image reached the studio's node, by the nodes'
    # own counts; and upstairs none reached a ground-floor node. On the stairs both may.
    down = [r for r in rows if r["floor"] == 0]
    up = [r for r in rows if r["floor"] == 1]
    assert len(down) > 80 and len(up) > 20 and all(r["altitude_m"] is not None for r in rows)
    assert sum(r["images_received"].get(sid, 0) for r in down for sid in UPSTAIRS) == 0
    assert sum(r["images_received"].get(sid, 0) for r in up for sid in GROUND) == 0
    # ... while the studio is discovered (it shares the office's cells) once the walker is on the
    # stairs, and it did answer images upstairs: the zero above is the floor rule, not silence.
    assert summary["images_received"]["design-studio-studio"].get("floor 1", 0) >= 10
    assert all("design-studio-studio" not in r["found"] for r in down)
    assert any("design-studio-studio" in r["found"] for r in rows if r["where"] == "stairs")
    # The client's own count agrees with the nodes'.
    for sid in GROUND + UPSTAIRS:
        assert summary["images_sent"][sid] == summary["images_received"][sid], sid
    # The pose carries the level of the selected service.
    assert {(r["selected"], r["level"]["ordinal"]) for r in rows if r["level"]} == {
        (sid, 0) for sid in GROUND} | {(sid, 1) for sid in UPSTAIRS}  # fmt: skip

    # Against ground truth: inside the first map the app frame is the map itself (cm-level on
    # these synthetic rooms); across maps it carries the VIO drift of the corridor walk and the stairs.
    lab_rows = [r for r in rows if r["selected"] == "robotics-lab-lab" and "app_err_m" in r]
    assert lab_rows and min(r["app_err_m"] for r in lab_rows) < 0.2
    assert summary["app_pose_error_m"]["p50"] < 1.5
    assert len(summary["stitching"]) >= 3
    assert all(s["rot_err_deg"] < 10 and s["trans_err_m"] < 1.5 for s in summary["stitching"])
    across = [s for s in summary["stitching"] if set(s["pair"]) & set(UPSTAIRS) and set(s["pair"]) & set(GROUND)]
    assert across, summary["stitching"]
