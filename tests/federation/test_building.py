"""The demo's generated building on two storeys: the ground floor the maps were scanned in stays
what it was, the upstairs room lies above the office, and the walk climbs the staircase."""

from __future__ import annotations

import math

import numpy as np
import pytest

from openflame.testbed import building as bld

SEED = 2026


@pytest.fixture(scope="module")
def both() -> tuple[bld.Building, bld.Building]:
    return bld.Building(SEED), bld.Building(SEED, storeys=2)


def test_the_ground_floor_is_the_one_storey_building(both):
    one, two = both
    assert [r.name for r in one.rooms] == list(bld.ROOM_NAMES)
    assert [r.name for r in two.rooms] == [*bld.ROOM_NAMES, *bld.UPPER_ROOMS]
    for a, b in zip(one.rooms, two.rooms, strict=False):
        assert (a.name, a.x0, a.x1, a.y0, a.y1, a.door_x, a.level, a.z0) == (
            b.name, b.x0, b.x1, b.y0, b.y1, b.door_x, b.level, b.z0,
        )  # fmt: skip
        assert np.array_equal(a.T_B_M, b.T_B_M)  # the maps' frames: the same random numbers
    # The one-storey walk is the two-storey walk's beginning, pose for pose.
    w1, w2 = bld.walk(one), bld.walk(two)
    assert len(w2) > len(w1) and all(np.array_equal(a, b) for a, b in zip(w1, w2, strict=False))
    assert all(np.array_equal(a, b) for a, b in zip(bld.walk(two, upto_level=0), w1, strict=True))


def test_every_ground_floor_scan_renders_the_same_pixels(both):
    """The ground floor's cached maps stay valid: what a scan of a ground-floor room saw is, to
    the byte, what it sees in the two-storey building. Checked here on the three scan views per
    room that face its door most squarely (those that see most of the corridor); all 60 were
    compared once when the staircase was added (docs/demo.md). A view from the corridor towards
    the staircase does change, so the comparison can fail."""
    one, two = both
    checked = 0
    for room in one.rooms:
        # The map builder's scan of this room (openflame.testbed.federation._build_room_map).
        views = bld.scan_views(room, 20, np.random.default_rng([SEED, len(room.name)]))
        # The three that face most squarely south (the camera's forward axis), towards the door.
        facing_door = sorted(views, key=lambda T: T[1, 2])[:3]
        assert all(T[1, 2] < -0.7 for T in facing_door)
        for T in facing_door:
            assert np.array_equal(one.render(T), two.render(T)), room.name
            checked += 1
    assert checked == 3 * len(one.rooms)
    opening = bld.camera_pose(np.array([17.0, 1.25, 1.6]), math.radians(30))  # up the corridor, NE
    assert (one.render(opening) != two.render(opening)).any(axis=2).mean() > 0.05


def test_upstairs_room_lies_above_the_office(both):
    _, two = both
    studio = next(r for r in two.rooms if r.name == "studio")
    office = next(r for r in two.rooms if r.name == bld.UPPER_ROOMS["studio"])
    assert (studio.x0, studio.x1, studio.y0, studio.y1) == (office.x0, office.x1, office.y0, office.y1)
    assert (studio.level, studio.z0) == (1, bld.HEIGHT) and (office.level, office.z0) == (0, 0.0)
    p = np.array([*office.centre, 1.6])
    assert office.contains(p) and not studio.contains(p)
    up = p + np.array([0, 0, bld.HEIGHT])
    assert studio.contains(up) and not office.contains(up)
    # Its scan is upstairs, its map frame its own.
    views = bld.scan_views(studio, 20, np.random.default_rng([SEED, len(studio.name)]))
    assert all(bld.HEIGHT + 1.3 <= T[2, 3] <= bld.HEIGHT + 1.8 for T in views)
    assert not np.allclose(studio.T_B_M, office.T_B_M)
    assert [lv.ordinal for lv in two.levels] == [0, 1]
    assert two.level_at(1.6).ordinal == 0 and two.level_at(bld.HEIGHT + 1.6).ordinal == 1


def test_the_walk_climbs_the_stairs_into_every_room(both):
    _, two = both
    poses = bld.walk(two)
    pos = np.array([T[:3, 3] for T in poses])
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    assert steps.max() < 2.0  # no jumps: one continuous walk (corners about a metre apart)
    z = np.round(pos[:, 2] - bld.EYE, 9)  # the floor under the camera
    assert z.min() == 0.0 and z.max() == bld.HEIGHT
    # The height changes only in the stairwell, monotonically up.
    changing = [i for i in range(1, len(z)) if z[i] != z[i - 1]]
    assert changing and all(two.in_stairwell(pos[i]) or two.in_stairwell(pos[i - 1]) for i in changing)
    assert (np.diff(z) >= 0).all()
    for room in two.rooms:
        inside = [i for i, p in enumerate(pos) if room.contains(p)]
        assert len(inside) >= 15, room.name  # once round the room
    # Downstairs rooms first, then up: every ground-floor room is visited before the first step up.
    first_up = changing[0]
    assert all(any(r.contains(p) for p in pos[:first_up]) for r in two.rooms if r.level == 0)
    assert not any(r.contains(p) for r in two.rooms if r.level == 1 for p in pos[:first_up])
