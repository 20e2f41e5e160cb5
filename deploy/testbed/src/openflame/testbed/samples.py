"""Sample objects the tests, the vectors and the benchmarks share: deterministic keys, room
polygons, a full sample manifest. Never use these keys for anything real."""

from __future__ import annotations

import hashlib

import numpy as np
from pyproj import Geod
from shapely.geometry import Polygon

from openflame.protocol.keys import SigningKey
from openflame.protocol.manifest import ServiceManifest

_GEOD = Geod(ellps="WGS84")


def fixed_key(name: str) -> SigningKey:
    """Deterministic test keys: seed = SHA-256 of the name. Never use these for real."""
    return SigningKey.from_seed(hashlib.sha256(name.encode()).digest())



def room(lon0: float, lat0: float, dx_m: float, dy_m: float) -> dict:
    kx = 111_320.0 * np.cos(np.radians(lat0))
    dlon, dlat = dx_m / kx, dy_m / 110_574.0
    ring = [[lon0, lat0], [lon0 + dlon, lat0], [lon0 + dlon, lat0 + dlat], [lon0, lat0 + dlat], [lon0, lat0]]
    return {"type": "Polygon", "coordinates": [[[round(a, 9), round(b, 9)] for a, b in ring]]}



def star_polygon(lat: float, lon: float, radii_m: list[float], rotation_deg: float) -> Polygon:
    """A simple polygon, star-shaped around (lat, lon) (so it contains that point): vertex i at
    ``radii_m[i]`` metres along the geodesic of bearing ``rotation_deg + 360 i / n``."""
    n = len(radii_m)
    az = [rotation_deg + 360.0 * i / n for i in range(n)]
    lons, lats, _ = _GEOD.fwd([lon] * n, [lat] * n, az, radii_m)
    pts = list(zip(lons, lats, strict=True))
    return Polygon([*pts, pts[0]])


def sample_manifest(version: int = 7, expires: str = "2026-06-08T12:00:00Z") -> ServiceManifest:
    node = fixed_key("openflame test node key 1")
    return ServiceManifest.from_dict(
        {
            "_type": "openflame/service-manifest",
            "spec_version": "1.0",
            "service_id": "cmu-lab-a",
            "version": version,
            "issued": "2026-06-01T00:00:00Z",
            "expires": expires,
            "registry": "vps.example.org",
            "organization": {"domain": "cmu.edu", "name": "Carnegie Mellon University"},
            "endpoint": {"url": "https://vps.cs.cmu.edu:8443/"},
            "node_key": {"keytype": "ed25519", "scheme": "ed25519", "keyval": {"public": node.public_key.public_hex}},
            "coverage": {
                "geometry": room(-79.94360, 40.44330, 12, 10),
                "altitude": {"min_m": 280.0, "max_m": 290.5, "datum": "wgs84-ellipsoid"},
                "floors": ["3"],
            },
            "map": {
                "frame_id": "cmu-lab-a/2026-05",
                "metric_scale": True,
                "geo_anchor": {
                    "position": {"lat": 40.4433, "lon": -79.9436, "h": 281.0},
                    "quaternion": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                },
            },
            "capabilities": {
                "apis": ["openflame-localize/1"],
                "image_formats": ["image/jpeg"],
                "max_image_bytes": 8388608,
                "max_pixels": 12000000,
                "confidence_methods": ["inlier-calibrated"],
            },
            "access": {"mode": "token", "token_issuer": "https://auth.cs.cmu.edu/openflame"},
            "privacy": {"stores_images": False, "retention_days": 0},
        }
    )
