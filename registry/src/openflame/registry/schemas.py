"""HTTP request and response bodies of the registry API (separate from the tables)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from openflame.protocol.keys import PublicKey
from openflame.protocol.manifest import PLAIN_TEXT_PATTERN


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid")


class OrgCreate(_In):
    slug: str = Field(min_length=1, max_length=63, examples=["cmu-robotics"])
    name: str = Field(min_length=1, max_length=200, pattern=PLAIN_TEXT_PATTERN)


class OrgOut(BaseModel):
    slug: str
    name: str
    created_at: float


class TokenCreate(_In):
    scopes: list[Literal["read", "write"]] = Field(default=["read", "write"], min_length=1)
    label: str = Field(default="", max_length=200, pattern=PLAIN_TEXT_PATTERN)


class TokenOut(BaseModel):
    token: str = Field(description="shown once; the registry keeps only its hash")
    token_id: str
    scopes: list[str]


class TokenInfo(BaseModel):
    token_id: str
    scopes: list[str]
    label: str
    created_at: float
    revoked: bool


class DomainCreate(_In):
    name: str = Field(min_length=1, max_length=253, examples=["cs.cmu.edu"])
    method: Literal["dns-01", "http-01"] = "dns-01"


class DomainOut(BaseModel):
    name: str
    method: str
    status: Literal["pending", "verified"]
    challenge: dict[str, str] = Field(description="what to publish to prove control")


class NodeKeyCreate(_In):
    public_hex: str = Field(min_length=64, max_length=64, pattern=r"^[0-9a-fA-F]{64}$")
    label: str = Field(default="", max_length=200, pattern=PLAIN_TEXT_PATTERN)


class NodeKeyOut(BaseModel):
    keyid: str
    public_hex: str
    label: str
    revoked: bool

    @classmethod
    def of(cls, public_hex: str, label: str, revoked: bool) -> NodeKeyOut:
        return cls(keyid=PublicKey(public_hex).keyid, public_hex=public_hex, label=label, revoked=revoked)


class ServiceOut(BaseModel):
    service_id: str
    organization: str
    version: int
    live: bool
    lease_expires_at: float
    manifest_url: str
    manifest_sha256: str | None
    host: str
    port: int
    precision: int
    cells: int
    area_m2: float
    spec: dict[str, Any]


class NodeRequestOut(BaseModel):
    action: str
    service: ServiceOut | None = None


class DiscoveredService(BaseModel):
    service_id: str
    organization: str
    manifest_url: str
    manifest_sha256: str | None
    manifest_version: int
    host: str
    port: int


class DiscoveryOut(BaseModel):
    method: Literal["cells", "spatial"] = Field(
        description="'cells': the DNS query cells (same answer as DNS); 'spatial': beyond the DNS bound"
    )
    precision: int
    query_cells: int
    truncated: bool = Field(
        False, description="more services matched than `limit`; the first `limit` by service id are listed"
    )
    services: list[DiscoveredService]


class RegistryInfo(BaseModel):
    apex: str
    precision: int
    max_publish_cells: int
    max_query_cells: int
    keys_url: str
    discovery_url: str
    manifest_url_template: str
    lease_seconds: int
    max_coverage_area_m2: float


class ErrorOut(BaseModel):
    error: str
    message: str
