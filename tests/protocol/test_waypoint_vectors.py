"""The waypoint document with landmarks (protocol §18): the Python reference on the shared vectors
(tests/vectors/waypoints.json; the TypeScript twin checks the same file in
client-sdk/ts/test/waypoints.test.ts)."""

from __future__ import annotations

import numpy as np
import pytest

from openflame.protocol.geometry import Sim3
from openflame.protocol.waypoints import (
    LANDMARK_KINDS,
    LandmarkError,
    WaypointIn,
    landmark_position,
    parse_document,
)
from tests.conftest import load_vectors

V = load_vectors("waypoints.json")


@pytest.mark.parametrize("case", V["documents"])
def test_documents_parse_with_their_landmarks(case):
    doc = parse_document(case["document"])
    assert [w.id for w in doc.waypoints if w.kind is not None] == case["landmarks"]


@pytest.mark.parametrize("case", V["bad_documents"])
def test_bad_documents_are_refused_naming_the_fault(case):
    with pytest.raises(ValueError) as e:
        parse_document(case["document"])
    assert case["error"] in str(e.value)


@pytest.mark.parametrize("case", V["landmark_positions"])
def test_landmark_positions_in_the_app_frame(case):
    doc = parse_document(V["documents"][case["document"]]["document"])
    T = case["app_from_map"]
    fit = Sim3(np.array(T["R"]).reshape(3, 3), np.array(T["t"]), T["s"])
    got = landmark_position(doc, case["landmark"], fit, frame_id=case["frame_id"])
    assert np.allclose(got, case["app_position"], atol=1e-9)
    # The same transform as a 4x4 matrix places it alike; the inverse transform does not.
    assert np.allclose(landmark_position(doc, case["landmark"], fit.matrix()), case["app_position"], atol=1e-9)
    assert not np.allclose(landmark_position(doc, case["landmark"], fit.inverse()), case["app_position"], atol=1e-3)


@pytest.mark.parametrize("case", V["landmark_errors"])
def test_landmark_errors(case):
    doc = parse_document(V["documents"][case["document"]]["document"])
    with pytest.raises(LandmarkError, match=case["error"]):
        landmark_position(doc, case["landmark"], Sim3(), frame_id=case["frame_id"])


def test_every_kind_is_accepted_and_no_other():
    for k in LANDMARK_KINDS:
        assert WaypointIn.model_validate({"name": "x", "kind": k, "position": {"x": 0, "y": 0, "z": 0}}).kind == k
    with pytest.raises(ValueError):
        WaypointIn.model_validate({"name": "x", "kind": "Door", "position": {"x": 0, "y": 0, "z": 0}})
