"""The signed envelope shared by manifests and node requests (docs/protocol.md §7, §14).

``{"signed": <object>, "signatures": [{"keyid": <hex>, "sig": <128 lowercase hex>}, ...]}``;
each ``sig`` is an Ed25519 signature over ``JCS(signed)`` (RFC 8785), and the document itself is
``JCS(envelope)``. :func:`parse_envelope` is the one parser: manifests and node requests map
its :class:`EnvelopeError` to their own ``malformed`` reason.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from .canonical import CanonicalJSONError, canonical_bytes, strict_loads
from .keys import SigningKey

#: The most signatures one envelope may carry (a key rotation needs two; TUF-style thresholds a few).
MAX_SIGNATURES = 16


class EnvelopeError(ValueError):
    """The document is not a well-formed envelope; the message says what is wrong."""


@dataclass(frozen=True)
class Envelope:
    signed: dict[str, Any]
    signatures: list[tuple[str, bytes]]  # (keyid, signature bytes)
    message: bytes  # JCS(signed): what each signature signs


def sign_envelope(body: dict[str, Any], keys: list[SigningKey]) -> bytes:
    """The canonical envelope bytes for ``body`` signed by every key in ``keys``."""
    if not keys:
        raise ValueError("at least one signing key is needed")
    message = canonical_bytes(body)
    sigs = [{"keyid": k.keyid, "sig": k.sign(message).hex()} for k in keys]
    return canonical_bytes({"signed": body, "signatures": sigs})


def parse_envelope(document: bytes, *, max_signatures: int = MAX_SIGNATURES) -> Envelope:
    """Parse (strict JSON: no duplicate keys, no NaN) and check the envelope's shape."""
    try:
        env = strict_loads(document)
    except CanonicalJSONError as e:
        raise EnvelopeError(str(e)) from e
    if not isinstance(env, dict) or set(env) != {"signed", "signatures"}:
        raise EnvelopeError("envelope must be an object with exactly 'signed' and 'signatures'")
    signed, sigs = env["signed"], env["signatures"]
    if not isinstance(signed, dict):
        raise EnvelopeError("'signed' must be an object")
    if not isinstance(sigs, list) or not 1 <= len(sigs) <= max_signatures:
        raise EnvelopeError(f"'signatures' must be a list of 1 to {max_signatures} entries")
    out = []
    for s in sigs:
        if (
            not isinstance(s, dict)
            or set(s) != {"keyid", "sig"}
            or not all(isinstance(s[k], str) for k in s)
            or len(s["sig"]) != 128
            or not _is_lower_hex(s["sig"])
        ):
            raise EnvelopeError("each signature is {'keyid': hex, 'sig': 128 lowercase hex characters}")
        out.append((s["keyid"], bytes.fromhex(s["sig"])))
    try:
        message = canonical_bytes(signed)
    except CanonicalJSONError as e:
        raise EnvelopeError(str(e)) from e
    return Envelope(signed, out, message)


def _is_lower_hex(s: str) -> bool:
    try:
        bytes.fromhex(s)
    except ValueError:
        return False
    return s == s.lower()
