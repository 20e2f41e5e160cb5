"""What a node's page reads of its node (docs/protocol.md §19): ``GET /v1/node`` (the service as
the page shows it) and ``GET /v1/map`` (the map's statistics, bounds and cameras). The node builds
them (``openflame.node.web``); the page (vps-node's page.ts) and any other reader check them with
the TypeScript twin, nodeinfo.ts. Unknown fields are refused, so a field added on one side only
fails the shared vectors (tests/vectors/node_page.json).

Parts that are other documents' are carried as those documents state them: ``coverage`` is the
configured coverage as the service spec writes it (protocol/registration.py), ``registration`` the
node's registrar status, ``organization`` the signed manifest's organization object.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from .manifest import PrivacyPolicy
from .pose import GeoPose, Vector3

#: How ``GET /v1/map/points`` lays out its bytes (``MapPoints.layout``).
POINTS_LAYOUT = "float32 xyz[count][3] little-endian, then uint8 rgb[count][3]"


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class TileSource(_Body):
    """A map tile source for the page's 2D map: a ``{z}/{x}/{y}`` URL template (none: no tiles)."""

    url: str | None
    attribution: str


class MapSummary(_Body):
    """The map in service: its frame, how it was built, where it is on the Earth, its size."""

    frame_id: str
    conf: str = Field(description="the feature configuration the map was built with")
    features: str | None
    retrieval: str | None
    masking: str | None
    metric_scale: bool = Field(description="one map unit is one metre")
    geo_anchor: GeoPose | None = Field(description="GeoPose of the map origin (§10)")
    geo_accuracy_m: float | None
    version: int | None = Field(description="the map version (1 as built, +1 with each update)")
    up: Vector3 | None = Field(description="the map's up axis on a gravity-aligned map")
    source: str = Field(description="sfm | posed | colmap")
    created: float = Field(description="when the map was built (Unix seconds)")
    created_utc: str
    images: int = Field(ge=0)
    points3D: int = Field(ge=0)  # noqa: N815 (COLMAP's name)


class NodeAccess(_Body):
    mode: str = Field(description="public | token (docs/access.md)")
    issuer: str | None
    write_scope: str
    waypoint_writes: bool = Field(description="whether this node takes waypoint writes at all")


class NodeLimits(_Body):
    max_image_bytes: int = Field(ge=0)
    max_pixels: int = Field(ge=0)


class ManifestRef(_Body):
    """The service's signed manifest as the registry serves it, as far as the page shows it."""

    url: str
    version: int | None
    organization: dict[str, Any] | None
    expires: str | None
    registry: str | None


class WaypointSummary(_Body):
    count: int = Field(ge=0)
    revision: int = Field(ge=0)
    max: int = Field(ge=0)
    geojson: bool = Field(description="whether GET /v1/waypoints.geojson answers (a metric, geo-anchored map)")


class NodeInfo(_Body):
    """``GET /v1/node``: public, what the manifest and DNS already say plus the map's statistics."""

    service_id: str | None
    name: str | None
    organization: dict[str, Any] | None
    endpoint_url: str | None
    coverage: dict[str, Any] | None
    map: MapSummary
    access: NodeAccess
    privacy: PrivacyPolicy
    limits: NodeLimits
    registration: dict[str, Any] | None
    manifest: ManifestRef | None
    manifest_error: str | None
    tiles: TileSource
    waypoints: WaypointSummary


class MapBounds(_Body):
    min: list[float] = Field(min_length=3, max_length=3)
    max: list[float] = Field(min_length=3, max_length=3)


class MapPoints(_Body):
    url: str
    count: int = Field(ge=0, description="points served (evenly thinned to the node's web.max_points)")
    total: int = Field(ge=0, description="points in the map")
    layout: str


class MapCamera(_Body):
    """A map image's camera: pinhole intrinsics and its pose camera-to-map (OpenCV axes)."""

    name: str
    width: int = Field(ge=0)
    height: int = Field(ge=0)
    fx: float
    fy: float
    cx: float
    cy: float
    R: list[float] = Field(min_length=9, max_length=9, description="camera-to-map rotation, row-major 3x3")
    t: list[float] = Field(min_length=3, max_length=3, description="the camera centre in the map")


class MapInfo(MapSummary):
    """``GET /v1/map``: the summary with the map's bounds, its points' URL and its cameras."""

    bounds: MapBounds
    points: MapPoints
    cameras: list[MapCamera]
