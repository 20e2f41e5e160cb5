"""Query-image retention. By default nothing is kept; the policy is published in the manifest.

With ``privacy.retention_days`` > 0 the node keeps each decoded query image under
``privacy.store_dir/<YYYY-MM-DD>/`` and deletes files older than the retention (checked at
start and then at most once a minute, on store). The manifest's ``privacy`` field
(``stores_images``, ``retention_days``) is derived from the same settings, so what the node
publishes is what it does.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from pathlib import Path

from openflame.common.files import write_atomic, write_atomic_text
from openflame.protocol.manifest import PrivacyPolicy

from .config import PrivacySettings

log = logging.getLogger(__name__)
_EXT = {b"\xff\xd8": ".jpg", b"\x89P": ".png"}


def manifest_policy(p: PrivacySettings) -> PrivacyPolicy:
    return PrivacyPolicy(stores_images=p.retention_days > 0, retention_days=p.retention_days)


class QueryStore:
    def __init__(self, settings: PrivacySettings, sweep_every_s: float = 60.0) -> None:
        self.settings = settings
        self.enabled = settings.retention_days > 0
        self.dir = Path(settings.store_dir) if settings.store_dir else None
        self._sweep_every = sweep_every_s
        self._last_sweep = 0.0
        self._lock = threading.Lock()
        if self.enabled:
            self.dir.mkdir(mode=0o700, parents=True, exist_ok=True)
            self.dir.chmod(0o700)
            self.sweep()

    def store(self, data: bytes, request_id: str | None = None) -> Path | None:
        """Keep ``data`` when the policy says so; returns the file written (None when not kept)."""
        if not self.enabled:
            return None
        now = time.time()
        day = time.strftime("%Y-%m-%d", time.gmtime(now))
        # Never trust the client's request id in a path: the file name is ours.
        path = self.dir / day / f"{int(now * 1000)}-{uuid.uuid4().hex}{_EXT.get(data[:2], '.bin')}"
        # Kept photos are people's photos: only the node's user may read them (files 0600, folders 0700).
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        write_atomic(path, data, mode=0o600)
        if request_id:
            write_atomic_text(path.with_suffix(".request_id"), request_id[:128], mode=0o600)
        if now - self._last_sweep > self._sweep_every:
            self.sweep()
        return path

    def sweep(self, now: float | None = None) -> int:
        """Delete kept files older than the retention; returns how many were deleted."""
        if not self.enabled or not self.dir.exists():
            return 0
        with self._lock:
            now = time.time() if now is None else now
            self._last_sweep = now
            cutoff = now - self.settings.retention_days * 86400
            n = 0
            for f in self.dir.rglob("*"):
                if f.is_file() and f.stat().st_mtime < cutoff:
                    f.unlink(missing_ok=True)
                    n += 1
            for d in sorted((d for d in self.dir.iterdir() if d.is_dir()), reverse=True):
                if not any(d.iterdir()):
                    d.rmdir()
            if n:
                log.info("privacy: deleted %d query files older than %d days", n, self.settings.retention_days)
            return n
