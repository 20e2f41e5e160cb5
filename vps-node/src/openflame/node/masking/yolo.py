"""Detectors exported by ultralytics (``yolo export format=onnx``), with their output decoded here.

Input ``images`` float32 ``[1,3,S,S]``, RGB / 255, letterboxed (aspect kept, centred, padded
with grey 114). Outputs handled, by shape:

* YOLOv8/v9/v11 ``[1, 4+nc, N]``: rows cx, cy, w, h (input pixels), then nc class scores
  (already sigmoid); no objectness. Decoded with class-aware NMS.
* YOLOv5 ``[1, N, 5+nc]``: cx, cy, w, h, objectness, nc class scores (score = obj x cls).
* end-to-end exports (YOLOv10, ``nms=True``) ``[1, K, 6]``: x1, y1, x2, y2, score, class.
"""

from __future__ import annotations

from typing import Any, ClassVar

import cv2
import numpy as np

from ..models import find_model, onnx_session
from . import Detections


def letterbox(rgb: np.ndarray, size: int) -> tuple[np.ndarray, float, tuple[float, float]]:
    """The image resized into size x size (grey padding), the scale and the (x, y) padding."""
    h, w = rgb.shape[:2]
    r = min(size / h, size / w)
    nw, nh = round(w * r), round(h * r)
    px, py = (size - nw) / 2, (size - nh) / 2
    out = np.full((size, size, 3), 114, np.uint8)
    left, top = round(px - 0.1), round(py - 0.1)
    out[top : top + nh, left : left + nw] = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_LINEAR)
    return out, r, (left, top)


def nms(boxes: np.ndarray, scores: np.ndarray, iou: float) -> np.ndarray:
    """Indices kept by greedy non-maximum suppression, best first."""
    order = np.argsort(-scores, kind="stable")
    area = np.prod(np.maximum(boxes[:, 2:] - boxes[:, :2], 0), axis=1)
    keep = []
    while len(order):
        i, rest = order[0], order[1:]
        keep.append(i)
        lt = np.maximum(boxes[i, :2], boxes[rest, :2])
        rb = np.minimum(boxes[i, 2:], boxes[rest, 2:])
        inter = np.prod(np.maximum(rb - lt, 0), axis=1)
        ov = inter / np.maximum(area[i] + area[rest] - inter, 1e-9)
        order = rest[ov <= iou]
    return np.array(keep, np.int64)


def decode(
    out: np.ndarray,
    scale: float,
    pad: tuple[float, float],
    image_size: tuple[int, int],
    min_score: float = 0.25,
    iou: float = 0.45,
    max_det: int = 300,
) -> Detections:
    """Boxes in the original image's pixels from one raw output tensor (batch of one)."""
    out = np.asarray(out, np.float32)
    if out.ndim != 3 or out.shape[0] != 1:
        raise ValueError(f"yolo: expected an output of shape [1, a, b], got {list(out.shape)}")
    a = out[0]
    w, h = image_size
    if a.shape[1] == 6 and a.shape[0] <= 1000:  # end-to-end: already boxes
        boxes, scores, cls = a[:, :4].copy(), a[:, 4], a[:, 5].astype(np.int64)
        keep = scores >= min_score
        boxes, scores, cls = boxes[keep], scores[keep], cls[keep]
    else:
        if a.shape[0] < a.shape[1]:  # v8 layout [4+nc, N]
            a = a.T
            xywh, cls_scores = a[:, :4], a[:, 4:]
        else:  # v5 layout [N, 5+nc]
            xywh, cls_scores = a[:, :4], a[:, 5:] * a[:, 4:5]
        if cls_scores.shape[1] < 1:
            raise ValueError(f"yolo: output of shape {list(out.shape)} has no class scores")
        cls = np.argmax(cls_scores, axis=1)
        scores = cls_scores[np.arange(len(cls)), cls]
        keep = scores >= min_score
        xywh, scores, cls = xywh[keep], scores[keep], cls[keep].astype(np.int64)
        boxes = np.concatenate([xywh[:, :2] - xywh[:, 2:] / 2, xywh[:, :2] + xywh[:, 2:] / 2], axis=1)
        # Class-aware NMS: offset each class's boxes so that different classes never overlap.
        off = boxes + (cls[:, None] * 4096.0)
        k = nms(off, scores, iou)[:max_det]
        boxes, scores, cls = boxes[k], scores[k], cls[k]
    boxes = (boxes - np.array([pad[0], pad[1], pad[0], pad[1]], np.float32)) / scale
    boxes = np.clip(boxes, 0, [w, h, w, h]).astype(np.float32)
    return Detections(boxes, scores.astype(np.float32), cls)


class YoloDetector:
    name = "yolo"
    default_conf: ClassVar[dict[str, Any]] = {"model": "yolov8n.onnx", "num_threads": 1, "iou": 0.45, "size": 640}

    def __init__(self, conf: dict[str, Any]) -> None:
        self.conf = {**self.default_conf, **conf}
        self.session = onnx_session(find_model(self.conf["model"]), int(self.conf["num_threads"]))
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        self.size = int(inp.shape[2]) if isinstance(inp.shape[2], int) else int(self.conf["size"])

    def detect(self, rgb: np.ndarray) -> Detections:
        img, r, pad = letterbox(rgb, self.size)
        x = np.ascontiguousarray((img.astype(np.float32) / 255.0).transpose(2, 0, 1)[None])
        out = self.session.run(None, {self.input_name: x})[0]
        h, w = rgb.shape[:2]
        # Score floor low here; ObjectMasker applies the configured min_score.
        return decode(out, r, pad, (w, h), min_score=0.05, iou=float(self.conf["iou"]))
