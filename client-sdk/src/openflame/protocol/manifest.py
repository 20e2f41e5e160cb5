"""The service manifest: what a registry vouches for about one VPS service.

The pydantic models here are the single source of the manifest's shape;
``schemas/manifest.schema.json`` is generated from them (``openflame manifest schema``) and a
test keeps the committed file current, so other implementations can validate against it.
"""

from __future__ import annotations

import itertools
import math
from typing import Annotated, Any, Literal
from urllib.parse import urlsplit

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from . import coverage as _coverage
from .dnssd import SERVICE_ID_RE
from .pose import GeoPose, Vector3, quat_to_matrix
from .text import check_display_text
from .timefmt import TIME_RE, parse_time

MANIFEST_TYPE = "openflame/service-manifest"
SPEC_VERSION = "1.0"
#: Largest manifest envelope a client accepts, in bytes (checked before parsing).
MAX_MANIFEST_BYTES = 64 * 1024
MAX_SAFE_INTEGER = 2**53 - 1

Timestamp = Annotated[str, Field(pattern=TIME_RE.pattern, description="RFC 3339 UTC, whole seconds")]
DomainName = Annotated[
    str,
    Field(
        max_length=253,
        pattern=r"^([a-z0-9]([a-z0-9-]{0,61}[a-z0-9])?\.)+[a-z]([a-z0-9-]{0,61}[a-z0-9])?$",
        description="lower-case DNS name without trailing dot",
    ),
]


#: Free text a person reads (organization and service names, labels): no control characters.
#: PostgreSQL cannot store NUL at all, and control characters in a name only serve to spoof
#: what logs and user interfaces show.
PLAIN_TEXT_PATTERN = r"^[^\x00-\x1f\x7f]*$"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Organization(_Strict):
    domain: DomainName = Field(description="the domain the organization proved it controls")
    name: str = Field(min_length=1, max_length=200, pattern=PLAIN_TEXT_PATTERN)


class Endpoint(_Strict):
    url: str = Field(max_length=2000, description="base URL of the localization API")

    @field_validator("url")
    @classmethod
    def _url(cls, v: str) -> str:
        p = urlsplit(v)
        if p.scheme not in ("https", "http") or not p.hostname:
            raise ValueError("endpoint url must be an absolute http(s) URL")
        return v

    @property
    def host(self) -> str:
        return (urlsplit(self.url).hostname or "").lower()


class KeyVal(_Strict):
    public: str = Field(pattern=r"^[0-9a-f]{64}$")


class NodeKey(_Strict):
    keytype: Literal["ed25519"] = "ed25519"
    scheme: Literal["ed25519"] = "ed25519"
    keyval: KeyVal


class AltitudeRange(_Strict):
    min_m: float
    max_m: float
    datum: Literal["wgs84-ellipsoid", "egm96-geoid", "local-floor"] = "wgs84-ellipsoid"

    @model_validator(mode="after")
    def _order(self) -> AltitudeRange:
        if self.min_m > self.max_m:
            raise ValueError("altitude min_m is above max_m")
        return self


#: A building id: chosen by the organization, stable across its services and map versions.
BUILDING_ID_PATTERN = r"^[A-Za-z0-9._:-]{1,64}$"
#: An OpenStreetMap element (https://wiki.openstreetmap.org/wiki/Elements): ``way/123``.
OSM_REF_PATTERN = r"^(node|way|relation)/[1-9][0-9]{0,15}$"
#: At most this many levels per service; ordinals within +-ORDINAL_LIMIT, altitudes within
#: +-ALTITUDE_LIMIT_M (the Dead Sea shore to well above any building).
MAX_LEVELS = 64
ORDINAL_LIMIT = 1000
ALTITUDE_LIMIT_M = 100_000.0


class Building(_Strict):
    """The building a service's coverage lies in (protocol 1.3, docs/protocol.md section 8.1)."""

    id: str = Field(pattern=BUILDING_ID_PATTERN, description="stable id the organization chooses")
    name: str | None = Field(default=None, min_length=1, max_length=200)
    osm: str | None = Field(default=None, pattern=OSM_REF_PATTERN, description="OpenStreetMap element, e.g. way/123")

    @field_validator("name")
    @classmethod
    def _name(cls, v: str | None) -> str | None:
        return v if v is None else check_display_text(v, "building name")


class Level(_Strict):
    """One storey of a building that a service covers: its name, ordinal and altitude range."""

    name: str = Field(min_length=1, max_length=32)
    ordinal: int = Field(ge=-ORDINAL_LIMIT, le=ORDINAL_LIMIT, description="0 = ground floor, negative below ground")
    altitude: AltitudeRange

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        return check_display_text(v, "level name")

    @model_validator(mode="after")
    def _range(self) -> Level:
        a = self.altitude
        for v in (a.min_m, a.max_m):
            if not math.isfinite(v) or abs(v) > ALTITUDE_LIMIT_M:
                raise ValueError(f"level {self.name!r}: altitude must be finite and within +-{ALTITUDE_LIMIT_M:g} m")
        if not a.min_m < a.max_m:
            raise ValueError(f"level {self.name!r}: altitude min_m must be below max_m")
        return self


def check_levels(levels: list[Level]) -> None:
    """The cross-level rules of one service's levels: one datum, ordinals unique and ascending,
    altitude ranges ascending with the ordinal and not overlapping (a shared boundary is allowed)."""
    for prev, cur in itertools.pairwise(levels):
        if cur.altitude.datum != prev.altitude.datum:
            raise ValueError(
                f"levels must share one altitude datum: level {cur.name!r} has {cur.altitude.datum!r}, "
                f"level {prev.name!r} {prev.altitude.datum!r}"
            )
        if cur.ordinal <= prev.ordinal:
            raise ValueError(
                f"level ordinals must be unique and ascending: level {cur.name!r} (ordinal {cur.ordinal}) "
                f"follows level {prev.name!r} (ordinal {prev.ordinal})"
            )
        if cur.altitude.min_m < prev.altitude.max_m:
            raise ValueError(
                f"level altitude ranges must ascend without overlapping: level {cur.name!r} starts at "
                f"{cur.altitude.min_m:g} m, below the top of level {prev.name!r} ({prev.altitude.max_m:g} m)"
            )


class Coverage(_Strict):
    geometry: dict[str, Any] = Field(description="GeoJSON Polygon or MultiPolygon (RFC 7946)")
    altitude: AltitudeRange | None = Field(default=None, description="deprecated since 1.3: use levels")
    floors: list[Annotated[str, Field(min_length=1, max_length=32)]] | None = Field(
        default=None, max_length=200, description="deprecated since 1.3: use levels"
    )
    building: Building | None = None
    levels: list[Level] | None = Field(default=None, min_length=1, max_length=MAX_LEVELS)

    @model_validator(mode="after")
    def _levels(self) -> Coverage:
        if self.levels is not None:
            if self.building is None:
                raise ValueError("coverage levels need a building")
            check_levels(self.levels)
        return self

    @field_validator("geometry")
    @classmethod
    def _geometry(cls, v: dict[str, Any]) -> dict[str, Any]:
        if v.get("type") not in ("Polygon", "MultiPolygon"):
            raise ValueError("coverage geometry must be a GeoJSON Polygon or MultiPolygon")
        try:
            _coverage.parse_coverage(v)
        except _coverage.CoverageError as e:
            raise ValueError(str(e)) from e
        return v

    def shape(self):
        return _coverage.parse_coverage(self.geometry)


#: How far a declared ``up`` may be from unit length, and from the up axis a geo anchor implies.
UP_NORM_TOLERANCE = 1e-3
UP_AGREEMENT_DEG = 1.0


class MapFrame(_Strict):
    frame_id: str = Field(min_length=1, max_length=128, description="identifier of the map's coordinate frame")
    metric_scale: bool = Field(description="true when one map unit is one metre")
    geo_anchor: GeoPose | None = Field(
        default=None,
        description="GeoPose of the map frame's origin: position of the origin, quaternion "
        "rotating map-frame vectors into the local East-North-Up frame there",
    )
    up: Vector3 | None = Field(
        default=None,
        description="unit vector, in map coordinates, pointing up (against gravity), for a "
        "gravity-aligned map; a map with a geo_anchor is gravity-aligned and may omit it",
    )

    @model_validator(mode="after")
    def _check_up(self) -> MapFrame:
        if self.up is None:
            return self
        u = [self.up.x, self.up.y, self.up.z]
        if not all(math.isfinite(c) for c in u):
            raise ValueError("map.up must be finite")
        n = math.sqrt(sum(c * c for c in u))
        if abs(n - 1.0) > UP_NORM_TOLERANCE:
            raise ValueError(f"map.up must be a unit vector, its length is {n:.6g}")
        implied = _anchor_up(self.geo_anchor)
        if implied is not None:
            cos = sum(a * b for a, b in zip(u, implied, strict=True)) / n
            angle = math.degrees(math.acos(max(-1.0, min(1.0, cos))))
            if angle > UP_AGREEMENT_DEG:
                raise ValueError(
                    f"map.up is {angle:.2f} degrees from the up axis the geo_anchor implies "
                    f"(at most {UP_AGREEMENT_DEG} allowed)"
                )
        return self

    def up_axis(self) -> tuple[float, float, float] | None:
        """The map's up axis in map coordinates: ``up``, else the one its geo anchor implies,
        else None (the map's orientation to gravity is unknown)."""
        if self.up is not None:
            n = math.sqrt(self.up.x**2 + self.up.y**2 + self.up.z**2)
            return (self.up.x / n, self.up.y / n, self.up.z / n)
        return _anchor_up(self.geo_anchor)


def _anchor_up(anchor: GeoPose | None) -> tuple[float, float, float] | None:
    """ENU up (0, 0, 1) in map coordinates: the third row of the anchor's map-to-ENU rotation."""
    if anchor is None:
        return None
    q = anchor.quaternion
    R = quat_to_matrix([q.x, q.y, q.z, q.w])
    return (float(R[2, 0]), float(R[2, 1]), float(R[2, 2]))


#: The upload limits a service has unless its manifest says otherwise; the reference node's defaults
#: too, so an unconfigured node accepts what its manifest promises and no more. ``max_pixels``
#: counts 8-bit RGB pixels: deeper or wider pixels count for more (docs/protocol.md section 11).
DEFAULT_MAX_IMAGE_BYTES = 8 * 1024 * 1024
DEFAULT_MAX_PIXELS = 12_000_000


class Capabilities(_Strict):
    apis: list[Literal["openflame-localize/1", "oscp-geopose/2", "openflame-legacy/1"]] = Field(min_length=1)
    image_formats: list[Literal["image/jpeg", "image/png"]] = ["image/jpeg"]
    max_image_bytes: int = Field(default=DEFAULT_MAX_IMAGE_BYTES, ge=1, le=MAX_SAFE_INTEGER)
    max_pixels: int = Field(default=DEFAULT_MAX_PIXELS, ge=1, le=MAX_SAFE_INTEGER)
    confidence_methods: list[str] = []


class AccessPolicy(_Strict):
    mode: Literal["public", "token"]
    token_issuer: str | None = Field(default=None, description="where clients obtain bearer tokens")

    @model_validator(mode="after")
    def _issuer(self) -> AccessPolicy:
        if self.mode == "token" and not self.token_issuer:
            raise ValueError("access mode 'token' needs a token_issuer")
        return self


class PrivacyPolicy(_Strict):
    stores_images: bool = False
    retention_days: int = Field(default=0, ge=0, le=3650)

    @model_validator(mode="after")
    def _consistent(self) -> PrivacyPolicy:
        if self.stores_images != (self.retention_days > 0):
            raise ValueError("stores_images must be true exactly when retention_days > 0")
        return self


class ServiceManifest(_Strict):
    """The ``signed`` body of a manifest envelope."""

    type: Literal["openflame/service-manifest"] = Field(MANIFEST_TYPE, alias="_type")
    spec_version: Literal["1.0"] = SPEC_VERSION
    service_id: str = Field(pattern=SERVICE_ID_RE.pattern)
    version: int = Field(ge=1, le=MAX_SAFE_INTEGER, description="increases with every change")
    issued: Timestamp
    expires: Timestamp
    registry: DomainName = Field(description="apex of the registry that signed this")
    organization: Organization
    endpoint: Endpoint
    node_key: NodeKey
    coverage: Coverage
    map: MapFrame
    capabilities: Capabilities
    access: AccessPolicy
    privacy: PrivacyPolicy = PrivacyPolicy()
    extensions: dict[str, Any] = Field(default_factory=dict, description="vendor fields, namespaced by domain")

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    @model_validator(mode="after")
    def _checks(self) -> ServiceManifest:
        if parse_time(self.expires) <= parse_time(self.issued):
            raise ValueError("expires must be after issued")
        host, dom = self.endpoint.host, self.organization.domain
        if host != dom and not host.endswith("." + dom):
            raise ValueError(f"endpoint host {host!r} is not under the organization's domain {dom!r}")
        return self

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="json", by_alias=True, exclude_none=True)

    @classmethod
    def from_dict(cls, d: Any) -> ServiceManifest:
        return cls.model_validate(d)


class Signature(_Strict):
    keyid: str = Field(pattern=r"^[0-9a-f]{64}$")
    sig: str = Field(pattern=r"^[0-9a-f]{128}$", description="hex Ed25519 signature over JCS(signed)")


class ManifestEnvelope(_Strict):
    signed: ServiceManifest
    signatures: list[Signature] = Field(min_length=1, max_length=16)


def manifest_json_schema() -> dict[str, Any]:
    schema = ManifestEnvelope.model_json_schema(by_alias=True)
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["$id"] = "urn:openflame:schema:manifest-envelope:1"
    schema["title"] = "OpenFLAME signed service manifest envelope, spec 1.0"
    return schema
