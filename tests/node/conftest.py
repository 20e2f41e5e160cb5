"""Fixtures and helpers for the VPS node's tests: shared data paths, pose errors, alignment."""

from __future__ import annotations

import numpy as np
import pytest

from openflame.node.georegister import umeyama
from tests.conftest import SHARED

SACRE = SHARED / "data" / "sacre_coeur"
MODELS = SHARED / "models"


def need(path):
    if not path.exists():
        pytest.skip(f"shared data missing: {path}")
    return path


def rotation_error_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    c = (np.trace(R1.T @ R2) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


def align_sim3(src: np.ndarray, dst: np.ndarray):
    """(s, R, t) taking src points onto dst (Umeyama with scale)."""
    return umeyama(np.asarray(src, float), np.asarray(dst, float), with_scale=True)


def guess_intrinsics(w: int, h: int) -> dict:
    """What a client without calibration sends: COLMAP's default guess."""
    return {"model": "SIMPLE_RADIAL", "width": w, "height": h, "params": [1.2 * max(w, h), w / 2, h / 2, 0.0]}


@pytest.fixture(scope="session")
def sacre_map(tmp_path_factory):
    """A sacre_coeur map of all 10 images, built once per test session (SIFT, GeM place gate when available)."""
    from openflame.node.build import build

    conf = "sift-gem" if (MODELS / "mobilenetv2_imagenet_embed.onnx").exists() else "sift"
    work = tmp_path_factory.mktemp("sacre-map")
    return build(work / "sacre", need(SACRE / "mapping"), conf, work_dir=work / "work")
