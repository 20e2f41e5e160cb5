"""Buildings and levels as one writes them on a command line or in a settings file.

``openflame org service register --building ID --level "NAME:ORDINAL:MIN_M:MAX_M[:DATUM]"`` and
the node's ``registration.building`` / ``registration.levels`` settings take the same forms; both
put them in the coverage (docs/registry.md "Buildings and levels"). The protocol model
(``openflame.protocol.manifest.Coverage``) checks the result; here only the text is read.
"""

from __future__ import annotations

from typing import Any

DATUMS = ("wgs84-ellipsoid", "egm96-geoid", "local-floor")
LEVEL_FORM = "NAME:ORDINAL:MIN_M:MAX_M[:DATUM]"


class LevelSpecError(ValueError):
    """A level or building written wrong; the message says how it should read."""


def parse_level(text: str) -> dict[str, Any]:
    """``NAME:ORDINAL:MIN_M:MAX_M[:DATUM]`` as a protocol level. The name may hold colons (the
    numbers are read from the right); DATUM is one of :data:`DATUMS` (default wgs84-ellipsoid)."""
    parts = text.split(":")
    datum = None
    if parts and parts[-1] in DATUMS:
        datum = parts.pop()
    if len(parts) < 4 or not ":".join(parts[:-3]):
        raise LevelSpecError(
            f"level {text!r}: write {LEVEL_FORM}, e.g. 'Ground:0:280:283.5' or 'B1:-1:276:280:egm96-geoid' "
            f"(DATUM one of {', '.join(DATUMS)})"
        )
    name, ordinal, lo, hi = ":".join(parts[:-3]), parts[-3], parts[-2], parts[-1]
    try:
        o = int(ordinal)
    except ValueError:
        raise LevelSpecError(f"level {text!r}: ORDINAL {ordinal!r} is not an integer (0 = ground floor)") from None
    try:
        min_m, max_m = float(lo), float(hi)
    except ValueError:
        raise LevelSpecError(f"level {text!r}: MIN_M {lo!r} and MAX_M {hi!r} must be numbers (metres)") from None
    altitude: dict[str, Any] = {"min_m": min_m, "max_m": max_m, "datum": datum or "wgs84-ellipsoid"}
    return {"name": name, "ordinal": o, "altitude": altitude}


def levels_from(values: list[Any]) -> list[dict[str, Any]]:
    """Levels from strings (:func:`parse_level`) or protocol level objects, sorted by ordinal."""
    out = []
    for v in values:
        if isinstance(v, str):
            out.append(parse_level(v))
        elif isinstance(v, dict):
            out.append(v)
        else:
            raise LevelSpecError(f"level {v!r}: a string {LEVEL_FORM} or an object {{name, ordinal, altitude}}")
    return sorted(out, key=lambda lv: lv.get("ordinal", 0) if isinstance(lv.get("ordinal"), int) else 0)


def building_from(value: Any, name: str | None = None, osm: str | None = None) -> dict[str, Any]:
    """A building from its id (a string) or a protocol building object, with name and osm added."""
    b: dict[str, Any] = {"id": value} if isinstance(value, str) else dict(value) if isinstance(value, dict) else {}
    if not b.get("id"):
        raise LevelSpecError(
            f"building {value!r}: an id (1-64 characters of A-Z a-z 0-9 . _ : -) or {{id, name?, osm?}}"
        )
    if name is not None:
        b["name"] = name
    if osm is not None:
        b["osm"] = osm
    return b


def merge_into_coverage(
    coverage: dict[str, Any], building: dict[str, Any] | None, levels: list[dict[str, Any]] | None
) -> dict[str, Any]:
    """``coverage`` with ``building`` and ``levels`` put in (each replaces the coverage's own when
    given). Levels without a building in either place are refused here, with the flag to add."""
    out = dict(coverage)
    if building is not None:
        out["building"] = building
    if levels is not None:
        out["levels"] = levels
    if out.get("levels") and not out.get("building"):
        raise LevelSpecError("levels need a building: add --building ID (settings: registration.building)")
    return out
