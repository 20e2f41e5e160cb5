"""The contract between the registry and whatever serves its published set (the DNS part).

The registry hands a :class:`Publisher` the *whole* published set every time it changes
(debounced): a snapshot, not a diff, so a publisher that crashed or restarted converges by
the next call, and publishing the same snapshot twice is harmless. A publisher that keeps
zone shards compares each shard with what it last wrote and rewrites only the changed ones.
"""

from __future__ import annotations

from dataclasses import dataclass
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


class Publisher(Protocol):
    def publish(self, snapshot: PublishedSet) -> None:
        """Make DNS answer exactly ``snapshot``; raise on failure (the registry retries)."""
        ...
