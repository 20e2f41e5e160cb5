"""The waypoints API (``/v1/waypoints``, docs/protocol.md §18) of a node's map.

The waypoints are read by whoever may use the map: anyone for a public map, a holder of a valid
access token (§16) for a token map. Writes need a token from the configured issuer
(``access.issuer_keys``, audience ``service_id``) whose ``scope`` claim holds
``access.write_scope``, in any access mode; a node without issuer keys or a service id accepts no
writes (the checks are :mod:`.tokens`). Each write body is bounded (``waypoints.max_body_bytes``),
checked before it is parsed, and every refusal is an ErrorOut (§17).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError
from starlette.middleware.cors import CORSMiddleware
from starlette.types import ASGIApp, Receive, Scope, Send

from openflame.protocol.api import ErrorOut, status_error, validation_error
from openflame.protocol.waypoints import WaypointDeleted, WaypointDocument, WaypointWritten
from openflame.server.asgi import BodyTooLarge, error_response

from .config import NodeSettings
from .waypoints import ID_RE, WaypointError, WaypointIn, WaypointStore, to_geojson


async def read_bounded(request: Request, limit: int) -> bytes:
    """The request body, refused with :class:`WaypointError` 413 past ``limit`` bytes (declared or sent)."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise WaypointError(413, "too_large", f"request body of {declared} bytes exceeds the limit of {limit} bytes")
    chunks, seen = [], 0
    try:
        async for chunk in request.stream():
            seen += len(chunk)
            if seen > limit:
                raise WaypointError(413, "too_large", f"request body exceeds the limit of {limit} bytes")
            chunks.append(chunk)
    except BodyTooLarge:
        raise WaypointError(413, "too_large", f"request body exceeds the limit of {limit} bytes") from None
    return b"".join(chunks)


class WaypointReadCORS:
    """CORS for browsers reading ``/v1/waypoints`` (an AR app on another origin draws them): the
    origins ``/v1/localize`` answers, GET only; writes are same-origin (the node page)."""

    def __init__(self, app: ASGIApp, origins: list[str]) -> None:
        self.app = app
        self.cors = CORSMiddleware(
            app, allow_origins=origins, allow_methods=["GET"], allow_headers=["authorization", "if-none-match"],
            expose_headers=["etag", "www-authenticate"], max_age=86400,
        ) if origins else None  # fmt: skip

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if self.cors is not None and scope["type"] == "http" and scope["path"].startswith("/v1/waypoints"):
            await self.cors(scope, receive, send)
        else:
            await self.app(scope, receive, send)


def install_waypoints(
    app: FastAPI,
    settings: NodeSettings,
    bundle: Any,
    store: WaypointStore,
    may_read: Callable[[Request], JSONResponse | None],
    may_write: Callable[[Request], JSONResponse | None],
) -> None:
    """The routes of ``/v1/waypoints`` and ``/v1/waypoints.geojson`` on ``store``."""
    refused = {s: {"model": ErrorOut, "description": "refused"} for s in (401, 403, 404, 409, 412, 413, 422)}
    # The write routes read their body themselves (bounded before parsing): declare it for OpenAPI.
    write_body = {"requestBody": {"required": True, "content": {"application/json": {"schema": _inline_schema(
        WaypointIn.model_json_schema())}}}}  # fmt: skip

    def refused_write(e: WaypointError) -> JSONResponse:
        return error_response(e.status, ErrorOut(error=e.code, message=e.message))

    async def body(request: Request) -> WaypointIn:
        raw = await read_bounded(request, settings.waypoints.max_body_bytes)
        try:
            return WaypointIn.model_validate_json(raw)
        except ValidationError as e:
            raise _Invalid(e) from None

    def doc_response(status: int = 200, extra: dict[str, Any] | None = None) -> JSONResponse:
        doc = store.document()
        content = extra if extra is not None else doc.model_dump(mode="json")
        return JSONResponse(content, status_code=status, headers={"ETag": store.etag(), "Cache-Control": "no-cache"})

    # ------------------------------------------------------------------ waypoints (§18)

    @app.get("/v1/waypoints", tags=["waypoints"], responses=refused, response_model=WaypointDocument)
    def list_waypoints(request: Request) -> Any:
        """The map's waypoints document (``openflame-waypoints/1``); ETag = its revision."""
        if (r := may_read(request)) is not None:
            return r
        inm = request.headers.get("if-none-match")
        if inm and store.etag() in [t.strip() for t in inm.split(",")]:
            return Response(status_code=304, headers={"ETag": store.etag()})
        return doc_response()

    @app.get("/v1/waypoints.geojson", tags=["waypoints"], responses=refused)
    def waypoints_geojson(request: Request) -> Any:
        """The waypoints as a GeoJSON FeatureCollection, placed by the map's geo anchor."""
        if (r := may_read(request)) is not None:
            return r
        maps = getattr(app.state, "maps", None)  # the version in service (a swap may have placed it)
        meta = maps.localizer.bundle.meta if maps is not None else bundle.meta
        if meta.geo_anchor is None or not meta.metric_scale:
            why = "no geo anchor" if meta.geo_anchor is None else "no metric scale"
            return error_response(
                404, status_error(404, f"this map has {why}: its waypoints exist in map coordinates only")
            )
        return JSONResponse(
            to_geojson(store.document(), meta.geo_anchor), media_type="application/geo+json",
            headers={"ETag": store.etag(), "Cache-Control": "no-cache"},
        )  # fmt: skip

    @app.post("/v1/waypoints", tags=["waypoints"], status_code=201, responses=refused, openapi_extra=write_body,
              response_model=WaypointWritten)  # fmt: skip
    async def create_waypoint(request: Request) -> Any:
        """Add a waypoint (a write token); answers it and the new revision."""
        if (r := may_write(request)) is not None:
            return r
        try:
            w = await body(request)
            new, doc = store.create(w, request.headers.get("if-match"))
        except WaypointError as e:
            return refused_write(e)
        except _Invalid as e:
            return error_response(422, validation_error(list(e.error.errors())))
        return doc_response(201, WaypointWritten(waypoint=new, revision=doc.revision).model_dump(mode="json"))

    @app.put("/v1/waypoints/{waypoint_id}", tags=["waypoints"], responses=refused, openapi_extra=write_body,
             response_model=WaypointWritten)  # fmt: skip
    async def replace_waypoint(waypoint_id: str, request: Request) -> Any:
        """Rename, retag or move a waypoint (a write token)."""
        if (r := may_write(request)) is not None:
            return r
        try:
            _check_id(waypoint_id)
            w = await body(request)
            new, doc = store.replace(waypoint_id, w, request.headers.get("if-match"))
        except WaypointError as e:
            return refused_write(e)
        except _Invalid as e:
            return error_response(422, validation_error(list(e.error.errors())))
        return doc_response(200, WaypointWritten(waypoint=new, revision=doc.revision).model_dump(mode="json"))

    @app.delete("/v1/waypoints/{waypoint_id}", tags=["waypoints"], responses=refused, response_model=WaypointDeleted)
    def delete_waypoint(waypoint_id: str, request: Request) -> Any:
        """Delete a waypoint (a write token)."""
        if (r := may_write(request)) is not None:
            return r
        try:
            _check_id(waypoint_id)
            doc = store.delete(waypoint_id, request.headers.get("if-match"))
        except WaypointError as e:
            return refused_write(e)
        return doc_response(200, WaypointDeleted(deleted=waypoint_id, revision=doc.revision).model_dump(mode="json"))


def _inline_schema(schema: dict[str, Any]) -> dict[str, Any]:
    """A pydantic JSON schema with its ``$defs`` put in place (OpenAPI resolves no ``#/$defs``)."""
    defs = schema.pop("$defs", {})

    def walk(x: Any) -> Any:
        if isinstance(x, dict):
            ref = x.get("$ref", "")
            if ref.startswith("#/$defs/"):
                return walk(defs[ref.removeprefix("#/$defs/")])
            return {k: walk(v) for k, v in x.items()}
        if isinstance(x, list):
            return [walk(v) for v in x]
        return x

    return walk(schema)


class _Invalid(Exception):
    def __init__(self, error: ValidationError) -> None:
        self.error = error


def _check_id(wid: str) -> None:
    if not ID_RE.fullmatch(wid):
        raise WaypointError(404, "not_found", f"no waypoint {wid[:64]!r} on this map")
