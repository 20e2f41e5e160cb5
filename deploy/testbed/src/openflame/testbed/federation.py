"""A local federation of real processes: CoreDNS, a registry on SQLite, organizations' VPS
nodes, with the demo building's maps.

:class:`LocalFederation` starts DNS and the registry; ``add_room()`` onboards one
organization (a dns-01 domain proof through its own zone on the same CoreDNS, its node key, a
node process that self-registers). ``openflame demo`` (:mod:`.demo`), the federation tests and
the benchmarks drive the same object.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import dns.message
import dns.query
import dns.rdatatype
import httpx
import numpy as np

from openflame.common.processes import free_port
from openflame.protocol import covering, dnssd
from openflame.protocol.keys import KeySet, SigningKey
from openflame.protocol.pose import GeoPose, GeoPosition, QuaternionXYZW, RigidPose, map_pose_to_geopose
from openflame.protocol.registration import ServiceSpec, sign_node_request

from . import building as bld
from .onboarding import bearer, enroll, make_org
from .processes import Process, RegistryProcess, cli

APEX = "vps.test"
ORGS = {  # room -> (organization slug, name, domain)
    "lab": ("robotics-lab", "Robotics Lab", "robotics-lab.test"),
    "museum": ("city-museum", "City Museum", "city-museum.test"),
    "office": ("acme-offices", "ACME Offices", "acme-offices.test"),
    "studio": ("design-studio", "Design Studio", "design-studio.test"),  # upstairs (Building(storeys=2))
}
ANCHOR = GeoPose(
    position=GeoPosition(lat=40.44330, lon=-79.94360, h=280.0), quaternion=QuaternionXYZW(x=0.0, y=0.0, z=0.0, w=1.0)
)
#: The building every organization's room lies in (protocol 1.3 coverage ``building``): one id,
#: chosen alike by the four organizations, so the explorer stacks their services by level.
BUILDING = {"id": "openflame-demo-hall", "name": "OpenFLAME demo hall"}
LEVEL_NAMES = {0: "Ground", 1: "1"}


def level_of(room: bld.Room) -> dict[str, Any]:
    """The room's storey as a coverage level: its ordinal and its floor-to-floor altitude range
    (WGS 84 ellipsoidal heights: the geo anchor's ``h`` is ellipsoidal, the building frame's z = 0
    is the anchor's height)."""
    z0 = ANCHOR.position.h + room.z0
    return {
        "name": LEVEL_NAMES[room.level],
        "ordinal": room.level,
        "altitude": {"min_m": z0, "max_m": z0 + bld.HEIGHT, "datum": "wgs84-ellipsoid"},
    }
MAP_VERSION = "2"  # bump when the building or the scan changes, to invalidate cached maps


def say(msg: str = "") -> None:
    print(msg, flush=True)


def geo_of(p_B: np.ndarray) -> tuple[float, float]:
    g = map_pose_to_geopose(RigidPose(np.eye(3), np.asarray(p_B, float)), ANCHOR).position
    return g.lat, g.lon


def map_anchor(T_B_M: np.ndarray) -> GeoPose:
    return map_pose_to_geopose(RigidPose(T_B_M[:3, :3], T_B_M[:3, 3]), ANCHOR)


# ----------------------------------------------------------------------------- maps


def build_maps(b: bld.Building, cache: Path, conf: str, seed: int, log_dir: Path | None = None) -> dict[str, Path]:
    out = {}
    cache.mkdir(parents=True, exist_ok=True)
    for room in b.rooms:
        target = cache / f"{room.name}-{conf}"
        # One builder per map at a time (the test suite and `make deploy-test` may run side by
        # side on one cache): the second waits for the first and then finds the map cached.
        with open(cache / f".{room.name}-{conf}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            out[room.name] = _build_room_map(b, room, target, cache, conf, seed, log_dir)
    return out


def _build_room_map(
    b: bld.Building, room: bld.Room, target: Path, cache: Path, conf: str, seed: int, log_dir: Path | None
) -> Path:
    from tqdm import tqdm

    from openflame.node.build import build_from_kapture

    if (target / "metadata.json").exists():
        say(f"  map {room.name}: cached ({target})")
        return target
    # (The ground-floor rooms' scans keep their seeds, and so their cached maps, as they were.)
    rng = np.random.default_rng([seed, len(room.name)] if room.level == 0 else [seed, len(room.name), room.level])
    poses = bld.scan_views(room, 20, rng)
    shots = []
    for i, T_B_C in enumerate(tqdm(poses, desc=f"  scanning {room.name}", unit="view", file=sys.stdout)):
        T_M_C = np.linalg.inv(room.T_B_M) @ T_B_C
        shots.append((f"{room.name}{i:02d}.png", b.render(T_B_C), T_M_C))
    work = Path(tempfile.mkdtemp(prefix=f"openflame-demo-{room.name}-"))
    bld.write_kapture(work / "kapture", shots)
    tmp = cache / f".{room.name}-{conf}.partial"
    shutil.rmtree(tmp, ignore_errors=True)
    say(f"  map {room.name}: building ({conf}, posed capture, metric)")
    build_from_kapture(
        tmp, work / "kapture", conf, work_dir=work / "work", frame_id=f"{room.name}-scan",
        log_dir=log_dir or work / "logs",
    )  # fmt: skip
    # The organization geo-registers its scan: it knows where the room is in the building.
    meta_path = tmp / "metadata.json"
    meta = json.loads(meta_path.read_text())
    meta["geo_anchor"] = map_anchor(room.T_B_M).model_dump(mode="json")
    meta_path.write_text(json.dumps(meta, indent=2))
    shutil.rmtree(target, ignore_errors=True)
    tmp.rename(target)  # a crash mid-build never leaves a half map that looks cached
    shutil.rmtree(work, ignore_errors=True)
    return target


# ----------------------------------------------------------------------------- processes


def org_zone(domain: str, serial: int, txt: str | None) -> str:
    lines = [
        f"; organization zone of {domain} (demo)",
        f"$ORIGIN {domain}.",
        f"@ 60 IN SOA ns1.{APEX}. hostmaster.{domain}. {serial} 60 60 600 60",
        f"@ 60 IN NS ns1.{APEX}.",
        "vps 60 IN A 127.0.0.1",
    ]
    if txt:
        lines.append(f'_openflame-challenge 60 IN TXT "{txt}"')
    return "\n".join(lines) + "\n"


def dns_query(port: int, name: str, rdtype: str) -> dns.message.Message:
    q = dns.message.make_query(name, rdtype)
    return dns.query.udp(q, "127.0.0.1", port=port, timeout=1.0)


def wait_dns(port: int, name: str, rdtype: str, present: bool = True, timeout: float = 15.0) -> float:
    t0 = time.time()
    while time.time() - t0 < timeout:
        try:
            r = dns_query(port, name, rdtype)
            if bool(r.answer) == present:
                return time.time() - t0
        except Exception:
            pass
        time.sleep(0.05)
    raise RuntimeError(f"DNS: {name} {rdtype} did not {'appear' if present else 'disappear'} in {timeout} s")


# ----------------------------------------------------------------------------- the walk


class LocalFederation:
    """Registry (SQLite), CoreDNS and VPS nodes as real processes on loopback.

    ``start()`` brings up DNS and the registry; ``add_room()`` onboards one organization: its
    domain proof (dns-01 through its own zone on the same CoreDNS), its node key, its node
    process and the node's signed self-registration. The fault tests drive the same object
    (kill the registry, restart CoreDNS, stop a node) that the demo uses.
    """

    def __init__(
        self, work: Path, node_env: dict[str, str] | None = None, extra_domains: tuple[str, ...] = (), doh: bool = False
    ) -> None:
        self.work = work.resolve()
        # doh: CoreDNS also serves DNS over HTTPS (with CORS, for browsers) at self.doh_url, with a
        # self-signed certificate for 127.0.0.1 (self.doh_cert).
        self.doh = doh
        self.doh_url: str | None = None
        self.doh_cert: Path | None = None
        self.logs = self.work / "logs"
        self.zone_dir = self.work / "zones"
        self.dns_cfg = self.work / "dns.toml"
        self.procs: dict[str, Process] = {}  # the registry and the nodes, by name and service id
        self.registry: RegistryProcess | None = None
        self.coredns = None
        self.node_env = node_env or {}
        self.nodes: dict[str, dict[str, Any]] = {}  # service id -> port, key, spec
        # Organizations' own zones (A records of their nodes, dns-01 challenges), on the same CoreDNS.
        self.extra_domains: list[str] = [d for _, _, d in ORGS.values()] + list(extra_domains)

    # ------------------------------------------------------------------ DNS and registry

    def start(self) -> LocalFederation:
        from openflame.dns.settings import load_settings
        from openflame.dns.zones import ZonePublisher
        from openflame.protocol.publication import PublishedSet

        for d in (self.work, self.logs, self.work / "coredns"):
            d.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(self.zone_dir, ignore_errors=True)
        self.zone_dir.mkdir()
        self.dns_cfg.write_text(f'apex = "{APEX}"\n[[nameservers]]\nname = "ns1.{APEX}"\naddresses = ["127.0.0.1"]\n')
        ZonePublisher(self.zone_dir, load_settings(self.dns_cfg)).publish(PublishedSet(APEX, 0, ()))
        for domain in self.extra_domains:
            (self.zone_dir / f"db.{domain}").write_text(org_zone(domain, 1, None))
        self.dns_port = free_port()
        self.start_dns()
        self.registry = RegistryProcess(
            self.work / "registry",
            None,
            f"127.0.0.1:{self.dns_port}",
            log=self.logs / "registry.log",
            own_session=True,
            apex=APEX,
            publisher="dns",
            publisher_options=json.dumps({"zone_dir": str(self.zone_dir), "config": str(self.dns_cfg)}),
            debounce_seconds="0.1",
            sweep_seconds="1",
        )
        self.registry_port, self.registry_url = self.registry.port, self.registry.url
        shutil.rmtree(self.work / "registry", ignore_errors=True)
        self.admin = bearer(self.registry.cli("init")["admin_token"])
        self.start_registry()
        self.api = httpx.Client(base_url=self.registry_url, timeout=30)
        self.keyset = self.api.get("/.well-known/openflame/keys.json").json()
        return self

    def start_dns(self) -> None:
        from openflame.dns.coredns import CoreDnsServer, CorefileOptions, build_coredns, served_origins

        binary = build_coredns(log=say)
        origins = [o for o in served_origins(self.zone_dir) if o not in self.extra_domains] + self.extra_domains
        doh = None
        if self.doh:
            from openflame.dns.coredns import DohOptions
            from openflame.dns.tlscert import ensure_local_cert

            self.doh_cert, key = ensure_local_cert(self.work / "tls")
            if self.doh_url is None:
                self.doh_url = f"https://127.0.0.1:{free_port()}/dns-query"
            doh = DohOptions(self.doh_url.split("/")[2], self.doh_cert, key)
        self.coredns = CoreDnsServer(
            CorefileOptions(self.zone_dir, origins, self.dns_port, reload="1s", doh=doh), binary, self.work / "coredns"
        ).start()

    def stop_dns(self) -> None:
        if self.coredns is not None:
            self.coredns.stop()
            self.coredns = None

    def start_registry(self) -> None:
        """Start the registry (again, after :meth:`kill`) on its port and data."""
        assert self.registry is not None, "start() first"
        try:
            self.registry.start(timeout=90.0)
        finally:  # one that never answered is still stopped by stop()
            if self.registry.process is not None:
                self.procs["registry"] = self.registry.process

    def kill(self, name: str) -> None:
        """SIGKILL a process (a crash, not a shutdown)."""
        self.procs[name].kill()

    # ------------------------------------------------------------------ organizations and nodes

    def onboard(self, slug: str, name: str, domain: str) -> dict[str, str]:
        """Create the organization and prove its domain by dns-01; returns its token header."""
        h = make_org(self.api, self.admin, slug, name)
        ch = self.api.post("/v1/org/domains", json={"name": domain, "method": "dns-01"}, headers=h).json()
        (self.zone_dir / f"db.{domain}").write_text(org_zone(domain, 2, ch["challenge"]["value"]))
        wait_dns(self.dns_port, f"_openflame-challenge.{domain}.", "TXT")
        r = self.api.post(f"/v1/org/domains/{domain}/verify", headers=h)
        if r.status_code != 200:
            raise RuntimeError(f"domain proof for {domain} failed: {r.text}")
        return h

    def room_spec(self, sid: str, name: str, domain: str, port: int, room: bld.Room) -> ServiceSpec:
        corners = [
            geo_of(np.array([x, y, 0.0]))
            for x, y in ((room.x0, room.y0), (room.x1, room.y0), (room.x1, room.y1), (room.x0, room.y1))
        ]
        ring = [[lon, lat] for lat, lon in corners] + [[corners[0][1], corners[0][0]]]
        return ServiceSpec.model_validate(
            {
                "service_id": sid,
                "name": name,
                "endpoint_url": f"http://vps.{domain}:{port}/",
                "coverage": {
                    "geometry": {"type": "Polygon", "coordinates": [ring]},
                    "building": BUILDING,
                    "levels": [level_of(room)],
                    # The deprecated 1.2 fields, for display by older tools: the same storey.
                    "altitude": level_of(room)["altitude"],
                    "floors": [str(room.level + 1)],
                },
                "map": {
                    "frame_id": f"{room.name}-scan",
                    "metric_scale": True,
                    "geo_anchor": map_anchor(room.T_B_M).model_dump(),
                },
                "capabilities": {"apis": ["openflame-localize/1"], "confidence_methods": ["inlier-logistic"]},
            }
        )

    def add_room(
        self,
        room: bld.Room,
        map_dir: Path | None,
        command: list[str] | None = None,
        org: tuple[str, str, str] | None = None,
        token: dict[str, str] | None = None,
        node_settings: dict[str, Any] | None = None,
    ) -> str:
        """Onboard the room's organization (or ``org``: slug, name, domain), start its node (or
        ``command``, which is given ``--port``) and register it with a signed request. With
        ``token``, the organization is already onboarded; ``node_settings`` are merged into the
        node's settings file (waypoints, access, ...)."""
        slug, name, domain = org or ORGS[room.name]
        sid = f"{slug}-{room.name}"
        h = token or self.onboard(slug, name, domain)
        key = enroll(self.api, h, label=sid)
        key.save(self.work / "nodes" / sid / "node.pem")
        port = free_port()
        spec = self.room_spec(sid, f"{name}: {room.name}", domain, port, room)
        t0 = time.time()
        if command is None:
            # A real node registers itself: its configuration names the registry, its key, its
            # public URL and its coverage; it renews its lease and deregisters when stopped.
            cfg = self.work / "nodes" / sid / "node.json"
            cfg.write_text(
                json.dumps(
                    {
                        "node": {
                            "service_id": sid,
                            "registration": {
                                "registry_url": self.registry_url,
                                "apex": APEX,
                                "key_file": str(self.work / "nodes" / sid / "node.pem"),
                                "name": spec.name,
                                "endpoint_url": spec.endpoint_url,
                                "coverage": spec.coverage.model_dump(mode="json", exclude_none=True),
                            },
                            **(node_settings or {}),
                        }
                    }
                )
            )
            args = [*cli("node", "serve", "--map", str(map_dir), "--config", str(cfg))]
        else:
            args = command
        node = Process(
            f"node {sid}",
            [*args, "--port", str(port)],
            self.logs / f"node-{sid}.log",
            {"OPENFLAME_NODE_SERVICE_ID": sid, **self.node_env},
        ).start()
        self.procs[sid] = node
        node.wait_http(f"http://127.0.0.1:{port}/health", timeout=120)
        if command is not None:  # a node of the test's own making: register it on its behalf
            self.register(key, spec)
        info = self._wait_registered(sid, h)
        self.nodes[sid] = {
            "port": port,
            "key": key,
            "spec": spec,
            "token": h,
            "registered_at": t0,
            "version": info["version"],
            "cells": info["cells"],
            "domain": domain,
        }
        return sid

    def restart_node(self, sid: str) -> None:
        """Stop a node (SIGTERM: it deregisters) and start it again with the same settings and port."""
        old = self.procs[sid]
        old.stop()
        node = old.again().start()
        self.procs[sid] = node
        node.wait_http(f"http://127.0.0.1:{self.nodes[sid]['port']}/health", timeout=120)
        self._wait_registered(sid, self.nodes[sid]["token"])

    def _wait_registered(self, sid: str, h: dict[str, str], timeout: float = 60.0) -> dict:
        end = time.time() + timeout
        while time.time() < end:
            r = self.api.get(f"/v1/org/services/{sid}", headers=h)
            if r.status_code == 200 and r.json()["live"]:
                return r.json()
            time.sleep(0.1)
        raise RuntimeError(f"{sid} did not register within {timeout} s; see {self.logs}")

    def register(self, key: SigningKey, spec: ServiceSpec) -> dict:
        r = self.api.post(
            "/v1/nodes/requests",
            content=sign_node_request(key, "register", APEX, spec.service_id, spec),
            headers={"Content-Type": "application/json"},
        )
        if r.status_code != 200:
            raise RuntimeError(f"registration of {spec.service_id} failed: {r.text}")
        return r.json()

    def wait_published(self, sid: str, room: bld.Room, present: bool = True, timeout: float = 15.0) -> float:
        """Seconds until DNS answers (or stops answering) ``sid``'s PTR at the room's cell."""
        lat, lon = geo_of(np.array([*room.centre, 0.0]))
        browse = dnssd.browse_name(covering.query_cells(lat, lon, 0.0).cells[0], APEX) + "."
        target = dnssd.instance_name(sid, APEX) + "."
        t0 = time.time()
        while time.time() - t0 < timeout:
            try:
                r = dns_query(self.dns_port, browse, "PTR")
                if any(rr.target.to_text() == target for rrset in r.answer for rr in rrset) == present:
                    return time.time() - t0
            except Exception:  # DNS down or restarting: keep asking until the deadline
                pass
            time.sleep(0.02)
        raise RuntimeError(f"{sid} did not {'appear in' if present else 'leave'} DNS within {timeout} s")

    def images_received(self, sid: str) -> int:
        """How many localization requests (images) node ``sid`` has received, by its own count:
        the sum of its ``/metrics`` counters ``openflame_localize_requests`` (every outcome) and
        ``openflame_localize_busy`` (refused by admission control before the body was read)."""
        from prometheus_client.parser import text_string_to_metric_families

        text = httpx.get(f"http://127.0.0.1:{self.nodes[sid]['port']}/metrics", timeout=10).text
        wanted = {"openflame_localize_requests_total", "openflame_localize_busy_total"}
        return int(
            sum(s.value for fam in text_string_to_metric_families(text) for s in fam.samples if s.name in wanted)
        )

    def client_config(self, state_dir: Path):
        from openflame.client.config import ClientConfig, RegistryPin, ResolverConfig

        pin = RegistryPin(
            APEX,
            KeySet.from_dict(self.keyset),
            covering.DEFAULT_PRECISION,
            covering.DEFAULT_MAX_QUERY_CELLS,
            f"{self.registry_url}/v1/discover",
        )
        return ClientConfig(
            registries=(pin,), resolver=ResolverConfig(("127.0.0.1",), self.dns_port, 2.0), state_dir=state_dir
        )

    def session(self, discoverer, http: httpx.AsyncClient, next_frame, **overrides: Any):
        """A client session on this federation: cycles back to back (no 1 s period), frames sent
        to the nodes' addresses as the federation's DNS resolves them; ``overrides`` win."""
        from openflame.client.policy import Policy
        from openflame.client.session import Session

        kw: dict[str, Any] = {
            "policy": Policy(max_services_per_cycle=3, https_only=False),  # the nodes speak plain http on loopback
            "period_s": 0.0,
            "timeout_s": 20.0,
            "concurrency": 3,
            "endpoint_for": self.endpoint_for,
        }
        return Session(discoverer, http, next_frame, **{**kw, **overrides})

    def endpoint_for(self, svc) -> str:
        """Resolve the node's host through the federation's DNS, as a phone would."""
        host = svc.manifest.endpoint.host
        r = dns_query(self.dns_port, host + ".", "A")
        addr = next((rr.address for rrset in r.answer for rr in rrset), None)
        if addr is None:
            raise RuntimeError(f"{host} has no A record")
        return svc.manifest.endpoint.url.replace(f"//{host}", f"//{addr}", 1)

    def stop(self) -> None:
        for p in reversed(list(self.procs.values())):
            p.stop()
        self.stop_dns()

    def __enter__(self) -> LocalFederation:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


# Synthetic images are sharp and exactly calibrated: a tight inlier threshold and a high inlier
# count keep doorway glimpses of a neighbouring room (planar, ambiguous) from passing as poses.
DEMO_NODE_ENV = {"OPENFLAME_NODE_RANSAC_MAX_ERROR": "4", "OPENFLAME_NODE_MIN_INLIERS": "120"}


def maps_cache(seed: int) -> Path:
    from openflame.dns.coredns import cache_root

    # One cache root for every part: $OPENFLAME_CACHE_DIR ($OPENFLAME_CACHE is the old name).
    root = Path(os.environ["OPENFLAME_CACHE"]) if os.environ.get("OPENFLAME_CACHE") else cache_root()
    path = root / "demo-maps" / f"v{MAP_VERSION}-seed{seed}"
    path.mkdir(parents=True, exist_ok=True)
    return path
