"""Posed captures from the apps organizations scan with: one reader per format, a detector, and
the common form every reader returns (:class:`Capture`).

Every reader turns its app's conventions into one: per frame a pinhole camera (pixels, the
stored image's size) and ``T_world_cam``, the camera-to-world transform with **OpenCV camera
axes** (x right, y down, z forward), in the app's metric world; and the world's up axis
(against gravity) when the app knows it. docs/node-guide.md ("Captures from phone apps") lists
each app's conventions and the source they were read from.

A capture that cannot be read gives one :class:`CaptureError` whose message says what is wrong
and where; nothing is written next to the capture (zips are extracted, and video frames decoded,
into the build's work directory).
"""

from __future__ import annotations

import math
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: The camera axes of OpenGL (x right, y up, z backward) to those of OpenCV: flip y and z.
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


class CaptureError(ValueError):
    """A capture that cannot be imported; the message says what is wrong and where."""


@dataclass
class CaptureFrame:
    name: str  # image name under Capture.image_dir
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    T_world_cam: np.ndarray  # 4x4 camera-to-world, OpenCV camera axes
    timestamp: float | None = None
    index: int | None = None  # frame number in a video source
    params: tuple[float, ...] = ()  # extra distortion (OPENCV model: k1, k2, p1, p2)


@dataclass
class Capture:
    format: str
    root: Path
    image_dir: Path
    frames: list[CaptureFrame]
    up: np.ndarray | None = None  # world up axis (unit), when the app's world is gravity-aligned
    gnss: dict[str, tuple[float, float, float]] = field(default_factory=dict)  # (lat, lon, h) by name
    notes: list[str] = field(default_factory=list)
    video: Path | None = None  # frames still to be decoded from this video (Stray Scanner)
    colmap_cameras: dict | None = None  # kapture: its own COLMAP cameras, used as they are

    def cameras(self):
        import pycolmap

        if self.colmap_cameras is not None:
            return {f.name: self.colmap_cameras[f.name] for f in self.frames}
        out = {}
        for f in self.frames:
            if f.params:
                model, params = "OPENCV", [f.fx, f.fy, f.cx, f.cy, *f.params]
            else:
                model, params = "PINHOLE", [f.fx, f.fy, f.cx, f.cy]
            out[f.name] = pycolmap.Camera(model=model, width=f.width, height=f.height, params=params)
        return out

    def poses(self):
        """``cam_from_world`` per image name (what the posed build keeps fixed)."""
        import pycolmap

        out = {}
        for f in self.frames:
            T = np.linalg.inv(f.T_world_cam)
            out[f.name] = pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3]), T[:3, 3])
        return out


# ------------------------------------------------------------------ checks shared by the readers


def finite(values, what: str) -> np.ndarray:
    try:
        a = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise CaptureError(f"{what}: not numbers: {values!r}"[:300]) from None
    if not np.all(np.isfinite(a)):
        raise CaptureError(f"{what}: not finite (NaN or infinity)")
    return a


def unit_quaternion(q, what: str, tol: float = 1e-3) -> np.ndarray:
    """``q`` as [x, y, z, w], refused unless finite and of unit length (within ``tol``)."""
    q = finite(q, what)
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > tol:
        raise CaptureError(f"{what}: quaternion of length {n:.6g}, not a unit quaternion")
    return q / n


def rotation(R, what: str, tol: float = 1e-3) -> np.ndarray:
    R = finite(R, what)
    if R.shape != (3, 3):
        raise CaptureError(f"{what}: a rotation must be 3x3")
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > tol or np.linalg.det(R) < 0:
        raise CaptureError(f"{what}: not a rotation (|R^T R - I| = {err:.3g}, det {np.linalg.det(R):.3g})")
    # Orthonormalise (float32 exports carry 1e-7 errors): the nearest rotation.
    u, _, vt = np.linalg.svd(R)
    return u @ vt


def pose(R, t, what: str) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotation(R, what)
    T[:3, 3] = finite(t, what)
    return T


def intrinsics(fx, fy, cx, cy, width, height, what: str) -> tuple[float, float, float, float, int, int]:
    fx, fy, cx, cy = (float(v) for v in finite([fx, fy, cx, cy], what))
    try:
        w, h = int(width), int(height)
    except (TypeError, ValueError):
        raise CaptureError(f"{what}: image size {width!r} x {height!r} is not a number") from None
    if not (0 < w <= 20000 and 0 < h <= 20000):
        raise CaptureError(f"{what}: image size {w} x {h} out of range")
    if not (fx > 0 and fy > 0):
        raise CaptureError(f"{what}: focal length {fx:g}, {fy:g} must be positive")
    if not (0 <= cx <= w and 0 <= cy <= h):
        raise CaptureError(f"{what}: principal point ({cx:g}, {cy:g}) outside the {w} x {h} image")
    return fx, fy, cx, cy, w, h


def image_size(path: Path) -> tuple[int, int]:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return im.size
    except (OSError, UnidentifiedImageError) as e:
        raise CaptureError(f"{path}: not a readable image ({e})") from None


def check_image_sizes(cap: Capture) -> None:
    for f in cap.frames:
        p = cap.image_dir / f.name
        if not p.is_file():
            raise CaptureError(f"{cap.root}: image {f.name} is missing")
        w, h = image_size(p)
        if (w, h) != (f.width, f.height):
            raise CaptureError(
                f"{p}: the image is {w} x {h} but its camera says {f.width} x {f.height}"
                + (" (rotated?)" if (h, w) == (f.width, f.height) else "")
            )


# ------------------------------------------------------------------ frame selection


def select_by_motion(
    frames: list[CaptureFrame], step_m: float = 0.15, step_deg: float = 10.0, max_frames: int = 400
) -> list[CaptureFrame]:
    """Frames of a dense posed capture (30-60 fps video) that a map needs: a frame is kept when
    the camera has moved ``step_m`` or turned ``step_deg`` since the last kept one; then at most
    ``max_frames``, evenly spaced over the kept ones."""
    if not frames:
        return []
    kept = [frames[0]]
    for f in frames[1:]:
        a, b = kept[-1].T_world_cam, f.T_world_cam
        d = float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
        c = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2
        ang = math.degrees(math.acos(max(-1.0, min(1.0, c))))
        if d >= step_m or ang >= step_deg:
            kept.append(f)
    if len(kept) > max_frames:
        idx = np.linspace(0, len(kept) - 1, max_frames).round().astype(int)
        kept = [kept[i] for i in sorted(set(idx))]
    return kept


# ------------------------------------------------------------------ formats and detection


def _readers() -> dict[str, tuple[Callable[[Path], bool], Callable[..., Capture]]]:
    from . import kapture, nerfstudio, polycam, record3d, stray

    return {
        "polycam": (polycam.detect, polycam.read),
        "stray": (stray.detect, stray.read),
        "record3d": (record3d.detect, record3d.read),
        "nerfstudio": (nerfstudio.detect, nerfstudio.read),
        "kapture": (kapture.detect, kapture.read),
    }


FORMATS = ("polycam", "stray", "record3d", "nerfstudio", "kapture")


def _root_of(folder: Path) -> Path:
    """A zip often holds one top-level folder: the capture is inside it."""
    entries = [p for p in folder.iterdir() if not p.name.startswith((".", "__MACOSX"))]
    if len(entries) == 1 and entries[0].is_dir():
        return entries[0]
    return folder


def detect(root: Path) -> str:
    """The format of the capture folder ``root``, from its files; CaptureError when none or several fit."""
    root = Path(root)
    if root.is_file() and root.name == "transforms.json":
        return "nerfstudio"
    if not root.is_dir():
        raise CaptureError(f"{root}: not a folder, a zip or an .r3d file")
    hits = [name for name, (fits, _) in _readers().items() if fits(root)]
    if not hits:
        raise CaptureError(
            f"{root}: not a capture this node reads (looked for Polycam keyframes/, Stray Scanner odometry.csv + "
            "rgb.mp4, Record3D metadata(.json) + rgb/ or rgbd/, nerfstudio transforms.json, kapture sensors/); "
            "give --capture-format to name it"
        )
    if len(hits) > 1:
        raise CaptureError(f"{root}: looks like {' and '.join(hits)}; give --capture-format to choose")
    return hits[0]


def open_capture(
    path: Path, work_dir: Path, fmt: str | None = None, *, zip_limits: dict | None = None, **options
) -> Capture:
    """Read the capture at ``path`` (a folder, a zip or a Record3D ``.r3d``): detect its format
    (or take ``fmt``), read and check it. Zips are extracted into ``work_dir/capture`` with the
    bounds of :mod:`.safezip`. ``options`` go to the reader (``max_frames``, ...)."""
    from .safezip import extract

    path = Path(path)
    if not path.exists():
        raise CaptureError(f"{path}: no such file or folder")
    if fmt is not None and fmt not in FORMATS:
        raise CaptureError(f"unknown capture format {fmt!r}; known: {', '.join(FORMATS)}")
    root = path
    if path.is_file() and path.name != "transforms.json":
        if not zipfile.is_zipfile(path):
            raise CaptureError(f"{path}: a file, but not a zip (or .r3d) archive")
        root = _root_of(extract(path, Path(work_dir) / "capture", **(zip_limits or {})))
    fmt = fmt or detect(root)
    _, read = _readers()[fmt]
    cap = read(root, work_dir=Path(work_dir), **options)
    if not cap.frames:
        raise CaptureError(f"{path}: the capture has no frames")
    names = [f.name for f in cap.frames]
    if len(set(names)) != len(names):
        raise CaptureError(f"{path}: two frames share an image name")
    return cap
