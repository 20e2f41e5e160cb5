"""Importing a long phone capture: a 2-minute, 60 fps Stray Scanner recording (7,200 frames,
generated) and the same walk at half its length, side by side.

The capture is the testbed building's lab walked round at 0.5 m/s for ``--seconds`` seconds
(eight loops in two minutes), written as Stray Scanner writes it: ``rgb.mp4`` (HEVC through
ffmpeg's libx265 when installed, else OpenCV's mp4v), ``odometry.csv`` (one line per frame),
``camera_matrix.csv``. Frames are rendered at ``--width`` px every ``--render-every`` frames and
held in between (the decode and the selection see every frame; rendering all 7,200 would take
the bench's time).

Measured, each in a fresh process (peak resident memory from ``getrusage``):

- ``posed``: ``open_capture`` as ``openflame node build --capture`` runs it: odometry parsed,
  frames thinned by motion (0.15 m / 10 degrees, at most ``--max-frames``), the video decoded as
  a stream, the kept frames written as JPEG;
- ``video``: ``select_frames`` as ``openflame node build --video`` runs it on the same rgb.mp4
  (sharpness and overlap, no poses).

The SfM/triangulation that follows is the map build's, not measured here. Prints one JSON
object and a ``summary:`` line. Usage: .venv/bin/python bench/capture_bench.py [--seconds 120]
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def generate(root: Path, seconds: float, fps: int, width: int, render_every: int) -> dict:
    import cv2

    from openflame.protocol.pose import matrix_to_quat
    from openflame.testbed.building import Building, camera_pose, raycast

    b = Building()
    lab = b.rooms[0]
    cx, cy = lab.centre
    w, h = width, width * 3 // 4
    f = 0.78 * w
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    quads = [(q.origin, q.a, q.b, q.texture) for q in b.quads]
    n = int(seconds * fps)
    speed, radius = 0.5, 1.2
    root.mkdir(parents=True, exist_ok=True)
    T_ab = np.eye(4)
    T_ab[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # building z-up -> ARKit y-up
    have_x265 = (
        shutil.which("ffmpeg") is not None
        and "libx265" in subprocess.run(["ffmpeg", "-hide_banner", "-encoders"], capture_output=True, text=True).stdout
    )
    if have_x265:
        cmd = ["ffmpeg", "-hide_banner", "-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt", "bgr24"]
        cmd += ["-s", f"{w}x{h}", "-r", str(fps), "-i", "-", "-c:v", "libx265", "-preset", "ultrafast"]
        cmd += ["-x265-params", "log-level=error", "-pix_fmt", "yuv420p", "-tag:v", "hvc1", str(root / "rgb.mp4")]
        enc = subprocess.Popen(cmd, stdin=subprocess.PIPE)
        write = enc.stdin.write
    else:
        vw = cv2.VideoWriter(str(root / "rgb.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))

        def write(buf: bytes) -> None:
            vw.write(np.frombuffer(buf, np.uint8).reshape(h, w, 3))

    lines = ["timestamp, frame, x, y, z, qx, qy, qz, qw"]
    img = None
    for i in range(n):
        s = speed * i / fps
        a = s / radius
        p = np.array([cx + radius * math.cos(a), cy + radius * math.sin(a), 1.5 + 0.05 * math.sin(a * 3)])
        T = camera_pose(p, a + 0.2 * math.sin(a * 2), -0.05)
        if i % render_every == 0:
            img = cv2.cvtColor(raycast(quads, T, K, (w, h)), cv2.COLOR_RGB2BGR)
        write(np.ascontiguousarray(img).tobytes())
        Ta = T_ab @ T
        qx, qy, qz, qw = matrix_to_quat(Ta[:3, :3])
        x, y, z = Ta[:3, 3]
        lines.append(f"{1000 + i / fps:.6f}, {i:06d}, {x}, {y}, {z}, {qx}, {qy}, {qz}, {qw}")
    if have_x265:
        enc.stdin.close()
        assert enc.wait() == 0
    else:
        vw.release()
    (root / "odometry.csv").write_text("\n".join(lines) + "\n")
    (root / "camera_matrix.csv").write_text("\n".join(", ".join(str(float(v)) for v in r) for r in K))
    return {"frames": n, "size": [w, h], "codec": "hevc (libx265)" if have_x265 else "mp4v", "bytes": _size(root)}


def _size(root: Path) -> int:
    return sum(p.stat().st_size for p in root.iterdir() if p.is_file())


def child(mode: str, capture: Path, work: Path, max_frames: int) -> None:
    """Run one import in this (fresh) process; print its JSON."""
    import importlib

    for m in ("openflame.node.captures.stray", "openflame.node.captures.video"):  # before the baseline
        importlib.import_module(m)

    import threading

    page_mb = resource.getpagesize() / (1 << 20)

    def rss_mb() -> float:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * page_mb

    base_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    start_rss = rss_mb()
    high = [start_rss]
    stop = threading.Event()

    def sample() -> None:  # the resident set while the import runs, every 20 ms
        while not stop.wait(0.02):
            high[0] = max(high[0], rss_mb())

    threading.Thread(target=sample, daemon=True).start()
    t0 = time.perf_counter()
    if mode == "posed":
        from openflame.node.captures import open_capture

        cap = open_capture(capture, work, "stray", max_frames=max_frames, progress=False)
        kept, total = len(cap.frames), len(cap.frames)
        note = cap.notes[0]
    else:
        from openflame.node.captures.video import select_frames

        names = select_frames(capture / "rgb.mp4", work / "video_frames", max_frames=max_frames, progress=False)
        kept, note = len(names), ""
        total = json.loads((work / "video_frames" / "selection.json").read_text())["decoded"]
    dt = time.perf_counter() - t0
    stop.set()
    high[0] = max(high[0], rss_mb())
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        json.dumps(
            {
                "mode": mode,
                "kept": kept,
                "seconds": round(dt, 2),
                "peak_rss_mb": round(peak_mb, 1),
                "after_imports_mb": round(base_mb, 1),
                "rss_before_mb": round(start_rss, 1),
                "rss_high_during_mb": round(high[0], 1),
                "decoded": total,
                "note": note,
            }
        )
    )


def run_child(mode: str, capture: Path, work: Path, max_frames: int) -> dict:
    shutil.rmtree(work, ignore_errors=True)
    r = subprocess.run(
        [sys.executable, __file__, "--child", mode, str(capture), str(work), str(max_frames)],
        capture_output=True,
        text=True,
        check=False,
    )
    if r.returncode:
        raise SystemExit(f"{mode} on {capture} failed:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        child(sys.argv[2], Path(sys.argv[3]), Path(sys.argv[4]), int(sys.argv[5]))
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--fps", type=int, default=60)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--render-every", type=int, default=15)
    ap.add_argument("--max-frames", type=int, default=400)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="capture-bench-") as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        full = generate(tmp / "full", a.seconds, a.fps, a.width, a.render_every)
        half = generate(tmp / "half", a.seconds / 2, a.fps, a.width, a.render_every)
        gen_s = time.perf_counter() - t0
        res = {}
        for mode in ("posed", "video"):
            res[mode] = {
                "half": run_child(mode, tmp / "half", tmp / f"w-{mode}-half", a.max_frames),
                "full": run_child(mode, tmp / "full", tmp / f"w-{mode}-full", a.max_frames),
            }
            h, f = res[mode]["half"], res[mode]["full"]
            res[mode]["memory_full_over_half"] = round(f["peak_rss_mb"] / h["peak_rss_mb"], 3)
            grow_h, grow_f = h["rss_high_during_mb"] - h["rss_before_mb"], f["rss_high_during_mb"] - f["rss_before_mb"]
            res[mode]["growth_mb"] = {"half": round(grow_h, 1), "full": round(grow_f, 1)}
            res[mode]["time_full_over_half"] = round(f["seconds"] / max(h["seconds"], 1e-9), 3)
    out = {
        "bench": "capture_import",
        "machine": {"cpus": __import__("os").cpu_count(), "python": platform.python_version()},
        "capture": {"full": full, "half": half, "generation_s": round(gen_s, 1)},
        **res,
    }
    print(json.dumps(out, indent=1))
    p, v = res["posed"], res["video"]
    print(
        f"summary: {full['frames']} frames ({full['codec']}, {full['size'][0]}x{full['size'][1]}): "
        f"posed import kept {p['full']['kept']} in {p['full']['seconds']} s, peak {p['full']['peak_rss_mb']} MB "
        f"(half capture {p['half']['peak_rss_mb']} MB: x{p['memory_full_over_half']}; "
        f"resident set grew {p['growth_mb']['half']} -> {p['growth_mb']['full']} MB during the import); "
        f"--video kept {v['full']['kept']} in {v['full']['seconds']} s, peak {v['full']['peak_rss_mb']} MB "
        f"(x{v['memory_full_over_half']} of the half; grew {v['growth_mb']['half']} -> {v['growth_mb']['full']} MB)"
    )


if __name__ == "__main__":
    main()
