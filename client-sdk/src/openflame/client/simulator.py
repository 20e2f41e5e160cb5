"""Federation simulator: rooms as services, a walking device with drifting VIO, noisy VPS answers.

- **World**: ``n_rooms`` square rooms along a corridor (z up). Each room is a service whose map
  frame is a random rigid transform of the world (uniform random rotation, origin within 1 m of
  the room centre). Two more services cover every room: a *low-quality* one (large noise, honestly
  low confidence) and a *malicious* one (high claimed confidence, every answer displaced by 0.5-2 m
  in a random direction).
- **Device**: walks between random waypoints in a room at about 0.7 m/s and through the corridor
  between rooms; one localization cycle per second; the camera looks along the walking direction
  (OpenCV axes) with small random pitch and roll.
- **VIO drift**: odometry whose increments carry random-walk noise plus a non-accumulating jitter,
  the model :func:`fit_drift_profile` fits to a real SLAM/VIO trajectory against its ground truth
  (relative pose errors over 0.5-10 s: variance = jitter^2 + rate^2 * length).
- **VPS noise**: each answer's pose is perturbed by Gaussian position and rotation noise.

Everything is seeded: the same seed gives the same trial.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .geometry import Sim3, so3_exp, so3_log
from .trajectory import Trajectory, associate_trajectories


@dataclass(frozen=True)
class DriftProfile:
    rot_rate_deg_per_sqrt_s: float
    rot_jitter_deg: float
    trans_rate_m_per_sqrt_m: float
    trans_jitter_m: float
    source: str = ""


#: Fitted by ``fit_drift_profile`` on EuRoC V1_02 (``V102.txt`` against ``V102_groundtruth.csv``
#: of the shared trajectories); the eval re-fits from the file when it is present.
DEFAULT_DRIFT = DriftProfile(0.78, 0.67, 0.090, 0.0, "EuRoC V102 (fitted, constants)")


def fit_drift_profile(
    gt: Trajectory, est: Trajectory, deltas_s: tuple[float, ...] = (0.5, 1.0, 2.0, 5.0, 10.0), source: str = ""
) -> DriftProfile:
    """Fit jitter and random-walk rates to relative pose errors of ``est`` against ``gt``."""
    ir, ie = associate_trajectories(gt, est)
    G, E = gt.subset(ir).poses(), est.subset(ie).poses()
    st = gt.stamps[ir]
    rows_r, rows_t = [], []
    for d in deltas_s:
        j = np.searchsorted(st, st + d)
        ok = np.flatnonzero(j < len(st))
        if len(ok) < 5:
            continue
        rot, tr, dist = [], [], []
        for i in ok:
            dG = np.linalg.inv(G[i]) @ G[j[i]]
            err = np.linalg.inv(dG) @ (np.linalg.inv(E[i]) @ E[j[i]])
            rot.append(math.degrees(np.linalg.norm(so3_log(err[:3, :3]))) ** 2)
            tr.append(float(np.sum(err[:3, 3] ** 2)))
            dist.append(float(np.linalg.norm(dG[:3, 3])))
        rows_r.append(((st[j[ok]] - st[ok]).mean(), np.mean(rot)))
        rows_t.append((np.mean(dist), np.mean(tr)))
    if len(rows_t) < 2:
        raise ValueError("trajectories too short to fit a drift profile")
    lr = np.array(rows_r)
    lt = np.array(rows_t)

    def fit(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
        A = np.column_stack([np.ones_like(x), x])
        (j2, q2), *_ = np.linalg.lstsq(A, y, rcond=None)
        return math.sqrt(max(j2, 0.0)), math.sqrt(max(q2, 0.0))

    rj, rq = fit(lr[:, 0], lr[:, 1])
    tj, tq = fit(lt[:, 0], lt[:, 1])
    return DriftProfile(rq, rj, tq, tj, source)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    x, y, z, w = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _perturb(rng: np.random.Generator, T: np.ndarray, sigma_t: float, sigma_r_rad: float) -> np.ndarray:
    out = T.copy()
    out[:3, :3] = T[:3, :3] @ so3_exp(rng.normal(scale=sigma_r_rad, size=3))
    out[:3, 3] = T[:3, 3] + rng.normal(scale=sigma_t, size=3)
    return out


@dataclass
class ServiceModel:
    service_id: str
    world_from_map: Sim3  # map -> world
    rooms: set[int] | None  # rooms it covers; None: all rooms
    sigma_t: float
    sigma_r_deg: float
    confidence: tuple[float, float]
    shift_m: tuple[float, float] | None = None  # malicious: each answer displaced this far
    metric_scale: bool = True

    def answer(self, rng: np.random.Generator, world_pose: np.ndarray, room: int | None):
        """(camera-to-map pose, claimed confidence), or None when out of coverage."""
        if room is None or (self.rooms is not None and room not in self.rooms):
            return None
        T = _perturb(rng, world_pose, self.sigma_t, math.radians(self.sigma_r_deg))
        if self.shift_m is not None:
            d = rng.normal(size=3)
            T[:3, 3] += d / np.linalg.norm(d) * rng.uniform(*self.shift_m)
        C = self.world_from_map.inverse().apply_pose(T)
        return C, float(rng.uniform(*self.confidence))


@dataclass
class Federation:
    rng: np.random.Generator
    n_rooms: int = 4
    room_size_m: float = 8.0
    spacing_m: float = 12.0
    vps_sigma_t: float = 0.05
    vps_sigma_r_deg: float = 1.0
    drift: DriftProfile = DEFAULT_DRIFT
    speed_mps: float = 0.7
    services: dict[str, ServiceModel] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for i in range(self.n_rooms):
            frame = Sim3(random_rotation(self.rng), self.centre(i) + self.rng.uniform(-1, 1, size=3))
            self.services[f"room-{i}"] = ServiceModel(
                f"room-{i}", frame, {i}, self.vps_sigma_t, self.vps_sigma_r_deg, (0.7, 0.95)
            )
        self.services["low-quality"] = ServiceModel(
            "low-quality", Sim3(random_rotation(self.rng), self.rng.uniform(-5, 5, size=3)), None, 0.3, 4.0, (0.3, 0.5)
        )
        self.services["malicious"] = ServiceModel(
            "malicious",
            Sim3(random_rotation(self.rng), self.rng.uniform(-5, 5, size=3)),
            None,
            self.vps_sigma_t,
            self.vps_sigma_r_deg,
            (0.95, 0.99),
            shift_m=(0.5, 2.0),
        )

    def centre(self, room: int) -> np.ndarray:
        return np.array([room * self.spacing_m, 0.0, 0.0])

    def room_of(self, p: np.ndarray) -> int | None:
        i = round(p[0] / self.spacing_m)
        if 0 <= i < self.n_rooms and np.all(np.abs(p[:2] - self.centre(i)[:2]) <= self.room_size_m / 2):
            return i
        return None

    def _camera(self, pos: np.ndarray, heading: np.ndarray) -> np.ndarray:
        f = heading / np.linalg.norm(heading)
        pitch, roll = self.rng.normal(scale=math.radians(5.0), size=2)
        z = np.array([f[0] * math.cos(pitch), f[1] * math.cos(pitch), -math.sin(pitch)])
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.column_stack([x, y, z]) @ so3_exp([0.0, 0.0, roll])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, pos
        return T

    def walk(self, plan: list[tuple[int, int]]) -> tuple[list[np.ndarray], list[int | None]]:
        """True camera-to-world poses at 1 Hz for a plan of (room, cycles in it); the corridor
        between consecutive rooms is walked in a straight line. Returns poses and rooms."""
        poses, rooms = [], []
        half = self.room_size_m / 2 - 0.5
        pos = self.centre(plan[0][0]) + np.array([0.0, 0.0, 1.5])
        heading = np.array([1.0, 0.0, 0.0])
        for k, (room, cycles) in enumerate(plan):
            if k > 0:
                target = self.centre(room) + np.array([-half, 0.0, 1.5])
                while np.linalg.norm(target - pos) > self.speed_mps:
                    heading = (target - pos) / np.linalg.norm(target - pos)
                    pos = pos + heading * self.speed_mps
                    poses.append(self._camera(pos, heading))
                    rooms.append(self.room_of(pos))
            goal = self.centre(room) + np.append(self.rng.uniform(-half, half, size=2), 1.5)
            for _ in range(cycles):
                while np.linalg.norm(goal - pos) < self.speed_mps:
                    goal = self.centre(room) + np.append(self.rng.uniform(-half, half, size=2), 1.5)
                heading = (goal - pos) / np.linalg.norm(goal - pos)
                pos = pos + heading * self.speed_mps + np.append(self.rng.normal(scale=0.05, size=2), 0.0)
                poses.append(self._camera(pos, heading))
                rooms.append(self.room_of(pos))
        return poses, rooms

    def vio(self, world_poses: list[np.ndarray], dt: float = 1.0) -> list[np.ndarray]:
        """VIO poses (camera-to-VIO) of the same frames: the VIO frame is the first camera pose,
        and every odometry step carries the drift profile's random walk; jitter on top."""
        d = self.drift
        acc = np.eye(4)
        out = []
        for k, T in enumerate(world_poses):
            if k > 0:
                step = np.linalg.inv(world_poses[k - 1]) @ T
                dist = float(np.linalg.norm(step[:3, 3]))
                noisy = step.copy()
                noisy[:3, :3] = step[:3, :3] @ so3_exp(
                    self.rng.normal(scale=math.radians(d.rot_rate_deg_per_sqrt_s) * math.sqrt(dt / 3), size=3)
                )
                noisy[:3, 3] += self.rng.normal(scale=d.trans_rate_m_per_sqrt_m * math.sqrt(dist / 3), size=3)
                acc = acc @ noisy
            out.append(
                _perturb(self.rng, acc, d.trans_jitter_m / math.sqrt(3), math.radians(d.rot_jitter_deg) / math.sqrt(3))
            )
        return out
