"""XFeat keypoints: where they land under a known warp, with and without the SfM-grade options."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from openflame.node.extractors.xfeat import XFeatExtractor
from openflame.node.images import read_image, resize_max, to_gray
from openflame.node.matching import match_mutual_nn

from .conftest import MODELS, SACRE, need

# COLMAP's keypoint convention puts pixel centres at +0.5: warp in that frame.
HALF = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])


def _errors(ex: XFeatExtractor, pairs) -> np.ndarray:
    """Keypoint error (px) of mutual matches under the known homography, inliers (< 4 px) only."""
    out = []
    for g, gw, H in pairs:
        f1, f2 = ex.extract(g), ex.extract(gw)
        m = match_mutual_nn(f1.descriptors, f2.descriptors, min_similarity=0.82)
        p = np.c_[f1.keypoints[m[:, 0]], np.ones(len(m))] @ (HALF @ H @ np.linalg.inv(HALF)).T
        e = np.linalg.norm(f2.keypoints[m[:, 1]] - p[:, :2] / p[:, 2:], axis=1)
        out.append(e[e < 4.0])
    return np.concatenate(out)


@pytest.fixture(scope="module")
def warped_pairs():
    need(MODELS / "xfeat_backbone.onnx")
    rng = np.random.default_rng(0)
    pairs = []
    for path in sorted(need(SACRE / "mapping").iterdir())[:2]:
        g, _ = resize_max(to_gray(read_image(path)), 640)
        h, w = g.shape
        for _ in range(2):
            a, s = np.radians(rng.uniform(-15, 15)), rng.uniform(0.8, 1.2)
            C = np.array([[1, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1]])
            A = np.array([[s * np.cos(a), -s * np.sin(a), 0], [s * np.sin(a), s * np.cos(a), 0], [0, 0, 1]])
            H = np.linalg.inv(C) @ A @ C
            H[:2, 2] += rng.uniform(-20, 20, 2)
            pairs.append((g, cv2.warpPerspective(g, H, (w, h), flags=cv2.INTER_LINEAR), H))
    return pairs


def test_subpixel_and_shift_averaging_put_keypoints_closer_to_the_truth(warped_pairs) -> None:
    plain = _errors(XFeatExtractor({"subpixel": False}), warped_pairs)
    refined = _errors(XFeatExtractor({"subpixel": True, "shifts": [[4, 0], [0, 4], [4, 4]]}), warped_pairs)
    assert len(plain) > 200 and len(refined) > 200
    print(f"\nxfeat keypoint error under homographies: median {np.median(plain):.3f} -> {np.median(refined):.3f} px")
    assert np.median(refined) < 0.85 * np.median(plain)


def test_multi_scale_keypoints_are_in_the_input_image_pixels(warped_pairs) -> None:
    g = warped_pairs[0][0]
    h, w = g.shape
    one = XFeatExtractor({"top_k": 1000}).extract(g)
    multi = XFeatExtractor({"top_k": 1000, "scales": [1.0, 0.5]}).extract(g)
    assert len(multi.keypoints) == 1000 and multi.descriptors.shape == (1000, 64)
    assert np.all(multi.keypoints >= 0) and np.all(multi.keypoints[:, 0] <= w) and np.all(multi.keypoints[:, 1] <= h)
    assert np.all(np.diff(multi.scores) <= 0)  # best first, across scales
    # Some keypoints come from the half-scale pass: not at any full-scale keypoint.
    d = np.linalg.norm(multi.keypoints[:, None] - one.keypoints[None], axis=2).min(axis=1)
    assert np.sum(d > 2.0) > 50


def test_subpixel_offsets_recover_a_gaussian_peak_and_repeat_the_edge_beyond_the_map() -> None:
    """The log-parabola fit is exact for a Gaussian peak, and at the map's edge it reads the edge
    value repeated beyond it."""
    from openflame.node.extractors.xfeat import _subpixel

    h, w = 40, 60
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    peaks = [(10.3, 20.0 - 0.2), (30.0 + 0.45, 5.0 - 0.4)]
    full = np.zeros((h, w), np.float64)
    for px, py in peaks:
        full = np.maximum(full, np.exp(-((xx - px) ** 2 + (yy - py) ** 2) / (2 * 1.5**2)))
    full = full.astype(np.float32)
    xs, ys = np.array([10, 30]), np.array([20, 5])
    off = _subpixel(full, xs, ys)
    assert np.allclose(off, [[0.3, -0.2], [0.45, -0.4]], atol=1e-3), off
    # Against the fit on the map padded with its edge (how it was written first), on random maps
    # with peaks on the borders and in the corners: the same offsets to the bit.
    rng = np.random.default_rng(3)
    for _ in range(20):
        m = rng.random((int(rng.integers(1, 30)), int(rng.integers(1, 30)))).astype(np.float32)
        mh, mw = m.shape
        ys, xs = np.nonzero(np.ones_like(m, bool))  # every pixel, borders and corners included
        v = np.log(np.maximum(np.pad(m, 1, mode="edge"), 1e-12))
        c = v[ys + 1, xs + 1]
        ref = []
        for lo, hi in ((v[ys + 1, xs], v[ys + 1, xs + 2]), (v[ys, xs + 1], v[ys + 2, xs + 1])):
            curv = lo - 2 * c + hi
            ok = curv < -1e-9
            ref.append(np.where(ok, 0.5 * (lo - hi) / np.where(ok, curv, -1.0), 0.0).clip(-0.5, 0.5))
        got = _subpixel(m, xs, ys)
        assert got.dtype == np.float32 and np.array_equal(got, np.stack(ref, axis=1).astype(np.float32)), (mh, mw)
