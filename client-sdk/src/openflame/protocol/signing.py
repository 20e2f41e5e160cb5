"""Signing and verifying manifest envelopes.

Envelope: ``{"signed": <ServiceManifest>, "signatures": [{"keyid", "sig"}]}``; each ``sig``
is the hex Ed25519 signature over ``JCS(signed)``. The document a registry serves is
``JCS(envelope)``; its SHA-256 (hex) is what DNS carries in the ``sha256`` TXT key, and the
client hashes the exact bytes it received.

:class:`ManifestVerifier` rejects, each with its own :class:`ManifestRejected` reason:
``too_large``, ``digest_mismatch``, ``malformed``, ``untrusted_key``, ``bad_signature``,
``invalid``, ``wrong_service``, ``wrong_registry``, ``not_yet_valid``, ``expired``,
``rollback``.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Protocol

from pydantic import ValidationError

from .envelope import EnvelopeError, parse_envelope, sign_envelope
from .keys import KeySet, SigningKey
from .manifest import MAX_MANIFEST_BYTES, ServiceManifest
from .timefmt import parse_time

#: Clock skew tolerated between a registry and a client when checking issued/expires.
DEFAULT_CLOCK_SKEW = timedelta(minutes=5)


class ManifestRejected(Exception):
    """A manifest failed verification. ``reason`` is a stable machine-readable code."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason
        self.message = message


def manifest_digest(document: bytes) -> str:
    """Hex SHA-256 of a served manifest document: the value of the DNS TXT ``sha256`` key."""
    return hashlib.sha256(document).hexdigest()


def sign_manifest(manifest: ServiceManifest, keys: list[SigningKey]) -> bytes:
    """The canonical envelope bytes for ``manifest`` signed by every key in ``keys``."""
    return sign_envelope(manifest.to_dict(), keys)


class VersionStore(Protocol):
    """Remembers the newest manifest seen per service, to refuse rollback."""

    def get(self, service_id: str) -> tuple[int, str] | None: ...

    def put(self, service_id: str, version: int, digest: str) -> None: ...


class MemoryVersionStore:
    def __init__(self) -> None:
        self._seen: dict[str, tuple[int, str]] = {}

    def get(self, service_id: str) -> tuple[int, str] | None:
        return self._seen.get(service_id)

    def put(self, service_id: str, version: int, digest: str) -> None:
        self._seen[service_id] = (version, digest)


@dataclass
class VerifiedManifest:
    manifest: ServiceManifest
    digest: str
    keyids: list[str]


class ManifestVerifier:
    """Verifies manifest documents against pinned registry keys."""

    def __init__(
        self,
        trusted: KeySet,
        *,
        registry: str | None = None,
        max_bytes: int = MAX_MANIFEST_BYTES,
        versions: VersionStore | None = None,
        clock: Callable[[], datetime] = lambda: datetime.now(UTC),
        clock_skew: timedelta = DEFAULT_CLOCK_SKEW,
    ) -> None:
        self.trusted = trusted
        self.registry = registry.rstrip(".").lower() if registry else None
        self.max_bytes = max_bytes
        self.versions = versions if versions is not None else MemoryVersionStore()
        self.clock = clock
        self.clock_skew = clock_skew

    def verify(
        self,
        document: bytes,
        *,
        expected_sha256: str | None = None,
        expected_service_id: str | None = None,
    ) -> VerifiedManifest:
        if len(document) > self.max_bytes:
            raise ManifestRejected("too_large", f"{len(document)} bytes exceeds the {self.max_bytes}-byte limit")
        digest = manifest_digest(document)
        if expected_sha256 is not None and digest != expected_sha256.lower():
            raise ManifestRejected("digest_mismatch", f"document SHA-256 {digest} differs from DNS {expected_sha256}")
        try:
            env = parse_envelope(document)
        except EnvelopeError as e:
            raise ManifestRejected("malformed", str(e)) from e
        now = self.clock()
        good = self._check_signatures(env.message, env.signatures, now)
        try:
            manifest = ServiceManifest.from_dict(env.signed)
        except ValidationError as e:
            raise ManifestRejected("invalid", _first_error(e)) from e
        if expected_service_id is not None and manifest.service_id != expected_service_id:
            raise ManifestRejected(
                "wrong_service", f"manifest is for {manifest.service_id!r}, DNS named {expected_service_id!r}"
            )
        if self.registry is not None and manifest.registry != self.registry:
            raise ManifestRejected("wrong_registry", f"manifest is from {manifest.registry!r}, not {self.registry!r}")
        if parse_time(manifest.issued) > now + self.clock_skew:
            raise ManifestRejected("not_yet_valid", f"issued {manifest.issued} is in the future")
        if parse_time(manifest.expires) <= now - self.clock_skew:
            raise ManifestRejected("expired", f"expired at {manifest.expires}")
        seen = self.versions.get(manifest.service_id)
        if seen is not None:
            last_version, last_digest = seen
            if manifest.version < last_version:
                raise ManifestRejected(
                    "rollback", f"version {manifest.version} is older than {last_version} seen before"
                )
            if manifest.version == last_version and digest != last_digest:
                raise ManifestRejected("rollback", f"version {manifest.version} seen before with other content")
        self.versions.put(manifest.service_id, manifest.version, digest)
        return VerifiedManifest(manifest, digest, good)

    def _check_signatures(self, message: bytes, sigs: list[tuple[str, bytes]], now: datetime) -> list[str]:
        good: list[str] = []
        trusted_seen = False
        for keyid, sig in sigs:
            tk = self.trusted.keys.get(keyid)
            if tk is None or keyid in good:
                continue
            if tk.expires is not None and tk.expires <= now:
                continue
            trusted_seen = True
            if tk.key.verify(sig, message):
                good.append(keyid)
        if len(good) >= self.trusted.threshold:
            return good
        if not trusted_seen:
            raise ManifestRejected("untrusted_key", "no signature is by a trusted, unexpired registry key")
        raise ManifestRejected(
            "bad_signature", f"{len(good)} valid signatures from trusted keys, {self.trusted.threshold} needed"
        )


def _first_error(e: ValidationError) -> str:
    err = e.errors()[0]
    loc = ".".join(str(p) for p in err["loc"])
    return f"{loc}: {err['msg']}" if loc else err["msg"]
