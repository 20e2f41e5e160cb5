"""The registry's HTTP API (FastAPI): the app, its body limit and its error handlers. The routes
are in :mod:`.routes`, one router per resource; the work is in :mod:`.store`."""

import logging
import math
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from openflame.protocol.api import ErrorOut, status_error, validation_error

from .publication import PublicationWorker, load_publisher
from .ratelimit import Buckets, PerAddressLimit, RateLimited
from .rechecks import DomainRechecker
from .routes import ROUTERS
from .settings import RegistrySettings
from .store import RegistryError, RegistryStore

log = logging.getLogger("openflame.registry")


class BodyLimit:
    """Refuse request bodies over the limit with 413, whether or not Content-Length is sent."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for k, v in scope.get("headers", []):
            if k == b"content-length" and v.isdigit() and int(v) > self.max_bytes:
                await _too_large(send, self.max_bytes)
                return
        seen = 0

        async def limited() -> Message:
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.max_bytes:
                    raise _BodyTooLarge
            return msg

        try:
            await self.app(scope, limited, send)
        except _BodyTooLarge:
            await _too_large(send, self.max_bytes)


class _BodyTooLarge(Exception):
    pass


async def _too_large(send: Send, limit: int) -> None:
    body = ErrorOut(error="too_large", message=f"request body exceeds {limit} bytes").model_dump_json(exclude_none=True)
    body = body.encode()
    await send(
        {
            "type": "http.response.start",
            "status": 413,
            "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())],
        }
    )
    await send({"type": "http.response.body", "body": body})


def create_app(
    settings: RegistrySettings, store: RegistryStore | None = None, worker: PublicationWorker | None = None
) -> FastAPI:
    store = store or RegistryStore(settings)
    store.keys.init()
    worker = worker or PublicationWorker(store, load_publisher(settings), settings)
    rechecks = DomainRechecker(store, settings, on_lapse=worker.notify)

    @asynccontextmanager
    async def lifespan(_app: FastAPI):
        worker.start()
        rechecks.start()
        try:
            yield
        finally:
            rechecks.stop()
            worker.stop()

    app = FastAPI(
        title="OpenFLAME registry",
        version="0.1.0",
        description="Organizations, domain proofs, node keys, services with leases, signed manifests, discovery.",
        lifespan=lifespan,
    )
    app.state.store, app.state.worker, app.state.settings = store, worker, settings
    app.state.rechecks = rechecks
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    app.state.org_buckets = Buckets(settings.rate_per_org, settings.burst_per_org)
    app.add_middleware(
        PerAddressLimit,
        buckets=Buckets(settings.rate_per_address, settings.burst_per_address),
        trusted_proxies=frozenset(settings.trusted_proxies),
    )

    @app.exception_handler(RegistryError)
    async def _registry_error(_r: Request, e: RegistryError) -> JSONResponse:
        body = ErrorOut(error=e.code, message=e.message).model_dump(exclude_none=True)
        return JSONResponse(body, status_code=e.status)

    @app.exception_handler(RateLimited)
    async def _rate_limited(_r: Request, e: RateLimited) -> JSONResponse:
        body = ErrorOut(error="rate_limited", message=f"too many requests from {e.what}; retry later")
        headers = {"Retry-After": str(max(1, math.ceil(e.retry_after_s)))}
        return JSONResponse(body.model_dump(exclude_none=True), status_code=429, headers=headers)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_r: Request, e: StarletteHTTPException) -> JSONResponse:
        # Starlette's own refusals (a JSON body that is not UTF-8, an unknown route or method) in the same
        # ErrorOut shape as every other error, not FastAPI's default {"detail": ...}.
        body = status_error(e.status_code, str(e.detail)).model_dump(exclude_none=True)
        return JSONResponse(body, status_code=e.status_code, headers=e.headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(_r: Request, e: RequestValidationError) -> JSONResponse:
        return JSONResponse(validation_error(list(e.errors())).model_dump(exclude_none=True), status_code=422)

    for router in ROUTERS:
        app.include_router(router)
    return app
