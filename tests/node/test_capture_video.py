"""``openflame node build --video``: frames chosen by sharpness and overlap from a streamed decode,
resumable, then SfM; a video of the generated building walked round (OpenCV's own mp4v writer:
the codec it can encode here)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from openflame.node.build import build_from_video
from openflame.node.bundle import MapBundle
from openflame.node.captures.video import select_frames, sharpness

from . import capture_apps as ca

N = 48
BLURRED = set(range(8, 48, 3))  # every third frame from 8 on is motion-blurred


def motion_blur(rgb: np.ndarray, k: int = 15) -> np.ndarray:
    kernel = np.zeros((k, k), np.float32)
    kernel[k // 2] = 1.0 / k
    return cv2.filter2D(rgb, -1, kernel)


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    root = tmp_path_factory.mktemp("video")
    shots = ca.shots(ca.path_poses(N, seed=4, jitter=0.1, arc=math.pi))  # 3.75 degrees a frame
    frames = [motion_blur(s.image) if i in BLURRED else s.image for i, s in enumerate(shots)]
    ca.write_video(root / "walk.mp4", frames, fps=30, codec="mp4v")
    return root / "walk.mp4", frames


def test_selection_skips_blurred_frames_and_keeps_overlap(video, tmp_path):
    path, frames = video
    g = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames]
    assert min(sharpness(g[i]) for i in range(N) if i not in BLURRED) > 2 * max(sharpness(g[i]) for i in BLURRED)
    names = select_frames(path, tmp_path / "sel", progress=False)
    idx = [int(n.split(".")[0]) for n in names]
    print(f"\nkept {len(idx)} of {N}: {idx}")
    assert idx == sorted(idx) and 6 <= len(idx) < N // 2
    assert not set(idx) & BLURRED
    # Consecutive kept frames overlap: at most 10 frames (37.5 degrees of a 65 degree view) apart.
    assert max(np.diff(idx)) <= 10


def test_selection_is_capped_and_resumable(video, tmp_path):
    path, _ = video
    names = select_frames(path, tmp_path / "sel", max_frames=5, progress=False)
    assert len(names) == 5
    sel = tmp_path / "sel" / "selection.json"
    t = sel.stat().st_mtime_ns
    assert select_frames(path, tmp_path / "sel", max_frames=5, progress=False) == names
    assert sel.stat().st_mtime_ns == t  # reused, not decoded again
    (tmp_path / "sel" / names[0]).unlink()  # a frame lost: decoded again
    assert select_frames(path, tmp_path / "sel", max_frames=5, progress=False) == names
    assert sel.stat().st_mtime_ns != t


def test_truncated_video_is_one_clear_error(video, tmp_path):
    from openflame.node.captures import CaptureError

    path, _ = video
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(path.read_bytes()[:2000])
    with pytest.raises(CaptureError, match=r"cut\.mp4"):
        select_frames(cut, tmp_path / "sel", progress=False)
    assert not (tmp_path / "sel").exists()


def test_map_from_video(video, tmp_path):
    path, _ = video
    out = build_from_video(tmp_path / "map", path, "sift", work_dir=tmp_path / "work")
    b = MapBundle(out)
    kept = len(list((tmp_path / "work" / "video_frames").glob("*.jpg")))
    print(f"\nvideo map: {b.meta.num_images} of {kept} kept frames registered; {b.meta.notes}")
    assert b.meta.source == "sfm" and not b.meta.metric_scale
    # 14 of 19 here: the focal length starts 54 % off (no EXIF, no container intrinsics).
    assert b.meta.num_images >= max(10, 0.6 * kept)


def test_container_focal_length_starts_the_map(video, tmp_path):
    """The 35 mm equivalent focal length in the container's QuickTime metadata (written here by
    ffmpeg's mp4 muxer with use_metadata_tags, the key iPhones write) is the starting focal."""
    import shutil
    import subprocess

    from openflame.node.captures.mp4meta import focal_35mm

    if not shutil.which("ffmpeg"):
        pytest.skip("ffmpeg (deploy/dev-setup.sh)")
    path, _ = video
    f35 = ca.F / ca.W * 36.0  # the renderer's focal length as a 35 mm equivalent: 28.125
    tagged = tmp_path / "tagged.mp4"
    tag = f"com.apple.quicktime.camera.focal_length.35mm_equivalent={f35}"
    cmd = ["ffmpeg", "-hide_banner", "-loglevel", "error", "-y", "-i", str(path), "-c", "copy"]
    subprocess.run(
        [*cmd, "-movflags", "use_metadata_tags", "-metadata", tag, str(tagged)],
        check=True,
    )
    assert focal_35mm(tagged) == pytest.approx(f35) and focal_35mm(path) is None
    b = MapBundle(build_from_video(tmp_path / "map", tagged, "sift", work_dir=tmp_path / "work"))
    kept = len(list((tmp_path / "work" / "video_frames").glob("*.jpg")))
    print(f"\nvideo map with the container's focal: {b.meta.num_images} of {kept}; {b.meta.notes}")
    assert any("from the container's" in n for n in b.meta.notes)
    # 19 of 19 here (14 of 19 from the 1.2 x long side guess: test_map_from_video).
    assert b.meta.num_images >= 0.9 * kept
