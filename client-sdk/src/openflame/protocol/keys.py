"""Ed25519 keys, key ids and key sets (TUF style).

A public key is the JSON object ``{"keytype": "ed25519", "scheme": "ed25519",
"keyval": {"public": <64 hex>}}``; its key id is the lower-case hex SHA-256 of that object's
canonical JSON. A key set lists trusted keys, each optionally with an ``expires`` time after
which its signatures no longer count (this is how a rotated-out key keeps old manifests
verifiable during an overlap window), and a signature threshold.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from openflame.common.files import write_atomic

from .canonical import canonical_bytes
from .timefmt import format_time, parse_time

_HEX64 = re.compile(r"^[0-9a-f]{64}$")


class KeyFormatError(ValueError):
    """A key or key set is malformed."""


@dataclass(frozen=True)
class PublicKey:
    public_hex: str
    keytype: str = "ed25519"
    scheme: str = "ed25519"

    def __post_init__(self) -> None:
        if self.keytype != "ed25519" or self.scheme != "ed25519":
            raise KeyFormatError(f"unsupported key type {self.keytype}/{self.scheme}; only ed25519")
        if not _HEX64.fullmatch(self.public_hex):
            raise KeyFormatError("an ed25519 public key is 64 lower-case hex characters")

    def to_dict(self) -> dict[str, Any]:
        return {"keytype": self.keytype, "scheme": self.scheme, "keyval": {"public": self.public_hex}}

    @classmethod
    def from_dict(cls, d: Any) -> PublicKey:
        try:
            return cls(d["keyval"]["public"], d["keytype"], d["scheme"])
        except (KeyError, TypeError) as e:
            raise KeyFormatError(f"public key object lacks a field: {e}") from e

    @property
    def keyid(self) -> str:
        return hashlib.sha256(canonical_bytes(self.to_dict())).hexdigest()

    def verify(self, signature: bytes, message: bytes) -> bool:
        try:
            Ed25519PublicKey.from_public_bytes(bytes.fromhex(self.public_hex)).verify(signature, message)
            return True
        except InvalidSignature:
            return False


class SigningKey:
    """An Ed25519 private key."""

    def __init__(self, key: Ed25519PrivateKey) -> None:
        self._key = key

    @classmethod
    def generate(cls) -> SigningKey:
        return cls(Ed25519PrivateKey.generate())

    @classmethod
    def from_seed(cls, seed: bytes) -> SigningKey:
        if len(seed) != 32:
            raise KeyFormatError("an ed25519 seed is 32 bytes")
        return cls(Ed25519PrivateKey.from_private_bytes(seed))

    @property
    def public_key(self) -> PublicKey:
        raw = self._key.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
        return PublicKey(raw.hex())

    @property
    def keyid(self) -> str:
        return self.public_key.keyid

    def sign(self, message: bytes) -> bytes:
        return self._key.sign(message)

    def to_pem(self) -> bytes:
        return self._key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )

    @classmethod
    def from_pem(cls, data: bytes) -> SigningKey:
        key = serialization.load_pem_private_key(data, password=None)
        if not isinstance(key, Ed25519PrivateKey):
            raise KeyFormatError("PEM file does not hold an Ed25519 private key")
        return cls(key)

    def save(self, path: str | Path) -> None:
        """Write the key as PKCS#8 PEM, mode 0600, atomically (temp file + rename)."""
        write_atomic(Path(path), self.to_pem(), mode=0o600)

    @classmethod
    def load(cls, path: str | Path) -> SigningKey:
        return cls.from_pem(Path(path).read_bytes())


@dataclass(frozen=True)
class TrustedKey:
    key: PublicKey
    expires: datetime | None = None  # signatures by this key stop counting after this time


@dataclass
class KeySet:
    """Keys a verifier trusts, by key id, and how many must sign."""

    keys: dict[str, TrustedKey] = field(default_factory=dict)
    threshold: int = 1

    def add(self, key: PublicKey, expires: datetime | None = None) -> None:
        self.keys[key.keyid] = TrustedKey(key, expires)

    def to_dict(self) -> dict[str, Any]:
        out = []
        for keyid, tk in sorted(self.keys.items()):
            entry = {"keyid": keyid, **tk.key.to_dict()}
            if tk.expires is not None:
                entry["expires"] = format_time(tk.expires)
            out.append(entry)
        return {"keys": out, "threshold": self.threshold}

    @classmethod
    def from_dict(cls, d: Any) -> KeySet:
        if not isinstance(d, dict) or not isinstance(d.get("keys"), list):
            raise KeyFormatError("a key set is an object with a 'keys' list")
        threshold = d.get("threshold", 1)
        if not isinstance(threshold, int) or threshold < 1:
            raise KeyFormatError("key set threshold must be an integer >= 1")
        ks = cls(threshold=threshold)
        for entry in d["keys"]:
            key = PublicKey.from_dict(entry)
            if entry.get("keyid") not in (None, key.keyid):
                raise KeyFormatError(f"key set entry says keyid {entry.get('keyid')!r} but the key's id is {key.keyid}")
            expires = parse_time(entry["expires"]) if entry.get("expires") else None
            ks.add(key, expires)
        if len(ks.keys) < threshold:
            raise KeyFormatError(f"key set has {len(ks.keys)} keys, fewer than its threshold {threshold}")
        return ks
