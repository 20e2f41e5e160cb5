"""The registry's HTTP API (FastAPI). Routes are thin: the work is in :mod:`.store`."""

import logging
import time
from contextlib import asynccontextmanager
from datetime import UTC, datetime, timedelta
from typing import Annotated

from fastapi import Depends, FastAPI, Header, Query, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from openflame.protocol import covering
from openflame.protocol.keys import PublicKey
from openflame.protocol.registration import (
    MAX_NODE_REQUEST_BYTES,
    NodeRequestRejected,
    ServiceSpec,
    verify_node_request,
)

from . import challenges
from .publication import PublicationWorker, load_publisher
from .schemas import (
    DiscoveredService,
    DiscoveryOut,
    DomainCreate,
    DomainOut,
    ErrorOut,
    NodeKeyCreate,
    NodeKeyOut,
    NodeRequestOut,
    OrgCreate,
    OrgOut,
    RegistryInfo,
    ServiceOut,
    TokenCreate,
    TokenInfo,
    TokenOut,
)
from .settings import RegistrySettings
from .store import Principal, RegistryError, RegistryStore, ServiceView, hash_secret

log = logging.getLogger("openflame.registry")
#: HTTP discovery answers at most this many services per request (``limit``, default below).
MAX_DISCOVERY_LIMIT = 1000
DEFAULT_DISCOVERY_LIMIT = 200

ERRORS = {
    400: {"model": ErrorOut},
    401: {"model": ErrorOut},
    403: {"model": ErrorOut},
    404: {"model": ErrorOut},
    409: {"model": ErrorOut},
    413: {"model": ErrorOut},
    422: {"model": ErrorOut},
}
MANIFEST_HEADERS = {
    "ETag": {"description": "the manifest's SHA-256, quoted", "schema": {"type": "string"}},
    "Cache-Control": {"description": "public, max-age up to 300 s", "schema": {"type": "string"}},
}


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
    body = ErrorOut(error="too_large", message=f"request body exceeds {limit} bytes").model_dump_json().encode()
    await send(
        {
            "type": "http.response.start",
            "status": 413,
            "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())],
        }
    )
    await send({"type": "http.response.body", "body": body})


def _out(v: ServiceView) -> ServiceOut:
    return ServiceOut(**v.__dict__)


def create_app(
    settings: RegistrySettings, store: RegistryStore | None = None, worker: PublicationWorker | None = None
) -> FastAPI:
    store = store or RegistryStore(settings)
    store.keys.init()
    worker = worker or PublicationWorker(store, load_publisher(settings), settings)

    @asynccontextmanager
    async def lifespan(_app: FastAPI):
        worker.start()
        try:
            yield
        finally:
            worker.stop()

    app = FastAPI(
        title="OpenFLAME registry",
        version="0.1.0",
        description="Organizations, domain proofs, node keys, services with leases, signed manifests, discovery.",
        lifespan=lifespan,
    )
    app.state.store, app.state.worker, app.state.settings = store, worker, settings
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)

    @app.exception_handler(RegistryError)
    async def _registry_error(_r: Request, e: RegistryError) -> JSONResponse:
        return JSONResponse(ErrorOut(error=e.code, message=e.message).model_dump(), status_code=e.status)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_r: Request, e: StarletteHTTPException) -> JSONResponse:
        # Starlette's own refusals (a JSON body that is not UTF-8, an unknown route or method) in the same
        # ErrorOut shape as every other error, not FastAPI's default {"detail": ...}.
        code = {400: "bad_request", 404: "not_found", 405: "method_not_allowed"}.get(e.status_code, "http_error")
        return JSONResponse(
            ErrorOut(error=code, message=str(e.detail)).model_dump(), status_code=e.status_code, headers=e.headers
        )

    @app.exception_handler(RequestValidationError)
    async def _validation(_r: Request, e: RequestValidationError) -> JSONResponse:
        errs = e.errors()
        first = errs[0] if errs else {"loc": (), "msg": "invalid request"}
        where = ".".join(str(p) for p in first.get("loc", ()) if p != "body")
        msg = f"{where}: {first['msg']}" if where else first["msg"]
        return JSONResponse(
            {
                "error": "invalid",
                "message": msg,
                "detail": [{"loc": list(x.get("loc", ())), "msg": x.get("msg", "")} for x in errs[:20]],
            },
            status_code=422,
        )

    # ------------------------------------------------------------ auth

    def principal(authorization: Annotated[str | None, Header()] = None) -> Principal:
        if not authorization or not authorization.startswith("Bearer "):
            raise RegistryError(401, "unauthorized", "send 'Authorization: Bearer <token>'")
        token = authorization[7:].strip()
        p = store.authenticate(token)
        if p is None and settings.admin_token_hash and hash_secret(token) == settings.admin_token_hash:
            p = Principal("env", None, frozenset({"admin"}))
        if p is None:
            raise RegistryError(401, "unauthorized", "unknown or revoked token")
        return p

    def admin(p: Annotated[Principal, Depends(principal)]) -> Principal:
        if not p.is_admin:
            raise RegistryError(403, "forbidden", "this needs an operator token")
        return p

    def org_reader(p: Annotated[Principal, Depends(principal)]) -> Principal:
        if p.org_id is None or "read" not in p.scopes:
            raise RegistryError(403, "forbidden", "this needs an organization token with the 'read' scope")
        return p

    def org_writer(p: Annotated[Principal, Depends(principal)]) -> Principal:
        if p.org_id is None or "write" not in p.scopes:
            raise RegistryError(403, "forbidden", "this needs an organization token with the 'write' scope")
        return p

    Admin = Annotated[Principal, Depends(admin)]
    Reader = Annotated[Principal, Depends(org_reader)]
    Writer = Annotated[Principal, Depends(org_writer)]

    # ------------------------------------------------------------ health, well-known

    @app.get("/health", tags=["operations"])
    def health() -> dict:
        return {"status": "ok", "publication": worker.status(), **store.counts()}

    @app.get("/.well-known/openflame/registry.json", response_model=RegistryInfo, tags=["discovery"])
    def registry_info() -> RegistryInfo:
        base = settings.public_url.rstrip("/")
        return RegistryInfo(
            apex=settings.apex,
            precision=settings.precision,
            max_publish_cells=settings.max_publish_cells,
            max_query_cells=settings.max_query_cells,
            keys_url=f"{base}/.well-known/openflame/keys.json",
            discovery_url=f"{base}/v1/discover",
            manifest_url_template=f"{base}/v1/manifests/{{service_id}}",
            lease_seconds=settings.lease_seconds,
            max_coverage_area_m2=settings.max_coverage_area_m2,
        )

    @app.get("/.well-known/openflame/keys.json", tags=["discovery"])
    def keyset(response: Response) -> dict:
        response.headers["Cache-Control"] = "public, max-age=300"
        return store.keys.keyset().to_dict()

    # ------------------------------------------------------------ operator

    @app.post("/v1/admin/organizations", response_model=OrgOut, status_code=201, responses=ERRORS, tags=["operator"])
    def create_org(body: OrgCreate, _p: Admin) -> OrgOut:
        org = store.create_org(body.slug, body.name)
        return OrgOut(slug=org.slug, name=org.name, created_at=org.created_at)

    @app.get("/v1/admin/organizations", response_model=list[OrgOut], responses=ERRORS, tags=["operator"])
    def list_orgs(_p: Admin) -> list[OrgOut]:
        return [OrgOut(slug=o.slug, name=o.name, created_at=o.created_at) for o in store.list_orgs()]

    @app.post(
        "/v1/admin/organizations/{slug}/tokens",
        response_model=TokenOut,
        status_code=201,
        responses=ERRORS,
        tags=["operator"],
    )
    def admin_create_token(slug: str, body: TokenCreate, _p: Admin) -> TokenOut:
        org = store.org_by_slug(slug)
        token, token_id = store.create_token(org.id, set(body.scopes), body.label)
        return TokenOut(token=token, token_id=token_id, scopes=sorted(body.scopes))

    @app.delete("/v1/admin/tokens/{token_id}", status_code=204, responses=ERRORS, tags=["operator"])
    def admin_revoke_token(token_id: str, _p: Admin) -> Response:
        store.revoke_token(token_id, None)
        return Response(status_code=204)

    # ------------------------------------------------------------ organization: tokens, domains, keys

    @app.get("/v1/org/tokens", response_model=list[TokenInfo], responses=ERRORS, tags=["organization"])
    def list_tokens(p: Reader) -> list[TokenInfo]:
        return [
            TokenInfo(
                token_id=t.token_id,
                scopes=t.scopes.split(),
                label=t.label,
                created_at=t.created_at,
                revoked=t.revoked_at is not None,
            )
            for t in store.list_tokens(p.org_id)
        ]

    @app.post("/v1/org/tokens", response_model=TokenOut, status_code=201, responses=ERRORS, tags=["organization"])
    def create_token(body: TokenCreate, p: Writer) -> TokenOut:
        token, token_id = store.create_token(p.org_id, set(body.scopes), body.label)
        return TokenOut(token=token, token_id=token_id, scopes=sorted(body.scopes))

    @app.delete("/v1/org/tokens/{token_id}", status_code=204, responses=ERRORS, tags=["organization"])
    def revoke_token(token_id: str, p: Writer) -> Response:
        store.revoke_token(token_id, p.org_id)
        return Response(status_code=204)

    def _domain_out(d) -> DomainOut:
        if d.method == "dns-01":
            ch = {"type": "TXT", "name": challenges.dns_record_name(d.name), "value": d.token}
        else:
            ch = {"type": "http", "url": challenges.http_url(d.name, d.token, {}), "body": d.token}
        return DomainOut(name=d.name, method=d.method, status=d.status, challenge=ch)

    @app.post("/v1/org/domains", response_model=DomainOut, status_code=201, responses=ERRORS, tags=["organization"])
    def add_domain(body: DomainCreate, p: Writer) -> DomainOut:
        return _domain_out(store.add_domain(p.org_id, body.name, body.method))

    @app.post("/v1/org/domains/{name}/verify", response_model=DomainOut, responses=ERRORS, tags=["organization"])
    def verify_domain(name: str, p: Writer) -> DomainOut:
        d = store.verify_domain(p.org_id, name)
        worker.notify()  # services waiting on this domain may now sign
        return _domain_out(d)

    @app.get("/v1/org/domains", response_model=list[DomainOut], responses=ERRORS, tags=["organization"])
    def list_domains(p: Reader) -> list[DomainOut]:
        return [_domain_out(d) for d in store.list_domains(p.org_id)]

    @app.post("/v1/org/node-keys", response_model=NodeKeyOut, status_code=201, responses=ERRORS, tags=["organization"])
    def enroll_key(body: NodeKeyCreate, p: Writer) -> NodeKeyOut:
        store.enroll_key(p.org_id, body.public_hex, body.label)
        return NodeKeyOut.of(body.public_hex.lower(), body.label, False)

    @app.get("/v1/org/node-keys", response_model=list[NodeKeyOut], responses=ERRORS, tags=["organization"])
    def list_keys(p: Reader) -> list[NodeKeyOut]:
        return [NodeKeyOut.of(k.public_hex, k.label, k.revoked_at is not None) for k in store.list_keys(p.org_id)]

    @app.delete("/v1/org/node-keys/{keyid}", status_code=204, responses=ERRORS, tags=["organization"])
    def revoke_key(keyid: str, p: Writer) -> Response:
        store.revoke_key(p.org_id, keyid)
        return Response(status_code=204)

    # ------------------------------------------------------------ organization: services

    @app.put("/v1/org/services/{service_id}", response_model=ServiceOut, responses=ERRORS, tags=["services"])
    def put_service(
        service_id: str,
        spec: ServiceSpec,
        p: Writer,
        node_keyid: Annotated[str | None, Query(description="enrolled node key to bind")] = None,
    ) -> ServiceOut:
        if spec.service_id != service_id:
            raise RegistryError(422, "invalid", "service_id in the path and the body differ")
        v = store.register_service(p.org_id, spec, node_keyid=node_keyid)
        worker.notify()
        return _out(v)

    @app.get("/v1/org/services", response_model=list[ServiceOut], responses=ERRORS, tags=["services"])
    def list_services(p: Reader) -> list[ServiceOut]:
        return [_out(v) for v in store.list_services(p.org_id)]

    @app.get("/v1/org/services/{service_id}", response_model=ServiceOut, responses=ERRORS, tags=["services"])
    def get_service(service_id: str, p: Reader) -> ServiceOut:
        return _out(store.get_service(p.org_id, service_id))

    @app.post("/v1/org/services/{service_id}/renew", response_model=ServiceOut, responses=ERRORS, tags=["services"])
    def renew_service(service_id: str, p: Writer) -> ServiceOut:
        v = store.renew(p.org_id, service_id)
        worker.notify()
        return _out(v)

    @app.delete("/v1/org/services/{service_id}", status_code=204, responses=ERRORS, tags=["services"])
    def delete_service(service_id: str, p: Writer) -> Response:
        store.deregister(p.org_id, service_id)
        worker.notify()
        return Response(status_code=204)

    # ------------------------------------------------------------ nodes (signed requests)

    @app.post(
        "/v1/nodes/requests",
        response_model=NodeRequestOut,
        responses=ERRORS,
        tags=["nodes"],
        openapi_extra={
            "requestBody": {
                "required": True,
                "content": {
                    "application/json": {
                        "schema": {"type": "object", "description": "a signed node request envelope (docs/protocol.md)"}
                    }
                },
            }
        },
    )
    async def node_request(request: Request) -> NodeRequestOut:
        body = await request.body()
        if len(body) > MAX_NODE_REQUEST_BYTES:
            raise RegistryError(413, "too_large", f"node request exceeds {MAX_NODE_REQUEST_BYTES} bytes")

        def lookup(keyid: str):
            nk = store.node_key(keyid)
            return None if nk is None else PublicKey(nk.public_hex)

        try:
            req, keyid = verify_node_request(
                body,
                registry=settings.apex,
                lookup_key=lookup,
                nonce_seen=store.nonce_seen,
                now=datetime.now(UTC),
                skew=timedelta(seconds=settings.clock_skew_seconds),
            )
        except NodeRequestRejected as e:
            status = 401 if e.reason in ("unknown_key", "bad_signature", "stale", "replay") else 422
            status = 413 if e.reason == "too_large" else status
            raise RegistryError(status, e.reason, e.message) from e
        nk = store.node_key(keyid)
        if req.action == "register":
            assert req.service is not None
            v = store.register_service(nk.org_id, req.service, via_node_key_id=nk.id)
        elif req.action == "renew":
            v = store.renew(nk.org_id, req.service_id)
        else:
            store.deregister(nk.org_id, req.service_id)
            v = None
        worker.notify()
        return NodeRequestOut(action=req.action, service=_out(v) if v else None)

    # ------------------------------------------------------------ manifests and discovery

    @app.get(
        "/v1/manifests/{service_id}",
        responses={
            200: {"content": {"application/json": {}}, "headers": MANIFEST_HEADERS},
            304: {
                "description": "Not Modified: the If-None-Match ETag is the current manifest's",
                "headers": MANIFEST_HEADERS,
            },
            **ERRORS,
        },
        tags=["discovery"],
    )
    def get_manifest(service_id: str, if_none_match: Annotated[str | None, Header()] = None) -> Response:
        m = store.manifest(service_id)
        if m is None:
            raise RegistryError(404, "not_found", f"no live service {service_id!r}")
        doc, sha, expires_at = m
        etag = f'"{sha}"'
        max_age = int(max(0, min(300, expires_at - time.time())))
        headers = {"ETag": etag, "Cache-Control": f"public, max-age={max_age}"}
        if if_none_match and etag in [t.strip() for t in if_none_match.split(",")]:
            return Response(status_code=304, headers=headers)
        return Response(doc, media_type="application/json", headers=headers)

    @app.get("/v1/discover", response_model=DiscoveryOut, responses=ERRORS, tags=["discovery"])
    def discover(
        lat: Annotated[float, Query(ge=-90, le=90)],
        lon: Annotated[float, Query(ge=-180, le=180)],
        radius: Annotated[float, Query(ge=0, le=100_000, description="accuracy radius, metres")] = 30.0,
        limit: Annotated[
            int, Query(ge=1, le=MAX_DISCOVERY_LIMIT, description="most services returned (by service id)")
        ] = DEFAULT_DISCOVERY_LIMIT,
    ) -> DiscoveryOut:
        try:
            plan = covering.query_cells(lat, lon, radius, settings.precision, settings.max_query_cells)
            views, method, n = store.discover_cells(plan.all_cells, limit), "cells", len(plan)
        except covering.QueryTooLarge:
            views, method, n = store.discover_near(lat, lon, radius, limit), "spatial", 0
        truncated = len(views) > limit
        views = views[:limit]
        return DiscoveryOut(
            method=method,
            precision=settings.precision,
            query_cells=n,
            truncated=truncated,
            services=[
                DiscoveredService(
                    service_id=v.service_id,
                    organization=v.organization,
                    manifest_url=v.manifest_url,
                    manifest_sha256=v.manifest_sha256,
                    manifest_version=v.version,
                    host=v.host,
                    port=v.port,
                )
                for v in views
            ],
        )

    return app
