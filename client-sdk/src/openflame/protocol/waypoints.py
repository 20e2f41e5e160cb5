"""Waypoints on a map (docs/protocol.md §18): the ``openflame-waypoints/1`` document a node serves
at ``GET /v1/waypoints``, what a writer sends, their validation, and the GeoJSON view placed by
the map's geo anchor. The node keeps them (``openflame.node.waypoints``); the AR verifier and any
app read them.

A waypoint is a named point in the map's own coordinates (the frame the node's poses are in),
with tags and an optional description; the document carries a ``revision`` that every write
increments (the answer's ETag is ``"r<revision>"``).
"""

from __future__ import annotations

import re
import time
from datetime import UTC, datetime
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from .pose import GeoPose, RigidPose, map_pose_to_geopose
from .text import check_display_text

FORMAT = "openflame-waypoints/1"
ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
#: A tag: letters, digits and ``_ .:-``; no spaces at the ends.
TAG_RE = re.compile(r"^[\w.:-](?:[\w .:-]{0,30}[\w.:-])?$")
MAX_NAME = 80
MAX_TAGS = 16
MAX_DESCRIPTION = 500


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
    tags: list[str] = Field(default_factory=list, max_length=MAX_TAGS)
    description: str = Field(default="", max_length=MAX_DESCRIPTION)
    position: Position


class Waypoint(_Fields):
    """A stored waypoint: what the writer set, its id and its times (UTC, RFC 3339)."""

    id: str = Field(pattern=ID_RE.pattern)
    name: str = Field(min_length=1, max_length=MAX_NAME)
    tags: list[str] = Field(default_factory=list, max_length=MAX_TAGS)
    description: str = Field(default="", max_length=MAX_DESCRIPTION)
    position: Position
    created: str
    updated: str


class WaypointDocument(BaseModel):
    """The stored document and the answer of ``GET /v1/waypoints``."""

    model_config = ConfigDict(extra="forbid")

    format: str = FORMAT
    service_id: str | None = None
    frame_id: str
    revision: int = Field(default=0, ge=0)
    updated: str | None = None
    waypoints: list[Waypoint] = Field(default_factory=list)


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
                    "name": w.name, "tags": w.tags, "description": w.description,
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
