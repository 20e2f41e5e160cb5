"""Operations and the registry's self-description: /health and the well-known documents."""

from __future__ import annotations

from fastapi import APIRouter, Response

from openflame.protocol.api import RegistryInfo
from openflame.protocol.health import RegistryHealth

from .deps import Settings, Store, Worker

router = APIRouter()


@router.get("/health", tags=["operations"], response_model=RegistryHealth, response_model_exclude_unset=True)
def health(st: Store, w: Worker) -> RegistryHealth:
    """The publication worker's state and the registry's counts (``publication.dns``: only with a
    publisher that reports one)."""
    return RegistryHealth.model_validate({"status": "ok", "publication": w.status(), **st.counts()})


@router.get("/.well-known/openflame/registry.json", response_model=RegistryInfo, tags=["discovery"])
def registry_info(cfg: Settings) -> RegistryInfo:
    base = cfg.public_url.rstrip("/")
    return RegistryInfo(
        apex=cfg.apex,
        precision=cfg.precision,
        max_publish_cells=cfg.max_publish_cells,
        max_query_cells=cfg.max_query_cells,
        keys_url=f"{base}/.well-known/openflame/keys.json",
        discovery_url=f"{base}/v1/discover",
        manifest_url_template=f"{base}/v1/manifests/{{service_id}}",
        lease_seconds=cfg.lease_seconds,
        max_coverage_area_m2=cfg.max_coverage_area_m2,
    )


@router.get("/.well-known/openflame/keys.json", tags=["discovery"])
def keyset(response: Response, st: Store) -> dict:
    response.headers["Cache-Control"] = "public, max-age=300"
    return st.keys.keyset().to_dict()
