"""Video frames as a stream: decoded one at a time (memory does not grow with the video's length),
with the stored pixels' orientation (a rotation tag is not applied: the apps' intrinsics are for
the stored frames), and progress on stderr.

:func:`select_frames` picks the frames of an unposed video worth mapping (``openflame node build
--video``): sharp ones, one each time the view has moved on so far that the overlap with the last
kept frame falls below ``min_overlap``.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from . import CaptureError


class Progress:
    """A one-line progress bar on stderr (a line every 10 % when stderr is not a terminal)."""

    def __init__(self, what: str, total: int | None, stream=None) -> None:
        self.what, self.total, self.stream = what, total or None, stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.t0, self._last = time.monotonic(), -1

    def update(self, n: int, extra: str = "") -> None:
        if self.total:
            pct = min(100, int(100 * n / self.total))
            step = pct if self.tty else pct // 10 * 10
            if step == self._last:
                return
            self._last = step
            bar = "#" * (pct // 5) + "." * (20 - pct // 5)
            line = f"{self.what} [{bar}] {n}/{self.total} {extra}"
        else:
            if n % 500:
                return
            line = f"{self.what}: {n} {extra}"
        self.stream.write(("\r" + line) if self.tty else line + "\n")
        self.stream.flush()

    def done(self, n: int, extra: str = "") -> None:
        dt = time.monotonic() - self.t0
        line = f"{self.what}: {n} in {dt:.1f} s {extra}"
        self.stream.write(("\r" + line + "\n") if self.tty else line + "\n")
        self.stream.flush()


def open_video(path: Path) -> tuple[cv2.VideoCapture, int]:
    """An opened capture of ``path`` (stored orientation) and its frame count from the container (0 if unknown)."""
    if not Path(path).is_file():
        raise CaptureError(f"{path}: no such video")
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    if not cap.isOpened():
        raise CaptureError(f"{path}: not a video OpenCV's FFmpeg can open")
    cap.set(cv2.CAP_PROP_ORIENTATION_AUTO, 0)
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    return cap, max(n, 0)


def frames(path: Path, progress: str | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """(index, BGR frame) for every frame of ``path``, decoded one at a time."""
    cap, total = open_video(path)
    bar = Progress(progress, total) if progress else None
    i = 0
    try:
        while True:
            ok, img = cap.read()
            if not ok:
                break
            yield i, img
            i += 1
            if bar:
                bar.update(i)
    finally:
        cap.release()
        if bar:
            bar.done(i, "frames decoded")


def sharpness(gray: np.ndarray) -> float:
    """Variance of the Laplacian (higher is sharper)."""
    return float(cv2.Laplacian(gray, cv2.CV_32F).var())


def _small_gray(bgr: np.ndarray, width: int = 320) -> np.ndarray:
    g = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    if g.shape[1] > width:
        g = cv2.resize(g, (width, round(g.shape[0] * width / g.shape[1])), interpolation=cv2.INTER_AREA)
    return g


_ORB = None


def _features(gray: np.ndarray):
    global _ORB
    if _ORB is None:
        _ORB = cv2.ORB_create(600)
    return _ORB.detectAndCompute(gray, None)


def _overlap(ref, gray: np.ndarray) -> float:
    """Share of the reference frame's ORB features found again in ``gray`` (ratio-tested matches
    that agree with one epipolar geometry, RANSAC): the overlap of the two views. Descriptors,
    not optical flow: a fast turn moves the view by tens of pixels between frames."""
    k0, d0 = ref
    if d0 is None or len(k0) < 8:
        return 0.0
    k1, d1 = _features(gray)
    if d1 is None or len(k1) < 8:
        return 0.0
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(d0, d1, k=2)
    m = [p[0] for p in pairs if len(p) == 2 and p[0].distance < 0.8 * p[1].distance]
    if len(m) < 8:
        return 0.0
    p0 = np.float32([k0[a.queryIdx].pt for a in m])
    p1 = np.float32([k1[a.trainIdx].pt for a in m])
    _, mask = cv2.findFundamentalMat(p0, p1, cv2.FM_RANSAC, 2.0, 0.999)
    return min(1.0, np.count_nonzero(mask) / len(k0)) if mask is not None else 0.0


def select_frames(
    path: Path,
    out_dir: Path,
    *,
    min_overlap: float = 0.3,
    max_frames: int = 300,
    min_sharpness_ratio: float = 0.6,
    progress: bool = True,
) -> list[str]:
    """Decode ``path`` as a stream and write the kept frames to ``out_dir`` as JPEG; return their names.

    The overlap of a frame with the last kept one is the share of that frame's ORB features found
    again (ratio test, one epipolar geometry). Frames whose overlap is in [``min_overlap``,
    2 ``min_overlap``) are candidates; when the overlap falls below ``min_overlap`` the sharpest
    candidate (variance of the Laplacian) is kept and the search starts again from it. Frames
    less sharp than ``min_sharpness_ratio`` x the running median (of the last 7: the same view)
    are never kept (motion blur; after 30 in a row, one is). One candidate is held at a time: memory does
    not grow. At most ``max_frames`` are kept (evenly thinned). Resumable: a finished selection
    (``selection.json``, with the video's size and time) is reused as it is.
    """
    path, out_dir = Path(path), Path(out_dir)
    st = path.stat()
    params = {"min_overlap": min_overlap, "max_frames": max_frames, "min_sharpness_ratio": min_sharpness_ratio}
    stamp = {"video": str(path.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns, "params": params}
    sel = out_dir / "selection.json"
    if sel.is_file():
        try:
            done = json.loads(sel.read_text(encoding="utf-8"))
            if done.get("stamp") == stamp and all((out_dir / n).is_file() for n in done["names"]):
                return list(done["names"])
        except (ValueError, KeyError, TypeError):
            pass
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}.tmp"))
    try:
        kept: list[tuple[int, float]] = []
        ref = None
        best: tuple[float, int, np.ndarray, np.ndarray] | None = None  # sharpness, index, frame, gray
        recent: list[float] = []
        n = 0

        def keep(s: float, i: int, img: np.ndarray, g: np.ndarray) -> None:
            nonlocal ref
            cv2.imwrite(str(tmp / f"{i:06d}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
            kept.append((i, s))
            ref = _features(g)

        blur_run = 0  # blurred frames in a row
        for i, img in frames(path, "decoding " + path.name if progress else None):
            n = i + 1
            g = _small_gray(img)
            s = sharpness(g)
            recent = [*recent, s][-7:]
            if s < min_sharpness_ratio * float(np.median(recent)) and blur_run < 30:
                blur_run += 1  # a blurred frame is never kept, and its overlap says nothing
                continue
            blur_run = 0
            if ref is None:
                keep(s, i, img, g)
                continue
            ov = _overlap(ref, g)
            if ov >= min_overlap:
                # Candidates: the frames of the band [min_overlap, 2 min_overlap); the sharpest wins.
                if ov < 2 * min_overlap and (best is None or s > best[0]):
                    best = (s, i, img, g)
                continue
            # The view moved on: keep the sharpest candidate, then look again from it.
            if best is None:
                keep(s, i, img, g)
                continue
            keep(*best)
            best = None
            ov = _overlap(ref, g)
            if ov < min_overlap:
                keep(s, i, img, g)
            elif ov < 2 * min_overlap:
                best = (s, i, img, g)
        if best is not None:
            keep(*best)
        if n == 0:
            raise CaptureError(f"{path}: no frame could be decoded (truncated or not a video?)")
        names = [f"{i:06d}.jpg" for i, _ in kept]
        if len(names) > max_frames:
            idx = sorted(set(np.linspace(0, len(names) - 1, max_frames).round().astype(int)))
            drop = set(names) - {names[k] for k in idx}
            for d in drop:
                (tmp / d).unlink()
            names = [names[k] for k in idx]
        (tmp / "selection.json").write_text(
            json.dumps({"stamp": stamp, "names": names, "decoded": n}), encoding="utf-8"
        )
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return names


def video_size(path: Path) -> tuple[int, int]:
    cap, _ = open_video(path)
    try:
        return int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    finally:
        cap.release()
