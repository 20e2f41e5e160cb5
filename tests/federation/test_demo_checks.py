"""The demo's pass conditions (openflame.testbed.demo.checks) fail when they should: on a record
of cycles made up here, each condition is broken in turn."""

from __future__ import annotations

import copy

import pytest

from openflame.testbed import building as bld
from openflame.testbed.demo import STITCH_MAX_DEG, STITCH_MAX_M, checks

SIDS = {"lab": "robotics-lab-lab", "museum": "city-museum-museum", "office": "acme-offices-office",
        "studio": "design-studio-studio"}  # fmt: skip


@pytest.fixture(scope="module")
def two() -> bld.Building:
    return bld.Building(2026, storeys=2)


def _row(where: str, floor: int | None, selected: str | None, received: dict[str, int]) -> dict:
    return {"where": where, "floor": floor, "altitude_m": 281.6 if floor == 0 else 284.6,
            "selected": selected, "images_received": received}  # fmt: skip


def _passing() -> tuple[list[dict], list[dict]]:
    rows = [_row(room, 1 if room == "studio" else 0, sid, {sid: 1}) for room, sid in SIDS.items()]
    rows.insert(3, _row("stairs", None, None, {SIDS["office"]: 1, SIDS["studio"]: 1}))  # both: allowed
    stitching = [
        {"pair": [SIDS["lab"], SIDS["museum"]], "trans_err_m": 0.3, "rot_err_deg": 2.0},
        {"pair": [SIDS["museum"], SIDS["office"]], "trans_err_m": 0.5, "rot_err_deg": 2.5},
        {"pair": [SIDS["office"], SIDS["studio"]], "trans_err_m": 0.6, "rot_err_deg": 2.2},
    ]
    return rows, stitching


def test_a_good_walk_passes(two):
    rows, stitching = _passing()
    out = checks(two, rows, stitching)
    assert out["ok"], out
    assert out["stitched_across_the_stairs"]["pairs"] == [[SIDS["office"], SIDS["studio"]]]


def test_an_image_upstairs_from_the_ground_floor_fails(two):
    rows, stitching = _passing()
    rows[2]["images_received"][SIDS["studio"]] = 1  # in the office, a frame reached the studio's node
    out = checks(two, rows, stitching)
    assert not out["ok"] and out["no_images_upstairs_while_downstairs"] == {"ok": False, "images": 1}


def test_a_room_whose_service_is_selected_elsewhere_fails(two):
    rows, stitching = _passing()
    rows[-1]["selected"] = SIDS["office"]  # in the studio, the office's service stays selected
    rows[3]["selected"] = SIDS["studio"]  # ... and the studio's only on the stairs
    out = checks(two, rows, stitching)
    assert not out["ok"] and out["every_room_selected_on_its_floor"]["missed"] == [SIDS["studio"]]


@pytest.mark.parametrize("field,value", [("trans_err_m", STITCH_MAX_M + 0.01), ("rot_err_deg", STITCH_MAX_DEG + 0.1)])
def test_stitching_beyond_the_bounds_or_not_across_the_stairs_fails(two, field, value):
    rows, stitching = _passing()
    bad = copy.deepcopy(stitching)
    bad[0][field] = value
    out = checks(two, rows, bad)
    assert not out["ok"] and out["stitched"]["beyond_bounds"] == [bad[0]["pair"]]
    bad = copy.deepcopy(stitching)
    bad[2][field] = value  # the pair across the stairs
    out = checks(two, rows, bad)
    assert not out["stitched_across_the_stairs"]["ok"] and not out["ok"]
    out = checks(two, rows, stitching[:2])  # no pair across the stairs at all
    assert not out["stitched"]["ok"] and not out["stitched_across_the_stairs"]["ok"]
