# Frozen copy of protocol version 1 (commit f077225); see __init__.py. Do not edit.
"""DNS-SD (RFC 6763) record shapes for OpenFLAME discovery.

- ``_openflame._tcp.<cell name>  PTR  <service id>._openflame._tcp.<apex>`` at every cell a
  service is published at (short TTL: coverings change when services do);
- ``<service id>._openflame._tcp.<apex>  SRV  0 0 <port> <node host>.`` and
  ``TXT "txtvers=1" "url=<manifest URL>" "sha256=<hex digest of the manifest bytes>"``
  (optionally ``"ver=<manifest version>"``), one instance per service (longer TTL).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from urllib.parse import urlsplit

import dns.exception
import dns.name
import dns.rdata
import dns.rdataclass
import dns.rdatatype

from openflame.protocol import geocell

SERVICE_TYPE = "_openflame._tcp"
#: TTL of the per-cell PTR records (seconds).
CELL_TTL = 60
#: TTL of the per-instance SRV and TXT records (seconds).
INSTANCE_TTL = 300
#: Negative-caching TTL for empty cells: the SOA MINIMUM field (RFC 2308).
NEGATIVE_TTL = 60
TXT_VERSION = "1"
SERVICE_ID_RE = re.compile(r"^[a-z0-9](?:[a-z0-9-]{0,61}[a-z0-9])?$")
_SHA256_RE = re.compile(r"^[0-9a-f]{64}$")


class RecordError(ValueError):
    """A DNS-SD record is malformed; the message names the record and the field."""


def validate_service_id(service_id: str) -> str:
    if not isinstance(service_id, str) or not SERVICE_ID_RE.match(service_id):
        raise RecordError(
            f"service id {service_id!r} must be one DNS label: 1-63 of [a-z0-9-], not starting or ending with '-'"
        )
    return service_id


def browse_name(cell: str, apex: str) -> str:
    """The name a client queries for PTR records of one cell."""
    return f"{SERVICE_TYPE}.{geocell.cell_to_name(cell, apex)}"


def instance_name(service_id: str, apex: str) -> str:
    """The name that holds a service's SRV and TXT records."""
    return f"{validate_service_id(service_id)}.{SERVICE_TYPE}.{geocell.validate_apex(apex)}"


def service_id_from_instance(name: str, apex: str) -> str:
    """Inverse of :func:`instance_name`; raises :class:`RecordError` on any other name."""
    name = name.strip().rstrip(".").lower()
    suffix = f".{SERVICE_TYPE}.{geocell.validate_apex(apex)}"
    if not name.endswith(suffix):
        raise RecordError(f"PTR target {name!r} is not an instance under {suffix[1:]!r}")
    return validate_service_id(name[: -len(suffix)])


@dataclass(frozen=True)
class ServiceInstance:
    """What the SRV and TXT records of one service say."""

    service_id: str
    host: str
    port: int
    manifest_url: str
    manifest_sha256: str
    manifest_version: int | None = None

    def __post_init__(self) -> None:
        validate_service_id(self.service_id)
        _check_host(self.host)
        if not 1 <= self.port <= 65535:
            raise RecordError(f"port {self.port} is outside 1..65535")
        _check_url(self.manifest_url)
        if not _SHA256_RE.match(self.manifest_sha256):
            raise RecordError("manifest sha256 must be 64 lower-case hex characters")

    def srv_text(self) -> str:
        return f"0 0 {self.port} {self.host.rstrip('.')}."

    def txt_strings(self) -> list[str]:
        out = [f"txtvers={TXT_VERSION}", f"url={self.manifest_url}", f"sha256={self.manifest_sha256}"]
        if self.manifest_version is not None:
            out.append(f"ver={self.manifest_version}")
        for s in out:
            if len(s.encode()) > 255:
                raise RecordError(f"TXT string {s[:40]!r}... is longer than 255 bytes")
        return out

    def txt_text(self) -> str:
        return " ".join(f'"{s}"' for s in self.txt_strings())


def _check_host(host: str) -> None:
    try:
        n = dns.name.from_text(host.rstrip(".") + ".")
    except dns.exception.DNSException as e:
        raise RecordError(f"host {host!r} is not a DNS name: {e}") from e
    if len(n.labels) < 3:  # labels include the root: "localhost." has two
        raise RecordError(f"host {host!r} must be a fully qualified DNS name")


def _check_url(url: str) -> None:
    parts = urlsplit(url)
    if parts.scheme not in ("https", "http") or not parts.netloc:
        raise RecordError(f"manifest url {url!r} must be an absolute http(s) URL")


def records_for_service(
    instance: ServiceInstance, cells: list[str] | tuple[str, ...], apex: str
) -> list[tuple[str, int, str, str]]:
    """Every record a service contributes: (owner name, TTL, type, rdata in zone-file text)."""
    inst = instance_name(instance.service_id, apex)
    out = [(browse_name(c, apex), CELL_TTL, "PTR", inst + ".") for c in cells]
    out.append((inst, INSTANCE_TTL, "SRV", instance.srv_text()))
    out.append((inst, INSTANCE_TTL, "TXT", instance.txt_text()))
    return out


def parse_srv(rdata: dns.rdata.Rdata | str) -> tuple[str, int]:
    """(host, port) of an SRV record, from dnspython rdata or its text form."""
    if isinstance(rdata, str):
        try:
            rdata = dns.rdata.from_text(dns.rdataclass.IN, dns.rdatatype.SRV, rdata)
        except dns.exception.DNSException as e:
            raise RecordError(f"SRV {rdata!r} does not parse: {e}") from e
    if rdata.rdtype != dns.rdatatype.SRV:
        raise RecordError(f"expected SRV, got {dns.rdatatype.to_text(rdata.rdtype)}")
    host = rdata.target.to_text().rstrip(".")
    if host == "" or rdata.port == 0:
        raise RecordError("SRV says the service is not available here (target '.' or port 0)")
    return host, int(rdata.port)


def parse_txt(strings: list[bytes] | list[str]) -> dict[str, str]:
    """The key/value pairs of an OpenFLAME TXT record, checked.

    Per RFC 6763 6.4 keys are case-insensitive, only the first occurrence of a key counts and
    unknown keys are ignored. ``txtvers``, ``url`` and ``sha256`` are required.
    """
    pairs: dict[str, str] = {}
    for raw in strings:
        if isinstance(raw, bytes):
            try:
                raw = raw.decode("utf-8")
            except UnicodeDecodeError as e:
                raise RecordError("TXT string is not UTF-8") from e
        key, sep, value = raw.partition("=")
        key = key.lower()
        if not key or key in pairs:
            continue
        pairs[key] = value if sep else ""
    if "txtvers" not in pairs:
        raise RecordError("TXT lacks 'txtvers'")
    if pairs["txtvers"] != TXT_VERSION:
        raise RecordError(f"TXT txtvers={pairs['txtvers']!r} is not supported (want {TXT_VERSION})")
    for key in ("url", "sha256"):
        if not pairs.get(key):
            raise RecordError(f"TXT lacks '{key}'")
    _check_url(pairs["url"])
    digest = pairs["sha256"].lower()
    if not _SHA256_RE.match(digest):
        raise RecordError("TXT sha256 is not 64 hex characters")
    pairs["sha256"] = digest
    if "ver" in pairs and not pairs["ver"].isdigit():
        raise RecordError(f"TXT ver={pairs['ver']!r} is not a non-negative integer")
    return pairs


def parse_instance(service_id: str, srv: dns.rdata.Rdata | str, txt: list[bytes] | list[str]) -> ServiceInstance:
    host, port = parse_srv(srv)
    pairs = parse_txt(txt)
    ver = int(pairs["ver"]) if "ver" in pairs else None
    return ServiceInstance(service_id, host, port, pairs["url"], pairs["sha256"], ver)
