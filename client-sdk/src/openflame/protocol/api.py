"""Bodies of the registry's HTTP API (docs/protocol.md §12-§15), and the one error body of every
OpenFLAME server (registry and node).

Every message that crosses a process boundary is a model here, used by both ends: the registry
answers with these; the client, the node's registrar and ``openflame org`` read them.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from .keys import PublicKey
from .manifest import PLAIN_TEXT_PATTERN
from .text import DisplayText


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid")


class OrgCreate(_In):
    slug: str = Field(min_length=1, max_length=63, examples=["cmu-robotics"])
    name: DisplayText = Field(min_length=1, max_length=200, pattern=PLAIN_TEXT_PATTERN)


class OrgOut(BaseModel):
    slug: str
    name: str
    created_at: float


class TokenCreate(_In):
    scopes: list[Literal["read", "write"]] = Field(default=["read", "write"], min_length=1)
    label: DisplayText = Field(default="", max_length=200, pattern=PLAIN_TEXT_PATTERN)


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
    status: Literal["pending", "verified", "lapsing", "lapsed"] = Field(
        description="lapsing: a recheck failed and the proof lapses at lapses_at; lapsed: services under it "
        "are no longer signed"
    )
    covers: Literal["domain and subdomains", "this host only"] = Field(
        "domain and subdomains", description="dns-01 proves the domain and names under it; http-01 the host only"
    )
    checked_at: float | None = None
    lapses_at: float | None = None
    challenge: dict[str, str] = Field(description="what to publish to prove control")


class NodeKeyCreate(_In):
    public_hex: str = Field(min_length=64, max_length=64, pattern=r"^[0-9a-fA-F]{64}$")
    label: DisplayText = Field(default="", max_length=200, pattern=PLAIN_TEXT_PATTERN)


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


class DiscoveryAnswer(BaseModel):
    """:class:`DiscoveryOut` as a client reads it: the rows are checked one by one, so one bad row
    drops one service, not the whole answer."""

    method: Literal["cells", "spatial"]
    precision: int
    query_cells: int
    truncated: bool = False
    services: list[Any]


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


class ErrorDetail(BaseModel):
    loc: list[str | int] = Field(description="where in the request: body, query, path, then field names")
    msg: str


class ErrorOut(BaseModel):
    """Every error answer of a registry or a node: a stable machine-readable ``error`` code and a
    ``message`` that says what was wrong; ``detail`` lists validation errors field by field."""

    error: str = Field(description="stable code, e.g. invalid, unauthorized, not_found, too_large")
    message: str
    detail: list[ErrorDetail] | None = None


#: The error code of a plain HTTP status, where the server has no more specific one.
STATUS_CODES: dict[int, str] = {
    400: "bad_request", 401: "unauthorized", 403: "forbidden", 404: "not_found", 405: "method_not_allowed",
    409: "conflict", 413: "too_large", 415: "unsupported_media_type", 422: "invalid", 429: "rate_limited",
    500: "internal", 503: "unavailable",
}  # fmt: skip


def status_error(status: int, message: str) -> ErrorOut:
    """The error body of a plain HTTP refusal (an unknown route, a method not allowed, ...)."""
    return ErrorOut(error=STATUS_CODES.get(status, "http_error"), message=message)


def validation_error(errors: list[dict[str, Any]]) -> ErrorOut:
    """The error body of a request that failed validation: the first error as the message (with
    where it was, the body prefix dropped), the first 20 as ``detail``."""
    first = errors[0] if errors else {"loc": (), "msg": "invalid request"}
    where = ".".join(str(p) for p in first.get("loc", ()) if p != "body")
    return ErrorOut(
        error="invalid",
        message=f"{where}: {first['msg']}" if where else str(first["msg"]),
        detail=[ErrorDetail(loc=list(x.get("loc", ())), msg=str(x.get("msg", ""))) for x in errors[:20]],
    )
