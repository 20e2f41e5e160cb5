"""Waypoints tagged on a node's map (docs/protocol.md §18): the ``openflame-waypoints/1`` document,
its validation, its GeoJSON view and the store that keeps it in one file beside the map bundle.

A waypoint is a named point in the map's own coordinates (the frame the node's poses are in),
with tags and an optional description. The node keeps all of a map's waypoints in one JSON
document with a ``revision`` that every write increments; writes replace the file atomically
(:func:`openflame.protocol.files.write_atomic`), so a crash leaves the old or the new document,
and the in-memory copy changes only after the file is on disk. A file that does not parse, or
belongs to another map frame, stops the node at start rather than being overwritten.
"""

from __future__ import annotations

import json
import re
import secrets
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from openflame.protocol.files import write_atomic
from openflame.protocol.pose import GeoPose, RigidPose, map_pose_to_geopose

FORMAT = "openflame-waypoints/1"
ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
#: A tag: letters, digits and ``_ .:-``; no spaces at the ends.
TAG_RE = re.compile(r"^[\w.:-](?:[\w .:-]{0,30}[\w.:-])?$")
MAX_NAME = 80
MAX_TAGS = 16
MAX_DESCRIPTION = 500
#: A waypoint may sit this far outside the map's points' bounding box: at least this many map
#: units, or half the box's diagonal when that is larger (a door beyond the last scanned wall).
MIN_MARGIN = 5.0


def _now() -> str:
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
    v = v.strip()
    if any(ord(c) < 32 or 0x7F <= ord(c) < 0xA0 for c in v):
        raise ValueError(f"{what} must not contain control characters")
    return v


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
            if not TAG_RE.match(t):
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


class WaypointError(Exception):
    """A refused write: HTTP status, ErrorOut code and message."""

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(message)
        self.status, self.code, self.message = status, code, message


def map_bounds(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The box waypoints must lie in: the points' bounding box grown by the margin (None: no points)."""
    if xyz is None or len(xyz) == 0:
        return None
    lo, hi = np.min(xyz, axis=0), np.max(xyz, axis=0)
    margin = max(MIN_MARGIN, 0.5 * float(np.linalg.norm(hi - lo)))
    return lo - margin, hi + margin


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


class WaypointStore:
    """One map's waypoints in one file. Thread-safe; every write is atomic on disk."""

    def __init__(
        self,
        path: Path,
        frame_id: str,
        service_id: str | None = None,
        max_waypoints: int = 1000,
        bounds: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        self.path = Path(path)
        self.max_waypoints = max_waypoints
        self.bounds = bounds
        self._lock = threading.Lock()
        if self.path.exists():
            try:
                doc = WaypointDocument.model_validate_json(self.path.read_bytes())
            except (OSError, ValidationError, ValueError) as e:
                first = e.errors()[0] if isinstance(e, ValidationError) else None
                why = f"{'.'.join(str(x) for x in first['loc'])}: {first['msg']}" if first else str(e)
                raise ValueError(f"waypoints file {self.path} cannot be read ({why}); fix or move it") from None
            if doc.format != FORMAT:
                raise ValueError(f"waypoints file {self.path}: format {doc.format!r}, this node reads {FORMAT!r}")
            if doc.frame_id != frame_id:
                raise ValueError(
                    f"waypoints file {self.path} is for map frame {doc.frame_id!r}, not this map's {frame_id!r}"
                )
            self.doc = doc.model_copy(update={"service_id": service_id or doc.service_id})
        else:
            self.doc = WaypointDocument(service_id=service_id, frame_id=frame_id)

    # ------------------------------------------------------------------ reads

    def document(self) -> WaypointDocument:
        return self.doc

    def etag(self) -> str:
        return f'"r{self.doc.revision}"'

    # ------------------------------------------------------------------ writes

    def _check(self, w: WaypointIn) -> None:
        if self.bounds is not None:
            p, (lo, hi) = w.position.array(), self.bounds
            if np.any(p < lo) or np.any(p > hi):
                box = ", ".join(f"{a:.1f}..{b:.1f}" for a, b in zip(lo, hi, strict=True))
                raise WaypointError(
                    422,
                    "invalid",
                    f"position: ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) is outside the map (x, y, z in {box})",
                )

    def _commit(self, waypoints: list[Waypoint]) -> WaypointDocument:
        """Write the new list (caller holds the lock); the in-memory document changes only after the file."""
        doc = self.doc.model_copy(update={"waypoints": waypoints, "revision": self.doc.revision + 1, "updated": _now()})
        data = (json.dumps(doc.model_dump(mode="json"), indent=1, ensure_ascii=False) + "\n").encode("utf-8")
        try:
            write_atomic(self.path, data)
        except OSError as e:
            msg = f"the waypoints could not be stored ({e.strerror}); nothing changed"
            raise WaypointError(503, "unavailable", msg) from None
        self.doc = doc
        return doc

    def _precondition(self, if_match: str | None) -> None:
        if if_match is None:
            return
        tags = [t.strip() for t in if_match.split(",")]
        if "*" not in tags and self.etag() not in tags:
            raise WaypointError(
                412,
                "precondition_failed",
                f"the waypoints changed: revision is {self.doc.revision} (If-Match {if_match})",
            )

    def create(self, w: WaypointIn, if_match: str | None = None) -> tuple[Waypoint, WaypointDocument]:
        self._check(w)
        with self._lock:
            self._precondition(if_match)
            if len(self.doc.waypoints) >= self.max_waypoints:
                raise WaypointError(
                    409, "too_many", f"this map holds at most {self.max_waypoints} waypoints; delete some first"
                )
            now = _now()
            ids = {x.id for x in self.doc.waypoints}
            wid = "wp-" + secrets.token_hex(6)
            while wid in ids:  # pragma: no cover - 48 random bits
                wid = "wp-" + secrets.token_hex(6)
            new = Waypoint(id=wid, created=now, updated=now, **w.model_dump())
            doc = self._commit([*self.doc.waypoints, new])
            return new, doc

    def replace(self, wid: str, w: WaypointIn, if_match: str | None = None) -> tuple[Waypoint, WaypointDocument]:
        self._check(w)
        with self._lock:
            self._precondition(if_match)
            old = self._find(wid)
            new = Waypoint(id=wid, created=old.created, updated=_now(), **w.model_dump())
            doc = self._commit([new if x.id == wid else x for x in self.doc.waypoints])
            return new, doc

    def delete(self, wid: str, if_match: str | None = None) -> WaypointDocument:
        with self._lock:
            self._precondition(if_match)
            self._find(wid)
            return self._commit([x for x in self.doc.waypoints if x.id != wid])

    def _find(self, wid: str) -> Waypoint:
        for x in self.doc.waypoints:
            if x.id == wid:
                return x
        raise WaypointError(404, "not_found", f"no waypoint {wid[:64]!r} on this map")


def default_path(map_dir: Path) -> Path:
    """Beside the bundle, not inside it: ``<map>.waypoints.json`` (a rebuilt bundle keeps its waypoints)."""
    map_dir = Path(map_dir).resolve()
    return map_dir.with_name(map_dir.name + ".waypoints.json")
