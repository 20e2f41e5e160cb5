"""Two services on one footprint and two floors, served for real on loopback: DNS-SD records
(with or without the TXT level hint) from a UDP DNS server, signed manifests and two localization
nodes from an HTTP server. Each node answers from the truth of the frame it is sent (the image
bytes name the frame), with a pose in its own map, when the truth is on its floor, and counts the
images it receives. Used by tests/client/test_floors.py and bench/levels_bench.py.

The world is metric, z up, z = 0 the ground floor's floor slab at 280.0 m above the WGS 84
ellipsoid; storeys are 3.5 m (ground 280.0-283.5 m, upstairs 283.5-287.0 m).
"""

from __future__ import annotations

import json
import math
import threading
from datetime import UTC, datetime, timedelta

import numpy as np

from openflame.protocol import coverage, covering, dnssd, levels
from openflame.protocol.keys import SigningKey
from openflame.protocol.localization import LocalizationResponse
from openflame.protocol.manifest import ServiceManifest
from openflame.protocol.pose import RigidPose
from openflame.protocol.signing import manifest_digest, sign_manifest
from openflame.protocol.timefmt import format_time

from .peers import DnsServer, HttpServer, form_parts

APEX = "vps.floors.openflame.example"
LAT0, LON0 = 40.44330, -79.94372  # the footprint's south-west corner
GROUND_ALT_M = 280.0
STOREY_M = 3.5
EYE_M = 1.5
BUILDING = "gates"
REG = SigningKey.from_seed(b"f" * 32)
FOOTPRINT_M = (30.0, 20.0)


def footprint() -> dict:
    kx = 111_320.0 * math.cos(math.radians(LAT0))
    dlon, dlat = FOOTPRINT_M[0] / kx, FOOTPRINT_M[1] / 110_574.0
    ring = [[LON0, LAT0], [LON0 + dlon, LAT0], [LON0 + dlon, LAT0 + dlat], [LON0, LAT0 + dlat], [LON0, LAT0]]
    return {"type": "Polygon", "coordinates": [[[round(a, 9), round(b, 9)] for a, b in ring]]}


def geo_of(p: np.ndarray) -> tuple[float, float]:
    """(lat, lon) of a world point (x east, y north, metres from the south-west corner)."""
    kx = 111_320.0 * math.cos(math.radians(LAT0))
    return LAT0 + float(p[1]) / 110_574.0, LON0 + float(p[0]) / kx


def level_json(ordinal: int) -> dict:
    lo = GROUND_ALT_M + STOREY_M * ordinal
    return {"name": "Ground" if ordinal == 0 else str(ordinal), "ordinal": ordinal,
            "altitude": {"min_m": lo, "max_m": lo + STOREY_M, "datum": "wgs84-ellipsoid"}}  # fmt: skip


def camera(pos: np.ndarray, heading_rad: float) -> np.ndarray:
    """Camera-to-world (OpenCV axes: x right, y down, z forward) of a level camera at ``pos``."""
    f = np.array([math.cos(heading_rad), math.sin(heading_rad), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    right = np.cross(down, f)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([right, down, f])
    T[:3, 3] = pos
    return T


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class TwoFloors:
    """``services``: service id -> ordinal, None for a service without levels (default:
    ``ground`` on 0 and ``upstairs`` on 1).
    ``hint``: publish the TXT level hint. ``truth``: frame index -> camera-to-world, filled by the
    test as it makes frames."""

    def __init__(
        self, *, hint: bool = True, services: dict[str, int | None] | None = None, noise_m: float = 0.01
    ) -> None:
        self.services = services or {"ground": 0, "upstairs": 1}
        self.truth: dict[int, np.ndarray] = {}
        self.images: dict[str, int] = {sid: 0 for sid in self.services}
        self.noise_m = noise_m
        self._lock = threading.Lock()
        self.docs: dict[str, bytes] = {}
        self.manifest_gets: dict[str, int] = {sid: 0 for sid in self.services}
        routes = {("GET", "/v1/manifests/"): self._manifest}
        for sid in self.services:
            routes[("POST", f"/{sid}/v1/localize")] = self._node(sid)
        self.http = HttpServer(routes)
        # Each map: the world turned about z and shifted (gravity-aligned, metric).
        self.world_from_map = {}
        for i, sid in enumerate(sorted(self.services)):
            R = _rot_z(0.7 + 1.1 * i)
            self.world_from_map[sid] = (R, np.array([3.0 + i, -2.0 * i, 0.0]))
        records = []
        geom = footprint()
        self.manifests: dict[str, ServiceManifest] = {}
        for sid, ordinal in self.services.items():
            m = self._manifest_of(sid, ordinal, geom)
            doc = sign_manifest(m, [REG])
            self.docs[sid], self.manifests[sid] = doc, m
            hint = levels.level_hint(m.coverage) if hint else None
            inst = dnssd.ServiceInstance(sid, m.endpoint.host, 443, f"{self.http.url}/v1/manifests/{sid}",
                                         manifest_digest(doc), 1, hint)  # fmt: skip
            cells = covering.cover_polygon(coverage.parse_coverage(geom)).cells
            records += dnssd.records_for_service(inst, cells, APEX)
        self.records = records
        self.dns = DnsServer(APEX, records)

    def _manifest_of(self, sid: str, ordinal: int | None, geom: dict) -> ServiceManifest:
        now = datetime.now(UTC)
        R, _t = self.world_from_map[sid]
        up = R.T @ np.array([0.0, 0.0, 1.0])
        domain = f"{sid}.floors.example"
        return ServiceManifest(
            service_id=sid,
            version=1,
            issued=format_time(now - timedelta(days=1)),
            expires=format_time(now + timedelta(days=1)),
            registry=APEX,
            organization={"domain": domain, "name": f"{sid} floor"},
            endpoint={"url": f"https://vps.{domain}/"},
            node_key={"keyval": {"public": SigningKey.from_seed(sid.encode().ljust(32, b"n")).public_key.public_hex}},
            coverage={"geometry": geom}
            if ordinal is None
            else {"geometry": geom, "building": {"id": BUILDING, "name": "Gates"}, "levels": [level_json(ordinal)]},
            map={"frame_id": f"{sid}-map", "metric_scale": True, "up": {"x": up[0], "y": up[1], "z": up[2]}},
            capabilities={"apis": ["openflame-localize/1"]},
            access={"mode": "public"},
        )

    def _manifest(self, handler, body):
        sid = handler.path.rsplit("/", 1)[-1]
        if sid not in self.docs:
            return 404, "text/plain", b"no"
        with self._lock:
            self.manifest_gets[sid] += 1
        return 200, "application/json", self.docs[sid]

    def on_floor(self, sid: str, T: np.ndarray) -> bool:
        """Whether a camera at T sees this service's floor (its storey, 0.5 m of stairs beyond)."""
        ordinal = self.services[sid]
        if ordinal is None:
            return True
        lo = STOREY_M * ordinal
        return lo - 0.5 <= float(T[2, 3]) <= lo + STOREY_M + 0.5

    def _node(self, sid: str):
        def route(handler, body):
            parts = form_parts(handler, body)
            k = int(parts["image"].decode().split("-")[1])
            req = json.loads(parts["request"])
            with self._lock:
                self.images[sid] += 1
            T = self.truth[k]
            if not self.on_floor(sid, T):
                resp = LocalizationResponse(status="out_of_coverage", service_id=sid, request_id=req["request_id"],
                                            message="not on this floor")  # fmt: skip
            else:
                R, t = self.world_from_map[sid]
                rng = np.random.default_rng([k, sorted(self.services).index(sid)])
                Rm = R.T @ T[:3, :3]
                tm = R.T @ (T[:3, 3] - t) + rng.normal(scale=self.noise_m, size=3)
                resp = LocalizationResponse(
                    status="ok", service_id=sid, request_id=req["request_id"], timestamp=req["timestamp"],
                    pose=RigidPose(Rm, tm).to_wire(f"{sid}-map"), confidence={"value": 0.9, "method": "sim"},
                )  # fmt: skip
            return 200, "application/json", resp.model_dump_json(exclude_none=True).encode()

        return route

    def config(self, state_dir):
        from openflame.client.config import ClientConfig, RegistryPin, ResolverConfig
        from openflame.protocol.keys import KeySet

        ks = KeySet()
        ks.add(REG.public_key)
        return ClientConfig(
            (RegistryPin(APEX, ks, url=self.http.url),), ResolverConfig(("127.0.0.1",), self.dns.port, 0.5), state_dir
        )

    def endpoint_for(self, svc) -> str:
        return f"{self.http.url}/{svc.service_id}/"

    def close(self) -> None:
        self.dns.close()
        self.http.close()
