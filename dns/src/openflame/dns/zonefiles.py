"""The zone files on disk: their names and headers, the directory's write lock, the serials, and
the atomic, in-order writes (one syncfs for a large batch)."""

from __future__ import annotations

import ctypes
import fcntl
import logging
import os
import re
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from .records import compact_lines
from .signer import SignatureCache, signatures_from_text

if TYPE_CHECKING:
    from .zones import _Prepared

log = logging.getLogger("openflame.dns.zones")  # one logger for the publisher, whichever module

ZONE_MARKER = "; openflame-dns zone"
HEADER_LINES = 6
_SERIAL_RE = re.compile(r"^; serial: (\d+)$", re.M)
_BODY_RE = re.compile(r"^; body-sha256: ([0-9a-f]{64})$", re.M)
_RESIGN_RE = re.compile(r"^; resign-after: (\d+)$", re.M)
LOCK_FILE = ".openflame-publisher.lock"
#: A publication writing more files than this syncs the file system once instead of each file.
SYNCFS_BATCH = 8


class PublisherBusy(RuntimeError):
    """Another process holds the zone directory's write lock."""


def zone_file_name(origin: str) -> str:
    return f"db.{origin}"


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


def replace_file(src: str, dst: Path) -> None:
    """The rename that makes a zone file current (a seam for the crash test)."""
    os.replace(src, dst)


class ZoneFiles:
    """The file half of a publisher (a mixin of :class:`~openflame.dns.zones.ZonePublisher`, which
    sets ``zone_dir``, ``clock``, ``fence``, ``writer``, ``signer`` and holds ``_state``)."""

    def _replace(self, src: str, dst: Path) -> None:
        replace_file(src, dst)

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
                self._replace(tmp, self.zone_dir / zone_file_name(p.origin))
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
