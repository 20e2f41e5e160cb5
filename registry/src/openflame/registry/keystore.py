"""The registry's signing keys on disk, with rotation and an overlap window.

Layout of ``<data_dir>/keys/``: one PKCS#8 PEM per key (``<keyid>.pem``, mode 0600) and
``keys.json`` (``{"current": keyid, "keys": [{"keyid", "public_hex", "created", "expires"}]}``,
times in epoch seconds). Rotation makes a new key current and gives the old one an
``expires`` = now + overlap: until then it stays in the published key set, so manifests it
signed still verify in clients' caches. All files are written atomically.
"""

from __future__ import annotations

import json
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from openflame.common.files import write_atomic
from openflame.protocol.keys import KeySet, PublicKey, SigningKey


class KeyStoreError(RuntimeError):
    pass


class KeyStore:
    def __init__(self, key_dir: Path) -> None:
        self.dir = key_dir
        self._lock = threading.Lock()
        self._meta: dict[str, Any] | None = None
        self._current: SigningKey | None = None

    @property
    def meta_path(self) -> Path:
        return self.dir / "keys.json"

    def exists(self) -> bool:
        return self.meta_path.exists()

    def init(self) -> str:
        """Create the first key if there is none; returns the current key id."""
        with self._lock:
            if self.exists():
                return self._load()["current"]
            key = SigningKey.generate()
            key.save(self.dir / f"{key.keyid}.pem")
            meta = {"current": key.keyid, "keys": [self._entry(key, None)]}
            write_atomic(self.meta_path, json.dumps(meta, indent=1).encode(), mode=0o600)
            self._meta, self._current = meta, key
            return key.keyid

    @staticmethod
    def _entry(key: SigningKey, expires: float | None) -> dict[str, Any]:
        return {"keyid": key.keyid, "public_hex": key.public_key.public_hex, "created": time.time(), "expires": expires}

    def _load(self) -> dict[str, Any]:
        if self._meta is None:
            if not self.exists():
                raise KeyStoreError(f"no registry keys in {self.dir}: run 'openflame registry init'")
            self._meta = json.loads(self.meta_path.read_text())
        return self._meta

    def reload(self) -> None:
        with self._lock:
            self._meta, self._current = None, None

    def current(self) -> SigningKey:
        with self._lock:
            if self._current is None:
                keyid = self._load()["current"]
                self._current = SigningKey.load(self.dir / f"{keyid}.pem")
            return self._current

    def rotate(self, overlap_seconds: float, now: float | None = None) -> tuple[str, str]:
        """Make a new key current; the old one expires after the overlap. Returns (old, new) ids."""
        now = time.time() if now is None else now
        with self._lock:
            meta = json.loads(json.dumps(self._load()))
            old = meta["current"]
            key = SigningKey.generate()
            key.save(self.dir / f"{key.keyid}.pem")
            for e in meta["keys"]:
                if e["keyid"] == old:
                    e["expires"] = now + overlap_seconds
            meta["keys"] = [e for e in meta["keys"] if e["expires"] is None or e["expires"] > now]
            meta["keys"].append(self._entry(key, None))
            meta["current"] = key.keyid
            write_atomic(self.meta_path, json.dumps(meta, indent=1).encode(), mode=0o600)
            self._meta, self._current = meta, key
            return old, key.keyid

    def keyset(self, now: float | None = None) -> KeySet:
        """The public key set clients pin: every key not yet past its expiry."""
        now = time.time() if now is None else now
        with self._lock:
            meta = self._load()
        ks = KeySet()
        for e in meta["keys"]:
            if e["expires"] is None or e["expires"] > now:
                exp = datetime.fromtimestamp(e["expires"], UTC) if e["expires"] is not None else None
                ks.add(PublicKey(e["public_hex"]), expires=exp)
        return ks
