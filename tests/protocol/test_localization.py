import pytest
from pydantic import ValidationError

from openflame.protocol.localization import LocalizationRequest, LocalizationResponse

POSE = {"frame_id": "m", "position": {"x": 1, "y": 2, "z": 3}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}


def test_request_roundtrip_and_defaults():
    r = LocalizationRequest.model_validate(
        {
            "intrinsics": {"model": "PINHOLE", "width": 640, "height": 480, "params": [500, 500, 320, 240]},
            "gps": {"lat": 40.4, "lon": -79.9, "accuracy_m": 8},
        }
    )
    assert r.camera_axes == "opencv"
    assert LocalizationRequest.model_validate_json(r.model_dump_json()) == r


@pytest.mark.parametrize(
    "intr,msg",
    [
        ({"model": "PINHOLE", "width": 640, "height": 480, "params": [500, 320, 240]}, "takes 4 params"),
        ({"model": "PINHOLE", "width": 640, "height": 480, "params": [-5, 500, 320, 240]}, "positive"),
        ({"model": "FISHEYE", "width": 640, "height": 480, "params": [1]}, "model"),
        ({"model": "SIMPLE_PINHOLE", "width": 0, "height": 480, "params": [1, 2, 3]}, "width"),
    ],
)
def test_bad_intrinsics_say_what_is_wrong(intr, msg):
    with pytest.raises(ValidationError, match=msg):
        LocalizationRequest.model_validate({"intrinsics": intr})


def test_response_status_rules():
    ok = LocalizationResponse.model_validate(
        {
            "status": "ok",
            "pose": POSE,
            "confidence": {"value": 0.9, "method": "inlier-calibrated"},
            "inliers": {"num_inliers": 120, "num_matches": 300},
            "timings_ms": {"retrieval": 12.5, "pnp": 30.1},
        }
    )
    assert ok.pose.convention == "camera_to_map"
    with pytest.raises(ValidationError, match="carries a pose and a confidence"):
        LocalizationResponse.model_validate({"status": "ok"})
    with pytest.raises(ValidationError, match="carries no pose"):
        LocalizationResponse.model_validate({"status": "out_of_coverage", "pose": POSE})
    with pytest.raises(ValidationError):
        LocalizationResponse.model_validate({"status": "ok", "pose": POSE, "confidence": {"value": 1.5, "method": "x"}})
    assert LocalizationResponse(status="unauthorized", message="token expired").pose is None


def test_uncertain_carries_a_pose_and_no_intrinsics_is_a_request():
    u = LocalizationResponse.model_validate(
        {"status": "uncertain", "pose": POSE, "confidence": {"value": 0.18, "method": "inlier-logistic"}}
    )
    assert u.pose is not None and u.status == "uncertain"
    with pytest.raises(ValidationError, match="'uncertain' answer carries a pose"):
        LocalizationResponse.model_validate({"status": "uncertain", "message": "x"})
    # A photo without EXIF: no intrinsics; the node estimates the focal length.
    assert LocalizationRequest.model_validate({}).intrinsics is None
