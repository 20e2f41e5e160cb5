"""Pose conventions, conversions and OGC GeoPose 1.0 Basic-Quaternion.

Conventions (normative, see docs/protocol.md "Poses"):

- A pose is **camera-to-map**: ``p_map = R @ p_cam + t``; ``t`` is the camera centre in map
  coordinates. (COLMAP's ``cam_from_world`` is the inverse: use :func:`from_cam_from_world`.)
- Camera axes are named: ``opencv`` (x right, y down, z forward; COLMAP, OpenCV) or
  ``opengl`` (x right, y up, z backward; WebXR, ARKit, ARCore). The two differ by a
  rotation of 180 degrees about x: ``R_opengl = R_opencv @ diag(1, -1, -1)``.
- Quaternions are Hamilton, unit, written as objects ``{"x", "y", "z", "w"}`` so that no
  order is implied; arrays, where code needs them, are ``[x, y, z, w]``. The sign is
  normalised to ``w >= 0`` on output.
- A GeoPose (OGC 1.0 Basic-Quaternion) has ``position`` {lat, lon (degrees, WGS 84), h
  (metres above the WGS 84 ellipsoid)} and a ``quaternion`` that rotates vectors of the
  object's frame into the local East-North-Up frame at that position.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .geodesy import ecef_from_enu_rotation, ecef_to_geodetic, geodetic_to_ecef

CameraAxes = Literal["opencv", "opengl"]
_FLIP_YZ = np.diag([1.0, -1.0, -1.0])

# ---------------------------------------------------------------- wire models


class _Wire(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class QuaternionXYZW(_Wire):
    x: float
    y: float
    z: float
    w: float


class Vector3(_Wire):
    x: float
    y: float
    z: float


class GeoPosition(_Wire):
    lat: float = Field(ge=-90, le=90)
    lon: float = Field(ge=-180, le=180)
    h: float


#: How far a GeoPose quaternion may be from unit length (OGC GeoPose requires a unit quaternion).
QUATERNION_NORM_TOLERANCE = 1e-3


class GeoPose(_Wire):
    """OGC GeoPose 1.0 Basic-Quaternion."""

    position: GeoPosition
    quaternion: QuaternionXYZW

    @model_validator(mode="after")
    def _unit_quaternion(self) -> GeoPose:
        q = self.quaternion
        n = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
        if not math.isfinite(n) or abs(n - 1.0) > QUATERNION_NORM_TOLERANCE:
            raise ValueError(f"GeoPose quaternion must be a unit quaternion, its length is {n:.6g}")
        return self


class MapPose(_Wire):
    """A camera pose in a map frame, with its conventions stated."""

    frame_id: str
    convention: Literal["camera_to_map"] = "camera_to_map"
    camera_axes: CameraAxes = "opencv"
    position: Vector3
    orientation: QuaternionXYZW


# ---------------------------------------------------------------- rotations


def quat_to_matrix(q: np.ndarray | list[float]) -> np.ndarray:
    """Rotation matrix of a quaternion given as [x, y, z, w] (normalised first)."""
    x, y, z, w = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """[x, y, z, w] of a rotation matrix, with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


@dataclass(frozen=True)
class RigidPose:
    """Camera-to-map rigid transform: ``p_map = R @ p_cam + t``."""

    R: np.ndarray
    t: np.ndarray
    camera_axes: CameraAxes = "opencv"

    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T

    def with_camera_axes(self, axes: CameraAxes) -> RigidPose:
        if axes == self.camera_axes:
            return self
        # diag(1,-1,-1) is its own inverse, so one formula converts both ways.
        return RigidPose(self.R @ _FLIP_YZ, self.t.copy(), axes)

    def to_wire(self, frame_id: str) -> MapPose:
        x, y, z, w = matrix_to_quat(self.R)
        return MapPose(
            frame_id=frame_id,
            camera_axes=self.camera_axes,
            position=Vector3(x=float(self.t[0]), y=float(self.t[1]), z=float(self.t[2])),
            orientation=QuaternionXYZW(x=float(x), y=float(y), z=float(z), w=float(w)),
        )

    @classmethod
    def from_wire(cls, p: MapPose) -> RigidPose:
        q = p.orientation
        return cls(
            quat_to_matrix([q.x, q.y, q.z, q.w]), np.array([p.position.x, p.position.y, p.position.z]), p.camera_axes
        )


def from_cam_from_world(R_cw: np.ndarray, t_cw: np.ndarray) -> RigidPose:
    """Camera-to-map pose from COLMAP's world-to-camera (``cam_from_world``) transform."""
    R_cw = np.asarray(R_cw, dtype=float)
    return RigidPose(R_cw.T, -R_cw.T @ np.asarray(t_cw, dtype=float), "opencv")


def map_pose_to_geopose(pose: RigidPose, anchor: GeoPose, scale: float = 1.0) -> GeoPose:
    """The GeoPose of a camera given its map pose and the map's geo-anchor.

    ``anchor`` places the map origin and rotates map vectors into ENU at the origin;
    ``scale`` converts map units to metres (1 for metric maps). The orientation is of the
    camera frame in ``pose.camera_axes``, into ENU at the camera's own position.
    """
    a = anchor.position
    qa = anchor.quaternion
    R_enu0_map = quat_to_matrix([qa.x, qa.y, qa.z, qa.w])
    R_ecef_enu0 = ecef_from_enu_rotation(a.lat, a.lon)
    p_ecef = geodetic_to_ecef(a.lat, a.lon, a.h) + R_ecef_enu0 @ (R_enu0_map @ (scale * pose.t))
    lat, lon, h = ecef_to_geodetic(p_ecef)
    R_enu_cam = ecef_from_enu_rotation(lat, lon).T @ R_ecef_enu0 @ R_enu0_map @ pose.R
    x, y, z, w = matrix_to_quat(R_enu_cam)
    return GeoPose(
        position=GeoPosition(lat=lat, lon=lon, h=h),
        quaternion=QuaternionXYZW(x=float(x), y=float(y), z=float(z), w=float(w)),
    )
