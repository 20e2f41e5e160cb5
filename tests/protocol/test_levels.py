"""Buildings and levels in a coverage (protocol 1.3): the shared vectors, and the rules each
vector stands for checked once more with one thing changed."""

import pytest
from pydantic import ValidationError

from openflame.protocol.manifest import Coverage, ServiceManifest
from tests.conftest import load_vectors

V = load_vectors("coverage_levels.json")


@pytest.mark.parametrize("case", V["valid"], ids=[c["name"] for c in V["valid"]])
def test_valid_coverages(case):
    cov = Coverage.model_validate(case["coverage"])
    assert cov.model_dump(mode="json", exclude_none=True) == case["parsed"]


@pytest.mark.parametrize("case", V["invalid"], ids=[c["name"] for c in V["invalid"]])
def test_invalid_coverages(case):
    with pytest.raises(ValidationError) as e:
        Coverage.model_validate(case["coverage"])
    assert case["error"] in str(e.value)


def test_manifest_with_levels():
    m = ServiceManifest.from_dict(V["manifest"])
    assert [lv.ordinal for lv in m.coverage.levels] == [0, 1]
    assert m.coverage.building.id == "cmu-gates"
    assert m.to_dict() == V["manifest"]


def test_limits_are_the_models():
    from openflame.protocol import manifest

    lim = V["limits"]
    assert (lim["max_levels"], lim["ordinal_limit"], lim["altitude_limit_m"]) == (
        manifest.MAX_LEVELS,
        manifest.ORDINAL_LIMIT,
        manifest.ALTITUDE_LIMIT_M,
    )


def test_a_shared_boundary_is_not_an_overlap_but_a_millimetre_is():
    base = next(c for c in V["valid"] if c["name"] == "two levels sharing a boundary")["coverage"]
    Coverage.model_validate(base)
    levels = [dict(lv) for lv in base["levels"]]
    levels[1] = {**levels[1], "altitude": {**levels[1]["altitude"], "min_m": levels[0]["altitude"]["max_m"] - 0.001}}
    with pytest.raises(ValidationError, match="without overlapping"):
        Coverage.model_validate({**base, "levels": levels})
