"""Scenes for the federation tests: a ray-cast room with movable "people", and a sacre_coeur split.

The room (6 x 3 x 5 m) has its walls, floor and ceiling textured with real photos (apriltag and
maupertuis: none of them are used as queries elsewhere) and holds upright billboards carrying
real person crops cut from the sacre_coeur photos (where CenterNet boxes people). The people
stand in one place in the mapping views and elsewhere in the query views: the dynamic scene of
the paper's masking experiment. Ground truth is exact (the renderer's poses).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from openflame.node.images import read_image
from openflame.testbed.building import raycast
from openflame.testbed.building import write_kapture as building_kapture

from .conftest import SACRE, SHARED, need

W, H, F = 640, 480, 500.0
ROOM = (6.0, 3.0, 5.0)
K = {"model": "PINHOLE", "width": W, "height": H, "params": [F, F, W / 2, H / 2]}
# Person crops (x1, y1, x2, y2) in sacre_coeur photos, where CenterNet finds people (checked here).
PEOPLE = [
    ("02928139_3448003521.jpg", (678, 840, 775, 1060)),
    ("02928139_3448003521.jpg", (206, 745, 263, 981)),
    ("02928139_3448003521.jpg", (128, 779, 208, 989)),
]


def room_planes() -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    X, Y, Z = (s / 2 for s in ROOM)
    return [
        (np.array([-X, -Y, Z]), np.array([2 * X, 0, 0]), np.array([0, 2 * Y, 0])),
        (np.array([X, -Y, -Z]), np.array([-2 * X, 0, 0]), np.array([0, 2 * Y, 0])),
        (np.array([-X, -Y, -Z]), np.array([0, 0, 2 * Z]), np.array([0, 2 * Y, 0])),
        (np.array([X, -Y, Z]), np.array([0, 0, -2 * Z]), np.array([0, 2 * Y, 0])),
        (np.array([-X, Y, Z]), np.array([2 * X, 0, 0]), np.array([0, 0, -2 * Z])),
        (np.array([-X, -Y, -Z]), np.array([2 * X, 0, 0]), np.array([0, 0, 2 * Z])),
    ]


def billboard(x: float, z: float, yaw: float, width: float, height: float):
    """An upright quad standing on the floor at (x, z), facing direction ``yaw``."""
    floor = ROOM[1] / 2
    u = np.array([math.cos(yaw), 0.0, -math.sin(yaw)]) * width
    o = np.array([x, floor - height, z]) - u / 2
    return o, u, np.array([0.0, height, 0.0])


def render(R_cw: np.ndarray, t_cw: np.ndarray, planes, textures) -> np.ndarray:
    """The testbed's ray-caster, two-sided; the room's textures run down ``b`` (rows from the
    quad's origin), the caster's run up, hence the flip."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_cw.T, -R_cw.T @ t_cw
    quads = [(o, a, b, tex[::-1]) for (o, a, b), tex in zip(planes, textures, strict=True)]
    return raycast(quads, T, np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]]), (W, H), one_sided=False)


def look_at(centre, target):
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    x = np.cross([0, 1, 0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_cw = np.stack([x, y, z])
    return R_cw, -R_cw @ centre


def person_textures() -> list[np.ndarray]:
    out = []
    for name, (x1, y1, x2, y2) in PEOPLE:
        crop = read_image(need(SACRE / "mapping" / name))[y1:y2, x1:x2]
        # Upsampled to about the size the billboards take in the views (the crops are small).
        out.append(cv2.resize(crop, (x2 - x1) * 3 // 1 and ((x2 - x1) * 3, (y2 - y1) * 3)).astype(np.float32))
    return out


@dataclass
class View:
    name: str
    R_cw: np.ndarray
    t_cw: np.ndarray
    image: np.ndarray


def room_views(n_map: int = 16, n_query: int = 8, seed: int = 11, people: bool = True) -> tuple[list, list]:
    """Mapping views (people at their first places) and query views (people moved)."""
    walls = [read_image(need(p)).astype(np.float32) for p in room_textures()]
    persons = person_textures() if people else []
    # Map: people near three walls; query: the same people moved by 1-2 m and turned.
    spots_map = [(-1.8, 1.6, 0.2), (1.9, 0.5, -1.4), (0.3, -1.9, 3.0)]
    spots_query = [(-0.6, 1.8, -0.3), (1.7, -0.9, -1.9), (-1.4, -1.6, 2.5)]
    rng = np.random.default_rng(seed)

    def scene(spots):
        planes, tex = room_planes(), list(walls)
        for (x, z, yaw), t in zip(spots, persons, strict=False):
            h = 1.7
            planes.append(billboard(x, z, yaw, h * t.shape[1] / t.shape[0], h))
            tex.append(t)
        return planes, tex

    def views(n, prefix, spots, phase):
        planes, tex = scene(spots)
        out = []
        for i in range(n):
            c = np.array([rng.uniform(-1.2, 1.2), rng.uniform(-0.3, 0.2), rng.uniform(-1.0, 1.0)])
            ang = 2 * math.pi * (i + phase) / n + rng.uniform(-0.15, 0.15)
            target = c + np.array([math.sin(ang), rng.uniform(-0.1, 0.35), math.cos(ang)])
            R_cw, t_cw = look_at(c, target)
            out.append(View(f"{prefix}{i:02d}.png", R_cw, t_cw, render(R_cw, t_cw, planes, tex)))
        return out

    return views(n_map, "m", spots_map, 0.0), views(n_query, "q", spots_query if people else spots_map, 0.5)


def room_textures():
    a = sorted((SHARED / "data" / "apriltag").glob("*.jpg"))
    m = sorted((SHARED / "data" / "kapture" / "maupertuis" / "colmap" / "images").glob("*.jpg"))
    return (a + m)[:6]


def write_kapture(root, views: list[View]) -> None:
    poses = []
    for v in views:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = v.R_cw.T, -v.R_cw.T @ v.t_cw
        poses.append((v.name, v.image, T))
    building_kapture(root, poses, (W, H, F))
