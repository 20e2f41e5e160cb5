"""The generated building's lab as a map that lives: its scan, the lab changed, views (for the
node's update, align and geo-registration tests and bench/update_bench.py).

* ``base_map()``: the lab scanned as the demo scans it (posed capture, metric, SIFT), built once
  into the shared maps cache (under a lock) and copied by each test that changes it.
* ``changed_building()``: the same building with the lab's north wall re-papered (a new texture)
  and a new panel standing in front of its east part: the change an update must take in.
* views: photos of the changed wall for the update, queries of the changed wall and of the
  unchanged walls, all with exact ground truth in the lab map's frame (``T_M_C``).
"""

from __future__ import annotations

import copy
import fcntl
import math
import shutil
import tempfile
from pathlib import Path

import numpy as np

from openflame.protocol.geometry import rotation_angle_deg
from openflame.testbed import building as bld

#: The demo building's seed (tests/conftest.py's DEMO_SEED: the demo's maps are built from it).
DEMO_SEED = 2026

ROOM = "lab"
CONF = "sift"
SCAN_VIEWS = 18
CAMERA = ("PINHOLE", [bld.FOCAL, bld.FOCAL, bld.W / 2, bld.H / 2])
INTRINSICS = {"model": "PINHOLE", "width": bld.W, "height": bld.H, "params": list(CAMERA[1])}


def building() -> bld.Building:
    return bld.Building(DEMO_SEED)


def lab(b: bld.Building) -> bld.Room:
    return next(r for r in b.rooms if r.name == ROOM)


def _cache() -> Path:
    from openflame.testbed.federation import maps_cache

    return maps_cache(DEMO_SEED)


def scan(b: bld.Building, room: bld.Room, n: int, seed) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, image, T_M_C) of a scan of ``room`` in ``b`` (poses in the room map's frame)."""
    rng = np.random.default_rng(seed)
    out = []
    for i, T_B_C in enumerate(bld.scan_views(room, n, rng)):
        out.append((f"{room.name}-scan{i:02d}.png", b.render(T_B_C), np.linalg.inv(room.T_B_M) @ T_B_C))
    return out


def base_map() -> Path:
    """The lab's map (version 1), built once into the shared cache; never change it: copy it."""
    from openflame.node.build import build_from_kapture

    cache = _cache()
    target = cache / f"living-{ROOM}-{CONF}-{SCAN_VIEWS}"
    with open(cache / f".living-{ROOM}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if (target / "metadata.json").exists():
            return target
        b = building()
        work = Path(tempfile.mkdtemp(prefix="openflame-living-"))
        try:
            bld.write_kapture(work / "kapture", scan(b, lab(b), SCAN_VIEWS, [DEMO_SEED, 27]))
            tmp = cache / f".living-{ROOM}.partial"
            shutil.rmtree(tmp, ignore_errors=True)
            build_from_kapture(tmp, work / "kapture", CONF, work_dir=work / "work", frame_id=f"{ROOM}-scan")
            shutil.rmtree(target, ignore_errors=True)
            tmp.rename(target)
        finally:
            shutil.rmtree(work, ignore_errors=True)
    return target


def copy_map(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, symlinks=True)
    return dst


def changed_building() -> bld.Building:
    """The lab re-papered: its north wall a new texture, a new panel in front of its east part."""
    b = building()
    room = lab(b)
    c = copy.copy(b)
    c.quads = list(b.quads)
    rng = np.random.default_rng(2727)
    for k, q in enumerate(c.quads):
        north = abs(q.origin[1] - room.y1) < 1e-6 and abs(q.a[1]) < 1e-9 and q.normal[1] < -0.9
        inside = (
            room.x0 - 1e-6 <= min(q.origin[0], q.origin[0] + q.a[0])
            and max(q.origin[0], q.origin[0] + q.a[0]) <= room.x1 + 1e-6
        )
        if north and inside:
            w, h = float(np.linalg.norm(q.a)), float(np.linalg.norm(q.b))
            c.quads[k] = bld.Quad(q.origin.copy(), q.a.copy(), q.b.copy(), bld.texture(rng, w, h, "NEW"))
            break
    else:  # pragma: no cover - the building's layout changed
        raise AssertionError("the lab's north wall was not found")
    # A panel (1.6 x 1.8 m) standing 0.8 m in front of the north wall, facing south.
    x0, y = room.x1 - 3.0, room.y1 - 0.8
    o, a, bb = np.array([x0, y, 0.0]), np.array([1.6, 0.0, 0.0]), np.array([0.0, 0.0, 1.8])
    c.quads.append(bld.Quad(o, a, bb, bld.texture(rng, 1.6, 1.8, "PANEL")))
    return c


def _views(b, room, specs, prefix) -> list[tuple[str, np.ndarray, np.ndarray]]:
    out = []
    for i, (x, y, yaw, pitch) in enumerate(specs):
        T_B_C = bld.camera_pose(np.array([x, y, 1.55]), yaw, pitch)
        out.append((f"{prefix}{i:02d}.png", b.render(T_B_C), np.linalg.inv(room.T_B_M) @ T_B_C))
    return out


def update_photos(b: bld.Building) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """What the organization photographs after the change: the north half of the lab, from the
    south half, turning from the west wall over the new wall to the east wall (so the first
    photos see walls the map knows, the middle ones only the new wall and the panel)."""
    room = lab(b)
    specs = []
    rng = np.random.default_rng(2728)
    for i in range(14):
        yaw = math.pi / 2 + 0.9 * math.cos(math.pi * i / 13)  # east .. north .. west
        specs.append((rng.uniform(room.x0 + 2.0, room.x1 - 2.0), rng.uniform(room.y0 + 1.2, room.y0 + 3.2), yaw,
                      rng.uniform(-0.12, 0.08)))  # fmt: skip
    return _views(b, room, specs, "update")


def changed_queries(b: bld.Building) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Views that see (almost) only the changed wall and the panel, from between 2 and 3 m."""
    room = lab(b)
    north = math.pi / 2
    specs = [
        (room.x0 + 2.6, room.y1 - 2.6, north + 0.10, 0.02),
        (room.x0 + 4.0, room.y1 - 2.2, north - 0.05, -0.04),
        (room.x1 - 2.4, room.y1 - 2.8, north + 0.15, 0.0),
        (room.x1 - 3.3, room.y1 - 2.4, north - 0.12, 0.05),
    ]
    return _views(b, room, specs, "changed")


def unchanged_queries(b: bld.Building) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Views of the walls nobody touched: south (the door wall), west and east."""
    room = lab(b)
    cx, cy = room.centre
    specs = [(cx - 1.0, cy + 0.5, -math.pi / 2 + 0.1, 0.0), (cx + 1.2, cy, -math.pi / 2 - 0.2, -0.05),
             (cx + 0.5, cy - 0.5, math.pi - 0.1, 0.0), (cx - 0.8, cy + 0.3, 0.15, 0.03)]  # fmt: skip
    return _views(b, room, specs, "same")


def write_images(folder: Path, views) -> Path:
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    for name, img, _ in views:
        cv2.imwrite(str(folder / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return folder


def pose_errors(localizer, views) -> list[tuple[str, float, float]]:
    """(status, metres, degrees) of each view localized with its true intrinsics (inf when not ok)."""
    from openflame.protocol.localization import LocalizationRequest
    from openflame.protocol.pose import RigidPose

    out = []
    for _, img, T in views:
        r = localizer.localize(img, LocalizationRequest.model_validate({"intrinsics": INTRINSICS}))
        if r.status != "ok":
            out.append((r.status, math.inf, math.inf))
            continue
        p = RigidPose.from_wire(r.pose)
        out.append((r.status, float(np.linalg.norm(p.t - T[:3, 3])), rotation_angle_deg(p.R.T @ T[:3, :3])))
    return out


def cached_views(kind: str) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """``update``, ``changed`` or ``same`` views of the changed lab, rendered once into the shared
    cache (PNG files and their poses; the renderer is deterministic, so the cache only saves time)."""
    import json

    import cv2

    make = {"update": update_photos, "changed": changed_queries, "same": unchanged_queries}[kind]
    folder = _cache() / f"living-views-{kind}"
    with open(_cache() / f".living-views-{kind}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (folder / "poses.json").exists():
            views = make(changed_building())
            tmp = Path(tempfile.mkdtemp(dir=_cache(), prefix=f".living-views-{kind}."))
            write_images(tmp, views)
            (tmp / "poses.json").write_text(json.dumps({n: T.tolist() for n, _, T in views}))
            shutil.rmtree(folder, ignore_errors=True)
            tmp.rename(folder)
    poses = json.loads((folder / "poses.json").read_text())
    return [
        (n, cv2.cvtColor(cv2.imread(str(folder / n)), cv2.COLOR_BGR2RGB), np.array(T)) for n, T in sorted(poses.items())
    ]


#: The re-scan's frame: any rotation (not gravity-aligned), an offset, and no metric scale.
RESCAN_SCALE = 0.4


def rescan_frame() -> np.ndarray:
    """``S``: the re-scan's coordinates from the lab map's (x_new = S x_old; a 4x4 similarity)."""
    from openflame.protocol.pose import quat_to_matrix

    rng = np.random.default_rng(2729)
    q = rng.normal(size=4)
    S = np.eye(4)
    S[:3, :3] = RESCAN_SCALE * quat_to_matrix(q / np.linalg.norm(q))
    S[:3, 3] = rng.uniform(-20, 20, 3)
    return S


def _posed_map(name: str, views_in_frame, frame_id: str, metric: bool) -> Path:
    from openflame.node.build import build_from_kapture

    cache = _cache()
    target = cache / f"living-{name}-{CONF}"
    with open(cache / f".living-{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if (target / "metadata.json").exists():
            return target
        work = Path(tempfile.mkdtemp(prefix=f"openflame-living-{name}-"))
        try:
            bld.write_kapture(work / "kapture", views_in_frame())
            tmp = cache / f".living-{name}.partial"
            shutil.rmtree(tmp, ignore_errors=True)
            build_from_kapture(tmp, work / "kapture", CONF, work_dir=work / "work", frame_id=frame_id, metric=metric)
            shutil.rmtree(target, ignore_errors=True)
            tmp.rename(target)
        finally:
            shutil.rmtree(work, ignore_errors=True)
    return target


def rescan_map() -> Path:
    """A second scan of the (unchanged) lab from other places, in the random frame of
    :func:`rescan_frame`, declared without metric scale: what another day's phone gives."""
    S = rescan_frame()

    def views():
        b = building()
        out = []
        for n, img, T_M_C in scan(b, lab(b), 14, [DEMO_SEED, 2730]):
            T = S @ T_M_C
            T[:3, :3] /= RESCAN_SCALE  # a pose keeps a rotation; the scale moves the centre only
            out.append((n.replace("scan", "rescan"), img, T))
        return out

    return _posed_map("lab-rescan", views, "lab-rescan", metric=False)


def other_room_map() -> Path:
    """A small scan of the museum (another room, no overlap with the lab)."""

    def views():
        b = building()
        room = next(r for r in b.rooms if r.name == "museum")
        return scan(b, room, 10, [DEMO_SEED, 2731])

    return _posed_map("museum-small", views, "museum-scan", metric=True)


def landmark_document(frame_id: str, pts: dict[str, tuple[str, np.ndarray]], service_id: str | None = None) -> dict:
    """A waypoints file (``openflame-waypoints/1``) holding one landmark per ``id -> (kind, position)``."""
    t = "2026-12-23T00:00:00.000000Z"
    wps = [
        {"id": k, "name": k, "kind": kind, "tags": [], "description": "", "created": t, "updated": t,
         "position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}}
        for k, (kind, p) in pts.items()
    ]  # fmt: skip
    return {"format": "openflame-waypoints/1", "service_id": service_id, "frame_id": frame_id, "revision": 1,
            "updated": t, "waypoints": wps}  # fmt: skip
