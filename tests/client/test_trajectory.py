"""TUM and EuRoC trajectory files: exact round trips, association, clear errors on bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from openflame.client.trajectory import (
    Trajectory,
    TrajectoryFormatError,
    associate,
    read_euroc,
    read_trajectory,
    read_tum,
    write_euroc,
    write_tum,
)
from tests.conftest import SHARED

TRAJ = SHARED / "data" / "trajectories"
needs_data = pytest.mark.skipif(not (TRAJ / "V102.txt").exists(), reason="shared trajectories missing")


@needs_data
def test_tum_round_trip_is_exact(tmp_path: Path) -> None:
    t = read_tum(TRAJ / "fr2_desk_ORB.txt")
    assert len(t) == 2893
    write_tum(tmp_path / "x.txt", t)
    u = read_tum(tmp_path / "x.txt")
    np.testing.assert_array_equal(t.stamps, u.stamps)
    np.testing.assert_array_equal(t.positions, u.positions)
    np.testing.assert_array_equal(t.quats_xyzw, u.quats_xyzw)


@needs_data
def test_euroc_keeps_nanoseconds_and_quaternion_order(tmp_path: Path) -> None:
    t = read_euroc(TRAJ / "V102_groundtruth.csv")
    assert t.stamps_ns[0] == 1403715524907143168
    # First row: q_w=0.161996, q_x=0.789985, q_y=-0.205376, q_z=0.554528 -> [x, y, z, w].
    np.testing.assert_array_equal(t.quats_xyzw[0], [0.789985, -0.205376, 0.554528, 0.161996])
    write_euroc(tmp_path / "x.csv", t)
    u = read_trajectory(tmp_path / "x.csv")
    np.testing.assert_array_equal(t.stamps_ns, u.stamps_ns)
    np.testing.assert_array_equal(t.positions, u.positions)
    np.testing.assert_array_equal(t.quats_xyzw, u.quats_xyzw)


def test_poses_round_trip_through_matrices() -> None:
    rng = np.random.default_rng(0)
    q = rng.normal(size=(5, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    t = Trajectory(np.arange(5.0), rng.normal(size=(5, 3)), q)
    u = Trajectory.from_poses(t.stamps, t.poses())
    np.testing.assert_allclose(u.quats_xyzw, q, atol=1e-12)
    np.testing.assert_allclose(u.positions, t.positions)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("1 2 3\n", "8 fields"),
        ("1 2 3 4 0 0 0 x\n", "not a number"),
        ("1 2 3 4 0 0 0 2\n", "quaternion norm"),
        ("1 2 3 nan 0 0 0 1\n", "non-finite"),
        ("# only a comment\n", "no poses"),
    ],
)
def test_bad_tum_is_refused_with_the_line(tmp_path: Path, text: str, match: str) -> None:
    p = tmp_path / "bad.txt"
    p.write_text("# header\n" + text)
    with pytest.raises(TrajectoryFormatError, match=match):
        read_tum(p)


def test_bad_euroc_and_missing_file(tmp_path: Path) -> None:
    p = tmp_path / "bad.csv"
    p.write_text("#t,x,y,z,qw,qx,qy,qz\n1.5,0,0,0,1,0,0,0\n")
    with pytest.raises(TrajectoryFormatError, match=r"bad.csv:2: .*integer nanoseconds"):
        read_euroc(p)
    with pytest.raises(TrajectoryFormatError, match="cannot read"):
        read_tum(tmp_path / "absent.txt")


def test_associate_nearest_within_max_diff() -> None:
    a = np.array([0.0, 1.003, 2.0, 2.5, 3.009])
    b = np.array([0.002, 1.0, 1.008, 2.006, 3.0])
    ia, ib = associate(a, b, max_diff=0.01)
    assert ia.tolist() == [0, 1, 2, 4]
    assert ib.tolist() == [0, 1, 3, 4]
    # Tie: the earlier stamp wins; a stamp past the end within max_diff pairs with the last.
    assert associate(np.array([1.5]), np.array([1.0, 2.0]), 0.5)[1].tolist() == [0]
    assert associate(np.array([3.011]), b, 0.01)[1].tolist() == []
    with pytest.raises(ValueError, match="sorted"):
        associate(a, b[::-1])
