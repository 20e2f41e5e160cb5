"""Access tokens for token-mode services (protocol section 16): JWTs signed with Ed25519.

An organization's token issuer signs a JWT (RFC 7519, JWS compact form) with ``alg`` =
``EdDSA`` (RFC 8037) and optionally ``kid`` = the §7 key id of its key. Claims: ``aud`` = the
service id (a string, or a list that contains it; required), ``exp`` (required), ``iss`` (the
issuer, compared when the node is configured with one), and optional ``iat``, ``nbf``, ``sub``,
``scope``. A client sends ``Authorization: Bearer <token>``; a node verifies it with the issuer
public keys it is configured with, before doing any work, and answers 401 otherwise.

Needs PyJWT (MIT), imported on first use so that the rest of openflame.protocol does not.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from datetime import datetime
from typing import Any

from .keys import PublicKey, SigningKey

ALGORITHM = "EdDSA"
#: Longest accepted token, in bytes (a token is a header field; this bounds the work per request).
MAX_TOKEN_BYTES = 8192
DEFAULT_LEEWAY_S = 30
#: The longest a token may live (``exp`` − ``iat``, or ``exp`` − now without ``iat``): a day.
DEFAULT_MAX_LIFETIME_S = 86400


class AccessDenied(Exception):
    """A request without a valid token. ``reason`` is one of: missing, malformed, bad_signature,
    unknown_key, expired, too_long, not_yet_valid, wrong_audience, wrong_issuer."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason
        self.message = message


def _jwt():
    try:
        import jwt
    except ImportError as e:  # pragma: no cover - a packaging error, not input
        raise RuntimeError("access tokens need PyJWT: pip install 'PyJWT>=2.8'") from e
    return jwt


def _crypto_public(key: PublicKey):
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    return Ed25519PublicKey.from_public_bytes(bytes.fromhex(key.public_hex))


def issue_token(
    key: SigningKey,
    service_id: str | list[str],
    *,
    issuer: str,
    ttl_s: float = 3600,
    now: datetime | float | None = None,
    subject: str | None = None,
    scope: str | None = None,
    include_kid: bool = True,
) -> str:
    """A signed access token for ``service_id`` valid for ``ttl_s`` seconds from ``now``."""
    jwt = _jwt()
    t = now.timestamp() if isinstance(now, datetime) else (time.time() if now is None else float(now))
    claims: dict[str, Any] = {"aud": service_id, "exp": int(t + ttl_s), "iat": int(t), "iss": issuer}
    if subject is not None:
        claims["sub"] = subject
    if scope is not None:
        claims["scope"] = scope
    headers = {"kid": key.keyid} if include_kid else None
    return jwt.encode(claims, key._key, algorithm=ALGORITHM, headers=headers)  # our own key class


def bearer_token(authorization: str | None) -> str:
    """The token of an ``Authorization: Bearer <token>`` header value."""
    if not authorization:
        raise AccessDenied("missing", "this service needs an access token: send 'Authorization: Bearer <token>'")
    scheme, _, token = authorization.strip().partition(" ")
    token = token.strip()
    if scheme.lower() != "bearer" or not token or " " in token:
        raise AccessDenied("malformed", "the Authorization header must be 'Bearer <token>'")
    return token


def verify_token(
    token: str,
    keys: Iterable[PublicKey],
    *,
    audience: str,
    issuer: str | None = None,
    now: datetime | float | None = None,
    leeway_s: float = DEFAULT_LEEWAY_S,
    max_lifetime_s: float | None = DEFAULT_MAX_LIFETIME_S,
) -> dict[str, Any]:
    """The token's claims when it is valid for ``audience``; :class:`AccessDenied` otherwise.

    A token that lives longer than ``max_lifetime_s`` (from its ``iat``, or from now when it has
    none) is refused as ``too_long``: a leaked 100-year token must not stay a key for a century.

    Only ``EdDSA`` is accepted (never ``none`` or an HMAC with a public key as secret); with a
    ``kid`` only the key of that id is tried, else each configured key.
    """
    jwt = _jwt()
    keys = list(keys)
    if len(token.encode()) > MAX_TOKEN_BYTES:
        raise AccessDenied("malformed", f"token longer than {MAX_TOKEN_BYTES} bytes")
    try:
        header = jwt.get_unverified_header(token)
    except jwt.PyJWTError as e:
        raise AccessDenied("malformed", f"not a JWT: {e}") from None
    if header.get("alg") != ALGORITHM:
        raise AccessDenied("malformed", f"token algorithm {header.get('alg')!r}; only {ALGORITHM!r} is accepted")
    kid = header.get("kid")
    candidates = [k for k in keys if kid is None or k.keyid == kid]
    if not candidates:
        raise AccessDenied("unknown_key", "the token is signed by a key this service does not trust")
    t = now.timestamp() if isinstance(now, datetime) else (time.time() if now is None else float(now))
    last: Exception | None = None
    for k in candidates:
        try:
            # Time claims are checked below against our clock (``now`` is injectable for tests).
            claims = jwt.decode(
                token,
                _crypto_public(k),
                algorithms=[ALGORITHM],
                options={"verify_exp": False, "verify_nbf": False, "verify_iat": False, "verify_aud": False},
            )
            break
        except jwt.InvalidSignatureError as e:
            last = e
        except jwt.PyJWTError as e:
            raise AccessDenied("malformed", f"token cannot be decoded: {e}") from None
    else:
        raise AccessDenied("bad_signature", f"the token's signature does not verify ({last})")
    exp = claims.get("exp")
    if not isinstance(exp, int | float) or isinstance(exp, bool):
        raise AccessDenied("malformed", "the token has no numeric 'exp' claim")
    if t > exp + leeway_s:
        raise AccessDenied("expired", f"the token expired at {int(exp)} (now {int(t)})")
    if max_lifetime_s is not None:
        iat = claims.get("iat")
        start = float(iat) if isinstance(iat, int | float) and not isinstance(iat, bool) else t
        lifetime = exp - min(start, t)
        if lifetime > max_lifetime_s + leeway_s:
            limit = int(max_lifetime_s)
            raise AccessDenied("too_long", f"the token lives {int(lifetime)} s, more than this service's {limit} s")
    nbf = claims.get("nbf")
    if isinstance(nbf, int | float) and t < nbf - leeway_s:
        raise AccessDenied("not_yet_valid", f"the token is valid from {int(nbf)}")
    aud = claims.get("aud")
    auds = aud if isinstance(aud, list) else [aud]
    if audience not in auds:
        raise AccessDenied("wrong_audience", f"the token is for {aud!r}, not for service {audience!r}")
    if issuer is not None and claims.get("iss") != issuer:
        raise AccessDenied("wrong_issuer", f"the token's issuer {claims.get('iss')!r} is not {issuer!r}")
    return claims
