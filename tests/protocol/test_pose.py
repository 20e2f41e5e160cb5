import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pyproj import Transformer

from openflame.protocol import pose
from tests.conftest import load_vectors

V = load_vectors("pose_conversions.json")


def rot_close(q1, q2, tol=1e-9):
    return abs(abs(float(np.dot(q1, q2))) - 1.0) < tol


@pytest.mark.parametrize("i", range(len(V["conversions"])))
def test_vector_conversions(i):
    c = V["conversions"][i]
    R_cw = pose.quat_to_matrix(c["cam_from_world"]["quaternion_xyzw"])
    p = pose.from_cam_from_world(R_cw, np.array(c["cam_from_world"]["translation"]))
    assert rot_close(pose.matrix_to_quat(p.R), c["camera_to_map_opencv"]["quaternion_xyzw"])
    assert np.allclose(p.t, c["camera_to_map_opencv"]["position"], atol=1e-9)
    gl = p.with_camera_axes("opengl")
    assert rot_close(pose.matrix_to_quat(gl.R), c["camera_to_map_opengl"]["quaternion_xyzw"])
    assert np.allclose(gl.t, c["camera_to_map_opengl"]["position"], atol=1e-9)


@pytest.mark.parametrize("i", range(len(V["geopose"])))
def test_vector_geopose(i):
    g = V["geopose"][i]
    anchor = pose.GeoPose.model_validate(V["anchor"])
    cam = pose.RigidPose(
        pose.quat_to_matrix(g["camera_to_map_quaternion_xyzw"]), np.array(g["camera_to_map_position"]), "opencv"
    )
    out = pose.map_pose_to_geopose(cam, anchor)
    exp = g["geopose"]
    assert out.position.lat == pytest.approx(exp["position"]["lat"], abs=1e-10)
    assert out.position.lon == pytest.approx(exp["position"]["lon"], abs=1e-10)
    assert out.position.h == pytest.approx(exp["position"]["h"], abs=1e-6)
    q = out.quaternion
    assert rot_close([q.x, q.y, q.z, q.w], [exp["quaternion"][k] for k in "xyzw"])


def test_axis_conventions_by_hand():
    # A camera looking north (OpenCV z forward = map +y) with image-down = map -z (ENU map).
    R = np.column_stack([[1, 0, 0], [0, 0, -1], [0, 1, 0]])  # columns: cam x, y, z in map coords
    p = pose.RigidPose(R.astype(float), np.zeros(3), "opencv")
    gl = p.with_camera_axes("opengl")
    assert np.allclose(gl.R @ [0, 0, -1], [0, 1, 0])  # OpenGL looks along -z: still north
    assert np.allclose(gl.R @ [0, 1, 0], [0, 0, 1])  # OpenGL y is up
    assert np.allclose(gl.with_camera_axes("opencv").R, R)


def test_quaternion_order_is_xyzw():
    # 90 degrees about z: x -> y.
    q = [0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)]
    assert np.allclose(pose.quat_to_matrix(q) @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(pose.matrix_to_quat(pose.quat_to_matrix(q)), q)


@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 0.1))
def test_quaternion_roundtrip(v):
    q = np.array(v) / np.linalg.norm(v)
    q2 = pose.matrix_to_quat(pose.quat_to_matrix(q))
    assert q2[3] >= 0 and rot_close(q, q2, 1e-9)


def test_wire_roundtrip():
    rng = np.random.default_rng(1)
    R = pose.quat_to_matrix(rng.normal(size=4))
    p = pose.RigidPose(R, rng.normal(size=3), "opengl")
    back = pose.RigidPose.from_wire(p.to_wire("map-1"))
    assert np.allclose(back.R, p.R) and np.allclose(back.t, p.t) and back.camera_axes == "opengl"
    assert p.to_wire("map-1").convention == "camera_to_map"


@pytest.mark.parametrize(
    "lat,lon,h", [(40.4433, -79.9436, 281.0), (-33.8, 151.2, 10.0), (89.95, 10.0, 5.0), (0.0, 180.0, -20.0)]
)
def test_geodesy_against_pyproj(lat, lon, h):
    to_ecef = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    x, y, z = to_ecef.transform(lon, lat, h)
    assert np.allclose(pose.geodetic_to_ecef(lat, lon, h), [x, y, z], atol=1e-6)
    la, lo, hh = pose.ecef_to_geodetic(np.array([x, y, z]))
    assert la == pytest.approx(lat, abs=1e-10) and hh == pytest.approx(h, abs=1e-5)
    assert (lo - lon + 180) % 360 - 180 == pytest.approx(0, abs=1e-10)


def test_geopose_of_offsets_matches_pyproj_enu():
    anchor = pose.GeoPose.model_validate(V["anchor"])
    a = anchor.position
    cam = pose.RigidPose(np.eye(3), np.array([300.0, -200.0, 12.0]))
    g = pose.map_pose_to_geopose(cam, anchor)
    # Independent: pyproj's topocentric (ENU) conversion.
    enu = Transformer.from_pipeline(
        f"+proj=pipeline +step +proj=cart +ellps=WGS84 +step +proj=topocentric +ellps=WGS84 "
        f"+lat_0={a.lat} +lon_0={a.lon} +h_0={a.h}"
    )
    e, n, u = enu.transform(np.radians(g.position.lon), np.radians(g.position.lat), g.position.h, radians=True)
    assert np.allclose([e, n, u], [300.0, -200.0, 12.0], atol=1e-4)
    # The camera's axes stay nearly aligned with ENU 360 m away (Earth curvature: ~0.003 degrees).
    q = g.quaternion
    assert 2 * np.degrees(np.arccos(min(1.0, abs(q.w)))) < 0.01
