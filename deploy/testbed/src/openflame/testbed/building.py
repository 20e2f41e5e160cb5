"""A deterministic synthetic building: three textured rooms off a corridor, ray-cast at known poses.

Building frame ``B``: x east, y north, z up (metres), so it is the local East-North-Up frame at
the building's geo-anchor. The corridor runs along x (y in [0, 2.5]); room k spans
x in [1 + 10k, 9 + 10k], y in [2.5, 8.5], with a 1.2 m door in its south wall. Every wall face
is a textured quad visible from one side; textures are procedural (seeded), so the demo needs
nothing outside the repository.

Each room's map has its own frame ``M_k``: a random rotation about the vertical plus an offset
from ``B`` (``T_B_Mk``), as an organization's scan would. Posed captures are written in kapture
format (the node's posed-capture importer reads them).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

W, H = 512, 384
FOCAL = 400.0
ROOM_NAMES = ("lab", "museum", "office")
CORRIDOR = (0.0, 30.0, 0.0, 2.5)  # x0, x1, y0, y1
HEIGHT = 3.0
DOOR_W, DOOR_H = 1.2, 2.2


def camera_matrix() -> np.ndarray:
    return np.array([[FOCAL, 0, W / 2], [0, FOCAL, H / 2], [0, 0, 1.0]])


@dataclass
class Quad:
    origin: np.ndarray
    a: np.ndarray  # spans the quad's width
    b: np.ndarray  # spans its height
    texture: np.ndarray  # HxWx3 float32
    normal: np.ndarray = field(init=False)  # visible side

    def __post_init__(self) -> None:
        n = np.cross(self.a, self.b)
        self.normal = n / np.linalg.norm(n)


def texture(rng: np.random.Generator, width_m: float, height_m: float, label: str, px_per_m: int = 128) -> np.ndarray:
    """Posters, shapes and text on a tinted plaster noise: corners and blobs for local features."""
    tw, th = max(64, int(width_m * px_per_m)), max(64, int(height_m * px_per_m))
    base = rng.uniform(90, 200, 3)
    noise = cv2.resize(rng.normal(0, 18, (th // 8 + 1, tw // 8 + 1, 3)), (tw, th), interpolation=cv2.INTER_CUBIC)
    img = np.clip(base + noise + rng.normal(0, 6, (th, tw, 3)), 0, 255).astype(np.uint8)
    for _ in range(int(width_m * height_m * 3) + 4):
        color = tuple(int(c) for c in rng.integers(0, 255, 3))
        x, y = int(rng.integers(0, tw)), int(rng.integers(0, th))
        kind = rng.integers(0, 4)
        s = int(rng.integers(12, 60))
        if kind == 0:
            cv2.rectangle(img, (x, y), (x + s, y + int(s * rng.uniform(0.5, 1.5))), color, -1)
        elif kind == 1:
            cv2.circle(img, (x, y), s // 2, color, -1)
        elif kind == 2:
            pts = rng.integers(-s, s, (3, 2)) + np.array([x, y])
            cv2.fillPoly(img, [pts.astype(np.int32)], color)
        else:
            cv2.line(img, (x, y), (x + int(rng.integers(-80, 80)), y + int(rng.integers(-80, 80))), color, 3)
    for _ in range(max(1, int(width_m // 2))):
        x, y = int(rng.integers(0, max(1, tw - 200))), int(rng.integers(30, max(31, th - 10)))
        cv2.putText(
            img,
            f"{label} {int(rng.integers(100, 999))}",
            (x, y),
            cv2.FONT_HERSHEY_SIMPLEX,
            1.1,
            tuple(int(c) for c in rng.integers(0, 120, 3)),
            2,
        )
    return img.astype(np.float32)


def _wall(rng, p0, p1, z0, z1, label, inward) -> Quad:
    """A vertical quad from p0 to p1 (x, y), z0..z1; flipped so that its normal is ``inward``."""
    p0, p1 = np.array([*p0, z0], float), np.array([*p1, z0], float)
    a, b = p1 - p0, np.array([0, 0, z1 - z0], float)
    if np.dot(np.cross(a, b), inward) < 0:
        p0, a = p1, -a
    return Quad(p0, a, b, texture(rng, float(np.linalg.norm(a)), z1 - z0, label))


def _horizontal(rng, x0, x1, y0, y1, z, up, label) -> Quad:
    o, a, b = np.array([x0, y0, z], float), np.array([x1 - x0, 0, 0], float), np.array([0, y1 - y0, 0], float)
    if (np.cross(a, b)[2] > 0) != up:
        o, a = np.array([x1, y0, z], float), -a
    return Quad(o, a, b, texture(rng, x1 - x0, y1 - y0, label, px_per_m=64))


def _wall_with_door(rng, x0, x1, y, door_x, inward, label) -> list[Quad]:
    d0, d1 = door_x - DOOR_W / 2, door_x + DOOR_W / 2
    return [
        _wall(rng, (x0, y), (d0, y), 0, HEIGHT, label, inward),
        _wall(rng, (d1, y), (x1, y), 0, HEIGHT, label, inward),
        _wall(rng, (d0, y), (d1, y), DOOR_H, HEIGHT, label, inward),
    ]


@dataclass
class Room:
    name: str
    x0: float
    x1: float
    y0: float
    y1: float
    door_x: float
    T_B_M: np.ndarray  # map frame of this room's scan, in the building frame

    @property
    def centre(self) -> np.ndarray:
        return np.array([(self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2])

    def contains(self, p: np.ndarray) -> bool:
        return self.x0 <= p[0] <= self.x1 and self.y0 <= p[1] <= self.y1


class Building:
    def __init__(self, seed: int = 2026) -> None:
        rng = np.random.default_rng(seed)
        self.quads: list[Quad] = []
        self.rooms: list[Room] = []
        cx0, cx1, cy0, cy1 = CORRIDOR
        for k, name in enumerate(ROOM_NAMES):
            x0, x1, y0, y1 = 1.0 + 10 * k, 9.0 + 10 * k, cy1, cy1 + 6.0
            door = x0 + 3.5
            yaw = rng.uniform(-math.pi, math.pi)
            T = np.eye(4)
            T[:3, :3] = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
            T[:3, 3] = [rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(-1, 1)]
            self.rooms.append(Room(name, x0, x1, y0, y1, door, T))
            label = name.upper()
            self.quads += _wall_with_door(rng, x0, x1, y0, door, [0, 1, 0], label)
            self.quads += [
                _wall(rng, (x0, y1), (x1, y1), 0, HEIGHT, label, [0, -1, 0]),
                _wall(rng, (x0, y0), (x0, y1), 0, HEIGHT, label, [1, 0, 0]),
                _wall(rng, (x1, y0), (x1, y1), 0, HEIGHT, label, [-1, 0, 0]),
                _horizontal(rng, x0, x1, y0, y1, 0.0, True, label),
                _horizontal(rng, x0, x1, y0, y1, HEIGHT, False, label),
            ]
        # Corridor: the north wall has the three doors; the outer faces of the room walls between
        # rooms are covered by the corridor's own north wall segments.
        xs = [cx0] + [x for r in self.rooms for x in (r.door_x - DOOR_W / 2, r.door_x + DOOR_W / 2)] + [cx1]
        for i in range(0, len(xs), 2):
            self.quads.append(_wall(rng, (xs[i], cy1), (xs[i + 1], cy1), 0, HEIGHT, "HALL", [0, -1, 0]))
        for r in self.rooms:
            self.quads.append(
                _wall(
                    rng, (r.door_x - DOOR_W / 2, cy1), (r.door_x + DOOR_W / 2, cy1), DOOR_H, HEIGHT, "HALL", [0, -1, 0]
                )
            )
        self.quads += [
            _wall(rng, (cx0, cy0), (cx1, cy0), 0, HEIGHT, "HALL", [0, 1, 0]),
            _wall(rng, (cx0, cy0), (cx0, cy1), 0, HEIGHT, "HALL", [1, 0, 0]),
            _wall(rng, (cx1, cy0), (cx1, cy1), 0, HEIGHT, "HALL", [-1, 0, 0]),
            _horizontal(rng, cx0, cx1, cy0, cy1, 0.0, True, "HALL"),
            _horizontal(rng, cx0, cx1, cy0, cy1, HEIGHT, False, "HALL"),
        ]

    def render(self, T_B_C: np.ndarray) -> np.ndarray:
        """RGB image seen by a camera with pose ``T_B_C`` (camera-to-building, OpenCV axes)."""
        return raycast([(q.origin, q.a, q.b, q.texture) for q in self.quads], T_B_C, camera_matrix(), (W, H))


def raycast(
    quads: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    T_W_C: np.ndarray,
    K: np.ndarray,
    size: tuple[int, int],
    *,
    one_sided: bool = True,
) -> np.ndarray:
    """Ray-cast textured quads: the nearest hit per pixel, its texture sampled bilinearly.

    A quad is ``(origin, a, b, texture)``: the points ``origin + s a + t b`` for s, t in [0, 1],
    the texture's first row at ``origin + b`` (``b`` points up the image). ``one_sided``: a quad
    is seen only from the side its normal ``a x b`` faces. ``T_W_C`` is camera-to-world (OpenCV
    axes), ``K`` the 3x3 intrinsics, ``size`` (width, height). Returns an RGB uint8 image."""
    w, h = size
    R, c = T_W_C[:3, :3], T_W_C[:3, 3]
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = (R @ (np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)]))).T
    best = np.full(u.size, np.inf)
    out = np.zeros((u.size, 3), np.float32)
    for o, a, b, tex in quads:
        n = np.cross(a, b)
        denom = rays @ n
        front = denom < -1e-9 if one_sided else np.abs(denom) > 1e-12
        if not front.any() or (one_sided and np.dot(c - o, n) <= 0):
            continue
        lam = np.where(front, ((o - c) @ n) / np.where(front, denom, -1.0), np.inf)
        with np.errstate(invalid="ignore"):  # rays that miss the plane carry inf; `hit` drops them
            p = c + lam[:, None] * rays - o
            s, t = p @ a / (a @ a), p @ b / (b @ b)
        hit = front & (lam > 0) & (lam < best) & (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
        if not hit.any():
            continue
        th, tw = tex.shape[:2]
        x, y = s[hit] * (tw - 1), (1 - t[hit]) * (th - 1)
        x0, y0 = np.minimum(x.astype(int), tw - 2), np.minimum(y.astype(int), th - 2)
        ax, ay = (x - x0)[:, None], (y - y0)[:, None]
        out[hit] = (
            tex[y0, x0] * (1 - ax) * (1 - ay)
            + tex[y0, x0 + 1] * ax * (1 - ay)
            + tex[y0 + 1, x0] * (1 - ax) * ay
            + tex[y0 + 1, x0 + 1] * ax * ay
        )
        best[hit] = lam[hit]
    return out.reshape(h, w, 3).clip(0, 255).astype(np.uint8)


def camera_pose(position: np.ndarray, yaw: float, pitch: float = 0.0) -> np.ndarray:
    """Camera-to-building pose (OpenCV axes: z forward, y down) looking along ``yaw`` (from east, CCW)."""
    fwd = np.array([math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), math.sin(pitch)])
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([right, down, fwd])
    T[:3, 3] = position
    return T


def scan_views(room: Room, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Camera poses (in ``B``) of an organization's scan of a room: around the room, facing the walls."""
    poses = []
    for i in range(n):
        p = np.array(
            [
                rng.uniform(room.x0 + 1.5, room.x1 - 1.5),
                rng.uniform(room.y0 + 1.2, room.y1 - 1.2),
                rng.uniform(1.3, 1.8),
            ]
        )
        yaw = 2 * math.pi * i / n + rng.uniform(-0.25, 0.25)
        poses.append(camera_pose(p, yaw, rng.uniform(-0.15, 0.1)))
    return poses


def write_kapture(
    root: Path, images: list[tuple[str, np.ndarray, np.ndarray]], camera: tuple[int, int, float] = (W, H, FOCAL)
) -> None:
    """Posed capture in kapture form: ``images`` are (name, RGB image, camera-to-map pose), all
    taken with one pinhole ``camera`` (width, height, focal length in pixels)."""
    from openflame.protocol.pose import matrix_to_quat

    w, h, f = camera
    sensors = root / "sensors"
    (sensors / "records_data").mkdir(parents=True, exist_ok=True)
    (sensors / "sensors.txt").write_text(f"cam, , camera, PINHOLE, {w}, {h}, {f}, {f}, {w / 2}, {h / 2}\n")
    traj, recs = [], []
    for i, (name, img, T_M_C) in enumerate(images):
        cv2.imwrite(str(sensors / "records_data" / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        T_C_M = np.linalg.inv(T_M_C)
        qx, qy, qz, qw = matrix_to_quat(T_C_M[:3, :3])
        t = T_C_M[:3, 3]
        traj.append(f"{i}, cam, {qw}, {qx}, {qy}, {qz}, {t[0]}, {t[1]}, {t[2]}")
        recs.append(f"{i}, cam, {name}")
    (sensors / "trajectories.txt").write_text("\n".join(traj) + "\n")
    (sensors / "records_camera.txt").write_text("\n".join(recs) + "\n")


def walk(building: Building, step_m: float = 1.0) -> list[np.ndarray]:
    """The client's scripted path: into each room, once round it (about 20 m, so the selection
    settles in every room), out into the corridor and into the next room."""
    pts = []
    for k, r in enumerate(building.rooms):
        c = r.centre
        pts += [
            np.array([r.door_x, r.y0 + 0.8]),
            np.array([c[0] + 2.5, c[1] - 1.5]),
            np.array([c[0] + 2.5, c[1] + 1.5]),
            np.array([c[0] - 2.5, c[1] + 1.5]),
            np.array([c[0] - 2.5, c[1] - 1.5]),
            np.array([c[0] + 1.0, c[1] - 0.5]),
            np.array([r.door_x, r.y0 + 0.8]),
        ]
        if k + 1 < len(building.rooms):
            nxt = building.rooms[k + 1]
            pts += [np.array([r.door_x, 1.25]), np.array([nxt.door_x, 1.25])]
    poses = []
    for a, b in itertools.pairwise(pts):
        n = max(1, int(np.linalg.norm(b - a) / step_m))
        yaw = math.atan2(b[1] - a[1], b[0] - a[0])
        for i in range(n):
            p = a + (b - a) * i / n
            poses.append(camera_pose(np.array([p[0], p[1], 1.6]), yaw + 0.15 * math.sin(len(poses) / 2.0)))
    return poses
