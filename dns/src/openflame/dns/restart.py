"""The restart cache: what a publisher leaves its successor (each service's digest and zones,
each zone's body digest) so that a restart renders only what changed. A cache, never trusted
beyond what the zone files' own headers confirm."""

from __future__ import annotations

import gc
import hashlib
import json
import logging
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from openflame.protocol import dnssd, publication
from openflame.protocol.publication import PublishedService

from .layout import _canonical_cells, _Entry, _service_digest

if TYPE_CHECKING:
    from .zones import PublishResult

log = logging.getLogger("openflame.dns.zones")  # one logger for the publisher, whichever module

#: What a publisher left for its successor (see ``_save_restart_state``): a cache, never trusted
#: beyond what the zone files' own headers confirm.
RESTART_STATE_FILE = ".openflame-publisher.state.json"
RESTART_STATE_FORMAT = 2
#: The state is saved at most this often while changes flow (and after every version-1 write).
RESTART_STATE_INTERVAL_S = 10.0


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
    """The renderer's own source (the publisher's modules and the record formats): a new version of
    the code never trusts zones an older one rendered."""
    from . import layout, legacy, records, zonefiles, zones

    h = hashlib.sha256()
    for mod in (zones, layout, records, zonefiles, legacy, dnssd, publication):
        try:
            h.update(Path(mod.__file__).read_bytes())
        except OSError:
            h.update(os.urandom(16))  # cannot tell: never trust the saved state
    try:
        h.update(Path(__file__).read_bytes())
    except OSError:
        h.update(os.urandom(16))
    return h.hexdigest()


class RestartCache:
    """The restart half of a publisher (a mixin of :class:`~openflame.dns.zones.ZonePublisher`)."""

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
