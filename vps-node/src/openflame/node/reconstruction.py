"""Step 3: a COLMAP database from our features and matches, geometric verification, and then
either incremental SfM (unposed images) or triangulation with known poses (posed captures,
imported COLMAP models).

Our own keypoints go into the database, so the reconstruction's 2D points are exactly the
bundle's keypoints (the same indices) for every backend, SIFT or XFeat alike.
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

import numpy as np
import pycolmap

from .extract_features import load_features
from .match_features import load_matches

log = logging.getLogger(__name__)


def log_colmap_to(directory: Path) -> Path:
    """Send COLMAP's own log (glog: hundreds of INFO lines per reconstruction) to files
    ``colmap-<date>.<pid>`` in ``directory`` instead of the terminal; errors still reach stderr."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    lg = pycolmap.logging
    lg.alsologtostderr = False
    lg.logtostderr = False
    lg.stderrthreshold = 2  # ERROR and FATAL
    lg.set_log_destination(lg.INFO, str(directory / "colmap-"))
    for level in (lg.WARNING, lg.ERROR, lg.FATAL):
        lg.set_log_destination(level, "")  # one file, not one per level
    return directory


def quiet_colmap() -> None:
    """COLMAP's INFO lines (one per extractor created, per request) off the terminal of a serving
    node; its warnings and errors still show. ``openflame --verbose`` leaves them on."""
    if os.environ.get("OPENFLAME_VERBOSE") == "1":
        return
    lg = pycolmap.logging
    lg.minloglevel = max(int(lg.minloglevel), 1)
    lg.stderrthreshold = max(int(lg.stderrthreshold), 1)


def guess_camera(camera_id: int, width: int, height: int) -> pycolmap.Camera:
    """COLMAP's default for photos without EXIF: SIMPLE_RADIAL, focal 1.2 x the long side."""
    cam = pycolmap.Camera(
        camera_id=camera_id,
        model="SIMPLE_RADIAL",
        width=width,
        height=height,
        params=[1.2 * max(width, height), width / 2, height / 2, 0.0],
    )
    cam.has_prior_focal_length = False
    return cam


def create_database(
    db_path: Path,
    names: list[str],
    features_dir: Path,
    matches_path: Path,
    cameras: dict[str, pycolmap.Camera] | None = None,
    poses: dict[str, pycolmap.Rigid3d] | None = None,
) -> pycolmap.Reconstruction:
    """Write cameras, images, keypoints and raw matches; return the matching skeleton reconstruction.

    ``cameras`` (known intrinsics) and ``poses`` (``cam_from_world``) are per image name; images
    without a known camera get :func:`guess_camera`.
    """
    if db_path.exists():
        db_path.unlink()
    rec = pycolmap.Reconstruction()
    ids: dict[str, int] = {}
    with pycolmap.Database.open(db_path) as db:
        for i, name in enumerate(sorted(names), start=1):
            f = load_features(features_dir, name)
            w, h = (int(v) for v in f["image_size"])
            if cameras and name in cameras:
                src = cameras[name]
                cam = pycolmap.Camera(
                    camera_id=i, model=src.model_name, width=src.width, height=src.height, params=src.params
                )
                cam.has_prior_focal_length = True
                if (cam.width, cam.height) != (w, h):
                    raise ValueError(f"{name}: camera is {cam.width}x{cam.height} but the image is {w}x{h}")
            else:
                cam = guess_camera(i, w, h)
            rec.add_camera_with_trivial_rig(cam)
            pose = poses[name] if poses and name in poses else pycolmap.Rigid3d()
            rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=i, image_id=i), pose)
            db.write_camera(cam, use_camera_id=True)
            db.write_rig(rec.rig(i), use_rig_id=True)
            db.write_frame(rec.frame(i), use_frame_id=True)
            db.write_image(rec.image(i), use_image_id=True)
            db.write_keypoints(i, f["keypoints"].astype(np.float32))
            ids[name] = i
        for (a, b), m in load_matches(matches_path).items():
            if a in ids and b in ids and len(m):
                db.write_matches(ids[a], ids[b], m.astype(np.uint32))
    return rec


def verify(db_path: Path, pairs: list[tuple[str, str]], work_dir: Path, seed: int, max_error: float = 4.0) -> None:
    """Two-view geometric verification; ``max_error`` is the RANSAC inlier threshold in pixels."""
    pairs_txt = work_dir / "pairs.txt"
    pairs_txt.write_text("".join(f"{a} {b}\n" for a, b in pairs), encoding="utf-8")
    opts = pycolmap.TwoViewGeometryOptions()
    opts.ransac.random_seed = seed
    opts.ransac.max_error = max_error
    pycolmap.verify_matches(db_path, pairs_txt, opts)


def verify_with_poses(
    db_path: Path, skeleton: pycolmap.Reconstruction, pairs: list[tuple[str, str]], max_error_px: float = 4.0
) -> dict[tuple[str, str], int]:
    """Keep the raw matches that agree with the known poses (hloc's verification for triangulation).

    With poses known, the epipolar geometry of every pair is known too: a match is kept when
    both points lie within ``max_error_px`` of the other's epipolar line (measured in normalised
    camera coordinates, scaled by each camera's focal length). No RANSAC model is estimated, so
    a pair with few correct matches among many wrong ones (wide baselines, strong rotation) keeps
    its correct ones instead of losing them to a wrong homography. Returns inliers per pair.
    """
    by_name = {img.name: img for img in skeleton.images.values()}
    kept: dict[tuple[str, str], int] = {}
    with pycolmap.Database.open(db_path) as db:
        for a, b in pairs:
            ia, ib = by_name[a], by_name[b]
            if not db.exists_matches(ia.image_id, ib.image_id):
                continue
            m = db.read_matches(ia.image_id, ib.image_id)
            if len(m) == 0:
                continue
            ca, cb = skeleton.cameras[ia.camera_id], skeleton.cameras[ib.camera_id]
            xa = ca.cam_from_img(db.read_keypoints(ia.image_id)[m[:, 0], :2].astype(np.float64))
            xb = cb.cam_from_img(db.read_keypoints(ib.image_id)[m[:, 1], :2].astype(np.float64))
            b_from_a = ib.cam_from_world() * ia.cam_from_world().inverse()
            t = np.asarray(b_from_a.translation)
            E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ b_from_a.rotation.matrix()
            ha, hb = np.c_[xa, np.ones(len(m))], np.c_[xb, np.ones(len(m))]
            la, lb = ha @ E.T, hb @ E  # epipolar lines in b (of a's points) and in a (of b's points)
            res = np.abs(np.sum(hb * la, axis=1))
            d_b = res / np.maximum(np.hypot(la[:, 0], la[:, 1]), 1e-12)
            d_a = res / np.maximum(np.hypot(lb[:, 0], lb[:, 1]), 1e-12)
            fa = 0.5 * (ca.focal_length_x + ca.focal_length_y)
            fb = 0.5 * (cb.focal_length_x + cb.focal_length_y)
            ok = (d_a * fa <= max_error_px) & (d_b * fb <= max_error_px)
            tvg = pycolmap.TwoViewGeometry()
            tvg.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            tvg.inlier_matches = np.ascontiguousarray(m[ok], dtype=np.uint32)
            tvg.E, tvg.cam2_from_cam1 = E, b_from_a
            db.write_two_view_geometry(ia.image_id, ib.image_id, tvg)
            kept[(a, b)] = int(ok.sum())
    log.info("pose-verified matches: %d pairs, %d inliers", len(kept), sum(kept.values()))
    return kept


def _pipeline_options(seed: int, threads: int) -> pycolmap.IncrementalPipelineOptions:
    opts = pycolmap.IncrementalPipelineOptions()
    opts.random_seed = seed
    # One thread: COLMAP's mapper is only run-to-run reproducible without parallel BA.
    opts.num_threads = threads
    opts.extract_colors = False
    return opts


def incremental_sfm(db_path: Path, image_dir: Path, out_dir: Path, seed: int = 0, threads: int = 1):
    """The largest model of incremental mapping (pycolmap), with fixed seeds."""
    pycolmap.set_random_seed(seed)
    if out_dir.exists():
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=True)
    models = pycolmap.incremental_mapping(db_path, image_dir, out_dir, _pipeline_options(seed, threads))
    if not models:
        raise RuntimeError("incremental mapping registered no images (too few verified matches?)")
    best = max(models.values(), key=lambda r: r.num_reg_images())
    log.info("sfm: %d models; the largest has %d images", len(models), best.num_reg_images())
    return best


def triangulate(
    skeleton: pycolmap.Reconstruction, db_path: Path, image_dir: Path, out_dir: Path, seed: int = 0, threads: int = 1
) -> pycolmap.Reconstruction:
    """3D points from the known poses and intrinsics of ``skeleton`` (kept fixed: metric scale is kept)."""
    pycolmap.set_random_seed(seed)
    out_dir.mkdir(parents=True, exist_ok=True)
    opts = _pipeline_options(seed, threads)
    # COLMAP's mapper skips tracks seen in only two images (it cannot trust them while poses are
    # still being estimated). With known poses a two-view point is as good as its two rays, and
    # small or wide-baseline captures (maupertuis: 3 images) have little else.
    opts.triangulation.ignore_two_view_tracks = False
    return pycolmap.triangulate_points(skeleton, db_path, image_dir, out_dir, options=opts, refine_intrinsics=False)
