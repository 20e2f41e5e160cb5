"""Selector: which service's answers agree with the device's own VIO tracking (paper §5).

Per service, the answers (camera-to-map poses) are paired with the VIO poses of the same
frames. Over a sliding window the service's positions are aligned to the VIO positions with
Umeyama SE(3), or Sim(3) when the manifest says ``metric_scale`` is false; the ATE (RMSE, in
VIO metres) after alignment is the trust score, lowest first. A service is scored only after
``min_frames`` answers and once the VIO positions of its window spread over ``min_motion_m``:
before that it is ``not_yet``, never guessed.

**Ageing.** The selector keeps a clock, the newest frame stamp it has seen (or the one given to
:meth:`Selector.advance`). Answers older than ``horizon_s`` leave the window, so a service that
stopped answering loses its score; a scored service whose newest answer is older than
``fresh_s`` is *stale* (``TrustScore.fresh`` is false) and ranks below every service that
answers now.

**One wrong answer.** From ``min_frames + 1`` answers on, a window whose measured error (below)
exceeds ``trim_above_m`` is refit leaving each answer out in turn, and the fit without the
answer whose absence helps most is kept: the score is then a *trimmed* one
(``TrustScore.left_out`` names the answer). A single outlier (a glimpse through a door, a wrong
low-confidence pose) therefore never holds an honest service back for a whole window, while a
liar with more than one wrong answer in the window keeps showing them.

**Quarantine.** A service's claimed confidence implies an error bound
``claimed_error_m(c) = error_at_zero_confidence_m * (1 - c)``. A scored window whose measured
error exceeds ``max(floor_m, factor * claimed_error_m(mean confidence))`` is one strike;
``strikes`` strikes in a row quarantine the service (sticky until :meth:`Selector.release`). A
window is judged once per scoring pass that follows new answers (the session scores once per
cycle), so strikes count cycles, not calls to :meth:`Selector.add`.
The measured error is the larger of the ATE and the *pinned ATE*: the same residual with the
alignment's rotation taken from the answers' orientations (the chordal mean of ``R_D R_C^T``)
instead of fitted to the positions. A few frames let a position-only alignment turn to absorb
shifted positions; the orientations pin that rotation. Honest low-confidence services are not
quarantined for being noisy: their claimed bound is wide.

**Cost.** :meth:`Selector.add` only records; scores are computed lazily, for every service with
new answers at once, as stacked arrays (one batched SVD and one chordal mean per fit), so a
cycle costs a fixed number of numpy calls whatever the number of services.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from openflame.protocol.geometry import project_to_so3_batch

ScoreStatus = Literal["ok", "not_yet", "quarantined"]


@dataclass(frozen=True)
class QuarantineRule:
    error_at_zero_confidence_m: float = 2.0
    factor: float = 3.0
    floor_m: float = 0.25
    strikes: int = 1

    def bound_m(self, confidence: float) -> float:
        return max(self.floor_m, self.factor * self.error_at_zero_confidence_m * (1.0 - confidence))


@dataclass(frozen=True)
class TrustScore:
    service_id: str
    status: ScoreStatus
    ate_m: float | None  # RMSE after alignment, VIO metres; None unless scored
    frames: int  # answers in the window (within the horizon)
    scale: float | None = None  # Sim(3) scale (map units per VIO metre), when aligned
    mean_confidence: float | None = None
    reason: str = ""
    pinned_ate_m: float | None = None  # RMSE with the rotation pinned by the orientations
    fresh: bool = True  # the newest answer is within fresh_s of the selector's clock
    last_stamp: float | None = None  # stamp of the newest answer
    left_out: float | None = None  # stamp of the answer the trimmed score leaves out


@dataclass
class _Track:
    slot: int
    metric_scale: bool
    head: int = 0
    last: float = -np.inf
    strikes: int = 0
    quarantined: str | None = None  # the reason, once quarantined
    score: TrustScore | None = None
    dirty: bool = True  # the window changed since the last score
    judge: bool = False  # a new answer arrived since the last quarantine judgement


class Selector:
    """Ranks services by the ATE of their answers against VIO over a sliding window."""

    def __init__(
        self,
        window: int = 10,
        *,
        min_frames: int = 3,
        min_motion_m: float = 0.1,
        quarantine: QuarantineRule | None = None,
        horizon_s: float = 30.0,
        fresh_s: float = 3.0,
        trim: bool = True,
        trim_above_m: float = 0.1,
    ) -> None:
        if window < min_frames or min_frames < 3:
            raise ValueError("need window >= min_frames >= 3 (an alignment needs three frames)")
        if not (horizon_s > 0 and fresh_s > 0):
            raise ValueError("horizon_s and fresh_s must be > 0")
        self.window = window
        self.min_frames = min_frames
        self.min_motion_m = min_motion_m
        self.rule = quarantine or QuarantineRule()
        self.horizon_s = horizon_s
        self.fresh_s = fresh_s
        self.trim = trim
        self.trim_above_m = trim_above_m
        self.now = -np.inf  # the selector's clock: the newest stamp seen or given
        self._tracks: dict[str, _Track] = {}
        self._alloc(4)

    # ------------------------------------------------------------------ storage

    def _alloc(self, cap: int) -> None:
        W = self.window
        old = getattr(self, "_vio", None)
        arrays = {
            "_vio": np.zeros((cap, W, 3)), "_pos": np.zeros((cap, W, 3)), "_rot": np.tile(np.eye(3), (cap, W, 1, 1)),
            "_conf": np.zeros((cap, W)), "_stamp": np.zeros((cap, W)), "_valid": np.zeros((cap, W), dtype=bool),
        }  # fmt: skip
        for name, arr in arrays.items():
            if old is not None:
                prev = getattr(self, name)
                arr[: len(prev)] = prev
            setattr(self, name, arr)

    def _track(self, service_id: str, metric_scale: bool) -> _Track:
        tr = self._tracks.get(service_id)
        if tr is None:
            if len(self._tracks) == len(self._vio):
                self._alloc(2 * len(self._vio))
            tr = self._tracks[service_id] = _Track(len(self._tracks), metric_scale)
        return tr

    # ------------------------------------------------------------------ input

    def add(
        self,
        service_id: str,
        stamp: float,
        vio_pose: np.ndarray,
        map_pose: np.ndarray,
        confidence: float,
        *,
        metric_scale: bool = True,
    ) -> None:
        """Record one answer (4x4 camera-to-VIO and camera-to-map poses of the same frame, the
        frame's timestamp in seconds). Scores follow lazily (:meth:`score`, :meth:`ranking`)."""
        if not 0.0 <= confidence <= 1.0:
            raise ValueError(f"confidence must be in [0, 1], got {confidence}")
        vio_pose, map_pose = np.asarray(vio_pose, dtype=float), np.asarray(map_pose, dtype=float)
        if vio_pose.shape != (4, 4) or map_pose.shape != (4, 4):
            raise ValueError("poses must be 4x4 matrices")
        if not math.isfinite(float(vio_pose.sum()) + float(map_pose.sum()) + stamp):  # NaN and inf propagate
            raise ValueError("poses and stamp must be finite")
        tr = self._track(service_id, metric_scale)
        if tr.metric_scale != metric_scale:
            tr.metric_scale = metric_scale
        i, h = tr.slot, tr.head
        self._vio[i, h] = vio_pose[:3, 3]
        self._pos[i, h] = map_pose[:3, 3]
        self._rot[i, h] = vio_pose[:3, :3] @ map_pose[:3, :3].T  # map -> VIO rotation of this answer
        self._conf[i, h] = confidence
        self._stamp[i, h] = stamp
        self._valid[i, h] = True
        tr.head = (h + 1) % self.window
        tr.last = max(tr.last, float(stamp))
        tr.dirty = tr.judge = True
        self.now = max(self.now, float(stamp))

    def advance(self, now: float) -> None:
        """Move the clock on (the session calls this every cycle, answered or not)."""
        self.now = max(self.now, float(now))

    def release(self, service_id: str) -> None:
        """Lift a quarantine (the app decided to trust the service again)."""
        if tr := self._tracks.get(service_id):
            tr.quarantined, tr.strikes = None, 0
            tr.dirty, tr.judge = True, False

    # ------------------------------------------------------------------ output

    def score(self, service_id: str) -> TrustScore:
        self._refresh()
        tr = self._tracks.get(service_id)
        if tr is None or tr.score is None:
            return TrustScore(service_id, "not_yet", None, 0, reason="no answers yet")
        return tr.score

    def is_quarantined(self, service_id: str) -> bool:
        tr = self._tracks.get(service_id)
        return bool(tr and tr.quarantined)

    @property
    def quarantined(self) -> dict[str, str]:
        return {s: tr.quarantined for s, tr in self._tracks.items() if tr.quarantined}

    def ranking(self) -> list[TrustScore]:
        """Scored services answering now by ATE, then stale scored ones, then ``not_yet``
        ones, then quarantined ones."""
        self._refresh()
        scores = [tr.score for tr in self._tracks.values() if tr.score is not None]

        def key(x: TrustScore) -> tuple:
            rank = {"ok": 0 if x.fresh else 1, "not_yet": 2, "quarantined": 3}[x.status]
            return rank, x.ate_m if x.ate_m is not None else 0.0, x.service_id

        return sorted(scores, key=key)

    def best(self, usable: Callable[[str], bool] | Iterable[str] | None = None) -> TrustScore | None:
        """The scored service with the lowest ATE among those ``usable`` (a predicate or a set of
        service ids; default every one), answering ones first; None while none is scored."""
        ok = usable if usable is None or callable(usable) else set(usable).__contains__
        for s in self.ranking():
            if s.status != "ok":
                return None
            if ok is None or ok(s.service_id):
                return s
        return None

    # ------------------------------------------------------------------ scoring

    def _refresh(self) -> None:
        tracks = list(self._tracks.values())
        if not tracks:
            return
        n_tr = len(tracks)
        expired = self._valid[:n_tr] & (self._stamp[:n_tr] < self.now - self.horizon_s)
        if expired.any():
            self._valid[:n_tr][expired] = False
            for r in np.flatnonzero(expired.any(axis=1)):
                tracks[r].dirty = True
        dirty = [tr for tr in tracks if tr.dirty]
        fresh_cut = self.now - self.fresh_s
        for tr in tracks:  # freshness moves with the clock, not only with answers
            if not tr.dirty and tr.score is not None and tr.score.fresh != (tr.last >= fresh_cut):
                tr.score = replace(tr.score, fresh=tr.last >= fresh_cut)
        if not dirty:
            return
        sid = {tr.slot: s for s, tr in self._tracks.items()}
        idx = np.array([tr.slot for tr in dirty])
        M = self._valid[idx]
        n = M.sum(axis=1)
        todo = []
        for k, tr in enumerate(dirty):
            tr.dirty = False
            if not tr.quarantined and n[k] >= self.min_frames:
                todo.append(k)
                continue
            name, nk = sid[tr.slot], int(n[k])
            conf = float(self._conf[tr.slot][M[k]].mean()) if nk else None
            last = tr.last if nk else None
            if tr.quarantined:
                tr.score = TrustScore(name, "quarantined", None, nk, None, conf, tr.quarantined, last_stamp=last)
            else:
                why = f"{nk}/{self.min_frames} frames"
                if not nk and tr.last > -np.inf:
                    why = f"no answers within the last {self.horizon_s:g} s"
                tr.score = TrustScore(name, "not_yet", None, nk, None, conf, why, last_stamp=last)
                tr.judge = False
        if todo:
            self._score_batch([dirty[k] for k in todo], [sid[dirty[k].slot] for k in todo], fresh_cut)

    def _score_batch(self, tracks: list[_Track], names: list[str], fresh_cut: float) -> None:
        idx = np.array([tr.slot for tr in tracks])
        V, P, Rr, C, S = self._vio[idx], self._pos[idx], self._rot[idx], self._conf[idx], self._stamp[idx]
        w = self._valid[idx].astype(float)
        n = w.sum(axis=1)
        sim = np.array([not tr.metric_scale for tr in tracks])
        ate, pinned, scale, ok, _, spread = _fit(P, V, w, Rr, sim)
        left = np.full(len(tracks), -1)
        if self.trim:
            # Windows that measure over trim_above_m: refit leaving each answer out in turn and
            # keep the fit without the answer whose absence helps most (one wrong answer cannot
            # hold an honest service back; a liar with more than one keeps showing).
            rows = np.flatnonzero((n >= self.min_frames + 1) & (np.maximum(ate, pinned) > self.trim_above_m))
            if len(rows):
                W = self.window
                wl = np.repeat(w[rows], W, axis=0)  # (rows * W, W): window r without slot j
                wl[np.arange(len(wl)), np.tile(np.arange(W), len(rows))] = 0.0
                keep = w[rows].reshape(-1) > 0  # only slots that hold an answer can be left out
                rep = np.repeat(np.arange(len(rows)), W)[keep]
                a2, p2, s2, ok2, _, _ = _fit(P[rows][rep], V[rows][rep], wl[keep], Rr[rows][rep], sim[rows][rep])
                worst = np.where(ok2, np.maximum(a2, p2), np.inf)
                best = np.full((len(rows), W), np.inf)
                best.reshape(-1)[np.flatnonzero(keep)] = worst
                j = np.argmin(best, axis=1)
                flat = np.cumsum(keep) - 1  # position of (row, slot) in the kept problems
                pick = flat[np.arange(len(rows)) * W + j]
                use = np.isfinite(best[np.arange(len(rows)), j])
                r_use, pk = rows[use], pick[use]
                ate[r_use], pinned[r_use], scale[r_use] = a2[pk], p2[pk], s2[pk]
                left[r_use] = j[use]
                w[r_use, j[use]] = 0.0
        conf = ((w * C).sum(axis=1) / w.sum(axis=1)).tolist()
        ate_l, pin_l, spread_l, ok_l = ate.tolist(), pinned.tolist(), spread.tolist(), ok.tolist()
        for k, (tr, name) in enumerate(zip(tracks, names, strict=True)):
            frames, c, last = int(n[k]), conf[k], tr.last
            fresh = last >= fresh_cut
            if spread_l[k] < self.min_motion_m or not ok_l[k]:
                why = (
                    f"too little motion: VIO spread {spread_l[k]:.3f} m < {self.min_motion_m} m"
                    if spread_l[k] < self.min_motion_m
                    else "degenerate point sets (covariance rank < 2): too little motion to align"
                )
                tr.score = TrustScore(name, "not_yet", None, frames, None, c, why, fresh=fresh, last_stamp=last)
                tr.judge = False
                continue
            a, p = ate_l[k], pin_l[k]
            sc = 1.0 / float(scale[k]) if sim[k] and scale[k] > 0 else None
            out = float(S[k, left[k]]) if left[k] >= 0 else None
            if tr.judge:
                tr.judge = False
                bound = self.rule.bound_m(c)
                tr.strikes = tr.strikes + 1 if max(a, p) > bound else 0
                if tr.strikes >= self.rule.strikes:
                    what = f"ATE {a:.2f} m" if a >= p else f"ATE {p:.2f} m with its own orientations"
                    tr.quarantined = (
                        f"claimed confidence {c:.2f} (error bound {bound:.2f} m) but measured {what} "
                        f"in {tr.strikes} window(s)"
                    )
                    tr.score = TrustScore(name, "quarantined", a, frames, sc, c, tr.quarantined, p, fresh, last, out)
                    continue
            tr.score = TrustScore(name, "ok", a, frames, sc, c, "", p, fresh, last, out)


def _fit(P: np.ndarray, V: np.ndarray, w: np.ndarray, Rr: np.ndarray, sim: np.ndarray) -> tuple[np.ndarray, ...]:
    """Both fits of map positions ``P`` onto VIO positions ``V`` for a batch of windows.

    Returns the ATE (Umeyama map -> VIO, so the residual is in VIO metres for Sim(3) maps too),
    the pinned ATE (rotation: the chordal mean of the answers' map -> VIO rotations ``Rr``;
    least-squares translation and, for Sim(3), scale), the fitted scale, whether the fit was
    well posed, each answer's larger residual of the two (for trimming), and the RMS spread of
    the VIO positions."""
    n = w.sum(axis=1)
    wt = w[:, None, :]
    mp, mv = (wt @ P)[:, 0, :] / n[:, None], (wt @ V)[:, 0, :] / n[:, None]
    Pc, Vc = P - mp[:, None, :], V - mv[:, None, :]
    spread = np.sqrt((w * (Vc * Vc).sum(axis=-1)).sum(axis=1) / n)
    R, s, ok = _align(Pc, Vc, w, n, sim)
    d = Vc - s[:, None, None] * (Pc @ np.swapaxes(R, 1, 2))
    r = np.sqrt((d * d).sum(axis=-1))
    ate = np.sqrt((w * r * r).sum(axis=1) / n)
    Rp = project_to_so3_batch((wt @ Rr.reshape(len(Rr), -1, 9))[:, 0, :].reshape(-1, 3, 3))
    z = Pc @ np.swapaxes(Rp, 1, 2)
    if sim.any():
        zz = (w * (z * z).sum(axis=-1)).sum(axis=1)
        zd = (w * (z * Vc).sum(axis=-1)).sum(axis=1)
        sp = np.where(sim & (zz > 0), np.maximum(zd / np.where(zz > 0, zz, 1.0), 0.0), 1.0)
        z = sp[:, None, None] * z
    e = z - Vc
    e = np.sqrt((e * e).sum(axis=-1))
    pinned = np.sqrt((w * e * e).sum(axis=1) / n)
    return ate, pinned, s, ok, np.maximum(r, e), spread


def _align(Pc: np.ndarray, Vc: np.ndarray, w: np.ndarray, n: np.ndarray, sim: np.ndarray) -> tuple[np.ndarray, ...]:
    """Umeyama rotation (and scale) of centred map positions onto centred VIO positions."""
    cov = np.swapaxes(Vc * w[..., None], 1, 2) @ Pc / n[:, None, None]
    U, dg, Vt = np.linalg.svd(cov)
    ok = np.count_nonzero(dg > np.finfo(float).eps, axis=1) >= 2
    S = np.ones((len(Pc), 3))
    S[:, 2] = np.where(np.linalg.det(U) * np.linalg.det(Vt) < 0, -1.0, 1.0)
    R = (U * S[:, None, :]) @ Vt
    s = np.ones(len(Pc))
    if sim.any():
        var = (w * (Pc * Pc).sum(axis=-1)).sum(axis=1) / n
        s = np.where(sim, (dg * S).sum(axis=1) / np.where(var > 0, var, 1.0), 1.0)
    return R, s, ok
