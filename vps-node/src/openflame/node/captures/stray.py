"""Stray Scanner (strayrobots/scanner, docs/format.md and StrayScanner/Helpers/*.swift).

A dataset folder: ``rgb.mp4`` (HEVC in the current app, ``VideoEncoder.swift``; H.264 with a
90 degree "portrait" track transform in older versions), ``odometry.csv``, ``camera_matrix.csv``,
``imu.csv``, ``depth/<frame>.png`` and ``confidence/<frame>.png`` (optional, not used here).

- ``odometry.csv``: a header line ``timestamp, frame, x, y, z, qx, qy, qz, qw``, then one line
  per saved frame. ``x, y, z`` is ARKit's camera position (``frame.camera.transform``'s last
  column; metres, ARKit's gravity-aligned world, +y up). The quaternion (scalar last) is
  ``q_WA * q_AC`` with ``q_AC`` = (1, 0, 0, 0), a half turn about x (``OdometryEncoder.swift``):
  ARKit's OpenGL camera turned into **OpenCV camera axes**, so ``T_WC`` is used as it is
  (StrayVisualizer's ``stray_visualize.py`` does so, with Open3D's OpenCV-axes extrinsics).
  ``frame`` is the saved frame's number, the index of its picture in ``rgb.mp4``. Further
  columns ``fx, fy, cx, cy`` (per-frame intrinsics) are read when the header names them.
- ``camera_matrix.csv``: the 3x3 ``K`` as three comma-separated rows (``camera.intrinsics``
  transposed, written row by row), for the stored video frames' size.

The video is decoded as a stream and only the frames kept by :func:`select_by_motion` are
written (JPEG) into the work directory; the decoded frame count must equal odometry.csv's.
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np

from openflame.protocol.pose import quat_to_matrix

from . import Capture, CaptureError, CaptureFrame, finite, intrinsics, pose, select_by_motion, unit_quaternion
from .video import frames as video_frames
from .video import video_size

REQUIRED = ("timestamp", "frame", "x", "y", "z", "qx", "qy", "qz", "qw")
MAX_CSV = 512 << 20


def detect(root: Path) -> bool:
    return (root / "odometry.csv").is_file() and (root / "rgb.mp4").is_file()


def read_camera_matrix(path: Path) -> np.ndarray:
    if not path.is_file():
        raise CaptureError(f"{path.parent}: no camera_matrix.csv")
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
        rows = [[float(v) for v in line.split(",")] for line in lines if line.strip()]
    except (ValueError, UnicodeDecodeError):
        raise CaptureError(f"{path}: not three rows of three numbers") from None
    K = finite(rows, str(path)) if rows and all(len(r) == 3 for r in rows) else None
    if K is None or K.shape != (3, 3) or not np.allclose(K[2], [0, 0, 1]):
        raise CaptureError(f"{path}: not a 3x3 camera matrix with last row 0, 0, 1")
    return K


def read_odometry(path: Path) -> tuple[list[str], list[list[str]]]:
    if path.stat().st_size > MAX_CSV:
        raise CaptureError(f"{path}: {path.stat().st_size} bytes (at most {MAX_CSV})")
    text = path.read_text(encoding="utf-8", errors="replace")
    rows = [[c.strip() for c in r] for r in csv.reader(io.StringIO(text)) if any(c.strip() for c in r)]
    if not rows:
        raise CaptureError(f"{path}: empty")
    header = rows[0]
    if missing := [k for k in REQUIRED if k not in header]:
        raise CaptureError(f"{path}: header {', '.join(header)[:200]} lacks {', '.join(missing)}")
    return header, rows[1:]


def read(
    root: Path,
    work_dir: Path | None = None,
    *,
    max_frames: int = 400,
    step_m: float = 0.15,
    step_deg: float = 10.0,
    progress: bool = True,
    **_,
) -> Capture:
    if work_dir is None:
        raise CaptureError("a Stray Scanner capture needs a work directory for its decoded frames")
    K = read_camera_matrix(root / "camera_matrix.csv")
    header, rows = read_odometry(root / "odometry.csv")
    col = {k: header.index(k) for k in header}
    per_frame_k = all(k in col for k in ("fx", "fy", "cx", "cy"))
    vw, vh = video_size(root / "rgb.mp4")
    frames: list[CaptureFrame] = []
    for n, r in enumerate(rows, start=2):
        what = f"{root / 'odometry.csv'}: line {n}"
        if len(r) < len(header):
            raise CaptureError(f"{what}: {len(r)} values, the header has {len(header)}")
        try:
            idx = int(r[col["frame"]])
        except ValueError:
            raise CaptureError(f"{what}: frame {r[col['frame']]!r} is not a frame number") from None
        q = unit_quaternion([r[col[k]] for k in ("qx", "qy", "qz", "qw")], what)
        T = pose(quat_to_matrix(q), [r[col[k]] for k in ("x", "y", "z")], what)  # OpenCV axes already
        if per_frame_k:
            fx, fy, cx, cy = (r[col[k]] for k in ("fx", "fy", "cx", "cy"))
        else:
            fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        fx, fy, cx, cy, w, h = intrinsics(fx, fy, cx, cy, vw, vh, what)
        ts = finite([r[col["timestamp"]]], what)[0]
        frames.append(CaptureFrame(f"{idx:06d}.jpg", w, h, fx, fy, cx, cy, T, timestamp=float(ts), index=idx))
    if [f.index for f in frames] != list(range(len(frames))):
        raise CaptureError(f"{root / 'odometry.csv'}: frame numbers are not 0, 1, 2, ... in order")
    # Intrinsics for a frame the other way round (a rotated decode) would put the principal point
    # far from the centre: the stored frames must be the ones the camera matrix describes.
    f0 = frames[0] if frames else None
    if f0 and (abs(f0.cx - vw / 2) > 0.25 * vw or abs(f0.cy - vh / 2) > 0.25 * vh):
        raise CaptureError(
            f"{root}: camera_matrix.csv's principal point ({f0.cx:g}, {f0.cy:g}) does not fit the {vw} x {vh} video"
        )
    kept = select_by_motion(frames, step_m, step_deg, max_frames)
    out = Path(work_dir) / "stray_frames"
    _decode(root / "rgb.mp4", out, kept, len(frames), progress)
    cap = Capture(
        "stray",
        root,
        out,
        kept,
        up=np.array([0.0, 1.0, 0.0]),
        notes=[f"Stray Scanner: {len(kept)} of {len(frames)} frames kept (every {step_m} m or {step_deg} deg)"],
        video=root / "rgb.mp4",
    )
    return cap


def _decode(video: Path, out: Path, kept: list[CaptureFrame], n_rows: int, progress: bool) -> None:
    """Write the kept frames of ``video`` to ``out`` (atomically: a temporary folder renamed);
    reuse ``out`` when it holds them for the same video."""
    st = video.stat()
    stamp = {"video": str(video.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns}
    want = {f.index: f.name for f in kept}
    marker = out / "frames.json"
    if marker.is_file():
        try:
            done = json.loads(marker.read_text(encoding="utf-8"))
            if done.get("stamp") == stamp and all((out / n).is_file() for n in want.values()):
                return
        except ValueError:
            pass
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.tmp"))
    try:
        n = 0
        for i, img in video_frames(video, f"decoding {video.name}" if progress else None):
            n = i + 1
            if i in want:
                cv2.imwrite(str(tmp / want[i]), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
        if n < n_rows:
            raise CaptureError(f"{video}: {n} frames decoded but odometry.csv has {n_rows} (truncated video?)")
        if n > n_rows:
            raise CaptureError(f"{video}: {n} frames but odometry.csv has only {n_rows} poses")
        (tmp / "frames.json").write_text(json.dumps({"stamp": stamp, "frames": n}), encoding="utf-8")
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
