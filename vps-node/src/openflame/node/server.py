"""The localization server (FastAPI): ``POST /v1/localize``, ``/health``, ``/metrics``.

Token-mode services check the bearer token first, before the body is read: an unauthorized
request gets 401 with a ``LocalizationResponse`` of status ``unauthorized`` and costs no decoding
and no pipeline run. Query images are kept only when the privacy settings say so (privacy.py).
With registration configured, the node registers with its registry at start-up, renews in the
background and deregisters at shutdown (registration.py); localization never waits for it.

The map and the models are loaded once in :func:`create_app`. The endpoint is a plain ``def``,
so FastAPI runs it in its thread pool: requests run concurrently, with no lock on the hot path
(the Localizer is read-only). Every bad input is answered with a clear 4xx or a protocol status,
never a 500: the limits are checked before decoding, in this order: body size, part size,
request JSON, image header (format, pixel count, the decoded size after a JPEG's reduced decoding:
images.probe_upload), admission (admission.py: a place among ``max_inflight`` running and
``max_queued`` waiting, within the client's share; else 503 with ``Retry-After``; a client the node
would refuse at once is refused before its body is read), decoding, intrinsics.
"""

from __future__ import annotations

import contextlib
import logging
import time

import anyio
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Histogram, generate_latest
from pydantic import ValidationError
from starlette.middleware.cors import CORSMiddleware
from starlette.types import ASGIApp, Receive, Scope, Send

from openflame.protocol.access import AccessDenied
from openflame.protocol.api import ErrorOut, status_error
from openflame.protocol.health import NodeHealth
from openflame.protocol.localization import LocalizationRequest, LocalizationResponse
from openflame.server.asgi import (
    BodyLimit,
    BodyTooLarge,
    SecurityHeaders,
    complete_openapi_with,
    error_response,
    install_error_handlers,
)

from . import web
from .admission import Admission, Busy, default_inflight
from .bundle import MapBundle
from .config import NodeSettings
from .images import Decoded, ImageError, decode_query, probe_upload
from .localizer import CONFIDENCE_METHOD, INLIER_CALIBRATED, RENDER_COMPARE, Localizer, RequestError
from .maps import MapHolder
from .privacy import QueryStore, manifest_policy
from .reconstruction import quiet_colmap
from .tokens import NodeTokens, challenge

log = logging.getLogger(__name__)

#: The header of every answer of ``/v1/localize`` that reached the pipeline: the map version that answered.
MAP_VERSION_HEADER = "OpenFLAME-Map-Version"

#: What a request may carry beyond the image: the request JSON part and the multipart framing.
_FRAMING_BYTES = 65536


def _error(status: int, message: str) -> JSONResponse:
    """A refused input: the ErrorOut body every registry and node error has (protocol section 11)."""
    return error_response(status, status_error(status, message))


def _unauthorized(e: AccessDenied, service_id: str | None) -> JSONResponse:
    body = LocalizationResponse(status="unauthorized", service_id=service_id, message=f"{e.reason}: {e.message}")
    # RFC 6750: say why in WWW-Authenticate too (the node's one form, tokens.py).
    return JSONResponse(body.model_dump(mode="json", exclude_none=True), status_code=401, headers=challenge(e))


def create_app(settings: NodeSettings, localizer: Localizer | None = None, registrar=None) -> FastAPI:
    quiet_colmap()
    if localizer is None:
        if settings.map is None:
            raise ValueError("settings.map: no map bundle given")
        localizer = Localizer(MapBundle(settings.map), settings)
    access = settings.access
    tokens = NodeTokens(settings)  # the node's one token check (tokens.py), as the write routes'
    if access.mode == "token" and not settings.service_id:
        raise ValueError("access.mode 'token' needs service_id (the tokens' audience)")
    store = QueryStore(settings.privacy)
    methods = [localizer.confidence_method()]
    for m in (RENDER_COMPARE, INLIER_CALIBRATED, CONFIDENCE_METHOD):
        if m not in methods and (m == CONFIDENCE_METHOD or localizer.calibration is not None):
            methods.append(m)
    if registrar is None and settings.registration.registry_url:
        from .registration import Registrar, service_spec

        spec = service_spec(settings, localizer.bundle.meta, manifest_policy(settings.privacy), methods)
        registrar = Registrar(settings, spec)
    # The map in service; a new version is swapped in whole (maps.py): take it once per request.
    maps = MapHolder(settings.map, settings, localizer)
    if registrar is not None and hasattr(registrar, "update_spec"):
        from .registration import service_spec as _spec

        policy = manifest_policy(settings.privacy)
        maps.on_swap(lambda loc: registrar.update_spec(_spec(settings, loc.bundle.meta, policy, methods)))

    @contextlib.asynccontextmanager
    async def lifespan(_: FastAPI):
        # The pool that runs the pipeline: at most this many requests are processed at once.
        anyio.to_thread.current_default_thread_limiter().total_tokens = settings.workers_threads
        if registrar is not None:
            registrar.start()
        maps.start(settings.map_watch_s)
        try:
            yield
        finally:
            maps.stop()
            if registrar is not None:
                await anyio.to_thread.run_sync(registrar.stop)
            from .extractors.sift import shutdown_pools

            await anyio.to_thread.run_sync(shutdown_pools)

    # A localization holds a thread of the pool (workers_threads) while it runs: more places than
    # threads would only queue inside the pool, where nothing bounds the wait.
    inflight = settings.max_inflight or min(default_inflight(), settings.workers_threads)
    queued = inflight if settings.max_queued is None else settings.max_queued
    admission = Admission(
        inflight, queued, settings.max_per_client or max(1, (inflight + queued) // 2), settings.queue_wait_s,
        trim=settings.trim_memory,
    )  # fmt: skip
    # The long side the features use (JPEGs are decoded reduced to it); a stand-in localizer
    # without the method (the tests' stubs) gets full-size decoding under the budget. Asked of the
    # map in service, per request: a new map version may use other features.
    def _decode_side(loc: Localizer) -> int | None:
        return loc.decode_side() if hasattr(loc, "decode_side") else None

    # /docs and /redoc (Swagger UI, ReDoc) load their scripts from a public CDN: off unless the
    # operator turns them on (docs/security.md "API documentation pages"); /openapi.json stays.
    docs = {} if settings.api_docs else {"docs_url": None, "redoc_url": None}
    app = FastAPI(title="OpenFLAME VPS node", version="0.1.0", lifespan=lifespan, **docs)
    # The whole body: the image, the request JSON and the multipart framing. A chunked upload is cut
    # as soon as it passes this, before it is spooled.
    app.add_middleware(BodyLimit, max_bytes=settings.max_image_bytes + _FRAMING_BYTES)
    install_error_handlers(app)
    app.add_middleware(LocalizeCORS, origins=settings.browser_origins())
    app.add_middleware(web.WaypointReadCORS, origins=settings.browser_origins())
    app.add_middleware(SecurityHeaders)  # last: outermost, so every answer gets its headers
    registry = CollectorRegistry()
    requests = Counter("openflame_localize_requests", "localization requests by outcome", ["status"], registry=registry)
    pipeline_runs = Counter(
        "openflame_pipeline_runs", "requests that reached the localization pipeline", registry=registry
    )
    latency = Histogram(
        "openflame_localize_seconds",
        "localization latency",
        buckets=(0.05, 0.1, 0.2, 0.3, 0.5, 1, 2, 5, 10),
        registry=registry,
    )
    app.state.localizer = localizer  # the one loaded at start; app.state.maps.localizer is the one in service
    app.state.maps = maps
    app.state.settings = settings
    app.state.registrar = registrar
    app.state.query_store = store
    app.state.admission = admission
    busy = Counter(
        "openflame_localize_busy", "localizations refused 503 by admission control", ["why"], registry=registry
    )

    @app.get("/health", response_model=NodeHealth)
    def health() -> NodeHealth:
        """The map in service, how it localizes, access, retention, registration and admission."""
        localizer, version = maps.current()
        m = localizer.bundle.meta
        return NodeHealth.model_validate({
            "status": "ok",
            "map": {
                "version": version,
                "frame_id": m.frame_id,
                "metric_scale": m.metric_scale,
                "images": m.num_images,
                "points3D": m.num_points3D,
            },
            "conf": m.conf_name,
            "place_gate": localizer.gate_threshold(),
            "confidence_method": localizer.confidence_method(),
            "masking": (m.conf.get("masking") or {}).get("name"),
            "access": access.mode,
            "privacy": manifest_policy(settings.privacy).model_dump(),
            "registration": registrar.status() if registrar is not None else None,
            "admission": admission.status(),
        })

    from .openapi import complete_openapi

    complete_openapi_with(app, complete_openapi)

    @app.get("/metrics")
    def metrics() -> Response:
        return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)

    refused: dict[int | str, dict] = {s: {"model": ErrorOut, "description": "refused input"} for s in (400, 413, 422)}
    refused[503] = {
        "model": ErrorOut, "description": "busy (admission control): retry after Retry-After seconds",
        "headers": {"Retry-After": {"description": "seconds to wait", "schema": {"type": "integer"}}},
    }  # fmt: skip

    @app.post("/v1/localize", responses=refused)
    async def localize(request: Request):
        if access.mode == "token":
            # Before reading the body: an unauthorized caller costs a header parse and a signature check.
            try:
                tokens.verify(request)
            except AccessDenied as e:
                requests.labels("unauthorized").inc()
                return _unauthorized(e, settings.service_id)
        # The client: its (verified) token on a token node; else its address (a public node does
        # not check tokens, so a made-up one must not buy a client another share). A node that
        # would refuse it a place says so before reading its body.
        key = Admission.client_key(
            request.headers.get("authorization") if access.mode == "token" else None,
            request.client.host if request.client else None,
        )
        try:
            admission.check(key)
        except Busy as e:
            return _busy(e)
        try:
            form = await request.form(max_files=1, max_fields=4, max_part_size=_FRAMING_BYTES)
        except BodyTooLarge:
            requests.labels("rejected").inc()
            raise
        except Exception as e:  # starlette raises on oversize parts and broken multipart bodies
            requests.labels("rejected").inc()
            return _error(413 if "exceed" in str(e).lower() else 400, f"multipart body: {e}")
        upload, raw_req = form.get("image"), form.get("request")
        if upload is None or isinstance(upload, str):
            return _error(422, "image: missing file part 'image'")
        if raw_req is None:
            return _error(422, "request: missing part 'request' (JSON)")
        if not isinstance(raw_req, str):
            raw_req = (await raw_req.read()).decode("utf-8", "replace")
        data = await upload.read()
        if len(data) > settings.max_image_bytes:
            requests.labels("rejected").inc()
            return _error(413, f"image of {len(data)} bytes exceeds the limit of {settings.max_image_bytes} bytes")
        try:
            req = LocalizationRequest.model_validate_json(raw_req)
        except ValidationError as e:
            requests.labels("rejected").inc()
            where = "; ".join(f"request.{'.'.join(str(x) for x in err['loc'])}: {err['msg']}" for err in e.errors())
            return _error(422, where or "request: invalid JSON")
        # The map in service when the request starts serves it to the end (maps.py).
        localizer, version = maps.current()
        side = _decode_side(localizer)
        outside = localizer.gps_outside(req)
        if outside is not None:  # before any image work, and without a place: no image work at all
            requests.labels("out_of_coverage").inc()
            resp = LocalizationResponse(
                status="out_of_coverage", service_id=settings.service_id, request_id=req.request_id,
                timestamp=req.timestamp, message=outside,
            )  # fmt: skip
            return JSONResponse(resp.model_dump(mode="json", exclude_none=True))
        # The image's header against the caps and the decode budget: a refused image takes no place.
        try:
            probe_upload(data, settings.max_pixels, settings.max_decoded_pixels, side)
        except ImageError as e:
            requests.labels("rejected").inc()
            return _error(413 if "pixels" in str(e) else 422, f"image: {e}")
        # Decoding and the pipeline are CPU work: run them in the thread pool, off the event loop,
        # in one of the places admission control hands out (503 + Retry-After when there is none).
        try:
            await admission.enter(key)
        except Busy as e:
            return _busy(e)
        t_held = time.perf_counter()
        try:
            resp = await anyio.to_thread.run_sync(_work, localizer, side, data, req)
        finally:
            admission.leave(key, time.perf_counter() - t_held)
        resp.headers[MAP_VERSION_HEADER] = str(version)
        return resp

    def _busy(e: Busy) -> JSONResponse:
        busy.labels(e.kind).inc()
        requests.labels("busy").inc()
        return error_response(
            503, ErrorOut(error="busy", message=f"the node is busy: {e}; retry after {e.retry_after_s} s"),
            headers={"Retry-After": str(e.retry_after_s)},
        )  # fmt: skip

    def _work(localizer: Localizer, side: int | None, data: bytes, req: LocalizationRequest) -> Response:
        t0 = time.perf_counter()
        try:
            img: Decoded = decode_query(data, settings.max_pixels, settings.max_decoded_pixels, side)
        except ImageError as e:
            requests.labels("rejected").inc()
            return _error(413 if "pixels" in str(e) else 422, f"image: {e}")
        rgb = img.rgb
        timings = {"decode": (time.perf_counter() - t0) * 1e3}
        try:
            store.store(data, req.request_id)
        except OSError:  # a full disk must not fail localization; the policy only allows keeping
            log.exception("privacy: could not keep the query image")
        pipeline_runs.inc()
        try:
            resp = localizer.localize(rgb, req, timings, (img.width, img.height))
        except RequestError as e:
            requests.labels("rejected").inc()
            return _error(422, str(e))
        except Exception as e:  # a pipeline bug must not take the server down: answer 'failed' and log it
            log.exception("localization failed")
            resp = LocalizationResponse(
                status="failed", request_id=req.request_id, message=f"internal error: {type(e).__name__}"
            )
        requests.labels(resp.status).inc()
        latency.observe(time.perf_counter() - t0)
        return JSONResponse(resp.model_dump(mode="json", exclude_none=True))

    # The node page, its map data and the waypoints API (web.py, waypoints.py).
    web.install(app, settings, localizer, registrar)

    def _waypoints_follow(loc: Localizer) -> None:  # a new map version: its bounds, a merged waypoints file
        store = getattr(app.state, "waypoints", None)
        if store is not None:
            from .waypoints import map_bounds

            store.reload(map_bounds(loc.bundle.xyz))

    maps.on_swap(_waypoints_follow)
    from . import georoutes, scan

    georoutes.install(app, settings, maps)
    scan.install(app, settings)  # the Scan page and /v1/scans (scan.py)
    return app


class LocalizeCORS:
    """CORS for browsers on ``/v1/localize`` only (settings ``cors_origins``; default any origin for a
    public map, none for a token map), preflight included; every other route sends no CORS header."""

    def __init__(self, app: ASGIApp, origins: list[str]) -> None:
        self.app = app
        self.cors = CORSMiddleware(
            app, allow_origins=origins, allow_methods=["POST"], allow_headers=["authorization", "content-type"],
            expose_headers=["www-authenticate", MAP_VERSION_HEADER.lower()], max_age=86400,
        ) if origins else None  # fmt: skip

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if self.cors is not None and scope["type"] == "http" and scope["path"] == "/v1/localize":
            await self.cors(scope, receive, send)
        else:
            await self.app(scope, receive, send)
