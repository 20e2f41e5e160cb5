"""What the registry publishes: current manifests, their refresh, the DNS snapshot and the
changes since a cursor.

**Change tracking.** Every write transaction that changes what DNS shows of a service (its host,
port, manifest digest or version, its deregistration, or its lease becoming live or lapsed at
that moment) takes the next value of one counter (``registry_state.change_seq``, bumped under
a row lock, so values are handed out in commit order) and stamps it on the service's
``change_seq``. It happens at flush time (:func:`_track_changes`), for every code path that
writes a ``Service`` through the ORM, so no caller has to remember it. A publisher at cursor
``c`` gets every service with ``change_seq > c``, plus those whose lease lapsed since its last
look: :meth:`PublicationMixin.published_changes`. A row that cannot be published (a host from
before the protocol's host grammar) is skipped and reported, never stops the others.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass

from sqlalchemy import event, inspect, or_, select
from sqlalchemy.orm import Session

from openflame.protocol import dnssd, levels
from openflame.protocol.manifest import Coverage
from openflame.protocol.publication import PublishedChanges, PublishedService, PublishedSet

from ..models import Organization, RegistryState, Service, ServiceCell
from .base import RegistryError, StoreBase

log = logging.getLogger("openflame.registry")

CHANGE_KEY = "change_seq"
#: Columns whose change changes what DNS shows of a service (cells change only with a new version).
_TRACKED = ("host", "port", "manifest_sha256", "version", "deregistered_at")


def _bump(session: Session) -> int:
    """The next change number, inside the caller's transaction (row-locked on PostgreSQL; SQLite
    writers are serialised at BEGIN), so numbers become visible in the order they were taken."""
    with session.no_autoflush:
        row = session.get(RegistryState, CHANGE_KEY, with_for_update=True)
        if row is None:
            row = RegistryState(key=CHANGE_KEY, value="0")
            session.add(row)
        row.value = str(int(row.value) + 1)
        return int(row.value)


def _track_changes(session: Session, _ctx, _instances) -> None:
    store = session.info.get("openflame_store")
    if store is None:
        return
    now = store.clock()
    changed = [o for o in session.new if isinstance(o, Service)]
    for o in session.dirty:
        if not isinstance(o, Service):
            continue
        attrs = inspect(o).attrs
        if any(attrs[a].history.has_changes() for a in _TRACKED):
            changed.append(o)
            continue
        lease = attrs.lease_expires_at.history
        if lease.has_changes():
            old = lease.deleted[0] if lease.deleted else None
            if old is None or (old > now) != (o.lease_expires_at > now):  # lapsed <-> live
                changed.append(o)
    if changed:
        seq = _bump(session)
        for o in changed:
            o.change_seq = seq


event.listen(Session, "before_flush", _track_changes)


def _level_hint(spec_json: str | None) -> dnssd.LevelHint | None:
    """The DNS level hint of a service's registered coverage (docs/protocol.md section 6.1). The
    spec is parsed only when it names levels: a service without levels costs a substring test."""
    if not spec_json or '"levels"' not in spec_json:
        return None
    try:
        cov = json.loads(spec_json).get("coverage") or {}
        return levels.level_hint(Coverage.model_validate(cov)) if cov.get("levels") else None
    except ValueError as e:  # a spec from before a stricter rule: published without a hint, never dropped
        log.warning("a registered coverage gives no level hint: %s", str(e).splitlines()[0])
        return None


@dataclass(frozen=True)
class Publication:
    """One hand-over to the publisher: a snapshot or a change set, computed at ``as_of``."""

    snapshot: PublishedSet | None
    changes: PublishedChanges | None
    as_of: float  # the store clock the liveness of every service was judged at
    next_expiry: float | None  # the earliest lease expiry among the live services after it
    skipped: tuple[tuple[str, str], ...] = ()  # (service id, why) rows that cannot be published

    @property
    def cursor(self) -> int:
        return self.snapshot.cursor if self.snapshot is not None else self.changes.cursor  # type: ignore[union-attr]

    @property
    def empty(self) -> bool:
        return self.changes is not None and not self.changes.upserts and not self.changes.removed


class PublicationMixin(StoreBase):
    def manifest(self, service_id: str) -> tuple[bytes, str, float] | None:
        """The current manifest document of a live service: (bytes, sha256, expires_at)."""
        now = self.clock()
        with self._read() as s:
            svc = s.scalar(select(Service).where(Service.service_id == service_id))
        if svc is None or svc.deregistered_at is not None or svc.lease_expires_at <= now or svc.manifest_doc is None:
            return None
        return svc.manifest_doc, svc.manifest_sha256 or "", svc.manifest_expires_at or now

    def refresh_manifests(self, all_services: bool = False) -> int:
        """Re-sign manifests that expire within the refresh window (or all, after a key rotation)."""
        now = self.clock()
        limit = now + self.settings.manifest_refresh_seconds
        count = 0
        with self._write() as s:
            q = select(Service).where(Service.deregistered_at.is_(None), Service.manifest_doc.is_not(None))
            if not all_services:
                q = q.where(Service.manifest_expires_at < limit)
            for svc in s.scalars(q.with_for_update()):
                try:
                    with s.begin_nested():  # one service that can no longer be signed blocks no other
                        self._sign(s, svc, s.get(Organization, svc.org_id), now)
                    count += 1
                except RegistryError as e:
                    log.warning("service %s is no longer signed: %s", svc.service_id, e.message)
                    svc.manifest_doc, svc.manifest_sha256 = None, None
        return count

    def next_generation(self) -> int:
        with self._write() as s:
            row = s.get(RegistryState, "generation")
            if row is None:
                row = RegistryState(key="generation", value="0")
                s.add(row)
            row.value = str(int(row.value) + 1)
            return int(row.value)

    def change_cursor(self) -> int:
        """The newest change number handed out (cheap: one row)."""
        with self._read() as s:
            row = s.get(RegistryState, CHANGE_KEY)
            return int(row.value) if row is not None else 0

    def _rows(self, s: Session, where) -> list:
        return s.execute(
            select(
                Service.id,
                Service.service_id,
                Service.host,
                Service.port,
                Service.manifest_sha256,
                Service.version,
                Service.lease_expires_at,
                Service.deregistered_at,
                Service.spec_json,
            )
            .where(where)
            .order_by(Service.service_id)
        ).all()

    def _cells(self, s: Session, pks: list[int]) -> dict[int, list[str]]:
        cells: dict[int, list[str]] = {}
        for i in range(0, len(pks), 1000):
            for pk, cell in s.execute(
                select(ServiceCell.service_pk, ServiceCell.cell).where(ServiceCell.service_pk.in_(pks[i : i + 1000]))
            ):
                cells.setdefault(pk, []).append(cell)
        return cells

    def _published(self, rows: list, cells: dict[int, list[str]], now: float):
        """(live services as DNS shows them, ids no longer published, skipped rows)."""
        live: list[PublishedService] = []
        gone: list[str] = []
        skipped: list[tuple[str, str]] = []
        for pk, sid, host, port, sha, version, lease, dereg, spec_json in rows:
            if dereg is not None or lease <= now or sha is None:  # unsigned (revoked key, lapsed domain): not published
                gone.append(sid)
                continue
            try:
                hint = _level_hint(spec_json)
                inst = dnssd.ServiceInstance(sid, host, port, self._manifest_url(sid), sha, version, hint)
            except (dnssd.RecordError, ValueError) as e:
                skipped.append((sid, str(e)))
                gone.append(sid)
                continue
            live.append(PublishedService(inst, tuple(sorted(cells.get(pk, [])))))
        for sid, why in skipped:
            log.warning("service %s cannot be published and is skipped: %s", sid, why)
        return live, gone, tuple(skipped)

    def _next_expiry(self, s: Session, now: float) -> float | None:
        return s.scalar(
            select(Service.lease_expires_at)
            .where(Service.deregistered_at.is_(None), Service.lease_expires_at > now)
            .order_by(Service.lease_expires_at)
            .limit(1)
        )

    def published_snapshot(self) -> Publication:
        """The whole published set, with the change cursor it reflects."""
        generation = self.next_generation()
        with self._read() as s:
            # The cursor first: a change committed after it is in the set and handed over again
            # with the next change set (harmless); one before it is always in the set.
            row = s.get(RegistryState, CHANGE_KEY)
            cursor = int(row.value) if row is not None else 0
            now = self.clock()
            rows = self._rows(s, (Service.deregistered_at.is_(None)) & (Service.lease_expires_at > now))
            cells = self._cells(s, [r[0] for r in rows])
            next_expiry = self._next_expiry(s, now)
        live, _gone, skipped = self._published(rows, cells, now)
        snap = PublishedSet(self.settings.apex, generation, tuple(live), cursor)
        return Publication(snap, None, now, next_expiry, skipped)

    def published_changes(self, since: int, since_time: float) -> Publication:
        """What changed after cursor ``since`` and clock reading ``since_time`` (the previous
        publication's ``as_of``): services changed since, and leases that lapsed since."""
        with self._read() as s:
            row = s.get(RegistryState, CHANGE_KEY)
            cursor = int(row.value) if row is not None else 0
            now = max(self.clock(), since_time)
            rows = self._rows(
                s,
                or_(
                    Service.change_seq > since,
                    (Service.lease_expires_at > since_time) & (Service.lease_expires_at <= now),
                ),
            )
            live_pks = [r[0] for r in rows if r[7] is None and r[6] > now]
            cells = self._cells(s, live_pks)
            next_expiry = self._next_expiry(s, now)
        live, gone, skipped = self._published(rows, cells, now)
        generation = self.next_generation() if rows else 0
        changes = PublishedChanges(self.settings.apex, generation, since, max(cursor, since), tuple(live), tuple(gone))
        return Publication(None, changes, now, next_expiry, skipped)

    def published_set(self) -> tuple[PublishedSet, float | None]:
        """The live services as DNS shows them, and the earliest lease expiry among them."""
        p = self.published_snapshot()
        return p.snapshot, p.next_expiry  # type: ignore[return-value]
