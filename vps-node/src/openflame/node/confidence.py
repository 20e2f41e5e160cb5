"""Pose confidence in [0, 1] that means the same on every node: P(the pose is right).

Two methods, each a logistic model calibrated per map (``confidence.json`` in the bundle):

* ``inlier-calibrated``: features log(1 + inliers) and the inlier ratio (inliers / 2D-3D matches).
* ``render-compare``: the map is rendered at the estimated pose by warping the map image that
  sees most of the map points visible from that pose (a homography fitted from its keypoints to
  the points' projections) and compared with the query: the global-descriptor cosine, the
  fraction of the query the render covers, and the normalised cross-correlation of the blurred
  grey images over that part (the descriptor is nearly blind to a shifted view; the NCC is not).
  Independent of the matcher.

Calibration (``openflame node calibrate``): positives are the map's own images, cropped and
rescaled (their pose is known: the map's), negatives are images of other places (neighbouring
maps); each is localized with the gate off and a low inlier floor, so that wrong places yield
(wrong) poses too. A sample is labelled right when its rotation error is under 5 degrees and its
position error under 0.25 x the map's median camera spacing. Without a calibration the node
answers ``inlier-logistic`` (a fixed heuristic in the inlier count), as before.
"""

from __future__ import annotations

import io
import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from PIL import Image
from pydantic import BaseModel, ConfigDict

from .files import atomic_write_text

CONFIDENCE_FILE = "confidence.json"
THUMB_SIZE = 320


class Logistic(BaseModel):
    """p = sigmoid(w . (x - mean) / std + b)."""

    model_config = ConfigDict(extra="forbid")

    features: list[str]
    mean: list[float]
    std: list[float]
    w: list[float]
    b: float

    def predict(self, x: np.ndarray) -> np.ndarray:
        z = (np.atleast_2d(x) - np.array(self.mean)) / np.array(self.std) @ np.array(self.w) + self.b
        return 1.0 / (1.0 + np.exp(-z))


def fit_logistic(X: np.ndarray, y: np.ndarray, names: list[str], l2: float = 1.0, iters: int = 50) -> Logistic:
    """L2-regularised logistic regression by Newton's method (separable data stays finite)."""
    X, y = np.asarray(X, float), np.asarray(y, float)
    if len(set(y.tolist())) < 2:
        raise ValueError(f"confidence calibration needs right and wrong samples; got only label {y[0]:.0f}")
    mean, std = X.mean(0), X.std(0) + 1e-6
    Z = np.hstack([(X - mean) / std, np.ones((len(X), 1))])
    theta = np.zeros(Z.shape[1])
    reg = np.diag([l2] * X.shape[1] + [1e-6])
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-Z @ theta))
        g = Z.T @ (p - y) + reg @ theta
        Hm = Z.T @ (Z * (p * (1 - p))[:, None]) + reg
        step = np.linalg.solve(Hm, g)
        theta -= step
        if np.abs(step).max() < 1e-8:
            break
    return Logistic(features=names, mean=mean.tolist(), std=std.tolist(), w=theta[:-1].tolist(), b=float(theta[-1]))


def auroc(pos: np.ndarray, neg: np.ndarray) -> float:
    """P(score of a random positive > a random negative), ties count half."""
    pos, neg = np.asarray(pos, float), np.asarray(neg, float)
    if not len(pos) or not len(neg):
        return float("nan")
    gt = (pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()
    return float(gt / (len(pos) * len(neg)))


class ConfidenceCalibration(BaseModel):
    model_config = ConfigDict(extra="forbid")

    inlier: Logistic | None = None
    render: Logistic | None = None
    num_right: int
    num_wrong: int
    rule: str
    auroc_train: dict[str, float] = {}
    created: float


def write_calibration(bundle_path: Path, cal: ConfidenceCalibration) -> None:
    atomic_write_text(Path(bundle_path) / CONFIDENCE_FILE, cal.model_dump_json(indent=2))


def load_calibration(bundle_path: Path) -> ConfidenceCalibration | None:
    p = Path(bundle_path) / CONFIDENCE_FILE
    return ConfidenceCalibration.model_validate_json(p.read_text(encoding="utf-8")) if p.is_file() else None


def inlier_features(num_inliers: int, num_matches: int) -> np.ndarray:
    return np.array([math.log1p(num_inliers), num_inliers / max(num_matches, 1)])


INLIER_FEATURES = ["log1p_inliers", "inlier_ratio"]
RENDER_FEATURES = ["render_cosine", "render_coverage", "render_ncc"]


def count_inliers(
    pts2d: np.ndarray, pts3d: np.ndarray, camera: pycolmap.Camera, R: np.ndarray, t: np.ndarray, max_error: float
) -> int:
    """2D-3D matches whose reprojection under (R, t) (cam_from_world) is within ``max_error`` px."""
    if not len(pts2d):
        return 0
    Xc = pts3d @ R.T + t
    front = Xc[:, 2] > 1e-6
    uv = np.full((len(Xc), 2), np.inf)
    if front.any():
        uv[front] = camera.img_from_cam(Xc[front])
    return int((np.linalg.norm(uv - pts2d, axis=1) <= max_error).sum())


def encode_thumb(rgb: np.ndarray) -> np.ndarray:
    """A JPEG thumbnail (long side 320) as uint8 bytes, kept in the map's feature files for rendering."""
    h, w = rgb.shape[:2]
    s = THUMB_SIZE / max(h, w)
    small = cv2.resize(rgb, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    buf = io.BytesIO()
    Image.fromarray(small).save(buf, "JPEG", quality=85)
    return np.frombuffer(buf.getvalue(), np.uint8)


def decode_thumb(data: np.ndarray) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data.tobytes())).convert("RGB"))


@dataclass
class Render:
    image: np.ndarray | None  # the render at thumbnail scale, zero outside ``valid``
    query: np.ndarray | None  # the query at the same scale, zero outside ``valid``
    coverage: float
    source: str | None  # map image warped
    cosine: float
    ncc: float = 0.0

    def features(self) -> np.ndarray:
        return np.array([self.cosine, self.coverage, self.ncc])


def masked_ncc(a: np.ndarray, b: np.ndarray, valid: np.ndarray) -> float:
    """Normalised cross-correlation of two grey images (blurred) over ``valid``."""
    ga = cv2.GaussianBlur(cv2.cvtColor(a, cv2.COLOR_RGB2GRAY).astype(np.float32), (0, 0), 2.0)[valid]
    gb = cv2.GaussianBlur(cv2.cvtColor(b, cv2.COLOR_RGB2GRAY).astype(np.float32), (0, 0), 2.0)[valid]
    ga, gb = ga - ga.mean(), gb - gb.mean()
    den = float(np.sqrt((ga * ga).sum() * (gb * gb).sum()))
    return float((ga * gb).sum() / den) if den > 0 else 0.0


class RenderCompare:
    """Renders the map at a pose by warping its best-covering map image; compares by global descriptor."""

    def __init__(self, bundle, describe) -> None:
        self.bundle = bundle
        self.describe = describe  # rgb -> L2-normalised global descriptor

    def render(self, rgb: np.ndarray, camera: pycolmap.Camera, R: np.ndarray, t: np.ndarray) -> Render:
        b = self.bundle
        h, w = rgb.shape[:2]
        Xc = b.xyz @ R.T + t
        front = Xc[:, 2] > 1e-6
        uv = np.full((len(Xc), 2), -1.0)
        if front.any():
            uv[front] = camera.img_from_cam(Xc[front])
        vis = front & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        best, best_rows = None, None
        for m in b.images:
            if m.thumb is None:
                continue
            rows = b.rows(m.point3D_ids)
            sel = vis[rows]
            if sel.sum() >= 8 and (best_rows is None or sel.sum() > best_rows[1].sum()):
                best, best_rows = m, (rows, sel)
        if best is None:
            return Render(None, None, 0.0, None, 0.0)
        rows, sel = best_rows
        src, dst = best.keypoints[sel].astype(np.float32), uv[rows[sel]].astype(np.float32)
        Hm, _ = cv2.findHomography(src, dst, cv2.RANSAC, 0.01 * max(w, h))
        if Hm is None:
            return Render(None, None, 0.0, best.name, 0.0)
        thumb = decode_thumb(best.thumb)
        mw, mh = best.image_size
        s_m = np.diag([thumb.shape[1] / mw, thumb.shape[0] / mh, 1.0])
        s_q = THUMB_SIZE / max(w, h)
        size = (max(1, round(w * s_q)), max(1, round(h * s_q)))
        H_t = np.diag([size[0] / w, size[1] / h, 1.0]) @ Hm @ np.linalg.inv(s_m)
        render = cv2.warpPerspective(thumb, H_t, size, flags=cv2.INTER_LINEAR, borderValue=0)
        valid = cv2.warpPerspective(np.ones(thumb.shape[:2], np.uint8), H_t, size, flags=cv2.INTER_NEAREST) > 0
        coverage = float(valid.mean())
        if coverage < 0.02:
            return Render(None, None, coverage, best.name, 0.0)
        q = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        ncc = masked_ncc(q, render, valid)
        q[~valid] = 0
        render[~valid] = 0
        cos = float(self.describe(q) @ self.describe(render))
        return Render(render, q, coverage, best.name, cos, ncc)


@dataclass
class Sample:
    right: bool
    inlier_x: np.ndarray
    render_x: np.ndarray


def calibrate(samples: list[Sample], rule: str) -> ConfidenceCalibration:
    y = np.array([s.right for s in samples], float)
    Xi = np.array([s.inlier_x for s in samples])
    Xr = np.array([s.render_x for s in samples])
    inl = fit_logistic(Xi, y, INLIER_FEATURES)
    ren = fit_logistic(Xr, y, RENDER_FEATURES)
    pi, pr = inl.predict(Xi), ren.predict(Xr)
    return ConfidenceCalibration(
        inlier=inl,
        render=ren,
        num_right=int(y.sum()),
        num_wrong=int(len(y) - y.sum()),
        rule=rule,
        auroc_train={"inlier": auroc(pi[y == 1], pi[y == 0]), "render": auroc(pr[y == 1], pr[y == 0])},
        created=time.time(),
    )
