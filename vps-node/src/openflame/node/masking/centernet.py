"""CenterNet (MobileNetV3, COCO) from an ONNX file: ``[1,512,512,3]`` RGB 0..255 in, detections out.

The model's ``tower_0/detections`` output is ``[1,100,6]``: x1, y1, x2, y2 in the 512x512
input, score, COCO index; boxes are scaled back to the image's own pixels.
"""

from __future__ import annotations

from typing import Any, ClassVar

import cv2
import numpy as np

from ..models import find_model, onnx_session
from . import Detections


class CenterNetDetector:
    name = "centernet"
    default_conf: ClassVar[dict[str, Any]] = {"model": "centernet_mbv3_coco.onnx", "num_threads": 1}

    def __init__(self, conf: dict[str, Any]) -> None:
        self.conf = {**self.default_conf, **conf}
        self.session = onnx_session(find_model(self.conf["model"]), int(self.conf["num_threads"]))
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        self.size = int(inp.shape[1]) if isinstance(inp.shape[1], int) else 512
        self.output = next(o.name for o in self.session.get_outputs() if o.name.endswith("detections"))

    def detect(self, rgb: np.ndarray) -> Detections:
        h, w = rgb.shape[:2]
        x = cv2.resize(rgb, (self.size, self.size), interpolation=cv2.INTER_AREA).astype(np.float32)[None]
        (det,) = self.session.run([self.output], {self.input_name: x})
        det = det[0]
        boxes = det[:, :4] * np.array([w, h, w, h], np.float32) / self.size
        boxes = np.clip(boxes, 0, [w, h, w, h]).astype(np.float32)
        return Detections(boxes, det[:, 4].astype(np.float32), det[:, 5].astype(np.int64))
