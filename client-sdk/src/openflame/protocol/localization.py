"""The localization API's request and response (``POST /v1/localize``).

The request is ``multipart/form-data`` with two parts: ``image`` (JPEG or PNG bytes) and
``request`` (a JSON :class:`LocalizationRequest`). The answer is a JSON
:class:`LocalizationResponse`. Camera intrinsics use COLMAP's camera model names and
parameter orders, in pixels of the uploaded image.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from .pose import CameraAxes, GeoPose, MapPose

#: Parameters of each supported camera model, in order (as COLMAP defines them).
CAMERA_MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
}

Status = Literal["ok", "uncertain", "out_of_coverage", "failed", "unauthorized"]
#: The statuses that carry a pose: ``ok`` (the node stands behind it) and ``uncertain`` (a pose
#: whose confidence is below the node's calibrated floor: shown for what it is, never used as ok).
POSED: frozenset[str] = frozenset({"ok", "uncertain"})


class _Wire(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Intrinsics(_Wire):
    model: Literal["SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"]
    width: int = Field(ge=1, le=20000)
    height: int = Field(ge=1, le=20000)
    params: list[float]

    @model_validator(mode="after")
    def _params(self) -> Intrinsics:
        names = CAMERA_MODELS[self.model]
        if len(self.params) != len(names):
            raise ValueError(f"{self.model} takes {len(names)} params ({', '.join(names)}), got {len(self.params)}")
        if not all(math.isfinite(p) for p in self.params):
            raise ValueError("intrinsics params must be finite")
        if self.params[0] <= 0 or (self.model in ("PINHOLE", "OPENCV") and self.params[1] <= 0):
            raise ValueError("focal lengths must be positive")
        return self


class GpsFix(_Wire):
    lat: float = Field(ge=-90, le=90)
    lon: float = Field(ge=-180, le=180)
    accuracy_m: float = Field(ge=0, le=100_000)
    h: float | None = None
    altitude_m: float | None = Field(
        default=None, ge=-100_000, le=100_000, description="the device's altitude (protocol 1.3), in altitude_datum"
    )
    vertical_accuracy_m: float | None = Field(
        default=None, ge=0, le=100_000, description="its vertical accuracy (68 %), as the platform reports it"
    )
    altitude_datum: Literal["wgs84-ellipsoid", "egm96-geoid", "local-floor"] | None = Field(
        default=None, description="absent: wgs84-ellipsoid (W3C Geolocation and Android give ellipsoidal heights)"
    )

    def horizontal(self) -> GpsFix:
        """The fix without its vertical part: what a node is sent (``share_gps``); it needs no more."""
        return GpsFix(lat=self.lat, lon=self.lon, accuracy_m=self.accuracy_m, h=self.h)


class LocalizationRequest(_Wire):
    intrinsics: Intrinsics | None = Field(
        default=None,
        description="the camera, in pixels of the uploaded image; absent (a photo without EXIF or "
        "calibration): the node assumes a centred principal point and estimates the focal length",
    )
    gps: GpsFix | None = Field(
        default=None,
        description="optional fix; a node that knows its coverage answers out_of_coverage at once when the fix's "
        "error circle does not meet it (clients send it only when the app opts in)",
    )
    timestamp: float | None = Field(default=None, description="device time of the frame, echoed back")
    request_id: str | None = Field(default=None, max_length=128)
    camera_axes: CameraAxes = Field(default="opencv", description="axes of the camera frame in the answer")


class Confidence(_Wire):
    value: float = Field(ge=0.0, le=1.0)
    method: str = Field(min_length=1, max_length=64, description="e.g. 'inlier-calibrated', 'render-compare'")


class Inliers(_Wire):
    num_inliers: int = Field(ge=0)
    num_matches: int = Field(ge=0)


class LocalizationResponse(_Wire):
    status: Status
    service_id: str | None = None
    request_id: str | None = None
    timestamp: float | None = None
    pose: MapPose | None = None
    confidence: Confidence | None = None
    inliers: Inliers | None = None
    timings_ms: dict[str, float] = {}
    geopose: GeoPose | None = Field(default=None, description="present when the map is geo-registered")
    message: str | None = Field(default=None, description="why, when status is not ok")

    @model_validator(mode="after")
    def _ok_has_pose(self) -> LocalizationResponse:
        if self.status in POSED and (self.pose is None or self.confidence is None):
            raise ValueError(f"an {self.status!r} answer carries a pose and a confidence")
        if self.status not in POSED and self.pose is not None:
            raise ValueError(f"a {self.status!r} answer carries no pose")
        return self
