"""Publication of the published set to DNS: one publisher among the registry processes, change
sets between snapshots, lease sweeping and manifest refresh.

**One publisher.** Several registry processes may serve the API against one database; exactly one
of them publishes at a time (:class:`PublisherLease`: a PostgreSQL advisory lock held on a
dedicated connection, or, on SQLite, a lock file). A process that dies loses it at once (the
database closes its session); one that hangs loses it after ``publisher_lease_seconds`` (the
server's ``idle_session_timeout`` on that connection). The others poll for it and take over;
the new publisher starts from a snapshot, so nothing its predecessor did or missed is lost or
doubled. The lease is checked again inside the zone directory's write lock, before every write
(the publisher's ``fence``), so two processes never write zones at once. While held, a heartbeat
thread keeps the lease's session busy, so a long publication (a first one at 100k signed services
takes longer than a lease) does not lose it; a stopped process stops its heartbeat too, and one
whose publication thread has not checked the lease for ``BUSY_LIMIT_LEASES`` leases lets it go.

**Change sets.** The publishing process wakes on its own changes (:meth:`PublicationWorker.notify`)
and polls the store's change cursor every ``poll_seconds`` for those made by other processes;
after ``debounce_seconds`` it hands the publisher the changes since its cursor
(``store.published_changes``), or a snapshot the first time, after a hand-over, or when the
publisher cannot take change sets. A sweep every ``sweep_seconds`` re-signs manifests close to
expiry, publishes leases that lapsed, and lets the publisher do its periodic work
(``maintain()``: signatures, the version-1 zone). A failed publication is retried with backoff;
the previous zones stay served meanwhile.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import os
import socket
import threading
import time
from pathlib import Path
from typing import Any

from sqlalchemy import create_engine, text
from sqlalchemy.pool import NullPool

from openflame.common import plugins
from openflame.common.files import write_atomic
from openflame.protocol.health import DnsPublicationStatus
from openflame.protocol.publication import PublishedSet, Publisher

from .settings import RegistrySettings
from .store import RegistryStore
from .store.publication import Publication

log = logging.getLogger("openflame.registry.publication")


class LeaseLost(RuntimeError):
    """This process no longer holds the right to publish."""


#: A publication thread that has not checked the lease for this many leases (and at least ten
#: minutes) is taken for stuck: the heartbeat stops, and the server ends the session after a lease.
BUSY_LIMIT_LEASES = 40


class PublisherLease:
    """The right to publish, held by at most one registry process per apex and database."""

    def __init__(self, store: RegistryStore, settings: RegistrySettings) -> None:
        self.seconds = settings.publisher_lease_seconds
        digest = hashlib.sha256(f"openflame-publisher:{settings.apex}".encode()).digest()
        self.key = int.from_bytes(digest[:8], "big", signed=True)  # a bigint advisory-lock key per apex
        self.postgis = store.postgis
        self.url = settings.db_url
        self.lock_path = settings.data_dir / f"publisher-{settings.apex}.lock"
        self._conn = None
        self._engine = None
        self._fd: int | None = None
        self._mutex = threading.Lock()
        self.held = False
        self._last_check = time.monotonic()
        self.busy_limit = max(600.0, BUSY_LIMIT_LEASES * self.seconds)

    def _heartbeat(self, conn: object) -> None:
        """Keep the lease's session from ``idle_session_timeout`` while this process holds it."""
        while True:
            time.sleep(self.seconds / 4)
            with self._mutex:
                if not self.held or self._conn is not conn:
                    return  # released or dropped (a new lease starts its own heartbeat)
                if time.monotonic() - self._last_check > self.busy_limit:
                    continue  # the publication thread looks stuck: let the server end the session
                try:
                    self._conn.execute(text("SELECT 1"))
                except Exception:
                    continue  # check() reports it and drops the lease

    def try_acquire(self) -> bool:
        with self._mutex:
            if self.held:
                return True
            try:
                self.held = self._acquire_pg() if self.postgis else self._acquire_file()
                if self.held and self.postgis:
                    self._last_check = time.monotonic()
                    threading.Thread(
                        target=self._heartbeat, args=(self._conn,), name="openflame-lease-heartbeat", daemon=True
                    ).start()
            except Exception as e:  # the database is away: stay standby, try again later
                log.warning("cannot reach the database to take the publisher lease: %s", e)
                self._drop()
                self.held = False
            return self.held

    def _acquire_pg(self) -> bool:
        if self._conn is None:
            self._engine = create_engine(self.url, poolclass=NullPool)
            self._conn = self._engine.connect().execution_options(isolation_level="AUTOCOMMIT")
            tag = f"openflame-publisher {socket.gethostname()}:{os.getpid()}"[:63]
            self._conn.execute(text("SELECT set_config('application_name', :t, false)"), {"t": tag})
        got = bool(self._conn.execute(text("SELECT pg_try_advisory_lock(:k)"), {"k": self.key}).scalar())
        if got:
            # A hung holder: the server ends its idle session, and the lock with it, after a lease.
            ms = int(self.seconds * 1000)
            self._conn.execute(text(f"SET idle_session_timeout = {ms}"))
        return got

    def _acquire_file(self) -> bool:
        self.lock_path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return False
        os.ftruncate(fd, 0)
        os.write(fd, f"{socket.gethostname()}:{os.getpid()}\n".encode())
        self._fd = fd
        return True

    def check(self) -> None:
        """Raise :class:`LeaseLost` unless this process holds the lease right now (also the
        heartbeat that keeps the database session from timing out)."""
        with self._mutex:
            if not self.held:
                raise LeaseLost("this process is not the publisher")
            self._last_check = time.monotonic()
            if not self.postgis:
                return
            try:
                ok = self._conn.execute(
                    text(
                        "SELECT count(*) FROM pg_locks WHERE locktype = 'advisory' AND granted "
                        "AND pid = pg_backend_pid() AND ((classid::bigint << 32) | objid::bigint) = :k"
                    ),
                    {"k": self.key},
                ).scalar()
            except Exception as e:
                self._drop()
                raise LeaseLost(f"the publisher lease's database session is gone: {e}") from e
            if not ok:
                self._drop()
                raise LeaseLost("the publisher lease is no longer held")

    def _drop(self) -> None:
        self.held = False
        if self._conn is not None:
            try:
                self._conn.close()
            except Exception:
                pass
            self._conn = None
        if self._engine is not None:
            self._engine.dispose()
            self._engine = None
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def release(self) -> None:
        with self._mutex:
            if self.held and self.postgis and self._conn is not None:
                try:
                    self._conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": self.key})
                except Exception:
                    pass
            self._drop()


class JsonFilePublisher:
    """Writes each snapshot to a JSON file atomically (debugging, tests, external tooling)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def publish(self, snapshot: PublishedSet) -> None:
        doc = {
            "apex": snapshot.apex,
            "generation": snapshot.generation,
            "services": [
                {
                    "service_id": p.instance.service_id,
                    "host": p.instance.host,
                    "port": p.instance.port,
                    "manifest_url": p.instance.manifest_url,
                    "manifest_sha256": p.instance.manifest_sha256,
                    "manifest_version": p.instance.manifest_version,
                    "cells": list(p.cells),
                    **({"level_hint": p.instance.level_hint.txt_strings()} if p.instance.level_hint else {}),
                }
                for p in snapshot.services
            ],
        }
        write_atomic(self.path, json.dumps(doc, indent=1).encode())


class NullPublisher:
    def publish(self, snapshot: PublishedSet) -> None:
        pass


def load_publisher(settings: RegistrySettings) -> Publisher:
    """'json' and 'none' are built in; other names come from the ``openflame.publishers`` group,
    whose entry points are factories ``f(settings, **publisher_options) -> Publisher``."""
    name, opts = settings.publisher, dict(settings.publisher_options)
    if name == "json":
        return JsonFilePublisher(Path(opts.get("path", settings.data_dir / "published.json")))
    if name == "none":
        return NullPublisher()
    try:
        factory = plugins.load("publisher", name, {}, "openflame.publishers")
    except plugins.PluginError as e:
        raise ValueError(f"{e} (and json, none); install the part that provides it (e.g. openflame-dns)") from e
    return factory(settings, **opts)


class PublicationWorker:
    def __init__(self, store: RegistryStore, publisher: Publisher, settings: RegistrySettings) -> None:
        self.store, self.publisher, self.settings = store, publisher, settings
        self._report_warned = False
        self.lease = PublisherLease(store, settings)
        self.incremental = callable(getattr(publisher, "apply_changes", None))
        if hasattr(publisher, "fence"):
            publisher.fence = self.lease.check  # checked inside the zone directory's write lock
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._next_expiry: float | None = None
        self._last_sweep = 0.0
        self._cursor: int | None = None  # what the publisher holds; None: a snapshot is due
        self._as_of = 0.0
        self.published = 0  # hand-overs that succeeded
        self.last_error: str | None = None
        self.last_snapshot: PublishedSet | None = None
        self.last: Publication | None = None
        self._row_skips: dict[str, str] = {}
        self.became_publisher_at: float | None = None

    @property
    def role(self) -> str:
        return "publisher" if self.lease.held else "standby"

    def notify(self) -> None:
        self._wake.set()

    def publish_now(self) -> Publication | None:
        """Hand the publisher what changed since its cursor (a snapshot when it holds nothing).
        Only the lease holder publishes; others return None."""
        with self._lock:
            if not self.lease.try_acquire():
                return None
            self.lease.check()
            if self._cursor is None or not self.incremental:
                pub = self.store.published_snapshot()
                self.publisher.publish(pub.snapshot)
                self.last_snapshot = pub.snapshot
            else:
                pub = self.store.published_changes(self._cursor, self._as_of)
                if not pub.empty:
                    try:
                        self.publisher.apply_changes(pub.changes)
                    except Exception:
                        self._cursor = None  # the publisher's state is in doubt: a snapshot next
                        raise
            self._cursor, self._as_of, self._next_expiry = pub.cursor, pub.as_of, pub.next_expiry
            self.last = pub
            # Rows the store could not publish stay reported until they change.
            if pub.snapshot is not None:
                self._row_skips = {}
            else:
                for svc in pub.changes.upserts:
                    self._row_skips.pop(svc.instance.service_id, None)
                for sid in pub.changes.removed:
                    self._row_skips.pop(sid, None)
            self._row_skips.update(dict(pub.skipped))
            if not pub.empty:
                self.published += 1
                n = len(pub.snapshot.services) if pub.snapshot else len(pub.changes.upserts) + len(pub.changes.removed)
                kind = "snapshot" if pub.snapshot else "changes"
                log.info("published %s at cursor %d: %d services", kind, pub.cursor, n)
            self.last_error = None
            return pub

    def _lost(self, why: str) -> None:
        log.warning("no longer the publisher: %s", why)
        self.lease.release()
        self._cursor = None
        reset = getattr(self.publisher, "reset", None)
        if callable(reset):
            reset()  # another process may write next; start from the disk and a snapshot

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="openflame-publication", daemon=True)
        self._thread.start()
        self.notify()  # publish once at start: DNS converges to the database after a restart

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self.lease.release()

    def _sweep(self) -> None:
        now = self.store.clock()
        self._last_sweep = now
        try:
            if self.store.refresh_manifests():
                self._wake.set()
        except Exception as e:  # keep sweeping; the error is visible on /health
            self.last_error = f"manifest refresh failed: {e}"
            log.exception("manifest refresh failed")
        if self._next_expiry is not None and now >= self._next_expiry:
            self._wake.set()
        maintain = getattr(self.publisher, "maintain", None)
        if callable(maintain) and self._cursor is not None:
            try:
                with self._lock:
                    maintain()
            except LeaseLost as e:
                self._lost(str(e))
            except Exception as e:
                self.last_error = f"publisher maintenance failed: {e}"
                log.exception("publisher maintenance failed")

    def _run(self) -> None:
        backoff = 0.5
        last_check = 0.0
        while not self._stop.is_set():
            if not self.lease.held:
                if not self.lease.try_acquire():
                    self._stop.wait(min(1.0, self.lease.seconds / 3))
                    continue
                log.info("this process is now the publisher")
                self.became_publisher_at = time.time()
                self._cursor = None
                self._wake.set()
            if time.monotonic() - last_check >= self.lease.seconds / 3:
                last_check = time.monotonic()
                try:
                    self.lease.check()  # and the heartbeat that keeps the session alive
                except LeaseLost as e:
                    self._lost(str(e))
                    continue
            until_sweep = self.settings.sweep_seconds - (self.store.clock() - self._last_sweep)
            timeout = max(0.05, min(until_sweep, self.settings.poll_seconds, self.lease.seconds / 3))
            woke = self._wake.wait(timeout)
            if self._stop.is_set():
                break
            if self.store.clock() - self._last_sweep >= self.settings.sweep_seconds:
                self._sweep()
            if not woke and not self._wake.is_set():
                try:  # changes made through another registry process
                    if self._cursor is None or self.store.change_cursor() == self._cursor:
                        continue
                except Exception as e:
                    self.last_error = f"cannot read the change cursor: {e}"
                    continue
            time.sleep(self.settings.debounce_seconds)  # gather a burst of changes into one hand-over
            self._wake.clear()
            try:
                self.publish_now()
                backoff = 0.5
            except LeaseLost as e:
                self._lost(str(e))
            except Exception as e:
                self.last_error = f"publication failed: {e}"
                log.exception("publication failed; retrying in %.1f s", backoff)
                self._stop.wait(backoff)
                backoff = min(backoff * 2, 30.0)
                self._wake.set()

    def _publisher_report(self, report: Any) -> dict[str, Any] | None:
        """The publisher's own report (``publication.dns`` of /health), or None when a publisher
        plug-in raises or reports another shape than protocol.health's DnsPublicationStatus: the
        plug-in's fault is logged and /health still answers."""
        try:
            return DnsPublicationStatus.model_validate(report()).model_dump(mode="json")
        except Exception as e:  # a plug-in's code: anything may come out of it
            if not self._report_warned:
                log.warning("publisher %s: its status report is left out of /health: %s",
                            type(self.publisher).__name__, str(e)[:300])  # fmt: skip
                self._report_warned = True
            return None

    def status(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "role": self.role,
            "published": self.published,
            "cursor": self._cursor,
            "generation": self.last_snapshot.generation if self.last_snapshot else None,
            "services": len(self.last_snapshot.services) if self.last_snapshot else None,
            "last_error": self.last_error,
            "skipped": [{"service_id": s, "reason": r} for s, r in sorted(self._row_skips.items())],
        }
        pub_status = getattr(self.publisher, "status", None)
        dns = self._publisher_report(pub_status) if callable(pub_status) else None
        if dns is not None:
            out["dns"] = dns
            if self.lease.held and dns.get("services") is not None:
                out["services"] = dns["services"]
            seen = {s["service_id"] for s in out["skipped"]}
            out["skipped"] += [s for s in dns.get("skipped", []) if s["service_id"] not in seen]
        return out
