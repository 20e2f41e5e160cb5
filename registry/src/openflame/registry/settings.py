"""Registry configuration: one typed object (:class:`openflame.server.settings.PartSettings`).

Precedence: explicit arguments > ``OPENFLAME_REGISTRY_*`` environment variables > the settings
file (``--config`` or ``$OPENFLAME_REGISTRY_CONFIG``; TOML table ``[registry]`` or JSON) >
defaults. Paths are relative to the working directory. Every setting: docs/registry.md#settings.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from openflame.common import plugins
from openflame.protocol import covering
from openflame.server.settings import PartSettings

BUILTIN_PUBLISHERS = ("json", "none")


class RegistrySettings(PartSettings):
    model_config = SettingsConfigDict(env_prefix="OPENFLAME_REGISTRY_", extra="forbid", env_nested_delimiter="__")
    file_table: ClassVar[str] = "registry"
    docs: ClassVar[str] = "docs/registry.md#settings"

    data_dir: Path = Field(Path("registry-data"), description="keys, the SQLite file and published snapshots")
    database_url: str | None = Field(
        None, description="SQLAlchemy URL; default sqlite:///<data_dir>/registry.db. PostGIS: postgresql+pg8000://..."
    )
    apex: str = Field("vps.example.org", description="DNS apex the registry publishes under")
    public_url: str = Field("http://127.0.0.1:8700", description="base URL clients reach this registry at")
    host: str = Field("127.0.0.1", description="address `registry serve` listens on")
    port: int = Field(8700, ge=1, le=65535, description="port `registry serve` listens on")
    precision: int = Field(
        covering.DEFAULT_PRECISION, ge=1, le=12, description="publication precision P (geohash characters)"
    )
    max_publish_cells: int = Field(
        covering.DEFAULT_MAX_PUBLISH_CELLS, ge=32, description="cap on one service's cells; coarser cells beyond"
    )
    max_query_cells: int = Field(covering.DEFAULT_MAX_QUERY_CELLS, ge=1, description="cap on a client's query cells")
    max_coverage_area_m2: float = Field(1_000_000.0, gt=0, description="area cap for one service's coverage")
    lease_seconds: int = Field(300, ge=10, description="how long a registration or renewal keeps a service live")
    manifest_ttl_seconds: int = Field(86_400, ge=60, description="manifest validity (expires - issued)")
    manifest_refresh_seconds: int = Field(3_600, ge=10, description="re-sign manifests this long before expiry")
    key_overlap_seconds: int = Field(7 * 86_400, ge=0, description="a rotated-out key stays trusted this long")
    clock_skew_seconds: int = Field(300, ge=0, description="node requests' timestamps may be this far off")
    max_body_bytes: int = Field(1_048_576, ge=1024, description="largest request body accepted")
    publisher: str = Field(
        "json", description="publisher plug-in: 'json', 'none', or an openflame.publishers entry ('dns': openflame-dns)"
    )
    publisher_options: dict[str, Any] = Field(default_factory=dict, description="the publisher's own options")
    debounce_seconds: float = Field(0.5, ge=0.0, description="wait this long after a change before publishing")
    sweep_seconds: float = Field(5.0, gt=0.0, description="how often lapsed leases and stale manifests are checked")
    poll_seconds: float = Field(
        0.5, gt=0.0, description="how often the publishing process looks for changes made by other registry processes"
    )
    publisher_lease_seconds: float = Field(
        15.0,
        ge=1.0,
        description="with several registry processes on one database: a standby takes over publication "
        "within this long after the publishing process dies or hangs",
    )
    challenge_resolvers: list[str] = Field(
        default_factory=list, description="DNS resolvers ('ip' or 'ip:port') for dns-01 checks; empty = system"
    )
    challenge_http_overrides: dict[str, str] = Field(
        default_factory=dict, description="domain -> base URL for http-01 checks (tests, private networks)"
    )
    admin_token_hash: str | None = Field(None, description="SHA-256 of an operator token given by environment")
    cors_public_origins: list[str] = Field(
        default_factory=lambda: ["*"],
        description="browser origins that may read manifests, discovery and /.well-known ('*' = any; [] = none)",
    )
    cors_write_origins: list[str] = Field(
        default_factory=list,
        description="browser origins that may call the rest of the API (writes, org and admin routes); default none",
    )
    rate_per_address: float = Field(
        20.0, ge=0, description="requests a second one client address may make (0: no limit); HTTP 429 beyond"
    )
    burst_per_address: float = Field(60.0, ge=1, description="requests one address may make at once")
    rate_per_org: float = Field(10.0, ge=0, description="authenticated requests a second per organization (0: none)")
    burst_per_org: float = Field(30.0, ge=1, description="authenticated requests one organization may make at once")
    trusted_proxies: list[str] = Field(
        default_factory=list, description="peers whose X-Forwarded-For names the client (a reverse proxy)"
    )
    max_services_per_org: int = Field(1000, ge=1, description="services one organization may register")
    domain_recheck_seconds: float = Field(
        7 * 86_400, gt=0, description="proven domains are checked again this often (the proof lapses when it fails)"
    )
    domain_grace_seconds: float = Field(
        3 * 86_400, ge=0, description="a failing proof stays valid this long ('lapsing') before it lapses"
    )
    api_docs: bool = Field(
        False,
        description="serve /docs and /redoc (Swagger UI and ReDoc, whose scripts come from a public CDN); "
        "/openapi.json is always served",
    )
    explorer: bool = Field(True, description="serve the explorer page at / and GET /v1/explorer/services")
    explorer_tile_url: str | None = Field(
        None,
        pattern=r"^https?://[^\s]+$",
        description="map tile URL template ({z}/{x}/{y}) for the explorer; none: polygons on a plain background",
    )
    explorer_tile_attribution: str = Field("", max_length=300, description="attribution shown with the tiles")
    explorer_assets_dir: Path | None = Field(
        None, description="a folder with the built pages in registry/; default $OPENFLAME_WEB_DIR, else the package's",
    )

    @field_validator("apex")
    @classmethod
    def _apex(cls, v: str) -> str:
        from openflame.protocol.geocell import validate_apex

        return validate_apex(v)

    @field_validator("cors_public_origins", "cors_write_origins")
    @classmethod
    def _origins(cls, v: list[str]) -> list[str]:
        for o in v:
            if o != "*" and (not o.startswith(("https://", "http://")) or o.rstrip("/").count("/") != 2):
                raise ValueError(f"origin {o!r} must be '*' or scheme://host[:port], e.g. https://app.example")
        return [o.rstrip("/") for o in v]

    @field_validator("publisher")
    @classmethod
    def _publisher(cls, v: str) -> str:
        known = [*BUILTIN_PUBLISHERS, *plugins.names({}, "openflame.publishers")]
        if v not in known:
            raise ValueError(f"unknown publisher {v!r}; installed: {', '.join(known)}")
        return v

    @property
    def db_url(self) -> str:
        return self.database_url or f"sqlite:///{(self.data_dir / 'registry.db').resolve()}"

    @property
    def key_dir(self) -> Path:
        return self.data_dir / "keys"
