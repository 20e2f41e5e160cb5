"""Polycam raw data (developer mode's "Raw Data" export of a LiDAR or Room capture).

Layout (PolyCam/polyform README, "Polycam's data format"; polyform/core/capture_folder.py)::

    keyframes/images/<timestamp>.jpg        original (distorted) images
    keyframes/cameras/<timestamp>.json      per image: width, height, fx, fy, cx, cy, blur_score,
                                            timestamp, t_00 .. t_23
    keyframes/corrected_images/, corrected_cameras/   undistorted images and globally optimised
                                            poses (absent when the capture was too large)
    mesh_info.json, raw.glb, depth/, confidence/       not used here

``t_ij`` is row i, column j of the 3x4 camera-to-world transform (row-major; the last row
[0, 0, 0, 1] omitted), in ARKit's gravity-aligned world (+y up, metres) with the camera's
OpenGL axes (x right, y up, z backward: nerfstudio's polycam_utils.py uses the matrix as a
nerfstudio, i.e. OpenGL, camera-to-world after permuting the world axes). The corrected
cameras and images are used when both folders exist (polyform does the same).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import GL_TO_CV, Capture, CaptureError, CaptureFrame, check_image_sizes, intrinsics, pose

KEYS = ("width", "height", "fx", "fy", "cx", "cy", *(f"t_{i}{j}" for i in range(3) for j in range(4)))
MAX_JSON = 1 << 20


def detect(root: Path) -> bool:
    return (root / "keyframes" / "cameras").is_dir() or (root / "keyframes" / "corrected_cameras").is_dir()


def read(root: Path, work_dir: Path | None = None, **_) -> Capture:
    kf = root / "keyframes"
    corrected = (kf / "corrected_cameras").is_dir() and (kf / "corrected_images").is_dir()
    cam_dir, img_dir = (
        (kf / "corrected_cameras", kf / "corrected_images") if corrected else (kf / "cameras", kf / "images")
    )
    if not img_dir.is_dir():
        raise CaptureError(f"{root}: Polycam capture without {img_dir.relative_to(root)}/")
    cams = {p.stem: p for p in cam_dir.iterdir() if p.suffix == ".json"}
    imgs = {p.stem: p for p in img_dir.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png")}
    if not cams:
        raise CaptureError(f"{cam_dir}: no camera files")
    if missing := sorted(set(cams) - set(imgs)):
        raise CaptureError(f"{img_dir}: {len(missing)} cameras have no image (first: {missing[0]})")
    if extra := sorted(set(imgs) - set(cams)):
        raise CaptureError(f"{cam_dir}: {len(extra)} images have no camera file (first: {extra[0]})")
    frames = []
    for stem in sorted(cams, key=lambda s: (len(s), s)):
        p = cams[stem]
        if p.stat().st_size > MAX_JSON:
            raise CaptureError(f"{p}: camera file of {p.stat().st_size} bytes (at most {MAX_JSON})")
        try:
            j = json.loads(p.read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError) as e:
            raise CaptureError(f"{p}: not JSON ({e})") from None
        if not isinstance(j, dict):
            raise CaptureError(f"{p}: not a JSON object")
        if missing := [k for k in KEYS if k not in j]:
            raise CaptureError(f"{p}: missing {', '.join(missing)}")
        fx, fy, cx, cy, w, h = intrinsics(j["fx"], j["fy"], j["cx"], j["cy"], j["width"], j["height"], str(p))
        M = [[j[f"t_{i}{k}"] for k in range(4)] for i in range(3)]
        Rt = np.asarray(M, dtype=object)
        T_gl = pose(Rt[:, :3].tolist(), Rt[:, 3].tolist(), str(p))
        ts = j.get("timestamp")
        frames.append(
            CaptureFrame(
                imgs[stem].name,
                w,
                h,
                fx,
                fy,
                cx,
                cy,
                T_gl @ GL_TO_CV,
                timestamp=float(ts) if isinstance(ts, int | float) else None,
            )
        )
    cap = Capture(
        "polycam",
        root,
        img_dir,
        frames,
        up=np.array([0.0, 1.0, 0.0]),
        notes=[f"Polycam: {len(frames)} keyframes, {'corrected' if corrected else 'ARKit (uncorrected)'} poses"],
    )
    check_image_sizes(cap)
    return cap
