"""Buildings and levels in a coverage (protocol 1.3): the shared vectors, and the rules each
vector stands for checked once more with one thing changed."""

import pytest
from pydantic import ValidationError

from openflame.protocol.manifest import Coverage, ServiceManifest
from tests.conftest import load_vectors

from .helpers import device_vertical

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


# ------------------------------------------------------------------ the vertical rule (section 8.2)

LV = load_vectors("client_levels.json")


def _services():
    out = []
    for s in LV["services"]:
        cov = Coverage.model_validate(
            {"geometry": V["manifest"]["coverage"]["geometry"], **{k: s[k] for k in ("building", "levels") if k in s}}
        )
        out.append((s["service_id"], cov.building.id if cov.building else None, cov.levels))
    return out


@pytest.mark.parametrize("case", LV["cases"], ids=[c["device"] for c in LV["cases"]])
def test_vertical_rule_vectors(case):
    from openflame.protocol.levels import keep_and_rank

    kept, verdicts = keep_and_rank(_services(), device_vertical(case))
    assert kept == case["kept"]
    assert {sid: {"verdict": v.verdict, "ordinals": list(v.ordinals)} for sid, v in verdicts.items()} == case[
        "verdicts"
    ]


def test_vertical_rule_constants():
    from openflame.protocol import levels

    assert (LV["k_sigma"], LV["max_vertical_accuracy_m"]) == (levels.K_SIGMA, levels.MAX_VERTICAL_ACCURACY_M)


def test_the_interval_is_k_sigma_wide():
    """A device 1.9 sigma above a level's top meets it; 2.1 sigma above does not (K = 2)."""
    from openflame.protocol.levels import K_SIGMA, Vertical, level_verdict
    from openflame.protocol.manifest import Level

    lv = [Level.model_validate({"name": "G", "ordinal": 0, "altitude": {"min_m": 280.0, "max_m": 283.5}})]
    assert K_SIGMA == 2.0
    assert level_verdict("b", lv, Vertical(283.5 + 1.9, 1.0)).verdict == "meets"
    assert level_verdict("b", lv, Vertical(283.5 + 2.1, 1.0)).verdict == "excluded"
    assert level_verdict("b", lv, Vertical(280.0 - 2.1, 1.0)).verdict == "excluded"


@pytest.mark.parametrize("bad", [(float("nan"), 1.0), (281.0, -1.0), (281.0, float("inf"))])
def test_a_vertical_with_a_bad_number_is_refused(bad):
    from openflame.protocol.levels import Vertical

    with pytest.raises(ValueError):
        Vertical(*bad)


@pytest.mark.parametrize("case", LV["level_at"], ids=lambda c: f"{c['service_id']}-{c['height_m']}-{c['device']}")
def test_the_level_a_pose_is_on(case):
    from openflame.protocol.levels import level_at

    svc = next(s for s in LV["services"] if s["service_id"] == case["service_id"])
    cov = Coverage.model_validate(
        {"geometry": V["manifest"]["coverage"]["geometry"], **{k: svc[k] for k in ("building", "levels") if k in svc}}
    )
    dev = device_vertical(next(c for c in LV["cases"] if c["device"] == case["device"])) if case["device"] else None
    ref = level_at(cov, case["height_m"], case["datum"], dev)
    assert (ref.to_json() if ref else None) == case["level"]
