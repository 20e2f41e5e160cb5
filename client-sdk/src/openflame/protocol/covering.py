"""Publication coverings and discovery query cells (docs/protocol.md §4 and §5).

*Publish*: a service is published at every cell of the publication precision ``P`` that
meets its coverage polygon; if that takes more than ``max_cells`` cells, at the cells of
the deepest coarser precision that stays within the cap.

*Query*: a client with a fix (lat, lon) and an accuracy radius ``r`` queries every cell at
``P`` whose box lies within ``r`` of the fix, plus all their ancestors. Any service whose
coverage meets the error circle is then found: a point ``x`` of the coverage within ``r``
lies in a ``P`` cell that is queried and that meets the coverage, and every coarser cell the
service may be published at is an ancestor of that cell.

Distances are great-circle distances on a sphere of the WGS 84 mean radius; the client adds
a margin (:data:`RADIUS_MARGIN_REL`, :data:`RADIUS_MARGIN_ABS_M`) that absorbs the
sphere/ellipsoid difference and rounding, so the guarantee holds for ellipsoidal radii too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon

from . import geocell

#: Default publication precision: a precision-7 cell is about 153 m x 153 m at the equator.
DEFAULT_PRECISION = 7
#: Default most cells one service is published at before coarsening.
DEFAULT_MAX_PUBLISH_CELLS = 128
#: Default most precision-P cells one discovery may query (ancestors come on top).
DEFAULT_MAX_QUERY_CELLS = 256
#: Radii above this are refused outright, whatever the cell count.
MAX_QUERY_RADIUS_M = 5000.0
#: The radius bound this protocol guarantees to answer at the default settings:
#: r <= 500 m at |lat| <= 70 degrees keeps the query within DEFAULT_MAX_QUERY_CELLS.
GUARANTEED_RADIUS_M = 500.0
GUARANTEED_MAX_ABS_LAT = 70.0
EARTH_RADIUS_M = 6_371_008.8
RADIUS_MARGIN_REL = 0.006
RADIUS_MARGIN_ABS_M = 1.0


class CoveringError(ValueError):
    """A coverage cannot be published within the cell cap at any precision."""


class QueryTooLarge(ValueError):
    """The error circle needs more query cells than allowed; use HTTP discovery instead."""

    def __init__(self, message: str, cells_needed: int | None = None) -> None:
        super().__init__(message)
        self.cells_needed = cells_needed


@dataclass(frozen=True)
class Covering:
    precision: int
    cells: tuple[str, ...]


@dataclass(frozen=True)
class QueryPlan:
    precision: int
    cells: tuple[str, ...]  # the cells at the publication precision
    ancestors: tuple[str, ...]  # every proper prefix of those, shortest first

    @property
    def all_cells(self) -> tuple[str, ...]:
        return self.ancestors + self.cells

    def __len__(self) -> int:
        return len(self.ancestors) + len(self.cells)


def _boxes(cells: list[str]) -> np.ndarray:
    out = np.empty((len(cells), 4))
    for i, c in enumerate(cells):
        b = geocell.bounds(c)
        out[i] = (b.min_lat, b.min_lon, b.max_lat, b.max_lon)
    return out


def cover_polygon(
    geom: Polygon | MultiPolygon,
    precision: int = DEFAULT_PRECISION,
    max_cells: int = DEFAULT_MAX_PUBLISH_CELLS,
) -> Covering:
    """The cells to publish a coverage at (see module doc). ``geom`` is in (lon, lat)."""
    if not 1 <= precision <= geocell.MAX_PRECISION:
        raise CoveringError(f"precision must be 1..{geocell.MAX_PRECISION}")
    if max_cells < 1:
        raise CoveringError("max_cells must be at least 1")
    shapely.prepare(geom)
    best: Covering | None = None
    level = [""]
    # Cells that meet the polygon at level k+1 are children of cells that meet it at k, and
    # every meeting cell has a meeting child, so the count never falls: stop at the first
    # level over the cap. The work per level is at most 32 * max_cells box tests.
    for p in range(1, precision + 1):
        cand = [c for parent in level for c in geocell.children(parent)]
        b = _boxes(cand)
        hit = shapely.intersects(geom, shapely.box(b[:, 1], b[:, 0], b[:, 3], b[:, 2]))
        level = [c for c, h in zip(cand, hit, strict=True) if h]
        if len(level) > max_cells:
            break
        best = Covering(p, tuple(sorted(level)))
    if best is None:
        raise CoveringError(
            f"coverage meets more than {max_cells} cells even at precision 1; split it or raise the cap"
        )
    return best


def _hav_dist(lat1: np.ndarray, lon1: np.ndarray, lat2: np.ndarray, lon2: np.ndarray) -> np.ndarray:
    """Central angle in radians between points given in radians (haversine)."""
    s = np.sin((lat2 - lat1) / 2) ** 2 + np.cos(lat1) * np.cos(lat2) * np.sin((lon2 - lon1) / 2) ** 2
    return 2 * np.arcsin(np.sqrt(np.clip(s, 0.0, 1.0)))


def distance_to_boxes_m(lat: float, lon: float, boxes: np.ndarray) -> np.ndarray:
    """Exact great-circle distance (m) from a point to each closed lon/lat box.

    ``boxes`` rows are (min_lat, min_lon, max_lat, max_lon) in degrees. Along a parallel the
    distance is monotone in the longitude difference, so its minimum over an edge is at an
    end or at the point's own longitude; along a meridian it is unimodal with its minimum at
    ``atan2(sin(lat), cos(lat) cos(dlon))`` if that lies on the edge, else at an end.
    """
    p_lat, p_lon = math.radians(lat), math.radians(lon)
    la1, lo1, la2, lo2 = (np.radians(boxes[:, i]) for i in range(4))
    # Longitude offset of the point from the box's west edge, in [0, 2pi).
    rel = np.mod(p_lon - lo1, 2 * np.pi)
    width = lo2 - lo1
    lon_inside = rel <= width + 1e-15
    lat_inside = (p_lat >= la1) & (p_lat <= la2)
    cands = []
    lon_choices = [lo1, lo2, np.where(lon_inside, p_lon, lo1)]
    for edge_lat in (la1, la2):
        for lo in lon_choices:
            cands.append(_hav_dist(p_lat, p_lon, edge_lat, lo))
    for edge_lon in (lo1, lo2):
        phi_star = np.arctan2(math.sin(p_lat), math.cos(p_lat) * np.cos(edge_lon - p_lon))
        inside = (phi_star >= la1) & (phi_star <= la2)
        for la in (la1, la2, np.where(inside, phi_star, la1)):
            cands.append(_hav_dist(p_lat, p_lon, la, edge_lon))
    d = np.min(np.stack(cands), axis=0)
    d = np.where(lon_inside & lat_inside, 0.0, d)
    return d * EARTH_RADIUS_M


def effective_radius_m(radius_m: float) -> float:
    """The radius the client actually searches: the fix's radius plus the safety margin."""
    return radius_m * (1.0 + RADIUS_MARGIN_REL) + RADIUS_MARGIN_ABS_M


def query_cells(
    lat: float,
    lon: float,
    radius_m: float,
    precision: int = DEFAULT_PRECISION,
    max_cells: int = DEFAULT_MAX_QUERY_CELLS,
) -> QueryPlan:
    """The cells a client queries for a fix with the given accuracy radius."""
    if not (-90.0 <= lat <= 90.0) or not (-180.0 <= lon <= 180.0):
        raise ValueError(f"fix ({lat}, {lon}) is outside lat [-90, 90] / lon [-180, 180]")
    if not math.isfinite(radius_m) or radius_m < 0:
        raise ValueError(f"accuracy radius must be a finite number >= 0, got {radius_m}")
    if radius_m > MAX_QUERY_RADIUS_M:
        raise QueryTooLarge(
            f"accuracy radius {radius_m:.0f} m exceeds the {MAX_QUERY_RADIUS_M:.0f} m limit "
            "of DNS discovery; use the registry's HTTP discovery"
        )
    if not 1 <= precision <= geocell.MAX_PRECISION:
        raise ValueError(f"precision must be 1..{geocell.MAX_PRECISION}")
    r = effective_radius_m(radius_m)
    levels: list[list[str]] = []
    level = [""]
    for _ in range(precision):
        cand = [c for parent in level for c in geocell.children(parent)]
        d = distance_to_boxes_m(lat, lon, _boxes(cand))
        level = [c for c, di in zip(cand, d, strict=True) if di <= r]
        if len(level) > max_cells:
            raise QueryTooLarge(
                f"a {radius_m:.0f} m circle at ({lat:.5f}, {lon:.5f}) needs more than "
                f"{max_cells} cells at precision {precision}; use the registry's HTTP "
                "discovery or a smaller radius",
                cells_needed=len(level),
            )
        levels.append(level)
    ancestors = tuple(c for lvl in levels[:-1] for c in sorted(lvl))
    return QueryPlan(precision, tuple(sorted(levels[-1])), ancestors)


def coverage_distance_m(geom: Polygon | MultiPolygon, lat: float, lon: float) -> float:
    """Distance in metres from a fix to a coverage (0 inside it), on a local equirectangular
    plane at the fix: exact enough at the scales discovery works at (well under 1 % within
    10 km)."""
    kx = math.radians(1.0) * EARTH_RADIUS_M * math.cos(math.radians(lat))
    ky = math.radians(1.0) * EARTH_RADIUS_M

    def to_local(coords: np.ndarray) -> np.ndarray:
        dlon = (coords[:, 0] - lon + 180.0) % 360.0 - 180.0
        return np.column_stack([dlon * kx, (coords[:, 1] - lat) * ky])

    return float(shapely.distance(shapely.transform(geom, to_local), shapely.Point(0.0, 0.0)))


def coverage_meets_circle(geom: Polygon | MultiPolygon, lat: float, lon: float, radius_m: float) -> bool:
    """Whether a coverage comes within ``radius_m`` of a fix: the client's local filter.

    The planar distance (:func:`coverage_distance_m`) is compared with the effective radius (the
    same margin as :func:`query_cells`), so the filter errs toward keeping a service.
    """
    return coverage_distance_m(geom, lat, lon) <= effective_radius_m(radius_m)
