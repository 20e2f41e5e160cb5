"""Client configuration: the registries a client trusts (docs/protocol.md §12), its resolver, and
the persistent store of manifest versions it has accepted (rollback protection across runs).

JSON file::

    {"registries": [{"apex": "vps.example.org", "keys": {<key set, §7>}, "precision": 7,
                     "max_query_cells": 256, "url": "https://registry.example.org",
                     "discovery_url": "https://registry.example.org/v1/discover"}],
     "resolver": {"nameservers": ["127.0.0.1"], "port": 53, "timeout_s": 2.0},
     "state_dir": "~/.local/state/openflame"}
"""

from __future__ import annotations

import json
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from openflame.protocol import covering, geocell
from openflame.protocol.keys import KeyFormatError, KeySet, write_atomic


class ConfigError(ValueError):
    """The client configuration is invalid; the message names the field."""


@dataclass(frozen=True)
class RegistryPin:
    """What a client pins per registry (docs/protocol.md §12). ``url`` is the registry's public
    base URL: manifests are fetched only from under ``<url>/v1/manifests/`` (a DNS answer cannot
    send the device anywhere else); without it, the base of ``discovery_url`` is used."""

    apex: str
    keys: KeySet
    precision: int = covering.DEFAULT_PRECISION
    max_query_cells: int = covering.DEFAULT_MAX_QUERY_CELLS
    discovery_url: str | None = None
    url: str | None = None

    @property
    def base_url(self) -> str | None:
        if self.url:
            return self.url.rstrip("/")
        if self.discovery_url and self.discovery_url.rstrip("/").endswith("/v1/discover"):
            return self.discovery_url.rstrip("/")[: -len("/v1/discover")]
        return None

    def manifest_url_ok(self, manifest_url: str) -> bool:
        """Whether a TXT ``url=`` lies under this registry's ``/v1/manifests/``."""
        base = self.base_url
        if base is None:
            return False
        b, m = urlsplit(base), urlsplit(manifest_url)
        same_origin = (b.scheme, b.hostname, b.port) == (m.scheme, m.hostname, m.port)
        return same_origin and m.path.startswith(b.path.rstrip("/") + "/v1/manifests/") and not m.query


@dataclass(frozen=True)
class ResolverConfig:
    nameservers: tuple[str, ...] = ()  # empty: the system resolver's (/etc/resolv.conf)
    port: int = 53
    timeout_s: float = 2.0


@dataclass(frozen=True)
class ClientConfig:
    registries: tuple[RegistryPin, ...]
    resolver: ResolverConfig = field(default_factory=ResolverConfig)
    state_dir: Path = Path(os.environ.get("XDG_STATE_HOME", "~/.local/state")).expanduser() / "openflame"


def load_config(path: str | Path) -> ClientConfig:
    path = Path(path)
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise ConfigError(f"{path}: cannot read client config: {e}") from e
    return config_from_dict(raw, base=path.parent)


def config_from_dict(raw: Any, base: Path | None = None) -> ClientConfig:
    if not isinstance(raw, dict) or not isinstance(raw.get("registries"), list) or not raw["registries"]:
        raise ConfigError("config needs 'registries': a non-empty list")
    pins = []
    for i, r in enumerate(raw["registries"]):
        where = f"registries[{i}]"
        if not isinstance(r, dict):
            raise ConfigError(f"{where} must be an object")
        try:
            apex = geocell.validate_apex(str(r.get("apex", "")))
        except ValueError as e:
            raise ConfigError(f"{where}.apex: {e}") from e
        try:
            keys = KeySet.from_dict(r.get("keys"))
        except (KeyFormatError, ValueError, TypeError, AttributeError) as e:
            raise ConfigError(f"{where}.keys: {e}") from e
        p, m = (
            r.get("precision", covering.DEFAULT_PRECISION),
            r.get("max_query_cells", covering.DEFAULT_MAX_QUERY_CELLS),
        )
        if not isinstance(p, int) or not 1 <= p <= geocell.MAX_PRECISION:
            raise ConfigError(f"{where}.precision must be an integer 1..{geocell.MAX_PRECISION}")
        if not isinstance(m, int) or m < 1:
            raise ConfigError(f"{where}.max_query_cells must be a positive integer")
        urls = {}
        for name in ("discovery_url", "url"):
            u = r.get(name)
            if u is not None and (not isinstance(u, str) or not u.startswith(("http://", "https://"))):
                raise ConfigError(f"{where}.{name} must be an http(s) URL")
            urls[name] = u
        pin = RegistryPin(apex, keys, p, m, urls["discovery_url"], urls["url"])
        if pin.base_url is None:
            raise ConfigError(
                f"{where}.url: the registry's public base URL is needed (manifests are fetched only from under it)"
            )
        pins.append(pin)
    res = raw.get("resolver", {}) or {}
    if not isinstance(res, dict):
        raise ConfigError("resolver must be an object")
    ns = res.get("nameservers", [])
    if not isinstance(ns, list) or not all(isinstance(x, str) for x in ns):
        raise ConfigError("resolver.nameservers must be a list of IP addresses")
    resolver = ResolverConfig(tuple(ns), int(res.get("port", 53)), float(res.get("timeout_s", 2.0)))
    state = raw.get("state_dir")
    state_dir = Path(state).expanduser() if state else ClientConfig.__dataclass_fields__["state_dir"].default
    if base is not None and not state_dir.is_absolute():
        state_dir = base / state_dir
    return ClientConfig(tuple(pins), resolver, state_dir)


class FileVersionStore:
    """A :class:`~openflame.protocol.signing.VersionStore` kept in a JSON file (atomic writes), so
    rollback protection survives restarts. One file per registry apex."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self._seen: dict[str, tuple[int, str]] = {}
        if self.path.exists():
            try:
                data = json.loads(self.path.read_text(encoding="utf-8"))
                self._seen = {k: (int(v[0]), str(v[1])) for k, v in data.items()}
            except (OSError, ValueError, TypeError, IndexError, AttributeError) as e:
                # Refuse to start from nothing: that would silently drop rollback protection.
                raise ConfigError(f"{self.path}: version store is corrupt ({e}); fix or remove it deliberately") from e

    def get(self, service_id: str) -> tuple[int, str] | None:
        return self._seen.get(service_id)

    def put(self, service_id: str, version: int, digest: str) -> None:
        with self._lock:
            self._seen[service_id] = (version, digest)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            write_atomic(self.path, json.dumps(self._seen, sort_keys=True).encode(), mode=0o600)
