"""The paper's two experiments on the federation simulator, and stitching on real trajectories.

- :func:`stitching_trial`: the device localizes ``before`` times in room A, walks the corridor to
  room B (VIO only) and localizes there; after each of the first ``after`` answers in B the
  stitched transform map_A-from-map_B is compared with the truth. Error = how far the estimate
  moves the device's true position in map B (metres) and the angle of the relative rotation
  (degrees). ``0`` answers in B is the unstitched case (identity).
- :func:`selector_trial`: the device walks in one room for ``cycles`` cycles; every service whose
  coverage holds the device answers; the rank of the room's own service among the answering
  services is recorded per cycle (unscored services share the mean of their ranks), with the
  cycle at which the malicious service is quarantined and whether an honest one ever is.
- :func:`real_stitching`: a real ground-truth trajectory split in two halves, each half expressed
  in its own random map frame (two "services"), the matching SLAM/VIO estimate as the device's
  VIO; answers are the ground truth plus VPS noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from openflame.client.selector import Selector
from openflame.client.stitcher import Stitcher
from openflame.client.trajectory import Trajectory, associate_trajectories
from openflame.protocol.geometry import Sim3, rotation_angle_deg

from .simulator import DEFAULT_DRIFT, UP, DriftProfile, Federation, random_heading, random_rotation


def transform_error(est: Sim3, true: Sim3, at: np.ndarray) -> tuple[float, float]:
    """(metres at point ``at`` of the source frame, degrees) between two transforms."""
    return float(np.linalg.norm(est.apply(at) - true.apply(at))), rotation_angle_deg(est.R.T @ true.R)


@dataclass(frozen=True)
class SimConfig:
    vps_sigma_t: float = 0.05
    vps_sigma_r_deg: float = 1.0
    drift: DriftProfile = DEFAULT_DRIFT
    # "random": maps in uniformly random frames, no gravity known (6-DoF stitching);
    # "gravity": gravity-aligned maps with random headings that declare their up axis, so the
    # stitched transform between two of them turns about up only.
    maps: str = "random"
    half_life: float = 3.0  # the stitcher's recency half-life, in answers (0: no weighting)


def _federation(rng: np.random.Generator, cfg: SimConfig) -> Federation:
    return Federation(
        rng, n_rooms=2, vps_sigma_t=cfg.vps_sigma_t, vps_sigma_r_deg=cfg.vps_sigma_r_deg, drift=cfg.drift,
        maps=cfg.maps,  # type: ignore[arg-type]
    )  # fmt: skip


def stitching_trial(seed: int, *, before: int = 20, after: int = 10, cfg: SimConfig = SimConfig()) -> np.ndarray:
    """(after + 1, 2) array of (translation m, rotation deg) errors after 0..after answers in B."""
    rng = np.random.default_rng(seed)
    fed = _federation(rng, cfg)
    poses, rooms = fed.walk([(0, before), (1, after)])
    vio = fed.vio(poses)
    A, B = fed.services["room-0"], fed.services["room-1"]
    true = A.world_from_map.inverse() @ B.world_from_map  # map B -> map A
    st = Stitcher(half_life=cfg.half_life)
    out = []
    n_b = 0
    for T, room, D in zip(poses, rooms, vio, strict=True):
        for svc in (A, B):
            ans = svc.answer(rng, T, room)
            if ans is None:
                continue
            st.add(svc.service_id, D, ans[0], map_up=svc.up)
            if svc is B:
                n_b += 1
                p_b = B.world_from_map.inverse().apply(T[:3, 3])
                if n_b == 1:
                    out.append(transform_error(Sim3(), true, p_b))
                if n_b <= after:
                    out.append(transform_error(st.transform("room-0", "room-1"), true, p_b))
    return np.array(out)


#: The selector evaluation's cases: what the room's own service and the others do.
SELECTOR_CASES: dict[str, str] = {
    "classic": "a malicious service displaces every answer by 0.5-2 m (the paper's experiment)",
    "subtle-liar": "the malicious service displaces every answer by only 0.3-1 m",
    "intermittent-liar": "the malicious service lies (0.5-2 m) in 40 % of its answers and is honest otherwise",
    "consistent-liar": "the malicious service's answers agree with each other: the true path dragged "
    "at 0.2-0.4 m/s in one direction",
    "bad-answer": "the room's own service gives one wrong answer (1-3 m off, claimed confidence 0.1-0.4)",
    "come-and-go": "the room's own service misses 30 % of the cycles; the low-quality one answers in bursts",
}


def selector_trial(seed: int, *, cycles: int = 10, cfg: SimConfig = SimConfig(), case: str = "classic") -> dict:
    """One device walk in one room with every service answering where it covers; the rank of the
    room's own service among the services answering now, per cycle (see :data:`SELECTOR_CASES`)."""
    if case not in SELECTOR_CASES:
        raise ValueError(f"unknown selector case {case!r}; one of {', '.join(SELECTOR_CASES)}")
    rng = np.random.default_rng(seed)
    fed = _federation(rng, cfg)
    room = int(rng.integers(0, 2))
    poses, rooms = fed.walk([(room, cycles)])
    vio = fed.vio(poses)
    sel = Selector(window=10)
    correct = f"room-{room}"
    mal = fed.services["malicious"]
    if case == "subtle-liar":
        mal.shift_m = (0.3, 1.0)
    if case == "intermittent-liar":
        mal.lie_prob = 0.4
    drag = None
    if case == "consistent-liar":
        mal.shift_m = None
        h = rng.uniform(-math.pi, math.pi)
        drag = np.array([math.cos(h), math.sin(h), 0.0]) * rng.uniform(0.2, 0.4)
    bad_at = int(rng.integers(1, cycles + 1)) if case == "bad-answer" else None
    burst_phase = int(rng.integers(0, 6))
    ranks, quarantined_at, first, liar_first, honest_ate, liar_ate = [], None, [], [], [], []
    for k, (T, r, D) in enumerate(zip(poses, rooms, vio, strict=True), 1):
        for svc in fed.services.values():
            sid = svc.service_id
            if case == "come-and-go":
                if sid == correct and rng.random() < 0.3:
                    continue
                if sid == "low-quality" and ((k + burst_phase) // 3) % 2:
                    continue
            W = T
            if drag is not None and sid == "malicious":
                W = T.copy()
                W[:3, 3] = T[:3, 3] + drag * (k - 1)
            ans = svc.answer(rng, W, r)
            if ans is None:
                continue
            C, conf = ans
            if sid == correct and k == bad_at:
                d = rng.normal(size=3)
                C = C.copy()
                C[:3, 3] += svc.world_from_map.inverse().R @ (d / np.linalg.norm(d) * rng.uniform(1.0, 3.0))
                conf = float(rng.uniform(0.1, 0.4))
            sel.add(sid, float(k), D, C, conf, metric_scale=svc.metric_scale)
        scores = {s.service_id: s for s in sel.ranking() if s.fresh and s.frames > 0}
        me = scores.get(correct)
        n_ok = sum(1 for s in scores.values() if s.status == "ok")
        n_wait = sum(1 for s in scores.values() if s.status == "not_yet")
        if me is None:
            rank = float(len(scores) + 1)
        elif me.status == "ok":
            rank = 1.0 + sum(1 for s in scores.values() if s.status == "ok" and s.ate_m < me.ate_m)
        elif me.status == "not_yet":
            rank = 1.0 + n_ok + (n_wait - 1) / 2.0
        else:
            rank = float(len(scores))
        ranks.append(rank)
        first.append(rank == 1.0)
        if k >= 3 and me is not None and me.ate_m is not None:
            honest_ate.append(me.ate_m)
        lie = scores.get("malicious")
        if k >= 3 and lie is not None and lie.ate_m is not None:
            liar_ate.append(lie.ate_m)
        oks = sorted((s.ate_m, s.service_id) for s in scores.values() if s.status == "ok")
        liar_first.append(bool(oks) and oks[0][1] == "malicious")
        if quarantined_at is None and sel.is_quarantined("malicious"):
            quarantined_at = k
    honest = [s for s in fed.services if s != "malicious"]
    return {
        "ranks": ranks,
        "first": first,
        "liar_first": liar_first,
        "honest_ate": honest_ate,
        "liar_ate": liar_ate,
        "malicious_quarantined_at": quarantined_at,
        "false_quarantines": [s for s in honest if sel.is_quarantined(s)],
        "honest_answering": [s for s in honest if s == correct or s == "low-quality"],
    }


def _pct(a: np.ndarray) -> dict[str, float]:
    p5, p50, p95 = np.percentile(a, [5, 50, 95])
    return {"p5": float(p5), "p50": float(p50), "p95": float(p95), "mean": float(np.mean(a))}


def _config(cfg: SimConfig) -> dict:
    return {
        "vps_sigma_t_m": cfg.vps_sigma_t, "vps_sigma_r_deg": cfg.vps_sigma_r_deg, "maps": cfg.maps,
        "half_life": cfg.half_life,
        "drift": vars(cfg.drift),
    }  # fmt: skip


def run_stitching(trials: int, seed: int = 0, *, after: int = 10, cfg: SimConfig = SimConfig()) -> dict:
    errs = np.array([stitching_trial(seed + i, after=after, cfg=cfg) for i in range(trials)])  # (trials, after+1, 2)
    return {
        "experiment": "stitching",
        "trials": trials,
        "seed": seed,
        "config": _config(cfg),
        "localizations_in_new_map": list(range(after + 1)),
        "translation_m": [_pct(errs[:, n, 0]) for n in range(after + 1)],
        "rotation_deg": [_pct(errs[:, n, 1]) for n in range(after + 1)],
        "_raw": errs,
    }


def run_selector(
    trials: int, seed: int = 0, *, cycles: int = 10, cfg: SimConfig = SimConfig(), case: str = "classic"
) -> dict:
    res = [selector_trial(seed + i, cycles=cycles, cfg=cfg, case=case) for i in range(trials)]
    ranks = np.array([r["ranks"] for r in res])
    first = np.array([r["first"] for r in res])
    liar_first = np.array([r["liar_first"] for r in res])
    q = [r["malicious_quarantined_at"] for r in res]
    within3 = sum(1 for x in q if x is not None and x <= 3)
    honest = sum(len(r["honest_answering"]) for r in res)
    false_q = sum(len(r["false_quarantines"]) for r in res)
    return {
        "experiment": "selector",
        "case": case,
        "case_description": SELECTOR_CASES[case],
        "trials": trials,
        "seed": seed,
        "config": _config(cfg),
        "cycles": list(range(1, cycles + 1)),
        "correct_rank": [_pct(ranks[:, c]) for c in range(cycles)],
        "correct_first_fraction": [float(first[:, c].mean()) for c in range(cycles)],
        "liar_first_fraction": [float(liar_first[:, c].mean()) for c in range(cycles)],
        "malicious_quarantined_within_3_fraction": within3 / trials,
        "malicious_quarantined_fraction": sum(1 for x in q if x is not None) / trials,
        "malicious_quarantine_cycle": _pct(np.array([x if x is not None else cycles + 1 for x in q], dtype=float)),
        "false_quarantine_fraction": false_q / max(honest, 1),
        # The margin drift eats into: the room's service's ATE and the liar's, from cycle 3 on.
        "correct_ate_m": _pct(np.array([a for r in res for a in r["honest_ate"]] or [np.nan])),
        "liar_ate_m": _pct(np.array([a for r in res for a in r["liar_ate"]] or [np.nan])),
        "_raw": ranks,
    }


def real_stitching(gt: Trajectory, vio: Trajectory, seed: int = 0, *, vps_sigma_t: float = 0.05,
                   vps_sigma_r_deg: float = 1.0, every: int = 10, after: int = 10,
                   gravity: bool = False) -> dict:  # fmt: skip
    """Split ``gt`` in two halves as two services with random frames; ``vio`` is the device's VIO.

    Every ``every``-th associated frame is a localization; the first half's frames go to service
    A, the second half's to B. Returns the transform error after 1..``after`` answers in B.
    With ``gravity`` (``gt`` has z up) the two maps are gravity-aligned with random headings and
    declare their up axis, so the stitched transform turns about up only.
    """
    rng = np.random.default_rng(seed)
    ir, ie = associate_trajectories(gt, vio)
    if len(ir) == 0:
        raise ValueError(
            f"{gt.name} and {vio.name} share no timestamps within 10 ms (ground truth "
            f"{gt.stamps[0]:.3f}..{gt.stamps[-1]:.3f} s, estimate {vio.stamps[0]:.3f}..{vio.stamps[-1]:.3f} s); "
            "a constant clock offset can be estimated with --time-offset auto"
        )
    G, D = gt.subset(ir).poses(), vio.subset(ie).poses()
    idx = np.arange(0, len(G), every)
    if len(idx) < 4:
        raise ValueError(f"only {len(idx)} localizations at every {every}th of {len(G)} paired poses: too few to split")
    half = idx[len(idx) // 2]
    rot = random_heading if gravity else random_rotation
    frames = np.random.default_rng([seed, 1])  # frames apart: both modes see the same VPS noise
    fa = Sim3(rot(frames), frames.uniform(-10, 10, size=3))  # world -> map A
    fb = Sim3(rot(frames), frames.uniform(-10, 10, size=3))  # world -> map B
    true = fa @ fb.inverse()
    st = Stitcher()
    map_up = UP if gravity else None
    errs = []
    for i in idx:
        T = G[i].copy()
        T[:3, :3] = T[:3, :3] @ _rot_noise(rng, vps_sigma_r_deg)
        T[:3, 3] += rng.normal(scale=vps_sigma_t, size=3)
        name, frame = ("A", fa) if i < half else ("B", fb)
        st.add(name, D[i], frame.apply_pose(T), map_up=map_up)
        if name == "B" and len(errs) < after:
            errs.append(transform_error(st.transform("A", "B"), true, fb.apply(G[i][:3, 3])))
    e = np.array(errs)
    return {
        "gt": gt.name,
        "vio": vio.name,
        "seed": seed,
        "localizations_in_a": int(np.sum(idx < half)),
        "translation_m": e[:, 0].tolist(),
        "rotation_deg": e[:, 1].tolist(),
    }


def _rot_noise(rng: np.random.Generator, sigma_deg: float) -> np.ndarray:
    from openflame.protocol.geometry import so3_exp

    return so3_exp(rng.normal(scale=math.radians(sigma_deg), size=3))
