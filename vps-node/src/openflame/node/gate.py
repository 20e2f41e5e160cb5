"""The place gate: is a query inside this map's coverage? Answered from global descriptors only.

Calibration (per map, from its own images, at build time): for every map image, its best
cosine to the *other* map images (leave-one-out). A query of the mapped place should look like
that, so the threshold is a low percentile of these values minus a margin::

    threshold = percentile(loo_best, percentile) - margin      (defaults 10 % and 0.05)

An optional linear projection head ``W`` (d x k, trained with a triplet loss: anchor and positive
from this map, negative from neighbouring maps) is applied to the query and to the map's
descriptors before the comparison; the threshold is then re-calibrated in the projected space.
Files in the bundle: ``gate.json`` (:class:`GateCalibration`) and ``gate_head.npz`` (``W``).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict

from .files import atomic_save_npz, atomic_write_text

GATE_FILE = "gate.json"
HEAD_FILE = "gate_head.npz"


class GateCalibration(BaseModel):
    model_config = ConfigDict(extra="forbid")

    threshold: float
    percentile: float
    margin: float
    loo_min: float
    loo_median: float
    num_images: int
    head: bool = False
    head_dim: int | None = None
    head_negatives: int = 0
    created: float


def normalise(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def loo_best(G: np.ndarray) -> np.ndarray:
    """For each row, its best cosine to the other rows."""
    sim = G @ G.T
    np.fill_diagonal(sim, -np.inf)
    return sim.max(axis=1)


def calibrate(G: np.ndarray, percentile: float = 10.0, margin: float = 0.05, **extra) -> GateCalibration:
    if len(G) < 2:
        raise ValueError(f"place gate: calibration needs at least 2 map images with a global descriptor, got {len(G)}")
    loo = loo_best(G)
    return GateCalibration(
        threshold=float(np.percentile(loo, percentile) - margin),
        percentile=percentile,
        margin=margin,
        loo_min=float(loo.min()),
        loo_median=float(np.median(loo)),
        num_images=len(G),
        created=time.time(),
        **extra,
    )


def train_head(
    pos: np.ndarray,
    neg: np.ndarray,
    dim: int = 256,
    margin: float = 0.3,
    steps: int = 300,
    lr: float = 0.5,
    batch: int = 256,
    seed: int = 0,
) -> tuple[np.ndarray, list[float]]:
    """A linear head ``W`` [d, dim] minimising the triplet loss max(0, m - cos(a,p) + cos(a,n)).

    ``pos``: this map's descriptors (anchors and positives), ``neg``: neighbouring maps'. Plain
    numpy SGD with hand-written gradients through the L2 normalisation; starts from a random
    orthonormal projection (which roughly keeps cosines), so few steps are needed.
    """
    pos, neg = normalise(pos), normalise(neg)
    if len(pos) < 2 or len(neg) < 1:
        raise ValueError("projection head: needs at least 2 map images and 1 negative image")
    rng = np.random.default_rng(seed)
    d = pos.shape[1]
    dim = min(dim, d)
    W = np.linalg.qr(rng.standard_normal((d, dim)))[0].astype(np.float32)
    losses = []
    for _ in range(steps):
        a = rng.integers(0, len(pos), batch)
        p = (a + rng.integers(1, len(pos), batch)) % len(pos)  # never the anchor itself
        n = rng.integers(0, len(neg), batch)
        xa, xp, xn = pos[a], pos[p], neg[n]
        va, vp, vn = xa @ W, xp @ W, xn @ W
        na, np_, nn = (np.linalg.norm(v, axis=1, keepdims=True) + 1e-12 for v in (va, vp, vn))
        ua, up, un = va / na, vp / np_, vn / nn
        loss = margin - (ua * up).sum(1) + (ua * un).sum(1)
        act = (loss > 0).astype(np.float32)[:, None]
        losses.append(float(np.maximum(loss, 0).mean()))
        ga, gp, gn = act * (un - up), act * -ua, act * ua  # dL/du

        def back(g, u, norm):
            return (g - (g * u).sum(1, keepdims=True) * u) / norm

        grad = xa.T @ back(ga, ua, na) + xp.T @ back(gp, up, np_) + xn.T @ back(gn, un, nn)
        W -= lr * grad / batch
    return W, losses


class PlaceGate:
    """The gate of one loaded map: its database (projected when a head exists) and threshold."""

    def __init__(self, globals_: np.ndarray, calibration: GateCalibration | None, head: np.ndarray | None) -> None:
        self.raw = globals_
        self.head = head
        self.db = self.project(globals_)
        self.calibration = calibration

    @classmethod
    def load(cls, bundle_path: Path, globals_: np.ndarray) -> PlaceGate:
        cal_path, head_path = Path(bundle_path) / GATE_FILE, Path(bundle_path) / HEAD_FILE
        cal = GateCalibration.model_validate_json(cal_path.read_text(encoding="utf-8")) if cal_path.is_file() else None
        head = None
        if head_path.is_file():
            with np.load(head_path) as z:
                head = z["W"].astype(np.float32)
            if head.shape[0] != globals_.shape[1]:
                d = globals_.shape[1]
                raise ValueError(f"{head_path}: the head expects {head.shape[0]}-d descriptors, the map has {d}")
        return cls(globals_, cal, head)

    def project(self, g: np.ndarray) -> np.ndarray:
        return g if self.head is None else normalise(g @ self.head)

    def best(self, g: np.ndarray) -> float:
        return float((self.db @ self.project(g)).max())

    def threshold(self, override: float | None, fallback: float = 0.5) -> float:
        if override is not None:
            return override
        return self.calibration.threshold if self.calibration is not None else fallback


def write_calibration(bundle_path: Path, cal: GateCalibration) -> None:
    atomic_write_text(Path(bundle_path) / GATE_FILE, cal.model_dump_json(indent=2))


def fit_head_for_bundle(
    bundle_path: Path, globals_: np.ndarray, negatives: np.ndarray, dim: int = 256, **kw
) -> GateCalibration:
    """Train the head on this map vs ``negatives`` (neighbouring maps' descriptors), store it and
    the re-calibrated threshold in the bundle."""
    W, _ = train_head(globals_, negatives, dim=dim, seed=kw.pop("seed", 0))
    atomic_save_npz(Path(bundle_path) / HEAD_FILE, {"W": W})
    cal = calibrate(normalise(globals_ @ W), head=True, head_dim=W.shape[1], head_negatives=len(negatives), **kw)
    write_calibration(bundle_path, cal)
    return cal
