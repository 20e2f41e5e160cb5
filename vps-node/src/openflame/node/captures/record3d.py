"""Record3D: the ``.r3d`` file (a zip) and the exported folder ("EXR + JPG" export).

``.r3d``: ``metadata`` (JSON) and ``rgbd/<i>.jpg`` (+ ``<i>.depth``, ``<i>.conf``, LZFSE
compressed, not used here). Exported folder: ``metadata.json`` and ``rgb/<i>.jpg`` (+ ``depth/``).
``i`` counts from 0, one image per pose.

``metadata``: ``w``, ``h`` (the RGB size), ``K`` (the 3x3 intrinsics as 9 numbers in
**column-major** order: fx, 0, 0, 0, fy, 0, cx, cy, 1), ``poses`` (per frame
``[qx, qy, qz, qw, px, py, pz]``: camera-to-world, quaternion scalar-last, in ARKit's world:
+y up, metres; the camera's OpenGL axes), optional ``frameTimestamps``, ``fps``, ``dw``, ``dh``,
``initPose``. References: nerfstudio's process_data/record3d_utils.py (``K`` reshaped and
transposed, ``Rotation.from_quat(poses[:, :4])``: scalar-last, used as an OpenGL camera-to-world),
codekansas/usa r3d.py (the same, and ``poses @ diag(1, -1, -1, 1)`` for OpenCV axes).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from openflame.protocol.pose import quat_to_matrix

from . import (
    GL_TO_CV,
    Capture,
    CaptureError,
    CaptureFrame,
    check_image_sizes,
    finite,
    intrinsics,
    pose,
    unit_quaternion,
)

MAX_METADATA = 256 << 20


def _layout(root: Path) -> tuple[Path, Path] | None:
    if (root / "metadata").is_file() and (root / "rgbd").is_dir():
        return root / "metadata", root / "rgbd"
    if (root / "metadata.json").is_file() and (root / "rgb").is_dir():
        return root / "metadata.json", root / "rgb"
    return None


def detect(root: Path) -> bool:
    return _layout(root) is not None


def read(root: Path, work_dir: Path | None = None, **_) -> Capture:
    lay = _layout(root)
    if lay is None:
        raise CaptureError(f"{root}: not a Record3D capture (metadata + rgbd/, or metadata.json + rgb/)")
    meta_path, img_dir = lay
    if meta_path.stat().st_size > MAX_METADATA:
        raise CaptureError(f"{meta_path}: {meta_path.stat().st_size} bytes of metadata (at most {MAX_METADATA})")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise CaptureError(f"{meta_path}: not JSON ({e})") from None
    if not isinstance(meta, dict) or any(k not in meta for k in ("w", "h", "K", "poses")):
        raise CaptureError(f"{meta_path}: Record3D metadata needs w, h, K and poses")
    K = finite(meta["K"], f"{meta_path}: K")
    if K.shape != (9,):
        raise CaptureError(f"{meta_path}: K must be 9 numbers, it has shape {K.shape}")
    K = K.reshape(3, 3).T  # column-major
    if not np.allclose(K[2], [0, 0, 1]) or abs(K[0, 1]) > 1e-6 or abs(K[1, 0]) > 1e-6:
        raise CaptureError(
            f"{meta_path}: K read column-major is not a camera matrix ({K.round(3).tolist()}); "
            "Record3D writes fx, 0, 0, 0, fy, 0, cx, cy, 1"
        )
    fx, fy, cx, cy, w, h = intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], meta["w"], meta["h"], str(meta_path))
    poses = meta["poses"]
    if not isinstance(poses, list):
        raise CaptureError(f"{meta_path}: poses must be a list")
    imgs = {p.stem: p for p in img_dir.iterdir() if p.suffix.lower() == ".jpg"}
    bad = [s for s in imgs if not s.isdigit()]
    if bad:
        raise CaptureError(f"{img_dir}: unexpected image {imgs[bad[0]].name} (Record3D names them 0.jpg, 1.jpg, ...)")
    if len(imgs) != len(poses):
        raise CaptureError(f"{root}: {len(imgs)} images but {len(poses)} poses in {meta_path.name}")
    if missing := [i for i in range(len(poses)) if str(i) not in imgs]:
        raise CaptureError(f"{img_dir}: image {missing[0]}.jpg is missing")
    ts = meta.get("frameTimestamps")
    ts = ts if isinstance(ts, list) and len(ts) == len(poses) else None
    frames = []
    for i, p in enumerate(poses):
        what = f"{meta_path}: pose {i}"
        v = finite(p, what)
        if v.shape != (7,):
            raise CaptureError(f"{what}: a pose is 7 numbers (qx, qy, qz, qw, px, py, pz)")
        q = unit_quaternion(v[:4], what)
        T_gl = pose(quat_to_matrix(q), v[4:], what)
        t = float(ts[i]) if ts is not None and isinstance(ts[i], int | float) else None
        frames.append(CaptureFrame(f"{i}.jpg", w, h, fx, fy, cx, cy, T_gl @ GL_TO_CV, timestamp=t, index=i))
    cap = Capture(
        "record3d",
        root,
        img_dir,
        frames,
        up=np.array([0.0, 1.0, 0.0]),
        notes=[f"Record3D: {len(frames)} frames ({'r3d' if meta_path.name == 'metadata' else 'exported folder'})"],
    )
    check_image_sizes(cap)
    return cap
