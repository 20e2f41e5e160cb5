"""The map bundle: what ``openflame node build`` writes and the server loads.

A bundle is a directory (format ``openflame-map/1``, documented in docs/node-guide.md)::

    metadata.json          frame id, configuration, scale, geo-anchor (a protocol GeoPose), provenance
    reconstruction/        COLMAP binary model (cameras, images, points3D, rigs, frames)
    features/<image>.npz   per map image: keypoints (the model's 2D points, same order), descriptors,
                           scores, image size, and its global descriptor (plus a 320 px JPEG
                           thumbnail, ``thumb_jpeg``) when the configuration has one
    gate.json              place-gate calibration (gate.py), written at build time
    gate_head.npz          optional projection head of the gate (``openflame node calibrate``)
    confidence.json        optional pose-confidence calibration (confidence.py)

It is written to a temporary sibling directory and renamed into place, so a crashed or
failed build never leaves a half-written bundle where the server looks.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap
from pydantic import BaseModel, ConfigDict, Field

from openflame.protocol.pose import GeoPose, Vector3

from . import versions
from .extract_features import load_features
from .files import feature_path

FORMAT = "openflame-map/1"


class MapMetadata(BaseModel):
    model_config = ConfigDict(extra="forbid")

    format: str = FORMAT
    frame_id: str = Field(min_length=1, max_length=128)
    conf_name: str
    conf: dict[str, Any]
    metric_scale: bool = Field(description="one map unit is one metre")
    geo_anchor: GeoPose | None = Field(default=None, description="GeoPose of the map origin (protocol section 10)")
    geo_accuracy_m: float | None = Field(
        default=None, ge=0, description="stated accuracy of geo_anchor (RMS residual of its control points, metres)"
    )
    up: Vector3 | None = Field(
        default=None, description="up axis in map coordinates for a gravity-aligned map (protocol section 8, map.up)"
    )
    source: str = Field(description="sfm | posed | colmap")
    version: int = Field(
        default=1, ge=1, description="map version: 1 as built, +1 with every update or replacement (versions.py)"
    )
    created: float = Field(default_factory=time.time)
    num_images: int = 0
    num_points3D: int = 0  # noqa: N815 (COLMAP's name)
    notes: list[str] = []


def write_bundle(
    out: Path,
    rec: pycolmap.Reconstruction,
    features_dir: Path,
    meta: MapMetadata,
    extras: dict[str, str] | None = None,
) -> Path:
    """Write the bundle atomically (a temporary sibling, then a rename); return its path.

    ``extras`` are further text files (name -> content) written inside the bundle before the rename.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.tmp"))
    try:
        (tmp / "reconstruction").mkdir()
        rec.write_binary(str(tmp / "reconstruction"))
        for img in rec.images.values():
            if not img.has_pose:
                continue
            dst = feature_path(tmp / "features", img.name)
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(feature_path(features_dir, img.name), dst)
        meta = meta.model_copy(update={"num_images": rec.num_reg_images(), "num_points3D": rec.num_points3D()})
        (tmp / "metadata.json").write_text(meta.model_dump_json(indent=2), encoding="utf-8")
        for name, text in (extras or {}).items():
            (tmp / name).write_text(text, encoding="utf-8")
        if out.exists():
            old = out.with_name(f".{out.name}.old{os.getpid()}")
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


@dataclass
class MapImage:
    name: str
    image_id: int
    descriptors: np.ndarray  # float32 [m, d]: only keypoints with a 3D point
    point3D_ids: np.ndarray  # noqa: N815 int64 [m]
    keypoints: np.ndarray  # float32 [m, 2]: where those points are seen in this image
    image_size: tuple[int, int]  # width, height
    thumb: np.ndarray | None = None  # JPEG bytes (uint8) of a 320 px thumbnail, for render-and-compare


class MapBundle:
    """A loaded bundle, read-only after loading (shared by all request threads)."""

    def __init__(self, path: Path) -> None:
        # A map directory with versions serves the one its pointer names (versions.py).
        resolved = versions.resolve(Path(path))
        path = resolved.path
        self.root = resolved.root
        meta_path = path / "metadata.json"
        if not meta_path.is_file():
            raise FileNotFoundError(f"{path} is not a map bundle (no metadata.json)")
        self.path = path
        self.meta = MapMetadata.model_validate_json(meta_path.read_text(encoding="utf-8"))
        if self.meta.format != FORMAT:
            raise ValueError(f"{path}: bundle format {self.meta.format!r}, this node reads {FORMAT!r}")
        self.version = resolved.version
        self.rec = pycolmap.Reconstruction(str(path / "reconstruction"))
        ids = sorted(self.rec.points3D)
        self.point_ids = np.array(ids, np.int64)
        self.xyz = np.array([self.rec.points3D[i].xyz for i in ids], np.float64).reshape(-1, 3)
        self._row = {pid: r for r, pid in enumerate(ids)}
        self.images: list[MapImage] = []
        globals_ = []
        for image_id in sorted(self.rec.reg_image_ids()):
            img = self.rec.image(image_id)
            f = load_features(path / "features", img.name)
            p3d = np.array([p.point3D_id if p.has_point3D() else -1 for p in img.points2D], np.int64)
            if len(p3d) != len(f["keypoints"]):
                raise ValueError(f"{path}: {img.name} has {len(p3d)} 2D points but {len(f['keypoints'])} keypoints")
            keep = p3d >= 0
            w, h = (int(v) for v in f["image_size"])
            self.images.append(
                MapImage(
                    img.name,
                    image_id,
                    f["descriptors"][keep].astype(np.float32),
                    p3d[keep],
                    f["keypoints"][keep].astype(np.float32),
                    (w, h),
                    f.get("thumb_jpeg"),
                )
            )
            if "global" in f:
                globals_.append(f["global"].astype(np.float32))
        self.globals = np.stack(globals_) if globals_ and len(globals_) == len(self.images) else None

    def rows(self, point3D_ids: np.ndarray) -> np.ndarray:
        return np.array([self._row[int(i)] for i in point3D_ids], np.int64)

    def camera_spacing(self) -> float:
        """Median distance from each map camera to its nearest neighbour (map units)."""
        c = np.array([self.rec.image(m.image_id).projection_center() for m in self.images])
        d = np.linalg.norm(c[:, None] - c[None], axis=2)
        np.fill_diagonal(d, np.inf)
        return float(np.median(d.min(axis=1)))

    def summary(self) -> dict[str, Any]:
        return json.loads(self.meta.model_dump_json()) | {"path": str(self.path)}
