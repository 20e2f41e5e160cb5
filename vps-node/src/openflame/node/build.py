"""Map building: the steps chained (hloc's pipeline shape), each resumable from its files.

    features (extract_features) -> pairs + matches (match_features) -> database + verification
    -> incremental SfM | triangulation with known poses (reconstruction) -> geo-registration
    -> bundle (bundle.write_bundle)

``work_dir`` keeps the intermediate files; a re-run reuses the finished features and matches.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pycolmap

from . import extract_features, gate, match_features, reconstruction
from .bundle import MapMetadata, write_bundle
from .config import get_conf
from .georegister import geo_register
from .images import exif_focal_px, list_images, read_size
from .kapture import read_colmap_model, read_kapture

log = logging.getLogger(__name__)


def _exif_cameras(
    image_dir: Path, names: list[str], cameras: dict[str, pycolmap.Camera] | None
) -> tuple[dict[str, pycolmap.Camera] | None, str | None]:
    """Cameras for the photos without a given one: the EXIF focal length where the photo has it;
    the others start from COLMAP's guess (1.2 x the long side). Bundle adjustment refines every
    focal length either way. Returns the cameras and a note for the build's output."""
    given = dict(cameras or {})
    todo = [n for n in names if n not in given]
    if not todo:
        return cameras, None
    from_exif = 0
    for n in todo:
        f = exif_focal_px(image_dir / n)
        if f is None:
            continue
        w, h = read_size(image_dir / n)
        given[n] = pycolmap.Camera(model="SIMPLE_RADIAL", width=w, height=h, params=[f, w / 2, h / 2, 0.0])
        from_exif += 1
    guessed = len(todo) - from_exif
    note = f"focal length: {from_exif} of {len(todo)} photos from EXIF"
    if guessed:
        note += f", {guessed} without EXIF started at 1.2 x the long side"
    note += "; all estimated by bundle adjustment"
    return given or None, note


def _features_and_matches(
    image_dir: Path, names: list[str], work_dir: Path, conf: dict, num_pairs: int
) -> tuple[Path, Path, list[tuple[str, str]]]:
    featurizer = extract_features.QueryFeaturizer(conf)
    fdir = extract_features.main(image_dir, names, work_dir / "features", conf, featurizer)
    globals_ = {}
    for n in names:
        f = extract_features.load_features(fdir, n)
        if "global" in f:
            globals_[n] = f["global"]
    if len(globals_) == len(names) and num_pairs > 0:
        pairs = match_features.pairs_from_retrieval(names, globals_, num_pairs)
    else:
        pairs = match_features.pairs_exhaustive(names)
    mpath = match_features.main(pairs, fdir, work_dir / "matches.npz", featurizer.extractor.match_conf)
    return fdir, mpath, pairs


def build(
    out: Path,
    image_dir: Path,
    conf_name: str = "sift",
    *,
    names: list[str] | None = None,
    work_dir: Path | None = None,
    sfm_dir: Path | None = None,
    frame_id: str | None = None,
    cameras: dict[str, pycolmap.Camera] | None = None,
    poses: dict[str, pycolmap.Rigid3d] | None = None,
    gnss: dict[str, tuple[float, float, float]] | None = None,
    metric: bool | None = None,
    source: str | None = None,
    seed: int = 0,
    num_pairs: int = 20,
    masking: dict | None = None,
    log_dir: Path | None = None,
    up: tuple[float, float, float] | None = None,
    extra_notes: list[str] | None = None,
    refine: bool = False,
) -> Path:
    """Build a bundle at ``out``. With ``poses`` the poses are kept and points triangulated.

    COLMAP's own log goes to files in ``log_dir`` (default ``<work_dir>/logs``), not the terminal.

    ``masking`` (``{"name": "centernet"|"yolo", "conf": {"classes": [...], ...}}``) drops keypoints
    on movable objects; it is recorded in the map's configuration, so queries are masked alike.
    The work directory's cached features are per image name: use a separate ``work_dir`` for a
    masked and an unmasked build of the same images.
    """
    conf = get_conf(conf_name)
    if masking:
        conf["masking"] = masking
    image_dir = Path(image_dir)
    names = sorted(names or (list(poses) if poses else list_images(image_dir)))
    if poses:
        missing = [n for n in names if n not in poses]
        if missing:
            raise ValueError(f"images without a pose: {', '.join(missing[:5])}")
    cameras, focal_note = _exif_cameras(image_dir, names, cameras)
    work_dir = Path(work_dir or Path(out).with_name(Path(out).name + ".work"))
    reconstruction.log_colmap_to(log_dir or work_dir / "logs")
    sfm_dir = Path(sfm_dir or work_dir / "sfm")
    sfm_dir.mkdir(parents=True, exist_ok=True)
    fdir, mpath, pairs = _features_and_matches(image_dir, names, work_dir, conf, num_pairs)
    keep = set(names)
    pairs = [p for p in pairs if p[0] in keep and p[1] in keep]
    db = sfm_dir / "database.db"
    skeleton = reconstruction.create_database(db, names, fdir, mpath, cameras, poses)
    if poses:
        reconstruction.verify_with_poses(db, skeleton, pairs)
    else:
        # The configuration's verification threshold (COLMAP's 4 px unless it says otherwise).
        reconstruction.verify(db, pairs, sfm_dir, seed, float(conf["features"].get("verify_max_error", 4.0)))
    if poses:
        rec = reconstruction.triangulate(skeleton, db, image_dir, sfm_dir / "model", seed)
        metric = bool(metric) if metric is not None else True
        if refine:
            from .captures.refine import refine as refine_with_priors

            centres = {n: -(p.rotation.matrix().T @ p.translation) for n, p in poses.items()}
            rec, rep = refine_with_priors(rec, centres)
            refine_note = (
                f"refinement (bundle adjustment, capture positions as priors): reprojection error "
                f"{rep['reprojection_error_before_px']} -> {rep['reprojection_error_after_px']} px, "
                f"cameras moved up to {rep['max_camera_move_m']} m; kept the {rep['kept']}"
            )
            log.info(refine_note)
            extra_notes = [*(extra_notes or []), refine_note]
    else:
        rec = reconstruction.incremental_sfm(db, image_dir, sfm_dir / "models", seed)
        metric = False
    notes = list(extra_notes or [])
    notes.append(f"{rec.num_reg_images()} of {len(names)} images registered, {rec.num_points3D()} points")
    if focal_note:
        notes.append(focal_note)
    anchor = None
    if gnss:
        anchor, metric, note = geo_register(rec, gnss, metric)
        notes.append(note)
    log.info("; ".join(notes))
    meta = MapMetadata(
        frame_id=frame_id or Path(out).name,
        conf_name=conf_name,
        conf=conf,
        metric_scale=metric,
        geo_anchor=anchor,
        up=None if up is None else {"x": float(up[0]), "y": float(up[1]), "z": float(up[2])},
        source=source or ("posed" if poses else "sfm"),
        notes=notes,
    )
    extras = {}
    # Place-gate threshold from the map's own images (leave-one-out; see gate.py).
    g = [extract_features.load_features(fdir, i.name).get("global") for i in rec.images.values() if i.has_pose]
    if len(g) >= 2 and all(x is not None for x in g):
        cal = gate.calibrate(np.stack(g).astype(np.float32))
        extras[gate.GATE_FILE] = cal.model_dump_json(indent=2)
        notes.append(f"place gate threshold {cal.threshold:.3f} (leave-one-out min {cal.loo_min:.3f})")
    return write_bundle(Path(out), rec, fdir, meta.model_copy(update={"notes": notes}), extras)


def build_from_kapture(out: Path, kapture_dir: Path, conf_name: str = "sift", **kw) -> Path:
    cap = read_kapture(kapture_dir)
    names = kw.pop("names", None) or sorted(cap.poses)
    return build(
        out,
        cap.image_dir,
        conf_name,
        names=names,
        cameras=cap.cameras,
        poses=cap.poses,
        gnss=cap.gnss,
        metric=kw.pop("metric", True),
        source="posed",
        **kw,
    )


def build_from_capture(
    out: Path,
    capture: Path,
    conf_name: str = "sift",
    *,
    capture_format: str | None = None,
    up: tuple[float, float, float] | None = None,
    max_frames: int = 400,
    zip_limits: dict | None = None,
    refine: bool = False,
    **kw,
) -> Path:
    """A metric map from a phone app's posed capture (Polycam, Stray Scanner, Record3D,
    nerfstudio, kapture: :mod:`.captures`), the capture's poses kept and its world's up axis
    (gravity) written to ``metadata.json`` (``up`` overrides it). Dense captures are thinned by
    motion to at most ``max_frames`` frames. ``refine``: bundle adjustment with the capture's
    positions as priors, kept when it lowers the reprojection error (:mod:`.captures.refine`)."""
    from .captures import CaptureError, open_capture, select_by_motion

    out = Path(out)
    work_dir = Path(kw.pop("work_dir", None) or out.with_name(out.name + ".work"))
    cap = open_capture(capture, work_dir, capture_format, zip_limits=zip_limits, max_frames=max_frames)
    if cap.video is None and len(cap.frames) > max_frames:
        cap.frames = select_by_motion(cap.frames, max_frames=max_frames)
    names = kw.pop("names", None)
    if names is not None:
        by = {f.name: f for f in cap.frames}
        if missing := [n for n in names if n not in by]:
            raise CaptureError(f"{capture}: no frame named {missing[0]}")
        cap.frames = [by[n] for n in names]
    if up is None and cap.up is not None:
        up = tuple(float(v) for v in cap.up)
    if up is not None:
        u = np.asarray(up, float)
        if u.shape != (3,) or not np.all(np.isfinite(u)) or np.linalg.norm(u) < 1e-9:
            raise CaptureError(f"up {up!r} is not a direction")
        up = tuple(float(v) for v in u / np.linalg.norm(u))
    return build(
        out,
        cap.image_dir,
        conf_name,
        names=[f.name for f in cap.frames],
        work_dir=work_dir,
        cameras=cap.cameras(),
        poses=cap.poses(),
        gnss={n: g for n, g in cap.gnss.items() if n in {f.name for f in cap.frames}} or None,
        metric=kw.pop("metric", True),
        source="posed",
        up=up,
        extra_notes=cap.notes + ([f"up {tuple(round(v, 4) for v in up)} from the capture"] if up else []),
        refine=refine,
        **kw,
    )


def build_from_video(out: Path, video: Path, conf_name: str = "sift", *, max_frames: int = 300, **kw) -> Path:
    """A map from a plain video: frames chosen by sharpness and overlap (decoded as a stream
    into the work directory, resumable), then incremental SfM as for photos (not metric). The
    focal length starts from the container's 35 mm equivalent (QuickTime metadata, as iPhones
    write it) when present; bundle adjustment refines it either way."""
    from .captures.mp4meta import FOCAL_KEY, focal_35mm
    from .captures.video import select_frames, video_size

    out = Path(out)
    work_dir = Path(kw.pop("work_dir", None) or out.with_name(out.name + ".work"))
    frame_dir = work_dir / "video_frames"
    names = select_frames(video, frame_dir, max_frames=max_frames)
    notes = [f"video {Path(video).name}: {len(names)} frames kept (sharpness and overlap)"]
    cameras = None
    f35 = focal_35mm(Path(video))
    if f35 is not None:
        w, h = video_size(Path(video))
        f = f35 / 36.0 * max(w, h)
        cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=w, height=h, params=[f, w / 2, h / 2, 0.0])
        cameras = dict.fromkeys(names, cam)
        notes.append(f"focal length {f:.1f} px from the container's {FOCAL_KEY} ({f35:g} mm)")
    return build(out, frame_dir, conf_name, names=names, work_dir=work_dir, cameras=cameras, extra_notes=notes, **kw)


def build_from_colmap(out: Path, model_dir: Path, image_dir: Path, conf_name: str = "sift", **kw) -> Path:
    """Re-triangulate an existing COLMAP model's poses with this node's features.

    A COLMAP model's scale is arbitrary unless its maker says otherwise (``metric=True``).
    """
    cameras, poses = read_colmap_model(model_dir)
    names = kw.pop("names", None) or sorted(poses)
    return build(
        out,
        image_dir,
        conf_name,
        names=names,
        cameras=cameras,
        poses=poses,
        metric=kw.pop("metric", False),
        source="colmap",
        **kw,
    )
