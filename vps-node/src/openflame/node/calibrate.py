"""Per-map calibration after a build: the gate's projection head and the pose-confidence models.

``openflame node calibrate MAP --images DIR [--negatives DIR ...] [--head]``:

1. with ``--head`` and negatives: train the gate's projection head (gate.py) on this map's
   descriptors against the negatives' and re-calibrate the gate threshold in that space;
2. localize *positives* (each map image, cropped and rescaled two ways, with the intrinsics
   adjusted: the pose is the map's own) and *negatives* (images of other places), with the gate
   off and an inlier floor of 6 so that wrong places produce poses too;
3. label each pose right/wrong (rule in ``RULE``) and fit both confidence models (confidence.py).

Positives come from the map's own images, so they are easier than real queries (the same
viewpoint, only cropped): the models are optimistic about real queries, never about wrong places.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from . import confidence, gate
from .bundle import MapBundle
from .config import NodeSettings
from .images import image_paths, read_image
from .localizer import Localizer
from .reconstruction import guess_camera

log = logging.getLogger(__name__)
RULE = "right: rotation error < 5 deg and position error < 0.25 x median camera spacing; other places: wrong"


def crop_view(rgb: np.ndarray, cam: pycolmap.Camera, box: tuple[float, float, float, float], scale: float):
    """The crop (fractions x0, y0, x1, y1) resized by ``scale``, and the camera that took it."""
    h, w = rgb.shape[:2]
    x0, y0 = round(box[0] * w), round(box[1] * h)
    x1, y1 = round(box[2] * w), round(box[3] * h)
    sub = rgb[y0:y1, x0:x1]
    size = (max(8, round((x1 - x0) * scale)), max(8, round((y1 - y0) * scale)))
    out = cv2.resize(sub, size, interpolation=cv2.INTER_AREA)
    sx, sy = size[0] / (x1 - x0), size[1] / (y1 - y0)
    params = np.array(cam.params, float)
    fi, pi = list(cam.focal_length_idxs()), list(cam.principal_point_idxs())
    if len(fi) == 1:
        params[fi[0]] *= (sx + sy) / 2
    else:
        params[fi[0]] *= sx
        params[fi[1]] *= sy
    params[pi[0]] = (params[pi[0]] - x0) * sx
    params[pi[1]] = (params[pi[1]] - y0) * sy
    return out, pycolmap.Camera(model=cam.model_name, width=size[0], height=size[1], params=params.tolist())


CROPS = (((0.1, 0.1, 0.9, 0.9), 0.75), ((0.0, 0.05, 0.75, 0.95), 0.6))


def pose_error(R: np.ndarray, t: np.ndarray, R_true: np.ndarray, t_true: np.ndarray) -> tuple[float, float]:
    c = (np.trace(R.T @ R_true) - 1) / 2
    rot = float(np.degrees(np.arccos(np.clip(c, -1, 1))))
    return rot, float(np.linalg.norm(-R.T @ t + R_true.T @ t_true))


def _candidates(loc: Localizer, rgb: np.ndarray) -> list[int]:
    b = loc.bundle
    if b.globals is None or loc.featurizer.retrieval is None:
        return list(range(len(b.images)))
    sims = b.globals @ loc.featurizer.global_(rgb)
    return [int(i) for i in np.argsort(-sims, kind="stable")[: loc.settings.top_k]]


def collect_samples(
    bundle: MapBundle, image_dir: Path, negatives: list[Path], loc: Localizer
) -> tuple[list[confidence.Sample], dict]:
    spacing = bundle.camera_spacing()
    samples, stats = [], {"positives": 0, "positives_posed": 0, "negatives": 0, "negatives_posed": 0}

    def add(rgb, cam, truth):
        e, *_ = loc.estimate(rgb, cam, _candidates(loc, rgb), {})
        if e is None:
            return None
        right = False
        if truth is not None:
            rot, pos = pose_error(e.R, e.t, *truth)
            right = rot < 5.0 and pos < 0.25 * spacing
        sc = loc.pose_scores(rgb, e)
        x_r = np.array([sc.get(k, 0.0) for k in confidence.RENDER_FEATURES])
        samples.append(confidence.Sample(right, confidence.inlier_features(e.num_inliers, e.num_matches), x_r))
        return right

    for m in bundle.images:
        img = bundle.rec.image(m.image_id)
        cam = bundle.rec.cameras[img.camera_id]
        rgb = read_image(Path(image_dir) / m.name)
        T = img.cam_from_world()
        for box, scale in CROPS:
            sub, c = crop_view(rgb, cam, box, scale)
            stats["positives"] += 1
            stats["positives_posed"] += add(sub, c, (T.rotation.matrix(), np.asarray(T.translation))) is not None
    for p in negatives:
        rgb = read_image(p)
        stats["negatives"] += 1
        stats["negatives_posed"] += add(rgb, guess_camera(1, rgb.shape[1], rgb.shape[0]), None) is not None
    return samples, stats


def calibrate_map(bundle_path: Path, image_dir: Path, negatives: list[Path], head: bool = False, seed: int = 0) -> dict:
    """Calibrate ``bundle_path`` in place; returns a summary (what was fitted, on how many samples)."""
    bundle_path = Path(bundle_path)
    bundle = MapBundle(bundle_path)
    bundle_path = bundle.path  # the version in service of a map with versions (versions.py)
    negatives = image_paths(negatives)
    # Samples are localized with the map configuration's own query extraction, not the server's
    # faster query options (docs/node-guide.md "Hot path"): the calibration then does not move with serving speed-ups,
    # and answers from the faster extraction (fewer inliers) score conservatively.
    settings = NodeSettings(
        place_gate=-1.0, min_inliers=6, query_options={}, query_max_keypoints=None, query_retry=False
    )
    loc = Localizer(bundle, settings)
    summary: dict = {"map": str(bundle_path)}
    if head:
        if bundle.globals is None or not negatives:
            raise ValueError("--head needs a configuration with a global descriptor and --negatives images")
        neg_g = np.stack([loc.featurizer.global_(read_image(p)) for p in negatives])
        cal = gate.fit_head_for_bundle(bundle_path, bundle.globals, neg_g, seed=seed)
        summary["gate"] = cal.model_dump()
        loc = Localizer(bundle, settings, loc.featurizer)
    samples, stats = collect_samples(bundle, image_dir, negatives, loc)
    summary["samples"] = stats
    cal = confidence.calibrate(samples, RULE)
    confidence.write_calibration(bundle_path, cal)
    summary["confidence"] = {
        "right": cal.num_right,
        "wrong": cal.num_wrong,
        "auroc_train": cal.auroc_train,
    }
    log.info("calibrated %s: %s", bundle_path, summary)
    return summary
