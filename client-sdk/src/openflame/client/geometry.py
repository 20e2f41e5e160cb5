"""Rigid and similarity transforms, Umeyama alignment and robust averaging on SO(3) and R^3.

Conventions: a transform maps points of its source frame into its target frame,
``p_target = s * R @ p_source + t`` (``s = 1`` for SE(3)). Poses are 4x4 camera-to-frame
matrices, as in docs/protocol.md §10.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


class AlignmentError(ValueError):
    """Too few or degenerate points for an alignment."""


@dataclass(frozen=True)
class Sim3:
    """``p_target = s * R @ p_source + t``; an SE(3) transform when ``s == 1``."""

    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    s: float = 1.0

    @classmethod
    def from_matrix(cls, T: np.ndarray) -> Sim3:
        """From a 4x4 rigid matrix (no scale)."""
        return cls(np.array(T[:3, :3], dtype=float), np.array(T[:3, 3], dtype=float), 1.0)

    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.s * self.R
        T[:3, 3] = self.t
        return T

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform points given as (N, 3) or (3,)."""
        return self.s * (np.asarray(points) @ self.R.T) + self.t

    def __matmul__(self, other: Sim3) -> Sim3:
        return Sim3(self.R @ other.R, self.s * self.R @ other.t + self.t, self.s * other.s)

    def inverse(self) -> Sim3:
        Rt = self.R.T
        return Sim3(Rt, -(Rt @ self.t) / self.s, 1.0 / self.s)

    def apply_pose(self, T: np.ndarray) -> np.ndarray:
        """A camera-to-source pose (4x4) as a camera-to-target pose; scale moves the centre only."""
        out = np.eye(4)
        out[:3, :3] = self.R @ T[:3, :3]
        out[:3, 3] = self.s * self.R @ T[:3, 3] + self.t
        return out


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues)."""
    w = np.asarray(w, dtype=float)
    th = float(np.linalg.norm(w))
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if th < 1e-12:
        return np.eye(3) + K
    K /= th
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix (stable near 0 and pi)."""
    R = np.asarray(R, dtype=float)
    c = max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0))
    th = math.acos(c)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-7:
        return v / 2.0
    if th > math.pi - 1e-4:
        # Near pi the antisymmetric part vanishes; take the axis from the symmetric part.
        B = (R + np.eye(3)) / 2.0
        i = int(np.argmax(np.diag(B)))
        axis = B[:, i] / math.sqrt(max(B[i, i], 1e-300))
        if v @ axis < 0:
            axis = -axis
        return th * axis / np.linalg.norm(axis)
    return th / (2.0 * math.sin(th)) * v


def so3_log_batch(Rs: np.ndarray) -> np.ndarray:
    """:func:`so3_log` of (N, 3, 3) rotations at once, (N, 3); the rare ones near pi go through
    the scalar path."""
    Rs = np.asarray(Rs, dtype=float)
    c = np.clip((np.trace(Rs, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(c)
    v = np.stack([Rs[:, 2, 1] - Rs[:, 1, 2], Rs[:, 0, 2] - Rs[:, 2, 0], Rs[:, 1, 0] - Rs[:, 0, 1]], axis=1)
    small = th < 1e-7
    k = np.where(small, 0.5, th / (2.0 * np.sin(np.where(small, 1.0, th))))
    out = v * k[:, None]
    for i in np.flatnonzero(th > math.pi - 1e-4):
        out[i] = so3_log(Rs[i])
    return out


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix, in degrees."""
    return math.degrees(float(np.linalg.norm(so3_log(R))))


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius) to a 3x3 matrix."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def umeyama(x: np.ndarray, y: np.ndarray, with_scale: bool = False) -> Sim3:
    """Least-squares ``y ≈ s R x + t`` for (N, 3) point sets (Umeyama 1991, eqs. 34-43).

    Raises :class:`AlignmentError` when the points are too few or their cross-covariance has
    rank below 2 (all points coincide or, for scale, carry no spread).
    """
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3:
        raise AlignmentError(f"point sets must both be (N, 3), got {x.shape} and {y.shape}")
    n = x.shape[0]
    if n < 2:
        raise AlignmentError(f"alignment needs at least 2 points, got {n}")
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    var_x = float(np.sum(xc * xc)) / n
    cov = (yc.T @ xc) / n
    U, d, Vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(float).eps) < 2:
        raise AlignmentError("degenerate point sets (covariance rank < 2): too little motion to align")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(d) @ S) / var_x) if with_scale else 1.0
    return Sim3(R, my - s * R @ mx, s)


def average_rotations(
    Rs: np.ndarray, weights: np.ndarray | None = None, *, robust: bool = True, iters: int = 20
) -> np.ndarray:
    """Robust single-rotation average of (N, 3, 3) rotations.

    Chordal L2 mean (the SVD projection of the weighted sum) as the start, then IRLS for the
    geodesic L1 cost (Weiszfeld on SO(3), Hartley et al. 2011), which discounts outliers.
    """
    Rs = np.asarray(Rs, dtype=float)
    w = np.ones(len(Rs)) if weights is None else np.asarray(weights, dtype=float)
    R = project_to_so3(np.einsum("n,nij->ij", w, Rs))
    if not robust or len(Rs) < 3:
        return R
    for _ in range(iters):
        vs = so3_log_batch(Rs @ R.T)
        norms = np.linalg.norm(vs, axis=1)
        ww = w / np.maximum(norms, 1e-9)
        step = (ww[:, None] * vs).sum(axis=0) / ww.sum()
        R = so3_exp(step) @ R
        if np.linalg.norm(step) < 1e-10:
            break
    return R


def frame_with_up(up: np.ndarray) -> np.ndarray:
    """A rotation ``Q`` with ``Q @ [0, 0, 1] = up`` (unit vector); the other two axes are any
    fixed orthonormal completion, so ``Q`` depends only on ``up``."""
    u = np.asarray(up, dtype=float)
    n = float(np.linalg.norm(u))
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"up axis must be a non-zero finite vector, got {u.tolist()}")
    z = u / n
    a = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def rot_z(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def average_headings(
    Rs: np.ndarray, up_target: np.ndarray, up_source: np.ndarray, weights: np.ndarray | None = None,
    *, iters: int = 30,
) -> np.ndarray:  # fmt: skip
    """Robust average of (N, 3, 3) rotations constrained to map ``up_source`` onto ``up_target``.

    Both frames know their up axis (gravity), so the rotation between them has one degree of
    freedom, the heading about up: ``R = Q_t Rz(theta) Q_s^T``. Each rotation gives the heading
    that fits it best (its tilt disagreement is dropped); the headings are averaged by the
    weighted circular L1 median (IRLS from the weighted circular mean), which discounts outliers.
    """
    Qt, Qs = frame_with_up(up_target), frame_with_up(up_source)
    M = np.einsum("ji,njk,kl->nil", Qt, np.asarray(Rs, dtype=float), Qs)
    th = np.arctan2(M[:, 1, 0] - M[:, 0, 1], M[:, 0, 0] + M[:, 1, 1])
    w = np.ones(len(th)) if weights is None else np.asarray(weights, dtype=float)
    m = math.atan2(float(np.sum(w * np.sin(th))), float(np.sum(w * np.cos(th))))
    if len(th) >= 3:
        for _ in range(iters):
            r = np.angle(np.exp(1j * (th - m)))
            ww = w / np.maximum(np.abs(r), 1e-9)
            step = float(np.sum(ww * r) / np.sum(ww))
            m += step
            if abs(step) < 1e-12:
                break
    return Qt @ rot_z(m) @ Qs.T


def geometric_median(points: np.ndarray, weights: np.ndarray | None = None, *, iters: int = 30) -> np.ndarray:
    """Weighted L1 (geometric median) of (N, 3) points by Weiszfeld's IRLS; robust to outliers."""
    P = np.asarray(points, dtype=float)
    w = np.ones(len(P)) if weights is None else np.asarray(weights, dtype=float)
    m = (w[:, None] * P).sum(axis=0) / w.sum()
    if len(P) < 3:
        return m
    for _ in range(iters):
        d = np.linalg.norm(P - m, axis=1)
        ww = w / np.maximum(d, 1e-9)
        new = (ww[:, None] * P).sum(axis=0) / ww.sum()
        if np.linalg.norm(new - m) < 1e-10:
            return new
        m = new
    return m
