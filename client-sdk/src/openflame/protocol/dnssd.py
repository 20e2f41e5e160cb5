"""DNS-SD (RFC 6763) record shapes for OpenFLAME discovery (docs/protocol.md §6).

Version 2 (``txtvers=2``) puts each instance under a *shard*, a two-character geohash-alphabet
prefix chosen from a hash of the service id, so the SRV/TXT records of many services spread over
many small zones, as the PTRs already do:

- ``_openflame._tcp.<cell name>  PTR  <service id>._openflame._tcp.<shard name>.<apex>`` at every
  cell a service is published at (short TTL: coverings change when services do);
- ``<service id>._openflame._tcp.<shard name>.<apex>  SRV  0 0 <port> <node host>.`` and
  ``TXT "txtvers=2" "url=<manifest URL>" "sha256=<hex digest of the manifest bytes>"``
  (optionally ``"ver=<manifest version>"``), one instance per service (longer TTL).

Version 1 names (``<service id>._openflame._tcp.<apex>``, ``txtvers=1``) are still read, and a
registry still publishes them for one version (``legacy=True``), so clients of version 1 keep
working while they are upgraded.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from urllib.parse import urlsplit

import dns.exception
import dns.name
import dns.rdata
import dns.rdataclass
import dns.rdatatype

from . import geocell

SERVICE_TYPE = "_openflame._tcp"
#: TTL of the per-cell PTR records (seconds).
CELL_TTL = 60
#: TTL of the per-instance SRV and TXT records (seconds).
INSTANCE_TTL = 300
#: Negative-caching TTL for empty cells: the SOA MINIMUM field (RFC 2308).
NEGATIVE_TTL = 60
#: The TXT version a registry of this protocol version publishes at sharded instance names.
TXT_VERSION = "2"
#: The TXT version of version-1 instance names (``<id>._openflame._tcp.<apex>``).
LEGACY_TXT_VERSION = "1"
#: What a client of this version accepts.
ACCEPTED_TXT_VERSIONS = ("1", "2")
#: Geohash characters in an instance's shard: 2 gives 1 024 shards.
SHARD_CHARS = 2
SERVICE_ID_RE = re.compile(r"^[a-z0-9](?:[a-z0-9-]{0,61}[a-z0-9])?$")
#: Endpoint hosts: letters, digits, hyphens and dots, the manifest's ``DomainName`` (lower case,
#: at least two labels, the last one starting with a letter, so no IP literals).
HOST_RE = re.compile(r"^(?=.{1,253}$)([a-z0-9]([a-z0-9-]{0,61}[a-z0-9])?\.)+[a-z]([a-z0-9-]{0,61}[a-z0-9])?$")
_SHA256_RE = re.compile(r"^[0-9a-f]{64}$")
_PLAIN_TXT_RE = re.compile(r"^[ !#-\[\]-~]*$")  # printable ASCII but '"' and '\\': no escaping needed
_URL_CHARS_RE = re.compile(r"^[!-~]+$")


class RecordError(ValueError):
    """A DNS-SD record is malformed; the message names the record and the field."""


def validate_service_id(service_id: str) -> str:
    if not isinstance(service_id, str) or not SERVICE_ID_RE.fullmatch(service_id):
        raise RecordError(
            f"service id {service_id!r} must be one DNS label: 1-63 of [a-z0-9-], not starting or ending with '-'"
        )
    return service_id


def browse_name(cell: str, apex: str) -> str:
    """The name a client queries for PTR records of one cell."""
    return f"{SERVICE_TYPE}.{geocell.cell_to_name(cell, apex)}"


def instance_shard(service_id: str, chars: int = SHARD_CHARS, attempt: int = 0) -> str:
    """The shard a registry puts a service's instance under: the first ``chars`` characters, in the
    geohash alphabet, of SHA-256 of the service id (``"<id>/<attempt>"`` for a later attempt, when
    the first shard lies in a prefix delegated to another registry). Stable: it depends on the id
    alone. Balanced: uniform over the ``32**chars`` shards, whatever the ids look like."""
    if not 1 <= chars <= 4:
        raise RecordError(f"shard length {chars} is outside 1..4")
    data = validate_service_id(service_id) if attempt == 0 else f"{validate_service_id(service_id)}/{attempt}"
    n = int.from_bytes(hashlib.sha256(data.encode()).digest()[:4], "big")
    return "".join(geocell.ALPHABET[(n >> (27 - 5 * i)) & 31] for i in range(chars))


def instance_name(service_id: str, apex: str, shard: str | None = None) -> str:
    """The name that holds a service's SRV and TXT records (version 2: under its shard, by default
    :func:`instance_shard`)."""
    shard = instance_shard(service_id) if shard is None else shard
    name = f"{validate_service_id(service_id)}.{SERVICE_TYPE}.{geocell.cell_to_name(shard, apex)}"
    if len(name) > 253:
        raise RecordError(f"instance name {name[:40]!r}... is longer than 253 characters")
    return name


def legacy_instance_name(service_id: str, apex: str) -> str:
    """The version-1 name of a service's SRV and TXT records: directly under the apex."""
    return f"{validate_service_id(service_id)}.{SERVICE_TYPE}.{geocell.validate_apex(apex)}"


def parse_instance_name(name: str, apex: str) -> tuple[str, str | None]:
    """``(service id, shard)`` of an instance name of either version (shard ``None``: version 1).

    Raises :class:`RecordError` on any other name: a PTR target must lie under the pinned apex,
    as ``<id>._openflame._tcp.<apex>`` or ``<id>._openflame._tcp.<shard name>.<apex>`` where the
    shard name is the DNS name of a geohash prefix (one character per label, deepest first)."""
    try:
        apex = geocell.validate_apex(apex)
    except geocell.GeoCellError as e:
        raise RecordError(str(e)) from e
    if not isinstance(name, str):
        raise RecordError(f"PTR target {name!r} is not a name")
    name = name.strip().rstrip(".").lower()
    if not name.endswith("." + apex):
        raise RecordError(f"PTR target {name[:80]!r} is not an instance under {apex!r}")
    labels = name[: -len(apex) - 1].split(".")
    # <id> _openflame _tcp [shard labels...]
    if len(labels) < 3 or f"{labels[1]}.{labels[2]}" != SERVICE_TYPE:
        raise RecordError(f"PTR target {name[:80]!r} is not an instance <id>.{SERVICE_TYPE}[.<shard>].{apex}")
    sid = validate_service_id(labels[0])
    if len(labels) == 3:
        return sid, None
    shard_labels = labels[3:]
    if len(shard_labels) > geocell.MAX_PRECISION or any(len(x) != 1 or x not in geocell.ALPHABET for x in shard_labels):
        raise RecordError(f"PTR target {name[:80]!r}: the shard below {SERVICE_TYPE} is not a geohash prefix")
    return sid, "".join(reversed(shard_labels))


def service_id_from_instance(name: str, apex: str) -> str:
    """The service id of an instance name of either version; see :func:`parse_instance_name`."""
    return parse_instance_name(name, apex)[0]


#: The level hint's TXT values (docs/protocol.md section 6.1): ``alt=<min>:<max>[:<datum>]``, the
#: altitude band of all the service's levels, rounded outward to 0.1 m (the datum omitted when it
#: is ``wgs84-ellipsoid``); ``lvl=<lowest>:<highest>@<building id>``, its ordinal span.
_ALT_HINT_RE = re.compile(
    r"^(-?[0-9]{1,6}(?:\.[0-9]{1,3})?):(-?[0-9]{1,6}(?:\.[0-9]{1,3})?)(?::(egm96-geoid|wgs84-ellipsoid))?$"
)
_LVL_HINT_RE = re.compile(r"^(-?[0-9]{1,4}):(-?[0-9]{1,4})@([A-Za-z0-9._:-]{1,64})$")


def level_hint_string_ok(s: str) -> bool:
    """Whether one TXT string is a well-formed ``alt=`` or ``lvl=`` hint (what a renderer checks)."""
    key, _, value = s.partition("=")
    return bool((key == "alt" and _ALT_HINT_RE.fullmatch(value)) or (key == "lvl" and _LVL_HINT_RE.fullmatch(value)))


@dataclass(frozen=True)
class LevelHint:
    """What DNS says of a service's levels, so a client can leave out other floors before it
    fetches manifests. A superset of the signed levels: the band holds every level's range and
    the span every ordinal, so a client that drops a service by the hint would have dropped it by
    the manifest too (``levels.hint_excludes``). Either part may be absent."""

    min_m: float | None = None
    max_m: float | None = None
    datum: str = "wgs84-ellipsoid"
    building: str | None = None
    ordinal_lo: int | None = None
    ordinal_hi: int | None = None

    def txt_strings(self) -> list[str]:
        out = []
        if self.min_m is not None and self.max_m is not None:
            d = "" if self.datum == "wgs84-ellipsoid" else f":{self.datum}"
            out.append(f"alt={self.min_m:.1f}:{self.max_m:.1f}{d}")
        if self.building is not None and self.ordinal_lo is not None and self.ordinal_hi is not None:
            out.append(f"lvl={self.ordinal_lo}:{self.ordinal_hi}@{self.building}")
        return out

    @classmethod
    def from_txt(cls, pairs: dict[str, str]) -> LevelHint | None:
        """The hint of parsed TXT pairs; None when there is none. A malformed part is ignored
        (the manifest stays the authority): it never drops a service."""
        kw: dict = {}
        m = _ALT_HINT_RE.fullmatch(pairs.get("alt", ""))
        if m and float(m.group(1)) <= float(m.group(2)):
            kw.update(min_m=float(m.group(1)), max_m=float(m.group(2)), datum=m.group(3) or "wgs84-ellipsoid")
        m = _LVL_HINT_RE.fullmatch(pairs.get("lvl", ""))
        if m and int(m.group(1)) <= int(m.group(2)):
            kw.update(ordinal_lo=int(m.group(1)), ordinal_hi=int(m.group(2)), building=m.group(3))
        return cls(**kw) if kw else None


@dataclass(frozen=True)
class ServiceInstance:
    """What the SRV and TXT records of one service say."""

    service_id: str
    host: str
    port: int
    manifest_url: str
    manifest_sha256: str
    manifest_version: int | None = None
    level_hint: LevelHint | None = None

    def __post_init__(self) -> None:
        validate_service_id(self.service_id)
        check_host(self.host)
        if not isinstance(self.port, int) or not 1 <= self.port <= 65535:
            raise RecordError(f"port {self.port} is outside 1..65535")
        _check_url(self.manifest_url)
        if not isinstance(self.manifest_sha256, str) or not _SHA256_RE.fullmatch(self.manifest_sha256):
            raise RecordError("manifest sha256 must be 64 lower-case hex characters")
        if self.manifest_version is not None and (
            not isinstance(self.manifest_version, int) or self.manifest_version < 0
        ):
            raise RecordError(f"manifest version {self.manifest_version!r} is not a non-negative integer")

    def srv_text(self) -> str:
        return f"0 0 {self.port} {self.host.rstrip('.')}."

    def txt_strings(self, txtvers: str = TXT_VERSION) -> list[str]:
        out = [f"txtvers={txtvers}", f"url={self.manifest_url}", f"sha256={self.manifest_sha256}"]
        if self.manifest_version is not None:
            out.append(f"ver={self.manifest_version}")
        if self.level_hint is not None and txtvers != LEGACY_TXT_VERSION:
            out += self.level_hint.txt_strings()
        for s in out:
            if len(s.encode()) > 255:
                raise RecordError(f"TXT string {s[:40]!r}... is longer than 255 bytes")
        return out

    def txt_text(self, txtvers: str = TXT_VERSION) -> str:
        """The TXT rdata in zone-file presentation form (quotes and backslashes escaped)."""
        return " ".join(f'"{_txt_escape(s)}"' for s in self.txt_strings(txtvers))


def _txt_escape(s: str) -> str:
    if _PLAIN_TXT_RE.fullmatch(s):
        return s
    out = []
    for b in s.encode():
        if b in (0x22, 0x5C):
            out.append("\\" + chr(b))
        elif 0x20 <= b < 0x7F:
            out.append(chr(b))
        else:
            out.append(f"\\{b:03d}")
    return "".join(out)


def check_host(host: str) -> str:
    """An endpoint host, checked against :data:`HOST_RE` (what an SRV target can carry)."""
    if not isinstance(host, str):
        raise RecordError(f"host {host!r} is not a string")
    h = host[:-1] if host.endswith(".") else host
    if not HOST_RE.fullmatch(h):
        raise RecordError(
            f"host {host[:80]!r} must be a fully qualified DNS name of lower-case letters, digits, hyphens and dots"
        )
    return h


def _check_url(url: str) -> None:
    if not isinstance(url, str) or not _URL_CHARS_RE.fullmatch(url):
        raise RecordError(f"manifest url {str(url)[:80]!r} must be printable ASCII without spaces")
    try:
        parts = urlsplit(url)
        parts.port  # noqa: B018 - raises on a bad port
    except ValueError as e:
        raise RecordError(f"manifest url {url[:80]!r} does not parse: {e}") from e
    if parts.scheme not in ("https", "http") or not parts.netloc:
        raise RecordError(f"manifest url {url[:80]!r} must be an absolute http(s) URL")


def records_for_service(
    instance: ServiceInstance,
    cells: list[str] | tuple[str, ...],
    apex: str,
    shard: str | None = None,
    legacy: bool = False,
) -> list[tuple[str, int, str, str]]:
    """Every record a service contributes: (owner name, TTL, type, rdata in zone-file text).

    The instance sits under ``shard`` (default :func:`instance_shard`). With ``legacy`` the
    version-1 records come too: a second PTR per cell to the version-1 name, and SRV/TXT there
    with ``txtvers=1``, so clients of version 1 keep finding the service."""
    inst = instance_name(instance.service_id, apex, shard)
    names = [browse_name(c, apex) for c in cells]
    out = [(n, CELL_TTL, "PTR", inst + ".") for n in names]
    out.append((inst, INSTANCE_TTL, "SRV", instance.srv_text()))
    out.append((inst, INSTANCE_TTL, "TXT", instance.txt_text()))
    if legacy:
        old = legacy_instance_name(instance.service_id, apex)
        out += [(n, CELL_TTL, "PTR", old + ".") for n in names]
        out.append((old, INSTANCE_TTL, "SRV", instance.srv_text()))
        out.append((old, INSTANCE_TTL, "TXT", instance.txt_text(LEGACY_TXT_VERSION)))
    return out


def parse_srv(rdata: dns.rdata.Rdata | str) -> tuple[str, int]:
    """(host, port) of an SRV record, from dnspython rdata or its text form."""
    if isinstance(rdata, str):
        try:
            rdata = dns.rdata.from_text(dns.rdataclass.IN, dns.rdatatype.SRV, rdata)
        except dns.exception.DNSException as e:
            raise RecordError(f"SRV {rdata[:80]!r} does not parse: {e}") from e
    if getattr(rdata, "rdtype", None) != dns.rdatatype.SRV:
        raise RecordError(f"expected SRV, got {dns.rdatatype.to_text(rdata.rdtype)}")
    host = rdata.target.to_text().rstrip(".")
    if host == "" or rdata.port == 0:
        raise RecordError("SRV says the service is not available here (target '.' or port 0)")
    return check_host(host.lower()), int(rdata.port)


def parse_txt(strings: list[bytes] | list[str]) -> dict[str, str]:
    """The key/value pairs of an OpenFLAME TXT record, checked.

    Per RFC 6763 6.4 keys are case-insensitive, only the first occurrence of a key counts and
    unknown keys are ignored. ``txtvers`` (one of :data:`ACCEPTED_TXT_VERSIONS`), ``url`` and
    ``sha256`` are required.
    """
    pairs: dict[str, str] = {}
    for raw in strings:
        if isinstance(raw, bytes):
            try:
                raw = raw.decode("utf-8")
            except UnicodeDecodeError as e:
                raise RecordError("TXT string is not UTF-8") from e
        if not isinstance(raw, str):
            raise RecordError(f"TXT string {raw!r} is not text")
        key, sep, value = raw.partition("=")
        key = key.lower()
        if not key or key in pairs:
            continue
        pairs[key] = value if sep else ""
    if "txtvers" not in pairs:
        raise RecordError("TXT lacks 'txtvers'")
    if pairs["txtvers"] not in ACCEPTED_TXT_VERSIONS:
        raise RecordError(
            f"TXT txtvers={pairs['txtvers'][:20]!r} is not supported (want one of {', '.join(ACCEPTED_TXT_VERSIONS)})"
        )
    for key in ("url", "sha256"):
        if not pairs.get(key):
            raise RecordError(f"TXT lacks '{key}'")
    _check_url(pairs["url"])
    digest = pairs["sha256"].lower()
    if not _SHA256_RE.fullmatch(digest):
        raise RecordError("TXT sha256 is not 64 hex characters")
    pairs["sha256"] = digest
    if "ver" in pairs and not (pairs["ver"].isascii() and pairs["ver"].isdigit()):
        raise RecordError(f"TXT ver={pairs['ver'][:20]!r} is not a non-negative integer")
    return pairs


def parse_instance(service_id: str, srv: dns.rdata.Rdata | str, txt: list[bytes] | list[str]) -> ServiceInstance:
    host, port = parse_srv(srv)
    pairs = parse_txt(txt)
    try:
        ver = int(pairs["ver"]) if "ver" in pairs else None
    except ValueError as e:  # more digits than int() reads (sys.get_int_max_str_digits)
        raise RecordError(f"TXT ver={pairs['ver'][:20]!r}... is too long") from e
    return ServiceInstance(service_id, host, port, pairs["url"], pairs["sha256"], ver, LevelHint.from_txt(pairs))
