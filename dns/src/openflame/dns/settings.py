"""Settings of the DNS part: the apex, its name servers, SOA timers and delegated prefixes.

Read from a TOML or JSON file (``--config`` or ``$OPENFLAME_DNS_CONFIG``). Every error names
the field that is wrong, so an operator can fix the file without reading code.
"""

from __future__ import annotations

import ipaddress
import json
import os
import tomllib
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

import dns.exception
import dns.name
from openflame.protocol import geocell
from openflame.protocol.dnssd import NEGATIVE_TTL

CONFIG_ENV = "OPENFLAME_DNS_CONFIG"


class SettingsError(ValueError):
    """The DNS settings are invalid; the message says which field and why."""


def _dns_name(value: str, what: str) -> str:
    value = value.strip().rstrip(".").lower()
    try:
        n = dns.name.from_text(value + ".")
    except dns.exception.DNSException as e:
        raise ValueError(f"{what} {value!r} is not a DNS name: {e}") from e
    if len(n.labels) < 3:
        raise ValueError(f"{what} {value!r} must be a fully qualified name with at least two labels")
    return value


class NameServer(BaseModel):
    """One authoritative name server: its host name and, for glue, its addresses."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str
    addresses: tuple[str, ...] = ()

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        return _dns_name(v, "name server")

    @field_validator("addresses")
    @classmethod
    def _addresses(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        out = []
        for a in v:
            try:
                out.append(str(ipaddress.ip_address(a)))
            except ValueError as e:
                raise ValueError(f"name server address {a!r} is not an IPv4 or IPv6 address") from e
        return tuple(out)


class Delegation(BaseModel):
    """A cell prefix served by another registry (a campus, a city): NS + glue, optional DS."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    prefix: str
    nameservers: tuple[NameServer, ...] = Field(min_length=1)
    ds: tuple[str, ...] = ()  # DS rdata text ("keytag alg digesttype digest") for a signed child

    @field_validator("prefix")
    @classmethod
    def _prefix(cls, v: str) -> str:
        try:
            return geocell.validate_geohash(v)
        except ValueError as e:
            raise ValueError(f"delegated prefix: {e}") from e


class DnsSettings(BaseModel):
    """Everything the zone renderer needs beyond the published set."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    apex: str
    nameservers: tuple[NameServer, ...] = Field(min_length=1)
    hostmaster: str | None = None  # SOA RNAME as a DNS name; default hostmaster.<apex>
    soa_ttl: int = Field(NEGATIVE_TTL, ge=0, le=86400)  # RFC 2308: negative TTL = min(SOA TTL, MINIMUM)
    ns_ttl: int = Field(3600, ge=0, le=172800)
    refresh: int = Field(300, ge=30)  # secondaries poll this often (seconds)
    retry: int = Field(60, ge=10)
    expire: int = Field(604800, ge=3600)
    delegations: tuple[Delegation, ...] = ()

    @field_validator("apex")
    @classmethod
    def _apex(cls, v: str) -> str:
        v = geocell.validate_apex(v)
        return _dns_name(v, "apex")

    @field_validator("hostmaster")
    @classmethod
    def _hostmaster(cls, v: str | None) -> str | None:
        return None if v is None else _dns_name(v, "hostmaster")

    @model_validator(mode="after")
    def _check(self) -> DnsSettings:
        seen: set[str] = set()
        for d in self.delegations:
            if d.prefix in seen:
                raise ValueError(f"prefix {d.prefix!r} is delegated twice")
            for other in seen:
                if d.prefix.startswith(other) or other.startswith(d.prefix):
                    raise ValueError(f"delegated prefixes {other!r} and {d.prefix!r} nest; delegate only the outer one")
            seen.add(d.prefix)
        for ns in self.nameservers:
            if _under(ns.name, self.apex) and not ns.addresses:
                raise ValueError(f"name server {ns.name!r} is under the apex and needs addresses (glue)")
            if ns.addresses and not _under(ns.name, self.apex):
                raise ValueError(
                    f"name server {ns.name!r} is outside the apex, so it takes no glue addresses "
                    "(its own zone answers for it)"
                )
        for d in self.delegations:
            for ns in d.nameservers:
                if ns.addresses and not _under(ns.name, self.apex):
                    raise ValueError(
                        f"delegation {d.prefix!r}: name server {ns.name!r} is outside the apex, so it takes no glue "
                        "addresses (its own zone answers for it)"
                    )
                if not ns.addresses and _under(ns.name, self.apex):
                    raise ValueError(
                        f"delegation {d.prefix!r}: name server {ns.name!r} is under the apex and needs glue"
                    )
        return self

    @property
    def rname(self) -> str:
        return self.hostmaster or f"hostmaster.{self.apex}"


def _under(name: str, apex: str) -> bool:
    return name == apex or name.endswith("." + apex)


def parse_settings(data: dict, source: str = "settings") -> DnsSettings:
    try:
        return DnsSettings.model_validate(data)
    except ValidationError as e:
        problems = "; ".join(f"{'.'.join(str(p) for p in err['loc']) or '(top)'}: {err['msg']}" for err in e.errors())
        raise SettingsError(f"{source}: {problems}") from None


def load_settings(path: str | Path | None = None) -> DnsSettings:
    """Read settings from ``path`` (TOML if it ends in .toml, else JSON) or ``$OPENFLAME_DNS_CONFIG``."""
    if path is None:
        path = os.environ.get(CONFIG_ENV)
        if not path:
            raise SettingsError(f"no DNS settings file: pass --config or set ${CONFIG_ENV}")
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise SettingsError(f"cannot read DNS settings {p}: {e}") from e
    try:
        data = tomllib.loads(raw.decode("utf-8")) if p.suffix == ".toml" else json.loads(raw)
    except (UnicodeDecodeError, tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise SettingsError(f"{p}: does not parse: {e}") from e
    if not isinstance(data, dict):
        raise SettingsError(f"{p}: the top level must be a table/object")
    return parse_settings(data, str(p))
