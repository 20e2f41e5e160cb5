"""``POST /v1/map/georegistration``: place the served map on the Earth over HTTP (the route a
node page's geo-registration tool, or any client with the write token, calls).

The body is bounded (``waypoints.max_body_bytes``) and is one of::

    {"control_points": [{"map": [x, y, z], "lat": .., "lon": .., "h": ..}, ...], "max_rms_m": 1.0}
    {"control_points": [...], "dry_run": true}      (the fit and its residuals, nothing saved)
    {"anchor": <GeoPose>, "accuracy_m": 0.5}        (placed by hand, a metric map)
    {"anchor": <GeoPose>, "accuracy_m": 0.5, "scale": 2.5}   (a map without metric scale)

Three or more control points not on one line, or two for a gravity-aligned map (``map.up``: a
fit about the vertical). ``scale`` (map units to metres) scales a map without metric scale in
the saved version; the anchor applies to the scaled map.

It needs the waypoint write token (the same issuer, audience and ``access.write_scope``). The map's
next version is written with the anchor and its stated accuracy (georegister.py), swapped in at
once (maps.py), and the registrar registers again: the manifest's ``map.geo_anchor`` follows.
The bodies are ``openflame.protocol.georegistration``'s: ``GeoRegistrationIn`` read, answered
200 ``GeoRegistration`` (``version`` null for a dry run); 403/401 as a
waypoint write; 409 when the node serves no map directory; 413 past the bound; 422 for points
that cannot place the map (with the reason).
"""

from __future__ import annotations

import logging
from typing import Any

import anyio
import numpy as np
from fastapi import FastAPI, Request
from pydantic import ValidationError

from openflame.protocol.api import ErrorOut, validation_error
from openflame.protocol.georegistration import GeoRegistration, GeoRegistrationIn
from openflame.server.asgi import error_response

log = logging.getLogger(__name__)


def install(app: FastAPI, settings: Any, maps: Any) -> None:
    from .georegister import ControlPointError, georegister_map, preview_control_points
    from .web import WaypointError, _inline_schema, read_bounded

    refused = {s: {"model": ErrorOut, "description": "refused"} for s in (401, 403, 409, 413, 422)}
    body_doc = {"requestBody": {"required": True, "content": {"application/json": {
        "schema": _inline_schema(GeoRegistrationIn.model_json_schema())}}}}  # fmt: skip

    @app.post(
        "/v1/map/georegistration",
        tags=["map"],
        responses=refused,
        openapi_extra=body_doc,
        response_model=GeoRegistration,
    )
    async def georegistration(request: Request) -> Any:
        """Geo-register the map from control points or a placed anchor (a write token)."""
        may_write = getattr(app.state, "may_write", None)
        if may_write is None:
            return error_response(403, ErrorOut(error="forbidden", message="this node accepts no map writes"))
        if (r := may_write(request)) is not None:
            return r
        if settings.map is None:
            return error_response(409, ErrorOut(error="conflict", message="this node serves no map directory"))
        try:
            raw = await read_bounded(request, settings.waypoints.max_body_bytes)
            body = GeoRegistrationIn.model_validate_json(raw)
        except WaypointError as e:
            return error_response(e.status, ErrorOut(error=e.code, message=e.message))
        except ValidationError as e:
            return error_response(422, validation_error(list(e.errors())))
        if (body.control_points is None) == (body.anchor is None):
            return error_response(422, ErrorOut(error="invalid", message="give control_points or an anchor, not both"))
        xyz = lla = None
        if body.control_points is not None:
            xyz = np.array([p.map for p in body.control_points], float)
            lla = np.array([[p.lat, p.lon, p.h] for p in body.control_points], float)
            if not np.all(np.isfinite(xyz)):
                return error_response(422, ErrorOut(error="invalid", message="control_points: map is not finite"))

        if body.dry_run and xyz is None:
            return error_response(422, ErrorOut(error="invalid", message="dry_run previews control points"))

        def work() -> dict:
            if body.dry_run:
                return preview_control_points(settings.map, xyz, lla)
            res = georegister_map(
                settings.map,
                xyz,
                lla,
                max_rms_m=body.max_rms_m,
                anchor=body.anchor,
                accuracy_m=body.accuracy_m,
                scale=body.scale,
            )
            maps.check()  # in service now, not at the next look: the registrar re-registers
            return res

        try:
            res = await anyio.to_thread.run_sync(work)
        except (ControlPointError, ValueError) as e:  # also a fit that overflows to no valid anchor
            return error_response(422, ErrorOut(error="invalid", message=str(e)[:500]))
        if not body.dry_run:
            log.info("map: geo-registered as version %s (RMS %.3f m)", res["version"], res["rms_residual_m"])
        return GeoRegistration.model_validate({k: res[k] for k in GeoRegistration.model_fields})
