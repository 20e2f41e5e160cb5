"""The registry's HTTP API (FastAPI): the app, its body limit and its error handlers. The routes
are in :mod:`.routes`, one router per resource; the work is in :mod:`.store`."""

import logging
import math
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from starlette.middleware.cors import CORSMiddleware
from starlette.types import ASGIApp, Receive, Scope, Send

from openflame.protocol.api import ErrorOut
from openflame.server.asgi import (
    BodyLimit,
    SecurityHeaders,
    complete_openapi_with,
    install_error_handlers,
    openapi_rate_limited,
)

from .publication import PublicationWorker, load_publisher
from .ratelimit import Buckets, PerAddressLimit, RateLimited
from .rechecks import DomainRechecker
from .routes import ROUTERS
from .settings import RegistrySettings
from .store import RegistryError, RegistryStore

log = logging.getLogger("openflame.registry")


#: What a browser may read from any configured public origin: the data a client needs (§12, §15).
PUBLIC_READ_PREFIXES = ("/v1/manifests/", "/v1/discover", "/.well-known/openflame/")


class RegistryCORS:
    """CORS by route: the public reads (manifests, HTTP discovery, /.well-known) answer the
    ``cors_public_origins`` (default any), GET and HEAD only; every other route (writes, the
    organization and operator API) answers ``cors_write_origins`` (default none: a browser on
    another origin can neither read nor preflight them). Preflights are answered here."""

    def __init__(self, app: ASGIApp, public_origins: list[str], write_origins: list[str]) -> None:
        self.app = app
        self.public = CORSMiddleware(
            app, allow_origins=public_origins, allow_methods=["GET", "HEAD"], allow_headers=["accept", "if-none-match"],
            expose_headers=["etag", "cache-control"], max_age=86400,
        ) if public_origins else None  # fmt: skip
        self.write = CORSMiddleware(
            app, allow_origins=write_origins, allow_methods=["GET", "POST", "PUT", "DELETE"],
            allow_headers=["authorization", "content-type"], max_age=600,
        ) if write_origins else None  # fmt: skip

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        public = scope["path"].startswith(PUBLIC_READ_PREFIXES)
        handler = self.public if public else self.write
        if handler is not None:
            await handler(scope, receive, send)
        elif scope["method"] == "OPTIONS" and any(k == b"origin" for k, _ in scope.get("headers", [])):
            # A preflight no origin may pass: refused, with no CORS headers.
            body = ErrorOut(error="forbidden", message="no browser origin may call this route").model_dump_json()
            headers = [(b"content-type", b"application/json")]
            await send({"type": "http.response.start", "status": 403, "headers": headers})
            await send({"type": "http.response.body", "body": body.encode()})
        else:
            await self.app(scope, receive, send)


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
        # /docs and /redoc load Swagger UI and ReDoc from a public CDN: off unless the operator
        # turns them on (docs/security.md "API documentation pages"); /openapi.json stays.
        **({} if settings.api_docs else {"docs_url": None, "redoc_url": None}),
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
    app.add_middleware(
        RegistryCORS, public_origins=settings.cors_public_origins, write_origins=settings.cors_write_origins
    )
    app.add_middleware(SecurityHeaders)  # last: outermost, so every answer (a 429 too) gets its headers

    @app.exception_handler(RegistryError)
    async def _registry_error(_r: Request, e: RegistryError) -> JSONResponse:
        body = ErrorOut(error=e.code, message=e.message).model_dump(exclude_none=True)
        return JSONResponse(body, status_code=e.status)

    @app.exception_handler(RateLimited)
    async def _rate_limited(_r: Request, e: RateLimited) -> JSONResponse:
        body = ErrorOut(error="rate_limited", message=f"too many requests from {e.what}; retry later")
        headers = {"Retry-After": str(max(1, math.ceil(e.retry_after_s)))}
        return JSONResponse(body.model_dump(exclude_none=True), status_code=429, headers=headers)

    install_error_handlers(app)

    for router in ROUTERS:
        app.include_router(router)

    complete_openapi_with(app, openapi_rate_limited)
    return app
