"""Selector (trust by ATE against VIO, quarantine) and stitcher (eq. 4, robust averaging, frame graph)."""

from __future__ import annotations

import numpy as np
import pytest

from openflame.client.selector import QuarantineRule, Selector
from openflame.client.stitcher import FrameGraph, Stitcher
from openflame.protocol.geometry import (
    Sim3,
    average_headings,
    average_rotations,
    frame_with_up,
    geometric_median,
    rotation_angle_deg,
    so3_exp,
)
from openflame.testbed.simulator import random_rotation


def _walk(rng: np.random.Generator, n: int, step: float = 0.7) -> list[np.ndarray]:
    out, p = [], np.zeros(3)
    for _ in range(n):
        p = p + np.append(rng.normal(size=2), 0.1 * rng.normal()) * step
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = random_rotation(rng), p
        out.append(T)
    return out


def _add(sel: Selector, sid: str, *args, **kw):
    """Record one answer and return the service's score after it."""
    sel.add(sid, *args, **kw)
    return sel.score(sid)


def _noisy(rng, T: np.ndarray, st: float, sr_deg: float) -> np.ndarray:
    out = T.copy()
    out[:3, :3] = T[:3, :3] @ so3_exp(rng.normal(scale=np.radians(sr_deg), size=3))
    out[:3, 3] += rng.normal(scale=st, size=3)
    return out


def test_selector_ranks_by_ate_after_three_frames_and_says_not_yet_before() -> None:
    rng = np.random.default_rng(1)
    vio = _walk(rng, 8)
    good, bad = Sim3(random_rotation(rng), rng.normal(size=3) * 5), Sim3(random_rotation(rng), rng.normal(size=3))
    sel = Selector(window=10)
    for k, D in enumerate(vio):
        s1 = _add(sel, "good", k, D, _noisy(rng, good.apply_pose(D), 0.03, 1), 0.8)
        s2 = _add(sel, "noisy", k, D, _noisy(rng, bad.apply_pose(D), 0.4, 5), 0.3)
        if k < 2:
            assert s1.status == s2.status == "not_yet" and "frames" in s1.reason
            assert sel.best() is None
    assert sel.best().service_id == "good"
    assert sel.score("good").ate_m < 0.06 < 0.2 < sel.score("noisy").ate_m
    assert [s.service_id for s in sel.ranking()] == ["good", "noisy"]
    assert not sel.quarantined  # low claimed confidence, large error: honest, not quarantined


def test_too_little_motion_is_not_yet() -> None:
    sel = Selector(min_motion_m=0.1)
    for k in range(5):
        T = np.eye(4)
        T[:3, 3] = [0.01 * k, 0, 0]
        s = _add(sel, "a", k, T, T, 0.9)
    assert s.status == "not_yet" and "too little motion" in s.reason
    assert sel.best() is None


def test_sim3_selector_for_maps_without_metric_scale() -> None:
    rng = np.random.default_rng(2)
    X = Sim3(random_rotation(rng), rng.normal(size=3), 0.31)
    sel = Selector()
    for k, D in enumerate(_walk(rng, 6)):
        s = _add(sel, "sfm", k, D, _noisy(rng, X.apply_pose(D), 0.0, 0), 0.9, metric_scale=False)
    assert s.status == "ok" and s.ate_m < 1e-9 and abs(s.scale - 0.31) < 1e-9
    # The same answers as if metric: SE(3) cannot explain the scale.
    sel2 = Selector()
    for k, D in enumerate(_walk(np.random.default_rng(2), 6)):
        s2 = _add(sel2, "sfm", k, D, X.apply_pose(D), 0.9)
    assert s2.ate_m > 0.3


def test_malicious_service_is_quarantined_at_the_first_scored_window() -> None:
    rng = np.random.default_rng(3)
    X = Sim3(random_rotation(rng), rng.normal(size=3))
    sel = Selector(quarantine=QuarantineRule(strikes=1))
    events = []
    for k, D in enumerate(_walk(rng, 5)):
        T = X.apply_pose(D)
        d = rng.normal(size=3)
        T[:3, 3] += d / np.linalg.norm(d) * rng.uniform(0.5, 2.0)
        events.append(_add(sel, "evil", k, D, T, 0.97).status)
    assert events[:3] == ["not_yet", "not_yet", "quarantined"]
    assert "claimed confidence 0.97" in sel.quarantined["evil"]
    assert sel.best() is None
    sel.release("evil")
    assert not sel.is_quarantined("evil")


def test_selector_refuses_bad_input() -> None:
    sel = Selector()
    with pytest.raises(ValueError, match="confidence"):
        sel.add("a", 0, np.eye(4), np.eye(4), 1.5)
    with pytest.raises(ValueError, match="4x4"):
        sel.add("a", 0, np.eye(3), np.eye(4), 0.5)
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        sel.add("a", 0, bad, np.eye(4), 0.5)
    assert sel.score("a").frames == 0  # nothing was recorded
    with pytest.raises(ValueError, match="window"):
        Selector(window=2)


def test_robust_averages_ignore_outliers() -> None:
    rng = np.random.default_rng(4)
    R0 = random_rotation(rng)
    Rs = [R0 @ so3_exp(rng.normal(scale=0.01, size=3)) for _ in range(20)] + [random_rotation(rng) for _ in range(4)]
    assert rotation_angle_deg(average_rotations(Rs).T @ R0) < 0.5
    assert rotation_angle_deg(average_rotations(Rs, robust=False).T @ R0) > 1.0
    P = np.vstack([rng.normal(scale=0.01, size=(20, 3)), rng.normal(scale=50, size=(4, 3))])
    assert np.linalg.norm(geometric_median(P)) < 0.05


def test_stitcher_recovers_map_to_map_transform_eq4() -> None:
    rng = np.random.default_rng(5)
    XA, XB = Sim3(random_rotation(rng), rng.normal(size=3) * 3), Sim3(random_rotation(rng), rng.normal(size=3) * 3)
    st = Stitcher()
    vio = _walk(rng, 12)
    for D in vio[:6]:
        st.add("A", D, _noisy(rng, XA.apply_pose(D), 0.0, 0))
    assert st.transform("A", "B") is None
    st.add("B", vio[6], XB.apply_pose(vio[6]))
    true = XA @ XB.inverse()
    T = st.transform("A", "B")
    # Eq. 4 from one pair of answers, C_V1 C_D^-1 C'_D C'_V2^-1, is the same transform.
    C1, D1, D2, C2 = XA.apply_pose(vio[0]), vio[0], vio[6], XB.apply_pose(vio[6])
    eq4 = C1 @ np.linalg.inv(D1) @ D2 @ np.linalg.inv(C2)
    np.testing.assert_allclose(T.matrix(), eq4, atol=1e-9)
    np.testing.assert_allclose(T.matrix(), true.matrix(), atol=1e-9)


def test_stitcher_is_robust_to_a_wild_answer_and_handles_sim3() -> None:
    rng = np.random.default_rng(6)
    XA = Sim3(random_rotation(rng), rng.normal(size=3))
    XB = Sim3(random_rotation(rng), rng.normal(size=3), 2.5)
    st = Stitcher(half_life=0)
    vio = _walk(rng, 20)
    for i, D in enumerate(vio[:10]):
        C = _noisy(rng, XA.apply_pose(D), 0.05, 1)
        if i == 4:
            C = _noisy(rng, C, 3.0, 90)  # one wild answer
        st.add("A", D, C)
    st.add("B", vio[10], XB.apply_pose(vio[10]), metric_scale=False)
    assert st.map_from_vio("B") is None  # scale unknown from one answer: not yet
    for D in vio[11:14]:
        st.add("B", D, _noisy(rng, XB.apply_pose(D), 0.02, 0.5), metric_scale=False)
    XBe = st.map_from_vio("B")
    assert abs(XBe.s - 2.5) < 0.1
    XAe = st.map_from_vio("A")
    assert rotation_angle_deg(XAe.R.T @ XA.R) < 1.0
    assert np.linalg.norm(XAe.t - XA.t) < 0.1


def test_frame_graph_keeps_the_app_pose_continuous_across_a_switch() -> None:
    rng = np.random.default_rng(7)
    XA, XB = Sim3(random_rotation(rng), rng.normal(size=3)), Sim3(random_rotation(rng), rng.normal(size=3))
    st = Stitcher()
    g = FrameGraph(st)
    vio = _walk(rng, 10)
    for D in vio[:5]:
        st.add("A", D, _noisy(rng, XA.apply_pose(D), 0.02, 0.5))
    assert g.use("A")
    before = g.app_pose(vio[5])
    st.add("B", vio[5], _noisy(rng, XB.apply_pose(vio[5]), 0.02, 0.5))
    assert g.use("B")
    after = g.app_pose(vio[5])
    np.testing.assert_allclose(before, after, atol=1e-9)  # no jump at the switch
    # The app frame is A's map: B's answers land there.
    truth_in_a = XA.apply_pose(vio[5])
    assert np.linalg.norm(after[:3, 3] - truth_in_a[:3, 3]) < 0.2
    assert g.app_from_map("A") is not None and g.app_from_map("B") is not None


def _gravity_map(rng: np.random.Generator, up: np.ndarray) -> Sim3:
    """A world -> map transform of a gravity-aligned map whose up axis is ``up`` (world z up)."""
    return Sim3(frame_with_up(up) @ so3_exp([0.0, 0.0, rng.uniform(-np.pi, np.pi)]), rng.normal(size=3) * 3)


def test_heading_helpers() -> None:
    rng = np.random.default_rng(8)
    for up in ([0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0], rng.normal(size=3)):
        Q = frame_with_up(up)
        np.testing.assert_allclose(Q @ [0, 0, 1], np.asarray(up) / np.linalg.norm(up), atol=1e-12)
        np.testing.assert_allclose(Q.T @ Q, np.eye(3), atol=1e-12)
        assert np.linalg.det(Q) > 0
    with pytest.raises(ValueError, match="up axis"):
        frame_with_up([0.0, 0.0, 0.0])
    # Rotations that map up_s onto up_t, each tilted by noise, plus two outliers: the average turns
    # about up only and lands on the true heading.
    up_t, up_s = np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])
    true = frame_with_up(up_t) @ so3_exp([0.0, 0.0, 0.7]) @ frame_with_up(up_s).T
    Rs = [so3_exp(rng.normal(scale=np.radians(2.0), size=3)) @ true for _ in range(30)]
    Rs += [random_rotation(rng) for _ in range(3)]
    R = average_headings(np.array(Rs), up_t, up_s)
    np.testing.assert_allclose(R @ up_s, up_t, atol=1e-12)
    assert rotation_angle_deg(R.T @ true) < 0.6


def test_stitcher_between_gravity_aligned_maps_turns_about_up_only() -> None:
    rng = np.random.default_rng(9)
    z = np.array([0.0, 0.0, 1.0])
    upA, upB = np.array([0.0, 1.0, 0.0]), z  # e.g. an ARKit-style map (y up) and a z-up map
    A, B = _gravity_map(rng, upA), _gravity_map(rng, upB)  # world -> map
    true = A @ B.inverse()  # map B -> map A
    vio = _walk(rng, 12)  # VIO = world here
    with_up, without = Stitcher(), Stitcher()
    for D in vio[:8]:
        C = _noisy(rng, A.apply_pose(D), 0.02, 0.5)
        with_up.add("A", D, C, map_up=upA)
        without.add("A", D, C)
    # One answer in B, tilted by 3 degrees about a horizontal axis of map B.
    D = vio[8]
    C = B.apply_pose(D)
    C[:3, :3] = so3_exp(np.radians(3.0) * np.array([1.0, 0.0, 0.0])) @ C[:3, :3]
    with_up.add("B", D, C, map_up=upB)
    without.add("B", D, C)
    T, T6 = with_up.transform("A", "B"), without.transform("A", "B")
    np.testing.assert_allclose(T.R @ upB, upA, atol=1e-9)  # up in B is up in A
    at = B.apply(D[:3, 3])  # the device, in map B
    assert rotation_angle_deg(T.R.T @ true.R) < 0.5 < 2.5 < rotation_angle_deg(T6.R.T @ true.R)
    assert np.linalg.norm(T.apply(at) - true.apply(at)) < 0.05  # pivots where B's answer is
    # A map that does not declare up keeps the full 6-DoF estimate.
    with_up.add("C", vio[9], C)
    plain = with_up.map_from_vio("A") @ with_up.map_from_vio("C").inverse()
    np.testing.assert_allclose(with_up.transform("A", "C").matrix(), plain.matrix(), atol=1e-12)
    with pytest.raises(ValueError, match="map_up"):
        with_up.add("B", D, C, map_up=(0.0, 0.0, 0.0))


def test_positions_that_contradict_the_orientations_are_quarantined() -> None:
    """Shifted positions that a position-only alignment absorbs: the answers' own orientations
    pin the rotation, so the pinned ATE exposes them (the plain ATE is zero here)."""
    rng = np.random.default_rng(10)
    vio = _walk(rng, 3)
    X = Sim3(random_rotation(rng), rng.normal(size=3))  # VIO -> map
    c = np.mean([D[:3, 3] for D in vio], axis=0)
    turn = Sim3(so3_exp([0.0, 0.0, np.radians(40.0)]), np.zeros(3))
    turn = Sim3(turn.R, c - turn.R @ c)  # turns the positions 40 degrees about their centre
    sel = Selector(window=10)
    for k, D in enumerate(vio):
        honest = X.apply_pose(D)
        liar = honest.copy()
        liar[:3, 3] = X.apply(turn.apply(D[:3, 3]))  # positions moved, orientations honest
        sel.add("honest", float(k), D, honest, 0.9)
        s = _add(sel, "liar", float(k), D, liar, 0.97)
    assert s.status == "quarantined" and s.ate_m < 1e-6 < 0.25 < s.pinned_ate_m
    assert "with its own orientations" in s.reason
    h = sel.score("honest")
    assert h.status == "ok" and h.pinned_ate_m < 1e-9
    # Scale-free maps: the pinned check fits the scale too.
    sel2 = Selector(window=10)
    for k, D in enumerate(vio):
        s2 = _add(sel2, "sim3", float(k), D, Sim3(X.R, X.t, 2.5).apply_pose(D), 0.97, metric_scale=False)
    assert s2.status == "ok" and s2.pinned_ate_m < 1e-9


def test_batched_so3_log_matches_the_scalar_one() -> None:
    from openflame.protocol.geometry import so3_log, so3_log_batch

    rng = np.random.default_rng(11)
    Rs = [random_rotation(rng) for _ in range(50)] + [np.eye(3), so3_exp([1e-9, 0.0, 0.0])]
    Rs += [so3_exp(np.array([0.0, 0.0, np.pi - 1e-6])), so3_exp(np.array([np.pi, 0.0, 0.0]))]
    got = so3_log_batch(np.array(Rs))
    want = np.array([so3_log(R) for R in Rs])
    np.testing.assert_allclose(got, want, atol=1e-9)
