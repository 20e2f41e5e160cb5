"""MobileNetV2 (ImageNet) with GeM pooling: a global descriptor from an ONNX file (MIT)."""

from __future__ import annotations

from typing import Any, ClassVar

import cv2
import numpy as np

from ..models import find_model, onnx_session

_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
_STD = np.array([0.229, 0.224, 0.225], np.float32)


class MobileNetGeM:
    name = "gem"
    default_conf: ClassVar[dict[str, Any]] = {
        "model": "mobilenetv2_imagenet_embed.onnx",
        "resize_max": 320,
        "num_threads": 1,
    }

    def __init__(self, conf: dict[str, Any]) -> None:
        self.conf = {**self.default_conf, **conf}
        self.session = onnx_session(find_model(self.conf["model"]), int(self.conf["num_threads"]))

    def describe(self, rgb: np.ndarray) -> np.ndarray:
        h, w = rgb.shape[:2]
        s = float(self.conf["resize_max"]) / max(h, w)
        img = cv2.resize(rgb, (max(32, round(w * s)), max(32, round(h * s))), interpolation=cv2.INTER_AREA)
        x = ((img.astype(np.float32) / 255.0 - _MEAN) / _STD).transpose(2, 0, 1)[None]
        (vec,) = self.session.run(["gem_l2_1280"], {"image": np.ascontiguousarray(x)})
        v = vec[0].astype(np.float32)
        return v / max(float(np.linalg.norm(v)), 1e-12)
