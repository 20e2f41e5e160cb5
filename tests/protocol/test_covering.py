"""Coverings and query cells, including the discovery guarantee as property tests."""

import math

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from shapely.geometry import Polygon

from openflame.protocol import coverage, covering, geocell
from tests.conftest import load_vectors

from .helpers import destination, haversine_m, star_polygon

COV = load_vectors("coverings.json")
QRY = load_vectors("query_cells.json")
R = covering.EARTH_RADIUS_M


def found(plan, cov):
    return bool(set(plan.all_cells) & set(cov.cells))


# ------------------------------------------------------------------ vectors


@pytest.mark.parametrize("v", COV["cases"], ids=lambda v: v["name"])
def test_vector_coverings(v):
    cov = covering.cover_polygon(coverage.parse_coverage(v["geometry"]), v["precision"], v["max_cells"])
    assert cov.precision == v["result_precision"]
    assert list(cov.cells) == v["cells"]


@pytest.mark.parametrize("v", COV["invalid"], ids=lambda v: v["name"])
def test_vector_invalid_coverages(v):
    with pytest.raises(coverage.CoverageError) as e:
        coverage.parse_coverage(v["geometry"])
    assert v["error"].lower() in str(e.value).lower()


@pytest.mark.parametrize("v", QRY["cases"], ids=lambda v: f"{v['lat']},{v['lon']},{v['radius_m']}")
def test_vector_query_cells(v):
    plan = covering.query_cells(v["lat"], v["lon"], v["radius_m"], v["precision"], v["max_cells"])
    assert list(plan.cells) == v["cells"]
    assert list(plan.ancestors) == v["ancestors"]


@pytest.mark.parametrize("v", QRY["errors"], ids=lambda v: f"{v['lat']},{v['radius_m']}")
def test_vector_query_errors(v):
    with pytest.raises(covering.QueryTooLarge, match="HTTP discovery"):
        covering.query_cells(v["lat"], v["lon"], v["radius_m"], v["precision"], v["max_cells"])


# ------------------------------------------------------------------ the guarantee

lats = st.floats(-covering.GUARANTEED_MAX_ABS_LAT, covering.GUARANTEED_MAX_ABS_LAT)
lons = st.floats(-179.9, 179.9)
radii = st.floats(0.0, covering.GUARANTEED_RADIUS_M)
# Radii that stay within the query-cell cap at |lat| <= 70 for other precisions (cells shrink ~5.7x in
# radius per level); the protocol's documented guarantee is for the default precision 7.
RADIUS_BOUND = {5: 5000.0, 6: 2500.0, 7: covering.GUARANTEED_RADIUS_M, 8: 80.0}


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    lat=lats,
    lon=lons,
    r=radii,
    frac=st.floats(0.0, 1.0),
    bearing=st.floats(0, 360),
    size=st.lists(st.floats(0.5, 2500.0), min_size=3, max_size=9),
    rot=st.floats(0, 360),
    precision=st.sampled_from([5, 6, 7, 8]),
)
def test_service_within_radius_is_always_found(lat, lon, r, frac, bearing, size, rot, precision):
    """A coverage containing a point at distance <= r from the fix meets the query cells."""
    r = min(r, RADIUS_BOUND[precision])
    x_lat, x_lon = destination(lat, lon, bearing, frac * r)
    poly = star_polygon(x_lat, x_lon, size, rot)
    minx, _, maxx, _ = poly.bounds
    assume(maxx - minx < 180 and poly.is_valid and poly.area > 0)
    cov = covering.cover_polygon(poly, precision)
    plan = covering.query_cells(lat, lon, r, precision)
    assert found(plan, cov)
    assert len(cov.cells) <= covering.DEFAULT_MAX_PUBLISH_CELLS
    assert cov.precision <= precision


@settings(max_examples=200, deadline=None)
@given(
    lat=lats,
    lon=lons,
    r=radii,
    bearing=st.floats(0, 360),
    spread=st.floats(1.0, 800.0),
    turn=st.floats(-80, 80),
    precision=st.sampled_from([6, 7, 8]),
)
def test_service_touching_the_circle_edge_is_found(lat, lon, r, bearing, spread, turn, precision):
    """The hardest case: the coverage's only point within r is a vertex exactly at distance r."""
    r = min(r, RADIUS_BOUND[precision])
    x_lat, x_lon = destination(lat, lon, bearing, r)
    a_lat, a_lon = destination(x_lat, x_lon, bearing + turn, spread)
    b_lat, b_lon = destination(x_lat, x_lon, bearing + turn + 30, spread)
    poly = Polygon([(x_lon, x_lat), (a_lon, a_lat), (b_lon, b_lat), (x_lon, x_lat)])
    assume(poly.is_valid and poly.area > 0 and poly.bounds[2] - poly.bounds[0] < 180)
    assert found(covering.query_cells(lat, lon, r, precision), covering.cover_polygon(poly, precision))


@settings(max_examples=150, deadline=None)
@given(
    c_lat=lats,
    c_lon=lons,
    size=st.lists(st.floats(2.0, 600.0), min_size=3, max_size=7),
    rot=st.floats(0, 360),
    bearing=st.floats(0, 360),
    dist=st.floats(0, 1500),
    r=radii,
)
def test_random_polygon_random_point(c_lat, c_lon, size, rot, bearing, dist, r):
    """For an independent polygon and fix: if a sampled boundary/interior point is within r, it is found."""
    poly = star_polygon(c_lat, c_lon, size, rot)
    assume(poly.is_valid and poly.bounds[2] - poly.bounds[0] < 180)
    lat, lon = destination(c_lat, c_lon, bearing, dist)
    boundary = [poly.exterior.interpolate(t, normalized=True) for t in np.linspace(0, 1, 400)]
    pts = [(p.y, p.x) for p in boundary] + [(c_lat, c_lon)]
    sampled = min(haversine_m(lat, lon, a, b) for a, b in pts)
    if shapely.contains_xy(poly, lon, lat):
        sampled = 0.0
    plan = covering.query_cells(lat, lon, r, 7)
    if sampled <= r:  # the sampled distance is >= the true one, so this really is within r
        assert found(plan, covering.cover_polygon(poly, 7))


@settings(max_examples=150, deadline=None)
@given(
    c_lat=st.floats(-85, 85),
    c_lon=lons,
    size=st.lists(st.floats(0.5, 20000.0), min_size=3, max_size=8),
    rot=st.floats(0, 360),
    precision=st.integers(3, 9),
    cap=st.integers(32, 300),
)
def test_every_published_cell_meets_the_polygon_and_cap_holds(c_lat, c_lon, size, rot, precision, cap):
    poly = star_polygon(c_lat, c_lon, size, rot)
    assume(poly.is_valid and poly.bounds[2] - poly.bounds[0] < 180)
    cov = covering.cover_polygon(poly, precision, cap)
    assert 1 <= len(cov.cells) <= cap
    assert all(len(c) == cov.precision for c in cov.cells)
    for c in cov.cells:
        b = geocell.bounds(c)
        assert shapely.box(b.min_lon, b.min_lat, b.max_lon, b.max_lat).intersects(poly)
    # The cell holding the star's centre (inside the polygon) is always among them.
    assert geocell.encode(c_lat, c_lon, cov.precision) in cov.cells


@settings(max_examples=200, deadline=None)
@given(lat=lats, lon=lons, r=radii)
def test_documented_bound_holds(lat, lon, r):
    plan = covering.query_cells(lat, lon, r)
    assert len(plan.cells) <= covering.DEFAULT_MAX_QUERY_CELLS
    assert geocell.encode(lat, lon, plan.precision) in plan.cells
    # Ancestors are exactly the prefixes of the cells.
    assert set(plan.ancestors) == {c[:i] for c in plan.cells for i in range(1, len(c))}


@settings(max_examples=100, deadline=None)
@given(
    lat=st.floats(-89.9, 89.9), lon=lons, box_lat=st.floats(-89, 89), box_lon=st.floats(-179, 179), p=st.integers(2, 6)
)
def test_distance_to_box_is_exact(lat, lon, box_lat, box_lon, p):
    """Against a dense sampling of the box: never larger than any sample, and close to the best one."""
    c = geocell.encode(box_lat, box_lon, p)
    b = geocell.bounds(c)
    d = covering.distance_to_boxes_m(lat, lon, np.array([[b.min_lat, b.min_lon, b.max_lat, b.max_lon]]))[0]
    g = np.linspace(0, 1, 60)
    edge = [(b.min_lat + (b.max_lat - b.min_lat) * t, b.min_lon) for t in g]
    edge += [(b.min_lat + (b.max_lat - b.min_lat) * t, b.max_lon) for t in g]
    edge += [(b.min_lat, b.min_lon + (b.max_lon - b.min_lon) * t) for t in g]
    edge += [(b.max_lat, b.min_lon + (b.max_lon - b.min_lon) * t) for t in g]
    sampled = min(haversine_m(lat, lon, a, o) for a, o in edge)
    inside = b.min_lat <= lat <= b.max_lat and b.min_lon <= lon <= b.max_lon
    if inside:
        assert d == 0.0
    else:
        assert d <= sampled + 1e-6
        step = max(b.max_lat - b.min_lat, b.max_lon - b.min_lon) / 59 * math.pi / 180 * R
        assert d >= sampled - step


# ------------------------------------------------------------------ edge cases


def test_tiny_room_is_one_to_four_cells_at_full_precision():
    cov = covering.cover_polygon(star_polygon(40.4433, -79.9436, [1.5] * 4, 45))
    assert cov.precision == 7 and 1 <= len(cov.cells) <= 4


def test_campus_is_coarsened_when_over_the_cap():
    poly = star_polygon(40.4433, -79.9436, [700] * 4, 45)  # about 1 km x 1 km
    assert covering.cover_polygon(poly, 7, 128).precision == 7
    small_cap = covering.cover_polygon(poly, 7, 20)
    assert small_cap.precision < 7 and len(small_cap.cells) <= 20


def test_antimeridian_multipolygon_found_from_both_sides():
    v = next(c for c in COV["cases"] if c["name"] == "antimeridian_cut")
    cov = covering.cover_polygon(coverage.parse_coverage(v["geometry"]))
    assert found(covering.query_cells(-16.4995, 179.9999, 10), cov)
    assert found(covering.query_cells(-16.4995, -179.9999, 10), cov)
    # The query circle itself crosses the antimeridian: cells on both sides are asked.
    plan = covering.query_cells(-16.4995, 180.0, 30)
    lons = {geocell.bounds(c).min_lon for c in plan.cells}
    assert min(lons) < 0 < max(lons)


def test_near_pole_coverage_and_query():
    poly = star_polygon(89.9, 10.0, [5, 5, 5, 5], 45)
    cov = covering.cover_polygon(poly)
    assert cov.cells and len(cov.cells) <= covering.DEFAULT_MAX_PUBLISH_CELLS
    with pytest.raises(covering.QueryTooLarge):
        covering.query_cells(89.999, 0.0, 200)  # a circle around the pole: too many cells


def test_query_circle_containing_pole_is_refused_with_reason():
    with pytest.raises(covering.QueryTooLarge, match="HTTP discovery"):
        covering.query_cells(90.0, 0.0, 50)


@pytest.mark.parametrize("bad", [(91, 0, 10), (0, 181, 10), (0, 0, -1), (0, 0, float("nan"))])
def test_query_rejects_bad_fix(bad):
    with pytest.raises(ValueError):
        covering.query_cells(*bad)


def test_client_filter_matches_circle():
    poly = star_polygon(40.4433, -79.9436, [5] * 6, 0)
    lat, lon = destination(40.4433, -79.9436, 90, 25)  # about 20 m outside the room
    assert not covering.coverage_meets_circle(poly, lat, lon, 10)
    assert covering.coverage_meets_circle(poly, lat, lon, 25)


def test_feature_collection_and_vertex_limit():
    ring = [[0, 0], [0.001, 0], [0.001, 0.001], [0, 0.001], [0, 0]]
    fc = {
        "type": "FeatureCollection",
        "features": [{"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [ring]}}],
    }
    assert coverage.parse_coverage(fc).area > 0
    many = [[math.cos(t) * 0.001, math.sin(t) * 0.001] for t in np.linspace(0, 2 * math.pi, 5000)[:-1]]
    many.append(many[0])
    with pytest.raises(coverage.CoverageError, match="vertices"):
        coverage.parse_coverage({"type": "Polygon", "coordinates": [many]})


def test_area_in_square_metres():
    poly = star_polygon(40.4433, -79.9436, [math.sqrt(2) * 50] * 4, 45)  # 100 m x 100 m
    assert coverage.coverage_area_m2(poly) == pytest.approx(10_000, rel=0.01)
