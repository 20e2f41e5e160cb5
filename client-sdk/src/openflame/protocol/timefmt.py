"""Timestamps on the wire: RFC 3339, UTC, whole seconds, 'Z' suffix (2026-12-14T03:25:00Z)."""

from __future__ import annotations

import re
from datetime import UTC, datetime

TIME_RE = re.compile(r"^\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}Z$")


def format_time(t: datetime) -> str:
    if t.tzinfo is None:
        raise ValueError("timestamps must be timezone-aware")
    return t.astimezone(UTC).replace(microsecond=0).strftime("%Y-%m-%dT%H:%M:%SZ")


def parse_time(s: str) -> datetime:
    if not isinstance(s, str) or not TIME_RE.fullmatch(s):
        raise ValueError(f"timestamp {s!r} is not RFC 3339 UTC with whole seconds (YYYY-MM-DDTHH:MM:SSZ)")
    return datetime.strptime(s, "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=UTC)
