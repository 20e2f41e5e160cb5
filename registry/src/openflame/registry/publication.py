"""Debounced publication of the published set, lease sweeping and manifest refresh.

Every change that alters the published set calls :meth:`PublicationWorker.notify`; the
worker waits ``debounce_seconds`` for more changes, then builds one snapshot and hands it to
the publisher. A sweep every ``sweep_seconds`` re-signs manifests close to expiry and
republishes once the earliest lease of the last snapshot has lapsed. A failed publication is
retried with backoff; the previous zone stays served meanwhile.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path
from typing import Any

from openflame.protocol import plugins
from openflame.protocol.files import write_atomic
from openflame.protocol.publication import PublishedSet, Publisher

from .settings import RegistrySettings
from .store import RegistryStore

log = logging.getLogger("openflame.registry.publication")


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
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._next_expiry: float | None = None
        self._last_sweep = 0.0
        self.published = 0  # snapshots handed over successfully
        self.last_error: str | None = None
        self.last_snapshot: PublishedSet | None = None

    def notify(self) -> None:
        self._wake.set()

    def publish_now(self) -> PublishedSet:
        snapshot, self._next_expiry = self.store.published_set()
        self.publisher.publish(snapshot)
        self.published += 1
        self.last_snapshot = snapshot
        self.last_error = None
        log.info("published generation %d: %d services", snapshot.generation, len(snapshot.services))
        return snapshot

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="openflame-publication", daemon=True)
        self._thread.start()
        self.notify()  # publish once at start: DNS converges to the database after a restart

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)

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

    def _run(self) -> None:
        backoff = 0.5
        while not self._stop.is_set():
            timeout = max(0.05, self.settings.sweep_seconds - (self.store.clock() - self._last_sweep))
            woke = self._wake.wait(timeout)
            if self._stop.is_set():
                break
            if not woke:
                self._sweep()
                if not self._wake.is_set():
                    continue
            time.sleep(self.settings.debounce_seconds)  # gather a burst of changes into one snapshot
            self._wake.clear()
            try:
                self.publish_now()
                backoff = 0.5
            except Exception as e:
                self.last_error = f"publication failed: {e}"
                log.exception("publication failed; retrying in %.1f s", backoff)
                self._stop.wait(backoff)
                backoff = min(backoff * 2, 30.0)
                self._wake.set()

    def status(self) -> dict[str, Any]:
        return {
            "published": self.published,
            "generation": self.last_snapshot.generation if self.last_snapshot else None,
            "services": len(self.last_snapshot.services) if self.last_snapshot else None,
            "last_error": self.last_error,
        }
