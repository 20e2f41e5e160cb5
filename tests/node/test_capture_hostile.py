"""Bad captures, as an attacker (or a broken export) would bring them: one clear error naming
what is wrong, and nothing half-written (no map, no extracted files left behind)."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from openflame.node.captures import CaptureError, open_capture
from openflame.node.captures.safezip import extract

from . import capture_apps as ca

needs_hevc = pytest.mark.skipif(not ca.have_hevc_encoder(), reason="ffmpeg with libx265 (deploy/dev-setup.sh)")


@pytest.fixture(scope="module")
def shots():
    return ca.shots(ca.path_poses(6))


@pytest.fixture(scope="module")
def T_ab():  # noqa: N802
    return ca.T_A_B()


def refused(path, work, match, **kw):
    with pytest.raises(CaptureError, match=match) as e:
        open_capture(path, work, **kw)
    print(f"\n{e.value}")
    return e.value


# ------------------------------------------------------------------ zips


def _zip(path, members: dict[str, bytes], symlink: str | None = None):
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for n, data in members.items():
            z.writestr(n, data)
        if symlink:
            info = zipfile.ZipInfo(symlink)
            info.external_attr = (0o120777 << 16) | 0
            z.writestr(info, "/etc/passwd")
    return path


@pytest.mark.parametrize("name", ["../evil.txt", "rgbd/../../evil.txt", "/abs/evil.txt", "C:/evil.txt", "a\\..\\..\\e"])
def test_zip_member_outside_the_capture_is_refused(tmp_path, name):
    z = _zip(tmp_path / "x.r3d", {"metadata": b"{}", name: b"pwned"})
    refused(z, tmp_path / "work", "outside the capture")
    assert not (tmp_path / "evil.txt").exists() and not (tmp_path / "work" / "capture").exists()
    assert not any(p.name == "evil.txt" for p in tmp_path.rglob("*"))


def test_zip_symlink_is_refused(tmp_path):
    z = _zip(tmp_path / "x.zip", {"a.txt": b"a"}, symlink="keyframes/link")
    refused(z, tmp_path / "work", "symbolic link")
    assert not (tmp_path / "work" / "capture").exists()


def test_compression_bomb_is_refused(tmp_path):
    z = _zip(tmp_path / "bomb.zip", {"metadata": b"\x00" * (50 << 20)})  # 50 MB of zeros: ~50 kB
    assert z.stat().st_size < 200_000
    refused(z, tmp_path / "work", "compression bomb")
    assert not (tmp_path / "work" / "capture").exists()


def test_zip_over_the_size_bound_is_refused_before_writing(tmp_path):
    rng = np.random.default_rng(0)
    z = _zip(tmp_path / "big.zip", {f"f{i}": rng.bytes(100_000) for i in range(5)})
    refused(z, tmp_path / "work", "more than the 300000 allowed", zip_limits={"max_bytes": 300_000})
    refused(z, tmp_path / "work", "members, more than", zip_limits={"max_members": 3})
    assert not (tmp_path / "work" / "capture").exists()


def test_truncated_zip_leaves_nothing(tmp_path, shots, T_ab):
    z = ca.write_r3d(tmp_path / "scan.r3d", shots, T_ab)
    data = z.read_bytes()
    cut = tmp_path / "cut.r3d"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(CaptureError):
        open_capture(cut, tmp_path / "work")
    assert not (tmp_path / "work" / "capture").exists()
    assert not [p for p in (tmp_path / "work").glob(".capture.tmp*")] if (tmp_path / "work").exists() else True


def test_not_a_zip_and_unknown_formats(tmp_path):
    (tmp_path / "x.r3d").write_bytes(b"not a zip at all")
    refused(tmp_path / "x.r3d", tmp_path / "work", "not a zip")
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder" / "photo.txt").write_text("hello")
    refused(tmp_path / "folder", tmp_path / "work", "not a capture this node reads")
    refused(tmp_path / "nothing", tmp_path / "work", "no such file")
    refused(tmp_path / "folder", tmp_path / "work", "unknown capture format", fmt="realitycapture")


def test_an_extracted_zip_is_reused(tmp_path, shots, T_ab):
    z = ca.write_r3d(tmp_path / "scan.r3d", shots, T_ab)
    d = extract(z, tmp_path / "out")
    marker = d / "metadata"
    t = marker.stat().st_mtime_ns
    assert extract(z, tmp_path / "out") == d and marker.stat().st_mtime_ns == t


# ------------------------------------------------------------------ Polycam


def test_polycam_missing_and_extra_files(tmp_path, shots, T_ab):
    root = tmp_path / "p"
    ca.write_polycam(root, shots, T_ab)
    img = sorted((root / "keyframes" / "corrected_images").iterdir())[2]
    img.rename(tmp_path / "away.jpg")
    refused(root, tmp_path / "w", "cameras have no image")
    (tmp_path / "away.jpg").rename(img)
    (root / "keyframes" / "corrected_images" / "999.jpg").write_bytes(img.read_bytes())
    refused(root, tmp_path / "w", "images have no camera file")


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        ({"t_03": float("nan")}, "not finite"),
        ({"t_00": 2.0}, "not a rotation"),
        ({"fx": -3.0}, "focal length"),
        ({"width": 330}, "the image is 320 x 240 but its camera says 330 x 240"),
        ({"width": 100}, "principal point .* outside the 100 x 240 image"),
        ({"t_12": "x"}, "not numbers"),
    ],
)
def test_polycam_bad_camera_values(tmp_path, shots, T_ab, edit, match):
    root = tmp_path / "p"
    ca.write_polycam(root, shots, T_ab)
    cam = sorted((root / "keyframes" / "corrected_cameras").iterdir())[1]
    j = json.loads(cam.read_text())
    j.update(edit)
    cam.write_text(json.dumps(j))
    refused(root, tmp_path / "w", match)


def test_polycam_missing_key_and_not_json(tmp_path, shots, T_ab):
    root = tmp_path / "p"
    ca.write_polycam(root, shots, T_ab)
    cam = sorted((root / "keyframes" / "corrected_cameras").iterdir())[0]
    j = json.loads(cam.read_text())
    del j["t_13"]
    cam.write_text(json.dumps(j))
    refused(root, tmp_path / "w", "missing t_13")
    cam.write_text("{not json")
    refused(root, tmp_path / "w", "not JSON")


# ------------------------------------------------------------------ Record3D


def test_record3d_counts_and_quaternions(tmp_path, shots, T_ab):
    root = ca.write_record3d_folder(tmp_path / "r", shots, T_ab)
    meta = json.loads((root / "metadata.json").read_text())
    good = json.dumps(meta)
    meta["poses"] = meta["poses"][:-1]
    (root / "metadata.json").write_text(json.dumps(meta))
    refused(root, tmp_path / "w", "6 images but 5 poses")
    meta = json.loads(good)
    meta["poses"][3][:4] = [0.5, 0.0, 0.0, 0.5]  # length 0.707
    (root / "metadata.json").write_text(json.dumps(meta))
    refused(root, tmp_path / "w", "pose 3: quaternion of length 0.707107, not a unit quaternion")
    meta = json.loads(good)
    meta["poses"][2][5] = float("nan")
    (root / "metadata.json").write_text(json.dumps(meta))
    refused(root, tmp_path / "w", "pose 2: not finite")
    meta = json.loads(good)
    meta["poses"][1] = meta["poses"][1][:6]
    (root / "metadata.json").write_text(json.dumps(meta))
    refused(root, tmp_path / "w", "a pose is 7 numbers")
    (root / "metadata.json").write_text(good)
    (root / "rgb" / "4.jpg").rename(root / "rgb" / "40.jpg")
    refused(root, tmp_path / "w", "image 4.jpg is missing")


# ------------------------------------------------------------------ nerfstudio


def test_nerfstudio_file_path_outside_is_refused(tmp_path, shots, T_ab):
    root = ca.write_nerfstudio(tmp_path / "n", shots, T_ab)
    meta = json.loads((root / "transforms.json").read_text())
    meta["frames"][0]["file_path"] = "../../etc/passwd"
    (root / "transforms.json").write_text(json.dumps(meta))
    refused(root, tmp_path / "w", "points outside the capture folder")
    meta["frames"][0]["file_path"] = "images/frame_00001.png"
    meta["frames"][0]["transform_matrix"][3] = [0, 0, 1, 1]
    (root / "transforms.json").write_text(json.dumps(meta))
    refused(root, tmp_path / "w", "last row")


# ------------------------------------------------------------------ Stray Scanner


@needs_hevc
def test_stray_truncated_video_and_count_mismatch(tmp_path, shots, T_ab):
    root = ca.write_stray(tmp_path / "s", shots, T_ab)
    rows = (root / "odometry.csv").read_text().splitlines()
    (root / "odometry.csv").write_text("\n".join(rows[:-2]) + "\n")
    refused(root, tmp_path / "w", "6 frames but odometry.csv has only 4 poses")
    extra = [*rows, rows[-1].replace(", 000005,", ", 000006,")]
    (root / "odometry.csv").write_text("\n".join(extra) + "\n")
    refused(root, tmp_path / "w", "6 frames decoded but odometry.csv has 7")
    (root / "odometry.csv").write_text("\n".join(rows) + "\n")
    data = (root / "rgb.mp4").read_bytes()
    (root / "rgb.mp4").write_bytes(data[: len(data) * 2 // 3])
    e = refused(root, tmp_path / "w", "rgb.mp4")
    assert "truncated" in str(e) or "cannot open" in str(e) or "can open" in str(e)
    assert not (tmp_path / "w" / "stray_frames").exists()


@needs_hevc
def test_stray_bad_rows(tmp_path, shots, T_ab):
    root = ca.write_stray(tmp_path / "s", shots, T_ab)
    rows = (root / "odometry.csv").read_text().splitlines()
    bad = list(rows)
    parts = bad[3].split(", ")
    parts[5] = "nan"
    bad[3] = ", ".join(parts)
    (root / "odometry.csv").write_text("\n".join(bad) + "\n")
    refused(root, tmp_path / "w", "line 4: not finite")
    bad = list(rows)
    parts = bad[2].split(", ")
    parts[8] = "2.0"
    bad[2] = ", ".join(parts)
    (root / "odometry.csv").write_text("\n".join(bad) + "\n")
    refused(root, tmp_path / "w", "line 3: quaternion of length")
    (root / "odometry.csv").write_text("time, x\n1, 2\n")
    refused(root, tmp_path / "w", "lacks timestamp, frame, y")
    (root / "odometry.csv").write_text("\n".join(rows) + "\n")
    (root / "camera_matrix.csv").write_text("1, 2\n3, 4\n")
    refused(root, tmp_path / "w", "not a 3x3 camera matrix")
    (root / "camera_matrix.csv").unlink()
    refused(root, tmp_path / "w", "no camera_matrix.csv")


# ------------------------------------------------------------------ the command


def test_cli_bad_capture_one_line_and_no_map(tmp_path):
    (tmp_path / "evil.zip").write_bytes(_zip(tmp_path / "e.zip", {"../x": b"1"}).read_bytes())
    cmd = [sys.executable, "-m", "openflame.cli", "node", "build", str(tmp_path / "map")]
    r = subprocess.run(
        [*cmd, "--capture", str(tmp_path / "evil.zip")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2, r.stderr
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("openflame node build: ") and "outside the capture" in lines[0]
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "map").exists()
    assert not any(p.name.startswith(".map.tmp") for p in tmp_path.iterdir())


def test_cli_builds_a_polycam_zip_and_a_forced_wrong_format_is_refused(tmp_path, shots, T_ab):
    """The path of docs/node-guide.md: Polycam's raw-data zip (one top folder) to a map bundle."""
    ca.write_polycam(tmp_path / "scan" / "capture-2026", shots, T_ab)
    z = tmp_path / "scan.zip"
    with zipfile.ZipFile(z, "w", zipfile.ZIP_DEFLATED) as out:
        for p in sorted((tmp_path / "scan").rglob("*")):
            if p.is_file():
                out.write(p, p.relative_to(tmp_path / "scan").as_posix())
    cmd = [sys.executable, "-m", "openflame.cli", "node", "build", str(tmp_path / "lab"), "--capture", str(z)]
    r = subprocess.run([*cmd, "--capture-format", "record3d"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "not a Record3D capture" in r.stderr and not (tmp_path / "lab").exists()
    r = subprocess.run([*cmd, "--json"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    meta = json.loads(r.stdout)
    assert meta["source"] == "posed" and meta["metric_scale"] and meta["num_images"] == len(shots)
    assert meta["up"] == {"x": 0.0, "y": 1.0, "z": 0.0}
    assert any(n.startswith("Polycam: 6 keyframes, corrected poses") for n in meta["notes"])
