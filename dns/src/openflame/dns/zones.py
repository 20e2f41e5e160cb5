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

The publisher is :class:`ZonePublisher`, composed of the halves in their own modules:
:mod:`~openflame.dns.layout` (which zone a record goes in), :mod:`~openflame.dns.records` (the
record text), :mod:`~openflame.dns.zonefiles` (the files, their headers and lock),
:mod:`~openflame.dns.restart` (the restart cache) and :mod:`~openflame.dns.legacy` (the version-1
zone). The names other code uses are importable from here as before.
"""

from __future__ import annotations

import hashlib
import logging
import os
import socket
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from openflame.protocol import geocell
from openflame.protocol.dnssd import SERVICE_TYPE
from openflame.protocol.publication import PublishedChanges, PublishedService, PublishedSet

from .keys import ZoneKey
from .layout import ZoneLayout, _Entry, instance_zone, legacy_instance_zone, shard_origin
from .legacy import LegacyZone, _Legacy
from .records import ZoneRecords, compact_lines
from .restart import (
    RESTART_STATE_FILE,
    RESTART_STATE_FORMAT,
    RESTART_STATE_INTERVAL_S,
    RestartCache,
    _code_fingerprint,
    _collector_paused,
)
from .settings import DnsSettings, SettingsError
from .signer import SignatureCache, SignedZone, ZoneSigner
from .zonefiles import (
    HEADER_LINES,
    LOCK_FILE,
    SYNCFS_BATCH,
    ZONE_MARKER,
    PublisherBusy,
    ZoneFiles,
    _Pending,
    _ZoneState,
    replace_file,
    zone_file_name,
)

__all__ = [
    "HEADER_LINES",
    "LOCK_FILE",
    "PARALLEL_SIGNING_MIN_ZONES",
    "RESTART_STATE_FILE",
    "RESTART_STATE_FORMAT",
    "RESTART_STATE_INTERVAL_S",
    "SYNCFS_BATCH",
    "ZONE_MARKER",
    "PublishResult",
    "PublisherBusy",
    "RenderError",
    "StaleChanges",
    "ZonePublisher",
    "compact_lines",
    "instance_zone",
    "legacy_instance_zone",
    "publisher_from_registry",
    "replace_file",
    "shard_origin",
    "zone_file_name",
]

log = logging.getLogger(__name__)

#: Zones needing all their signatures made (first publication, new keys) from which the
#: publisher signs in worker processes, one per core (``sign_processes``).
PARALLEL_SIGNING_MIN_ZONES = 64


class RenderError(ValueError):
    """The snapshot as a whole cannot be rendered (wrong apex, unreadable); nothing was written."""


class StaleChanges(RuntimeError):
    """A change set does not apply on top of the publisher's state; send a snapshot instead."""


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


class ZonePublisher(ZoneLayout, ZoneRecords, ZoneFiles, RestartCache, LegacyZone):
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

    def _replace(self, src: str, dst: Path) -> None:
        replace_file(src, dst)  # looked up here at each call: the crash tests replace it in this module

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
        legacy_now = self._legacy_due(dirty, now)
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
            pending += self._legacy_render(dirty, generation, now)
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
