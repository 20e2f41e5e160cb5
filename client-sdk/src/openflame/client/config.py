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
import re
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from openflame.common.files import write_atomic
from openflame.common.resolve import ResolveError, parse_resolve
from openflame.protocol import covering, geocell
from openflame.protocol.keys import KeyFormatError, KeySet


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
        """Whether a TXT ``url=`` lies under this registry's ``/v1/manifests/`` (the rule of
        docs/protocol.md §12; vectors: tests/vectors/manifest_urls.json)."""
        return self.base_url is not None and manifest_url_ok(self.base_url, manifest_url)


_URL = re.compile(r"([A-Za-z][A-Za-z0-9+.-]*)://([^/?#]*)([^?#]*)(\?[^#]*)?(#.*)?")  # RFC 3986 appendix B
_PORT = re.compile(r"[1-9][0-9]{0,4}")
_SEGMENT = re.compile(r"[A-Za-z0-9._~-]+")
_DEFAULT_PORT = {"http": 80, "https": 443}


def _split_url(u: str) -> tuple[str, str, int, str, bool] | None:
    """(scheme, host, port, path, has query or fragment) of an http(s) URL as written, or None."""
    if not u or any(not 0x21 <= ord(c) <= 0x7E for c in u):
        return None
    m = _URL.fullmatch(u)
    if m is None:
        return None
    scheme, authority, path, query, fragment = m.groups()
    scheme = scheme.lower()
    if scheme not in _DEFAULT_PORT or "@" in authority:
        return None
    if authority.startswith("["):
        end = authority.find("]")
        if end < 0:
            return None
        host, rest = authority[: end + 1], authority[end + 1 :]
    else:
        host, sep, port_s = authority.partition(":")
        rest = sep + port_s
    if rest:
        if not rest.startswith(":") or not _PORT.fullmatch(rest[1:]) or int(rest[1:]) > 65535:
            return None
        port = int(rest[1:])
    else:
        port = _DEFAULT_PORT[scheme]
    if not host:
        return None
    return scheme, host.lower(), port, path, query is not None or fragment is not None


def manifest_url_ok(base: str, manifest_url: str) -> bool:
    """Whether ``manifest_url`` may be fetched for the registry whose public base URL is ``base``:
    the same origin (default ports equal), the path ``<base path>/v1/manifests/<one unreserved
    segment>``, no query, fragment, user-info, percent-encoding or dot segment (docs/protocol.md §12)."""
    b, m = _split_url(base), _split_url(manifest_url)
    if b is None or m is None or b[4] or m[4]:
        return False
    if b[:3] != m[:3]:
        return False
    base_path = b[3]
    if "\\" in base_path or any(seg in (".", "..") for seg in base_path.split("/")):
        return False
    prefix = base_path.rstrip("/") + "/v1/manifests/"
    if not m[3].startswith(prefix):
        return False
    rest = m[3][len(prefix) :]
    return bool(_SEGMENT.fullmatch(rest)) and rest not in (".", "..")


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
    #: development only: (host, port) -> loopback address, as curl's --resolve (protocol.resolve)
    resolve: dict[tuple[str, int], str] = field(default_factory=dict)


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
    entries = raw.get("resolve", []) or []
    if not isinstance(entries, list) or not all(isinstance(x, str) for x in entries):
        raise ConfigError("resolve must be a list of 'host:port:address' strings")
    try:
        overrides = parse_resolve(entries)
    except ResolveError as e:
        raise ConfigError(str(e)) from None
    return ClientConfig(tuple(pins), resolver, state_dir, overrides)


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
