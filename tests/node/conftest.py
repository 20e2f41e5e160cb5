"""Fixtures and helpers for the VPS node's tests: shared data paths, pose errors, alignment."""

from __future__ import annotations

import numpy as np
import pytest

from openflame.protocol.geometry import umeyama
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
    fit = umeyama(np.asarray(src, float), np.asarray(dst, float), with_scale=True)
    return fit.s, fit.R, fit.t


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


SACRE_HELD = ("03903474_1471484089.jpg", "44120379_8371960244.jpg", "71295362_4051449754.jpg")


@pytest.fixture(scope="session")
def federation(tmp_path_factory):
    """Two maps of distinct places, built once: sacre_coeur (7 of 10 photos, SfM) and the synthetic
    room with people (16 posed views), both ``sift-gem``; plus the room built with CenterNet
    masking of people. Each map's confidence is calibrated with the *other* map's images as
    negatives (neighbouring maps). Queries: 3 held-out sacre photos, 8 room views (people moved)."""
    import shutil
    from types import SimpleNamespace

    from openflame.node.build import build, build_from_kapture
    from openflame.node.calibrate import calibrate_map

    from .scenes import room_views, write_kapture

    need(MODELS / "mobilenetv2_imagenet_embed.onnx")
    need(MODELS / "centernet_mbv3_coco.onnx")
    root = tmp_path_factory.mktemp("federation")
    sacre_imgs = root / "sacre_images"
    sacre_imgs.mkdir()
    for p in need(SACRE / "mapping").iterdir():
        if p.name not in SACRE_HELD:
            shutil.copy(p, sacre_imgs / p.name)
    sacre = build(root / "sacre", sacre_imgs, "sift-gem", work_dir=root / "sacre.work")
    map_views, query_views = room_views()
    write_kapture(root / "room_kapture", map_views)
    room = build_from_kapture(root / "room", root / "room_kapture", "sift-gem", work_dir=root / "room.work")
    masking = {"name": "centernet", "conf": {"classes": ["person"], "min_score": 0.3}}
    room_masked = build_from_kapture(
        root / "room_masked", root / "room_kapture", "sift-gem", work_dir=root / "room_masked.work", masking=masking
    )
    room_imgs = root / "room_kapture" / "sensors" / "records_data"
    cal = {
        "sacre": calibrate_map(sacre, sacre_imgs, [room_imgs]),
        "room": calibrate_map(room, room_imgs, [sacre_imgs]),
    }
    return SimpleNamespace(
        root=root,
        sacre=sacre,
        room=room,
        room_masked=room_masked,
        sacre_images=sacre_imgs,
        room_images=room_imgs,
        sacre_queries=[SACRE / "mapping" / n for n in SACRE_HELD],
        room_queries=query_views,
        room_map_views=map_views,
        other_queries=sorted((SHARED / "data" / "image_pair").glob("*.JPG"))
        + sorted((SHARED / "data" / "kapture" / "berlin" / "kapture" / "sensors" / "records_data").rglob("*.jpg")),
        calibration=cal,
    )
