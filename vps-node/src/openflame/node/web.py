"""The node page and the data it shows (docs/node-guide.md "The node page"): ``/`` and its
assets, ``GET /v1/node`` (the service as the page shows it), ``GET /v1/map`` (statistics and
the map cameras), ``GET /v1/map/points`` (the 3D points, binary) and the waypoints API
(``/v1/waypoints``, docs/protocol.md §18).

Who may do what: ``/``, its assets and ``/v1/node`` are public (they say what the manifest
says). The map data and the waypoints are read by whoever may use the map: anyone for a
public map, a holder of a valid access token (§16) for a token map. Waypoint writes need a
token from the configured issuer (``access.issuer_keys``, audience ``service_id``) whose
``scope`` claim holds ``access.write_scope``, in any access mode; a node without issuer keys
or a service id accepts no writes. Each write body is bounded (``waypoints.max_body_bytes``),
checked before it is parsed, and every refusal is an ErrorOut (§17).

The pages themselves are built at build time (``npm run build`` in client-sdk/ts writes
``dist/web``) and served from ``web.assets_dir``; they load nothing from any other host.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError
from starlette.middleware.cors import CORSMiddleware
from starlette.types import ASGIApp, Receive, Scope, Send

from openflame.protocol.access import AccessDenied, bearer_token, verify_token
from openflame.protocol.api import ErrorOut, status_error, validation_error
from openflame.protocol.keys import PublicKey
from openflame.protocol.nodeinfo import POINTS_LAYOUT, MapInfo, NodeInfo
from openflame.server.asgi import BodyTooLarge, error_response
from openflame.server.webpages import assets_dir, content_security_policy, serve_page

from .config import NodeSettings, configured_coverage
from .privacy import manifest_policy
from .waypoints import (
    ID_RE,
    WaypointError,
    WaypointIn,
    WaypointStore,
    default_path,
    map_bounds,
    to_geojson,
)

log = logging.getLogger(__name__)

#: The manifest the node page shows: fetched from the registry at most this often, this large.
MANIFEST_TTL_S, MANIFEST_MAX_BYTES, MANIFEST_TIMEOUT_S = 300.0, 262_144, 3.0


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


class MapData:
    """What the page draws from the loaded bundle, computed once on first use: the points (thinned
    evenly to ``max_points``) with their colours, and each map image's camera."""

    def __init__(self, bundle: Any, max_points: int) -> None:
        self.bundle, self.max_points = bundle, max_points
        self._lock = threading.Lock()
        self._points: bytes | None = None
        self._count = 0
        self._cameras: list[dict[str, Any]] | None = None

    def points(self) -> tuple[bytes, int]:
        with self._lock:
            if self._points is None:
                xyz = np.asarray(self.bundle.xyz, np.float64).reshape(-1, 3)
                idx = np.arange(len(xyz))
                if len(idx) > self.max_points:
                    idx = np.linspace(0, len(xyz) - 1, self.max_points).round().astype(np.int64)
                ids = self.bundle.point_ids[idx]
                rgb = np.array([self.bundle.rec.points3D[int(i)].color for i in ids], np.uint8).reshape(-1, 3)
                self._points = xyz[idx].astype("<f4").tobytes() + rgb.tobytes()
                self._count = len(idx)
            return self._points, self._count

    def cameras(self) -> list[dict[str, Any]]:
        with self._lock:
            if self._cameras is None:
                cams = []
                rec = self.bundle.rec
                for m in self.bundle.images:
                    img = rec.image(m.image_id)
                    T = img.cam_from_world()
                    Rcw, tcw = np.asarray(T.rotation.matrix()), np.asarray(T.translation)
                    cam = rec.cameras[img.camera_id]
                    K = np.asarray(cam.calibration_matrix())
                    cams.append(
                        {
                            "name": m.name, "width": int(cam.width), "height": int(cam.height),
                            "fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
                            "R": (Rcw.T).reshape(-1).round(6).tolist(), "t": (-Rcw.T @ tcw).round(5).tolist(),
                        }
                    )  # fmt: skip
                self._cameras = cams
            return self._cameras


class ManifestCache:
    """The service's signed manifest as the registry serves it (URL from the last registration
    answer), fetched on demand, bounded in bytes and time, kept for a while."""

    def __init__(self, registrar: Any) -> None:
        self.registrar = registrar
        self._lock = threading.Lock()
        self._at = 0.0
        self._value: dict[str, Any] | None = None
        self._error: str | None = None

    def get(self) -> tuple[dict[str, Any] | None, str | None]:
        service = getattr(self.registrar, "service", None) if self.registrar is not None else None
        if service is None:
            return None, None if self.registrar is None else "not registered yet"
        with self._lock:
            ttl = MANIFEST_TTL_S if self._value is not None else 10.0
            if time.time() - self._at > ttl or (self._value or {}).get("version", -1) < service.version:
                self._value, self._error = self._fetch(service.manifest_url)
                self._at = time.time()
            return self._value, self._error

    @staticmethod
    def _fetch(url: str) -> tuple[dict[str, Any] | None, str | None]:
        try:
            with httpx.Client(timeout=MANIFEST_TIMEOUT_S, follow_redirects=False) as c, c.stream("GET", url) as r:
                if r.status_code != 200:
                    return None, f"the registry answered {r.status_code} for {url}"
                buf = b""
                for chunk in r.iter_bytes():
                    buf += chunk
                    if len(buf) > MANIFEST_MAX_BYTES:
                        return None, f"the manifest at {url} is larger than {MANIFEST_MAX_BYTES} bytes"
            signed = json.loads(buf)["signed"]
            return {
                "url": url, "version": signed.get("version"), "organization": signed.get("organization"),
                "expires": signed.get("expires"), "registry": signed.get("registry"),
            }, None  # fmt: skip
        except (httpx.HTTPError, ValueError, KeyError, TypeError) as e:
            return None, f"the manifest could not be read from {url}: {type(e).__name__}"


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


def _denied(status: int, code: str, message: str, bearer_error: str) -> JSONResponse:
    return error_response(
        status, ErrorOut(error=code, message=message),
        {"WWW-Authenticate": f'Bearer error="{bearer_error}", error_description="{code}"'},
    )  # fmt: skip


def install(app: FastAPI, settings: NodeSettings, localizer: Any, registrar: Any = None) -> None:
    """Add the waypoints API to ``app``, and with ``web.enabled`` the node page and the map data
    routes. A localizer without a map bundle (a test's stub) gets none of them."""
    bundle = getattr(localizer, "bundle", None)
    if bundle is None:
        return
    meta = bundle.meta
    access = settings.access
    keys = [PublicKey(k) for k in access.issuer_keys]
    writes = bool(keys and settings.service_id)
    root = getattr(bundle, "root", bundle.path)  # a map with versions keeps one waypoints file (versions.py)
    wp_path = Path(settings.waypoints.file) if settings.waypoints.file else default_path(root)
    store = WaypointStore(
        wp_path, meta.frame_id, settings.service_id, settings.waypoints.max_waypoints, map_bounds(bundle.xyz)
    )
    app.state.waypoints = store
    refused = {s: {"model": ErrorOut, "description": "refused"} for s in (401, 403, 404, 409, 412, 413, 422)}
    # The write routes read their body themselves (bounded before parsing): declare it for OpenAPI.
    write_body = {"requestBody": {"required": True, "content": {"application/json": {"schema": _inline_schema(
        WaypointIn.model_json_schema())}}}}  # fmt: skip

    def verify(request: Request) -> dict[str, Any]:
        return verify_token(
            bearer_token(request.headers.get("authorization")), keys, audience=settings.service_id or "",
            issuer=access.issuer, leeway_s=access.leeway_s, max_lifetime_s=access.max_token_lifetime_s,
        )  # fmt: skip

    def may_read(request: Request) -> JSONResponse | None:
        if access.mode != "token":
            return None
        try:
            verify(request)
        except AccessDenied as e:
            err = "invalid_request" if e.reason == "missing" else "invalid_token"
            return _denied(401, "unauthorized", f"{e.reason}: {e.message}", err)
        return None

    def may_write(request: Request) -> JSONResponse | None:
        if not writes:
            return error_response(
                403, ErrorOut(error="forbidden", message="this node accepts no waypoint writes: it needs service_id "
                              "and access.issuer_keys (docs/node-guide.md, waypoints)"),
            )  # fmt: skip
        try:
            claims = verify(request)
        except AccessDenied as e:
            err = "invalid_request" if e.reason == "missing" else "invalid_token"
            return _denied(401, "unauthorized", f"{e.reason}: {e.message}", err)
        scopes = str(claims.get("scope") or "").split()
        if access.write_scope not in scopes:
            have = " ".join(scopes) or "(none)"
            msg = f"the token's scope {have!r} lacks {access.write_scope!r}"
            return _denied(403, "insufficient_scope", msg, "insufficient_scope")
        return None

    app.state.may_write = may_write  # the map's geo-registration route (georoutes.py) asks the same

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

    if settings.web.enabled:
        _install_page(app, settings, bundle, registrar, may_read, store, writes)

    # ------------------------------------------------------------------ waypoints (§18)

    @app.get("/v1/waypoints", tags=["waypoints"], responses=refused)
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

    @app.post("/v1/waypoints", tags=["waypoints"], status_code=201, responses=refused, openapi_extra=write_body)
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
        return doc_response(201, {"waypoint": new.model_dump(mode="json"), "revision": doc.revision})

    @app.put("/v1/waypoints/{waypoint_id}", tags=["waypoints"], responses=refused, openapi_extra=write_body)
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
        return doc_response(200, {"waypoint": new.model_dump(mode="json"), "revision": doc.revision})

    @app.delete("/v1/waypoints/{waypoint_id}", tags=["waypoints"], responses=refused)
    def delete_waypoint(waypoint_id: str, request: Request) -> Any:
        """Delete a waypoint (a write token)."""
        if (r := may_write(request)) is not None:
            return r
        try:
            _check_id(waypoint_id)
            doc = store.delete(waypoint_id, request.headers.get("if-match"))
        except WaypointError as e:
            return refused_write(e)
        return doc_response(200, {"deleted": waypoint_id, "revision": doc.revision})


def _install_page(
    app: FastAPI,
    settings: NodeSettings,
    bundle: Any,
    registrar: Any,
    may_read: Any,
    store: WaypointStore,
    writes: bool,
) -> None:
    """``/``, its assets, ``/v1/node``, ``/v1/map`` and ``/v1/map/points``."""
    access = settings.access
    served: dict[str, Any] = {"bundle": bundle, "data": MapData(bundle, settings.web.max_points)}

    def current() -> tuple[Any, MapData]:
        """The bundle in service (a hot swap may have replaced the one the node started with)."""
        maps = getattr(app.state, "maps", None)
        b = maps.localizer.bundle if maps is not None else bundle
        if served["bundle"] is not b:
            served.update(bundle=b, data=MapData(b, settings.web.max_points))
        return served["bundle"], served["data"]

    manifests = ManifestCache(registrar)
    root = assets_dir(settings.web.assets_dir) / "node"
    csp = content_security_policy(settings.web.tile_url)
    refused = {s: {"model": ErrorOut, "description": "refused"} for s in (401, 403)}

    @app.get("/", include_in_schema=False)
    def page() -> Response:
        return serve_page(root, "index.html", csp)

    @app.get("/web/{name}", include_in_schema=False)
    def asset(name: str) -> Response:
        return serve_page(root, name, csp)

    @app.get("/v1/node", tags=["node page"], response_model=NodeInfo)
    def node_info() -> NodeInfo:
        """The service as the node page shows it: names, coverage, map statistics, access, retention."""
        manifest, manifest_error = manifests.get()
        meta = current()[0].meta
        org = (manifest or {}).get("organization")
        return NodeInfo.model_validate({
            "service_id": settings.service_id,
            "name": settings.registration.name or settings.service_id,
            "organization": org,
            "endpoint_url": settings.registration.endpoint_url,
            "coverage": configured_coverage(settings),
            "map": _map_summary(meta),
            "access": {"mode": access.mode, "issuer": access.issuer, "write_scope": access.write_scope,
                       "waypoint_writes": writes},
            "privacy": manifest_policy(settings.privacy).model_dump(),
            "limits": {"max_image_bytes": settings.max_image_bytes, "max_pixels": settings.max_pixels},
            "registration": registrar.status() if registrar is not None else None,
            "manifest": manifest, "manifest_error": manifest_error,
            "tiles": {"url": settings.web.tile_url, "attribution": settings.web.tile_attribution},
            "waypoints": {"count": len(store.document().waypoints), "revision": store.document().revision,
                          "max": settings.waypoints.max_waypoints, "geojson": meta.geo_anchor is not None
                          and meta.metric_scale},
        })  # fmt: skip

    @app.get("/v1/map", tags=["node page"], responses=refused, response_model=MapInfo)
    def map_info(request: Request) -> Any:
        """Map statistics and the map images' cameras (camera-to-map, OpenCV axes)."""
        if (r := may_read(request)) is not None:
            return r
        b, data = current()
        meta = b.meta
        _, n = data.points()
        xyz = np.asarray(b.xyz).reshape(-1, 3)
        lo, hi = (xyz.min(axis=0), xyz.max(axis=0)) if len(xyz) else (np.zeros(3), np.zeros(3))
        return MapInfo.model_validate({
            **_map_summary(meta),
            "bounds": {"min": lo.round(4).tolist(), "max": hi.round(4).tolist()},
            "points": {"url": "/v1/map/points", "count": n, "total": len(xyz), "layout": POINTS_LAYOUT},
            "cameras": data.cameras(),
        })  # fmt: skip

    @app.get("/v1/map/points", tags=["node page"], responses={200: {"content": {"application/octet-stream": {}}}})
    def map_points(request: Request) -> Response:
        """The 3D points: ``count`` float32 xyz triples (little-endian), then ``count`` uint8 RGB triples."""
        if (r := may_read(request)) is not None:
            return r
        blob, n = current()[1].points()
        return Response(
            blob, media_type="application/octet-stream",
            headers={"X-OpenFLAME-Points": str(n), "Cache-Control": "private, max-age=60"},
        )  # fmt: skip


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


def _map_summary(meta: Any) -> dict[str, Any]:
    feats = (meta.conf or {}).get("features", {})
    retrieval = (meta.conf or {}).get("retrieval", {})
    return {
        "frame_id": meta.frame_id,
        "conf": meta.conf_name,
        "features": feats.get("name"),
        "retrieval": retrieval.get("name"),
        "masking": ((meta.conf or {}).get("masking") or {}).get("name"),
        "metric_scale": meta.metric_scale,
        "geo_anchor": meta.geo_anchor.model_dump(mode="json") if meta.geo_anchor is not None else None,
        "geo_accuracy_m": getattr(meta, "geo_accuracy_m", None),
        "version": getattr(meta, "version", None),
        "up": meta.up.model_dump(mode="json") if meta.up is not None else None,
        "source": meta.source,
        "created": meta.created,
        "created_utc": datetime.fromtimestamp(meta.created, UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "images": meta.num_images,
        "points3D": meta.num_points3D,
    }
