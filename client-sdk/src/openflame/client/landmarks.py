"""Landmarks for apps (docs/protocol.md §18.4): a node's waypoint document fetched and checked,
and a landmark id placed in the app's frame through the service the session selected.

An app anchors its content to a landmark id (a door, an elevator): when the organization
updates the map or replaces it by an aligned re-scan, the id stays and its position moves with
the map, so :func:`resolve_landmark` keeps placing the content where it belongs.
"""

from __future__ import annotations

from typing import Any

import httpx
import numpy as np

from openflame.protocol.waypoints import LandmarkError, WaypointDocument, landmark_position, parse_document

#: A waypoint document of 1 000 waypoints is about 400 kB; more than this is not one.
MAX_WAYPOINTS_BYTES = 2_000_000


async def fetch_waypoints(
    client: httpx.AsyncClient, endpoint_url: str, token: str | None = None, max_bytes: int = MAX_WAYPOINTS_BYTES
) -> WaypointDocument:
    """``GET <endpoint>/v1/waypoints``, read up to ``max_bytes``, parsed and validated."""
    headers = {"Accept": "application/json"} | ({"Authorization": f"Bearer {token}"} if token else {})
    async with client.stream("GET", endpoint_url.rstrip("/") + "/v1/waypoints", headers=headers) as r:
        if r.status_code != 200:
            raise LandmarkError(f"waypoints: HTTP {r.status_code}")
        body = b""
        async for chunk in r.aiter_bytes():
            body += chunk
            if len(body) > max_bytes:
                raise LandmarkError(f"waypoints: the answer exceeds {max_bytes} bytes")
    return parse_document(body)


def resolve_landmark(session: Any, doc: WaypointDocument, landmark_id: str) -> np.ndarray | None:
    """The landmark's position in the session's app frame, through its selected service; None
    while no service is selected, the document is another service's, or the map is not linked yet.

    The document's frame must be the selected service's map (its signed manifest's
    ``map.frame_id``): a landmark is never placed with another map's transform.
    """
    sid = session.selected
    if sid is None or (doc.service_id is not None and doc.service_id != sid):
        return None
    T = session.graph.app_from_map(sid)
    if T is None:
        return None
    svc = session.services.get(sid) if hasattr(session, "services") else None
    frame = svc.manifest.map.frame_id if svc is not None else None
    return landmark_position(doc, landmark_id, T, frame_id=frame)
