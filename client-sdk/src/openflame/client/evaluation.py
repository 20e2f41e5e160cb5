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

from .geometry import Sim3, rotation_angle_deg
from .selector import Selector
from .simulator import DEFAULT_DRIFT, UP, DriftProfile, Federation, random_heading, random_rotation
from .stitcher import Stitcher
from .trajectory import Trajectory, associate_trajectories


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


def selector_trial(seed: int, *, cycles: int = 10, cfg: SimConfig = SimConfig()) -> dict:
    rng = np.random.default_rng(seed)
    fed = _federation(rng, cfg)
    room = int(rng.integers(0, 2))
    poses, rooms = fed.walk([(room, cycles)])
    vio = fed.vio(poses)
    sel = Selector(window=10)
    correct = f"room-{room}"
    ranks, quarantined_at, first = [], None, []
    for k, (T, r, D) in enumerate(zip(poses, rooms, vio, strict=True), 1):
        answered = []
        for svc in fed.services.values():
            ans = svc.answer(rng, T, r)
            if ans is not None:
                sel.add(svc.service_id, float(k), D, ans[0], ans[1], metric_scale=svc.metric_scale)
                answered.append(svc.service_id)
        scores = {s.service_id: s for s in sel.ranking() if s.service_id in answered}
        me = scores.get(correct)
        ok_better = sum(
            1 for s in scores.values() if s.status == "ok" and me and me.status == "ok" and s.ate_m < me.ate_m
        )
        n_ok = sum(1 for s in scores.values() if s.status == "ok")
        n_wait = sum(1 for s in scores.values() if s.status == "not_yet")
        if me is None:
            rank = float(len(answered))
        elif me.status == "ok":
            rank = 1.0 + ok_better
        elif me.status == "not_yet":
            rank = 1.0 + n_ok + (n_wait - 1) / 2.0
        else:
            rank = float(len(answered))
        ranks.append(rank)
        first.append(rank == 1.0)
        if quarantined_at is None and sel.is_quarantined("malicious"):
            quarantined_at = k
    honest = [s for s in fed.services if s != "malicious"]
    return {
        "ranks": ranks,
        "first": first,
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


def run_selector(trials: int, seed: int = 0, *, cycles: int = 10, cfg: SimConfig = SimConfig()) -> dict:
    res = [selector_trial(seed + i, cycles=cycles, cfg=cfg) for i in range(trials)]
    ranks = np.array([r["ranks"] for r in res])
    first = np.array([r["first"] for r in res])
    q = [r["malicious_quarantined_at"] for r in res]
    within3 = sum(1 for x in q if x is not None and x <= 3)
    honest = sum(len(r["honest_answering"]) for r in res)
    false_q = sum(len(r["false_quarantines"]) for r in res)
    return {
        "experiment": "selector",
        "trials": trials,
        "seed": seed,
        "config": _config(cfg),
        "cycles": list(range(1, cycles + 1)),
        "correct_rank": [_pct(ranks[:, c]) for c in range(cycles)],
        "correct_first_fraction": [float(first[:, c].mean()) for c in range(cycles)],
        "malicious_quarantined_within_3_fraction": within3 / trials,
        "malicious_quarantine_cycle": _pct(np.array([x if x is not None else cycles + 1 for x in q], dtype=float)),
        "false_quarantine_fraction": false_q / max(honest, 1),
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
    G, D = gt.subset(ir).poses(), vio.subset(ie).poses()
    idx = np.arange(0, len(G), every)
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
    from .geometry import so3_exp

    return so3_exp(rng.normal(scale=math.radians(sigma_deg), size=3))
