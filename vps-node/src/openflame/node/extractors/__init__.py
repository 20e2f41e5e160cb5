"""Local-feature extractors, found by name (hloc's plugin pattern).

Each plugin module defines a class with ``default_conf`` (a dict) and
``extract(gray: np.ndarray[uint8, HxW]) -> Features``. Keypoints are in COLMAP's pixel
convention (the top-left corner of the top-left pixel is (0, 0), its centre (0.5, 0.5)) and in
the pixels of the image passed in; the step that resized the image scales them back.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from openflame.common import plugins


@dataclass(frozen=True)
class Features:
    keypoints: np.ndarray  # float32 [n, 2]
    descriptors: np.ndarray  # float32 [n, d], L2-normalised rows
    scores: np.ndarray  # float32 [n]


class Extractor(Protocol):
    name: str
    default_conf: dict[str, Any]
    #: the matcher settings that suit these descriptors
    match_conf: dict[str, Any]

    def extract(self, gray: np.ndarray) -> Features: ...


_PLUGINS = {
    "sift": "openflame.node.extractors.sift:SiftExtractor",
    "xfeat": "openflame.node.extractors.xfeat:XFeatExtractor",
}


#: each plugin's option that caps its number of keypoints
KEYPOINT_OPTION = {"sift": "max_num_features", "xfeat": "top_k"}


#: The entry-point group where other distributions add extractors (``name = "module:Class"``).
GROUP = "openflame.extractors"


def available() -> list[str]:
    return plugins.names(_PLUGINS, GROUP)


def load_extractor(name: str, conf: dict[str, Any] | None = None) -> Extractor:
    """The extractor plugin ``name`` configured with ``conf`` over its ``default_conf``."""
    return extractor_class(name)(conf or {})


def extractor_class(name: str) -> type:
    return plugins.load("feature extractor", name, _PLUGINS, GROUP)


def l2_normalise(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
