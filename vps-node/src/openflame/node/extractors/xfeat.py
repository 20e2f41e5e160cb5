"""XFeat (CVPR 2024) keypoints and descriptors from its ONNX backbone on onnxruntime.

The backbone gives dense descriptors at 1/8 resolution, 65-way keypoint logits per 8x8 cell
and a reliability map; detection and sampling follow the reference implementation
(softmax, cell-to-pixel shuffle, 5x5 non-maximum suppression, score = keypoint x
reliability, bilinear descriptor sampling).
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


class XFeatExtractor:
    name = "xfeat"
    default_conf: ClassVar[dict[str, Any]] = {
        "model": "xfeat_backbone.onnx",
        "top_k": 4096,
        "detection_threshold": 0.05,
        "num_threads": 1,
    }
    # XFeat's own matcher: mutual nearest neighbours above cosine 0.82.
    match_conf: ClassVar[dict[str, Any]] = {"ratio": 1.0, "min_similarity": 0.82}

    def __init__(self, conf: dict[str, Any]) -> None:
        self.conf = {**self.default_conf, **conf}
        self.session = onnx_session(find_model(self.conf["model"]), int(self.conf["num_threads"]))

    def extract(self, gray: np.ndarray) -> Features:
        H, W = gray.shape
        # The backbone needs sides that are multiples of 32.
        h32, w32 = max(32, (H // 32) * 32), max(32, (W // 32) * 32)
        img = cv2.resize(gray, (w32, h32), interpolation=cv2.INTER_AREA) if (h32, w32) != (H, W) else gray
        x = (img.astype(np.float32) / 255.0)[None, None]
        feats, logits, heat = self.session.run(["feats", "keypoint_logits", "heatmap"], {"image": x})
        feats, logits, heat = feats[0], logits[0], heat[0]
        hc, wc = logits.shape[1:]
        e = np.exp(logits - logits.max(axis=0, keepdims=True))
        scores = (e / e.sum(axis=0, keepdims=True))[:64]
        # Channel k of a cell is pixel (k // 8, k % 8) of that 8x8 block.
        full = scores.reshape(8, 8, hc, wc).transpose(2, 0, 3, 1).reshape(hc * 8, wc * 8)
        local_max = cv2.dilate(full, np.ones((5, 5), np.uint8))
        ys, xs = np.nonzero((full == local_max) & (full > float(self.conf["detection_threshold"])))
        if len(xs) == 0:
            return Features(np.zeros((0, 2), np.float32), np.zeros((0, 64), np.float32), np.zeros(0, np.float32))
        pix = np.stack([xs, ys], axis=1).astype(np.float32)
        # Reliability and descriptors live on the 1/8 grid: pixel centre p maps to (p + 0.5) / 8 - 0.5.
        grid = (pix + 0.5) / 8.0 - 0.5
        score = full[ys, xs] * _bilinear(heat, grid)[:, 0]
        order = np.argsort(-score, kind="stable")[: int(self.conf["top_k"])]
        pix, grid, score = pix[order], grid[order], score[order]
        desc = l2_normalise(_bilinear(l2_normalise(feats.reshape(64, -1).T).T.reshape(feats.shape), grid))
        # To COLMAP's convention, in pixels of the image passed in.
        kps = (pix + 0.5) * np.array([W / w32, H / h32], dtype=np.float32)
        return Features(kps.astype(np.float32), desc, score.astype(np.float32))
