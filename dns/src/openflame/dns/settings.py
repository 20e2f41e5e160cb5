"""Settings of the DNS part: the apex, its name servers, SOA timers and delegated prefixes.

One style with every server part (:class:`openflame.server.settings.PartSettings`): a TOML
(table ``[dns]``, or the whole file) or JSON file (``--config`` or ``$OPENFLAME_DNS_CONFIG``),
overridden by ``OPENFLAME_DNS_*`` variables. Every error names the setting that is wrong, so an
operator can fix the file without reading code. Every setting: docs/dns.md#settings.
"""

from __future__ import annotations

import ipaddress
import os
from pathlib import Path
from typing import ClassVar

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from pydantic_settings import SettingsConfigDict

import dns.exception
import dns.name
from openflame.protocol import geocell
from openflame.protocol.dnssd import NEGATIVE_TTL
from openflame.server.settings import PartSettings, SettingsError

CONFIG_ENV = "OPENFLAME_DNS_CONFIG"
__all__ = ["DnsSettings", "SettingsError", "load_settings"]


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


class DnsSettings(PartSettings):
    """Everything the zone renderer needs beyond the published set."""

    model_config = SettingsConfigDict(
        env_prefix="OPENFLAME_DNS_", extra="forbid", frozen=True, env_nested_delimiter="__"
    )
    file_table: ClassVar[str] = "dns"
    docs: ClassVar[str] = "docs/dns.md#settings"
    apex: str = Field(description="the registry's DNS apex")
    nameservers: tuple[NameServer, ...] = Field(
        min_length=1, description="the apex's name servers: [{name, addresses (glue, when under the apex)}]"
    )
    hostmaster: str | None = Field(None, description="SOA RNAME as a DNS name (default hostmaster.<apex>)")
    soa_ttl: int = Field(
        NEGATIVE_TTL, ge=0, le=86400, description="SOA TTL and MINIMUM: the negative TTL (RFC 2308) of empty cells"
    )
    ns_ttl: int = Field(3600, ge=0, le=172800, description="TTL of NS and glue records")
    refresh: int = Field(300, ge=30, description="SOA refresh: how often secondaries poll (seconds)")
    retry: int = Field(60, ge=10, description="SOA retry (seconds)")
    expire: int = Field(604800, ge=3600, description="SOA expire (seconds)")
    delegations: tuple[Delegation, ...] = Field(
        (), description="cell prefixes served by other registries: [{prefix, nameservers, ds?}]"
    )
    shard_chars: int = Field(
        2, ge=1, le=3, description="geohash characters per shard zone: 1 = 32 zones, 2 = 1 024, 3 = 32 768"
    )
    legacy_names: bool = Field(
        True, description="also publish the version-1 instance names (txtvers=1) for clients of version 1"
    )
    legacy_interval: float = Field(
        10.0, ge=0.0, description="rewrite the version-1 instance zone at most this often (seconds)"
    )
    signature_days: float = Field(14.0, ge=2.0, le=90.0, description="DNSSEC: validity of a new signature (days)")
    resign_days: float = Field(
        7.0, ge=1.0, description="DNSSEC: a signature with less than this left is made again (days)"
    )
    sign_processes: int = Field(
        0,
        ge=0,
        le=64,
        description="DNSSEC: worker processes that sign a first publication or new keys (0: one per core)",
    )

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
        if self.resign_days >= self.signature_days:
            raise ValueError("resign_days must be smaller than signature_days")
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


def load_settings(path: str | Path | None = None) -> DnsSettings:
    """The DNS settings from ``path`` (or ``$OPENFLAME_DNS_CONFIG``) and the environment."""
    if path is None and not os.environ.get(CONFIG_ENV):
        raise SettingsError(f"no DNS settings file: pass --config or set ${CONFIG_ENV}; see {DnsSettings.docs}")
    return DnsSettings.load(path)
