"""Stitcher: transforms between services' map frames, and one continuous app frame (paper §5).

Every answer of service ``i`` at frame ``k`` gives one estimate of the map-from-VIO transform,
``X_ik = C_ik D_k^-1`` (``C`` camera-to-map, ``D`` camera-to-VIO). The transform between two
maps is then paper eq. 4, ``T_12 = C_V1 C_D^-1 C'_D C'_V2^-1 = X_1 X_2^-1``, where each ``X_i``
is estimated from *all* of service ``i``'s answers in a window jointly:

- rotation: robust single-rotation averaging of ``R_C R_D^T`` (weighted medoid start, then
  Huber-reweighted chordal means, :func:`~openflame.protocol.geometry.huber_quat_mean`);
- scale (maps without metric scale): Umeyama Sim(3) of the map positions onto VIO positions;
- translation: the robust (Huber) mean of ``t_C - s R t_D`` given that rotation
  (:func:`~openflame.protocol.geometry.huber_mean`), so the averaged rotation, not each answer's
  noisy one, carries the lever arm.

When both maps are gravity-aligned (their manifests declare ``map.up``, or a geo anchor, which
implies it), the transform between them can only turn about up: its rotation is projected onto
the heading that fits it best (:func:`~openflame.protocol.geometry.average_headings`), pivoting
about where ``b``'s answers were, so the tilt error of one noisy answer in a new map drops out.

Answers are weighted by recency (half-life in answers) because VIO drifts: the newest answers
describe the current map-from-VIO best.

:class:`FrameGraph` gives the app one frame: the first anchored service's map. When another
service becomes the one in use, the edge app-from-map is fixed from the stitcher at that
moment (so the app pose does not jump), refined over the next ``refine_answers`` answers of the
new service, and then frozen, while the new service's map-from-VIO keeps absorbing VIO drift.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from openflame.protocol.geometry import (
    Sim3,
    average_headings,
    huber_mean,
    huber_quat_mean,
    quat_from_matrix_batch,
    quat_to_matrix_batch,
    umeyama_batch,
)


@dataclass
class _Obs:
    slot: int
    metric_scale: bool
    up: np.ndarray | None = None  # the map's up axis (map coordinates), when gravity-aligned
    head: int = 0
    count: int = 0  # answers ever added
    cached: Sim3 | None = None
    dirty: bool = True


class Stitcher:
    """Per-service map-from-VIO transforms and pairwise map-to-map transforms.

    Answers are recorded by :meth:`add`; the estimates of every service with new answers are
    computed together, lazily, as stacked arrays: a fixed number of numpy calls per cycle."""

    def __init__(self, window: int = 30, *, half_life: float = 3.0, min_scale_spread_m: float = 0.2) -> None:
        if window < 1:
            raise ValueError("window must be >= 1")
        self.window = window
        self.half_life = half_life
        self.min_scale_spread_m = min_scale_spread_m
        self._obs: dict[str, _Obs] = {}
        self._alloc(4)

    def _alloc(self, cap: int) -> None:
        W = self.window
        old = getattr(self, "_RD", None)
        arrays = {
            "_RD": np.tile(np.eye(3), (cap, W, 1, 1)), "_tD": np.zeros((cap, W, 3)),
            "_RC": np.tile(np.eye(3), (cap, W, 1, 1)), "_tC": np.zeros((cap, W, 3)),
            "_seq": np.zeros((cap, W)), "_valid": np.zeros((cap, W), dtype=bool),
        }  # fmt: skip
        for name, arr in arrays.items():
            if old is not None:
                prev = getattr(self, name)
                arr[: len(prev)] = prev
            setattr(self, name, arr)

    def add(
        self, service_id: str, vio_pose: np.ndarray, map_pose: np.ndarray, *, metric_scale: bool = True,
        map_up: np.ndarray | tuple[float, float, float] | None = None,
    ) -> None:  # fmt: skip
        """One answer: the frame's camera-to-VIO and camera-to-map poses. ``map_up``: the map's
        up axis in map coordinates when its manifest declares one (``map.up`` or a geo anchor)."""
        vio_pose, map_pose = np.asarray(vio_pose, dtype=float), np.asarray(map_pose, dtype=float)
        if vio_pose.shape != (4, 4) or map_pose.shape != (4, 4):
            raise ValueError("poses must be 4x4 matrices")
        if not math.isfinite(float(vio_pose.sum()) + float(map_pose.sum())):  # NaN and inf propagate
            raise ValueError("poses must be finite")
        up = None if map_up is None else _unit(map_up, "map_up")
        o = self._obs.get(service_id)
        if o is None:
            if len(self._obs) == len(self._RD):
                self._alloc(2 * len(self._RD))
            o = self._obs[service_id] = _Obs(len(self._obs), metric_scale)
        o.metric_scale = metric_scale
        o.up = up
        i, h = o.slot, o.head
        self._RD[i, h], self._tD[i, h] = vio_pose[:3, :3], vio_pose[:3, 3]
        self._RC[i, h], self._tC[i, h] = map_pose[:3, :3], map_pose[:3, 3]
        self._seq[i, h] = o.count
        self._valid[i, h] = True
        o.head = (h + 1) % self.window
        o.count += 1
        o.dirty = True

    def services(self) -> list[str]:
        return list(self._obs)

    def answers(self, service_id: str) -> int:
        o = self._obs.get(service_id)
        return o.count if o else 0

    def map_from_vio(self, service_id: str) -> Sim3 | None:
        """``X_i`` (VIO -> map of service i), or None while it cannot be estimated (no answers,
        or for a scale-free map, too little motion to fix the scale)."""
        o = self._obs.get(service_id)
        if o is None:
            return None
        if o.dirty:
            self._refresh()
        return o.cached

    def transform(self, a: str, b: str) -> Sim3 | None:
        """``T_ab``: map of ``b`` -> map of ``a`` (paper eq. 4), or None while unknown; a rotation
        about up only when both maps declare their up axis."""
        Xa, Xb = self.map_from_vio(a), self.map_from_vio(b)
        if Xa is None or Xb is None:
            return None
        R = Xa.R @ Xb.R.T  # Xa @ Xb^-1, fused
        sc = Xa.s / Xb.s
        T = Sim3(R, Xa.t - sc * (R @ Xb.t), sc)
        oa, ob = self._obs[a], self._obs[b]
        if oa.up is None or ob.up is None:
            return T
        # Both maps are gravity-aligned: keep the heading only, pivoting about b's answers.
        R = average_headings(T.R[None], oa.up, ob.up)
        w = self._weights(ob.slot)
        pivot = (w[:, None] * self._tC[ob.slot]).sum(axis=0) / w.sum()
        return Sim3(R, T.apply(pivot) - T.s * R @ pivot, T.s)

    def _weights(self, slot: np.ndarray | int) -> np.ndarray:
        """Recency weights of the window slots (newest 1, halving every ``half_life`` answers;
        0 for empty slots)."""
        seq, valid = self._seq[slot], self._valid[slot]
        newest = seq.max(axis=-1, keepdims=True, initial=0.0, where=valid)
        if self.half_life > 0:
            return np.where(valid, 0.5 ** ((newest - seq) / self.half_life), 0.0)
        return valid.astype(float)

    def _refresh(self) -> None:
        """Estimate every dirty service's ``X_i`` at once."""
        obs = [o for o in self._obs.values() if o.dirty]
        idx = np.array([o.slot for o in obs])
        RD, tD, RC, tC = self._RD[idx], self._tD[idx], self._RC[idx], self._tC[idx]
        valid = self._valid[idx]
        w = self._weights(idx)
        q = quat_from_matrix_batch(RC @ np.swapaxes(RD, -1, -2))  # VIO -> map rotation per answer
        R = quat_to_matrix_batch(huber_quat_mean(q, w))
        s = np.ones(len(obs))
        usable = np.ones(len(obs), dtype=bool)
        sim = np.array([not o.metric_scale for o in obs])
        if sim.any():
            vw = valid.astype(float)
            n = np.maximum(vw.sum(axis=1), 1.0)
            m = (vw[..., None] * tD).sum(axis=1) / n[:, None]
            spread = np.sqrt((vw * np.sum((tD - m[:, None]) ** 2, axis=-1)).sum(axis=1) / n)
            _, _, ss, ok = umeyama_batch(tD, tC, vw, True)
            enough = (valid.sum(axis=1) >= 3) & (spread >= self.min_scale_spread_m) & ok
            s = np.where(sim, ss, 1.0)
            usable = ~sim | enough
        P = tC - s[:, None, None] * (tD @ np.swapaxes(R, -1, -2))
        t = huber_mean(P, w)
        for k, o in enumerate(obs):
            o.dirty = False
            o.cached = Sim3(R[k], t[k], float(s[k])) if usable[k] else None


def _unit(v: np.ndarray | tuple[float, float, float], what: str) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    n = float(np.linalg.norm(a)) if a.shape == (3,) else 0.0
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"{what} must be a non-zero finite 3-vector, got {np.asarray(v).tolist()}")
    return a / n


class FrameGraph:
    """One continuous app frame across service switches."""

    def __init__(self, stitcher: Stitcher, *, refine_answers: int = 10) -> None:
        self.stitcher = stitcher
        self.refine_answers = refine_answers
        self.anchor: str | None = None  # the service whose map is the app frame
        self._app_from_map: dict[str, Sim3] = {}
        self._edge_source: dict[str, tuple[str, int]] = {}  # service -> (parent, answers at creation)
        self.current: str | None = None

    def app_from_map(self, service_id: str) -> Sim3 | None:
        """The fixed transform from a service's map into the app frame, once linked."""
        self._refine(service_id)
        return self._app_from_map.get(service_id)

    def use(self, service_id: str) -> bool:
        """Make ``service_id`` the service whose answers drive the app pose. True once linked."""
        if self.stitcher.map_from_vio(service_id) is None:
            return False
        if self.anchor is None:
            self.anchor = service_id
            self._app_from_map[service_id] = Sim3()
        elif service_id not in self._app_from_map:
            parent = self.current if self.current in self._app_from_map else self.anchor
            T = self.stitcher.transform(parent, service_id)
            if T is None:
                return False
            self._app_from_map[service_id] = self._app_from_map[parent] @ T
            self._edge_source[service_id] = (parent, self.stitcher.answers(service_id))
        self.current = service_id
        return True

    def _refine(self, sid: str) -> None:
        src = self._edge_source.get(sid)
        if src is None:
            return
        parent, start = src
        if self.stitcher.answers(sid) - start >= self.refine_answers:
            del self._edge_source[sid]  # frozen from now on
            return
        T = self.stitcher.transform(parent, sid)
        if T is not None and parent in self._app_from_map:
            self._app_from_map[sid] = self._app_from_map[parent] @ T

    def app_from_vio(self) -> Sim3 | None:
        """VIO -> app frame through the service in use (None before any service is linked)."""
        if self.current is None:
            return None
        A, X = self.app_from_map(self.current), self.stitcher.map_from_vio(self.current)
        return None if A is None or X is None else A @ X

    def app_pose(self, vio_pose: np.ndarray) -> np.ndarray | None:
        """A camera-to-VIO pose as a camera-to-app-frame pose."""
        T = self.app_from_vio()
        return None if T is None else T.apply_pose(np.asarray(vio_pose, dtype=float))
