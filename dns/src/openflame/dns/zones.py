"""Zone files from the registry's published set: the DNS part's publisher.

Zone layout for apex ``A`` with ``shard_chars = 2`` (docs/dns.md has the full story):

- ``A``: SOA, NS (+ glue for name servers under A), a delegation (NS, and DS when signing) to
  each child zone below, the configured delegations of prefixes of at most two characters, and
  the PTRs of cells coarser than a shard (precision 1, rare);
- ``<c2>.<c1>.A`` for each two-character geohash prefix (a *shard*, 1 024 of them): the PTRs of
  every cell starting with ``c1c2``, the SRV/TXT of every service whose instance shard
  (:func:`openflame.protocol.dnssd.instance_shard`, a hash of its id) is ``c1c2``, and the
  referrals of configured delegations of longer prefixes in it;
- ``_openflame._tcp.A`` while ``legacy_names`` is on: the version-1 instance names (SRV/TXT,
  ``txtvers=1``) for clients of version 1, rewritten at most every ``legacy_interval`` seconds.

Every child zone is delegated directly from the apex: CoreDNS routes a DS query to the topmost
zone it serves, so a zone delegated from another child zone would not validate.

The publisher keeps the published set in memory, and for each zone the services that touch it.
A change of one service re-renders only the zones its old and new records touch (two or three
small zones), and a zone file is written only when its records changed: atomically, with its SOA
serial bumped. The registry hands over whole snapshots (:meth:`ZonePublisher.publish`) or the
changes since the last one (:meth:`ZonePublisher.apply_changes`). A service that cannot be
rendered is skipped and reported (:attr:`PublishResult.skipped`, ``status()``, the log); it never
stops the others. With keys the zones are signed here, offline (:mod:`openflame.dns.signer`).
"""

from __future__ import annotations

import ctypes
import fcntl
import gc
import hashlib
import json
import logging
import os
import re
import socket
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import dns.exception
import dns.name
import dns.rdata
import dns.rdataclass
import dns.rdatatype
from openflame.protocol import dnssd, geocell, publication
from openflame.protocol.dnssd import CELL_TTL, INSTANCE_TTL, NEGATIVE_TTL, SERVICE_TYPE
from openflame.protocol.publication import PublishedChanges, PublishedService, PublishedSet

from .keys import ZoneKey
from .settings import DnsSettings, NameServer, SettingsError
from .signer import SignatureCache, SignedZone, ZoneSigner, signatures_from_text

log = logging.getLogger(__name__)

ZONE_MARKER = "; openflame-dns zone"
HEADER_LINES = 6
_SERIAL_RE = re.compile(r"^; serial: (\d+)$", re.M)
_BODY_RE = re.compile(r"^; body-sha256: ([0-9a-f]{64})$", re.M)
_RESIGN_RE = re.compile(r"^; resign-after: (\d+)$", re.M)
LOCK_FILE = ".openflame-publisher.lock"
#: What a publisher left for its successor (see ``_save_restart_state``): a cache, never trusted
#: beyond what the zone files' own headers confirm.
RESTART_STATE_FILE = ".openflame-publisher.state.json"
RESTART_STATE_FORMAT = 2
#: The state is saved at most this often while changes flow (and after every version-1 write).
RESTART_STATE_INTERVAL_S = 10.0
_URL_RE = re.compile(r"^https?://[!-~]+$")
_SHA_RE = re.compile(r"^[0-9a-f]{64}$")
_CELL_RE = re.compile(r"^[0-9b-hjkmnp-z]{1,12}$")
_PLAIN_URL_RE = re.compile(r"^[!#-\[\]-~]+$")  # no '"' or '\\': nothing to escape in TXT
_BROWSE_PREFIX = SERVICE_TYPE + "."
#: A publication writing more files than this syncs the file system once instead of each file.
SYNCFS_BATCH = 8
#: Zones needing all their signatures made (first publication, new keys) from which the
#: publisher signs in worker processes, one per core (``sign_processes``).
PARALLEL_SIGNING_MIN_ZONES = 64


class RenderError(ValueError):
    """The snapshot as a whole cannot be rendered (wrong apex, unreadable); nothing was written."""


class StaleChanges(RuntimeError):
    """A change set does not apply on top of the publisher's state; send a snapshot instead."""


class PublisherBusy(RuntimeError):
    """Another process holds the zone directory's write lock."""


def zone_file_name(origin: str) -> str:
    return f"db.{origin}"


def _service_digest(svc: PublishedService) -> str:
    """A digest of everything a service's records are rendered from. A new field of the instance
    or the service changes the protocol's source, and with it the saved state's fingerprint."""
    i = svc.instance
    text = (
        f"{i.service_id}\0{i.host}\0{i.port!r}\0{i.manifest_url}\0{i.manifest_sha256}\0{i.manifest_version!r}"
        f"\0{svc.cells!r}"
    )
    if i.level_hint is not None:  # absent: the digest of a service without levels is what it was
        text += f"\0{i.level_hint.txt_strings()!r}"
    return hashlib.blake2b(text.encode(), digest_size=12).hexdigest()


def _canonical_cells(cells: tuple[str, ...]) -> tuple[str, ...]:
    """A service's cells sorted and without repeats (as the registry hands them, almost always)."""
    if type(cells) is not tuple or list(cells) != sorted(set(cells)):
        return tuple(sorted(set(cells)))
    return cells


@contextmanager
def _collector_paused() -> Iterator[None]:
    """No garbage-collector passes while hundreds of thousands of small objects are made at once
    (they were half the time of a restart state's save at 100k services)."""
    collecting = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if collecting:
            gc.enable()


def _code_fingerprint() -> str:
    """The renderer's own source (this module and the record formats): a new version of the code
    never trusts zones an older one rendered."""
    h = hashlib.sha256()
    for path in (__file__, dnssd.__file__, publication.__file__):
        try:
            h.update(Path(path).read_bytes())
        except OSError:
            h.update(os.urandom(16))  # cannot tell: never trust the saved state
    return h.hexdigest()


def legacy_instance_zone(apex: str) -> str:
    """The zone of the version-1 instance names (``<id>._openflame._tcp.<apex>``)."""
    return f"{SERVICE_TYPE}.{apex}"


# Kept for callers of version 1: the old name of :func:`legacy_instance_zone`.
instance_zone = legacy_instance_zone


def shard_origin(prefix: str, apex: str) -> str:
    """The zone of a shard: the DNS name of its geohash prefix (``dr`` -> ``r.d.<apex>``)."""
    return geocell.cell_to_name(prefix, apex)


@dataclass(frozen=True)
class PublishResult:
    generation: int
    written: tuple[str, ...]  # origins whose file was rewritten
    removed: tuple[str, ...]  # origins whose file was deleted (no longer served)
    serials: dict[str, int]
    skipped_delegated: int  # PTR records dropped because their cell is delegated to another registry
    skipped: tuple[tuple[str, str], ...] = ()  # (service id, reason): services that cannot be rendered
    bytes_written: int = 0
    signatures: int = 0  # new RRSIGs made
    legacy_pending: bool = False  # version-1 zone changes wait for legacy_interval


class _Entry:
    """One published service as this publisher lays it out."""

    __slots__ = ("digest", "dropped", "ptr_cells", "shard_zone", "svc", "target", "zones")

    def __init__(
        self,
        svc: PublishedService,
        shard_zone: str,
        target: str,
        ptr_cells: dict[str, tuple[str, ...]],
        dropped: int,
        digest: str | None = None,
    ) -> None:
        self.svc = svc
        self.digest = digest if digest is not None else _service_digest(svc)
        self.shard_zone = shard_zone  # where its SRV/TXT live
        self.target = target  # its instance name (version 2), without the dot
        self.ptr_cells = ptr_cells  # zone -> cells whose PTR lives there
        self.dropped = dropped  # cells inside delegated prefixes
        self.zones = frozenset((shard_zone, *ptr_cells))  # every zone it has records in


@dataclass
class _ZoneState:
    serial: int
    digest: str
    resign_after: int | None = None


@dataclass
class _Pending:
    origin: str
    data: bytes
    state: _ZoneState
    signatures: int


@dataclass
class _Prepared:
    """A zone rendered but not yet signed or written."""

    origin: str
    body_lines: list[str]
    digest: str
    serial: int
    soa: str
    cache: SignatureCache | None  # None: not signed
    signed: SignedZone | None = None


@dataclass
class _Legacy:
    written: dict[str, dnssd.ServiceInstance] = field(default_factory=dict)  # in the file on disk
    last_write: float = float("-inf")
    dirty: bool = True


_LIBC = None


def _syncfs_available() -> bool:
    global _LIBC
    if _LIBC is None:
        try:
            _LIBC = ctypes.CDLL(None, use_errno=True)
            _LIBC.syncfs  # noqa: B018 - Linux only
        except (OSError, AttributeError):
            _LIBC = False
    return bool(_LIBC)


def _syncfs(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        if _LIBC.syncfs(fd) != 0:
            err = ctypes.get_errno()
            raise OSError(err, os.strerror(err), str(directory))
    finally:
        os.close(fd)


def _txt(inst: dnssd.ServiceInstance, txtvers: str) -> str:
    """TXT rdata text; the common case (nothing to escape) without the protocol's general path."""
    url = inst.manifest_url
    if not _PLAIN_URL_RE.fullmatch(url):
        return inst.txt_text(txtvers)
    if inst.level_hint is not None:
        return inst.txt_text(txtvers)
    ver = "" if inst.manifest_version is None else f' "ver={inst.manifest_version}"'
    return f'"txtvers={txtvers}" "url={url}" "sha256={inst.manifest_sha256}"{ver}'


def replace_file(src: str, dst: Path) -> None:
    """The rename that makes a zone file current (a seam for the crash test)."""
    os.replace(src, dst)


def compact_lines(lines: Iterable[str], origin: str) -> list[str]:
    """Full-form record lines (``<owner>. <ttl> IN <type> <rdata>``) as the file writes them: the
    owner relative to ``$ORIGIN`` (``@`` for the origin), and left out, the line beginning with a
    blank (RFC 1035 §5.1), when it is the previous line's. Names inside the rdata are unchanged.
    A third fewer bytes in a signed zone with the signer's compact lines; every master-file
    parser reads it (CoreDNS, dnspython, NSD, BIND)."""
    full = origin + "."
    tail = "." + full
    n = len(tail)
    out: list[str] = []
    append = out.append
    prev = None
    for ln in lines:
        sp = ln.find(" ")
        owner = ln[:sp]
        if owner == prev:
            append(ln[sp:])
            continue
        prev = owner
        if owner.endswith(tail):
            append(owner[:-n] + ln[sp:])
        elif owner == full:
            append("@" + ln[sp:])
        else:
            append(ln)  # not under the origin (never rendered): as it is
    return out


def _line(owner: str, ttl: int, rdtype: str, rdata: str) -> str:
    return f"{owner}. {ttl} IN {rdtype} {rdata}"


def _rdata_text(rdtype: str, text: str, where: str) -> str:
    """Parse settings-given rdata with dnspython and give its canonical text."""
    try:
        rd = dns.rdata.from_text(
            dns.rdataclass.IN, dns.rdatatype.from_text(rdtype), text, origin=dns.name.root, relativize=False
        )
    except (dns.exception.DNSException, ValueError) as e:
        raise SettingsError(f"{where}: {rdtype} {text!r} is not a valid record: {e}") from e
    return rd.to_text()


class ZonePublisher:
    """Writes the zone files of one apex into ``zone_dir``; an ``IncrementalPublisher``."""

    def __init__(
        self,
        zone_dir: str | Path,
        settings: DnsSettings,
        keys: Iterable[ZoneKey] = (),
        clock: Callable[[], float] = time.time,
        sign_processes: int | None = None,
    ) -> None:
        self.zone_dir = Path(zone_dir)
        #: worker processes for signing many zones at once (default: one per core; 1: in this process)
        if sign_processes is None:
            sign_processes = settings.sign_processes or os.cpu_count() or 1
        self.sign_processes = max(1, sign_processes)
        self.zones_signed_in_workers = 0  # since this publisher started (logged; tests read it)
        self.settings = settings
        self.apex = settings.apex
        self.keys = tuple(keys)
        self.clock = clock
        self.k = settings.shard_chars
        self._apex_suffix = "." + self.apex
        self._long_apex = len(self.apex) + len(SERVICE_TYPE) + 2 * geocell.MAX_PRECISION + 2 > 253
        self._delegated = {d.prefix: d for d in settings.delegations}
        self._delegated_lengths = sorted({len(p) for p in self._delegated})
        self._shards: dict[str, str] = {}  # prefix -> origin, for every shard served
        self._enum_shards("")
        self._shard_by_index = [None] * (32**self.k)  # top 5k bits of the id's hash -> shard, if served
        for prefix in self._shards:
            i = 0
            for c in prefix:
                i = i * 32 + geocell.ALPHABET.index(c)
            self._shard_by_index[i] = prefix
        self.legacy_zone = legacy_instance_zone(self.apex) if settings.legacy_names else None
        self._served = set(self.origins())
        self.signer = (
            ZoneSigner(
                self.keys,
                validity_days=settings.signature_days,
                refresh_days=settings.resign_days,
                dnskey_ttl=settings.ns_ttl,
                clock=clock,
            )
            if self.keys
            else None
        )
        # Part of every body digest: a change of keys re-signs every zone.
        self._sign_tag = ("keys " + " ".join(str(t) for t in sorted(self.signer.tags)) + "\n") if self.signer else ""
        #: What a saved restart state must have been written under (format, settings, keys, code).
        self._fingerprint = hashlib.sha256(
            f"{RESTART_STATE_FORMAT}\n{settings.model_dump_json()}\n{self._sign_tag}\n{_code_fingerprint()}".encode()
        ).hexdigest()
        for ns in settings.nameservers:
            # Glue for the apex's own servers must sit in the apex zone, above every child's cut.
            if ns.name.endswith(self._apex_suffix) and self.zone_of(ns.name) != self.apex:
                raise SettingsError(
                    f"name server {ns.name!r} lies inside the child zone {self.zone_of(ns.name)!r}, which it serves; "
                    f"name it directly under the apex (e.g. ns1.{self.apex})"
                )
        if self.keys:
            for d in settings.delegations:
                cut = geocell.cell_to_name(d.prefix, self.apex)
                for ns in d.nameservers:
                    if ns.addresses and (ns.name == cut or ns.name.endswith("." + cut)):
                        # Glue below a cut has no NSEC, and CoreDNS's file plugin then gives no
                        # proof for the names that sort after it: validators would fail there.
                        raise SettingsError(
                            f"delegation {d.prefix!r}: with DNSSEC keys, name server {ns.name!r} must not lie inside "
                            f"the delegated {cut!r} (name it under the apex outside it, e.g. ns-{d.prefix}.{self.apex})"
                        )
        self._static = self._static_lines()
        self._lock = threading.Lock()
        #: Who writes (host:pid), in every header: an operator sees which registry process published.
        self.writer = f"{socket.gethostname()}:{os.getpid()}"
        #: Called inside the directory lock before anything is written (the registry checks its
        #: publisher lease there); raising stops the write.
        self.fence: Callable[[], None] | None = None
        self.reset()

    def reset(self) -> None:
        """Forget everything held in memory; the next call must be a snapshot (after a hand-over)."""
        self._entries: dict[str, _Entry] = {}
        self._members: dict[str, set[str]] = {o: set() for o in self._served}
        self._skipped: dict[str, str] = {}
        self._dropped = 0  # PTRs left out because their cell is delegated away (sum over entries)
        self._state: dict[str, _ZoneState] | None = None  # on disk
        self._stale: set[str] = set()  # our files on disk of zones no longer served
        self._rendered: dict[str, str] = {}  # origin -> digest of the body last rendered
        self._sigs: dict[str, SignatureCache] = {}
        self._legacy = _Legacy()
        self._state_saved_at = float("-inf")
        self.restarted_from_saved_state = False  # the last first publication used the saved state
        self.cursor: int | None = None
        self.generation: int | None = None
        self.last: PublishResult | None = None

    # -- layout ---------------------------------------------------------------------------------
    def _enum_shards(self, prefix: str) -> None:
        if prefix in self._delegated:
            return
        if len(prefix) == self.k:
            self._shards[prefix] = shard_origin(prefix, self.apex)
            return
        for c in geocell.ALPHABET:
            self._enum_shards(prefix + c)

    def origins(self) -> list[str]:
        """Every zone this publisher serves: the apex, the shards not delegated away, the version-1 zone."""
        extra = [self.legacy_zone] if self.legacy_zone else []
        return [self.apex, *sorted(self._shards.values()), *extra]

    def zone_of(self, name: str) -> str:
        """The served zone that holds ``name`` (longest matching origin)."""
        name = name.rstrip(".").lower()
        while True:
            if name in self._served:
                return name
            if "." not in name:
                return self.apex
            name = name.split(".", 1)[1]

    def _cell_zone(self, cell: str) -> str | None:
        """The zone of a cell's PTR, or None when the cell lies in a prefix delegated away."""
        for n in self._delegated_lengths:
            if cell[:n] in self._delegated:
                return None
        if len(cell) >= self.k:
            return self._shards[cell[: self.k]]
        return self.apex

    def instance_shard(self, service_id: str) -> str | None:
        """The first shard of the id's hash sequence (:func:`dnssd.instance_shard`) that this
        publisher serves (a shard inside a prefix delegated to another registry is passed over)."""
        # Attempt 0 inline (the same arithmetic as the protocol's, checked by a test).
        n = int.from_bytes(hashlib.sha256(service_id.encode()).digest()[:4], "big") >> (32 - 5 * self.k)
        s = self._shard_by_index[n]
        if s is not None:
            return s
        for attempt in range(1, 64):
            s = dnssd.instance_shard(service_id, self.k, attempt)
            if s in self._shards:
                return s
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
        zones: dict[str, list[str]] = {o: self._ns_lines(o, s.nameservers) for o in self._served}
        self._glue(s.nameservers, zones)
        # The apex delegates to its own child zones (same servers) and, when signing, vouches for
        # them with DS. The version-1 zone is delegated without DS: it is served unsigned.
        for origin in self.origins()[1:]:
            zones[self.apex].extend(self._ns_lines(origin, s.nameservers))
            if origin != self.legacy_zone:
                for key in self.keys:
                    zones[self.apex].append(_line(origin, s.ns_ttl, "DS", key.ds(origin).to_text()))
        for d in s.delegations:
            owner = geocell.cell_to_name(d.prefix, self.apex)
            parent = self.zone_of(owner.split(".", 1)[1])
            zones[parent].extend(self._ns_lines(owner, d.nameservers))
            for ds in d.ds:
                zones[parent].append(_line(owner, s.ns_ttl, "DS", _rdata_text("DS", ds, f"delegation {d.prefix!r}")))
            self._glue(d.nameservers, zones)
        return zones

    def _entry(self, svc: PublishedService) -> _Entry | str:
        """Lay one service out, or say why it cannot be rendered. Cheap checks only (no dnspython),
        but everything that reaches a zone file is checked here: the renderer never writes a line
        CoreDNS would refuse, whatever the registry handed over."""
        try:
            inst = svc.instance
            sid = inst.service_id
            if not isinstance(sid, str) or not dnssd.SERVICE_ID_RE.fullmatch(sid):
                return f"service id {str(sid)[:80]!r} is not one DNS label of [a-z0-9-]"
            host = inst.host
            if not isinstance(host, str) or not dnssd.HOST_RE.fullmatch(host):
                return f"endpoint host {str(host)[:80]!r} is not a DNS name of letters, digits, hyphens and dots"
            if type(inst.port) is not int or not 1 <= inst.port <= 65535:
                return f"port {inst.port!r} is outside 1..65535"
            url = inst.manifest_url
            if not isinstance(url, str) or not _URL_RE.fullmatch(url) or len(url) > 251:
                return f"manifest url {str(url)[:80]!r} is not a printable absolute http(s) URL of at most 251 bytes"
            if not isinstance(inst.manifest_sha256, str) or not _SHA_RE.fullmatch(inst.manifest_sha256):
                return "manifest sha256 is not 64 lower-case hex characters"
            ver = inst.manifest_version
            if ver is not None and (type(ver) is not int or not 0 <= ver < 10**240):
                return f"manifest version {str(ver)[:40]!r} is not a non-negative integer"
            if inst.level_hint is not None:
                try:
                    hint = inst.level_hint.txt_strings()
                except (TypeError, ValueError) as e:
                    return f"level hint is not rendered: {e}"
                if not all(dnssd.level_hint_string_ok(h) for h in hint):
                    return f"level hint {str(hint)[:80]!r} is not the protocol's alt= / lvl= form"
            cells = _canonical_cells(svc.cells)
            for c in cells:
                if not isinstance(c, str) or not _CELL_RE.fullmatch(c):
                    return f"cell {str(c)[:20]!r} is not a lower-case geohash of 1 to 12 characters"
        except (TypeError, AttributeError) as e:
            return f"not a published service: {e}"
        return self._layout(svc, sid, cells)

    def _layout(
        self,
        svc: PublishedService,
        sid: str,
        cells: tuple[str, ...],
        digest: str | None = None,
        shard_zone: str | None = None,
    ) -> _Entry | str:
        """Where a service's records go (no checks of its values: :meth:`_entry` made them).
        ``shard_zone``: its instance shard's zone, when already known (a restart's saved state)."""
        if shard_zone is None:
            shard = self.instance_shard(sid)
            if shard is None:
                return "every shard of its id lies in a delegated prefix"
            shard_zone = self._shards[shard]
        target = f"{sid}.{SERVICE_TYPE}.{shard_zone}"
        if len(target) > 253 or (self._long_apex and cells and len(self._browse(max(cells, key=len))) > 253):
            return "its names are longer than 253 characters under this apex"
        ptr: dict[str, list[str]] = {}
        dropped = 0
        k, shards = self.k, self._shards
        for c in cells:
            if self._delegated_lengths:
                z = self._cell_zone(c)
            else:
                z = shards[c[:k]] if len(c) >= k else self.apex
            if z is None:
                dropped += 1  # the other registry answers for this cell; a record here would be occluded
                continue
            ptr.setdefault(z, []).append(c)
        return _Entry(svc, shard_zone, target, {z: tuple(cs) for z, cs in ptr.items()}, dropped, digest)

    def _browse(self, cell: str) -> str:
        return _BROWSE_PREFIX + ".".join(cell[::-1]) + self._apex_suffix

    def _lines(self, origin: str) -> list[str]:
        """The body of one zone (everything but the SOA), sorted."""
        lines = list(self._static[origin])
        if origin == self.legacy_zone:
            for sid, inst in self._legacy.written.items():
                old = f"{sid}.{SERVICE_TYPE}{self._apex_suffix}. {INSTANCE_TTL} IN "
                lines.append(old + "SRV " + inst.srv_text())
                lines.append(old + "TXT " + _txt(inst, dnssd.LEGACY_TXT_VERSION))
            lines.sort()
            return lines
        legacy = self._legacy.written if self.legacy_zone else {}
        browse, suffix = _BROWSE_PREFIX, self._apex_suffix + ". " + str(CELL_TTL) + " IN PTR "
        for sid in self._members[origin]:
            e = self._entries[sid]
            if e.shard_zone == origin:
                inst = e.svc.instance
                head = f"{e.target}. {INSTANCE_TTL} IN "
                lines.append(f"{head}SRV 0 0 {inst.port} {inst.host}.")
                lines.append(head + "TXT " + _txt(inst, dnssd.TXT_VERSION))
            cells = e.ptr_cells.get(origin)
            if cells:
                ptr = suffix + e.target + "."
                lines.extend(browse + ".".join(c[::-1]) + ptr for c in cells)
                if sid in legacy:
                    old = f"{suffix}{sid}.{SERVICE_TYPE}{self._apex_suffix}."
                    lines.extend(browse + ".".join(c[::-1]) + old for c in cells)
        lines.sort()
        return lines

    def _soa(self, origin: str, serial: int) -> str:
        s = self.settings
        primary = s.nameservers[0].name
        return _line(
            origin,
            s.soa_ttl,
            "SOA",
            f"{primary}. {s.rname}. {serial} {s.refresh} {s.retry} {s.expire} {NEGATIVE_TTL}",
        )

    # -- state on disk --------------------------------------------------------------------------
    def _read_header(self, path: Path) -> str | None:
        try:
            with open(path, encoding="utf-8", errors="replace") as f:
                head = "".join(f.readline() for _ in range(HEADER_LINES))
        except OSError:
            return None
        return head if head.startswith(ZONE_MARKER) else None

    def _load_state(self) -> dict[str, _ZoneState]:
        """Serial and body digest of every zone file of ours on disk (one header read each); files
        of zones no longer served are marked for removal."""
        state: dict[str, _ZoneState] = {}
        ours: set[str] = set()
        for path in self.zone_dir.glob("db.*"):
            head = self._read_header(path)
            if head is None:
                continue  # not written by a publisher: never touched
            origin = path.name[3:]
            ours.add(origin)
            serial, body, resign = _SERIAL_RE.search(head), _BODY_RE.search(head), _RESIGN_RE.search(head)
            if serial and body:
                after = int(resign.group(1)) if resign else None
                state[origin] = _ZoneState(int(serial.group(1)), body.group(1), after)
        self._stale = ours - self._served
        return state

    def next_serial(self, previous: int | None) -> int:
        # Unix time keeps serials increasing even if the zone directory is lost; +1 within a second.
        now = int(self.clock())
        return now if previous is None else max(previous + 1, now)

    @contextmanager
    def _directory_lock(self, timeout: float = 30.0) -> Iterator[None]:
        """One writer per zone directory, across processes (flock; released when the process dies)."""
        self.zone_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.zone_dir / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            deadline = time.monotonic() + timeout
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() > deadline:
                        raise PublisherBusy(f"another process holds {self.zone_dir / LOCK_FILE}") from None
                    time.sleep(0.02)
            if self.fence is not None:
                self.fence()
            yield
        finally:
            os.close(fd)

    # -- the Publisher interface ----------------------------------------------------------------
    def publish(self, snapshot: PublishedSet) -> PublishResult:
        """Make the zone files say exactly ``snapshot``; only changed zones are rewritten."""
        if not isinstance(snapshot, PublishedSet):
            raise RenderError(f"expected a PublishedSet, got {type(snapshot).__name__}")
        self._check_apex(snapshot.apex)
        try:
            services = tuple(snapshot.services)
        except Exception as e:
            raise RenderError(f"snapshot {snapshot.generation}: cannot read its services: {e}") from e
        with self._lock, self._directory_lock():
            incoming: dict[str, PublishedService] = {}
            skipped: dict[str, str] = {}
            for svc in services:
                sid = getattr(getattr(svc, "instance", None), "service_id", None)
                if not isinstance(svc, PublishedService) or not isinstance(sid, str):
                    skipped[repr(sid if isinstance(sid, str) else svc)[:80]] = "not a PublishedService"
                    continue
                if sid in incoming:
                    if incoming[sid] != svc:  # a registry bug, not the service's fault: the first one counts
                        log.warning("service %r appears twice in snapshot %d; the second is ignored", sid,
                                    snapshot.generation)  # fmt: skip
                    continue
                incoming[sid] = svc
            if self._state is None:  # a (re)started publisher: trust what the disk confirms
                fast = self._restart(incoming, snapshot.generation, skipped)
                if fast is not None:
                    self.cursor = snapshot.cursor
                    return fast
            upserts = [svc for sid, svc in incoming.items() if self._changed(sid, svc)]
            removed = [sid for sid in (self._entries.keys() | self._skipped.keys()) if sid not in incoming]
            result = self._apply(upserts, removed, snapshot.generation, extra_skips=skipped)
            self.cursor = snapshot.cursor
            return result

    def apply_changes(self, changes: PublishedChanges) -> PublishResult:
        """Apply the changes since ``changes.since`` (raises :class:`StaleChanges` if that is not
        where this publisher stands: the registry then sends a snapshot)."""
        self._check_apex(changes.apex)
        with self._lock:
            if self._state is None or self.cursor is None or changes.since != self.cursor:
                raise StaleChanges(f"publisher is at cursor {self.cursor}, changes start at {changes.since}")
            with self._directory_lock():
                upserts = [s for s in changes.upserts if self._changed(s.instance.service_id, s)]
                result = self._apply(upserts, list(changes.removed), changes.generation)
                self.cursor = changes.cursor
                return result

    def maintain(self, flush: bool = False) -> PublishResult | None:
        """Periodic work (the registry calls it every sweep): write a version-1 zone that waited
        for ``legacy_interval`` (at once with ``flush``), and re-sign zones whose signatures come due."""
        with self._lock:
            if self._state is None:
                return None
            now = self.clock()
            if flush:
                self._legacy.last_write = float("-inf")
            due = {o for o, st in self._state.items() if st.resign_after is not None and st.resign_after <= now}
            legacy_due = self.legacy_zone is not None and self._legacy.dirty and self._legacy_ready(now)
            if not due and not legacy_due:
                return None
            with self._directory_lock():
                return self._write(due & self._served, self.generation or 0)

    # -- restart ------------------------------------------------------------------------------
    def _save_restart_state(self, now: float) -> None:
        """Leave the next publisher what it needs to restart without rendering every zone: each
        service's digest and the zones it touches, and each zone's body digest. Saved only when
        the files say exactly what is in memory (nothing pending, the version-1 zone current).
        A cache: written atomically but not synced; lost, torn or stale, it is simply not used."""
        if self._state is None or (self.legacy_zone is not None and self._legacy.dirty):
            return
        if any(self._rendered.get(o) != getattr(self._state.get(o), "digest", None) for o in self._served):
            return
        names = sorted(self._served)
        index = {o: i for i, o in enumerate(names)}
        with _collector_paused():
            data = self._restart_state_json(names, index)
        path = self.zone_dir / RESTART_STATE_FILE
        fd, tmp = tempfile.mkstemp(dir=self.zone_dir, prefix=f"{RESTART_STATE_FILE}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(data)
            os.replace(tmp, path)
        except OSError as e:
            log.warning("could not save the publisher's restart state (%s); a restart renders every zone", e)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        self._state_saved_at = now

    def _restart_state_json(self, names: list[str], index: dict[str, int]) -> str:
        doc = {
            "format": RESTART_STATE_FORMAT,
            "fingerprint": self._fingerprint,
            "names": names,
            "zones": [self._state[o].digest for o in names],
            "services": {
                sid: [e.digest, sorted(index[z] for z in e.zones), index[e.shard_zone]]
                for sid, e in self._entries.items()
            },
        }
        return json.dumps(doc, separators=(",", ":"))  # json.dump would use the slow pure-Python encoder

    def _read_restart_state(self) -> tuple[list[str], dict[str, str], dict[str, list]] | None:
        """(zone names, zone digests, services) of a saved state this publisher may use, or None.
        A service is ``[digest, indices of its zones in names, index of its instance shard]``."""
        try:
            doc = json.loads((self.zone_dir / RESTART_STATE_FILE).read_bytes())
            if doc.get("format") != RESTART_STATE_FORMAT or doc.get("fingerprint") != self._fingerprint:
                return None
            names, digests, services = doc["names"], doc["zones"], doc["services"]
            if names != sorted(self._served) or len(digests) != len(names) or not isinstance(services, dict):
                return None
            for rec in services.values():
                if not (isinstance(rec, list) and len(rec) == 3 and isinstance(rec[0], str)):
                    return None
                if not isinstance(rec[1], list) or type(rec[2]) is not int or not 0 <= rec[2] < len(names):
                    return None
                if not all(type(i) is int and 0 <= i < len(names) for i in rec[1]):
                    return None
            return names, dict(zip(names, digests, strict=True)), services
        except (OSError, ValueError, TypeError, KeyError, AttributeError):
            return None

    def _restart(
        self, incoming: dict[str, PublishedService], generation: int, extra_skips: dict[str, str]
    ) -> PublishResult | None:
        """A first publication that renders only what changed since the saved state: a service
        whose digest equals the saved one is laid out without its checks (they passed when it was
        rendered), and a zone whose file's body digest equals the saved one is not rendered, unless
        a service that changed, came or went touches it. None: no usable state, the caller renders
        everything."""
        with _collector_paused():
            return self._restart_from(incoming, generation, extra_skips)

    def _restart_from(
        self, incoming: dict[str, PublishedService], generation: int, extra_skips: dict[str, str]
    ) -> PublishResult | None:
        saved = self._read_restart_state()
        if saved is None:
            return None
        names, zone_digests, services = saved
        try:
            state = self._load_state()
            dirty = {o for o in self._served if state.get(o) is None or state[o].digest != zone_digests.get(o)}
            first: set[str] = set()
            skips = dict(extra_skips)
            legacy: dict[str, dnssd.ServiceInstance] = {}
            changed = 0
            for sid, svc in incoming.items():
                rec = services.get(sid)
                try:
                    digest = _service_digest(svc)
                except Exception:  # a field that cannot be formatted: checked the long way
                    digest = None
                e: _Entry | str | None = None
                if rec is not None and rec[0] == digest:
                    e = self._layout(svc, sid, _canonical_cells(svc.cells), digest, names[rec[2]])
                if not isinstance(e, _Entry):
                    if rec is not None:
                        dirty |= {names[i] for i in rec[1]}
                    e = self._entry(svc)
                    if isinstance(e, str):  # skipped (as it was, when it is not in the saved state)
                        changed += rec is not None
                        skips[sid] = e
                        continue
                    changed += 1
                    dirty |= e.zones
                    first.add(e.shard_zone)
                self._entries[sid] = e
                self._dropped += e.dropped
                for z in e.zones:
                    self._members[z].add(sid)
                if rec is not None:
                    legacy[sid] = e.svc.instance  # the version-1 zone on disk holds its name
            for sid, rec in services.items():
                if sid not in incoming:
                    changed += 1
                    dirty |= {names[i] for i in rec[1]}
            for sid, why in skips.items():
                log.warning("service %r cannot be published and is skipped: %s", sid, why)
                self._skipped[sid] = why
        except Exception:  # never worse than no saved state: render everything
            log.exception("restart from the saved state failed; rendering every zone")
            self.reset()
            return None
        self._state = state
        for o in self._served - dirty:
            self._rendered[o] = state[o].digest
        self._legacy.written = legacy
        self._legacy.dirty = changed > 0
        self._legacy.last_write = float("-inf")
        self.restarted_from_saved_state = True
        if not changed and not dirty:
            self._state_saved_at = self.clock()  # the saved state still says what the files hold
        log.info(
            "restart: %d services, %d changed since the saved state, %d zones to render", len(incoming), changed,
            len(dirty),
        )  # fmt: skip
        return self._write(dirty & self._served, generation, first)

    def _check_apex(self, apex: str) -> None:
        try:
            ok = geocell.validate_apex(apex) == self.apex
        except (geocell.GeoCellError, AttributeError) as e:
            raise RenderError(f"apex {apex!r}: {e}") from e
        if not ok:
            raise RenderError(f"snapshot is for apex {apex!r}, this publisher serves {self.apex!r}")

    def _changed(self, sid: str, svc: PublishedService) -> bool:
        e = self._entries.get(sid)
        return e is None or e.svc != svc

    def _legacy_ready(self, now: float) -> bool:
        return now - self._legacy.last_write >= self.settings.legacy_interval

    def _apply(
        self, upserts: list[PublishedService], removed: list[str], generation: int, extra_skips: dict | None = None
    ) -> PublishResult:
        with _collector_paused():  # 100k entries made at once: the collector's passes were a third of it
            return self._apply_paused(upserts, removed, generation, extra_skips)

    def _apply_paused(
        self, upserts: list[PublishedService], removed: list[str], generation: int, extra_skips: dict | None
    ) -> PublishResult:
        dirty: set[str] = set()
        first: set[str] = set()  # zones that gain instance records: written before the PTRs
        skips = dict(extra_skips or {})
        for sid in removed:
            self._skipped.pop(sid, None)
            old = self._entries.pop(sid, None)
            if old is not None:
                for z in old.zones:
                    self._members[z].discard(sid)
                dirty |= old.zones
                self._dropped -= old.dropped
                self._legacy.dirty = True
        for svc in upserts:
            sid = svc.instance.service_id
            new = self._entry(svc)
            old = self._entries.pop(sid, None)
            if old is not None:
                for z in old.zones:
                    self._members[z].discard(sid)
                dirty |= old.zones
                self._dropped -= old.dropped
            self._legacy.dirty = True
            if isinstance(new, str):
                skips[sid] = new
                continue
            self._skipped.pop(sid, None)
            self._entries[sid] = new
            self._dropped += new.dropped
            for z in new.zones:
                self._members[z].add(sid)
            dirty |= new.zones
            first.add(new.shard_zone)
        for sid, why in skips.items():
            if self._skipped.get(sid) != why:
                log.warning("service %r cannot be published and is skipped: %s", sid, why)
            self._skipped[sid] = why
        return self._write(dirty, generation, first)

    def _write(self, dirty: set[str], generation: int, first: set[str] = frozenset()) -> PublishResult:
        self.generation = generation
        now = self.clock()
        initial = self._state is None
        if initial:
            self._state = self._load_state()
            dirty = set(self._served)  # first call: compare every zone with what is on disk
            self._legacy.dirty = True
            self._legacy.last_write = float("-inf")
        # A zone whose last write failed (disk full, crash) is rendered again.
        dirty |= {o for o in self._served if self._rendered.get(o) != getattr(self._state.get(o), "digest", None)}
        dirty |= {o for o, st in self._state.items() if st.resign_after is not None and st.resign_after <= now}
        dirty &= self._served
        legacy_now = (
            self.legacy_zone is not None
            and (self._legacy.dirty or self.legacy_zone in dirty)
            and (self._legacy_ready(now) or (self.legacy_zone in dirty and not self._legacy.dirty))
        )
        if self.legacy_zone is not None:
            dirty.discard(self.legacy_zone)
        written: list[str] = []
        nbytes = sigs = 0
        if legacy_now and not initial and dirty:
            # A change that finds the version-1 zone due: the change's own zones first, so its
            # answer does not wait for the version-1 zone (29 MB at 100k services). These shards keep
            # the version-1 PTRs they had, which point at names the version-1 zone already holds.
            pending = self._render_shards(dirty, first, generation, now)
            written += self._commit(pending)
            nbytes += sum(len(p.data) for p in pending)
            sigs += sum(p.signatures for p in pending)
            dirty = set()
        pending = []
        # The version-1 zone before the shards whose version-1 PTRs come with it (so a version-1
        # PTR never points at a name not yet written).
        if legacy_now:
            before = self._legacy.written
            after = {sid: e.svc.instance for sid, e in self._entries.items()}
            self._legacy.written = after
            for sid in before.keys() ^ after.keys():
                if sid in self._entries:
                    dirty |= set(self._entries[sid].ptr_cells)
            p = self._render_zone(self.legacy_zone, generation, now)
            if p is not None:
                pending.append(p)
            self._legacy.dirty = False
            self._legacy.last_write = now
        pending += self._render_shards(dirty, first, generation, now)
        written += self._commit(pending)
        written = list(dict.fromkeys(written))  # a shard may be written in both steps
        nbytes += sum(len(p.data) for p in pending)
        sigs += sum(p.signatures for p in pending)
        if initial or legacy_now or now - self._state_saved_at >= RESTART_STATE_INTERVAL_S:
            self._save_restart_state(now)
        removed = []
        for origin in sorted(self._stale):  # zones no longer served (found when the state was loaded)
            try:
                os.unlink(self.zone_dir / zone_file_name(origin))
            except FileNotFoundError:
                pass
            self._state.pop(origin, None)
            removed.append(origin)
        self._stale = set()
        if written or removed:
            log.info("generation %d: wrote %d zones (%d bytes), removed %s", generation, len(written), nbytes, removed)
        self.last = PublishResult(
            generation,
            tuple(written),
            tuple(removed),
            {o: self._state[o].serial for o in self.origins() if o in self._state},
            self._dropped,
            tuple(sorted(self._skipped.items())),
            nbytes,
            sigs,
            bool(self.legacy_zone and self._legacy.dirty),
        )
        return self.last

    def _render_shards(self, dirty: set[str], first: set[str], generation: int, now: float) -> list[_Pending]:
        """Render (and sign) the zones in ``dirty`` that changed; shards gaining instance records
        come before those holding PTRs, so a new PTR finds its SRV/TXT already written."""
        order = sorted(dirty, key=lambda o: (o not in first, o == self.apex, o))
        preps = [p for p in (self._prepare_zone(o, generation, now) for o in order) if p is not None]
        self._sign_prepared(preps, now)
        return [self._finish_zone(p, generation) for p in preps]

    def _render_zone(self, origin: str, generation: int, now: float) -> _Pending | None:
        """Render one zone; None if its records (and due signatures) are what the disk holds."""
        prep = self._prepare_zone(origin, generation, now)
        if prep is None:
            return None
        self._sign_prepared([prep], now)
        return self._finish_zone(prep, generation)

    def _prepare_zone(self, origin: str, generation: int, now: float) -> _Prepared | None:
        body_lines = self._lines(origin)
        body = "\n".join(body_lines) + "\n"
        signed = self.signer is not None and origin != self.legacy_zone
        digest = hashlib.sha256(((self._sign_tag if signed else "") + body).encode()).hexdigest()
        self._rendered[origin] = digest
        prev = self._state.get(origin)
        if prev is not None and prev.digest == digest and (prev.resign_after is None or prev.resign_after > now):
            return None
        serial = self.next_serial(prev.serial if prev else None)
        cache = None
        if signed:
            cache = self._sigs.get(origin)
            if cache is None or not cache.loaded:
                cache = self._sigs[origin] = self._cache_from_disk(origin, prev)
        return _Prepared(origin, body_lines, digest, serial, self._soa(origin, serial), cache)

    def _sign_prepared(self, preps: list[_Prepared], now: float) -> None:
        """Sign the prepared zones that need it: in worker processes when many zones need many
        new signatures (a first publication, new keys), in this process otherwise."""
        todo = [p for p in preps if p.cache is not None]
        if not todo:
            return
        assert self.signer is not None
        fresh = sum(1 for p in todo if not p.cache.entries)
        if self.sign_processes > 1 and fresh >= PARALLEL_SIGNING_MIN_ZONES:
            from .signer import sign_many

            t0 = time.monotonic()
            jobs = [(p.origin, [p.soa, *p.body_lines], p.cache) for p in todo]
            try:
                done = sign_many(self.signer, jobs, now, self.sign_processes)
            except (RuntimeError, OSError) as e:  # signed here instead; the files are the same
                log.warning("signing in worker processes failed (%s); signing in this process", e)
            else:
                for p, (z, cache) in zip(todo, done, strict=True):
                    p.signed, p.cache = z, cache
                    self._sigs[p.origin] = cache
                self.zones_signed_in_workers += len(todo)
                log.info(
                    "signed %d zones in %d processes in %.1f s", len(todo), self.sign_processes, time.monotonic() - t0
                )
                return
        for p in todo:
            p.signed = self.signer.sign(p.origin, [p.soa, *p.body_lines], p.cache, now)

    def _finish_zone(self, p: _Prepared, generation: int) -> _Pending:
        tail, resign, made = "", None, 0
        if p.signed is not None:
            tail = "; signed\n" + "\n".join(p.signed.lines) + "\n"
            resign, made = p.signed.resign_after, p.signed.signatures_made
        header = (
            f"{ZONE_MARKER} {p.origin}: written by the registry, do not edit\n"
            f"; generation: {generation} by {self.writer}\n"
            f"; serial: {p.serial}\n"
            f"; body-sha256: {p.digest}\n"
            + (f"; resign-after: {resign}\n" if resign is not None else "; unsigned\n")
            + f"$ORIGIN {p.origin}.\n"
        )
        # The digest is of the full-form body (what the publisher renders); the file is compact.
        data = (header + "\n".join(compact_lines([p.soa, *p.body_lines], p.origin)) + "\n" + tail).encode()
        return _Pending(p.origin, data, _ZoneState(p.serial, p.digest, resign), made)

    def _commit(self, pending: list[_Pending]) -> list[str]:
        """Write rendered zones atomically, in order: every file is whole (old or new) at every
        moment. The data reaches the disk before any rename (one syncfs for a large batch)."""
        tmps: list[tuple[str, _Pending]] = []
        try:
            for p in pending:
                fd, tmp = tempfile.mkstemp(dir=self.zone_dir, prefix=f".{zone_file_name(p.origin)}.", suffix=".tmp")
                tmps.append((tmp, p))
                with os.fdopen(fd, "wb") as f:
                    f.write(p.data)
                    if len(pending) <= SYNCFS_BATCH or not _syncfs_available():
                        f.flush()
                        os.fsync(f.fileno())
                os.chmod(tmp, 0o644)
            if len(pending) > SYNCFS_BATCH and _syncfs_available():
                _syncfs(self.zone_dir)
            done = []
            for tmp, p in tmps:
                replace_file(tmp, self.zone_dir / zone_file_name(p.origin))
                self._state[p.origin] = p.state
                done.append(p.origin)
            if done:
                dfd = os.open(self.zone_dir, os.O_RDONLY)
                try:
                    os.fsync(dfd)
                finally:
                    os.close(dfd)
            return done
        finally:
            for tmp, _ in tmps:
                if os.path.exists(tmp):
                    os.unlink(tmp)

    def _cache_from_disk(self, origin: str, prev: _ZoneState | None) -> SignatureCache:
        """Signatures of the file on disk, so a restarted publisher re-signs only what changed."""
        if prev is None or prev.resign_after is None:
            return SignatureCache(loaded=True)
        try:
            text = (self.zone_dir / zone_file_name(origin)).read_text(encoding="utf-8")
            return signatures_from_text(text, origin, self.signer.tags)
        except (OSError, UnicodeDecodeError, ValueError) as e:  # unreadable or edited: sign it afresh
            log.warning("zone %s: its signatures cannot be read back (%s); signing it afresh", origin, e)
            return SignatureCache(loaded=True)

    def status(self) -> dict:
        """What /health shows about DNS publication."""
        last = self.last
        return {
            "zones": len(self._served),
            "services": len(self._entries),
            "cursor": self.cursor,
            "skipped": [{"service_id": s, "reason": r} for s, r in sorted(self._skipped.items())],
            "legacy_pending": bool(last and last.legacy_pending),
            "signed": self.signer is not None,
        }


def publisher_from_registry(
    registry_settings: object, zone_dir: str, config: str | None = None, keys: str | None = None
) -> ZonePublisher:
    """Factory for the registry's ``openflame.publishers`` entry point ``dns``.

    Registry settings: ``publisher = "dns"``, ``publisher_options = {zone_dir = "...", config = "dns.toml",
    keys = "keys/"}`` (``config`` defaults to ``$OPENFLAME_DNS_CONFIG``; ``keys`` only for DNSSEC:
    the registry process then signs the zones and needs the private key files).
    """
    from .keys import find_keys
    from .settings import load_settings

    settings = load_settings(config)
    apex = getattr(registry_settings, "apex", None)
    if apex is not None and geocell.validate_apex(str(apex)) != settings.apex:
        raise SettingsError(f"registry apex {apex!r} differs from the DNS settings' apex {settings.apex!r}")
    return ZonePublisher(zone_dir, settings, find_keys(keys) if keys else ())
