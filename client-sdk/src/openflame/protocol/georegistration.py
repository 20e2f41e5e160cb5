"""``POST /v1/map/georegistration`` (docs/protocol.md §21): place a node's map on the Earth from
control points or a placed anchor, and the node's answer (the anchor, the fit's residuals, the
scale). The node reads and answers them (``openflame.node.georoutes``); the node page and any
other client check them with the TypeScript twin, georegistration.ts. tests/vectors/
georegistration_bodies.json holds both languages to the same bodies.

The request takes JSON numbers as JSON gives them and refuses unknown fields; the answer is strict.
"""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field, model_validator

from .pose import GeoPose

#: The most control points one request may give.
MAX_CONTROL_POINTS = 1000


class ControlPoint(BaseModel):
    """A spot of the map (map coordinates) and where it is on the Earth (WGS 84, ellipsoidal height)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    map: list[float] = Field(min_length=3, max_length=3)
    lat: float = Field(ge=-90, le=90)
    lon: float = Field(ge=-180, le=180)
    h: float = Field(default=0.0, allow_inf_nan=False)


class GeoRegistrationIn(BaseModel):
    """Control points (fitted; ``dry_run``: the fit only, nothing saved) or a placed anchor with its
    stated accuracy (``scale``: map units to metres, for a map without metric scale)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    control_points: list[ControlPoint] | None = Field(default=None, max_length=MAX_CONTROL_POINTS)
    max_rms_m: float = Field(default=1.0, gt=0, le=1000)
    anchor: GeoPose | None = None
    accuracy_m: float | None = Field(default=None, ge=0, le=10000)
    scale: float | None = Field(default=None, gt=0, le=1e6)
    dry_run: bool = False

    @model_validator(mode="after")
    def _finite_anchor(self) -> GeoRegistrationIn:
        if self.anchor is not None and not _finite(self.anchor):
            raise ValueError("anchor: not finite")
        return self


def _finite(g: GeoPose) -> bool:
    p, q = g.position, g.quaternion
    return all(math.isfinite(x) for x in (p.lat, p.lon, p.h, q.x, q.y, q.z, q.w))


class GeoRegistration(BaseModel):
    """The answer: the map's new version (null for a dry run), the anchor of the map origin, the
    fit's RMS and per-point residuals (metres; none for a placed anchor, whose RMS is its stated
    accuracy), the scale applied (1 for a metric map) and the waypoints moved with it."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

    version: int | None = Field(ge=1)
    anchor: GeoPose
    rms_residual_m: float = Field(ge=0)
    residuals_m: list[float] = Field(max_length=MAX_CONTROL_POINTS)
    scale: float = Field(gt=0)
    waypoints_scaled: int = Field(ge=0)

    @model_validator(mode="after")
    def _finite_anchor(self) -> GeoRegistration:
        if not _finite(self.anchor):
            raise ValueError("anchor: not finite")
        return self
