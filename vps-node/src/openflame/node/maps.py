"""The map a running node serves, swapped whole when a new version is put in service.

``openflame node update`` and ``align --replace`` write a new version of the map directory and
replace its pointer (versions.py). The holder notices (a watcher thread reads the pointer every
``map_watch_s`` seconds; :meth:`MapHolder.check` does one look), loads the new version into a
new :class:`~openflame.node.localizer.Localizer` *beside* the old one, and then swaps one
reference. A request takes the localizer once, when it starts, and uses it to the end: requests in
flight finish on the old map, the next ones run on the new one, none waits and none fails. The
old localizer is freed when its last request ends. A version that does not load (a broken
bundle) is logged and the old one stays in service. After a swap the listeners run (the node's
registrar re-registers, so the registry issues the next manifest version).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from . import versions

log = logging.getLogger(__name__)


class MapHolder:
    def __init__(self, root: Path | None, settings: Any, localizer: Any, load: Callable[[Path], Any] | None = None):
        self.root = Path(root) if root is not None else None
        self.settings = settings
        # One attribute, swapped in one assignment: a reader never sees one version's localizer
        # with another's number.
        self._current: tuple[Any, int] = (localizer, int(getattr(getattr(localizer, "bundle", None), "version", 1)))
        self._load = load or self._default_load
        self._lock = threading.Lock()  # one load at a time
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._listeners: list[Callable[[Any], None]] = []
        self.swaps = 0
        self.last_error: str | None = None
        self.swapped_at: float | None = None

    def current(self) -> tuple[Any, int]:
        """The localizer in service now and its version: take them once per request."""
        return self._current

    @property
    def localizer(self) -> Any:
        return self._current[0]

    @property
    def version(self) -> int:
        return self._current[1]

    def _default_load(self, root: Path) -> Any:
        from .bundle import MapBundle
        from .localizer import Localizer

        old = self._current[0]
        bundle = MapBundle(root)
        # The models are the configuration's: a new version of the same configuration reuses them.
        same = bundle.meta.conf == old.bundle.meta.conf
        return Localizer(bundle, self.settings, old.featurizer if same else None)

    def on_swap(self, fn: Callable[[Any], None]) -> None:
        self._listeners.append(fn)

    def check(self) -> bool:
        """Look at the pointer once; load and swap in a new version. True when it swapped."""
        if self.root is None:
            return False
        with self._lock:
            try:
                wanted = versions.resolve(self.root).version
            except ValueError as e:
                self._failed(str(e))
                return False
            if wanted == self.version:
                return False
            t0 = time.perf_counter()
            try:
                new = self._load(self.root)
            except Exception as e:  # a broken version must not take the served one down
                self._failed(f"version {wanted} did not load ({type(e).__name__}: {e}); still serving {self.version}")
                return False
            old_version = self.version
            self._current = (new, int(getattr(new.bundle, "version", wanted)))
            self.swaps += 1
            self.swapped_at = time.time()
            self.last_error = None
            log.info("map: version %d in service (was %d; loaded in %.1f s)", self.version, old_version,
                     time.perf_counter() - t0)  # fmt: skip
        for fn in self._listeners:
            try:
                fn(new)
            except Exception:
                log.exception("map: a swap listener failed")
        return True

    def _failed(self, msg: str) -> None:
        if msg != self.last_error:
            log.error("map: %s", msg)
        self.last_error = msg

    def status(self) -> dict[str, Any]:
        return {"version": self.version, "swaps": self.swaps, "swapped_at": self.swapped_at,
                "last_error": self.last_error}  # fmt: skip

    def start(self, interval_s: float) -> None:
        if self.root is None or interval_s <= 0 or self._thread is not None:
            return

        def run() -> None:
            while not self._stop.wait(interval_s):
                try:
                    self.check()
                except Exception:  # never let the watcher die
                    log.exception("map: version check failed")

        self._thread = threading.Thread(target=run, name="openflame-map-watch", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None
