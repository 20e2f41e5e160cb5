"""XFeat (CVPR 2024) keypoints and descriptors from its ONNX backbone on onnxruntime.

The backbone gives dense descriptors at 1/8 resolution, 65-way keypoint logits per 8x8 cell
and a reliability map; detection and sampling follow the reference implementation
(softmax, cell-to-pixel shuffle, 5x5 non-maximum suppression, score = keypoint x
reliability, bilinear descriptor sampling), with three additions for SfM-grade accuracy:

- ``shifts``: XFeat's keypoint head sees one 8x8 cell at a time, so its peaks snap to the cell
  grid (twice as many on a cell's border columns as inside). The score map is averaged over
  copies of the image shifted by a few pixels (each unshifted back), so the grid no longer
  biases where a corner is found.
- ``subpixel``: each peak is refined to sub-pixel precision with a separable Gaussian
  (log-parabola) fit to its 3x3 neighbourhood of the averaged score map.
- ``scales``: detection and description at several image scales (keypoints of all of them,
  the ``top_k`` best by score). XFeat is not scale-invariant; without this, photos of the same
  facade taken at 2-3x different zoom match repeated structures (windows, columns) one period
  off along the epipolar lines, which two-view verification cannot reject.
"""

from __future__ import annotations

from typing import Any, ClassVar

import cv2
import numpy as np

from ..models import find_model, onnx_session
from . import Features, l2_normalise


def _bilinear(fmap: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Sample a [C, h, w] map at continuous (x, y) of its own grid (pixel centres at integers)."""
    _, h, w = fmap.shape
    x = np.clip(xy[:, 0], 0, w - 1)
    y = np.clip(xy[:, 1], 0, h - 1)
    x0 = np.floor(x).astype(int)
    y0 = np.floor(y).astype(int)
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    ax, ay = (x - x0)[None], (y - y0)[None]
    return (
        fmap[:, y0, x0] * (1 - ax) * (1 - ay)
        + fmap[:, y0, x1] * ax * (1 - ay)
        + fmap[:, y1, x0] * (1 - ax) * ay
        + fmap[:, y1, x1] * ax * ay
    ).T


def _score_map(logits: np.ndarray) -> np.ndarray:
    """Full-resolution keypoint probabilities [8 hc, 8 wc] from the [65, hc, wc] cell logits."""
    hc, wc = logits.shape[1:]
    e = np.exp(logits - logits.max(axis=0, keepdims=True))
    scores = (e / e.sum(axis=0, keepdims=True))[:64]
    # Channel k of a cell is pixel (k // 8, k % 8) of that 8x8 block.
    return scores.reshape(8, 8, hc, wc).transpose(2, 0, 3, 1).reshape(hc * 8, wc * 8)


def _subpixel(full: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Offsets [n, 2] in (-0.5, 0.5) of the peaks at (xs, ys): a parabola through log-scores per axis
    (the map's edge repeated beyond it). Logarithms of the five scores per peak only, not of the map."""
    h, w = full.shape

    def v(y: np.ndarray, x: np.ndarray) -> np.ndarray:
        return np.log(np.maximum(full[np.clip(y, 0, h - 1), np.clip(x, 0, w - 1)], 1e-12))

    c = v(ys, xs)
    out = []
    for lo, hi in ((v(ys, xs - 1), v(ys, xs + 1)), (v(ys - 1, xs), v(ys + 1, xs))):
        curv = lo - 2 * c + hi
        ok = curv < -1e-9  # a maximum along this axis (not flat)
        out.append(np.where(ok, 0.5 * (lo - hi) / np.where(ok, curv, -1.0), 0.0).clip(-0.5, 0.5))
    return np.stack(out, axis=1).astype(np.float32)


class XFeatExtractor:
    name = "xfeat"
    default_conf: ClassVar[dict[str, Any]] = {
        "model": "xfeat_backbone.onnx",
        "top_k": 4096,
        "detection_threshold": 0.05,
        "num_threads": 1,
        "subpixel": True,
        # (dx, dy) pixel shifts whose score maps are averaged with the unshifted one ([]: off).
        "shifts": [],
        # image scales detected and described (1.0 only: single scale).
        "scales": [1.0],
    }
    # XFeat's own matcher: mutual nearest neighbours above cosine 0.82.
    match_conf: ClassVar[dict[str, Any]] = {"ratio": 1.0, "min_similarity": 0.82}

    def __init__(self, conf: dict[str, Any]) -> None:
        self.conf = {**self.default_conf, **conf}
        self.session = onnx_session(find_model(self.conf["model"]), int(self.conf["num_threads"]))

    def extract(self, gray: np.ndarray) -> Features:
        top_k = int(self.conf["top_k"])
        parts = [self._extract(gray, float(s), top_k) for s in self.conf["scales"]]
        if len(parts) == 1:
            return parts[0]
        kps = np.concatenate([p.keypoints for p in parts])
        desc = np.concatenate([p.descriptors for p in parts])
        score = np.concatenate([p.scores for p in parts])
        order = np.argsort(-score, kind="stable")[:top_k]
        return Features(kps[order], desc[order], score[order])

    def _extract(self, gray: np.ndarray, scale: float, top_k: int) -> Features:
        """Features of ``gray`` resized by ``scale`` (to sides that are multiples of 32), in ``gray``'s pixels."""
        H, W = gray.shape
        # The backbone needs sides that are multiples of 32.
        h32, w32 = max(32, int(H * scale) // 32 * 32), max(32, int(W * scale) // 32 * 32)
        img = cv2.resize(gray, (w32, h32), interpolation=cv2.INTER_AREA) if (h32, w32) != (H, W) else gray
        x = (img.astype(np.float32) / 255.0)[None, None]
        feats, logits, heat = self.session.run(["feats", "keypoint_logits", "heatmap"], {"image": x})
        feats, heat = feats[0], heat[0]
        full = _score_map(logits[0])
        shifts = [(int(dx), int(dy)) for dx, dy in self.conf["shifts"]]
        if shifts:
            acc = full * (1 + len(shifts))
            for dx, dy in shifts:
                # Pixel (y, x) of the shifted copy is pixel (y + dy, x + dx) of img.
                moved = np.pad(img[dy:, dx:], ((0, dy), (0, dx)), mode="reflect")
                (lg,) = self.session.run(["keypoint_logits"], {"image": (moved.astype(np.float32) / 255.0)[None, None]})
                acc[dy:, dx:] += _score_map(lg[0])[: h32 - dy, : w32 - dx] - full[dy:, dx:]
            full = acc / (1 + len(shifts))
        local_max = cv2.dilate(full, np.ones((5, 5), np.uint8))
        ys, xs = np.nonzero((full == local_max) & (full > float(self.conf["detection_threshold"])))
        if len(xs) == 0:
            return Features(np.zeros((0, 2), np.float32), np.zeros((0, 64), np.float32), np.zeros(0, np.float32))
        pix = np.stack([xs, ys], axis=1).astype(np.float32)
        # Reliability and descriptors live on the 1/8 grid: pixel centre p maps to (p + 0.5) / 8 - 0.5.
        grid = (pix + 0.5) / 8.0 - 0.5
        score = full[ys, xs] * _bilinear(heat, grid)[:, 0]
        order = np.argsort(-score, kind="stable")[:top_k]
        pix, grid, score = pix[order], grid[order], score[order]
        if self.conf["subpixel"]:
            pix = pix + _subpixel(full, xs[order], ys[order])
        desc = l2_normalise(_bilinear(l2_normalise(feats.reshape(64, -1).T).T.reshape(feats.shape), grid))
        # To COLMAP's convention, in pixels of the image passed in.
        kps = (pix + 0.5) * np.array([W / w32, H / h32], dtype=np.float32)
        return Features(kps.astype(np.float32), desc, score.astype(np.float32))
