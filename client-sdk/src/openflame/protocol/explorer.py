"""What a registry's explorer page reads (docs/protocol.md §19): ``GET /v1/explorer/services``
(every live service with its coverage and published cells) and ``GET /v1/explorer/config`` (the
tile source). The registry builds them (``openflame.registry.store.explorer``); the page
(registry's explorer.ts) checks them with the TypeScript twin, explorer.ts. Unknown fields are
refused (tests/vectors/explorer_answers.json holds both languages to the same bodies).

``coverage``, ``building`` and ``levels`` are the service spec's, as registered
(protocol/registration.py, protocol/levels.py); the page draws them and groups by building.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from .nodeinfo import TileSource


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class ExplorerConfig(_Body):
    """``GET /v1/explorer/config``: what the page needs beyond /.well-known/openflame/registry.json."""

    tiles: TileSource


class ExplorerOrganization(_Body):
    slug: str
    name: str
    domain: str | None = Field(description="the organization's proven domain the service's host is under, if any")


class ExplorerService(_Body):
    """A live, published service as the explorer draws it."""

    service_id: str
    name: str
    organization: ExplorerOrganization
    coverage: dict[str, Any] | None = Field(description="the spec's coverage (GeoJSON geometry, floors, levels)")
    building: dict[str, Any] | None
    levels: list[dict[str, Any]] | None
    precision: int = Field(ge=1)
    cells: list[str] = Field(description="the published geohash cells, sorted")
    version: int = Field(ge=1)
    manifest_url: str
    manifest_sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    lease_expires_at: float
    host: str
    port: int = Field(ge=1, le=65535)


class ExplorerServices(_Body):
    """``GET /v1/explorer/services``: live services by service id; ``truncated``: more matched."""

    apex: str
    precision: int = Field(ge=1)
    truncated: bool
    services: list[ExplorerService]
