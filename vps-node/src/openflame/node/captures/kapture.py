"""kapture 1.1 (text form), read by :func:`openflame.node.kapture.read_kapture` as before; its
cameras are kept as they are (any COLMAP model), its GNSS fixes geo-register the map."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..kapture import read_kapture
from . import Capture, CaptureError, CaptureFrame


def detect(root: Path) -> bool:
    return (root / "sensors" / "sensors.txt").is_file()


def read(root: Path, work_dir: Path | None = None, **_) -> Capture:
    try:
        cap = read_kapture(root)
    except (ValueError, IndexError) as e:
        raise CaptureError(f"{root}: {e}") from None
    frames = []
    for name in sorted(cap.poses):
        p, cam = cap.poses[name], cap.cameras[name]
        T_cw = np.eye(4)
        T_cw[:3, :3], T_cw[:3, 3] = p.rotation.matrix(), p.translation
        if not np.all(np.isfinite(T_cw)):
            raise CaptureError(f"{root}: the pose of {name} is not finite")
        frames.append(
            CaptureFrame(
                name,
                cam.width,
                cam.height,
                cam.focal_length_x,
                cam.focal_length_y,
                cam.principal_point_x,
                cam.principal_point_y,
                np.linalg.inv(T_cw),
            )
        )
    return Capture("kapture", root, cap.image_dir, frames, gnss=cap.gnss, colmap_cameras=cap.cameras)
