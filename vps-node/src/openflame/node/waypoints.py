"""The node's store of its map's waypoints (docs/protocol.md §18; the document and its validation
are ``openflame.protocol.waypoints``): one JSON document in one file beside the map bundle.

Writes replace the file atomically (:func:`openflame.common.files.write_atomic`), so a crash
leaves the old or the new document, and the in-memory copy changes only after the file is on
disk. A file that does not parse, or belongs to another map frame, stops the node at start
rather than being overwritten.
"""

from __future__ import annotations

import json
import secrets
import threading
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from openflame.common.files import write_atomic
from openflame.protocol.waypoints import (
    FORMAT,
    ID_RE,
    Waypoint,
    WaypointDocument,
    WaypointIn,
    to_geojson,
)
from openflame.protocol.waypoints import now_utc as _now

__all__ = [
    "FORMAT", "ID_RE", "Waypoint", "WaypointDocument", "WaypointError", "WaypointIn", "WaypointStore",
    "default_path", "map_bounds", "to_geojson",
]  # fmt: skip

#: A waypoint may sit this far outside the map's points' bounding box: at least this many map
#: units, or half the box's diagonal when that is larger (a door beyond the last scanned wall).
MIN_MARGIN = 5.0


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

    def reload(self, bounds: tuple[np.ndarray, np.ndarray] | None = None) -> bool:
        """Take the file's document when it is newer than the one held (a map version put in
        service with waypoints merged into the file: ``node align --replace``); new map bounds.
        A file that does not read, or is of another frame, is ignored. True when it changed."""
        with self._lock:
            if bounds is not None:
                self.bounds = bounds
            try:
                doc = WaypointDocument.model_validate_json(self.path.read_bytes())
            except (OSError, ValidationError, ValueError):
                return False
            if doc.frame_id != self.doc.frame_id or doc.revision <= self.doc.revision:
                return False
            self.doc = doc.model_copy(update={"service_id": self.doc.service_id or doc.service_id})
            return True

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
