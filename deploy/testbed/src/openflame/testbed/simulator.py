"""Federation simulator: rooms as services, a walking device with drifting VIO, noisy VPS answers.

- **World**: ``n_rooms`` square rooms along a corridor (z up, against gravity). Each room is a
  service whose map frame is a random rigid transform of the world: a uniformly random rotation
  (``maps="random"``: a raw SfM map, no gravity information) or a random heading about the up
  axis (``maps="gravity"``: a gravity-aligned map that declares its up axis in its manifest), and
  an origin within 1 m of the room centre. Two more services cover every room: a *low-quality*
  one (large noise, honestly low confidence) and a *malicious* one (high claimed confidence,
  every answer displaced by 0.5-2 m in a random direction).
- **Device**: walks between random waypoints in a room at about 0.7 m/s and through the corridor
  between rooms; one localization cycle per second; the camera looks along the walking direction
  (OpenCV axes) with small random pitch and roll. Its VIO frame is gravity-aligned (z up) with a
  random heading, as ARKit, ARCore and WebXR frames are (their +y is up).
- **VIO drift**: the error of the VIO pose in the gravity-aligned world frame, per axis: heading
  (about gravity) and tilt (roll/pitch) each a random walk in time plus a non-accumulating
  jitter; each step of motion is integrated in that drifting orientation, with a position random
  walk per metre walked on top (horizontal and vertical apart), plus jitter.
  :func:`fit_drift_profile` fits these rates to a real SLAM/VIO trajectory against its ground
  truth (relative errors over 0.5-10 s: mean square = 2 jitter^2 + rate^2 * length). On EuRoC
  V1_02's VIO the heading drifts at 0.74 deg/sqrt(s) and the tilt hardly at all (gravity is
  observed), as visual-inertial odometry should; a visual-only SLAM drifts in all three axes.
- **VPS noise**: each answer's pose is perturbed by Gaussian position and rotation noise.

Everything is seeded: the same seed gives the same trial.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from openflame.client.trajectory import Trajectory, associate_trajectories
from openflame.protocol.geometry import Sim3, so3_exp, so3_log_batch, umeyama

#: The up axis of the simulated world, of every gravity-aligned map and of the device's VIO frame.
UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class DriftProfile:
    """VIO error model in a gravity-aligned frame; every figure is per axis."""

    yaw_rate_deg_per_sqrt_s: float  # heading random walk (about gravity)
    yaw_jitter_deg: float
    tilt_rate_deg_per_sqrt_s: float  # roll / pitch random walk (about the two horizontal axes)
    tilt_jitter_deg: float
    horiz_rate_m_per_sqrt_m: float  # position random walk per horizontal axis, per metre walked
    vert_rate_m_per_sqrt_m: float
    trans_jitter_m: float
    source: str = ""


#: No drift at all (``--drift none``).
NO_DRIFT = DriftProfile(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, "none")

#: Fitted by ``fit_drift_profile`` on EuRoC V1_02 (``V102.txt`` against ``V102_groundtruth.csv``
#: of the shared trajectories); the eval re-fits from the file when it is present.
DEFAULT_DRIFT = DriftProfile(0.737, 0.437, 0.184, 0.132, 0.0265, 0.00953, 0.0188, "EuRoC V102 (fitted, constants)")


def _linfit(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(per-pose jitter, rate) from mean squares ``y = 2 jitter^2 + rate^2 x``."""
    A = np.column_stack([np.ones_like(x), x])
    (c0, c1), *_ = np.linalg.lstsq(A, y, rcond=None)
    return math.sqrt(max(c0, 0.0) / 2.0), math.sqrt(max(c1, 0.0))


def fit_drift_profile(
    gt: Trajectory, est: Trajectory, deltas_s: tuple[float, ...] = (0.5, 1.0, 2.0, 5.0, 10.0), source: str = ""
) -> DriftProfile:
    """Fit a :class:`DriftProfile` to ``est`` against ``gt``, whose frame must have z up.

    ``est`` is first aligned to ``gt`` (SE(3) Umeyama on the positions); its orientation error
    ``R_est R_gt^T`` and its displacement errors (each step of the true motion rotated by that
    orientation error, as :meth:`Federation.vio` integrates it) are then taken in the ground
    truth's gravity-aligned frame, over every pair of poses ``delta`` seconds apart.
    """
    ir, ie = associate_trajectories(gt, est)
    G, E = gt.subset(ir).poses(), est.subset(ie).poses()
    st = gt.stamps[ir]
    S = umeyama(E[:, :3, 3], G[:, :3, 3])
    R_err = G[:, :3, :3] @ np.transpose(S.R @ E[:, :3, :3], (0, 2, 1))
    P, Q = G[:, :3, 3], E[:, :3, 3] @ S.R.T
    # VIO integrates each step of motion in its own (drifting) orientation, so an orientation
    # error alone bends the path; the position random walk is what is left once every step is
    # rotated by the orientation error measured at it: c = cumulative residual of the steps.
    steps = np.einsum("nji,nj->ni", R_err[1:], P[1:] - P[:-1])  # R_est R_gt^T applied to true steps
    c = np.vstack([np.zeros(3), np.cumsum((Q[1:] - Q[:-1]) - steps, axis=0)])
    walked = np.concatenate([[0.0], np.cumsum(np.linalg.norm(P[1:] - P[:-1], axis=1))])  # path length, m
    rows = []
    for d in deltas_s:
        j = np.searchsorted(st, st + d)
        ok = np.flatnonzero(j < len(st))
        if len(ok) < 5:
            continue
        w = so3_log_batch(R_err[j[ok]] @ np.transpose(R_err[ok], (0, 2, 1)))
        e = c[j[ok]] - c[ok]
        dist = walked[j[ok]] - walked[ok]
        rows.append(
            (
                float(np.mean(st[j[ok]] - st[ok])),
                float(np.mean(dist)),
                math.degrees(1.0) ** 2 * float(np.mean(w[:, 2] ** 2)),
                math.degrees(1.0) ** 2 * float(np.mean(w[:, :2] ** 2)),
                float(np.mean(e[:, :2] ** 2)),
                float(np.mean(e[:, 2] ** 2)),
            )
        )
    if len(rows) < 2:
        raise ValueError("trajectories too short to fit a drift profile")
    a = np.array(rows)
    yj, yq = _linfit(a[:, 0], a[:, 2])
    tj, tq = _linfit(a[:, 0], a[:, 3])
    hj, hq = _linfit(a[:, 1], a[:, 4])
    vj, vq = _linfit(a[:, 1], a[:, 5])
    return DriftProfile(yq, yj, tq, tj, hq, vq, math.sqrt((2 * hj**2 + vj**2) / 3), source)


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


def random_heading(rng: np.random.Generator) -> np.ndarray:
    """A rotation about the up axis by a uniformly random angle."""
    return so3_exp(UP * rng.uniform(-math.pi, math.pi))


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
    lie_prob: float = 1.0  # malicious: the share of answers displaced (the rest are honest)
    metric_scale: bool = True
    up: np.ndarray | None = None  # the map's up axis in map coordinates, when gravity-aligned

    def answer(self, rng: np.random.Generator, world_pose: np.ndarray, room: int | None):
        """(camera-to-map pose, claimed confidence), or None when out of coverage."""
        if room is None or (self.rooms is not None and room not in self.rooms):
            return None
        T = _perturb(rng, world_pose, self.sigma_t, math.radians(self.sigma_r_deg))
        if self.shift_m is not None and (self.lie_prob >= 1.0 or rng.random() < self.lie_prob):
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
    maps: Literal["random", "gravity"] = "random"
    services: dict[str, ServiceModel] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.maps not in ("random", "gravity"):
            raise ValueError(f"maps must be 'random' or 'gravity', got {self.maps!r}")
        up = UP.copy() if self.maps == "gravity" else None

        def rot() -> np.ndarray:
            return random_heading(self.rng) if up is not None else random_rotation(self.rng)

        for i in range(self.n_rooms):
            frame = Sim3(rot(), self.centre(i) + self.rng.uniform(-1, 1, size=3))
            self.services[f"room-{i}"] = ServiceModel(
                f"room-{i}", frame, {i}, self.vps_sigma_t, self.vps_sigma_r_deg, (0.7, 0.95), up=up
            )
        self.services["low-quality"] = ServiceModel(
            "low-quality", Sim3(rot(), self.rng.uniform(-5, 5, size=3)), None, 0.3, 4.0, (0.3, 0.5), up=up
        )
        self.services["malicious"] = ServiceModel(
            "malicious",
            Sim3(rot(), self.rng.uniform(-5, 5, size=3)),
            None,
            self.vps_sigma_t,
            self.vps_sigma_r_deg,
            (0.95, 0.99),
            shift_m=(0.5, 2.0),
            up=up,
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
        """VIO poses (camera-to-VIO) of the same frames, ``dt`` seconds apart.

        The VIO frame is gravity-aligned (z up, :data:`UP`) with a random heading and its origin
        at the first camera position. The orientation error follows the drift profile's heading
        and tilt random walks in time; VIO integrates each step of motion in that drifting
        orientation and adds the profile's position random walk per metre walked; per-pose
        jitter on top.
        """
        d = self.drift
        rng = self.rng
        V = Sim3(random_heading(rng), np.zeros(3))
        V = Sim3(V.R, -V.R @ world_poses[0][:3, 3])  # world -> VIO
        rot_rate = np.radians([d.tilt_rate_deg_per_sqrt_s, d.tilt_rate_deg_per_sqrt_s, d.yaw_rate_deg_per_sqrt_s])
        rot_jit = np.radians([d.tilt_jitter_deg, d.tilt_jitter_deg, d.yaw_jitter_deg])
        pos_rate = np.array([d.horiz_rate_m_per_sqrt_m, d.horiz_rate_m_per_sqrt_m, d.vert_rate_m_per_sqrt_m])
        w, p = np.zeros(3), np.zeros(3)
        out = []
        for k, T in enumerate(world_poses):
            if k > 0:
                step = T[:3, 3] - world_poses[k - 1][:3, 3]
                w = w + rng.normal(size=3) * rot_rate * math.sqrt(dt)
                p = p + so3_exp(w) @ step + rng.normal(size=3) * pos_rate * math.sqrt(float(np.linalg.norm(step)))
            else:
                p = T[:3, 3].copy()
            est = np.eye(4)
            est[:3, :3] = so3_exp(w + rng.normal(size=3) * rot_jit) @ T[:3, :3]
            est[:3, 3] = p + rng.normal(scale=d.trans_jitter_m, size=3)
            out.append(V.apply_pose(est))
        return out
