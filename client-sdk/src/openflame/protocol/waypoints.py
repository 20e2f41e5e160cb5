"""Waypoints on a map (docs/protocol.md §18): the ``openflame-waypoints/1`` document a node serves
at ``GET /v1/waypoints``, what a writer sends, their validation, and the GeoJSON view placed by
the map's geo anchor. The node keeps them (``openflame.node.waypoints``); the AR verifier and any
app read them.

A waypoint is a named point in the map's own coordinates (the frame the node's poses are in),
with tags and an optional description; the document carries a ``revision`` that every write
increments (the answer's ETag is ``"r<revision>"``).

A waypoint with a ``kind`` (door, elevator, stairs, exit, room, custom) is a *landmark*: its id is
stable across the map's versions (``openflame node update`` keeps the frame, ``align`` moves the
positions with the alignment and keeps the ids), so an app anchors content to the id and
:func:`landmark_position` places it in the app's frame through the service it uses (§18.4).
"""

from __future__ import annotations

import re
import time
from datetime import UTC, datetime
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_serializer

from .pose import GeoPose, RigidPose, map_pose_to_geopose
from .text import check_display_text

FORMAT = "openflame-waypoints/1"
ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
#: A tag: letters, digits and ``_ .:-``; no spaces at the ends.
TAG_RE = re.compile(r"^[\w.:-](?:[\w .:-]{0,30}[\w.:-])?$")
MAX_NAME = 80
MAX_TAGS = 16
MAX_DESCRIPTION = 500
#: What a landmark is (§18.4); a waypoint without a kind is a plain waypoint.
LANDMARK_KINDS = ("door", "elevator", "stairs", "exit", "room", "custom")
LandmarkKind = Literal["door", "elevator", "stairs", "exit", "room", "custom"]


def now_utc() -> str:
    """Now in UTC, RFC 3339 with microseconds (the documents' ``created`` / ``updated``)."""
    return datetime.fromtimestamp(time.time(), UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


class Position(BaseModel):
    """A point in the map frame (map units; metres on a metric map)."""

    model_config = ConfigDict(extra="forbid")

    x: float = Field(allow_inf_nan=False)
    y: float = Field(allow_inf_nan=False)
    z: float = Field(allow_inf_nan=False)

    def array(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z], float)


def _clean_text(v: str, what: str) -> str:
    """Stripped; no control, bidirectional or invisible characters (protocol/text.py)."""
    v = v.strip()
    if any(ord(c) < 32 or 0x7F <= ord(c) < 0xA0 for c in v):
        raise ValueError(f"{what} must not contain control characters")
    return check_display_text(v, what)


class _Fields(BaseModel):
    """What a writer sets; shared by :class:`WaypointIn` and :class:`Waypoint`."""

    model_config = ConfigDict(extra="forbid")

    @field_validator("name", check_fields=False)
    @classmethod
    def _name(cls, v: str) -> str:
        v = _clean_text(v, "name")
        if not v:
            raise ValueError("name must not be blank")
        return v

    @field_validator("description", check_fields=False)
    @classmethod
    def _description(cls, v: str) -> str:
        return _clean_text(v, "description")

    @field_validator("tags", check_fields=False)
    @classmethod
    def _tags(cls, v: list[str]) -> list[str]:
        out: list[str] = []
        for t in v:
            if not TAG_RE.fullmatch(t):
                raise ValueError(f"tag {t[:40]!r}: 1-32 letters, digits, spaces or _ . : - (no spaces at the ends)")
            if t not in out:
                out.append(t)
        return out


class WaypointIn(_Fields):
    """What a writer sends (``POST /v1/waypoints``, ``PUT /v1/waypoints/{id}``)."""

    name: str = Field(min_length=1, max_length=MAX_NAME)
    kind: LandmarkKind | None = Field(default=None, description="a landmark's kind (§18.4); none: a plain waypoint")
    tags: list[str] = Field(default_factory=list, max_length=MAX_TAGS)
    description: str = Field(default="", max_length=MAX_DESCRIPTION)
    position: Position


class Waypoint(_Fields):
    """A stored waypoint: what the writer set, its id and its times (UTC, RFC 3339)."""

    id: str = Field(pattern=ID_RE.pattern)
    name: str = Field(min_length=1, max_length=MAX_NAME)
    kind: LandmarkKind | None = None
    tags: list[str] = Field(default_factory=list, max_length=MAX_TAGS)
    description: str = Field(default="", max_length=MAX_DESCRIPTION)
    position: Position
    created: str
    updated: str

    @model_serializer(mode="wrap")
    def _without_null_kind(self, handler: Any) -> dict[str, Any]:
        # A plain waypoint is written without ``kind``: documents without landmarks stay exactly
        # what readers from before landmarks (protocol 1.1) accept.
        d = handler(self)
        if d.get("kind") is None:
            d.pop("kind", None)
        return d


class WaypointDocument(BaseModel):
    """The stored document and the answer of ``GET /v1/waypoints``."""

    model_config = ConfigDict(extra="forbid")

    format: str = FORMAT
    service_id: str | None = None
    frame_id: str
    revision: int = Field(default=0, ge=0)
    updated: str | None = None
    waypoints: list[Waypoint] = Field(default_factory=list)


class WaypointWritten(BaseModel):
    """The answer of ``POST /v1/waypoints`` (201) and ``PUT /v1/waypoints/{id}``: the waypoint as
    stored and the document's revision now (its ETag is ``"r<revision>"``)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    waypoint: Waypoint
    revision: int = Field(ge=1)


class WaypointDeleted(BaseModel):
    """The answer of ``DELETE /v1/waypoints/{id}``: the id deleted and the document's revision now."""

    model_config = ConfigDict(extra="forbid", strict=True)

    deleted: str = Field(pattern=ID_RE.pattern)
    revision: int = Field(ge=1)


def to_geojson(doc: WaypointDocument, anchor: GeoPose) -> dict[str, Any]:
    """The waypoints as a GeoJSON FeatureCollection (RFC 7946: [lon, lat, h], WGS 84), each point
    placed by the map's geo anchor exactly as a pose's GeoPose is (protocol §10)."""
    feats = []
    for w in doc.waypoints:
        g = map_pose_to_geopose(RigidPose(np.eye(3), w.position.array()), anchor).position
        feats.append(
            {
                "type": "Feature",
                "id": w.id,
                "geometry": {"type": "Point", "coordinates": [g.lon, g.lat, g.h]},
                "properties": {
                    "name": w.name, "kind": w.kind, "tags": w.tags, "description": w.description,
                    "map_position": w.position.model_dump(), "frame_id": doc.frame_id,
                    "created": w.created, "updated": w.updated,
                },
            }
        )  # fmt: skip
    return {
        "type": "FeatureCollection",
        "openflame": {"format": FORMAT, "service_id": doc.service_id, "frame_id": doc.frame_id,
                      "revision": doc.revision},
        "features": feats,
    }  # fmt: skip


def parse_document(data: bytes | str | dict[str, Any]) -> WaypointDocument:
    """A waypoint document as an app reads it (``GET /v1/waypoints``): its format must be
    ``openflame-waypoints/1``; ``ValueError`` (pydantic's ``ValidationError``) names what is wrong."""
    if isinstance(data, dict):
        doc = WaypointDocument.model_validate(data)
    else:
        doc = WaypointDocument.model_validate_json(data)
    if doc.format != FORMAT:
        raise ValueError(f"format: {doc.format!r} is not {FORMAT!r}")
    ids = [w.id for w in doc.waypoints]
    if len(set(ids)) != len(ids):
        raise ValueError("waypoints: an id appears twice")
    return doc


class LandmarkError(LookupError):
    """A landmark id the document does not hold, or a document of another frame or service."""


def find_landmark(doc: WaypointDocument, landmark_id: str) -> Waypoint:
    """The waypoint with this id (a landmark or a plain waypoint); :class:`LandmarkError` if none."""
    for w in doc.waypoints:
        if w.id == landmark_id:
            return w
    raise LandmarkError(f"no landmark {landmark_id[:64]!r} in the waypoints of frame {doc.frame_id!r}")


def landmark_position(
    doc: WaypointDocument,
    landmark_id: str,
    app_from_map: Any,
    *,
    frame_id: str | None = None,
    service_id: str | None = None,
) -> np.ndarray:
    """A landmark's position in the app's frame (§18.4): its map position moved by ``app_from_map``
    (a :class:`~openflame.protocol.geometry.Sim3` of the service the app uses, or a 4x4 matrix).

    ``frame_id`` / ``service_id``, when given, must be the document's (the manifest's
    ``map.frame_id`` and the service the transform belongs to): a landmark of one map is never
    placed with another map's transform.
    """
    if frame_id is not None and doc.frame_id != frame_id:
        raise LandmarkError(f"the waypoints are of frame {doc.frame_id!r}, the service's map is {frame_id!r}")
    if service_id is not None and doc.service_id is not None and doc.service_id != service_id:
        raise LandmarkError(f"the waypoints are of service {doc.service_id!r}, not {service_id!r}")
    p = find_landmark(doc, landmark_id).position.array()
    if hasattr(app_from_map, "apply"):
        return np.asarray(app_from_map.apply(p), float)
    T = np.asarray(app_from_map, float)
    if T.shape != (4, 4):
        raise ValueError("app_from_map: a Sim3 or a 4x4 matrix")
    return T[:3, :3] @ p + T[:3, 3]
