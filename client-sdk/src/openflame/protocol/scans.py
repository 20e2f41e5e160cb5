"""The node's scan API (docs/protocol.md §20, docs/node-guide.md "The Scan page"): what the Scan
page sends (a frame's pose and intrinsics in the ``X-OpenFLAME-Frame`` header, the GPS fixes) and
what the node answers (``POST /v1/scans``, ``GET /v1/scans/{id}``, a stored frame, the fixes
kept, a build started). The node builds and reads them (``openflame.node.scan``); the page and
any other reader check them with the TypeScript twin, scans.ts. tests/vectors/scan_bodies.json
holds both languages to the same bodies.

The request bodies take JSON numbers as JSON gives them (an integer where a float is asked); the
answers are strict and refuse unknown fields. A job's keys are those its state has: ``recording``
has only ``state``; ``building`` adds ``stage``, ``frames`` and ``started``; ``done`` adds ``map``,
``images``, ``points3D`` and ``finished``; ``failed`` adds ``error`` and ``finished``. The node
writes only the keys a job has (the route's ``response_model_exclude_unset``).
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

#: A scan's id: 16 lowercase hex digits.
SCAN_ID_PATTERN = r"^[0-9a-f]{16}$"
#: The longest ``stage`` the node reports (its build's last log line, cut).
MAX_STAGE = 200
#: The longest ``error`` of a failed build (the exception's name and its first 500 characters).
MAX_ERROR = 1000


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


def _is_rotation(m: list[list[float]]) -> bool:
    """Rows orthonormal within 1e-3 and a determinant > 0 (no mirror)."""
    R = [row[:3] for row in m[:3]]
    for i in range(3):
        for j in range(3):
            dot = sum(R[i][k] * R[j][k] for k in range(3))
            if abs(dot - (1.0 if i == j else 0.0)) > 1e-3:
                return False
    det = (R[0][0] * (R[1][1] * R[2][2] - R[1][2] * R[2][1]) - R[0][1] * (R[1][0] * R[2][2] - R[1][2] * R[2][0])
           + R[0][2] * (R[1][0] * R[2][1] - R[1][1] * R[2][0]))  # fmt: skip
    return det > 0


class ScanFrame(BaseModel):
    """One frame's pose and intrinsics (pixels of the uploaded JPEG), the ``X-OpenFLAME-Frame``
    header of ``PUT /v1/scans/{id}/frames/{index}``: nerfstudio's frame entry."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    transform_matrix: list[list[float]] = Field(description="4x4 camera-to-world, row-major, OpenGL camera axes")
    fl_x: float = Field(gt=0, lt=1e6)
    fl_y: float = Field(gt=0, lt=1e6)
    cx: float = Field(gt=-1e6, lt=1e6)
    cy: float = Field(gt=-1e6, lt=1e6)
    w: int = Field(ge=16, le=8192)
    h: int = Field(ge=16, le=8192)
    t: float | None = Field(default=None, allow_inf_nan=False, description="the frame's time, seconds")

    @field_validator("transform_matrix")
    @classmethod
    def _four_by_four(cls, m: list[list[float]]) -> list[list[float]]:
        if len(m) != 4 or any(len(r) != 4 for r in m) or not all(math.isfinite(x) for r in m for x in r):
            raise ValueError("a 4x4 rigid transform (last row 0 0 0 1) is needed")
        if any(abs(a - b) > 1e-6 for a, b in zip(m[3], (0.0, 0.0, 0.0, 1.0), strict=True)):
            raise ValueError("a 4x4 rigid transform (last row 0 0 0 1) is needed")
        if not _is_rotation(m):
            raise ValueError("the rotation part is not a rotation")
        return m


class GpsFix(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    t: float = Field(allow_inf_nan=False, description="the fix's time, Unix seconds")
    lat: float = Field(ge=-90, le=90)
    lon: float = Field(ge=-180, le=180)
    accuracy_m: float = Field(ge=0, le=1e5)
    alt: float | None = Field(default=None, allow_inf_nan=False)


class ScanGps(BaseModel):
    """``PUT /v1/scans/{id}/gps``: the scan's GPS fixes (replacing those sent before)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    fixes: list[GpsFix] = Field(max_length=10_000)


class ScanLimits(_Body):
    max_frames: int = Field(ge=0)
    max_frame_bytes: int = Field(ge=0)
    max_scan_bytes: int = Field(ge=0)


class ScanJob(_Body):
    """A scan's build job; the keys present are those of its state (the module's docstring)."""

    state: Literal["recording", "building", "done", "failed"]
    stage: str | None = Field(default=None, max_length=MAX_STAGE, description="what the build is doing")
    frames: int | None = Field(default=None, ge=0, description="frames the build takes")
    started: float | None = Field(default=None, description="Unix seconds")
    map: str | None = Field(default=None, description="the built map's folder on the node")
    images: int | None = Field(default=None, ge=0)
    points3D: int | None = Field(default=None, ge=0)  # noqa: N815 (COLMAP's name)
    error: str | None = Field(default=None, max_length=MAX_ERROR)
    finished: float | None = Field(default=None, description="Unix seconds")


class ScanStatus(_Body):
    """``POST /v1/scans`` (201) and ``GET /v1/scans/{id}``: the frames held, the caps, the job."""

    id: str = Field(pattern=SCAN_ID_PATTERN)
    frames: list[int] = Field(description="the indices of the frames held, ascending")
    bytes: int = Field(ge=0)
    gps_fixes: int = Field(ge=0)
    limits: ScanLimits
    job: ScanJob


class FrameStored(_Body):
    """``PUT /v1/scans/{id}/frames/{index}``: the frame stored, and the scan's frames and bytes now."""

    index: int = Field(ge=0)
    frames: int = Field(ge=0)
    bytes: int = Field(ge=0)


class GpsStored(_Body):
    """``PUT /v1/scans/{id}/gps``: the fixes kept."""

    gps_fixes: int = Field(ge=0)
