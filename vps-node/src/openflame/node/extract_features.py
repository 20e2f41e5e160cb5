"""Step 1: local features (and global descriptors) of every map image.

Writes one ``<name>.npz`` per image under the output folder (keypoints in original-image
pixels, COLMAP convention; descriptors float16; the image size), so an interrupted build resumes
where it stopped and a re-run with the same configuration skips finished images. The folder
records the configuration (``conf.json``); a build with another one is refused there.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from .confidence import encode_thumb
from .extractors import KEYPOINT_OPTION, Features, extractor_class, load_extractor
from .files import atomic_save_npz, atomic_write_text, feature_path
from .images import read_image, resize_max, to_gray
from .masking import Detections, load_masker, points_in_boxes
from .retrieval import load_retrieval

log = logging.getLogger(__name__)


def _extractor_conf(
    name: str, base: dict[str, Any], max_keypoints: int | None, options: dict[str, dict[str, Any]] | None
) -> dict[str, Any]:
    """``base`` with the server's own query options for extractor ``name`` (NodeSettings.query_options)
    merged over it, then its keypoint cap (NodeSettings.query_max_keypoints, never above ``base``'s)."""
    econf = {**base, **(options or {}).get(name, {})}
    key = KEYPOINT_OPTION.get(name)
    if max_keypoints is not None and key is not None:
        have = econf.get(key, extractor_class(name).default_conf[key])
        econf[key] = min(int(have), int(max_keypoints))
    return econf


class QueryFeaturizer:
    """Models loaded once; turns an RGB image into local features and a global descriptor.

    With a ``masking`` entry in the configuration, keypoints inside detected movable objects are
    dropped here, so map building and localization mask alike.
    """

    def __init__(
        self,
        conf: dict[str, Any],
        *,
        query: bool = False,
        max_keypoints: int | None = None,
        options: dict[str, dict[str, Any]] | None = None,
    ) -> None:
        self.conf = conf
        fc, rc = conf["features"], conf["retrieval"]
        # A configuration may extract queries more cheaply than map images (``query_conf``
        # overrides ``conf`` and ``query_resize_max`` overrides ``resize_max`` for queries):
        # map keypoints want accuracy, queries want speed.
        base = {**(fc.get("conf") or {}), **(fc.get("query_conf") or {})} if query else dict(fc.get("conf") or {})
        econf = _extractor_conf(fc["name"], base, max_keypoints, options)
        self._query = query
        self._econf = econf
        self.extractor = load_extractor(fc["name"], econf)
        self.retrieval = load_retrieval(rc["name"], rc.get("conf"))
        self.masker = load_masker(conf.get("masking"))
        self.resize_max = fc.get("query_resize_max", fc.get("resize_max")) if query else fc.get("resize_max")

    def variant(self, max_keypoints: int | None = None, options: dict[str, dict[str, Any]] | None = None):
        """This featurizer with another extractor configuration (the same retrieval and masking
        models, not loaded again); itself when the extractor's options would be the same."""
        other = QueryFeaturizer.__new__(QueryFeaturizer)
        other.__dict__.update(self.__dict__)
        fc = self.conf["features"]
        base = {**(fc.get("conf") or {}), **(fc.get("query_conf") or {})} if self._query else dict(fc.get("conf") or {})
        econf = _extractor_conf(fc["name"], base, max_keypoints, options)
        if econf == self._econf:
            return self
        other._econf = econf
        other.extractor = load_extractor(fc["name"], econf)
        return other

    def local_masked(self, rgb: np.ndarray) -> tuple[Features, np.ndarray, Detections | None]:
        """Kept features, the dropped keypoints [m, 2] and the detections (None without masking)."""
        gray, scale = resize_max(to_gray(rgb), self.resize_max)
        f = self.extractor.extract(gray)
        kps = (f.keypoints * scale).astype(np.float32)
        if self.masker is None:
            return Features(kps, f.descriptors, f.scores), np.zeros((0, 2), np.float32), None
        det = self.masker.detections(rgb)
        drop = points_in_boxes(kps, self.masker.boxes(rgb, det))
        keep = ~drop
        return Features(kps[keep], f.descriptors[keep], f.scores[keep]), kps[drop], det

    def local(self, rgb: np.ndarray) -> Features:
        return self.local_masked(rgb)[0]

    def global_(self, rgb: np.ndarray) -> np.ndarray | None:
        return None if self.retrieval is None else self.retrieval.describe(rgb)


CACHE_CONF = "conf.json"


def _check_cache_conf(out_dir: Path, conf: dict[str, Any]) -> None:
    """Features cached in ``out_dir`` are reused only under the configuration that made them."""
    made = {k: conf.get(k) for k in ("features", "retrieval", "masking")}
    path = out_dir / CACHE_CONF
    if path.exists():
        before = json.loads(path.read_text(encoding="utf-8"))
        if before != json.loads(json.dumps(made)):
            raise ValueError(
                f"{out_dir} holds features made with another configuration ({json.dumps(before, sort_keys=True)}); "
                "use a new work directory (--work-dir) or delete this one"
            )
    else:
        atomic_write_text(path, json.dumps(made, indent=2, sort_keys=True) + "\n")


def main(
    image_dir: Path, names: list[str], out_dir: Path, conf: dict[str, Any], featurizer: QueryFeaturizer | None = None
) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    _check_cache_conf(out_dir, conf)
    todo = [n for n in names if not feature_path(out_dir, n).exists()]
    if len(todo) < len(names):
        log.info("features: %d of %d images already done", len(names) - len(todo), len(names))
    if todo:
        featurizer = featurizer or QueryFeaturizer(conf)
        for name in tqdm(todo, desc="features", unit="img"):
            rgb = read_image(image_dir / name)
            f = featurizer.local(rgb)
            g = featurizer.global_(rgb)
            arrays = {
                "keypoints": f.keypoints,
                "descriptors": f.descriptors.astype(np.float16),
                "scores": f.scores,
                "image_size": np.array(rgb.shape[1::-1], np.int64),
            }
            if g is not None:
                arrays["global"] = g
                # A small JPEG of the image: what render-and-compare confidence warps (see confidence.py).
                arrays["thumb_jpeg"] = encode_thumb(rgb)
            atomic_save_npz(feature_path(out_dir, name), arrays)
    return out_dir


def load_features(out_dir: Path, name: str) -> dict[str, np.ndarray]:
    with np.load(feature_path(out_dir, name)) as z:
        return {k: z[k] for k in z.files}
