"""Domain proofs are not forever: a thread checks each proven domain again every
``domain_recheck_seconds``. A failing proof turns ``lapsing`` (the organization sees it, with
``lapses_at``, in ``GET /v1/org/domains``, and the log says so) and ``lapsed`` after
``domain_grace_seconds``; then the services whose endpoint no proven domain covers lose their
manifests and leave DNS at the next publication. A passing check, or ``verify`` by the
organization, restores the proof."""

from __future__ import annotations

import asyncio
import logging
import threading

from . import challenges
from .routes.organization import check_challenge
from .settings import RegistrySettings
from .store import RegistryStore

log = logging.getLogger("openflame.registry")


class DomainRechecker:
    def __init__(self, store: RegistryStore, settings: RegistrySettings, on_lapse) -> None:
        self.store, self.settings, self.on_lapse = store, settings, on_lapse
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.checked = 0

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="openflame-domain-rechecks", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def run_once(self) -> int:
        """Check every due domain (at most 20 at once, concurrently); returns how many."""
        due = self.store.due_rechecks()
        if not due:
            return 0

        async def one(d) -> tuple[object, str | None]:
            try:
                await check_challenge(d, self.settings)
                return d, None
            except challenges.ChallengeFailed as e:
                return d, str(e)

        async def all_() -> list:
            return list(await asyncio.gather(*(one(d) for d in due)))

        lapsed = False
        for d, error in asyncio.run(all_()):
            if error is None:
                self.store.mark_verified(d.org_id, d.name)
                continue
            row = self.store.record_failed_recheck(d.id)
            log.warning("domain %s: recheck failed (%s); %s until %s", d.name, error, row.status, row.lapses_at)
            lapsed |= row.status == "lapsed"
        self.checked += len(due)
        if lapsed:
            self.on_lapse()
        return len(due)

    def _run(self) -> None:
        while not self._stop.wait(self.settings.sweep_seconds):
            try:
                self.run_once()
            except Exception:  # keep checking; a database hiccup must not end the thread
                log.exception("domain rechecks failed")
