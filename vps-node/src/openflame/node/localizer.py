"""The localization hot path: place gate, (masked) local features, retrieval, 2D-3D matches, PnP,
pose confidence.

One :class:`Localizer` holds the models and the map for the life of the server. It keeps no
mutable state between requests (per-thread SIFT buffers aside), so requests run concurrently
without a lock; pycolmap, onnxruntime and numpy's BLAS release the GIL in their heavy parts.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import pycolmap

from openflame.protocol.coverage import parse_coverage
from openflame.protocol.covering import coverage_distance_m
from openflame.protocol.localization import Confidence, Inliers, LocalizationRequest, LocalizationResponse
from openflame.protocol.manifest import Coverage
from openflame.protocol.pose import from_cam_from_world, map_pose_to_geopose

from .bundle import MapBundle
from .confidence import RenderCompare, count_inliers, inlier_features, load_calibration
from .config import NodeSettings, configured_coverage
from .extract_features import QueryFeaturizer
from .extractors import l2_normalise
from .gate import PlaceGate
from .matching import match_mutual_nn
from .reconstruction import guess_camera
from .threads import use_library_threads

#: The uncalibrated heuristic (maps without confidence.json).
CONFIDENCE_METHOD = "inlier-logistic"
INLIER_CALIBRATED = "inlier-calibrated"
RENDER_COMPARE = "render-compare"


class RequestError(ValueError):
    """The request is malformed in a way the client can fix; the message names the field."""


def inlier_confidence(num_inliers: int, min_inliers: int) -> float:
    """Logistic in the inlier count: 0.5 at twice the minimum. A heuristic, not calibrated on errors."""
    n0 = 2.0 * min_inliers
    return float(1.0 / (1.0 + math.exp(-(num_inliers - n0) / (0.25 * n0))))


def camera_from_request(
    req: LocalizationRequest, width: int, height: int, file_size: tuple[int, int] | None = None
) -> pycolmap.Camera:
    """The request's camera for an image of ``width`` x ``height``; without intrinsics COLMAP's
    guess for a photo without EXIF (the focal length is then estimated, see
    :meth:`Localizer.localize`). ``file_size``: the uploaded file's size when the image was decoded
    reduced (images.decode_query): the intrinsics describe the file and are rescaled to the image."""
    k = req.intrinsics
    if k is None:
        return guess_camera(1, width, height)
    fw, fh = file_size or (width, height)
    if (k.width, k.height) != (fw, fh):
        raise RequestError(f"request.intrinsics: width x height is {k.width}x{k.height} but the image is {fw}x{fh}")
    cam = pycolmap.Camera(model=k.model, width=k.width, height=k.height, params=list(k.params))
    if cam.has_bogus_params(0.1, 10.0, 1.0):
        raise RequestError("request.intrinsics: implausible parameters (focal length or distortion out of range)")
    if (fw, fh) != (width, height):
        cam.rescale(width, height)  # focal lengths and principal point (COLMAP's pixel convention)
    return cam


def mean_point_descriptors(bundle: MapBundle, rows: list[np.ndarray]) -> np.ndarray:
    """One descriptor per 3D point [n_points, d]: the L2-normalised mean of its observations' descriptors."""
    acc = np.zeros((len(bundle.xyz), bundle.images[0].descriptors.shape[1]), np.float64)
    for m, r in zip(bundle.images, rows, strict=True):
        np.add.at(acc, r, m.descriptors)
    return l2_normalise(acc)


@dataclass
class Estimate:
    """What one PnP run produced: the pose (cam_from_world), its support, and the matches behind it."""

    R: np.ndarray
    t: np.ndarray
    num_inliers: int
    num_matches: int
    pts2d: np.ndarray
    pts3d: np.ndarray
    camera: pycolmap.Camera


class Localizer:
    def __init__(self, bundle: MapBundle, settings: NodeSettings, featurizer: QueryFeaturizer | None = None) -> None:
        self.bundle = bundle
        self.settings = settings
        self.featurizer = featurizer or QueryFeaturizer(
            bundle.meta.conf, query=True, max_keypoints=settings.query_max_keypoints, options=settings.query_options
        )
        self.match_conf = self.featurizer.extractor.match_conf
        # The configuration's own query extraction, for queries the fast one leaves weak (see estimate).
        self.retry_featurizer: QueryFeaturizer | None = None
        if settings.query_retry:
            name = self.featurizer.conf["features"]["name"]
            # How the extraction runs (worker processes, threads) carries over; what it extracts does not.
            run = {k: v for k, v in settings.query_options.get(name, {}).items() if k in ("processes", "num_threads")}
            full = self.featurizer.variant(options={name: run})
            self.retry_featurizer = None if full is self.featurizer else full
        # Per map image, the rows of its points in ``bundle.xyz`` (looked up once, not per request).
        self._rows = [bundle.rows(m.point3D_ids) for m in bundle.images]
        self.point_descriptors: np.ndarray | None = None
        if self.featurizer.extractor.name in settings.point_matching and bundle.images:
            self.point_descriptors = mean_point_descriptors(bundle, self._rows)
        use_library_threads(settings.library_threads)
        retrieval = self.featurizer.retrieval
        has_gate = bundle.globals is not None and retrieval is not None
        self.gate = PlaceGate.load(bundle.path, bundle.globals) if has_gate else None
        self.calibration = load_calibration(bundle.path)
        has_thumbs = any(m.thumb is not None for m in bundle.images)
        self.renderer = RenderCompare(bundle, retrieval.describe) if retrieval is not None and has_thumbs else None
        cov = configured_coverage(settings)
        self.coverage = parse_coverage(Coverage.model_validate(cov).geometry) if cov is not None else None

    def decode_side(self) -> int | None:
        """The long side, in pixels, the query's local features are extracted at (None: the full
        image); retrieval, masking and the render check use smaller sizes."""
        sides = [f.resize_max for f in (self.featurizer, self.retry_featurizer) if f is not None]
        return None if any(not x for x in sides) else max(int(x) for x in sides)

    def gps_outside(self, req: LocalizationRequest) -> str | None:
        """Why a request's GPS fix rules this node out (its error circle misses the registered
        coverage), or None: no fix, no coverage configured, the check off, or the circle meets it."""
        fix = req.gps
        if fix is None or self.coverage is None or not self.settings.gps_check:
            return None
        s = self.settings
        radius = s.gps_sigmas * fix.accuracy_m + s.gps_margin_m
        d = coverage_distance_m(self.coverage, fix.lat, fix.lon)
        if d <= radius:
            return None
        return f"gps: the fix is {d:.0f} m from this node's coverage, beyond its error circle of {radius:.0f} m"

    def gate_threshold(self) -> float | None:
        return None if self.gate is None else self.gate.threshold(self.settings.place_gate)

    def confidence_method(self) -> str:
        want, cal = self.settings.confidence_method, self.calibration
        render_ok = self.renderer is not None and cal is not None and cal.render is not None
        if want == "render" or (want == "auto" and render_ok):
            if not render_ok:
                raise ValueError("confidence_method 'render' needs a map calibrated for it (openflame node calibrate)")
            return RENDER_COMPARE
        return INLIER_CALIBRATED if cal is not None and cal.inlier is not None else CONFIDENCE_METHOD

    def _pose_options(
        self, estimate_focal: bool | None = None
    ) -> tuple[pycolmap.AbsolutePoseEstimationOptions, pycolmap.AbsolutePoseRefinementOptions]:
        s = self.settings
        focal = s.estimate_focal_length if estimate_focal is None else estimate_focal
        est = pycolmap.AbsolutePoseEstimationOptions()
        est.ransac.max_error = s.ransac_max_error
        est.ransac.random_seed = s.ransac_seed
        est.ransac.num_threads = s.pnp_threads
        est.estimate_focal_length = focal
        ref = pycolmap.AbsolutePoseRefinementOptions()
        ref.refine_focal_length = focal
        ref.refine_extra_params = focal
        return est, ref

    def pose_scores(self, rgb: np.ndarray, e: Estimate, R: np.ndarray | None = None, t: np.ndarray | None = None):
        """Both confidence scores of a pose (default: the estimate's own), {method: value}.

        Given another (R, t), the inlier statistics are recounted under that pose, so a wrong
        pose can be scored by either method.
        """
        R = e.R if R is None else R
        t = e.t if t is None else t
        n_inl = count_inliers(e.pts2d, e.pts3d, e.camera, R, t, self.settings.ransac_max_error)
        cal = self.calibration
        out: dict[str, float] = {CONFIDENCE_METHOD: inlier_confidence(n_inl, self.settings.min_inliers)}
        if cal is not None and cal.inlier is not None:
            out[INLIER_CALIBRATED] = float(cal.inlier.predict(inlier_features(n_inl, e.num_matches))[0])
        if self.renderer is not None:
            r = self.renderer.render(rgb, e.camera, R, t)
            out["render_cosine"], out["render_coverage"], out["render_ncc"] = (float(v) for v in r.features())
            if cal is not None and cal.render is not None:
                out[RENDER_COMPARE] = float(cal.render.predict(r.features())[0])
        return out

    def localize(
        self,
        rgb: np.ndarray,
        req: LocalizationRequest,
        timings: dict[str, float] | None = None,
        file_size: tuple[int, int] | None = None,
    ) -> LocalizationResponse:
        s, b = self.settings, self.bundle
        use_library_threads(s.library_threads)  # a no-op unless another Localizer in this process changed it
        timings = dict(timings or {})
        t_all = time.perf_counter()
        h, w = rgb.shape[:2]
        camera = camera_from_request(req, w, h, file_size)
        base: dict[str, Any] = {"service_id": s.service_id, "request_id": req.request_id, "timestamp": req.timestamp}

        def done(status: str, **kw: Any) -> LocalizationResponse:
            timings["total"] = timings.get("decode", 0.0) + (time.perf_counter() - t_all) * 1e3
            return LocalizationResponse(
                status=status, timings_ms={k: round(v, 3) for k, v in timings.items()}, **base, **kw
            )

        outside = self.gps_outside(req)
        if outside is not None:
            return done("out_of_coverage", message=outside)
        # Place gate: a global descriptor against the map's, before any local features.
        candidates = list(range(len(b.images)))
        if self.gate is not None:
            t = time.perf_counter()
            g = self.featurizer.global_(rgb)
            best = self.gate.best(g)
            timings["global"] = (time.perf_counter() - t) * 1e3
            thr = self.gate_threshold()
            if best < thr:
                return done("out_of_coverage", message=f"place gate: best global similarity {best:.3f} < {thr:.3f}")
            sims = b.globals @ g
            candidates = [int(i) for i in np.argsort(-sims, kind="stable")[: s.top_k]]

        # No intrinsics (a photo without EXIF): the focal length is estimated whatever the setting.
        focal = True if req.intrinsics is None else None
        e, why, n_inl, num_matches = self.estimate(rgb, camera, candidates, timings, focal)
        if e is None:
            return done("failed", inliers=Inliers(num_inliers=n_inl, num_matches=num_matches), message=why)
        pose = from_cam_from_world(e.R, e.t).with_camera_axes(req.camera_axes)
        geopose = None
        if b.meta.geo_anchor is not None:
            geopose = map_pose_to_geopose(pose, b.meta.geo_anchor, 1.0)
        t = time.perf_counter()
        method = self.confidence_method()
        if method == RENDER_COMPARE:
            value = self.pose_scores(rgb, e)[RENDER_COMPARE]
        elif method == INLIER_CALIBRATED:
            value = float(self.calibration.inlier.predict(inlier_features(e.num_inliers, e.num_matches))[0])
        else:
            value = inlier_confidence(e.num_inliers, s.min_inliers)
        timings["confidence"] = (time.perf_counter() - t) * 1e3
        value = float(np.clip(value, 0.0, 1.0))
        # Below the floor the node does not stand behind the pose: 'uncertain', never 'ok'.
        status, why = "ok", None
        if value < s.min_confidence:
            status = "uncertain"
            why = f"confidence {value:.2f} ({method}) is below this node's floor of {s.min_confidence:.2f}"
        return done(
            status,
            message=why,
            pose=pose.to_wire(b.meta.frame_id),
            confidence=Confidence(value=value, method=method),
            inliers=Inliers(num_inliers=e.num_inliers, num_matches=e.num_matches),
            geopose=geopose,
        )

    def estimate(
        self,
        rgb: np.ndarray,
        camera: pycolmap.Camera,
        candidates: list[int],
        timings: dict[str, float],
        estimate_focal: bool | None = None,
    ) -> tuple[Estimate | None, str, int, int]:
        """(estimate or None, why not, inliers, matches): masked features, 2D-3D matches, PnP.

        A query extracted the fast way (the server's ``query_options`` and keypoint cap) that gives
        no pose or fewer than 2 x ``min_inliers`` inliers (where the inlier heuristic's confidence
        falls below 0.5) is extracted again with the map configuration's own query options, and
        the pose with more inliers is kept (``query_retry``); the timings then add both attempts.
        ``estimate_focal`` overrides the ``estimate_focal_length`` setting (a request without intrinsics).
        """
        first = self._estimate_with(self.featurizer, rgb, camera, candidates, timings, estimate_focal)
        if self.retry_featurizer is None or (first[0] is not None and first[2] >= 2 * self.settings.min_inliers):
            return first
        again: dict[str, float] = {}
        second = self._estimate_with(self.retry_featurizer, rgb, camera, candidates, again, estimate_focal)
        for k, v in again.items():
            timings[k] = timings.get(k, 0.0) + v
        if second[0] is not None and (first[0] is None or second[2] > first[2]):
            return second
        return first

    def _estimate_with(
        self,
        featurizer: QueryFeaturizer,
        rgb: np.ndarray,
        camera: pycolmap.Camera,
        candidates: list[int],
        timings: dict[str, float],
        estimate_focal: bool | None = None,
    ) -> tuple[Estimate | None, str, int, int]:
        s, b = self.settings, self.bundle
        t = time.perf_counter()
        f = featurizer.local(rgb)
        timings["features"] = (time.perf_counter() - t) * 1e3

        t = time.perf_counter()
        if self.point_descriptors is not None:
            # Against the 3D points the retrieved images see, one mean descriptor each: one similarity
            # matrix of (query keypoints x points) instead of one per image over each image's observations.
            rows = np.unique(np.concatenate([self._rows[ci] for ci in candidates]))
            mm = match_mutual_nn(f.descriptors, self.point_descriptors[rows], **self.match_conf)
            pairs = np.stack([mm[:, 0].astype(np.int64), rows[mm[:, 1]]], axis=1)
        else:
            keys = []
            n_points = max(len(b.xyz), 1)
            for ci in candidates:
                mm = match_mutual_nn(f.descriptors, b.images[ci].descriptors, **self.match_conf)
                if len(mm):
                    # One int64 key per (query keypoint, 3D point): np.unique on it sorts like the pairs would.
                    keys.append(mm[:, 0].astype(np.int64) * n_points + self._rows[ci][mm[:, 1]])
            if keys:
                k = np.unique(np.concatenate(keys))
                pairs = np.stack([k // n_points, k % n_points], axis=1)
            else:
                pairs = np.zeros((0, 2), np.int64)
        timings["matching"] = (time.perf_counter() - t) * 1e3
        num_matches = len(pairs)
        if num_matches < s.min_inliers:
            why = f"too few 2D-3D matches ({num_matches} < {s.min_inliers}): another place or no texture"
            return None, why, 0, num_matches

        t = time.perf_counter()
        est, ref = self._pose_options(estimate_focal)
        pts2d = f.keypoints[pairs[:, 0]].astype(np.float64)
        pts3d = b.xyz[pairs[:, 1]]
        result = pycolmap.estimate_and_refine_absolute_pose(pts2d, pts3d, camera, est, ref)
        timings["pose"] = (time.perf_counter() - t) * 1e3
        n_inl = int(result["num_inliers"]) if result else 0
        if not result or n_inl < s.min_inliers:
            return None, f"no pose with enough inliers ({n_inl} < {s.min_inliers})", n_inl, num_matches
        cfw: pycolmap.Rigid3d = result["cam_from_world"]
        # With estimate_focal_length the refined camera is the one the pose belongs to.
        cam = result.get("camera", camera) if isinstance(result, dict) else camera
        e = Estimate(cfw.rotation.matrix(), np.asarray(cfw.translation), n_inl, num_matches, pts2d, pts3d, cam)
        return e, "", n_inl, num_matches
