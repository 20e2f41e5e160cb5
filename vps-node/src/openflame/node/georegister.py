"""Geo-registration: a map's GeoPose anchor from per-image GNSS fixes (or control points).

Camera centres are fitted to the fixes' local East-North-Up coordinates with Umeyama's method:
rigid for metric maps (the map is kept, only the anchor is computed), Sim(3) for scale-free
maps (the reconstruction is transformed into metric ENU, so it becomes metric).
"""

from __future__ import annotations

import logging

import numpy as np
import pycolmap

from openflame.protocol.geometry import umeyama
from openflame.protocol.pose import (
    GeoPose,
    GeoPosition,
    QuaternionXYZW,
    ecef_from_enu_rotation,
    ecef_to_geodetic,
    geodetic_to_ecef,
    matrix_to_quat,
)

log = logging.getLogger(__name__)


def geo_register(
    rec: pycolmap.Reconstruction, fixes: dict[str, tuple[float, float, float]], metric: bool, min_spread_m: float = 2.0
) -> tuple[GeoPose | None, bool, str]:
    """The anchor, whether the map is now metric, and a note; transforms ``rec`` in place when not metric."""
    names = [img.name for img in rec.images.values() if img.has_pose and img.name in fixes]
    if len(names) < 3:
        return None, metric, f"geo-registration skipped: {len(names)} posed images with GNSS (need 3)"
    by_name = {img.name: img for img in rec.images.values()}
    lla = np.array([fixes[n] for n in names])
    ref = lla.mean(0)
    R_e = ecef_from_enu_rotation(ref[0], ref[1])
    o = geodetic_to_ecef(*ref)
    enu = np.array([R_e.T @ (geodetic_to_ecef(*p) - o) for p in lla])
    # Fixes must span a plane, not a point or a line, for the rotation to be determined.
    sv = np.linalg.svd(enu - enu.mean(0), compute_uv=False)
    if sv[1] / np.sqrt(len(names)) < min_spread_m:
        return None, metric, f"geo-registration skipped: GNSS fixes span less than {min_spread_m} m in two directions"
    centres = np.array([by_name[n].projection_center() for n in names])
    fit = umeyama(centres, enu, with_scale=not metric)
    s, R, t = fit.s, fit.R, fit.t
    if not metric:
        # Move the map into metric ENU at ref: then the anchor is ref with the identity rotation.
        rec.transform(pycolmap.Sim3d(s, pycolmap.Rotation3d(R), t))
        R, t = np.eye(3), np.zeros(3)
    resid = np.linalg.norm(enu - (s * (R @ centres.T).T + t), axis=1) if metric else None
    # Anchor: the map origin in geodetic coordinates and map->ENU at that origin.
    p0 = o + R_e @ t
    lat0, lon0, h0 = ecef_to_geodetic(p0)
    R_enu0_map = ecef_from_enu_rotation(lat0, lon0).T @ R_e @ R
    x, y, z, w = matrix_to_quat(R_enu0_map)
    anchor = GeoPose(position=GeoPosition(lat=lat0, lon=lon0, h=h0), quaternion=QuaternionXYZW(x=x, y=y, z=z, w=w))
    if resid is None:
        after = np.array([by_name[n].projection_center() for n in names])
        resid = np.linalg.norm(enu - after, axis=1)
    rms = float(np.sqrt((resid**2).mean()))
    note = f"geo-registered to {len(names)} GNSS fixes: scale {s:.4f}, RMS residual {rms:.2f} m"
    log.info(note)
    return anchor, True, note


# ----------------------------------------------------------------------------- control points


class ControlPointError(ValueError):
    """Control points that cannot place the map (too few, collinear, unreadable, too far off)."""


def read_control_points(path) -> tuple[np.ndarray, np.ndarray]:
    """Control points from a file: CSV with the header ``x,y,z,lat,lon,h`` (map coordinates, then
    WGS 84 degrees and metres above the ellipsoid), or JSON ``{"points": [{"map": [x, y, z],
    "lat": .., "lon": .., "h": ..}, ...]}``. Returns (map points [n, 3], lat/lon/h [n, 3])."""
    import csv
    import json
    from pathlib import Path

    path = Path(path)
    if path.stat().st_size > 1_000_000:
        raise ControlPointError(f"{path}: larger than 1 MB; not a control-point file")
    text = path.read_text(encoding="utf-8")
    rows: list[list[float]] = []
    try:
        if text.lstrip().startswith("{"):
            for p in json.loads(text)["points"]:
                if len(p["map"]) != 3:
                    raise ControlPointError(f"{path}: a point's map position is not [x, y, z]")
                rows.append([*map(float, p["map"]), float(p["lat"]), float(p["lon"]), float(p.get("h", 0.0))])
        else:
            reader = csv.DictReader(line for line in text.splitlines() if line.strip() and not line.startswith("#"))
            missing = {"x", "y", "z", "lat", "lon"} - set(reader.fieldnames or [])
            if missing:
                raise ControlPointError(f"{path}: the header lacks {', '.join(sorted(missing))} (x,y,z,lat,lon,h)")
            for r in reader:
                rows.append([float(r["x"]), float(r["y"]), float(r["z"]), float(r["lat"]), float(r["lon"]),
                             float(r.get("h") or 0.0)])  # fmt: skip
    except (KeyError, TypeError, ValueError) as e:
        if isinstance(e, ControlPointError):
            raise
        raise ControlPointError(f"{path}: not control points ({type(e).__name__}: {e})") from None
    a = np.array(rows, float).reshape(-1, 6)
    if not np.all(np.isfinite(a)) or np.any(np.abs(a[:, 3]) > 90) or np.any(np.abs(a[:, 4]) > 180):
        raise ControlPointError(f"{path}: a coordinate is not finite or a latitude/longitude is out of range")
    return a[:, :3], a[:, 3:]


def levelling_rotation(up) -> np.ndarray:
    """The smallest rotation taking the map's ``up`` axis (map coordinates) to +z."""
    u = np.asarray(up, float)
    n = np.linalg.norm(u)
    if not np.isfinite(n) or n < 1e-9:
        raise ControlPointError("the map's up axis is not a direction")
    u = u / n
    z = np.array([0.0, 0.0, 1.0])
    c = float(u @ z)
    if c < -1 + 1e-12:  # upside down: half a turn about x
        return np.diag([1.0, -1.0, -1.0])
    v = np.cross(u, z)
    V = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + V + V @ V / (1 + c)


def _fit_about_vertical(q: np.ndarray, enu: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Least squares ``enu ~ s Rz(theta) q + t`` for levelled map points ``q`` (z up): a 2D
    similarity (or rigid motion) in the horizontal plane and a shift along the vertical."""
    mq, me = q.mean(0), enu.mean(0)
    p, e = q[:, :2] - mq[:2], enu[:, :2] - me[:2]
    theta = np.arctan2(np.sum(p[:, 0] * e[:, 1] - p[:, 1] * e[:, 0]), np.sum(p[:, 0] * e[:, 0] + p[:, 1] * e[:, 1]))
    c, si = np.cos(theta), np.sin(theta)
    Rz = np.array([[c, -si, 0.0], [si, c, 0.0], [0.0, 0.0, 1.0]])
    s = 1.0
    if with_scale:
        rp = p @ Rz[:2, :2].T
        s = float(np.sum(rp * e) / np.sum(p * p))
    t = me - s * Rz @ mq
    return Rz, t, s


def fit_control_points(
    xyz: np.ndarray, lla: np.ndarray, metric: bool, min_spread_m: float = 0.5, up=None
) -> tuple[GeoPose, float, np.ndarray]:
    """The map's anchor from control points: (GeoPose of the map origin, scale, residuals in m).

    Three or more points not on one line: Umeyama, rigid for a metric map, with scale otherwise
    (the map is then to be scaled by the returned factor, map units to metres, before the anchor
    applies to it). Two points, for a gravity-aligned map (``up``, its up axis in map
    coordinates): the map is levelled and fitted about the vertical only (a 2D similarity, or a
    rigid motion for a metric map, in the horizontal plane and a vertical shift). With two points
    the residuals are a lower bound of the error: a metric fit has one redundant distance, a fit
    with scale none in the horizontal (its residuals are the vertical disagreement only).
    """
    xyz = np.asarray(xyz, float)
    n = len(xyz)
    if n < 2 or (n < 3 and up is None):
        need = (
            "2 (the map is gravity-aligned)"
            if up is not None
            else "3, not all on one line (2 for a gravity-aligned map)"
        )
        raise ControlPointError(f"{n} control points: at least {need} are needed")
    ref = lla.mean(0)
    R_e = ecef_from_enu_rotation(ref[0], ref[1])
    o = geodetic_to_ecef(*ref)
    enu = np.array([R_e.T @ (geodetic_to_ecef(*p) - o) for p in lla])
    if n == 2:
        L = levelling_rotation(up)
        q = xyz @ L.T
        if np.linalg.norm(enu[1, :2] - enu[0, :2]) < min_spread_m or np.linalg.norm(q[1, :2] - q[0, :2]) < 1e-9:
            raise ControlPointError(f"the two control points are closer than {min_spread_m} m apart (seen from above)")
        Rz, t, s = _fit_about_vertical(q, enu, with_scale=not metric)
        R = Rz @ L
        resid = np.linalg.norm(enu - (s * xyz @ R.T + t), axis=1)
    else:
        sv = np.linalg.svd(enu - enu.mean(0), compute_uv=False)
        if sv[1] / np.sqrt(n) < min_spread_m:
            raise ControlPointError(f"the control points lie on a line or a point (spread under {min_spread_m} m)")
        fit = umeyama(xyz, enu, with_scale=not metric)
        R, t, s = fit.R, fit.t, float(fit.s)
        resid = np.linalg.norm(enu - fit.apply(xyz), axis=1)
    if not (np.isfinite(s) and s > 0):
        raise ControlPointError("the control points give no positive scale")
    # Anchor of the scaled map (x_m = s x): ENU = R x_m + t; the origin is t, the rotation R.
    p0 = o + R_e @ t
    lat0, lon0, h0 = ecef_to_geodetic(p0)
    R_enu0_map = ecef_from_enu_rotation(lat0, lon0).T @ R_e @ R
    x, y, z, w = matrix_to_quat(R_enu0_map)
    anchor = GeoPose(position=GeoPosition(lat=lat0, lon=lon0, h=h0), quaternion=QuaternionXYZW(x=x, y=y, z=z, w=w))
    return anchor, float(s), resid


def map_metadata(map_dir):
    """The served version's metadata (cheap: the reconstruction is not read)."""
    from pathlib import Path

    from . import versions
    from .bundle import MapMetadata

    path = versions.resolve(Path(map_dir)).path
    return MapMetadata.model_validate_json((path / "metadata.json").read_text(encoding="utf-8"))


def _up(meta) -> list[float] | None:
    return None if meta.up is None else [meta.up.x, meta.up.y, meta.up.z]


def preview_control_points(map_dir, xyz: np.ndarray, lla: np.ndarray) -> dict:
    """What :func:`georegister_map` would save for these points, without saving (the node page's
    live residual preview)."""
    meta = map_metadata(map_dir)
    anchor, s, resid = fit_control_points(xyz, lla, meta.metric_scale, up=_up(meta))
    rms = float(np.sqrt(np.mean(resid**2)))
    return {"version": None, "anchor": anchor.model_dump(mode="json"), "rms_residual_m": rms,
            "residuals_m": resid.round(4).tolist(), "scale": 1.0 if meta.metric_scale else s,
            "waypoints_scaled": 0}  # fmt: skip


def georegister_map(
    map_dir,
    xyz: np.ndarray | None,
    lla: np.ndarray | None,
    *,
    max_rms_m: float = 1.0,
    anchor: GeoPose | None = None,
    accuracy_m: float | None = None,
    scale: float | None = None,
) -> dict:
    """Geo-register the map at ``map_dir`` from control points: its next version (versions.py)
    carries the anchor and its stated accuracy (the fit's RMS residual); a map without metric
    scale is scaled to metres in that version and its waypoints with it. A node serving the map
    swaps it in and re-registers (the manifest's ``map.geo_anchor``). Returns a summary."""
    import json
    import os
    import shutil
    import time
    from pathlib import Path

    from openflame.common.files import write_atomic

    from . import versions
    from .bundle import MapBundle
    from .waypoints import WaypointDocument, default_path

    map_dir = Path(map_dir)
    with versions.writer_lock(map_dir):
        old = MapBundle(map_dir)
        if anchor is None:
            if xyz is None or lla is None:
                raise ControlPointError("give control points or an anchor")
            anchor, s, resid = fit_control_points(xyz, lla, old.meta.metric_scale, up=_up(old.meta))
            rms = float(np.sqrt(np.mean(resid**2)))
        else:  # placed by hand (the node page's footprint): the caller states the accuracy
            if old.meta.metric_scale and scale is not None and abs(scale - 1.0) > 1e-12:
                raise ControlPointError("this map has metric scale: a placed anchor takes no scale")
            if not old.meta.metric_scale and scale is None:
                raise ControlPointError(
                    "a map without metric scale is placed with its scale (map units to metres) or with control points"
                )
            s, resid, rms = float(scale or 1.0), np.zeros(0), float(accuracy_m if accuracy_m is not None else 0.0)
            if not (np.isfinite(s) and s > 0):
                raise ControlPointError("the scale is not a positive number")
            xyz = np.zeros((0, 3))
        if len(resid) and rms > max_rms_m:
            raise ControlPointError(
                f"the control points disagree with the map: RMS residual {rms:.2f} m > {max_rms_m} m "
                f"(worst {resid.max():.2f} m, point {int(resid.argmax()) + 1}); check them"
            )
        version = versions.next_version(map_dir)
        target = versions.version_dir(map_dir, version)
        tmp = target.with_name(f".{version}.tmp{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        scaled = not old.meta.metric_scale
        # A new version of the same bundle: files hard-linked (copied across file systems).
        shutil.copytree(old.path, tmp, copy_function=_link, ignore=shutil.ignore_patterns("versions", "current.json",
                        ".versions.lock", "*.tmp*"))  # fmt: skip
        if scaled:
            rec = pycolmap.Reconstruction(old.rec)
            rec.transform(pycolmap.Sim3d(s, pycolmap.Rotation3d(np.eye(3)), np.zeros(3)))
            shutil.rmtree(tmp / "reconstruction")
            (tmp / "reconstruction").mkdir()
            rec.write_binary(str(tmp / "reconstruction"))
        how = (f"{len(xyz)} control points, RMS residual {rms:.3f} m (worst {resid.max():.3f} m)" if len(resid)
               else f"a placed anchor, stated accuracy {rms:.3f} m")  # fmt: skip
        note = f"version {version}: geo-registered to {how}" + (f", scaled by {s:.6f} to metres" if scaled else "")
        meta = old.meta.model_copy(update={
            "geo_anchor": anchor, "geo_accuracy_m": rms, "metric_scale": True, "version": version,
            "created": time.time(), "notes": [*old.meta.notes, note],
        })  # fmt: skip
        (tmp / "metadata.json").unlink()
        (tmp / "metadata.json").write_text(meta.model_dump_json(indent=2), encoding="utf-8")
        os.replace(tmp, target)
        moved = 0
        wp = default_path(map_dir)
        if scaled and wp.is_file():
            doc = WaypointDocument.model_validate_json(wp.read_bytes())
            from openflame.protocol.waypoints import Position

            ws = [w.model_copy(update={"position": Position(x=w.position.x * s, y=w.position.y * s,
                                                             z=w.position.z * s)}) for w in doc.waypoints]  # fmt: skip
            doc = doc.model_copy(update={"waypoints": ws, "revision": doc.revision + 1})
            write_atomic(wp, (json.dumps(doc.model_dump(mode="json"), indent=1, ensure_ascii=False) + "\n").encode())
            moved = len(ws)
        versions.set_current(map_dir, version)
    return {"version": version, "anchor": anchor.model_dump(mode="json"), "rms_residual_m": rms,
            "residuals_m": resid.round(4).tolist(), "scale": s if scaled else 1.0, "waypoints_scaled": moved,
            "path": str(target)}  # fmt: skip


def _link(src, dst) -> None:
    import os
    import shutil

    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)
