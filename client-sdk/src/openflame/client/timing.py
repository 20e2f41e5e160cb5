"""Time offsets between a tracking stream and the camera frames (or ground truth) it belongs to.

Real tracking exports often stamp poses a frame or more (tens of milliseconds) away from the
camera frame they belong to. A constant offset is estimated here from the rotation of the two
streams alone: the angle turned over a short lag is the same in every frame a rigid body is
described in, and visual-inertial odometry measures it well even while its position drifts.

Convention: ``offset_s`` is how far the estimate's clock runs ahead, so the estimate's pose
stamped ``t`` belongs to the reference time ``t - offset_s``; :func:`shift` applies the
correction. In a live session the app passes, with each camera frame, the VIO pose at the
frame's own time: :class:`PoseBuffer` keeps the recent VIO stream and interpolates it at
``frame_time + offset_s`` (docs/app-guide.md, "Time offsets").
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from openflame.protocol.geometry import quat_to_matrix_batch

from .trajectory import Trajectory


@dataclass(frozen=True)
class TimeOffset:
    offset_s: float  # the estimate's clock minus the reference's
    residual_deg: float  # RMS disagreement of the turned angles at that offset
    samples: int  # lag pairs compared


def slerp_at(stamps: np.ndarray, quats_xyzw: np.ndarray, at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Quaternions interpolated (slerp) at times ``at`` from a sorted stream, and the mask of
    the times inside the stream."""
    stamps, q = np.asarray(stamps, dtype=float), np.asarray(quats_xyzw, dtype=float)
    at = np.asarray(at, dtype=float)
    inside = (at >= stamps[0]) & (at <= stamps[-1])
    j = np.clip(np.searchsorted(stamps, at, side="right") - 1, 0, len(stamps) - 2)
    dt = stamps[j + 1] - stamps[j]
    u = np.clip(np.where(dt > 0, (at - stamps[j]) / np.where(dt > 0, dt, 1.0), 0.0), 0.0, 1.0)
    q0, q1 = q[j], q[j + 1]
    d = np.sum(q0 * q1, axis=1)
    q1 = np.where(d[:, None] < 0, -q1, q1)
    d = np.abs(d)
    th = np.arccos(np.clip(d, -1.0, 1.0))
    small = th < 1e-6
    sn = np.where(small, 1.0, np.sin(th))
    a = np.where(small, 1.0 - u, np.sin((1.0 - u) * th) / sn)
    b = np.where(small, u, np.sin(u * th) / sn)
    out = a[:, None] * q0 + b[:, None] * q1
    return out / np.linalg.norm(out, axis=1, keepdims=True), inside


def lerp_at(stamps: np.ndarray, positions: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Positions interpolated linearly at times ``at`` (clamped at the ends)."""
    return np.column_stack([np.interp(at, stamps, positions[:, i]) for i in range(3)])


def _turned(q_a: np.ndarray, q_b: np.ndarray) -> np.ndarray:
    """Angle (rad) of the rotation between two quaternion streams, element by element."""
    return 2.0 * np.arccos(np.clip(np.abs(np.sum(q_a * q_b, axis=1)), 0.0, 1.0))


def estimate_time_offset(
    ref: Trajectory, est: Trajectory, *, max_offset_s: float = 0.5, lag_s: float = 0.2, step_s: float = 0.005
) -> TimeOffset:
    """The constant clock offset of ``est`` against ``ref`` (see the module docstring).

    On the sparser stream's stamps, the angle turned over ``lag_s`` is compared with the other
    stream's angle over the same interval shifted by a candidate offset (slerp); the offset
    minimising the mean square difference is found on a grid of ``step_s`` over
    ``±max_offset_s`` and refined by golden-section search. Raises ``ValueError`` when the two
    streams share too little time, or turn too little to tell offsets apart."""
    swap = len(est) > len(ref)
    sparse, dense = (ref, est) if swap else (est, ref)
    t = sparse.stamps
    if len(t) < 10 or len(dense) < 2:
        raise ValueError("too few poses to estimate a time offset")
    m = max(1, round(lag_s / max(float(np.median(np.diff(t))), 1e-9)))
    i = np.arange(len(t) - m)
    ang_sparse = _turned(sparse.quats_xyzw[i], sparse.quats_xyzw[i + m])
    t0, t1 = t[i], t[i + m]

    def cost(delta: float) -> tuple[float, int]:
        # sparse = est: the est pose stamped t belongs to ref time t - delta; swapped: the other way.
        s = -delta if not swap else delta
        qa, ina = slerp_at(dense.stamps, dense.quats_xyzw, t0 + s)
        qb, inb = slerp_at(dense.stamps, dense.quats_xyzw, t1 + s)
        ok = ina & inb
        if ok.sum() < 10:
            return float("inf"), int(ok.sum())
        e = _turned(qa[ok], qb[ok]) - ang_sparse[ok]
        return float(np.mean(e * e)), int(ok.sum())

    grid = np.arange(-max_offset_s, max_offset_s + step_s / 2, step_s)
    costs = np.array([cost(float(d))[0] for d in grid])
    if not np.isfinite(costs).any():
        raise ValueError(f"the two trajectories share no time span (no offset within ±{max_offset_s:g} s fits)")
    k = int(np.nanargmin(costs))
    if float(np.std(ang_sparse)) < 1e-4:
        raise ValueError("the trajectory turns too little to estimate a time offset")
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
    g = (np.sqrt(5.0) - 1.0) / 2.0
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    fa, fb = cost(a)[0], cost(b)[0]
    while hi - lo > 1e-5:
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - g * (hi - lo)
            fa = cost(a)[0]
        else:
            lo, a, fa = a, b, fb
            b = lo + g * (hi - lo)
            fb = cost(b)[0]
    best = (lo + hi) / 2.0
    c, n = cost(best)
    return TimeOffset(float(best), float(np.degrees(np.sqrt(c))), n)


def shift(traj: Trajectory, offset_s: float) -> Trajectory:
    """``traj`` with ``offset_s`` taken off its stamps (the estimate on the reference's clock)."""
    ns = None if traj.stamps_ns is None else traj.stamps_ns - np.int64(round(offset_s * 1e9))
    return Trajectory(traj.stamps - offset_s, traj.positions, traj.quats_xyzw, ns, traj.name)


class PoseBuffer:
    """The recent VIO stream, interpolated at a camera frame's time plus a known offset.

    ``add(stamp, pose)`` as VIO poses arrive (4x4 camera-to-VIO); ``at(frame_time)`` gives the
    pose at ``frame_time + offset_s`` (slerp and lerp between the two neighbours), or None when
    that time is outside what the buffer holds."""

    def __init__(self, offset_s: float = 0.0, keep_s: float = 5.0) -> None:
        self.offset_s = offset_s
        self.keep_s = keep_s
        self._d: deque[tuple[float, np.ndarray]] = deque()

    def add(self, stamp: float, pose: np.ndarray) -> None:
        pose = np.asarray(pose, dtype=float)
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise ValueError("a VIO pose is a finite 4x4 matrix")
        if self._d and stamp <= self._d[-1][0]:
            raise ValueError("VIO stamps must increase")
        self._d.append((float(stamp), pose))
        while self._d and self._d[0][0] < stamp - self.keep_s:
            self._d.popleft()

    def at(self, frame_time: float) -> np.ndarray | None:
        t = frame_time + self.offset_s
        if len(self._d) < 2 or not self._d[0][0] <= t <= self._d[-1][0]:
            return None
        stamps = np.array([s for s, _ in self._d])
        poses = np.array([p for _, p in self._d])
        from openflame.protocol.pose import matrix_to_quat

        j = int(np.clip(np.searchsorted(stamps, t, side="right") - 1, 0, len(stamps) - 2))
        q = np.array([matrix_to_quat(poses[j, :3, :3]), matrix_to_quat(poses[j + 1, :3, :3])])
        qi, _ = slerp_at(stamps[j : j + 2], q, np.array([t]))
        out = np.eye(4)
        out[:3, :3] = quat_to_matrix_batch(qi)[0]
        out[:3, 3] = lerp_at(stamps[j : j + 2], poses[j : j + 2, :3, 3], np.array([t]))[0]
        return out
