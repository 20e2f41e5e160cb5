"""Coverage polygons (GeoJSON, RFC 7946) and their validation.

RFC 7946 section 3.1.1 makes every edge a straight line in longitude/latitude, so coverage
geometry is planar in (lon, lat) degrees and shapely's planar predicates are the exact ones.
A polygon that crosses the antimeridian must be cut into a MultiPolygon (RFC 7946 3.1.9).
"""

from __future__ import annotations

import math
from typing import Any

import shapely
from shapely.geometry import MultiPolygon, Polygon, shape
from shapely.validation import explain_validity

#: Most vertices a coverage may have: bounds the work a registry or client does per manifest.
MAX_COVERAGE_VERTICES = 4096


class CoverageError(ValueError):
    """A coverage polygon is invalid; the message says what is wrong and where."""


def _check_positions(coords: Any, path: str) -> None:
    if not isinstance(coords, list) or len(coords) < 4:
        raise CoverageError(f"{path}: a linear ring needs at least 4 positions")
    for i, pos in enumerate(coords):
        if not isinstance(pos, list) or not 2 <= len(pos) <= 3:
            raise CoverageError(f"{path}[{i}]: a position is [lon, lat] or [lon, lat, alt]")
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in pos):
            raise CoverageError(f"{path}[{i}]: coordinates must be numbers")
        if not all(math.isfinite(v) for v in pos):
            raise CoverageError(f"{path}[{i}]: coordinates must be finite")
        lon, lat = pos[0], pos[1]
        if not -180.0 <= lon <= 180.0:
            raise CoverageError(f"{path}[{i}]: longitude {lon} is outside [-180, 180]")
        if not -90.0 <= lat <= 90.0:
            raise CoverageError(f"{path}[{i}]: latitude {lat} is outside [-90, 90]")
    if coords[0][:2] != coords[-1][:2]:
        raise CoverageError(f"{path}: the ring is not closed (first and last positions differ)")


def _check_polygon_coords(rings: Any, path: str) -> None:
    if not isinstance(rings, list) or not rings:
        raise CoverageError(f"{path}: a Polygon needs at least one linear ring")
    for j, ring in enumerate(rings):
        _check_positions(ring, f"{path}[{j}]")


def _extract_geometry(obj: Any) -> dict[str, Any]:
    if not isinstance(obj, dict) or "type" not in obj:
        raise CoverageError("coverage must be a GeoJSON object with a 'type'")
    kind = obj["type"]
    if kind == "Feature":
        return _extract_geometry(obj.get("geometry"))
    if kind == "FeatureCollection":
        feats = obj.get("features")
        if not isinstance(feats, list) or not feats:
            raise CoverageError("FeatureCollection has no features")
        polys: list[Any] = []
        for f in feats:
            g = _extract_geometry(f)
            polys.extend([g["coordinates"]] if g["type"] == "Polygon" else g["coordinates"])
        return {"type": "MultiPolygon", "coordinates": polys}
    if kind not in ("Polygon", "MultiPolygon"):
        raise CoverageError(f"coverage must be a Polygon or MultiPolygon, got {kind!r}")
    if "coordinates" not in obj:
        raise CoverageError(f"{kind} has no 'coordinates'")
    return {"type": kind, "coordinates": obj["coordinates"]}


def parse_coverage(obj: Any) -> Polygon | MultiPolygon:
    """Validate a GeoJSON Polygon, MultiPolygon, Feature or FeatureCollection of polygons.

    Returns the shapely geometry in (lon, lat) degrees; altitude values are ignored here
    (altitude and floors travel beside the geometry in the manifest).
    """
    geo = _extract_geometry(obj)
    coords = geo["coordinates"]
    if geo["type"] == "Polygon":
        _check_polygon_coords(coords, "coordinates")
        parts = [coords]
    else:
        if not isinstance(coords, list) or not coords:
            raise CoverageError("MultiPolygon needs at least one polygon")
        for k, poly in enumerate(coords):
            _check_polygon_coords(poly, f"coordinates[{k}]")
        parts = coords
    n_vertices = sum(len(ring) for poly in parts for ring in poly)
    if n_vertices > MAX_COVERAGE_VERTICES:
        raise CoverageError(f"coverage has {n_vertices} vertices; the limit is {MAX_COVERAGE_VERTICES}")
    for k, poly in enumerate(parts):
        lons = [p[0] for p in poly[0]]
        if max(lons) - min(lons) > 180.0:
            raise CoverageError(
                f"polygon {k} spans more than 180 degrees of longitude: if it crosses the "
                "antimeridian, cut it into a MultiPolygon at +/-180 (RFC 7946 section 3.1.9)"
            )
    geom = shape(
        {"type": geo["type"], "coordinates": [[[p[0], p[1]] for p in r] for r in coords]}
        if geo["type"] == "Polygon"
        else {"type": "MultiPolygon", "coordinates": [[[[p[0], p[1]] for p in r] for r in poly] for poly in coords]}
    )
    if not geom.is_valid:
        raise CoverageError(f"coverage is not a valid polygon: {explain_validity(geom)}")
    if geom.area <= 0.0:
        raise CoverageError("coverage has zero area")
    shapely.prepare(geom)
    return geom


def coverage_area_m2(geom: Polygon | MultiPolygon) -> float:
    """Area on the WGS 84 ellipsoid in square metres (edges taken as geodesics)."""
    from pyproj import Geod

    area, _ = Geod(ellps="WGS84").geometry_area_perimeter(geom)
    return abs(area)
