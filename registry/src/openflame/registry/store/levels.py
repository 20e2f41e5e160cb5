"""Levels across services (docs/registry.md "Buildings and levels").

The protocol model checks one service's levels (ordinals unique and ascending, altitude ranges
ascending and apart). The registry checks what no single manifest can: within one building, one
organization's services do not claim the same altitude. Among all the levels of an
organization's services in one building, no two of different services overlap in altitude, and
their ordinals go up with their altitude. Other organizations may overlap (different tenants of
one building, each with its own map). Ranges that only touch (one floor's max is the next one's
min) do not overlap. The coverage is read as a dict, so the check does not depend on the model's
Python types.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from itertools import pairwise
from typing import Any

from sqlalchemy import select, text
from sqlalchemy.orm import Session

from ..models import Service
from .base import RegistryError


@dataclass(frozen=True)
class Level:
    name: str
    ordinal: int
    min_m: float
    max_m: float
    datum: str

    def describe(self) -> str:
        return f"level {self.name!r} (ordinal {self.ordinal}, {self.min_m:g} to {self.max_m:g} m, {self.datum})"


def building_of(coverage: dict[str, Any] | None) -> str | None:
    b = (coverage or {}).get("building")
    return str(b["id"]) if isinstance(b, dict) and b.get("id") else None


def levels_of(coverage: dict[str, Any] | None) -> list[Level]:
    out = []
    for lv in (coverage or {}).get("levels") or []:
        alt = lv.get("altitude") if isinstance(lv, dict) else None
        if not isinstance(alt, dict):
            continue  # a level without an altitude range claims no altitude
        out.append(
            Level(str(lv["name"]), int(lv["ordinal"]), float(alt["min_m"]), float(alt["max_m"]),
                  str(alt.get("datum") or "wgs84-ellipsoid"))
        )  # fmt: skip
    return out


def check_own(building: str | None, levels: list[Level]) -> None:
    """One service's levels, as the registry refuses them (the model should already have)."""
    if levels and building is None:
        raise RegistryError(422, "bad_levels", "coverage.levels needs coverage.building (the building they are in)")
    for a, b in pairwise(levels):
        if b.ordinal <= a.ordinal:
            raise RegistryError(
                422, "bad_levels", f"coverage.levels: ordinals must be unique and ascending: {a.describe()} "
                f"comes before {b.describe()}",
            )  # fmt: skip
        if a.datum == b.datum and b.min_m < a.max_m:
            raise RegistryError(
                422, "bad_levels", f"coverage.levels: altitude ranges must ascend with the ordinal and not overlap: "
                f"{a.describe()} and {b.describe()}",
            )  # fmt: skip


def check_against(mine: list[Level], service_id: str, other_id: str, theirs: list[Level], building: str) -> None:
    """``mine`` (the service being written) against another service of the same organization in
    the same building: 409 naming the other service and both ranges."""
    for a in mine:
        for b in theirs:
            where = f"in building {building!r}: this service's {a.describe()} and {b.describe()} of {other_id!r}"
            if a.datum != b.datum:
                raise RegistryError(
                    409, "level_datum",
                    f"one organization's levels in one building use one altitude datum, {where} do not; "
                    "measure both from the same datum",
                )  # fmt: skip
            if a.min_m < b.max_m and b.min_m < a.max_m:
                raise RegistryError(
                    409, "level_overlap",
                    f"altitude ranges overlap {where}; one organization's services in one building must "
                    f"not claim the same altitude (deregister {other_id!r}, or change one of the ranges)",
                )  # fmt: skip
            below = a.max_m <= b.min_m  # a is under b (they do not overlap)
            if a.ordinal == b.ordinal or (a.ordinal < b.ordinal) != below:
                raise RegistryError(
                    409, "level_order",
                    f"ordinals do not go up with altitude {where}; within one building an organization's "
                    "ordinals must order its levels as their altitudes do",
                )  # fmt: skip


def check_levels(s: Session, org_id: int, service_id: str, coverage: dict[str, Any], postgis: bool) -> str | None:
    """Check ``coverage``'s building and levels for ``service_id`` of ``org_id`` (inside the
    writing transaction); return its building id (stored in ``services.building_id``)."""
    building, levels = building_of(coverage), levels_of(coverage)
    check_own(building, levels)
    if building is None or not levels:
        return building
    if postgis:  # serialize one organization's writes that carry levels: no two pass the check at once
        s.execute(text("SELECT id FROM organizations WHERE id = :id FOR UPDATE"), {"id": org_id})
    rows = s.execute(
        select(Service.service_id, Service.spec_json).where(
            Service.org_id == org_id, Service.building_id == building, Service.deregistered_at.is_(None),
            Service.service_id != service_id,
        ).order_by(Service.service_id)
    )  # fmt: skip
    for other_id, spec_json in rows:
        theirs = levels_of(json.loads(spec_json).get("coverage"))
        check_against(levels, service_id, other_id, theirs, building)
    return building
