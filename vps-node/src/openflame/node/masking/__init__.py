"""Semantic masking: detect movable objects and drop the keypoints inside their boxes.

A detector plugin defines ``default_conf`` and ``detect(rgb: uint8 HxWx3) -> Detections`` with
boxes in the pixels of the image passed in and COCO class indices (0..79). The
:class:`ObjectMasker` keeps the configured classes above a score, grows each box by a margin
(features on an object's outline describe the object too) and drops keypoints inside any box.
The same masker runs when a map is built and when a query is localized (the map's
configuration records it), so map and query agree on what is masked.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

import numpy as np

from openflame.common import plugins

COCO_CLASSES: tuple[str, ...] = (
    "person", "bicycle", "car", "motorcycle", "airplane", "bus", "train", "truck", "boat", "traffic light",
    "fire hydrant", "stop sign", "parking meter", "bench", "bird", "cat", "dog", "horse", "sheep", "cow",
    "elephant", "bear", "zebra", "giraffe", "backpack", "umbrella", "handbag", "tie", "suitcase", "frisbee",
    "skis", "snowboard", "sports ball", "kite", "baseball bat", "baseball glove", "skateboard", "surfboard",
    "tennis racket", "bottle", "wine glass", "cup", "fork", "knife", "spoon", "bowl", "banana", "apple",
    "sandwich", "orange", "broccoli", "carrot", "hot dog", "pizza", "donut", "cake", "chair", "couch",
    "potted plant", "bed", "dining table", "toilet", "tv", "laptop", "mouse", "remote", "keyboard", "cell phone",
    "microwave", "oven", "toaster", "sink", "refrigerator", "book", "clock", "vase", "scissors", "teddy bear",
    "hair drier", "toothbrush",
)  # fmt: skip
#: The paper's movable classes for offices and public spaces.
DEFAULT_CLASSES = ("person", "chair", "backpack", "handbag", "suitcase", "keyboard", "laptop", "bicycle", "umbrella")


@dataclass(frozen=True)
class Detections:
    boxes: np.ndarray  # float32 [n, 4]: x1, y1, x2, y2 in image pixels
    scores: np.ndarray  # float32 [n]
    classes: np.ndarray  # int64 [n], COCO index

    @staticmethod
    def empty() -> Detections:
        return Detections(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64))

    def names(self) -> list[str]:
        return [COCO_CLASSES[int(c)] if 0 <= c < len(COCO_CLASSES) else str(int(c)) for c in self.classes]


class Detector(Protocol):
    name: str
    default_conf: dict[str, Any]

    def detect(self, rgb: np.ndarray) -> Detections: ...


_PLUGINS = {
    "centernet": "openflame.node.masking.centernet:CenterNetDetector",
    "yolo": "openflame.node.masking.yolo:YoloDetector",
}


#: The entry-point group where other distributions add object detectors.
GROUP = "openflame.detectors"


def available() -> list[str]:
    return plugins.names(_PLUGINS, GROUP)


def class_ids(classes: list[str] | tuple[str, ...]) -> set[int]:
    """COCO indices of class names (or decimal indices); an unknown name is an error naming it."""
    out = set()
    for c in classes:
        if isinstance(c, int) or str(c).isdigit():
            out.add(int(c))
        elif c in COCO_CLASSES:
            out.add(COCO_CLASSES.index(c))
        else:
            raise ValueError(f"masking: unknown class {c!r} (COCO names, e.g. person, chair, backpack)")
    return out


def points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """bool [n]: the point lies inside at least one box (x1, y1, x2, y2; edges included)."""
    if len(points) == 0 or len(boxes) == 0:
        return np.zeros(len(points), bool)
    x, y = points[:, :1], points[:, 1:2]
    inside = (x >= boxes[:, 0]) & (x <= boxes[:, 2]) & (y >= boxes[:, 1]) & (y <= boxes[:, 3])
    return inside.any(axis=1)


class ObjectMasker:
    """A detector plus the class filter; ``boxes(rgb)`` are the (grown) boxes whose keypoints are dropped."""

    default_conf: ClassVar[dict[str, Any]] = {"classes": list(DEFAULT_CLASSES), "min_score": 0.3, "grow": 0.05}

    def __init__(self, name: str, conf: dict[str, Any] | None = None) -> None:
        conf = {**self.default_conf, **(conf or {})}
        self.name = name
        self.conf = conf
        self.classes = class_ids(conf["classes"])
        det_conf = {k: v for k, v in conf.items() if k not in self.default_conf}
        self.detector: Detector = plugins.load("detector", name, _PLUGINS, GROUP)(det_conf)

    def detections(self, rgb: np.ndarray) -> Detections:
        d = self.detector.detect(rgb)
        keep = (d.scores >= float(self.conf["min_score"])) & np.isin(d.classes, sorted(self.classes))
        return Detections(d.boxes[keep], d.scores[keep], d.classes[keep])

    def boxes(self, rgb: np.ndarray, det: Detections | None = None) -> np.ndarray:
        d = det if det is not None else self.detections(rgb)
        if not len(d.boxes):
            return d.boxes
        g = float(self.conf["grow"])
        wh = d.boxes[:, 2:] - d.boxes[:, :2]
        return np.concatenate([d.boxes[:, :2] - g * wh, d.boxes[:, 2:] + g * wh], axis=1).astype(np.float32)


def load_masker(conf: dict[str, Any] | None) -> ObjectMasker | None:
    """``{"name": "centernet"|"yolo", "conf": {...}}`` or None / name "none" (no masking)."""
    if not conf or conf.get("name", "none") == "none":
        return None
    return ObjectMasker(conf["name"], conf.get("conf"))
