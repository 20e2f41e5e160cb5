"""A deterministic synthetic building: textured rooms off a corridor, on one or two storeys,
ray-cast at known poses.

Building frame ``B``: x east, y north, z up (metres), so it is the local East-North-Up frame at
the building's geo-anchor. The ground floor (level 0, z in [0, 3]): the corridor runs along x
(y in [0, 2.5]); room k spans x in [1 + 10k, 9 + 10k], y in [2.5, 8.5], with a 1.2 m door in its
south wall. Every wall face is a textured quad visible from one side; textures are procedural
(seeded), so the demo needs nothing outside the repository.

``Building(seed, storeys=2)`` adds a second storey on the same footprint (level 1, z in [3, 6]):
an upstairs corridor above the ground one, a fourth organization's room (``UPPER_ROOMS``) above
the office, and a dog-leg staircase in the 2 m gap between the museum and the office (x in
[19, 21]): a flight north from the ground corridor to a half landing at z = 1.5, a flight south
up to the upstairs corridor, a wall between the two. The ground floor is drawn with the same
random numbers as the one-storey building and everything added lies outside the ground floor's
rooms, so from inside a ground-floor room (every scan of its map) the two buildings render the
same pixels (``tests/federation/test_building.py`` checks it); the upstairs textures and map
frame come from a random stream of their own.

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
#: Upstairs (level 1): room name -> the ground-floor room it lies above.
UPPER_ROOMS = {"studio": "office"}
CORRIDOR = (0.0, 30.0, 0.0, 2.5)  # x0, x1, y0, y1
HEIGHT = 3.0  # of a storey: level n spans z in [n * HEIGHT, (n + 1) * HEIGHT]
DOOR_W, DOOR_H = 1.2, 2.2
#: The staircase: the gap between the museum and the office, x in [19, 21], y from the corridor
#: to the rooms' north wall; the first flight climbs north in x in [19, 20] from y = 3 to the half
#: landing (y >= 6, z = 1.5), the second climbs south in x in [20, 21] to y = 3 at z = 3.
STAIR_X = (19.0, 20.0, 21.0)  # west wall, the wall between the flights, east wall
STAIR_Y = (2.5, 3.0, 6.0, 8.5)  # corridor side, foot of the flights, half landing, north wall
STAIR_STEPS = 10  # risers per flight (0.15 m high, 0.3 m treads)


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


def _spans_x(q: Quad, x0: float, x1: float, y: float, z: float) -> bool:
    """A vertical quad in the plane ``y`` from the floor ``z`` that spans x in [x0, x1]."""
    xa, xb = sorted((q.origin[0], q.origin[0] + q.a[0]))
    return abs(q.a[1]) < 1e-9 and abs(q.origin[1] - y) < 1e-9 and abs(q.origin[2] - z) < 1e-9 and xa < x0 < x1 < xb


def _cut_x(q: Quad, x0: float, x1: float) -> list[Quad]:
    """The vertical quad ``q`` (its width along x) less the strip x in [x0, x1]; each piece keeps its
    part of the texture."""
    tw = q.texture.shape[1]
    s0, s1 = sorted(((x0 - q.origin[0]) / q.a[0], (x1 - q.origin[0]) / q.a[0]))
    out = []
    for lo, hi in ((0.0, s0), (s1, 1.0)):
        c0, c1 = round(lo * (tw - 1)), round(hi * (tw - 1))
        if c1 - c0 >= 1:
            out.append(Quad(q.origin + lo * q.a, (hi - lo) * q.a, q.b.copy(), q.texture[:, c0 : c1 + 1].copy()))
    return out


@dataclass
class Room:
    name: str
    x0: float
    x1: float
    y0: float
    y1: float
    door_x: float
    T_B_M: np.ndarray  # map frame of this room's scan, in the building frame
    level: int = 0  # the storey's ordinal: 0 ground floor, 1 upstairs
    z0: float = 0.0  # its floor's height in ``B``

    @property
    def centre(self) -> np.ndarray:
        return np.array([(self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2])

    def contains(self, p: np.ndarray) -> bool:
        """Whether ``p`` (x, y, or x, y, z in ``B``) is in the room (a 2D point: on any storey)."""
        inside = self.x0 <= p[0] <= self.x1 and self.y0 <= p[1] <= self.y1
        return inside and (len(p) < 3 or self.z0 <= p[2] < self.z0 + HEIGHT)


@dataclass(frozen=True)
class Level:
    name: str
    ordinal: int
    z0: float  # floor, in ``B``
    z1: float  # ceiling


class Building:
    """``storeys=1``: the ground floor alone (three rooms and the corridor); ``storeys=2`` adds the
    upstairs corridor, the ``UPPER_ROOMS`` and the staircase (see the module docstring)."""

    def __init__(self, seed: int = 2026, storeys: int = 1) -> None:
        if storeys not in (1, 2):
            raise ValueError("storeys must be 1 or 2")
        rng = np.random.default_rng(seed)
        self.storeys = storeys
        self.levels = [Level("ground", 0, 0.0, HEIGHT), Level("upstairs", 1, HEIGHT, 2 * HEIGHT)][:storeys]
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
        if storeys == 2:
            self._upstairs(np.random.default_rng([seed, 1]))

    def level_at(self, z: float) -> Level:
        """The storey whose floor is at or below height ``z`` (a camera on the stairs: the one it left
        or has not reached)."""
        return next((lv for lv in reversed(self.levels) if z >= lv.z0), self.levels[0])

    def in_stairwell(self, p: np.ndarray) -> bool:
        return self.storeys > 1 and STAIR_X[0] <= p[0] <= STAIR_X[2] and STAIR_Y[0] < p[1] <= STAIR_Y[3]

    def _upstairs(self, rng: np.random.Generator) -> None:
        """The second storey and the staircase, with their own random stream. Nothing here lies
        inside a ground-floor room or the ground corridor: the one ground-floor quad that changes,
        the corridor's north wall between the museum's and the office's doors (it gets the
        stairwell's opening), faces the corridor only, so no camera in a room sees it."""
        cx0, cx1, cy0, cy1 = CORRIDOR
        z0, z1 = HEIGHT, 2 * HEIGHT
        sx0, sxm, sx1 = STAIR_X
        sy0, sy1, sy2, sy3 = STAIR_Y
        # The ground corridor's north wall: the segment that spans the stairwell is cut at its opening.
        k = next(i for i, q in enumerate(self.quads) if _spans_x(q, sx0, sx1, cy1, 0.0))
        self.quads[k : k + 1] = _cut_x(self.quads[k], sx0, sxm)
        self.quads.append(_wall(rng, (sx0, cy1), (sxm, cy1), DOOR_H, HEIGHT, "STAIRS", [0, -1, 0]))
        # Upstairs rooms: above their ground-floor twins, with their own map frames.
        below = {r.name: r for r in self.rooms}
        for name, under in UPPER_ROOMS.items():
            g = below[under]
            x0, x1, y0, y1, door = g.x0, g.x1, g.y0, g.y1, g.door_x
            yaw = rng.uniform(-math.pi, math.pi)
            T = np.eye(4)
            T[:3, :3] = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
            T[:3, 3] = [rng.uniform(x0, x1), rng.uniform(y0, y1), z0 + rng.uniform(-1, 1)]
            self.rooms.append(Room(name, x0, x1, y0, y1, door, T, level=1, z0=z0))
            label = name.upper()
            d0, d1 = door - DOOR_W / 2, door + DOOR_W / 2
            self.quads += [
                _wall(rng, (x0, y0), (d0, y0), z0, z1, label, [0, 1, 0]),
                _wall(rng, (d1, y0), (x1, y0), z0, z1, label, [0, 1, 0]),
                _wall(rng, (d0, y0), (d1, y0), z0 + DOOR_H, z1, label, [0, 1, 0]),
                _wall(rng, (x0, y1), (x1, y1), z0, z1, label, [0, -1, 0]),
                _wall(rng, (x0, y0), (x0, y1), z0, z1, label, [1, 0, 0]),
                _wall(rng, (x1, y0), (x1, y1), z0, z1, label, [-1, 0, 0]),
                _horizontal(rng, x0, x1, y0, y1, z0, True, label),
                _horizontal(rng, x0, x1, y0, y1, z1, False, label),
            ]
        # The upstairs corridor: its north wall has the rooms' doors and the stairwell's opening.
        upper = [r for r in self.rooms if r.level == 1]
        gaps = sorted([(r.door_x - DOOR_W / 2, r.door_x + DOOR_W / 2) for r in upper] + [(sxm, sx1)])
        xs = [cx0, *[x for g in gaps for x in g], cx1]
        for i in range(0, len(xs), 2):
            self.quads.append(_wall(rng, (xs[i], cy1), (xs[i + 1], cy1), z0, z1, "HALL 1", [0, -1, 0]))
        for a, b in gaps:
            self.quads.append(_wall(rng, (a, cy1), (b, cy1), z0 + DOOR_H, z1, "HALL 1", [0, -1, 0]))
        self.quads += [
            _wall(rng, (cx0, cy0), (cx1, cy0), z0, z1, "HALL 1", [0, 1, 0]),
            _wall(rng, (cx0, cy0), (cx0, cy1), z0, z1, "HALL 1", [1, 0, 0]),
            _wall(rng, (cx1, cy0), (cx1, cy1), z0, z1, "HALL 1", [-1, 0, 0]),
            _horizontal(rng, cx0, cx1, cy0, cy1, z0, True, "HALL 1"),
            _horizontal(rng, cx0, cx1, cy0, cy1, z1, False, "HALL 1"),
        ]
        # The stairwell: its walls (the rooms' walls seen from outside), the wall between the
        # flights, the north wall and the roof, from the ground to the top of the upper storey.
        self.quads += [
            _wall(rng, (sx0, sy0), (sx0, sy3), 0.0, z1, "STAIRS", [1, 0, 0]),
            _wall(rng, (sx1, sy0), (sx1, sy3), 0.0, z1, "STAIRS", [-1, 0, 0]),
            _wall(rng, (sxm, sy0), (sxm, sy2), 0.0, z1, "STAIRS", [-1, 0, 0]),
            _wall(rng, (sxm, sy0), (sxm, sy2), 0.0, z1, "STAIRS", [1, 0, 0]),
            _wall(rng, (sx0, sy3), (sx1, sy3), 0.0, z1, "STAIRS", [0, -1, 0]),
            # Above the ground opening (first flight) and above the upstairs one (second flight).
            _wall(rng, (sx0, sy0), (sxm, sy0), DOOR_H, z1, "STAIRS", [0, 1, 0]),
            _wall(rng, (sxm, sy0), (sx1, sy0), z0 + DOOR_H, z1, "STAIRS", [0, 1, 0]),
            _horizontal(rng, sx0, sx1, sy0, sy3, z1, False, "STAIRS"),
            _horizontal(rng, sx0, sxm, sy0, sy1, 0.0, True, "STAIRS"),  # foot of the first flight
            _horizontal(rng, sx0, sx1, sy2, sy3, HEIGHT / 2, True, "LANDING"),
            _horizontal(rng, sxm, sx1, sy0, sy1, z0, True, "STAIRS"),  # head of the second flight
        ]
        rise, run = HEIGHT / 2 / STAIR_STEPS, (sy2 - sy1) / STAIR_STEPS
        for i in range(STAIR_STEPS):
            # First flight, climbing north: risers face south.
            y, z = sy1 + i * run, i * rise
            self.quads.append(_wall(rng, (sx0, y), (sxm, y), z, z + rise, f"STEP {i + 1}", [0, -1, 0]))
            if i + 1 < STAIR_STEPS:  # the top tread is the landing
                self.quads.append(_horizontal(rng, sx0, sxm, y, y + run, z + rise, True, f"STEP {i + 1}"))
            # Second flight, climbing south from the landing: risers face north.
            y, z = sy2 - i * run, HEIGHT / 2 + i * rise
            self.quads.append(_wall(rng, (sxm, y), (sx1, y), z, z + rise, f"STEP {i + 11}", [0, 1, 0]))
            if i + 1 < STAIR_STEPS:
                self.quads.append(_horizontal(rng, sxm, sx1, y - run, y, z + rise, True, f"STEP {i + 11}"))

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
    # The view frustum's half-spaces in camera coordinates (x, y, z): a quad whose four corners all
    # lie outside one of them is hit by no ray and is skipped (it would change no pixel).
    Kinv = np.linalg.inv(K)
    (x_lo, y_lo, _), (x_hi, y_hi, _) = Kinv @ [0.0, 0.0, 1.0], Kinv @ [w, h, 1.0]
    planes = np.array([[0, 0, 1.0], [1, 0, -x_lo], [-1, 0, x_hi], [0, 1, -y_lo], [0, -1, y_hi]])
    for o, a, b, tex in quads:
        n = np.cross(a, b)
        if one_sided and np.dot(c - o, n) <= 0:
            continue
        corners = (np.array([o, o + a, o + b, o + a + b]) - c) @ R  # in camera coordinates
        if ((corners @ planes.T) < 0).all(axis=0).any():
            continue
        denom = rays @ n
        front = denom < -1e-9 if one_sided else np.abs(denom) > 1e-12
        if not front.any():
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
                room.z0 + rng.uniform(1.3, 1.8),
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


EYE = 1.6  # the walker's camera above the floor


def walk_points(building: Building, upto_level: int | None = None) -> list[np.ndarray]:
    """The scripted path's corners (x, y, floor height in ``B``): into each ground-floor room, once
    round it (about 20 m, so the selection settles in every room), out into the corridor and into
    the next room; on two storeys, then back along the corridor to the staircase, up both flights,
    along the upstairs corridor and round each upstairs room. ``upto_level=0``: the ground floor's
    part alone (the whole walk of the one-storey building)."""

    def at(x: float, y: float, z: float = 0.0) -> np.ndarray:
        return np.array([x, y, z])

    def round_room(r: Room) -> list[np.ndarray]:
        c, z = r.centre, r.z0
        return [
            at(r.door_x, r.y0 + 0.8, z),
            at(c[0] + 2.5, c[1] - 1.5, z),
            at(c[0] + 2.5, c[1] + 1.5, z),
            at(c[0] - 2.5, c[1] + 1.5, z),
            at(c[0] - 2.5, c[1] - 1.5, z),
            at(c[0] + 1.0, c[1] - 0.5, z),
            at(r.door_x, r.y0 + 0.8, z),
        ]

    ground = [r for r in building.rooms if r.level == 0]
    pts: list[np.ndarray] = []
    for k, r in enumerate(ground):
        pts += round_room(r)
        if k + 1 < len(ground):
            pts += [at(r.door_x, 1.25), at(ground[k + 1].door_x, 1.25)]
    upper = [r for r in building.rooms if r.level == 1]
    if not upper or upto_level == 0:
        return pts
    sx0, sxm, sx1 = STAIR_X
    _, sy1, sy2, sy3 = STAIR_Y
    west, east = (sx0 + sxm) / 2, (sxm + sx1) / 2  # the two flights' middles
    land = (sy2 + sy3) / 2
    pts += [
        at(ground[-1].door_x, 1.25),
        at(west, 1.25),
        at(west, sy1),  # foot of the first flight
        at(west, sy2, HEIGHT / 2),  # the half landing
        at(west, land, HEIGHT / 2),
        at(east, land, HEIGHT / 2),
        at(east, sy2, HEIGHT / 2),
        at(east, sy1, HEIGHT),  # head of the second flight: upstairs
        at(east, 1.25, HEIGHT),
    ]
    for k, r in enumerate(upper):
        pts += [at(r.door_x, 1.25, r.z0), *round_room(r)]
        if k + 1 < len(upper):
            pts.append(at(r.door_x, 1.25, r.z0))
    return pts


def walk(building: Building, step_m: float = 1.0, upto_level: int | None = None) -> list[np.ndarray]:
    """The walker's camera poses along :func:`walk_points`, about ``step_m`` apart, at eye height
    above the floor (on the stairs, above the flight's slope). The ground floor's part is the
    same on both buildings and is the two-storey walk's first poses."""
    pts = walk_points(building, upto_level)
    poses = []
    for a, b in itertools.pairwise(pts):
        n = max(1, int(np.linalg.norm(b - a) / step_m))
        yaw = math.atan2(b[1] - a[1], b[0] - a[0])
        for i in range(n):
            p = a + (b - a) * i / n
            poses.append(camera_pose(np.array([p[0], p[1], p[2] + EYE]), yaw + 0.15 * math.sin(len(poses) / 2.0)))
    return poses
