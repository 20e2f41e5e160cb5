"""Geohash cells and their DNS names.

A cell ``dr5ru7`` under the apex ``vps.example.org`` is named
``7.u.r.5.r.d.vps.example.org``: one label per geohash character, deepest first,
so that any prefix of a cell is a parent zone that can be delegated with NS records.

Geohash arithmetic (encoding, cell bounds) comes from :mod:`pygeohash` (MIT, maintained);
see ``docs/protocol.md`` for why. Cell bounds are dyadic fractions of the WGS 84
longitude/latitude ranges and are exact in IEEE double precision up to precision 12.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import pygeohash

#: The geohash base-32 alphabet (no a, i, l, o).
ALPHABET = "0123456789bcdefghjkmnpqrstuvwxyz"
_ALPHABET_SET = frozenset(ALPHABET)
_LABEL_RE = re.compile(r"^[a-z0-9_]([a-z0-9-]{0,61}[a-z0-9])?$")
#: Deepest precision this protocol uses (a precision-12 cell is about 3.7 cm x 1.9 cm).
MAX_PRECISION = 12


class GeoCellError(ValueError):
    """A geohash or a cell's DNS name is malformed."""


@dataclass(frozen=True, slots=True)
class CellBounds:
    """Closed lon/lat box of a cell, in degrees (WGS 84)."""

    min_lat: float
    min_lon: float
    max_lat: float
    max_lon: float


def validate_geohash(cell: str) -> str:
    """Return ``cell`` lower-cased, or raise :class:`GeoCellError` saying what is wrong."""
    if not isinstance(cell, str):
        raise GeoCellError(f"geohash must be a string, got {type(cell).__name__}")
    cell = cell.lower()
    if not 1 <= len(cell) <= MAX_PRECISION:
        raise GeoCellError(f"geohash {cell!r} must have 1 to {MAX_PRECISION} characters")
    bad = sorted(set(cell) - _ALPHABET_SET)
    if bad:
        raise GeoCellError(f"geohash {cell!r} has characters outside the geohash alphabet: {bad}")
    return cell


def validate_apex(apex: str) -> str:
    """Return the apex as a lower-case DNS name without the trailing dot."""
    apex = apex.strip().rstrip(".").lower()
    if not apex:
        raise GeoCellError("apex must be a non-empty DNS name")
    labels = apex.split(".")
    for label in labels:
        if not _LABEL_RE.fullmatch(label):
            raise GeoCellError(
                f"apex {apex!r}: label {label!r} must be 1-63 of [a-z0-9-], not starting or ending with '-'"
            )
    if len(apex) + 2 * MAX_PRECISION + 1 > 253:
        raise GeoCellError(f"apex {apex!r} is too long to hold precision-{MAX_PRECISION} cells")
    return apex


def encode(lat: float, lon: float, precision: int) -> str:
    """The geohash of a point at the given precision."""
    if not 1 <= precision <= MAX_PRECISION:
        raise GeoCellError(f"precision must be 1..{MAX_PRECISION}, got {precision}")
    if not (-90.0 <= lat <= 90.0) or not (-180.0 <= lon <= 180.0):
        raise GeoCellError(f"point ({lat}, {lon}) is outside lat [-90, 90] / lon [-180, 180]")
    return pygeohash.encode(lat, lon, precision)


def bounds(cell: str) -> CellBounds:
    """The closed box a cell covers."""
    box = pygeohash.get_bounding_box(validate_geohash(cell))
    return CellBounds(box.min_lat, box.min_lon, box.max_lat, box.max_lon)


def children(cell: str) -> list[str]:
    """The 32 cells one level deeper (``""`` gives the 32 top-level cells)."""
    if cell:
        cell = validate_geohash(cell)
        if len(cell) == MAX_PRECISION:
            raise GeoCellError(f"cell {cell!r} is already at the deepest precision")
    return [cell + c for c in ALPHABET]


def ancestors(cell: str) -> list[str]:
    """All proper prefixes of a cell, shortest first (``dr5`` -> ``d``, ``dr``)."""
    cell = validate_geohash(cell)
    return [cell[:i] for i in range(1, len(cell))]


def cell_to_name(cell: str, apex: str) -> str:
    """``dr5ru7``, ``vps.example.org`` -> ``7.u.r.5.r.d.vps.example.org`` (no trailing dot)."""
    cell = validate_geohash(cell)
    return ".".join(reversed(cell)) + "." + validate_apex(apex)


def name_to_cell(name: str, apex: str) -> str:
    """Inverse of :func:`cell_to_name`; DNS names compare case-insensitively."""
    apex = validate_apex(apex)
    name = name.strip().rstrip(".").lower()
    suffix = "." + apex
    if not name.endswith(suffix):
        raise GeoCellError(f"name {name!r} is not under the apex {apex!r}")
    labels = name[: -len(suffix)].split(".")
    if any(len(label) != 1 for label in labels):
        raise GeoCellError(f"name {name!r}: every label below the apex must be one geohash character")
    return validate_geohash("".join(reversed(labels)))
