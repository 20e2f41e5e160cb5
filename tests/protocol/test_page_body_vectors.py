"""The pages' bodies (protocol §19): GET /v1/node and /v1/map (openflame.protocol.nodeinfo), the
explorer's answers (openflame.protocol.explorer), on the shared vectors
(tests/vectors/nodeinfo_bodies.json, explorer_answers.json; the TypeScript twins check the same
files in client-sdk/ts/test/bodies.test.ts)."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from openflame.protocol.explorer import ExplorerConfig, ExplorerServices
from openflame.protocol.nodeinfo import MapInfo, NodeInfo
from tests.conftest import load_vectors

MODELS = {"node": NodeInfo, "map": MapInfo, "services": ExplorerServices, "config": ExplorerConfig}
CASES = [(f, c) for f in ("nodeinfo_bodies.json", "explorer_answers.json") for c in load_vectors(f)["valid"]]
BAD = [(f, c) for f in ("nodeinfo_bodies.json", "explorer_answers.json") for c in load_vectors(f)["invalid"]]


@pytest.mark.parametrize(("file", "case"), CASES)
def test_valid_bodies_are_accepted_and_written_back_unchanged(file, case):
    model = MODELS[case["kind"]].model_validate(case["body"])
    assert model.model_dump(mode="json") == case["body"]
    # From the JSON text too, as a reader gets it.
    assert MODELS[case["kind"]].model_validate_json(model.model_dump_json()) == model


@pytest.mark.parametrize(("file", "case"), BAD)
def test_invalid_bodies_are_refused_naming_the_field(file, case):
    with pytest.raises(ValidationError) as e:
        MODELS[case["kind"]].model_validate(case["body"])
    assert case["error"] in str(e.value)


def test_every_field_is_required():
    """A body without any one of its fields is refused: both languages state every field."""
    body = load_vectors("nodeinfo_bodies.json")["valid"][0]["body"]
    for k in body:
        with pytest.raises(ValidationError, match=k):
            NodeInfo.model_validate({x: v for x, v in body.items() if x != k})
