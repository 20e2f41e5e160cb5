"""Trajectories: TUM and EuRoC (ASL csv) files, timestamp association, ATE after alignment.

A :class:`Trajectory` holds camera-to-frame poses: timestamps in seconds, positions (N, 3)
and Hamilton quaternions as ``[x, y, z, w]`` (N, 4), the order of docs/protocol.md §10.

- TUM: ``timestamp tx ty tz qx qy qz qw`` per line, spaces, ``#`` comments.
- EuRoC / ASL csv: ``#timestamp [ns], p_x, p_y, p_z, q_w, q_x, q_y, q_z[, more columns]``;
  integer nanosecond timestamps are kept exactly (``stamps_ns``) so a round trip loses nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from openflame.protocol.geometry import AlignmentError, Sim3, umeyama
from openflame.protocol.pose import matrix_to_quat, quat_to_matrix


class TrajectoryFormatError(ValueError):
    """A trajectory file is malformed; the message names the file and line."""


@dataclass
class Trajectory:
    stamps: np.ndarray  # (N,) seconds
    positions: np.ndarray  # (N, 3)
    quats_xyzw: np.ndarray  # (N, 4)
    stamps_ns: np.ndarray | None = None  # (N,) int64, when read from nanoseconds
    name: str = ""

    def __post_init__(self) -> None:
        self.stamps = np.asarray(self.stamps, dtype=float)
        self.positions = np.asarray(self.positions, dtype=float).reshape(-1, 3)
        self.quats_xyzw = np.asarray(self.quats_xyzw, dtype=float).reshape(-1, 4)
        n = len(self.stamps)
        if len(self.positions) != n or len(self.quats_xyzw) != n:
            raise ValueError(f"trajectory arrays differ in length: {n}, {len(self.positions)}, {len(self.quats_xyzw)}")
        if not (np.all(np.isfinite(self.stamps)) and np.all(np.isfinite(self.positions))):
            raise ValueError("trajectory holds non-finite stamps or positions")

    def __len__(self) -> int:
        return len(self.stamps)

    @classmethod
    def from_poses(cls, stamps: np.ndarray, poses: np.ndarray, name: str = "") -> Trajectory:
        """From (N, 4, 4) camera-to-frame matrices."""
        poses = np.asarray(poses, dtype=float)
        q = np.array([matrix_to_quat(T[:3, :3]) for T in poses]).reshape(-1, 4)
        return cls(np.asarray(stamps, dtype=float), poses[:, :3, 3], q, name=name)

    def poses(self) -> np.ndarray:
        """(N, 4, 4) camera-to-frame matrices."""
        out = np.tile(np.eye(4), (len(self), 1, 1))
        for i, q in enumerate(self.quats_xyzw):
            out[i, :3, :3] = quat_to_matrix(q)
        out[:, :3, 3] = self.positions
        return out

    def subset(self, idx: np.ndarray | list[int]) -> Trajectory:
        idx = np.asarray(idx, dtype=int)
        ns = None if self.stamps_ns is None else self.stamps_ns[idx]
        return Trajectory(self.stamps[idx], self.positions[idx], self.quats_xyzw[idx], ns, self.name)

    def transformed(self, T: Sim3) -> Trajectory:
        """Every pose mapped by ``T`` (the camera centre scales, orientations rotate)."""
        q = np.array([matrix_to_quat(T.R @ quat_to_matrix(qi)) for qi in self.quats_xyzw]).reshape(-1, 4)
        return Trajectory(self.stamps.copy(), T.apply(self.positions), q, self.stamps_ns, self.name)



def _rows(path: Path, delim: str | None) -> list[tuple[int, list[str]]]:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise TrajectoryFormatError(f"{path}: cannot read: {e}") from e
    out = []
    for no, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        out.append((no, [f.strip() for f in (s.split(delim) if delim else s.split())]))
    if not out:
        raise TrajectoryFormatError(f"{path}: no poses")
    return out


def _floats(path: Path, no: int, fields: list[str]) -> list[float]:
    try:
        vals = [float(f) for f in fields]
    except ValueError as e:
        raise TrajectoryFormatError(f"{path}:{no}: not a number: {e}") from e
    if not all(math.isfinite(v) for v in vals):
        raise TrajectoryFormatError(f"{path}:{no}: non-finite value")
    return vals


def _check_quats(path: Path, q: np.ndarray, lines: list[int]) -> np.ndarray:
    n = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(np.abs(n - 1.0) > 1e-2)
    if len(bad):
        raise TrajectoryFormatError(f"{path}:{lines[bad[0]]}: quaternion norm {n[bad[0]]:.4f} is not 1")
    return q


def read_tum(path: str | Path) -> Trajectory:
    path = Path(path)
    stamps, pos, quat, lines = [], [], [], []
    for no, f in _rows(path, None):
        if len(f) != 8:
            raise TrajectoryFormatError(f"{path}:{no}: TUM lines have 8 fields (t tx ty tz qx qy qz qw), got {len(f)}")
        v = _floats(path, no, f)
        stamps.append(v[0])
        pos.append(v[1:4])
        quat.append(v[4:8])
        lines.append(no)
    q = _check_quats(path, np.array(quat), lines)
    return Trajectory(np.array(stamps), np.array(pos), q, name=path.stem)


def write_tum(path: str | Path, traj: Trajectory) -> None:
    with Path(path).open("w", encoding="utf-8") as fh:
        fh.write("# timestamp tx ty tz qx qy qz qw\n")
        for t, p, q in zip(traj.stamps, traj.positions, traj.quats_xyzw, strict=True):
            # repr of a Python float is the shortest string that reads back to the same double.
            fh.write(" ".join(repr(float(v)) for v in (t, *p, *q)) + "\n")


def read_euroc(path: str | Path) -> Trajectory:
    path = Path(path)
    ns, pos, quat, lines = [], [], [], []
    for no, f in _rows(path, ","):
        if len(f) < 8:
            raise TrajectoryFormatError(f"{path}:{no}: EuRoC rows have at least 8 fields (t_ns, p xyz, q wxyz)")
        try:
            ns.append(int(f[0]))
        except ValueError as e:
            raise TrajectoryFormatError(f"{path}:{no}: timestamp {f[0]!r} is not integer nanoseconds") from e
        v = _floats(path, no, f[1:8])
        pos.append(v[0:3])
        quat.append([v[4], v[5], v[6], v[3]])
        lines.append(no)
    q = _check_quats(path, np.array(quat), lines)
    ns_arr = np.array(ns, dtype=np.int64)
    return Trajectory(ns_arr.astype(float) / 1e9, np.array(pos), q, ns_arr, name=path.stem)


def write_euroc(path: str | Path, traj: Trajectory) -> None:
    ns = traj.stamps_ns if traj.stamps_ns is not None else np.round(traj.stamps * 1e9).astype(np.int64)
    with Path(path).open("w", encoding="utf-8") as fh:
        fh.write("#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []\n")
        for t, p, q in zip(ns, traj.positions, traj.quats_xyzw, strict=True):
            fh.write(",".join([str(int(t))] + [repr(float(v)) for v in (*p, q[3], q[0], q[1], q[2])]) + "\n")


def read_trajectory(path: str | Path) -> Trajectory:
    """TUM or EuRoC, told apart by the extension (``.csv`` is EuRoC)."""
    return read_euroc(path) if Path(path).suffix.lower() == ".csv" else read_tum(path)


def associate(a: np.ndarray, b: np.ndarray, max_diff: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Indices (ia, ib) pairing each stamp of ``a`` with the nearest stamp of ``b`` within ``max_diff``.

    Ties go to the earlier stamp of ``b``. ``b`` must be sorted (trajectory files are).
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if len(b) == 0 or len(a) == 0:
        return np.empty(0, dtype=int), np.empty(0, dtype=int)
    if np.any(np.diff(b) < 0):
        raise ValueError("stamps to associate with must be sorted")
    j = np.clip(np.searchsorted(b, a, side="right"), 0, len(b) - 1)
    up = b[j] - a
    lo = np.where(j > 0, a - b[np.maximum(j - 1, 0)], np.inf)
    use_up = (up <= max_diff) & (up < lo) & (up >= 0)
    use_lo = ~use_up & (lo <= max_diff) & (lo >= 0)
    # j clamped to the last stamp with a beyond it: up < 0, and that stamp is the lower neighbour.
    beyond = up < 0
    use_beyond = beyond & (-up <= max_diff)
    ia = np.flatnonzero(use_up | use_lo | use_beyond)
    ib = np.where(use_up, j, np.where(use_beyond, j, j - 1))[ia]
    return ia, ib


def associate_trajectories(ref: Trajectory, est: Trajectory, max_diff: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i_ref, i_est): every pose of the sparser trajectory with its nearest in time.

    Starting from the sparser one keeps all of its poses that have a partner (as evo does).
    """
    if len(est) <= len(ref):
        ie, ir = associate(est.stamps, ref.stamps, max_diff)
    else:
        ir, ie = associate(ref.stamps, est.stamps, max_diff)
    return ir, ie


@dataclass(frozen=True)
class AteResult:
    rmse: float
    mean: float
    median: float
    max: float
    n: int
    transform: Sim3  # maps the estimate into the reference frame
    errors: np.ndarray


def ate(
    ref: Trajectory, est: Trajectory, *, align: str = "se3", max_diff: float = 0.01, associated: bool = False
) -> AteResult:
    """Absolute trajectory error (translation part) of ``est`` against ``ref``.

    ``align``: ``se3`` (Umeyama, rigid), ``sim3`` (with scale) or ``none``. Unless
    ``associated``, poses are first paired by timestamp (:func:`associate_trajectories`).
    """
    if align not in ("se3", "sim3", "none"):
        raise ValueError(f"align must be 'se3', 'sim3' or 'none', got {align!r}")
    if associated:
        if len(ref) != len(est):
            raise ValueError("associated trajectories must have equal length")
        r, e = ref.positions, est.positions
    else:
        ir, ie = associate_trajectories(ref, est, max_diff)
        if len(ir) == 0:
            raise AlignmentError(f"no timestamps of the two trajectories are within {max_diff} s")
        r, e = ref.positions[ir], est.positions[ie]
    T = Sim3() if align == "none" else umeyama(e, r, with_scale=align == "sim3")
    err = np.linalg.norm(T.apply(e) - r, axis=1)
    return AteResult(
        float(np.sqrt(np.mean(err**2))),
        float(err.mean()),
        float(np.median(err)),
        float(err.max()),
        len(err),
        T,
        err,
    )
