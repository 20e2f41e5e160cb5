"""``openflame node align NEW --to OLD``: a map built independently, expressed in an old map's frame.

A re-scan (another day, another device, any frame, with or without metric scale) is placed in the
old map's frame from the two bundles alone, no photos needed:

1. each registered image of NEW is localized in OLD with its own features and camera: its
   keypoints that carry a NEW 3D point are matched (mutual nearest neighbours, the configuration's
   ratio test) against the OLD images most like it (global descriptor; all of them without one),
   and a PnP with LO-RANSAC (pycolmap) keeps the 2D-3D matches the image's geometry explains;
2. every PnP inlier is a 3D-3D correspondence (the NEW point the keypoint sees, the OLD point it
   matched); RANSAC over minimal samples of three finds the Sim(3) (NEW has no metric scale, or
   OLD has none) or the rigid transform (both metric) most of them agree with, within
   ``max_error`` (5 cm on a metric map; 1 % of the map's extent without scale), and Umeyama's
   least squares refines it on the inliers;
3. refused, with the reason, when too few images localize, too few correspondences agree, or the
   agreeing points span too little of the map (the two maps do not overlap enough);
4. NEW rewritten in OLD's frame (points and cameras moved by the transform) with OLD's frame id,
   scale, geo anchor and up axis; NEW's waypoints (landmarks) moved by the same transform, ids
   kept. ``replace`` writes it as OLD's next version instead (versions.py): a node serving OLD
   swaps it in, the waypoints and geo anchor of OLD stay as they are (same frame).
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from openflame.common.files import write_atomic
from openflame.protocol.geometry import AlignmentError, Sim3, rotation_angle_deg, umeyama
from openflame.protocol.pose import Vector3
from openflame.protocol.waypoints import Position, WaypointDocument
from openflame.protocol.waypoints import now_utc as _now

from . import versions
from .bundle import MapBundle, write_bundle
from .extractors import extractor_class
from .matching import match_mutual_nn
from .waypoints import default_path

log = logging.getLogger(__name__)

#: Bundle files carried with the rewritten map (frame-free: descriptors, pixels and inlier counts).
CARRIED = ("gate.json", "gate_head.npz", "confidence.json")


class AlignRefused(ValueError):
    """The maps do not overlap enough to align them (the message says what was found)."""


@dataclass
class AlignResult:
    s: float
    R: np.ndarray
    t: np.ndarray
    with_scale: bool
    images_tried: int
    images_localized: int
    correspondences: int
    inliers: int
    rms_residual: float  # of the inlier 3D points after the fit (OLD map units)
    median_residual: float
    camera_residual_median: float  # |transformed NEW camera centre - its PnP centre in OLD|
    camera_rotation_median_deg: float
    max_error: float
    seconds: float
    path: Path | None = None
    version: int | None = None
    waypoints_moved: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def sim3(self) -> Sim3:
        return Sim3(self.R, self.t, self.s)

    def summary(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k not in ("R", "t")}
        d["rotation"] = np.asarray(self.R).round(9).tolist()
        d["translation"] = np.asarray(self.t).round(9).tolist()
        d["path"] = str(self.path) if self.path is not None else None
        return d


def _pnp(pts2d: np.ndarray, pts3d: np.ndarray, camera: pycolmap.Camera, max_error_px: float, seed: int):
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = max_error_px
    est.ransac.random_seed = seed
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = False
    ref.refine_extra_params = False
    return pycolmap.estimate_and_refine_absolute_pose(pts2d, pts3d, camera, est, ref)


def _extent(xyz: np.ndarray) -> float:
    """Median distance of the points from their median: the map's size, robust to stray points."""
    return float(np.median(np.linalg.norm(xyz - np.median(xyz, axis=0), axis=1))) if len(xyz) else 0.0


def _ransac_sim3(
    x: np.ndarray, y: np.ndarray, with_scale: bool, thr: float, rng: np.random.Generator, iters: int = 2000
) -> np.ndarray:
    """The inlier mask of the best model y ~ s R x + t over minimal samples of three."""
    n = len(x)
    best = np.zeros(n, bool)
    if n < 3:
        return best
    for _ in range(iters):
        idx = rng.choice(n, 3, replace=False)
        try:
            m = umeyama(x[idx], y[idx], with_scale)
        except AlignmentError:
            continue
        if not np.isfinite(m.s) or m.s <= 0:
            continue
        inl = np.linalg.norm(m.apply(x) - y, axis=1) < thr
        if inl.sum() > best.sum():
            best = inl
    return best


def estimate(
    new: MapBundle,
    old: MapBundle,
    *,
    max_error: float | None = None,
    min_images: int = 3,
    min_inliers: int = 100,
    min_pnp_inliers: int = 30,
    top_k: int = 5,
    pnp_max_error_px: float = 8.0,
    seed: int = 0,
) -> AlignResult:
    """The transform taking NEW's coordinates to OLD's; raises :class:`AlignRefused`."""
    t0 = time.perf_counter()
    fn, fo = new.meta.conf["features"]["name"], old.meta.conf["features"]["name"]
    if fn != fo:
        raise AlignRefused(f"the maps were built with different local features ({fn} and {fo}): rebuild one")
    match_conf = extractor_class(fn).match_conf
    with_scale = not (new.meta.metric_scale and old.meta.metric_scale)
    if max_error is None:
        max_error = 0.05 if old.meta.metric_scale else 0.01 * max(_extent(old.xyz), 1e-9)
    old_rows = [old.rows(m.point3D_ids) for m in old.images]
    use_globals = new.globals is not None and old.globals is not None and new.globals.shape[1] == old.globals.shape[1]
    pairs: set[tuple[int, int]] = set()  # (NEW row, OLD row)
    cams: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []  # NEW pose, OLD pose (R, c)
    localized = 0
    for k, m in enumerate(new.images):
        if use_globals:
            cand = [int(i) for i in np.argsort(-(old.globals @ new.globals[k]), kind="stable")[:top_k]]
        else:
            cand = list(range(len(old.images)))
        keys = []
        n_old = max(len(old.xyz), 1)
        for ci in cand:
            mm = match_mutual_nn(m.descriptors, old.images[ci].descriptors, **match_conf)
            if len(mm):
                keys.append(mm[:, 0].astype(np.int64) * n_old + old_rows[ci][mm[:, 1]])
        if not keys:
            continue
        key = np.unique(np.concatenate(keys))
        kp, orow = key // n_old, key % n_old
        if len(kp) < min_pnp_inliers:
            continue
        img = new.rec.image(m.image_id)
        cam = new.rec.cameras[img.camera_id]
        res = _pnp(m.keypoints[kp].astype(np.float64), old.xyz[orow], cam, pnp_max_error_px, seed)
        if not res or int(res["num_inliers"]) < min_pnp_inliers:
            continue
        localized += 1
        inl = np.asarray(res["inlier_mask"], bool)
        nrow = new.rows(m.point3D_ids[kp[inl]])
        pairs.update(zip(nrow.tolist(), orow[inl].tolist(), strict=True))
        cfw = res["cam_from_world"]
        R_old = cfw.rotation.matrix().T
        c_old = -R_old @ np.asarray(cfw.translation)
        R_new = img.cam_from_world().rotation.matrix().T
        cams.append((R_new, np.asarray(img.projection_center()), R_old, c_old))
    tried = len(new.images)
    if localized < min_images:
        raise AlignRefused(
            f"only {localized} of {tried} images of the new map localize in the old one (need {min_images}): "
            "the maps do not overlap enough"
        )
    p = np.array(sorted(pairs), np.int64).reshape(-1, 2)
    x, y = new.xyz[p[:, 0]], old.xyz[p[:, 1]]
    inl = _ransac_sim3(x, y, with_scale, max_error, np.random.default_rng(seed))
    if inl.sum() < min_inliers:
        raise AlignRefused(
            f"{int(inl.sum())} of {len(p)} point correspondences agree on one transform within {max_error:.3g} "
            f"(need {min_inliers}): the maps do not overlap enough"
        )
    fit = umeyama(x[inl], y[inl], with_scale)
    for _ in range(2):  # re-select the inliers under the refined model once or twice
        inl2 = np.linalg.norm(fit.apply(x) - y, axis=1) < max_error
        if inl2.sum() >= 3:
            inl = inl2
            fit = umeyama(x[inl], y[inl], with_scale)
    spread = np.linalg.svd(y[inl] - y[inl].mean(0), compute_uv=False) / np.sqrt(inl.sum())
    if spread[1] < 5 * max_error:
        raise AlignRefused(
            f"the {int(inl.sum())} agreeing points lie along a line (spread {spread[1]:.3g}): too little overlap"
        )
    r = np.linalg.norm(fit.apply(x[inl]) - y[inl], axis=1)
    cres = [float(np.linalg.norm(fit.apply(cn) - co)) for _, cn, _, co in cams]
    rres = [rotation_angle_deg((fit.R @ Rn).T @ Ro) for Rn, _, Ro, _ in cams]
    return AlignResult(
        s=float(fit.s), R=fit.R, t=fit.t, with_scale=with_scale, images_tried=tried, images_localized=localized,
        correspondences=len(p), inliers=int(inl.sum()), rms_residual=float(np.sqrt(np.mean(r**2))),
        median_residual=float(np.median(r)), camera_residual_median=float(np.median(cres)),
        camera_rotation_median_deg=float(np.median(rres)), max_error=float(max_error),
        seconds=time.perf_counter() - t0,
    )  # fmt: skip


def move_waypoints(doc: WaypointDocument, fit: Sim3, frame_id: str) -> WaypointDocument:
    """The waypoints moved by ``fit`` into the frame ``frame_id``: ids, kinds and names kept."""
    moved = []
    for w in doc.waypoints:
        p = fit.apply(w.position.array())
        moved.append(w.model_copy(update={"position": Position(x=p[0], y=p[1], z=p[2]), "updated": _now()}))
    return doc.model_copy(
        update={"frame_id": frame_id, "waypoints": moved, "revision": doc.revision + 1, "updated": _now()}
    )


def _write_doc(path: Path, doc: WaypointDocument) -> None:
    write_atomic(path, (json.dumps(doc.model_dump(mode="json"), indent=1, ensure_ascii=False) + "\n").encode())


def align_map(
    new_dir: Path,
    old_dir: Path,
    *,
    out: Path | None = None,
    replace: bool = False,
    **kw,
) -> AlignResult:
    """Align NEW to OLD and write NEW in OLD's frame: in place, to ``out``, or (``replace``) as
    OLD's next version, put in service."""
    if replace and out is not None:
        raise ValueError("give --out or --replace, not both")
    new, old = MapBundle(new_dir), MapBundle(old_dir)
    res = estimate(new, old, **kw)
    fit = res.sim3
    rec = pycolmap.Reconstruction(new.rec)
    rec.transform(pycolmap.Sim3d(fit.s, pycolmap.Rotation3d(fit.R), fit.t))
    up = old.meta.up
    if up is None and new.meta.up is not None:
        u = fit.R @ np.array([new.meta.up.x, new.meta.up.y, new.meta.up.z])
        up = Vector3(x=u[0], y=u[1], z=u[2])
    scale = f"scale {fit.s:.6f}, " if res.with_scale else ""
    note = (
        f"aligned to {old.meta.frame_id} (version {old.version}): {scale}{res.inliers} of {res.correspondences} "
        f"point correspondences from {res.images_localized} of {res.images_tried} images, "
        f"RMS residual {res.rms_residual:.4f}"
    )
    meta = new.meta.model_copy(
        update={
            "frame_id": old.meta.frame_id, "metric_scale": old.meta.metric_scale, "geo_anchor": old.meta.geo_anchor,
            "up": up, "notes": [*new.meta.notes, note], "created": time.time(),
        }
    )  # fmt: skip
    new_wp_path = default_path(new.root)
    new_wps = WaypointDocument.model_validate_json(new_wp_path.read_bytes()) if new_wp_path.is_file() else None
    features = new.path / "features"
    if replace:
        with versions.writer_lock(old.root):
            version = versions.next_version(old.root)
            target = versions.version_dir(old.root, version)
            meta = meta.model_copy(update={"version": version})
            write_bundle(target, rec, features, meta)
            _carry(new.path, target)
            versions.fsync_dir(target.parent)
            if new_wps is not None and new_wps.waypoints:
                moved = move_waypoints(new_wps, fit, old.meta.frame_id)
                res.waypoints_moved = _merge_waypoints(default_path(old.root), moved)
            versions.set_current(old.root, version)
        res.path, res.version = target, version
    else:
        target = Path(out) if out is not None else new.path
        if out is not None and Path(out).exists():
            raise ValueError(f"{out} exists: give a new folder")
        if target == new.path:
            # In place: the features are read from the bundle being replaced; copy them first.
            tmp = new.path.with_name(f".{new.path.name}.features-{time.time_ns()}")
            shutil.copytree(features, tmp)
            features = tmp
        try:
            carried = {n: (new.path / n).read_bytes() for n in CARRIED if (new.path / n).is_file()}
            write_bundle(target, rec, features, meta)
            for n, data in carried.items():
                write_atomic(target / n, data)
        finally:
            if features != new.path / "features":
                shutil.rmtree(features, ignore_errors=True)
        if new_wps is not None:
            moved = move_waypoints(new_wps, fit, old.meta.frame_id)
            _write_doc(default_path(target), moved)
            res.waypoints_moved = len(moved.waypoints)
        res.path, res.version = target, meta.version
    res.notes.append(note)
    log.info("align: %s", res.summary())
    return res


def _carry(src: Path, dst: Path) -> None:
    for n in CARRIED:
        if (src / n).is_file():
            shutil.copyfile(src / n, dst / n)


def _merge_waypoints(path: Path, moved: WaypointDocument) -> int:
    """Add the moved waypoints to the document at ``path`` (its own kept; an id it has wins)."""
    if path.is_file():
        doc = WaypointDocument.model_validate_json(path.read_bytes())
        if doc.frame_id != moved.frame_id:
            raise ValueError(f"{path} is for frame {doc.frame_id!r}, not {moved.frame_id!r}")
    else:
        doc = WaypointDocument(service_id=moved.service_id, frame_id=moved.frame_id)
    have = {w.id for w in doc.waypoints}
    add = [w for w in moved.waypoints if w.id not in have]
    if add:
        _write_doc(path, doc.model_copy(update={"waypoints": [*doc.waypoints, *add], "revision": doc.revision + 1,
                                                "updated": _now()}))  # fmt: skip
    return len(add)
