"""The contract between the registry and whatever serves its published set (the DNS part).

The registry hands a :class:`Publisher` the *whole* published set once (a snapshot: after a
start, a restart or a hand-over between registry processes), and then, to a publisher that can
take them, only the changes since the last publication (:class:`PublishedChanges`). A snapshot
makes a publisher converge whatever it held before, and publishing the same snapshot twice is
harmless; a change set applies only on top of the state it was computed from (its ``since``
cursor), so a publisher that lost track raises and gets a snapshot again.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

from .dnssd import ServiceInstance


@dataclass(frozen=True)
class PublishedService:
    """One service as DNS shows it: its instance records and the cells of its covering."""

    instance: ServiceInstance
    cells: tuple[str, ...]


@dataclass(frozen=True)
class PublishedSet:
    """Everything a registry publishes under its apex at one moment."""

    apex: str
    generation: int  # increases with every snapshot the registry produces
    services: tuple[PublishedService, ...]
    #: The registry's change cursor this snapshot reflects (None: not tracked).
    cursor: int | None = None


@dataclass(frozen=True)
class PublishedChanges:
    """What changed in the published set between cursor ``since`` and cursor ``cursor``: the
    services to add or replace, and the ids of services no longer published."""

    apex: str
    generation: int
    since: int
    cursor: int
    upserts: tuple[PublishedService, ...] = ()
    removed: tuple[str, ...] = field(default_factory=tuple)


class Publisher(Protocol):
    def publish(self, snapshot: PublishedSet) -> object:
        """Make DNS answer exactly ``snapshot``; raise on failure (the registry retries)."""
        ...


class IncrementalPublisher(Publisher, Protocol):
    """A publisher that also takes change sets (the DNS part's ``ZonePublisher``)."""

    @property
    def cursor(self) -> int | None:
        """The registry cursor the published state reflects; None until a snapshot with one."""
        ...

    def apply_changes(self, changes: PublishedChanges) -> object:
        """Apply ``changes`` on top of the state at ``changes.since``; raise ``StaleChanges``
        (any exception) when the state is elsewhere: the registry then sends a snapshot."""
        ...
