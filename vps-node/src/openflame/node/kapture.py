"""Posed captures in kapture 1.1 text form (what ARKit/Polycam-style exports convert to).

Reads ``sensors/sensors.txt`` (cameras: COLMAP model names and parameters), ``trajectories.txt``
(per timestamp and camera: ``qw qx qy qz tx ty tz`` of the world-to-camera transform),
``records_camera.txt`` (image files under ``sensors/records_data``) and optionally
``records_gnss.txt`` (``lon lat alt`` in EPSG:4326).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap


@dataclass
class PosedCapture:
    image_dir: Path
    cameras: dict[str, pycolmap.Camera]  # by image name
    poses: dict[str, pycolmap.Rigid3d]  # cam_from_world, by image name
    gnss: dict[str, tuple[float, float, float]] = field(default_factory=dict)  # (lat, lon, h) by image name


def _rows(path: Path) -> list[list[str]]:
    if not path.is_file():
        return []
    out = []
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            out.append([c.strip() for c in line.split(",")])
    return out


def read_kapture(root: Path) -> PosedCapture:
    sensors_dir = Path(root) / "sensors"
    if not (sensors_dir / "sensors.txt").is_file():
        raise FileNotFoundError(f"{root}: no sensors/sensors.txt (not a kapture 1.1 folder)")
    cams: dict[str, pycolmap.Camera] = {}
    gnss_ids = set()
    for r in _rows(sensors_dir / "sensors.txt"):
        sid, kind = r[0], r[2]
        if kind == "camera":
            model, w, h, params = r[3], int(r[4]), int(r[5]), [float(v) for v in r[6:]]
            cams[sid] = pycolmap.Camera(model=model, width=w, height=h, params=params)
        elif kind == "gnss":
            gnss_ids.add(sid)
    images: dict[tuple[str, str], str] = {}
    for ts, dev, path in (r[:3] for r in _rows(sensors_dir / "records_camera.txt")):
        images[(ts, dev)] = path
    cameras, poses, gnss = {}, {}, {}
    for r in _rows(sensors_dir / "trajectories.txt"):
        key = (r[0], r[1])
        if key not in images or r[1] not in cams:
            continue
        qw, qx, qy, qz, tx, ty, tz = (float(v) for v in r[2:9])
        name = images[key]
        poses[name] = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([qx, qy, qz, qw])), np.array([tx, ty, tz]))
        cameras[name] = cams[r[1]]
    by_ts = {ts: name for (ts, _), name in images.items()}
    for r in _rows(sensors_dir / "records_gnss.txt"):
        if r[1] in gnss_ids and r[0] in by_ts:
            gnss[by_ts[r[0]]] = (float(r[3]), float(r[2]), float(r[4]))
    if not poses:
        raise ValueError(f"{root}: no image has both a camera record and a trajectory")
    return PosedCapture(sensors_dir / "records_data", cameras, poses, gnss)


def read_colmap_model(model_dir: Path) -> tuple[dict[str, pycolmap.Camera], dict[str, pycolmap.Rigid3d]]:
    """Intrinsics and ``cam_from_world`` per image name of a COLMAP model (text or binary)."""
    rec = pycolmap.Reconstruction(str(model_dir))
    cameras, poses = {}, {}
    for img in rec.images.values():
        if img.has_pose:
            cameras[img.name] = rec.cameras[img.camera_id]
            poses[img.name] = img.cam_from_world()
    if not poses:
        raise ValueError(f"{model_dir}: the COLMAP model has no posed images")
    return cameras, poses
