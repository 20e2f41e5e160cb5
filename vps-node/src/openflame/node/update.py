"""``openflame node update``: new photos registered into an existing map, as its next version.

COLMAP's "register new images into an existing model" (``image_registrator``, and the mapper
with an input model and ``fix_existing_frames``), on the node's own features:

1. the new photos' features, with the map's own configuration (masking included);
2. pairs: every new photo with its most similar new photos and map images (global descriptor, or
   the mutual matches of a sample of each image's best keypoints); their matches;
3. a COLMAP database holding the map's cameras, rigs, frames and images under their own ids and
   keypoints (the bundle's features are exactly the model's 2D points), and the new photos;
   two-view verification of the new pairs;
4. COLMAP's incremental mapper continuing the map: the existing frames' poses and the existing
   cameras' intrinsics are held constant (``fix_existing_frames``, ``constant_cameras``), so the
   map frame, its scale and every existing camera stay where they are; new images register by
   2D-3D matches (the ones seeing only a changed part through points the others triangulated),
   new points are triangulated and the mapper's local bundle adjustments refine the new images,
   their points and (photos without known intrinsics) their cameras;
5. the bundle written as the next version (versions.py) with the map's frame id, geo anchor, up
   axis and scale; the place gate recalibrated on all images; the pointer replaced atomically.

The waypoints file sits beside the map directory and is untouched: the frame did not move.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from . import extract_features, gate, match_features, reconstruction, versions
from .bundle import MapBundle, write_bundle
from .files import feature_path
from .images import exif_focal_px, list_images, read_size
from .matching import match_mutual_nn

log = logging.getLogger(__name__)

#: Extra files of a bundle carried into the next version (the gate is recalibrated, unless it
#: has a trained head).
CARRIED = ("confidence.json", "gate_head.npz")


@dataclass
class UpdateResult:
    path: Path  # the new version's bundle
    version: int
    previous_version: int
    new_images: int
    registered: int  # of the new images
    unregistered: list[str]
    points_before: int
    points_after: int
    max_camera_shift: float  # largest move of an existing camera centre (map units)
    seconds: float
    notes: list[str] = field(default_factory=list)
    stages_s: dict[str, float] = field(default_factory=dict)

    def summary(self) -> dict:
        d = dict(self.__dict__)
        d["path"] = str(self.path)
        return d


def parse_camera(text: str) -> tuple[str, list[float]]:
    """``MODEL:p1,p2,...`` (COLMAP's camera model names and parameter order)."""
    model, _, params = text.strip().partition(":")
    try:
        values = [float(p) for p in params.split(",") if p.strip()]
    except ValueError:
        raise ValueError(f"camera {text!r}: parameters must be numbers (MODEL:p1,p2,...)") from None
    try:
        cam = pycolmap.Camera(model=model, width=1, height=1, params=values)
    except Exception as e:  # pycolmap raises on an unknown model or a wrong parameter count
        raise ValueError(f"camera {text!r}: {e}") from None
    if not cam.verify_params():
        raise ValueError(f"camera {text!r}: model {model} takes other parameters ({cam.params_info})")
    return model, values


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.exists():
        return
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def _new_cameras(
    image_dir: Path, names: list[str], camera: tuple[str, list[float]] | None, first_id: int
) -> tuple[dict[str, pycolmap.Camera], int]:
    """One camera per new photo: ``camera`` when given (held constant), else the EXIF focal length
    or COLMAP's guess (refined by bundle adjustment). Returns the cameras and how many are known."""
    out: dict[str, pycolmap.Camera] = {}
    known = 0
    for i, n in enumerate(names):
        w, h = read_size(image_dir / n)
        cid = first_id + i
        if camera is not None:
            cam = pycolmap.Camera(camera_id=cid, model=camera[0], width=w, height=h, params=camera[1])
            cam.has_prior_focal_length = True
            known += 1
        elif (f := exif_focal_px(image_dir / n)) is not None:
            cam = pycolmap.Camera(
                camera_id=cid, model="SIMPLE_RADIAL", width=w, height=h, params=[f, w / 2, h / 2, 0.0]
            )
            cam.has_prior_focal_length = True
        else:
            cam = reconstruction.guess_camera(cid, w, h)
        out[n] = cam
    return out, known


def _pairs(
    new: list[str], old: list[str], fdir: Path, num_new: int, num_old: int, match_conf: dict, sample: int = 256
) -> list[tuple[str, str]]:
    """Each new photo with its ``num_new`` most similar new photos and ``num_old`` most similar map
    images: by global descriptor when the configuration has one, else by the mutual matches of
    the ``sample`` best-scored keypoints of each (a cheap ranking; the full matching and the
    two-view verification then run on the chosen pairs only, not on every pair)."""
    feats = {n: extract_features.load_features(fdir, n) for n in new + old}
    if all("global" in f for f in feats.values()):
        g = {n: f["global"].astype(np.float32) for n, f in feats.items()}

        def similarity(a: str, b: str) -> float:
            return float(g[a] @ g[b])
    else:
        small = {}
        for n, f in feats.items():
            order = np.argsort(-f["scores"].reshape(-1), kind="stable")[:sample] if "scores" in f else slice(sample)
            small[n] = f["descriptors"][order].astype(np.float32)

        def similarity(a: str, b: str) -> float:
            return float(len(match_mutual_nn(small[a], small[b], **match_conf)))

    pairs: set[tuple[str, str]] = set()
    for n in new:
        for pool, k in ((new, num_new), (old, num_old)):
            others = [o for o in pool if o != n]
            if k >= len(others):
                chosen = others
            else:
                sims = np.array([similarity(n, o) for o in others])
                chosen = [others[int(j)] for j in np.argsort(-sims, kind="stable")[:k]]
            pairs.update(tuple(sorted((n, o))) for o in chosen)  # type: ignore[misc]
    return sorted(pairs)


def _database(
    db_path: Path,
    rec: pycolmap.Reconstruction,
    new_cams: dict[str, pycolmap.Camera],
    fdir: Path,
    mpath: Path,
) -> dict[str, int]:
    """The map's cameras, rigs, frames and images under their ids, then the new photos with trivial
    rigs; keypoints from the features; the raw matches. Returns image ids by name."""
    if db_path.exists():
        db_path.unlink()
    ids: dict[str, int] = {}
    with pycolmap.Database.open(db_path) as db:
        for cid, cam in rec.cameras.items():
            db.write_camera(cam, use_camera_id=True)
            assert cid == cam.camera_id
        for rig in rec.rigs.values():
            db.write_rig(rig, use_rig_id=True)
        for frame in rec.frames.values():
            db.write_frame(frame, use_frame_id=True)
        for img in rec.images.values():
            db.write_image(img, use_image_id=True)
            f = extract_features.load_features(fdir, img.name)
            kp = f["keypoints"].astype(np.float32)
            if len(kp) != img.num_points2D():
                raise ValueError(f"{img.name}: the map has {img.num_points2D()} 2D points but {len(kp)} keypoints")
            db.write_keypoints(img.image_id, kp)
            ids[img.name] = img.image_id
        skeleton = pycolmap.Reconstruction()
        for name, cam in new_cams.items():
            i = cam.camera_id
            skeleton.add_camera_with_trivial_rig(cam)
            skeleton.add_image_with_trivial_frame(
                pycolmap.Image(name=name, camera_id=i, image_id=i), pycolmap.Rigid3d()
            )
            db.write_camera(cam, use_camera_id=True)
            db.write_rig(skeleton.rig(i), use_rig_id=True)
            db.write_frame(skeleton.frame(i), use_frame_id=True)
            db.write_image(skeleton.image(i), use_image_id=True)
            db.write_keypoints(i, extract_features.load_features(fdir, name)["keypoints"].astype(np.float32))
            ids[name] = i
        for (a, b), m in match_features.load_matches(mpath).items():
            if a in ids and b in ids and len(m):
                db.write_matches(ids[a], ids[b], m.astype(np.uint32))
        # The map's own correspondences, from its tracks (the build's verified matches are not in
        # the bundle): the mapper's correspondence graph then holds every existing image and
        # continues its tracks instead of starting new ones beside them.
        for (ia, ib), m in _track_matches(rec).items():
            db.write_matches(ia, ib, m)
            tvg = pycolmap.TwoViewGeometry()
            tvg.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            tvg.inlier_matches = m
            tvg.cam2_from_cam1 = rec.image(ib).cam_from_world() * rec.image(ia).cam_from_world().inverse()
            db.write_two_view_geometry(ia, ib, tvg)
    return ids


def _track_matches(rec: pycolmap.Reconstruction) -> dict[tuple[int, int], np.ndarray]:
    """Per pair of map images (smaller id first), the (point2D, point2D) pairs seeing one 3D point."""
    out: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for p in rec.points3D.values():
        els = sorted((e.image_id, e.point2D_idx) for e in p.track.elements)
        for i in range(len(els)):
            for j in range(i + 1, len(els)):
                (a, pa), (b, pb) = els[i], els[j]
                if a != b:
                    out.setdefault((a, b), []).append((pa, pb))
    res = {}
    for k, v in out.items():
        m = np.unique(np.array(v, np.uint32), axis=0)
        # One 2D point matches at most one other in a pair (a track may hold an image twice).
        _, first = np.unique(m[:, 0], return_index=True)
        m = m[np.sort(first)]
        _, first = np.unique(m[:, 1], return_index=True)
        res[k] = np.ascontiguousarray(m[np.sort(first)])
    return res


def update_map(
    map_dir: Path,
    image_dir: Path,
    *,
    names: list[str] | None = None,
    camera: tuple[str, list[float]] | None = None,
    work_dir: Path | None = None,
    seed: int = 0,
    num_pairs: int = 8,
    num_old_pairs: int = 6,
    log_dir: Path | None = None,
    activate: bool = True,
) -> UpdateResult:
    """Register the photos of ``image_dir`` into the map at ``map_dir`` and write its next version.

    ``num_pairs`` / ``num_old_pairs``: how many new photos and map images each new photo is
    matched with (the most similar ones). ``camera`` (``(model, params)``) is the new photos'
    known intrinsics; without it each photo starts from its EXIF focal length or COLMAP's guess
    and bundle adjustment estimates it. With ``activate`` (the default) the new version is put in
    service; otherwise it is only written.
    """
    t0 = time.perf_counter()
    map_dir, image_dir = Path(map_dir), Path(image_dir)
    if not image_dir.is_dir():
        raise FileNotFoundError(f"{image_dir}: no such folder")
    with versions.writer_lock(map_dir):
        old = MapBundle(map_dir)
        rec = old.rec
        old_names = sorted(img.name for img in rec.images.values() if img.has_pose)
        new = sorted(names or list_images(image_dir))
        clash = sorted(set(new) & {img.name for img in rec.images.values()})
        if clash:
            raise ValueError(
                f"{len(clash)} new photos have the names of map images ({', '.join(clash[:3])}): rename them"
            )
        conf = old.meta.conf
        work = Path(work_dir) if work_dir else Path(tempfile.mkdtemp(prefix="openflame-update-"))
        work.mkdir(parents=True, exist_ok=True)
        reconstruction.log_colmap_to(log_dir or work / "logs")
        fdir = work / "features"
        for n in old_names:
            _link_or_copy(feature_path(old.path / "features", n), feature_path(fdir, n))
        stages: dict[str, float] = {}
        tic = time.perf_counter()

        def lap(name: str) -> None:
            nonlocal tic
            now = time.perf_counter()
            stages[name] = round(now - tic, 3)
            tic = now

        featurizer = extract_features.QueryFeaturizer(conf)
        extract_features.main(image_dir, new, fdir, conf, featurizer)
        lap("features")
        match_conf = featurizer.extractor.match_conf
        pairs = _pairs(new, old_names, fdir, num_pairs, num_old_pairs, match_conf)
        mpath = match_features.main(pairs, fdir, work / "matches.npz", match_conf)
        lap("matching")
        first = 1 + max([*rec.cameras, *rec.images, *rec.rigs, *rec.frames, 0])
        new_cams, known = _new_cameras(image_dir, new, camera, first)
        sfm = work / "sfm"
        shutil.rmtree(sfm, ignore_errors=True)
        (sfm / "input").mkdir(parents=True)
        db = sfm / "database.db"
        _database(db, rec, new_cams, fdir, mpath)
        new_set = set(new)
        reconstruction.verify(
            db, [p for p in pairs if p[0] in new_set or p[1] in new_set], sfm, seed,
            float(conf["features"].get("verify_max_error", 4.0)),
        )  # fmt: skip
        lap("database_and_verification")
        rec.write_binary(str(sfm / "input"))
        opts = reconstruction._pipeline_options(seed, 1)
        opts.fix_existing_frames = True
        constant = sorted(rec.cameras) + ([c.camera_id for c in new_cams.values()] if camera is not None else [])
        opts.constant_cameras = set(constant)
        opts.mapper.fix_existing_frames = True
        opts.mapper.constant_cameras = set(constant)
        opts.multiple_models = False
        opts.triangulation.ignore_two_view_tracks = False
        pycolmap.set_random_seed(seed)
        (sfm / "models").mkdir()
        models = pycolmap.incremental_mapping(db, image_dir, sfm / "models", opts, input_path=sfm / "input")
        if not models:
            raise RuntimeError("the mapper returned no model (the new photos match nothing in the map?)")
        out = max(models.values(), key=lambda r: r.num_reg_images())
        lap("registration")
        by_name = {img.name: img for img in out.images.values()}
        shift = 0.0
        for n in old_names:
            if n not in by_name or not by_name[n].has_pose:
                raise RuntimeError(f"map image {n} lost its pose in the update; nothing was written")
            a = rec.find_image_with_name(n).projection_center()
            shift = max(shift, float(np.linalg.norm(by_name[n].projection_center() - a)))
        registered = [n for n in new if n in by_name and by_name[n].has_pose]
        missing = [n for n in new if n not in registered]
        if not registered:
            raise RuntimeError(
                f"none of the {len(new)} new photos registered in the map (too little overlap with it); "
                "nothing was written"
            )
        version = versions.next_version(map_dir)
        notes = [
            *old.meta.notes,
            f"version {version}: {len(registered)} of {len(new)} new photos registered into version {old.version} "
            f"({out.num_points3D()} points, was {rec.num_points3D()}); existing cameras moved at most {shift:.2e}",
        ]
        if known:
            notes.append(f"version {version}: new photos' intrinsics given and held constant")
        extras: dict[str, str] = {}
        carried = [n for n in CARRIED if (old.path / n).is_file()]
        if (old.path / gate.HEAD_FILE).is_file():
            # A gate with a trained head keeps its calibration (it was fitted with the head).
            carried.append(gate.GATE_FILE)
        g = [extract_features.load_features(fdir, i.name).get("global") for i in out.images.values() if i.has_pose]
        if gate.GATE_FILE not in carried and len(g) >= 2 and all(x is not None for x in g):
            cal = gate.calibrate(np.stack(g).astype(np.float32))
            extras[gate.GATE_FILE] = cal.model_dump_json(indent=2)
        meta = old.meta.model_copy(update={"version": version, "created": time.time(), "notes": notes})
        target = versions.version_dir(map_dir, version)
        write_bundle(target, out, fdir, meta, extras)
        for name in carried:
            shutil.copyfile(old.path / name, target / name)
        versions.fsync_dir(target.parent)
        if activate:
            versions.set_current(map_dir, version)
        lap("write")
        if work_dir is None:
            shutil.rmtree(work, ignore_errors=True)
    res = UpdateResult(
        path=target, version=version, previous_version=old.version, new_images=len(new), registered=len(registered),
        unregistered=missing, points_before=rec.num_points3D(), points_after=out.num_points3D(),
        max_camera_shift=shift, seconds=time.perf_counter() - t0, notes=notes[len(old.meta.notes):], stages_s=stages,
    )  # fmt: skip
    log.info("update: %s", res.summary())
    return res
