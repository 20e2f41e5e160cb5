"""The explorer page (docs/registry.md "Explorer"): ``/`` and its assets, and what it draws:
``GET /v1/explorer/services`` (every live service's coverage and published cells) and
``GET /v1/explorer/config`` (the tile source). Public, like the manifests and DNS they summarize;
off with ``explorer = false``."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query
from fastapi.responses import Response

from openflame.protocol.explorer import ExplorerConfig, ExplorerServices
from openflame.protocol.nodeinfo import TileSource
from openflame.server.webpages import assets_dir, content_security_policy, serve_page

from ..store import RegistryError
from .deps import ERRORS, Settings, Store

router = APIRouter(tags=["explorer"], responses=ERRORS)
MAX_EXPLORER_LIMIT = 5000


def _enabled(cfg: Any) -> None:
    if not cfg.explorer:
        raise RegistryError(404, "not_found", "the explorer is off on this registry (setting explorer)")


@router.get("/", include_in_schema=False)
def explorer_page(cfg: Settings) -> Response:
    _enabled(cfg)
    return serve_page(assets_dir("openflame.registry", cfg.explorer_assets_dir), "index.html", content_security_policy(
        cfg.explorer_tile_url))  # fmt: skip


@router.get("/explorer/{name}", include_in_schema=False)
def explorer_asset(name: str, cfg: Settings) -> Response:
    _enabled(cfg)
    return serve_page(assets_dir("openflame.registry", cfg.explorer_assets_dir), name, content_security_policy(
        cfg.explorer_tile_url))  # fmt: skip


@router.get("/v1/explorer/config", response_model=ExplorerConfig)
def explorer_config(cfg: Settings) -> ExplorerConfig:
    """What the page needs beyond /.well-known/openflame/registry.json: the tile source."""
    _enabled(cfg)
    return ExplorerConfig(tiles=TileSource(url=cfg.explorer_tile_url, attribution=cfg.explorer_tile_attribution))


@router.get("/v1/explorer/services", response_model=ExplorerServices)
def explorer_services(
    st: Store,
    cfg: Settings,
    bbox: Annotated[
        str | None, Query(description="min_lon,min_lat,max_lon,max_lat: services whose coverage box meets it")
    ] = None,
    limit: Annotated[int, Query(ge=1, le=MAX_EXPLORER_LIMIT)] = 1000,
) -> ExplorerServices:
    """Live services with their coverage (GeoJSON), name, organization, published cells and manifest
    digest, by service id; ``truncated`` says more matched."""
    _enabled(cfg)
    box = None
    if bbox is not None:
        try:
            box = tuple(float(x) for x in bbox.split(","))
        except ValueError:
            box = ()
        if len(box) != 4 or not (-180 <= box[0] <= box[2] <= 180 and -90 <= box[1] <= box[3] <= 90):
            raise RegistryError(422, "invalid", "bbox: min_lon,min_lat,max_lon,max_lat within [-180, 180] x [-90, 90]")
    services, truncated = st.explorer_services(limit, box)  # type: ignore[arg-type]
    return ExplorerServices(apex=cfg.apex, precision=cfg.precision, truncated=truncated, services=services)
