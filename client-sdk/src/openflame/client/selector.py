"""Selector: which service's answers agree with the device's own VIO tracking (paper §5).

Per service, the answers (camera-to-map poses) are paired with the VIO poses of the same
frames. Over a sliding window the service's positions are aligned to the VIO positions with
Umeyama SE(3), or Sim(3) when the manifest says ``metric_scale`` is false; the ATE (RMSE, in
VIO metres) after alignment is the trust score, lowest first. A service is scored only after
``min_frames`` answers and once the VIO positions of its window spread over ``min_motion_m``:
before that it is ``not_yet``, never guessed.

Quarantine: a service's claimed confidence implies an error bound
``claimed_error_m(c) = error_at_zero_confidence_m * (1 - c)``. A scored window whose measured
error exceeds ``max(floor_m, factor * claimed_error_m(mean confidence))`` is one strike;
``strikes`` strikes in a row quarantine the service (sticky until :meth:`Selector.release`).
The measured error is the larger of the ATE and the *pinned ATE*: the same residual with the
alignment's rotation taken from the answers' orientations (the robust average of
``R_D R_C^T``) instead of fitted to the positions. A few frames let a position-only alignment
turn to absorb shifted positions; the orientations pin that rotation, and since the ATE
minimises over every rotation, the pinned ATE is never below it. Honest low-confidence
services are not quarantined for being noisy: their claimed bound is wide.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from .geometry import AlignmentError, average_rotations, umeyama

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
    frames: int
    scale: float | None = None  # Sim(3) scale (map units per VIO metre), when aligned
    mean_confidence: float | None = None
    reason: str = ""
    pinned_ate_m: float | None = None  # RMSE with the rotation pinned by the orientations


@dataclass
class _Track:
    metric_scale: bool
    vio: deque = field(default_factory=deque)  # VIO camera centres (3,)
    pos: deque = field(default_factory=deque)  # service camera centres (3,)
    conf: deque = field(default_factory=deque)
    stamps: deque = field(default_factory=deque)
    rot: deque = field(default_factory=deque)  # R_D R_C^T: map -> VIO rotation of each answer
    strikes: int = 0
    quarantined: str | None = None  # the reason, once quarantined
    score: TrustScore | None = None


class Selector:
    """Ranks services by the ATE of their answers against VIO over a sliding window."""

    def __init__(
        self,
        window: int = 10,
        *,
        min_frames: int = 3,
        min_motion_m: float = 0.1,
        quarantine: QuarantineRule | None = None,
    ) -> None:
        if window < min_frames or min_frames < 3:
            raise ValueError("need window >= min_frames >= 3 (an alignment needs three frames)")
        self.window = window
        self.min_frames = min_frames
        self.min_motion_m = min_motion_m
        self.rule = quarantine or QuarantineRule()
        self._tracks: dict[str, _Track] = {}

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
    ) -> TrustScore:
        """Record one answer (4x4 camera-to-VIO and camera-to-map poses of the same frame)."""
        if not 0.0 <= confidence <= 1.0:
            raise ValueError(f"confidence must be in [0, 1], got {confidence}")
        vio_pose, map_pose = np.asarray(vio_pose, dtype=float), np.asarray(map_pose, dtype=float)
        if vio_pose.shape != (4, 4) or map_pose.shape != (4, 4):
            raise ValueError("poses must be 4x4 matrices")
        if not (np.all(np.isfinite(vio_pose)) and np.all(np.isfinite(map_pose))):
            raise ValueError("poses must be finite")
        tr = self._tracks.setdefault(service_id, _Track(metric_scale))
        tr.metric_scale = metric_scale
        for q, v in (
            (tr.vio, vio_pose[:3, 3]), (tr.pos, map_pose[:3, 3]), (tr.conf, confidence), (tr.stamps, stamp),
            (tr.rot, vio_pose[:3, :3] @ map_pose[:3, :3].T),
        ):  # fmt: skip
            q.append(v)
            if len(q) > self.window:
                q.popleft()
        tr.score = self._score(service_id, tr)
        return tr.score

    def release(self, service_id: str) -> None:
        """Lift a quarantine (the app decided to trust the service again)."""
        if tr := self._tracks.get(service_id):
            tr.quarantined, tr.strikes = None, 0
            tr.score = self._score(service_id, tr, judge=False)

    def forget(self, service_id: str) -> None:
        self._tracks.pop(service_id, None)

    # ------------------------------------------------------------------ output

    def score(self, service_id: str) -> TrustScore:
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
        """Scored services by ATE, then ``not_yet`` ones, then quarantined ones."""
        order = {"ok": 0, "not_yet": 1, "quarantined": 2}
        scores = [self.score(s) for s in self._tracks]
        return sorted(scores, key=lambda x: (order[x.status], x.ate_m if x.ate_m is not None else 0.0, x.service_id))

    def best(self) -> TrustScore | None:
        """The trusted service with the lowest ATE, or None while no service is scored."""
        r = self.ranking()
        return r[0] if r and r[0].status == "ok" else None

    # ------------------------------------------------------------------ scoring

    def _score(self, sid: str, tr: _Track, judge: bool = True) -> TrustScore:
        n = len(tr.vio)
        conf = float(np.mean(tr.conf))
        if tr.quarantined:
            return TrustScore(sid, "quarantined", None, n, mean_confidence=conf, reason=tr.quarantined)
        if n < self.min_frames:
            return TrustScore(sid, "not_yet", None, n, mean_confidence=conf, reason=f"{n}/{self.min_frames} frames")
        vio, pos = np.array(tr.vio), np.array(tr.pos)
        spread = float(np.sqrt(np.mean(np.sum((vio - vio.mean(axis=0)) ** 2, axis=1))))
        if spread < self.min_motion_m:
            return TrustScore(
                sid, "not_yet", None, n, mean_confidence=conf,
                reason=f"too little motion: VIO spread {spread:.3f} m < {self.min_motion_m} m",
            )  # fmt: skip
        try:
            # Map -> VIO, so the residual is in VIO metres for Sim(3) maps too.
            T = umeyama(pos, vio, with_scale=not tr.metric_scale)
        except AlignmentError as e:
            return TrustScore(sid, "not_yet", None, n, mean_confidence=conf, reason=str(e))
        ate = float(np.sqrt(np.mean(np.sum((T.apply(pos) - vio) ** 2, axis=1))))
        scale = None if tr.metric_scale else 1.0 / T.s
        pinned = _pinned_ate(pos, vio, np.array(tr.rot), tr.metric_scale)
        if judge:
            bound = self.rule.bound_m(conf)
            worst = max(ate, pinned)
            tr.strikes = tr.strikes + 1 if worst > bound else 0
            if tr.strikes >= self.rule.strikes:
                what = f"ATE {ate:.2f} m" if ate >= pinned else f"ATE {pinned:.2f} m with its own orientations"
                tr.quarantined = (
                    f"claimed confidence {conf:.2f} (error bound {bound:.2f} m) but measured {what} "
                    f"in {tr.strikes} window(s)"
                )
                return TrustScore(sid, "quarantined", ate, n, scale, conf, tr.quarantined, pinned)
        return TrustScore(sid, "ok", ate, n, scale, conf, pinned_ate_m=pinned)


def _pinned_ate(pos: np.ndarray, vio: np.ndarray, rots: np.ndarray, metric: bool) -> float:
    """RMSE (VIO metres) of map positions aligned to VIO positions with the rotation fixed to the
    robust average of the answers' map-to-VIO rotations; least-squares translation (and scale)."""
    R = average_rotations(rots)
    q = (pos - pos.mean(axis=0)) @ R.T
    d = vio - vio.mean(axis=0)
    s = 1.0
    if not metric:
        qq = float(np.sum(q * q))
        s = max(float(np.sum(q * d)) / qq, 0.0) if qq > 0 else 0.0
    return float(np.sqrt(np.mean(np.sum((s * q - d) ** 2, axis=1))))
