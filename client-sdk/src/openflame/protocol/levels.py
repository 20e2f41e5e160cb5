"""The vertical rule: whether a device can be on a service's levels (docs/protocol.md section 8.2).

One pure function, :func:`level_verdict`, decides it for every part (the Python client's
discovery, its privacy budget and its session; the TypeScript client has the twin in
``client-sdk/ts/src/protocol/levels.ts``; ``tests/vectors/client_levels.json`` holds the cases both
pass). The rule, in order:

1. A service without levels is on every floor: ``unknown`` (kept; it was the only kind before 1.3).
2. The app named a level (building id, ordinal) and the service is in that building: ``meets``
   when the service has that ordinal, else ``excluded``. A named level says nothing about other
   buildings: for them the rule goes on.
3. The device's vertical interval is ``[alt - K * vacc, alt + K * vacc]`` (K = :data:`K_SIGMA`).
   Without an altitude or without a vertical accuracy there is no interval: ``unknown``.
4. Heights in different datums are not compared: a fix in the WGS 84 ellipsoid and levels in
   the EGM96 geoid differ by the geoid undulation (-106 m to +85 m), and ``local-floor`` levels
   are measured from a floor the client does not know. ``unknown``.
5. Otherwise ``meets`` when the interval meets (closed intervals) at least one level's range,
   else ``excluded``.

``excluded`` is the only verdict that leaves a service out, so no altitude, an unknown datum or
a service without levels can never make a client lose a service it had before levels existed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from .dnssd import LevelHint
from .manifest import Coverage, Level

#: The half-width of the device's vertical interval, in vertical accuracies. Vertical accuracy
#: as the platforms report it (Android ``getVerticalAccuracyMeters``, iOS ``verticalAccuracy``,
#: W3C ``altitudeAccuracy``) is a one-sigma-like radius (68 %); two of them hold about 95 % of a
#: Gaussian error (docs/decisions.md, "The vertical rule").
K_SIGMA = 2.0
#: The largest vertical accuracy taken seriously: beyond it the fix says nothing vertical.
MAX_VERTICAL_ACCURACY_M = 1000.0

Datum = Literal["wgs84-ellipsoid", "egm96-geoid", "local-floor"]
Verdict = Literal["meets", "unknown", "excluded"]


@dataclass(frozen=True)
class NamedLevel:
    """A level the app names: the building id of a manifest and an ordinal there."""

    building: str
    ordinal: int


@dataclass(frozen=True)
class Vertical:
    """What the device knows of its height: an altitude with its vertical accuracy (metres, in
    ``datum``), and/or a level the app names. Every field may be absent."""

    altitude_m: float | None = None
    vertical_accuracy_m: float | None = None
    datum: Datum = "wgs84-ellipsoid"
    level: NamedLevel | None = None

    def __post_init__(self) -> None:
        if self.altitude_m is not None and not math.isfinite(self.altitude_m):
            raise ValueError("altitude_m must be finite")
        v = self.vertical_accuracy_m
        if v is not None and (not math.isfinite(v) or v < 0):
            raise ValueError("vertical_accuracy_m must be finite and >= 0")
        if self.datum not in ("wgs84-ellipsoid", "egm96-geoid", "local-floor"):
            raise ValueError(f"unknown altitude datum {self.datum!r}")

    def interval(self) -> tuple[float, float] | None:
        """``[alt - K vacc, alt + K vacc]``, or None when there is no usable altitude."""
        a, v = self.altitude_m, self.vertical_accuracy_m
        if a is None or v is None or v > MAX_VERTICAL_ACCURACY_M or self.datum == "local-floor":
            return None
        return (a - K_SIGMA * v, a + K_SIGMA * v)


@dataclass(frozen=True)
class LevelVerdict:
    verdict: Verdict
    ordinals: tuple[int, ...]  # the service's levels the device can be on ("meets" only)
    reason: str

    @property
    def excluded(self) -> bool:
        return self.verdict == "excluded"

    @property
    def rank(self) -> int:
        """0 for a service on the device's floor, 1 for one that may be: same floor first."""
        return 0 if self.verdict == "meets" else 1


def level_verdict(building: str | None, levels: Sequence[Level] | None, device: Vertical | None) -> LevelVerdict:
    """Whether a device can be on a service's levels (see the module docstring for the rule)."""
    if not levels:
        return LevelVerdict("unknown", (), "the service declares no levels")
    device = device or Vertical()
    named = device.level
    if named is not None and building is not None and named.building == building:
        if any(lv.ordinal == named.ordinal for lv in levels):
            return LevelVerdict("meets", (named.ordinal,), f"the app names level {named.ordinal} of {building}")
        have = ", ".join(str(lv.ordinal) for lv in levels)
        return LevelVerdict(
            "excluded", (), f"the app names level {named.ordinal} of {building}; the service has levels {have}"
        )
    iv = device.interval()
    if iv is None:
        return LevelVerdict("unknown", (), "the device has no usable altitude")
    datum = levels[0].altitude.datum
    if datum != device.datum:
        return LevelVerdict("unknown", (), f"the levels are in {datum}, the altitude in {device.datum}")
    lo, hi = iv
    hit = tuple(lv.ordinal for lv in levels if lv.altitude.min_m <= hi and lo <= lv.altitude.max_m)
    if hit:
        return LevelVerdict("meets", hit, f"altitude {lo:.1f}..{hi:.1f} m meets level(s) {', '.join(map(str, hit))}")
    return LevelVerdict(
        "excluded",
        (),
        f"altitude {lo:.1f}..{hi:.1f} m ({datum}) meets none of the service's levels "
        f"({levels[0].altitude.min_m:.1f}..{levels[-1].altitude.max_m:.1f} m)",
    )


def coverage_verdict(coverage: Coverage, device: Vertical | None) -> LevelVerdict:
    """:func:`level_verdict` of a manifest's coverage."""
    return level_verdict(coverage.building.id if coverage.building else None, coverage.levels, device)


def keep_and_rank(
    services: Sequence[tuple[str, str | None, Sequence[Level] | None]], device: Vertical | None
) -> tuple[list[str], dict[str, LevelVerdict]]:
    """The service ids the device can be with, same floor first (``meets`` before ``unknown``,
    each in the given order), and every service's verdict. ``services``: (id, building id, levels)."""
    verdicts = {sid: level_verdict(b, lv, device) for sid, b, lv in services}
    kept = [sid for sid, _b, _lv in services if not verdicts[sid].excluded]
    kept.sort(key=lambda sid: verdicts[sid].rank)  # stable: the given order within a rank
    return kept, verdicts


def level_hint(coverage: Coverage) -> LevelHint | None:
    """The DNS level hint of a coverage (docs/protocol.md section 6.1): the band of its levels'
    altitudes rounded outward to 0.1 m (none for ``local-floor``: it excludes nothing), and the
    span of its ordinals with its building id. None for a coverage without levels."""
    if not coverage.levels or coverage.building is None:
        return None
    lv = coverage.levels
    datum = lv[0].altitude.datum
    band: dict = {}
    if datum != "local-floor":
        lo = math.floor(min(x.altitude.min_m for x in lv) * 10) / 10
        hi = math.ceil(max(x.altitude.max_m for x in lv) * 10) / 10
        band = {"min_m": lo, "max_m": hi, "datum": datum}
    return LevelHint(building=coverage.building.id, ordinal_lo=lv[0].ordinal, ordinal_hi=lv[-1].ordinal, **band)


def hint_excludes(hint: LevelHint | None, device: Vertical | None) -> bool:
    """Whether the DNS hint alone shows that the device cannot be on the service's levels. Only
    when the manifest's levels would be ``excluded`` too (the hint is a superset of them)."""
    if hint is None or device is None:
        return False
    named = device.level
    if named is not None and hint.building is not None and named.building == hint.building:
        # The rule decides by the ordinal alone for the named building (rule 2), never by altitude.
        assert hint.ordinal_lo is not None and hint.ordinal_hi is not None
        return not hint.ordinal_lo <= named.ordinal <= hint.ordinal_hi
    if named is not None and hint.building is None:
        return False  # the service may be in the named building: rule 2 could apply, the hint cannot tell
    iv = device.interval()
    if iv is None or hint.min_m is None or hint.max_m is None or hint.datum != device.datum:
        return False
    return iv[1] < hint.min_m or hint.max_m < iv[0]


@dataclass(frozen=True)
class LevelRef:
    """The level a pose is on: the building id, the ordinal and the level's name."""

    building: str
    ordinal: int
    name: str

    def to_json(self) -> dict:
        return {"building": self.building, "ordinal": self.ordinal, "name": self.name}


def level_at(
    coverage: Coverage, height_m: float | None = None, datum: str = "wgs84-ellipsoid", device: Vertical | None = None
) -> LevelRef | None:
    """The level of a service that a pose is on. With the pose's height (a GeoPose's ``h``, in
    ``datum``): the level whose range holds it (``min_m <= h < max_m``; the top level's ``max_m``
    included). Otherwise the one level the device's vertical meets, or the service's only level.
    None when the service has no levels or the level cannot be told."""
    b, lv = coverage.building, coverage.levels
    if not lv or b is None:
        return None
    if height_m is not None and math.isfinite(height_m) and datum == lv[0].altitude.datum != "local-floor":
        for i, x in enumerate(lv):
            top = i == len(lv) - 1
            if x.altitude.min_m <= height_m and (height_m < x.altitude.max_m or (top and height_m <= x.altitude.max_m)):
                return LevelRef(b.id, x.ordinal, x.name)
        return None
    v = level_verdict(b.id, lv, device)
    if v.verdict == "meets" and len(v.ordinals) == 1:
        x = next(x for x in lv if x.ordinal == v.ordinals[0])
        return LevelRef(b.id, x.ordinal, x.name)
    if len(lv) == 1:
        return LevelRef(b.id, lv[0].ordinal, lv[0].name)
    return None
