"""The version-1 zone (``_openflame._tcp.<apex>``, ``txtvers=1``) kept for clients of version 1
while ``legacy_names`` is on: its body, and when it is written (at most every
``legacy_interval`` seconds, before the shards whose version-1 PTRs point into it)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from openflame.protocol import dnssd
from openflame.protocol.dnssd import INSTANCE_TTL, SERVICE_TYPE

from .records import _txt

if TYPE_CHECKING:
    from .zonefiles import _Pending


@dataclass
class _Legacy:
    written: dict[str, dnssd.ServiceInstance] = field(default_factory=dict)  # in the file on disk
    last_write: float = float("-inf")
    dirty: bool = True


class LegacyZone:
    """The version-1 half of a publisher (a mixin of :class:`~openflame.dns.zones.ZonePublisher`)."""

    def _legacy_ready(self, now: float) -> bool:
        return now - self._legacy.last_write >= self.settings.legacy_interval

    def _legacy_lines(self, lines: list[str]) -> list[str]:
        """The version-1 zone's body: ``lines`` (its static records) and each service's old names."""
        for sid, inst in self._legacy.written.items():
            old = f"{sid}.{SERVICE_TYPE}{self._apex_suffix}. {INSTANCE_TTL} IN "
            lines.append(old + "SRV " + inst.srv_text())
            lines.append(old + "TXT " + _txt(inst, dnssd.LEGACY_TXT_VERSION))
        lines.sort()
        return lines

    def _legacy_due(self, dirty: set[str], now: float) -> bool:
        """Whether this write writes the version-1 zone; takes it out of ``dirty`` (it is
        written by :meth:`_legacy_render`, never with the shards)."""
        due = (
            self.legacy_zone is not None
            and (self._legacy.dirty or self.legacy_zone in dirty)
            and (self._legacy_ready(now) or (self.legacy_zone in dirty and not self._legacy.dirty))
        )
        if self.legacy_zone is not None:
            dirty.discard(self.legacy_zone)
        return due

    def _legacy_render(self, dirty: set[str], generation: int, now: float) -> list[_Pending]:
        """The version-1 zone brought up to the entries (rendered, not written); the shards whose
        version-1 PTRs come or go with it are added to ``dirty``."""
        pending: list[_Pending] = []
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
        return pending
