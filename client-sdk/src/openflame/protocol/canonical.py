"""Canonical JSON (RFC 8785, JCS) and strict parsing.

Signatures are computed over the JCS bytes of a JSON value. Canonicalization is done by the
``rfc8785`` package (Trail of Bits, Apache-2.0), a maintained pure-Python implementation.
Parsing is strict: duplicate object keys and the non-JSON constants NaN/Infinity are errors,
so that two parsers cannot read two different values out of one signed document.
"""

from __future__ import annotations

import json
from typing import Any

import rfc8785


class CanonicalJSONError(ValueError):
    """A value cannot be canonicalized, or bytes are not strict JSON."""


def canonical_bytes(value: Any) -> bytes:
    """The RFC 8785 canonical form of a JSON value (UTF-8 bytes)."""
    try:
        return rfc8785.dumps(value)
    except (rfc8785.CanonicalizationError, TypeError, ValueError) as e:
        raise CanonicalJSONError(f"value cannot be canonicalized: {e}") from e


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise CanonicalJSONError(f"duplicate object key {k!r}")
        out[k] = v
    return out


def _no_constants(name: str) -> Any:
    raise CanonicalJSONError(f"{name} is not JSON")


def strict_loads(raw: bytes | str) -> Any:
    """Parse JSON, refusing duplicate keys, NaN and Infinity, and non-UTF-8 bytes."""
    if isinstance(raw, bytes):
        try:
            raw = raw.decode("utf-8")
        except UnicodeDecodeError as e:
            raise CanonicalJSONError(f"not UTF-8: {e}") from e
    try:
        return json.loads(raw, object_pairs_hook=_no_duplicates, parse_constant=_no_constants)
    except json.JSONDecodeError as e:
        raise CanonicalJSONError(f"not JSON: {e}") from e
    except RecursionError:  # '[' * 50000: deeper than the parser's stack, never a real document
        raise CanonicalJSONError("not JSON: nested too deeply") from None
