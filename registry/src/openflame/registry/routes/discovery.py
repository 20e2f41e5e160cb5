"""What clients read: signed manifests (with ETags) and HTTP discovery (docs/protocol.md §15)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Header, Query, Response

from openflame.protocol import covering
from openflame.protocol.api import DiscoveredService, DiscoveryOut

from ..store import RegistryError
from .deps import ERRORS, Settings, Store

router = APIRouter(tags=["discovery"], responses=ERRORS)
#: HTTP discovery answers at most this many services per request (``limit``, default below).
MAX_DISCOVERY_LIMIT = 1000
DEFAULT_DISCOVERY_LIMIT = 200
MANIFEST_HEADERS = {
    "ETag": {"description": "the manifest's SHA-256, quoted", "schema": {"type": "string"}},
    "Cache-Control": {"description": "public, max-age up to 300 s", "schema": {"type": "string"}},
}


@router.get(
    "/v1/manifests/{service_id}",
    responses={
        200: {"content": {"application/json": {}}, "headers": MANIFEST_HEADERS},
        304: {
            "description": "Not Modified: the If-None-Match ETag is the current manifest's",
            "headers": MANIFEST_HEADERS,
        },
    },
)
def get_manifest(service_id: str, st: Store, if_none_match: Annotated[str | None, Header()] = None) -> Response:
    m = st.manifest(service_id)
    if m is None:
        raise RegistryError(404, "not_found", f"no live service {service_id!r}")
    doc, sha, expires_at = m
    etag = f'"{sha}"'
    max_age = int(max(0, min(300, expires_at - st.clock())))
    headers = {"ETag": etag, "Cache-Control": f"public, max-age={max_age}"}
    if if_none_match and etag in [t.strip() for t in if_none_match.split(",")]:
        return Response(status_code=304, headers=headers)
    return Response(doc, media_type="application/json", headers=headers)


@router.get("/v1/discover", response_model=DiscoveryOut)
def discover(
    st: Store,
    cfg: Settings,
    lat: Annotated[float, Query(ge=-90, le=90)],
    lon: Annotated[float, Query(ge=-180, le=180)],
    radius: Annotated[float, Query(ge=0, le=100_000, description="accuracy radius, metres")] = 30.0,
    limit: Annotated[
        int, Query(ge=1, le=MAX_DISCOVERY_LIMIT, description="most services returned (by service id)")
    ] = DEFAULT_DISCOVERY_LIMIT,
) -> DiscoveryOut:
    try:
        plan = covering.query_cells(lat, lon, radius, cfg.precision, cfg.max_query_cells)
        views, method, n = st.discover_cells(plan.all_cells, limit), "cells", len(plan)
    except covering.QueryTooLarge:
        views, method, n = st.discover_near(lat, lon, radius, limit), "spatial", 0
    truncated = len(views) > limit
    return DiscoveryOut(
        method=method,
        precision=cfg.precision,
        query_cells=n,
        truncated=truncated,
        services=[
            DiscoveredService(
                service_id=v.service_id, organization=v.organization, manifest_url=v.manifest_url,
                manifest_sha256=v.manifest_sha256, manifest_version=v.version, host=v.host, port=v.port,
            )
            for v in views[:limit]
        ],
    )
