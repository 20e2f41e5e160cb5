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


# ----------------------------------------------------------------------------- batched forms
#
# The selector and the stitcher score every service of a cycle at once: these take stacks of
# windows, (B, N, ...) arrays with per-answer weights (B, N) where 0 marks an empty slot, and do
# a fixed number of numpy calls however many services there are. Quaternions are [x, y, z, w]
# (docs/protocol.md §10).

# K = 4 q q^T of a rotation's quaternion is linear in the matrix entries (Shepperd): each entry
# of K is one of ten combinations of the nine entries plus a constant.
_K_MAP = np.zeros((9, 10))
_K_CONST = np.zeros(10)
for _col, (_terms, _c) in enumerate(
    [
        ({0: 1, 4: -1, 8: -1}, 1.0), ({0: -1, 4: 1, 8: -1}, 1.0), ({0: -1, 4: -1, 8: 1}, 1.0),
        ({0: 1, 4: 1, 8: 1}, 1.0), ({1: 1, 3: 1}, 0.0), ({2: 1, 6: 1}, 0.0), ({5: 1, 7: 1}, 0.0),
        ({7: 1, 5: -1}, 0.0), ({2: 1, 6: -1}, 0.0), ({3: 1, 1: -1}, 0.0),
    ]
):  # fmt: skip
    for _i, _v in _terms.items():
        _K_MAP[_i, _col] = _v
    _K_CONST[_col] = _c
# rows of K (x, y, z, w): [xx, xy, xz, xw], [xy, yy, yz, yw], [xz, yz, zz, zw], [xw, yw, zw, ww]
_K_LAYOUT = np.array([[0, 4, 5, 7], [4, 1, 6, 8], [5, 6, 2, 9], [7, 8, 9, 3]])


def quat_from_matrix_batch(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations as (..., 4) unit quaternions [x, y, z, w] with w >= 0: the row of
    ``K = 4 q q^T`` with the largest diagonal entry, normalised (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    v = R.reshape(*R.shape[:-2], 9) @ _K_MAP + _K_CONST
    i = np.argmax(v[..., :4], axis=-1)
    q = np.take_along_axis(v, _K_LAYOUT[i], axis=-1)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def quat_to_matrix_batch(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions [x, y, z, w] (normalised first) as (..., 3, 3) rotations."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz, xy, xz, yz, wx, wy, wz = x * x, y * y, z * z, x * y, x * z, y * z, w * x, w * y, w * z
    out = np.stack(
        [1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy), 2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
         2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)], -1,
    )  # fmt: skip
    return out.reshape(*q.shape[:-1], 3, 3)


def project_to_so3_batch(M: np.ndarray) -> np.ndarray:
    """:func:`project_to_so3` of (B, 3, 3) matrices."""
    U, _, Vt = np.linalg.svd(M)
    d = np.where(np.linalg.det(U) * np.linalg.det(Vt) < 0, -1.0, 1.0)
    return (U * np.stack([np.ones_like(d), np.ones_like(d), d], -1)[:, None, :]) @ Vt


def weighted_median(r: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted median of each row of (B, N) values with (B, N) weights, (B,)."""
    rows = np.arange(len(r))[:, None]
    order = np.argsort(r, axis=1)
    rs, cw = r[rows, order], np.cumsum(w[rows, order], axis=1)
    return rs[rows[:, 0], np.argmax(cw >= 0.5 * cw[:, -1:], axis=1)]


def huber_quat_mean(q: np.ndarray, w: np.ndarray, iters: int = 3) -> np.ndarray:
    """Robust weighted average of (B, N, 4) rotations (quaternions), (B, 4).

    Starts from the weighted medoid (the answer with the least weighted sum of angles to the
    others: robust to up to half the weight being outliers), then up to ``iters`` weighted
    chordal means with Huber weights ``min(1, c / angle)`` on each answer's angle to the current
    mean, ``c`` three times the weighted median angle to the medoid: Gaussian noise stays whole
    (the mean is then the plain weighted mean, and the loop ends at once), an outlier's pull is
    bounded. Windows of fewer than three answers take the plain weighted chordal mean."""
    B = len(q)
    rows = np.arange(B)
    ang = 2.0 * np.arccos(np.minimum(np.abs(q @ np.swapaxes(q, 1, 2)), 1.0))  # (B, N, N)
    j = np.argmin(np.where(w > 0, (ang @ w[:, :, None])[..., 0], np.inf), axis=1)
    robust = np.count_nonzero(w > 0, axis=1) >= 3
    m = _quat_wmean(q, w, q[rows, j])
    if not robust.any() or iters <= 0:
        return m
    c = np.maximum(3.0 * weighted_median(ang[rows, j], w), 1e-9)[:, None]
    for _ in range(iters):
        a = 2.0 * np.arccos(np.minimum(np.abs((q @ m[:, :, None])[..., 0]), 1.0))
        far = (a > c) & (w > 0) & robust[:, None]
        if not far.any():
            break
        m = _quat_wmean(q, np.where(far, w * c / np.maximum(a, 1e-12), w), m)
    return m


def _quat_wmean(q: np.ndarray, w: np.ndarray, ref: np.ndarray) -> np.ndarray:
    sg = np.where((q @ ref[:, :, None])[..., 0] < 0, -w, w)
    m = (sg[:, None, :] @ q)[:, 0, :]
    return m / np.sqrt((m * m).sum(axis=-1, keepdims=True))


def huber_mean(P: np.ndarray, w: np.ndarray, iters: int = 3) -> np.ndarray:
    """Robust weighted mean of (B, N, 3) points, (B, 3): as :func:`huber_quat_mean` (weighted
    medoid for the scale, then Huber-weighted means), on distances. Windows of fewer than three
    points take the weighted mean."""
    rows = np.arange(len(P))
    diff = P[:, :, None, :] - P[:, None, :, :]
    D = np.sqrt((diff * diff).sum(axis=-1))  # (B, N, N)
    j = np.argmin(np.where(w > 0, (D @ w[:, :, None])[..., 0], np.inf), axis=1)
    robust = np.count_nonzero(w > 0, axis=1) >= 3
    m = (w[:, None, :] @ P)[:, 0, :] / w.sum(axis=1, keepdims=True)
    if not robust.any() or iters <= 0:
        return m
    c = np.maximum(3.0 * weighted_median(D[rows, j], w), 1e-12)[:, None]
    for _ in range(iters):
        d = P - m[:, None, :]
        d = np.sqrt((d * d).sum(axis=-1))
        far = (d > c) & (w > 0) & robust[:, None]
        if not far.any():
            break
        ww = np.where(far, w * c / np.maximum(d, 1e-15), w)
        m = (ww[:, None, :] @ P)[:, 0, :] / ww.sum(axis=1, keepdims=True)
    return m


def umeyama_batch(
    x: np.ndarray, y: np.ndarray, w: np.ndarray, with_scale: np.ndarray | bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`umeyama` for (B, N, 3) point sets with 0/1 weights (B, N): ``y ≈ s R x + t``.

    Returns ``R`` (B, 3, 3), ``t`` (B, 3), ``s`` (B,) and ``ok`` (B,): False where the weighted
    cross-covariance has rank below 2 (the scalar form's :class:`AlignmentError`)."""
    n = np.maximum(w.sum(axis=1), 1e-300)[:, None]
    wt = w[:, None, :]
    mx, my = (wt @ x)[:, 0, :] / n, (wt @ y)[:, 0, :] / n
    xc, yc = x - mx[:, None, :], y - my[:, None, :]
    cov = np.swapaxes(yc * w[..., None], 1, 2) @ xc / n[:, :, None]
    U, d, Vt = np.linalg.svd(cov)
    ok = np.count_nonzero(d > np.finfo(float).eps, axis=1) >= 2
    S = np.ones((len(x), 3))
    S[:, 2] = np.where(np.linalg.det(U) * np.linalg.det(Vt) < 0, -1.0, 1.0)
    R = (U * S[:, None, :]) @ Vt
    if np.any(with_scale):
        var_x = (w * np.sum(xc * xc, axis=-1)).sum(axis=1) / n[:, 0]
        s = np.where(with_scale, np.sum(d * S, axis=1) / np.where(var_x > 0, var_x, 1.0), 1.0)
    else:
        s = np.ones(len(x))
    t = my - s[:, None] * (R @ mx[:, :, None])[..., 0]
    return R, t, s, ok
