"""The generated building rendered along a path, written exactly as each phone app writes its export.

Ground truth: ``T_B_C`` (camera-to-building, OpenCV axes) from the testbed's building (z up).
The app's world ``A`` is ARKit's: +y up (gravity), x and z wherever the session started; here
``T_A_B`` is a turn of the building's z-up onto y-up, a yaw about y and an offset. Each writer
follows its app's source (docs/node-guide.md, "Captures from phone apps"); ``flip`` writes one
convention the other way, which the import must get wrong (or refuse).
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from openflame.protocol.pose import matrix_to_quat
from openflame.testbed.building import Building, camera_pose, raycast

W, H, F = 320, 240, 250.0
CX, CY = W / 2 - 1.5, H / 2 + 2.0  # not exactly the centre: a swapped cx/cy shows
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
UP_A = np.array([0.0, 1.0, 0.0])


def K() -> np.ndarray:  # noqa: N802
    return np.array([[F, 0, CX], [0, F, CY], [0, 0, 1.0]])


def T_A_B(seed: int = 5) -> np.ndarray:  # noqa: N802
    rng = np.random.default_rng(seed)
    zup_to_yup = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], float)  # (x, y, z)_B -> (x, z, -y)
    yaw = rng.uniform(-math.pi, math.pi)
    c, s = math.cos(yaw), math.sin(yaw)
    R_yaw = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    T = np.eye(4)
    T[:3, :3] = R_yaw @ zup_to_yup
    T[:3, 3] = rng.uniform(-3, 3, 3)
    return T


@dataclass
class Shot:
    T_B_C: np.ndarray
    image: np.ndarray  # RGB

    def T_A_C(self, T_ab: np.ndarray) -> np.ndarray:  # noqa: N802
        return T_ab @ self.T_B_C


def path_poses(
    n: int, radius: float = 1.2, phase: float = 0.0, seed: int = 1, jitter: float = 1.0, arc: float = 2 * math.pi
) -> list[np.ndarray]:
    """A walk round the lab, 1.2 m from its centre, looking outward at its walls."""
    rng = np.random.default_rng(seed)
    b = Building()
    lab = b.rooms[0]
    cx, cy = lab.centre
    out = []
    for i in range(n):
        a = arc * (i + phase) / n
        z = 1.5 + jitter * rng.uniform(-0.1, 0.1)
        p = np.array([cx + radius * math.cos(a), cy + radius * math.sin(a), z])
        out.append(camera_pose(p, a + jitter * rng.uniform(-0.15, 0.15), jitter * rng.uniform(-0.12, 0.08) - 0.02))
    return out


_BUILDING: Building | None = None


def render(T_B_C: np.ndarray) -> np.ndarray:
    global _BUILDING
    if _BUILDING is None:
        _BUILDING = Building()
    quads = [(q.origin, q.a, q.b, q.texture) for q in _BUILDING.quads]
    return raycast(quads, T_B_C, K(), (W, H))


def shots(poses: list[np.ndarray]) -> list[Shot]:
    return [Shot(T, render(T)) for T in poses]


def _jpg(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])


# ------------------------------------------------------------------ Polycam raw data


def write_polycam(root: Path, shots_: list[Shot], T_ab: np.ndarray, flip: str | None = None, drift: bool = True):
    """``keyframes/{images,cameras}`` (ARKit poses, here with drift) and ``corrected_*`` (the
    optimised poses: the truth). ``flip='opencv_axes'`` writes OpenCV camera axes."""
    rng = np.random.default_rng(3)
    for k, s in enumerate(shots_):
        ts = 1442008525605 + 250_000 * k  # microseconds, the file names
        T = s.T_A_C(T_ab)
        T_app = T if flip == "opencv_axes" else T @ GL_TO_CV
        for corrected in (True, False):
            Tw = T_app.copy()
            if not corrected and drift:
                Tw[:3, 3] += rng.normal(0, 0.05, 3)
            sub = ("corrected_" if corrected else "") + "%s"
            _jpg(root / "keyframes" / (sub % "images") / f"{ts}.jpg", s.image)
            j = {"blur_score": 150.0 + k, "cx": CX, "cy": CY, "fx": F, "fy": F, "height": H, "width": W}
            j |= {f"t_{i}{c}": float(Tw[i, c]) for i in range(3) for c in range(4)}
            j["timestamp"] = ts
            (root / "keyframes" / (sub % "cameras")).mkdir(parents=True, exist_ok=True)
            (root / "keyframes" / (sub % "cameras") / f"{ts}.json").write_text(json.dumps(j, indent=2))
    (root / "mesh_info.json").write_text(json.dumps({"alignmentTransform": np.eye(4).ravel().tolist()}))


# ------------------------------------------------------------------ Record3D


def record3d_metadata(shots_: list[Shot], T_ab: np.ndarray, flip: str | None = None) -> dict:
    Kc = K().T.ravel() if flip != "row_major_k" else K().ravel()  # column-major, as Record3D
    poses = []
    for s in shots_:
        T = s.T_A_C(T_ab) @ GL_TO_CV
        qx, qy, qz, qw = matrix_to_quat(T[:3, :3])
        q = [qw, qx, qy, qz] if flip == "wxyz" else [qx, qy, qz, qw]
        poses.append([*map(float, q), *map(float, T[:3, 3])])
    return {
        "w": W,
        "h": H,
        "K": [float(v) for v in Kc],
        "poses": poses,
        "fps": 60,
        "dw": 256,
        "dh": 192,
        "initPose": [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
        "frameTimestamps": [i / 60 for i in range(len(shots_))],
        "cameraType": 1,
    }


def write_record3d_folder(root: Path, shots_, T_ab, flip=None) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / "metadata.json").write_text(json.dumps(record3d_metadata(shots_, T_ab, flip)))
    for i, s in enumerate(shots_):
        _jpg(root / "rgb" / f"{i}.jpg", s.image)
    return root


def write_r3d(path: Path, shots_, T_ab, flip=None) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("metadata", json.dumps(record3d_metadata(shots_, T_ab, flip)))
        for i, s in enumerate(shots_):
            _ok, buf = cv2.imencode(".jpg", cv2.cvtColor(s.image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
            z.writestr(f"rgbd/{i}.jpg", buf.tobytes())
            z.writestr(f"rgbd/{i}.depth", b"\x00" * 16)  # LZFSE depth: not read
    return path


# ------------------------------------------------------------------ nerfstudio


def colmap_applied_transform() -> np.ndarray:
    """What nerfstudio's colmap_utils.colmap_to_json writes: rows (0, 2, 1) of I, row 2 negated."""
    A = np.eye(4)[:3][[0, 2, 1]]
    A[2] *= -1
    return A


def write_nerfstudio(root: Path, shots_, T_ab, flip: str | None = None) -> Path:
    A = np.eye(4)
    A[:3] = colmap_applied_transform()
    frames = []
    for i, s in enumerate(shots_):
        name = f"images/frame_{i + 1:05d}.png"
        (root / "images").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / name), cv2.cvtColor(s.image, cv2.COLOR_RGB2BGR))
        T = s.T_A_C(T_ab)
        c2w = A @ (T if flip == "opencv_axes" else T @ GL_TO_CV)
        frames.append({"file_path": name, "transform_matrix": c2w.tolist(), "colmap_im_id": i + 1})
    meta = {
        "w": W,
        "h": H,
        "fl_x": F,
        "fl_y": F,
        "cx": CX,
        "cy": CY,
        "k1": 0.0,
        "k2": 0.0,
        "p1": 0.0,
        "p2": 0.0,
        "camera_model": "OPENCV",
        "frames": frames,
        "applied_transform": A[:3].tolist(),
    }
    (root / "transforms.json").write_text(json.dumps(meta, indent=4))
    return root


# ------------------------------------------------------------------ Stray Scanner


def have_hevc_encoder() -> bool:
    if not shutil.which("ffmpeg"):
        return False
    r = subprocess.run(["ffmpeg", "-hide_banner", "-encoders"], capture_output=True, text=True)
    return "libx265" in r.stdout


def write_video(path: Path, frames_rgb, fps: int = 60, codec: str = "hevc", rotate: int | None = None) -> None:
    """``codec='hevc'``: ffmpeg's libx265 (tag hvc1, as AVFoundation writes it), optionally with a
    display rotation (older Stray Scanner versions: a 90 degree track transform). ``'mp4v'``:
    OpenCV's own writer (MPEG-4 part 2: the only codec it encodes here)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if codec == "mp4v":
        w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (W, H))
        for f in frames_rgb:
            w.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
        w.release()
        return
    cmd = ["ffmpeg", "-hide_banner", "-loglevel", "error", "-y"]
    cmd += ["-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{W}x{H}", "-r", str(fps), "-i", "-"]
    cmd += ["-c:v", "libx265", "-x265-params", "log-level=error:crf=18", "-pix_fmt", "yuv420p", "-tag:v", "hvc1"]
    if rotate is not None:  # the track's display matrix (ffmpeg 5.1's mp4 muxer: the rotate tag)
        cmd += ["-metadata:s:v:0", f"rotate={rotate}"]
    cmd += [str(path)]
    p = subprocess.Popen(cmd, stdin=subprocess.PIPE)
    assert p.stdin is not None
    for f in frames_rgb:
        p.stdin.write(np.ascontiguousarray(f).tobytes())
    p.stdin.close()
    assert p.wait() == 0, "ffmpeg failed"


def stray_rows(shots_, T_ab, flip: str | None = None, t0: float = 43165.2) -> list[str]:
    """odometry.csv as OdometryEncoder.swift writes it: ``q = q_WA * q_AC`` (OpenCV camera axes);
    ``flip='arkit_axes'`` writes ARKit's own quaternion (OpenGL axes) instead."""
    lines = ["timestamp, frame, x, y, z, qx, qy, qz, qw"]
    for i, s in enumerate(shots_):
        T = s.T_A_C(T_ab)
        R = T[:3, :3] @ GL_TO_CV[:3, :3] if flip == "arkit_axes" else T[:3, :3]
        qx, qy, qz, qw = matrix_to_quat(R)
        x, y, z = T[:3, 3]
        lines.append(f"{t0 + i / 60:.6f}, {i:06d}, {x}, {y}, {z}, {qx}, {qy}, {qz}, {qw}")
    return lines


def write_stray(root: Path, shots_, T_ab, flip=None, codec: str = "hevc", rotate: int | None = None) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    write_video(root / "rgb.mp4", [s.image for s in shots_], codec=codec, rotate=rotate)
    (root / "odometry.csv").write_text("\n".join(stray_rows(shots_, T_ab, flip)) + "\n")
    Km = K()
    (root / "camera_matrix.csv").write_text("\n".join(", ".join(str(float(v)) for v in row) for row in Km))
    (root / "imu.csv").write_text("timestamp, a_x, a_y, a_z, alpha_x, alpha_y, alpha_z\n")
    return root


def set_track_rotation(path: Path, degrees: int = 90) -> None:
    """Write a rotation into the mp4's video track header (``tkhd``'s display matrix), as
    AVFoundation does for ``input.transform = CGAffineTransform(rotationAngle: .pi/2)``."""
    import struct

    data = bytearray(path.read_bytes())
    i = data.find(b"tkhd")
    assert i > 0, "no tkhd box"
    version = data[i + 4]
    off = i + 4 + 4 + (32 if version == 1 else 20) + 8 + 8  # fields before the matrix
    one, w_ = 0x10000, 0x40000000
    c, s = {0: (1, 0), 90: (0, 1), 180: (-1, 0), 270: (0, -1)}[degrees]
    m = [c * one, s * one, 0, -s * one, c * one, 0, 0, 0, w_]
    data[off : off + 36] = struct.pack(">9i", *m)
    path.write_bytes(bytes(data))
