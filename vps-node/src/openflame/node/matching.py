"""Descriptor matching: mutual nearest neighbours with an optional ratio test and similarity floor."""

from __future__ import annotations

import numpy as np


def match_mutual_nn(d1: np.ndarray, d2: np.ndarray, ratio: float = 1.0, min_similarity: float = 0.0) -> np.ndarray:
    """Index pairs [m, 2] (uint32) of mutual nearest neighbours between L2-normalised descriptors.

    ``ratio`` is Lowe's test on distances (1 disables it); ``min_similarity`` a cosine floor.
    """
    if len(d1) == 0 or len(d2) == 0:
        return np.zeros((0, 2), np.uint32)
    sim = d1 @ d2.T
    nn12 = np.argmax(sim, axis=1)
    i = np.arange(len(d1))
    best = sim[i, nn12]
    # Mutual: i's best is also the best of its match's column (a column max is much faster than argmax).
    keep = best >= sim.max(axis=0)[nn12]
    keep &= best >= min_similarity
    if ratio < 1.0 and sim.shape[1] > 1:
        sim[i, nn12] = -np.inf  # in place: the second best is then the row maximum (faster than partition)
        second = sim.max(axis=1)
        # distances of unit vectors: d^2 = 2 - 2 s
        d_best = np.sqrt(np.maximum(2 - 2 * best, 0))
        d_second = np.sqrt(np.maximum(2 - 2 * second, 0))
        keep &= d_best <= ratio * d_second
    return np.stack([i[keep], nn12[keep]], axis=1).astype(np.uint32)
