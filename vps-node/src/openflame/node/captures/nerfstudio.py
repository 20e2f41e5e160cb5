"""nerfstudio's ``transforms.json`` (what ``ns-process-data`` writes, from Polycam, Record3D,
COLMAP and others).

Top level: intrinsics shared by all frames (``fl_x``, ``fl_y``, ``cx``, ``cy``, ``w``, ``h``,
optional ``k1``, ``k2``, ``p1``, ``p2``, ``camera_model``), optional ``applied_transform`` (3x4)
and ``applied_scale``; ``frames``: per frame ``file_path`` (relative to the file's folder),
``transform_matrix`` (4x4 camera-to-world, row-major lists, **OpenGL camera axes**) and any
intrinsic overriding the shared one. ``applied_transform`` is "the transformation to saved
coordinates from original data coordinates" (nerfstudio's nerfstudio_dataparser.py): the saved
``transform_matrix`` is ``A @ T_original``, so ``A^-1`` is applied to recover the original world
(COLMAP's, for ``ns-process-data images``). nerfstudio's world carries no gravity: ``up`` is
unknown unless given (``openflame node build --up``). Only ``camera_model`` ``OPENCV`` (the
default, with k1, k2, p1, p2) and ``PINHOLE``-like intrinsics are read; fisheye models are refused.
"""

from __future__ import annotations

import json
from pathlib import Path, PurePosixPath

import numpy as np

from . import GL_TO_CV, Capture, CaptureError, CaptureFrame, check_image_sizes, finite, intrinsics, pose

MAX_JSON = 256 << 20


def detect(root: Path) -> bool:
    return (root / "transforms.json").is_file()


def _matrix(m, shape: tuple[int, int], what: str) -> np.ndarray:
    a = finite(m, what)
    if a.shape != shape:
        raise CaptureError(f"{what}: expected a {shape[0]}x{shape[1]} matrix, got shape {a.shape}")
    return a


def read(root: Path, work_dir: Path | None = None, **_) -> Capture:
    path = root if root.is_file() else root / "transforms.json"
    base = path.parent
    if path.stat().st_size > MAX_JSON:
        raise CaptureError(f"{path}: {path.stat().st_size} bytes (at most {MAX_JSON})")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise CaptureError(f"{path}: not JSON ({e})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
        raise CaptureError(f"{path}: a transforms.json needs a frames list")
    model = str(meta.get("camera_model", "OPENCV")).upper()
    if model not in ("OPENCV", "PINHOLE", "PERSPECTIVE"):
        raise CaptureError(f"{path}: camera_model {model} is not read (OPENCV or PINHOLE only)")
    A = np.eye(4)
    if "applied_transform" in meta:
        A[:3] = _matrix(meta["applied_transform"], (3, 4), f"{path}: applied_transform")
        A[:3, :3] = pose(A[:3, :3], A[:3, 3], f"{path}: applied_transform")[:3, :3]
    if float(meta.get("applied_scale", 1.0)) != 1.0:
        raise CaptureError(f"{path}: applied_scale {meta['applied_scale']} is not undone by this reader (not metric)")
    A_inv = np.linalg.inv(A)
    frames = []
    for i, fr in enumerate(meta["frames"]):
        what = f"{path}: frame {i}"
        if not isinstance(fr, dict) or "file_path" not in fr or "transform_matrix" not in fr:
            raise CaptureError(f"{what}: needs file_path and transform_matrix")

        def get(k, fr=fr, what=what):
            v = fr.get(k, meta.get(k))
            if v is None:
                raise CaptureError(f"{what}: no {k} (per frame or shared)")
            return v

        fx, fy, cx, cy, w, h = intrinsics(get("fl_x"), get("fl_y"), get("cx"), get("cy"), get("w"), get("h"), what)
        dist = tuple(float(fr.get(k, meta.get(k, 0.0))) for k in ("k1", "k2", "p1", "p2"))
        if any(float(fr.get(k, meta.get(k, 0.0))) for k in ("k3", "k4")):
            raise CaptureError(f"{what}: k3/k4 distortion is not read")
        finite(dist, what)
        M = _matrix(fr["transform_matrix"], (4, 4), f"{what}: transform_matrix")
        if not np.allclose(M[3], [0, 0, 0, 1]):
            raise CaptureError(f"{what}: transform_matrix's last row is {M[3].tolist()}, not [0, 0, 0, 1]")
        T_gl = A_inv @ pose(M[:3, :3], M[:3, 3], what)
        rel = PurePosixPath(str(fr["file_path"]).replace("\\", "/"))
        if rel.is_absolute() or ".." in rel.parts:
            raise CaptureError(f"{what}: file_path {fr['file_path']!r} points outside the capture folder")
        name = str(PurePosixPath(*[p for p in rel.parts if p != "."]))
        frames.append(CaptureFrame(name, w, h, fx, fy, cx, cy, T_gl @ GL_TO_CV, params=dist if any(dist) else ()))
    cap = Capture("nerfstudio", base, base, frames, up=None, notes=[f"nerfstudio: {len(frames)} frames"])
    check_image_sizes(cap)
    return cap
