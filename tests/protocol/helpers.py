"""What several tests share about the protocol's geometry and its vector cases: great-circle
points and polygons on the covering's own sphere (``covering.EARTH_RADIUS_M``, written here
independently of the protocol's code), and a levels case's device fix."""

from __future__ import annotations

import math

from shapely.geometry import Polygon

from openflame.protocol import covering

R = covering.EARTH_RADIUS_M


def destination(lat, lon, bearing_deg, dist_m):
    """Point reached from (lat, lon) along a great circle (spherical, radius R)."""
    d, b = dist_m / R, math.radians(bearing_deg)
    la, lo = math.radians(lat), math.radians(lon)
    la2 = math.asin(math.sin(la) * math.cos(d) + math.cos(la) * math.sin(d) * math.cos(b))
    lo2 = lo + math.atan2(math.sin(b) * math.sin(d) * math.cos(la), math.cos(d) - math.sin(la) * math.sin(la2))
    return math.degrees(la2), (math.degrees(lo2) + 540.0) % 360.0 - 180.0


def haversine_m(lat1, lon1, lat2, lon2):
    la1, la2 = math.radians(lat1), math.radians(lat2)
    s = math.sin((la2 - la1) / 2) ** 2 + math.cos(la1) * math.cos(la2) * math.sin(math.radians(lon2 - lon1) / 2) ** 2
    return 2 * R * math.asin(min(1.0, math.sqrt(s)))


def star_polygon(lat, lon, radii_m, rotation):
    """A simple polygon, star-shaped around (lat, lon), so it contains that point."""
    n = len(radii_m)
    pts = []
    for i, r in enumerate(radii_m):
        la, lo = destination(lat, lon, rotation + 360.0 * i / n, r)
        pts.append((lo, la))
    pts.append(pts[0])
    return Polygon(pts)


def device_vertical(c: dict):
    """The device's vertical fix of a levels vector case (``altitude_m``, accuracy, datum, named level)."""
    from openflame.protocol.levels import NamedLevel, Vertical

    lv = c.get("level")
    return Vertical(
        c.get("altitude_m"),
        c.get("vertical_accuracy_m"),
        c["datum"],
        NamedLevel(lv["building"], lv["ordinal"]) if lv else None,
    )
