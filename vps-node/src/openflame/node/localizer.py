"""The localization hot path: place gate, local features, retrieval, 2D-3D matches, PnP.

One :class:`Localizer` holds the models and the map for the life of the server. It keeps no
mutable state between requests (per-thread SIFT buffers aside), so requests run concurrently
without a lock; pycolmap, onnxruntime and numpy's BLAS release the GIL in their heavy parts.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import pycolmap

from openflame.protocol.localization import Confidence, Inliers, LocalizationRequest, LocalizationResponse
from openflame.protocol.pose import from_cam_from_world, map_pose_to_geopose

from .bundle import MapBundle
from .config import NodeSettings
from .extract_features import QueryFeaturizer
from .matching import match_mutual_nn

CONFIDENCE_METHOD = "inlier-logistic"


class RequestError(ValueError):
    """The request is malformed in a way the client can fix; the message names the field."""


def inlier_confidence(num_inliers: int, min_inliers: int) -> float:
    """Logistic in the inlier count: 0.5 at twice the minimum. A heuristic, not calibrated on errors."""
    n0 = 2.0 * min_inliers
    return float(1.0 / (1.0 + math.exp(-(num_inliers - n0) / (0.25 * n0))))


def camera_from_request(req: LocalizationRequest, width: int, height: int) -> pycolmap.Camera:
    k = req.intrinsics
    if (k.width, k.height) != (width, height):
        raise RequestError(
            f"request.intrinsics: width x height is {k.width}x{k.height} but the image is {width}x{height}"
        )
    cam = pycolmap.Camera(model=k.model, width=k.width, height=k.height, params=list(k.params))
    if cam.has_bogus_params(0.1, 10.0, 1.0):
        raise RequestError("request.intrinsics: implausible parameters (focal length or distortion out of range)")
    return cam


class Localizer:
    def __init__(self, bundle: MapBundle, settings: NodeSettings, featurizer: QueryFeaturizer | None = None) -> None:
        self.bundle = bundle
        self.settings = settings
        self.featurizer = featurizer or QueryFeaturizer(bundle.meta.conf)
        self.match_conf = self.featurizer.extractor.match_conf

    def _pose_options(self) -> tuple[pycolmap.AbsolutePoseEstimationOptions, pycolmap.AbsolutePoseRefinementOptions]:
        s = self.settings
        est = pycolmap.AbsolutePoseEstimationOptions()
        est.ransac.max_error = s.ransac_max_error
        est.ransac.random_seed = s.ransac_seed
        est.ransac.num_threads = s.pnp_threads
        est.estimate_focal_length = s.estimate_focal_length
        ref = pycolmap.AbsolutePoseRefinementOptions()
        ref.refine_focal_length = s.estimate_focal_length
        ref.refine_extra_params = s.estimate_focal_length
        return est, ref

    def localize(
        self, rgb: np.ndarray, req: LocalizationRequest, timings: dict[str, float] | None = None
    ) -> LocalizationResponse:
        s, b = self.settings, self.bundle
        timings = dict(timings or {})
        t_all = time.perf_counter()
        h, w = rgb.shape[:2]
        camera = camera_from_request(req, w, h)
        base: dict[str, Any] = {"service_id": s.service_id, "request_id": req.request_id, "timestamp": req.timestamp}

        def done(status: str, **kw: Any) -> LocalizationResponse:
            timings["total"] = timings.get("decode", 0.0) + (time.perf_counter() - t_all) * 1e3
            return LocalizationResponse(
                status=status, timings_ms={k: round(v, 3) for k, v in timings.items()}, **base, **kw
            )

        # Place gate: a global descriptor against the map's, before any local features.
        candidates = list(range(len(b.images)))
        if b.globals is not None and self.featurizer.retrieval is not None:
            t = time.perf_counter()
            g = self.featurizer.global_(rgb)
            sims = b.globals @ g
            timings["global"] = (time.perf_counter() - t) * 1e3
            best = float(sims.max())
            if best < s.place_gate:
                return done(
                    "out_of_coverage", message=f"place gate: best global similarity {best:.3f} < {s.place_gate}"
                )
            candidates = [int(i) for i in np.argsort(-sims, kind="stable")[: s.top_k]]

        t = time.perf_counter()
        f = self.featurizer.local(rgb)
        timings["features"] = (time.perf_counter() - t) * 1e3

        t = time.perf_counter()
        q_idx, p_rows = [], []
        for ci in candidates:
            m = b.images[ci]
            mm = match_mutual_nn(f.descriptors, m.descriptors, **self.match_conf)
            if len(mm):
                q_idx.append(mm[:, 0].astype(np.int64))
                p_rows.append(b.rows(m.point3D_ids[mm[:, 1]]))
        if q_idx:
            pairs = np.unique(np.stack([np.concatenate(q_idx), np.concatenate(p_rows)], axis=1), axis=0)
        else:
            pairs = np.zeros((0, 2), np.int64)
        timings["matching"] = (time.perf_counter() - t) * 1e3
        num_matches = len(pairs)
        if num_matches < s.min_inliers:
            return done(
                "failed",
                inliers=Inliers(num_inliers=0, num_matches=num_matches),
                message=f"too few 2D-3D matches ({num_matches} < {s.min_inliers}): another place or no texture",
            )

        t = time.perf_counter()
        est, ref = self._pose_options()
        pts2d = f.keypoints[pairs[:, 0]].astype(np.float64)
        pts3d = b.xyz[pairs[:, 1]]
        result = pycolmap.estimate_and_refine_absolute_pose(pts2d, pts3d, camera, est, ref)
        timings["pose"] = (time.perf_counter() - t) * 1e3
        n_inl = int(result["num_inliers"]) if result else 0
        if not result or n_inl < s.min_inliers:
            return done(
                "failed",
                inliers=Inliers(num_inliers=n_inl, num_matches=num_matches),
                message=f"no pose with enough inliers ({n_inl} < {s.min_inliers})",
            )
        cfw: pycolmap.Rigid3d = result["cam_from_world"]
        pose = from_cam_from_world(cfw.rotation.matrix(), cfw.translation).with_camera_axes(req.camera_axes)
        geopose = None
        if b.meta.geo_anchor is not None:
            geopose = map_pose_to_geopose(pose, b.meta.geo_anchor, 1.0)
        return done(
            "ok",
            pose=pose.to_wire(b.meta.frame_id),
            confidence=Confidence(value=inlier_confidence(n_inl, s.min_inliers), method=CONFIDENCE_METHOD),
            inliers=Inliers(num_inliers=n_inl, num_matches=num_matches),
            geopose=geopose,
        )
