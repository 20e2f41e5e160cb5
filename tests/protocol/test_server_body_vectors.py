"""The servers' other bodies on the shared vectors: the scan API (openflame.protocol.scans), the
geo-registration request and answer (openflame.protocol.georegistration) and the /health answers
(openflame.protocol.health) and the waypoint writes' answers (openflame.protocol.waypoints), in
tests/vectors/scan_bodies.json, georegistration_bodies.json, health_bodies.json and
waypoint_writes.json; the TypeScript twins check the same files (client-sdk/ts/test/server-bodies.test.ts)."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from openflame.protocol.georegistration import GeoRegistration, GeoRegistrationIn
from openflame.protocol.health import NodeHealth, RegistryHealth
from openflame.protocol.scans import FrameStored, GpsStored, ScanFrame, ScanGps, ScanJob, ScanStatus
from openflame.protocol.waypoints import WaypointDeleted, WaypointWritten
from tests.conftest import load_vectors

FILES = {
    "scan_bodies.json": {"frame": ScanFrame, "gps": ScanGps, "status": ScanStatus, "job": ScanJob,
                         "stored": FrameStored, "gps_stored": GpsStored},
    "georegistration_bodies.json": {"request": GeoRegistrationIn, "answer": GeoRegistration},
    "health_bodies.json": {"node": NodeHealth, "registry": RegistryHealth},
    "waypoint_writes.json": {"written": WaypointWritten, "deleted": WaypointDeleted},
}  # fmt: skip


def _cases(section: str) -> list:
    return [pytest.param(FILES[f][c["kind"]], c, id=f"{f}-{i}") for f in FILES
            for i, c in enumerate(load_vectors(f)[section])]  # fmt: skip


@pytest.mark.parametrize(("model", "case"), _cases("valid"))
def test_valid_bodies_are_accepted_and_written_back_unchanged(model, case):
    m = model.model_validate(case["body"])
    assert m.model_dump(mode="json", exclude_unset=True) == case["body"]
    assert model.model_validate_json(m.model_dump_json(exclude_unset=True)) == m  # as a reader gets it


@pytest.mark.parametrize(("model", "case"), _cases("invalid"))
def test_invalid_bodies_are_refused_naming_the_field(model, case):
    with pytest.raises(ValidationError) as e:
        model.model_validate(case["body"])
    assert case["error"] in str(e.value)


@pytest.mark.parametrize(("model", "case"), _cases("invalid_text"))
def test_nan_and_infinity_in_the_text_are_refused(model, case):
    with pytest.raises(ValidationError) as e:
        model.model_validate_json(case["text"])
    assert case["error"] in str(e.value)


ANSWERS = [("health_bodies.json", "node"), ("health_bodies.json", "registry"), ("scan_bodies.json", "status"),
           ("georegistration_bodies.json", "answer"), ("waypoint_writes.json", "written"),
           ("waypoint_writes.json", "deleted")]  # fmt: skip


@pytest.mark.parametrize(("file", "kind"), ANSWERS)
def test_every_field_of_an_answer_is_required(file, kind):
    """An answer without any one of its fields is refused (a scan job's keys are its state's)."""
    model = FILES[file][kind]
    body = next(c["body"] for c in load_vectors(file)["valid"] if c["kind"] == kind)
    for k in body:
        with pytest.raises(ValidationError, match=k):
            model.model_validate({x: v for x, v in body.items() if x != k})


def test_a_scan_frame_checks_its_rotation_the_way_numpy_did():
    """The rigid-transform check (pure Python, so the protocol needs no numpy for it) refuses a
    mirror and a shear and takes a rotation rounded as JSON writes it."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    frame = load_vectors("scan_bodies.json")["valid"][0]["body"]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [0.3, -1.1, 2.0]).as_matrix()
    ScanFrame.model_validate({**frame, "transform_matrix": np.round(T, 6).tolist()})
    for bad in (np.diag([1.0, 1.0, -1.0, 1.0]), np.diag([1.0, 1.01, 1.0, 1.0])):
        with pytest.raises(ValidationError, match="not a rotation"):
            ScanFrame.model_validate({**frame, "transform_matrix": bad.tolist()})
