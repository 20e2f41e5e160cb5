"""What an organization or a node submits to a registry, and node-signed requests.

:class:`ServiceSpec` is the body of a service registration (by organization token or by the
node itself). A :class:`NodeRequest` is signed by the node's enrolled Ed25519 key, in the same
envelope shape as manifests: ``{"signed": <NodeRequest>, "signatures": [{"keyid", "sig"}]}``
over ``JCS(signed)``. It carries a timestamp and a nonce; a registry refuses a request whose
timestamp is outside its clock skew or whose (keyid, nonce) it has seen (replay).
"""

from __future__ import annotations

import re
import secrets
from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from typing import Any, Literal
from urllib.parse import urlsplit

from pydantic import Field, ValidationError, field_validator

from .dnssd import SERVICE_ID_RE
from .envelope import EnvelopeError, parse_envelope, sign_envelope
from .keys import PublicKey, SigningKey
from .manifest import (
    PLAIN_TEXT_PATTERN,
    AccessPolicy,
    Capabilities,
    Coverage,
    MapFrame,
    PrivacyPolicy,
    Timestamp,
    _Strict,
)
from .text import DisplayText
from .timefmt import format_time, parse_time

NODE_REQUEST_TYPE = "openflame/node-request"
#: Largest node request a registry accepts, in bytes.
MAX_NODE_REQUEST_BYTES = 128 * 1024
NONCE_RE = re.compile(r"^[A-Za-z0-9_-]{16,64}$")


class ServiceSpec(_Strict):
    """A service as its organization describes it; the registry adds identity, version and times."""

    service_id: str = Field(pattern=SERVICE_ID_RE.pattern)
    name: DisplayText = Field(min_length=1, max_length=200, pattern=PLAIN_TEXT_PATTERN)
    endpoint_url: str = Field(max_length=2000, description="base URL of the localization API")
    coverage: Coverage
    map: MapFrame
    capabilities: Capabilities
    access: AccessPolicy = AccessPolicy(mode="public")
    privacy: PrivacyPolicy = PrivacyPolicy()

    @field_validator("endpoint_url")
    @classmethod
    def _url(cls, v: str) -> str:
        p = urlsplit(v)
        if p.scheme not in ("https", "http") or not p.hostname:
            raise ValueError("endpoint_url must be an absolute http(s) URL")
        if p.query or p.fragment:
            raise ValueError("endpoint_url must not have a query or fragment")
        try:
            port = p.port  # raises on ":abc", ":-" and out-of-range ports
        except ValueError as e:
            raise ValueError(f"endpoint_url has an invalid port: {e}") from e
        if port == 0:
            raise ValueError("endpoint_url port must be 1-65535")
        return v

    @property
    def host(self) -> str:
        return (urlsplit(self.endpoint_url).hostname or "").lower()

    @property
    def port(self) -> int:
        p = urlsplit(self.endpoint_url)
        return p.port or (443 if p.scheme == "https" else 80)


class NodeRequest(_Strict):
    type: Literal["openflame/node-request"] = Field(NODE_REQUEST_TYPE, alias="_type")
    action: Literal["register", "renew", "deregister"]
    registry: str = Field(min_length=1, max_length=253, description="apex of the registry addressed")
    service_id: str = Field(pattern=SERVICE_ID_RE.pattern)
    timestamp: Timestamp
    nonce: str = Field(pattern=NONCE_RE.pattern)
    service: ServiceSpec | None = Field(default=None, description="required for 'register'")

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="json", by_alias=True, exclude_none=True)


class NodeRequestRejected(Exception):
    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason
        self.message = message


def sign_node_request(
    key: SigningKey,
    action: str,
    registry: str,
    service_id: str,
    service: ServiceSpec | None = None,
    now: datetime | None = None,
    nonce: str | None = None,
) -> bytes:
    """A signed node request document (canonical JSON bytes)."""
    req = NodeRequest(
        action=action,  # type: ignore[arg-type]
        registry=registry,
        service_id=service_id,
        timestamp=format_time(now or datetime.now(UTC)),
        nonce=nonce or secrets.token_urlsafe(18),
        service=service,
    )
    return sign_envelope(req.to_dict(), [key])


def verify_node_request(
    document: bytes,
    *,
    registry: str,
    lookup_key: Callable[[str], PublicKey | None],
    nonce_seen: Callable[[str, str, datetime], bool],
    now: datetime,
    skew: timedelta = timedelta(minutes=5),
) -> tuple[NodeRequest, str]:
    """Check a node request; returns it with the signing key id.

    ``lookup_key(keyid)`` gives the enrolled, unrevoked key or None. ``nonce_seen(keyid, nonce,
    timestamp)`` records the nonce and answers whether it was seen before; it is called only
    after the signature and timestamp check, so unauthenticated requests cannot fill the store.
    """
    if len(document) > MAX_NODE_REQUEST_BYTES:
        raise NodeRequestRejected("too_large", f"{len(document)} bytes exceeds {MAX_NODE_REQUEST_BYTES}")
    try:
        env = parse_envelope(document, max_signatures=1)
    except EnvelopeError as e:
        raise NodeRequestRejected("malformed", str(e)) from e
    (keyid, sig), = env.signatures
    key = lookup_key(keyid)
    if key is None:
        raise NodeRequestRejected("unknown_key", "the signing key is not enrolled with this registry (or revoked)")
    if not key.verify(sig, env.message):
        raise NodeRequestRejected("bad_signature", "signature does not verify with the enrolled key")
    try:
        req = NodeRequest.model_validate(env.signed)
    except ValidationError as e:
        err = e.errors()[0]
        raise NodeRequestRejected("invalid", f"{'.'.join(map(str, err['loc']))}: {err['msg']}") from e
    if req.registry.rstrip(".").lower() != registry.rstrip(".").lower():
        raise NodeRequestRejected("wrong_registry", f"request is addressed to {req.registry!r}")
    ts = parse_time(req.timestamp)
    if abs(ts - now) > skew:
        raise NodeRequestRejected("stale", f"timestamp {req.timestamp} is more than {skew} from the registry's clock")
    if req.action == "register" and req.service is None:
        raise NodeRequestRejected("invalid", "a 'register' request needs a 'service'")
    if req.service is not None and req.service.service_id != req.service_id:
        raise NodeRequestRejected("invalid", "service.service_id differs from service_id")
    if nonce_seen(keyid, req.nonce, ts):
        raise NodeRequestRejected("replay", "this request was seen before")
    return req, keyid
