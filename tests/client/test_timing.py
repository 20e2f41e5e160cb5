"""Time offsets: the estimate from rotation alone, the correction, and the live pose buffer."""

from __future__ import annotations

import numpy as np
import pytest

from openflame.client.timing import PoseBuffer, estimate_time_offset, shift
from openflame.client.trajectory import Trajectory
from openflame.protocol.geometry import Sim3, rotation_angle_deg, so3_exp
from openflame.testbed.simulator import random_rotation


def _spinning(stamps: np.ndarray) -> np.ndarray:
    """Camera-to-world poses turning at a varying rate, moving in a circle."""
    out = np.tile(np.eye(4), (len(stamps), 1, 1))
    for i, t in enumerate(stamps):
        out[i, :3, :3] = so3_exp([0.3 * np.sin(1.3 * t), 0.8 * t + 0.5 * np.sin(0.7 * t), 0.2 * np.cos(2.1 * t)])
        out[i, :3, 3] = [np.cos(0.4 * t), np.sin(0.4 * t), 0.1 * t]
    return out


def test_offset_is_found_from_rotation_whatever_the_frames() -> None:
    rng = np.random.default_rng(0)
    t_ref = np.arange(0.0, 30.0, 0.005)  # ground truth at 200 Hz
    t_est = np.arange(0.3, 29.7, 1 / 30)  # a 30 Hz estimate, in its own frame, stamped 37 ms late
    ref = Trajectory.from_poses(t_ref, _spinning(t_ref))
    frame = Sim3(random_rotation(rng), rng.normal(size=3))
    est_poses = np.array([frame.apply_pose(T) for T in _spinning(t_est)])
    est = Trajectory.from_poses(t_est + 0.037, est_poses)
    r = estimate_time_offset(ref, est)
    assert abs(r.offset_s - 0.037) < 0.002 and r.residual_deg < 0.05
    back = estimate_time_offset(ref, shift(est, r.offset_s))
    assert abs(back.offset_s) < 0.002
    # Swapped roles: the offset changes sign.
    assert abs(estimate_time_offset(est, ref).offset_s + 0.037) < 0.002


def test_offset_estimate_refuses_what_it_cannot_tell() -> None:
    t = np.arange(0.0, 10.0, 0.01)
    ref = Trajectory.from_poses(t, _spinning(t))
    far = Trajectory.from_poses(t + 100.0, _spinning(t))
    with pytest.raises(ValueError, match="share no time span"):
        estimate_time_offset(ref, far)
    still = Trajectory.from_poses(t, np.tile(np.eye(4), (len(t), 1, 1)))
    with pytest.raises(ValueError, match="turns too little"):
        estimate_time_offset(still, still)
    with pytest.raises(ValueError, match="too few"):
        estimate_time_offset(ref.subset(range(5)), ref.subset(range(5)))


def test_pose_buffer_interpolates_at_the_frame_time_plus_the_offset() -> None:
    t = np.arange(0.0, 3.0, 0.1)
    poses = _spinning(t)
    buf = PoseBuffer(offset_s=0.02, keep_s=2.0)
    for s, P in zip(t, poses, strict=True):
        buf.add(float(s), P)
    want = _spinning(np.array([2.52]))[0]
    got = buf.at(2.50)  # the frame at 2.50 s belongs to the VIO pose at 2.52 s
    assert got is not None
    assert rotation_angle_deg(got[:3, :3].T @ want[:3, :3]) < 0.05
    assert np.linalg.norm(got[:3, 3] - want[:3, 3]) < 0.005
    assert buf.at(0.1) is None  # older than what the buffer keeps
    assert buf.at(3.5) is None  # not yet seen
    with pytest.raises(ValueError, match="increase"):
        buf.add(1.0, np.eye(4))
    bad = np.eye(4)
    bad[0, 3] = np.inf
    with pytest.raises(ValueError, match="finite"):
        buf.add(5.0, bad)
