"""SIFT through pycolmap (COLMAP's CPU SIFT): the default, needs no model files."""

from __future__ import annotations

import threading
from typing import Any, ClassVar

import numpy as np
import pycolmap

from . import Features, l2_normalise


class SiftExtractor:
    name = "sift"
    default_conf: ClassVar[dict[str, Any]] = {
        "max_num_features": 4096,
        "peak_threshold": 0.0066667,
        "num_threads": 1,
        # COLMAP's default -1 first doubles the image: 4x the pixels for the finest octave.
        "first_octave": -1,
    }
    match_conf: ClassVar[dict[str, Any]] = {"ratio": 0.8, "min_similarity": 0.0}

    def __init__(self, conf: dict[str, Any]) -> None:
        self.conf = {**self.default_conf, **conf}
        # pycolmap.Sift keeps scratch buffers: one instance per thread, so requests share no lock.
        self._local = threading.local()

    def _sift(self) -> pycolmap.Sift:
        sift = getattr(self._local, "sift", None)
        if sift is None:
            opts = pycolmap.FeatureExtractionOptions()
            opts.num_threads = int(self.conf["num_threads"])
            opts.max_image_size = 100_000  # the caller resizes; never let COLMAP resize silently
            opts.sift.max_num_features = int(self.conf["max_num_features"])
            opts.sift.peak_threshold = float(self.conf["peak_threshold"])
            opts.sift.first_octave = int(self.conf["first_octave"])
            sift = self._local.sift = pycolmap.Sift(opts, device=pycolmap.Device.cpu)
        return sift

    def extract(self, gray: np.ndarray) -> Features:
        kps, desc = self._sift().extract(np.ascontiguousarray(gray, dtype=np.uint8))
        # pycolmap returns (x, y, scale, orientation) in COLMAP's pixel convention already.
        kps = np.asarray(kps, dtype=np.float32)
        return Features(kps[:, :2].copy(), l2_normalise(desc), kps[:, 2].astype(np.float32))
