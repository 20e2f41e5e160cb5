"""Geodesy on the WGS 84 ellipsoid, by PROJ (pyproj): ECEF conversions, the local East-North-Up
frame, geodesic distances. One place for every part (the pose conversions of §10, the node's
geo-registration, the client's rediscovery distance)."""

from __future__ import annotations

import math

import numpy as np
from pyproj import Geod, Transformer

# pyproj >= 3.1 makes Transformer and Geod objects safe to share between threads.
_TO_ECEF = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)  # (lon, lat, h) -> (x, y, z)
_GEOD = Geod(ellps="WGS84")


def geodetic_to_ecef(lat: float, lon: float, h: float) -> np.ndarray:
    """ECEF (metres) of a WGS 84 point (degrees, ellipsoidal height in metres)."""
    return np.array(_TO_ECEF.transform(lon, lat, h), dtype=float)


def ecef_to_geodetic(p: np.ndarray) -> tuple[float, float, float]:
    """(lat, lon degrees; ellipsoidal height metres) of an ECEF point."""
    lon, lat, h = _TO_ECEF.transform(float(p[0]), float(p[1]), float(p[2]), direction="INVERSE")
    return float(lat), float(lon), float(h)


def ecef_from_enu_rotation(lat: float, lon: float) -> np.ndarray:
    """Rotation whose columns are the East, North, Up unit vectors at (lat, lon) in ECEF."""
    la, lo = math.radians(lat), math.radians(lon)
    sl, cl, so, co = math.sin(la), math.cos(la), math.sin(lo), math.cos(lo)
    return np.array([[-so, -sl * co, cl * co], [co, -sl * so, cl * so], [0.0, cl, sl]])


def distance_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Geodesic distance in metres between two WGS 84 points."""
    return float(_GEOD.inv(lon1, lat1, lon2, lat2)[2])
