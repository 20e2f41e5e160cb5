"""Zone files from the registry's published set: the DNS part's :class:`Publisher`.

Zone layout for apex ``A`` (docs/dns.md has the full story):

- ``A``: SOA, NS (+ glue for name servers under A), a delegation (NS, and DS when signing) to
  each child zone below, and the configured delegations of one-character prefixes;
- ``_openflame._tcp.A``: the instance zone, every service's SRV and TXT;
- ``<g>.A`` for each of the 32 geohash characters ``g`` (a *shard*): the PTRs of every cell
  starting with ``g``, and the referrals of configured delegations of longer prefixes in it.

A service's covering almost always sits inside one first character, so a change rewrites one
shard and (if its SRV/TXT changed) the instance zone; the apex zone only changes with the
settings or the keys. Each zone is rendered in memory and checked, and only a zone whose
records changed is written, atomically, with its SOA serial bumped. A render that raises
writes nothing, so CoreDNS keeps serving the previous files.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import dns.exception
import dns.name
import dns.rdata
import dns.rdataclass
import dns.rdatatype
from openflame.protocol import geocell
from openflame.protocol.dnssd import NEGATIVE_TTL, SERVICE_TYPE, records_for_service
from openflame.protocol.files import write_atomic
from openflame.protocol.publication import PublishedService, PublishedSet

from .keys import ZoneKey
from .settings import DnsSettings, NameServer, SettingsError

log = logging.getLogger(__name__)

ZONE_MARKER = "; openflame-dns zone"
_SERIAL_RE = re.compile(r"^; serial: (\d+)$", re.M)
_BODY_RE = re.compile(r"^; body-sha256: ([0-9a-f]{64})$", re.M)


class RenderError(ValueError):
    """The snapshot cannot be rendered; nothing was written."""


def zone_file_name(origin: str) -> str:
    return f"db.{origin}"


def instance_zone(apex: str) -> str:
    return f"{SERVICE_TYPE}.{apex}"


def shard_origin(char: str, apex: str) -> str:
    return f"{char}.{apex}"


@dataclass(frozen=True)
class PublishResult:
    generation: int
    written: tuple[str, ...]  # origins whose file was rewritten
    removed: tuple[str, ...]  # origins whose file was deleted (now delegated away)
    serials: dict[str, int]
    skipped_delegated: int  # PTR records dropped because their cell is delegated to another registry


def _rdata_text(rdtype: str, text: str, where: str) -> str:
    """Parse rdata with dnspython (so a bad record fails the render) and give its canonical text."""
    try:
        rd = dns.rdata.from_text(
            dns.rdataclass.IN, dns.rdatatype.from_text(rdtype), text, origin=dns.name.root, relativize=False
        )
    except (dns.exception.DNSException, ValueError) as e:
        raise RenderError(f"{where}: {rdtype} {text!r} is not a valid record: {e}") from e
    return rd.to_text()


def _line(owner: str, ttl: int, rdtype: str, rdata: str) -> str:
    return f"{owner}. {ttl} IN {rdtype} {rdata}"


class ZonePublisher:
    """Writes the zone files of one apex into ``zone_dir``; implements ``openflame.protocol.publication.Publisher``."""

    def __init__(self, zone_dir: str | Path, settings: DnsSettings, keys: Iterable[ZoneKey] = ()) -> None:
        self.zone_dir = Path(zone_dir)
        self.settings = settings
        self.apex = settings.apex
        self.keys = tuple(keys)
        self._delegated = {d.prefix: d for d in settings.delegations}
        self._lock = threading.Lock()
        self._state: dict[str, tuple[int, str]] | None = None  # origin -> (serial, body digest) on disk
        # The published set as zones: per zone, the lines each service contributes. A snapshot
        # re-renders only the services that differ from the last one, and only their zones.
        self._services: dict[str, PublishedService] = {}
        self._contrib: dict[str, dict[str, tuple[str, ...]]] = {o: {} for o in self.origins()}
        self._zones_of: dict[str, tuple[str, ...]] = {}
        self._dropped: dict[str, int] = {}
        self._static: dict[str, list[str]] = {}
        self._rendered: dict[str, str] = {}  # origin -> digest of the body last rendered
        for ns in settings.nameservers:
            # Glue for the apex's own servers must sit in the apex zone, above every child's cut.
            inside = ns.name.endswith("." + self.apex)
            if inside and self.zone_of(ns.name) != self.apex:
                raise SettingsError(
                    f"name server {ns.name!r} lies inside the child zone {self.zone_of(ns.name)!r}, which it serves; "
                    f"name it directly under the apex (e.g. ns1.{self.apex})"
                )

    # -- layout ---------------------------------------------------------------------------------
    def origins(self) -> list[str]:
        """Every zone this publisher serves: apex, instance zone, shards not delegated away."""
        shards = [shard_origin(c, self.apex) for c in geocell.ALPHABET if c not in self._delegated]
        return [self.apex, instance_zone(self.apex), *shards]

    def zone_of(self, name: str) -> str:
        """The served zone that holds ``name`` (longest matching origin)."""
        best = self.apex
        for origin in self.origins():
            if (name == origin or name.endswith("." + origin)) and len(origin) > len(best):
                best = origin
        return best

    def _delegated_prefix(self, cell: str) -> str | None:
        for p in self._delegated:
            if cell.startswith(p):
                return p
        return None

    # -- rendering ------------------------------------------------------------------------------
    def _ns_lines(self, owner: str, servers: Iterable[NameServer]) -> list[str]:
        return [_line(owner, self.settings.ns_ttl, "NS", ns.name + ".") for ns in servers]

    def _glue(self, servers: Iterable[NameServer], zones: dict[str, list[str]]) -> None:
        for ns in servers:
            for addr in ns.addresses:
                rdtype = "AAAA" if ":" in addr else "A"
                zones[self.zone_of(ns.name)].append(_line(ns.name, self.settings.ns_ttl, rdtype, addr))

    def _static_lines(self) -> dict[str, list[str]]:
        """Records that come from the settings and keys, not from services: NS, glue, DS, referrals."""
        s = self.settings
        zones: dict[str, list[str]] = {o: self._ns_lines(o, s.nameservers) for o in self.origins()}
        self._glue(s.nameservers, zones)
        # The apex delegates to its own child zones (same servers) and signs that with DS.
        for origin in self.origins()[1:]:
            zones[self.apex].extend(self._ns_lines(origin, s.nameservers))
            for key in self.keys:
                zones[self.apex].append(_line(origin, s.ns_ttl, "DS", key.ds(origin).to_text()))
        for d in s.delegations:
            owner = geocell.cell_to_name(d.prefix, self.apex)
            parent = self.zone_of(owner) if len(d.prefix) > 1 else self.apex
            zones[parent].extend(self._ns_lines(owner, d.nameservers))
            for ds in d.ds:
                zones[parent].append(_line(owner, s.ns_ttl, "DS", _rdata_text("DS", ds, f"delegation {d.prefix!r}")))
            self._glue(d.nameservers, zones)
        return zones

    def _contributions(self, svc: PublishedService) -> tuple[dict[str, tuple[str, ...]], int]:
        """The lines one service adds to each zone, and how many of its PTRs a delegation occludes."""
        where = f"service {svc.instance.service_id!r}"
        try:
            records = records_for_service(svc.instance, list(svc.cells), self.apex)
        except ValueError as e:
            raise RenderError(f"{where}: {e}") from e
        out: dict[str, list[str]] = {instance_zone(self.apex): []}
        ptr_text: dict[str, str] = {}
        prefix = SERVICE_TYPE + "."
        dropped = 0
        for owner, ttl, rdtype, rdata in records:
            if rdtype != "PTR":
                out[instance_zone(self.apex)].append(_line(owner, ttl, rdtype, _rdata_text(rdtype, rdata, where)))
                continue
            if rdata not in ptr_text:  # every PTR of a service has the same target: parse it once
                ptr_text[rdata] = _rdata_text(rdtype, rdata, where)
            cell = geocell.name_to_cell(owner[len(prefix) :], self.apex)
            if self._delegated_prefix(cell) is not None:
                dropped += 1  # the other registry answers for this cell; a record here would be occluded
                continue
            out.setdefault(shard_origin(cell[0], self.apex), []).append(_line(owner, ttl, rdtype, ptr_text[rdata]))
        return {o: tuple(lines) for o, lines in out.items()}, dropped

    def _read_services(self, snapshot: PublishedSet) -> dict[str, PublishedService]:
        if not isinstance(snapshot, PublishedSet):
            raise RenderError(f"expected a PublishedSet, got {type(snapshot).__name__}")
        if geocell.validate_apex(snapshot.apex) != self.apex:
            raise RenderError(f"snapshot is for apex {snapshot.apex!r}, this publisher serves {self.apex!r}")
        try:
            services = tuple(snapshot.services)
        except Exception as e:
            raise RenderError(f"snapshot {snapshot.generation}: cannot read its services: {e}") from e
        out: dict[str, PublishedService] = {}
        for svc in services:
            if not isinstance(svc, PublishedService):
                raise RenderError(f"snapshot {snapshot.generation}: {svc!r} is not a PublishedService")
            sid = svc.instance.service_id
            if sid in out and out[sid] != svc:
                raise RenderError(f"service id {sid!r} appears twice in snapshot {snapshot.generation}")
            out[sid] = svc
        return out

    def _update(self, snapshot: PublishedSet) -> set[str]:
        """Apply the snapshot to the per-zone contributions; return the zones whose records changed.

        Everything that can fail (reading the snapshot, rendering the changed services) happens
        before any state changes, so a failing snapshot leaves both memory and disk as they were.
        """
        services = self._read_services(snapshot)
        static = self._static_lines()
        changed = {sid: svc for sid, svc in services.items() if self._services.get(sid) != svc}
        rendered = {sid: self._contributions(svc) for sid, svc in changed.items()}
        gone = self._services.keys() - services.keys()
        # -- commit: nothing below raises --
        dirty: set[str] = set()
        for sid in list(changed) + list(gone):
            for origin in self._zones_of.pop(sid, ()):
                self._contrib[origin].pop(sid, None)
                dirty.add(origin)
            self._dropped.pop(sid, None)
            self._services.pop(sid, None)
        for sid, (zones, dropped) in rendered.items():
            self._services[sid] = changed[sid]
            self._zones_of[sid] = tuple(zones)
            self._dropped[sid] = dropped
            for origin, lines in zones.items():
                self._contrib[origin][sid] = lines
                dirty.add(origin)
        if static != self._static:
            self._static = static
            dirty.update(static)
        return dirty

    def _body(self, origin: str) -> str:
        lines = set(self._static[origin])
        for contrib in self._contrib[origin].values():
            lines.update(contrib)
        return "\n".join(sorted(lines)) + "\n"

    def _soa(self, origin: str, serial: int) -> str:
        s = self.settings
        primary = s.nameservers[0].name
        rname = s.rname
        return _line(
            origin,
            s.soa_ttl,
            "SOA",
            f"{primary}. {rname}. {serial} {s.refresh} {s.retry} {s.expire} {NEGATIVE_TTL}",
        )

    # -- state on disk --------------------------------------------------------------------------
    def _load_state(self) -> dict[str, tuple[int, str]]:
        state: dict[str, tuple[int, str]] = {}
        for origin in set(self.origins()) | self._files_on_disk():
            path = self.zone_dir / zone_file_name(origin)
            try:
                with open(path, encoding="utf-8") as f:
                    head = "".join(f.readline() for _ in range(6))
            except (OSError, UnicodeDecodeError):
                continue
            serial, body = _SERIAL_RE.search(head), _BODY_RE.search(head)
            if head.startswith(ZONE_MARKER) and serial and body:
                state[origin] = (int(serial.group(1)), body.group(1))
        return state

    def _files_on_disk(self) -> set[str]:
        out = set()
        for p in self.zone_dir.glob("db.*"):
            try:
                with open(p, encoding="utf-8", errors="replace") as f:
                    if f.readline().startswith(ZONE_MARKER):
                        out.add(p.name[3:])
            except OSError:
                continue
        return out

    @staticmethod
    def next_serial(previous: int | None) -> int:
        # Unix time keeps serials increasing even if the zone directory is lost; +1 within a second.
        now = int(time.time())
        return now if previous is None else max(previous + 1, now)

    # -- the Publisher interface ----------------------------------------------------------------
    def publish(self, snapshot: PublishedSet) -> PublishResult:
        """Make the zone files say exactly ``snapshot``; only changed zones are rewritten."""
        with self._lock:
            dirty = self._update(snapshot)
            self.zone_dir.mkdir(parents=True, exist_ok=True)
            if self._state is None:
                self._state = self._load_state()
                dirty.update(self.origins())  # first call: compare every zone with what is on disk
            # A zone whose last write failed (disk full, crash) is rendered again.
            dirty.update(o for o in self.origins() if self._rendered.get(o) != self._state.get(o, (0, ""))[1])
            written: list[str] = []
            # Instances before shards: a new PTR should find its SRV/TXT already on disk.
            order = sorted(dirty, key=lambda o: (o != instance_zone(self.apex), o))
            for origin in order:
                body = self._body(origin)
                digest = hashlib.sha256(body.encode()).hexdigest()
                self._rendered[origin] = digest
                prev = self._state.get(origin)
                if prev is not None and prev[1] == digest:
                    continue
                serial = self.next_serial(prev[0] if prev else None)
                text = (
                    f"{ZONE_MARKER} {origin}: written by the registry, do not edit\n"
                    f"; generation: {snapshot.generation}\n"
                    f"; serial: {serial}\n"
                    f"; body-sha256: {digest}\n"
                    f"$ORIGIN {origin}.\n"
                    f"{self._soa(origin, serial)}\n{body}"
                )
                write_atomic(self.zone_dir / zone_file_name(origin), text.encode())
                self._state[origin] = (serial, digest)
                written.append(origin)
            removed = []
            for origin in sorted(self._files_on_disk() - set(self.origins())):
                os.unlink(self.zone_dir / zone_file_name(origin))
                self._state.pop(origin, None)
                removed.append(origin)
            if written or removed:
                log.info("generation %d: wrote %s, removed %s", snapshot.generation, written, removed)
            return PublishResult(
                snapshot.generation,
                tuple(written),
                tuple(removed),
                {o: self._state[o][0] for o in self.origins()},
                sum(self._dropped.values()),
            )


def publisher_from_registry(
    registry_settings: object, zone_dir: str, config: str | None = None, keys: str | None = None
):
    """Factory for the registry's ``openflame.publishers`` entry point ``dns``.

    Registry settings: ``publisher = "dns"``, ``publisher_options = {zone_dir = "...", config = "dns.toml",
    keys = "keys/"}`` (``config`` defaults to ``$OPENFLAME_DNS_CONFIG``; ``keys`` only for DNSSEC).
    """
    from .keys import find_keys
    from .settings import SettingsError, load_settings

    settings = load_settings(config)
    apex = getattr(registry_settings, "apex", None)
    if apex is not None and geocell.validate_apex(str(apex)) != settings.apex:
        raise SettingsError(f"registry apex {apex!r} differs from the DNS settings' apex {settings.apex!r}")
    return ZonePublisher(zone_dir, settings, find_keys(keys) if keys else ())
