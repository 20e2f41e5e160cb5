import pytest
from hypothesis import given
from hypothesis import strategies as st

from openflame.protocol import geocell
from tests.conftest import load_vectors

CELLS = load_vectors("geocell_names.json")
INDEP = load_vectors("independent.json")


@pytest.mark.parametrize("v", CELLS["cells"], ids=lambda v: f"{v['cell']}")
def test_vector_cell_name_bounds(v):
    assert geocell.encode(v["lat"], v["lon"], v["precision"]) == v["cell"]
    assert geocell.cell_to_name(v["cell"], v["apex"]) == v["name"]
    assert geocell.name_to_cell(v["name"], v["apex"]) == v["cell"]
    b = geocell.bounds(v["cell"])
    assert [b.min_lat, b.min_lon, b.max_lat, b.max_lon] == v["bounds"]
    assert b.min_lat <= v["lat"] <= b.max_lat and b.min_lon <= v["lon"] <= b.max_lon


@pytest.mark.parametrize("v", CELLS["bad_names"], ids=lambda v: v["name"])
def test_vector_bad_names(v):
    with pytest.raises(geocell.GeoCellError, match=v["error"]):
        geocell.name_to_cell(v["name"], v["apex"])


def test_independent_geohash_examples():
    a, b = INDEP["geohash"]
    assert geocell.encode(a["lat"], a["lon"], len(a["cell"])) == a["cell"]
    assert geocell.cell_to_name(b["cell"], b["apex"]) == b["name"]


def test_names_are_case_insensitive_and_accept_trailing_dot():
    assert geocell.name_to_cell("7.U.R.5.R.D.VPS.Example.ORG.", "vps.example.org.") == "dr5ru7"


@pytest.mark.parametrize("bad", ["", "abc", "dr5ru7dr5ru7d", "dr 5"])
def test_bad_geohash_rejected(bad):
    with pytest.raises(geocell.GeoCellError):
        geocell.validate_geohash(bad)


def test_children_nest_inside_parent():
    pb = geocell.bounds("dr5")
    kids = geocell.children("dr5")
    assert len(kids) == 32
    area = 0.0
    for k in kids:
        b = geocell.bounds(k)
        assert pb.min_lat <= b.min_lat <= b.max_lat <= pb.max_lat
        assert pb.min_lon <= b.min_lon <= b.max_lon <= pb.max_lon
        area += (b.max_lat - b.min_lat) * (b.max_lon - b.min_lon)
    assert area == pytest.approx((pb.max_lat - pb.min_lat) * (pb.max_lon - pb.min_lon), rel=1e-12)
    assert geocell.ancestors("dr5ru") == ["d", "dr", "dr5", "dr5r"]


@given(st.floats(-90, 90), st.floats(-180, 180), st.integers(1, 12))
def test_roundtrip_point_in_cell(lat, lon, p):
    c = geocell.encode(lat, lon, p)
    b = geocell.bounds(c)
    assert b.min_lat <= lat <= b.max_lat and b.min_lon <= lon <= b.max_lon
    assert geocell.name_to_cell(geocell.cell_to_name(c, "a.example"), "a.example") == c


@pytest.mark.parametrize("bad", ["not a name!", "-x.org", "x-.org", "a..b", "", "x" * 64 + ".org"])
def test_bad_apex_rejected(bad):
    with pytest.raises(geocell.GeoCellError):
        geocell.validate_apex(bad)
