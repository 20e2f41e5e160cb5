"""The registry's HTTP API (FastAPI): the app, its body limit and its error handlers. The routes
are in :mod:`.routes`, one router per resource; the work is in :mod:`.store`."""

import logging
import math
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from openflame.protocol.api import ErrorOut
from openflame.protocol.asgi import BodyLimit, install_error_handlers

from .publication import PublicationWorker, load_publisher
from .ratelimit import Buckets, PerAddressLimit, RateLimited
from .rechecks import DomainRechecker
from .routes import ROUTERS
from .settings import RegistrySettings
from .store import RegistryError, RegistryStore

log = logging.getLogger("openflame.registry")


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

    install_error_handlers(app)

    for router in ROUTERS:
        app.include_router(router)
    return app
