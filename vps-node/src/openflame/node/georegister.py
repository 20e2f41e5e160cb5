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
