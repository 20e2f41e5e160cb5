"""``openflame demo``: a whole federation on this machine, driven end to end.

1. Generate the building (``building.py``) and build each room's map from a posed scan with the
   node's posed-capture builder (cached: a second run skips it).
2. Start CoreDNS (built if missing) on the registry's zone directory and on each organization's
   own zone (its A records and its dns-01 challenge), and the registry (SQLite) publishing to it.
3. Three organizations prove their domains, enroll their node keys, and their nodes start and
   self-register with signed requests.
4. A client walks through the rooms with a drifting VIO and a noisy GPS: it discovers services
   by DNS, verifies manifests, sends frames, selects by trust and stitches the maps' frames.
5. It prints each cycle and a summary (pose and stitching errors against the ground truth),
   writes a trajectory plot, and stops every process it started.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import dns.message
import dns.query
import dns.rdatatype
import httpx
import numpy as np

from openflame.protocol import covering, dnssd
from openflame.protocol.keys import KeySet, SigningKey
from openflame.protocol.localization import GpsFix, Intrinsics
from openflame.protocol.pose import GeoPose, GeoPosition, QuaternionXYZW, RigidPose, map_pose_to_geopose
from openflame.protocol.registration import ServiceSpec, sign_node_request

from . import building as bld

APEX = "vps.test"
ORGS = {  # room -> (organization slug, name, domain)
    "lab": ("robotics-lab", "Robotics Lab", "robotics-lab.test"),
    "museum": ("city-museum", "City Museum", "city-museum.test"),
    "office": ("acme-offices", "ACME Offices", "acme-offices.test"),
}
ANCHOR = GeoPose(
    position=GeoPosition(lat=40.44330, lon=-79.94360, h=280.0), quaternion=QuaternionXYZW(x=0.0, y=0.0, z=0.0, w=1.0)
)
MAP_VERSION = "2"  # bump when the building or the scan changes, to invalidate cached maps


def say(msg: str = "") -> None:
    print(msg, flush=True)


def free_port() -> int:
    from openflame.dns.coredns import free_port as fp

    return fp()


def geo_of(p_B: np.ndarray) -> tuple[float, float]:
    g = map_pose_to_geopose(RigidPose(np.eye(3), np.asarray(p_B, float)), ANCHOR).position
    return g.lat, g.lon


def map_anchor(T_B_M: np.ndarray) -> GeoPose:
    return map_pose_to_geopose(RigidPose(T_B_M[:3, :3], T_B_M[:3, 3]), ANCHOR)


# ----------------------------------------------------------------------------- maps


def build_maps(b: bld.Building, cache: Path, conf: str, seed: int, log_dir: Path | None = None) -> dict[str, Path]:
    from tqdm import tqdm

    from openflame.node.build import build_from_kapture

    out = {}
    for room in b.rooms:
        target = cache / f"{room.name}-{conf}"
        if (target / "metadata.json").exists():
            say(f"  map {room.name}: cached ({target})")
            out[room.name] = target
            continue
        rng = np.random.default_rng([seed, len(room.name)])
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
        out[room.name] = target
    return out


# ----------------------------------------------------------------------------- processes


@dataclass
class Proc:
    name: str
    args: list[str]
    log: Path
    env: dict[str, str] = field(default_factory=dict)
    proc: subprocess.Popen | None = None

    def start(self) -> Proc:
        self._f = open(self.log, "ab")
        self.proc = subprocess.Popen(
            self.args, stdout=self._f, stderr=subprocess.STDOUT, env={**os.environ, **self.env}, start_new_session=True
        )
        return self

    def wait_http(self, url: str, timeout: float = 90.0) -> None:
        end = time.time() + timeout
        while time.time() < end:
            if self.proc is not None and self.proc.poll() is not None:
                raise RuntimeError(f"{self.name} exited ({self.proc.returncode}); see {self.log}")
            try:
                if httpx.get(url, timeout=1.0).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"{self.name} did not answer {url} within {timeout} s; see {self.log}")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if getattr(self, "_f", None):
            self._f.close()


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "openflame.cli", *args]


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


class Walker:
    """The device: ground-truth poses along the path, a drifting VIO and a noisy GPS.

    VIO drift is 4-DoF, as in real visual-inertial odometry (gravity keeps roll and pitch):
    a random walk in heading about the gravity axis and in position, at the rates fitted to
    EuRoC V1_02 (openflame.client.simulator.DEFAULT_DRIFT), per metre walked.
    """

    def __init__(self, b: bld.Building, seed: int, step_m: float) -> None:
        from openflame.client.simulator import DEFAULT_DRIFT

        self.b = b
        self.gt = bld.walk(b, step_m)
        rng = np.random.default_rng(seed)
        # The VIO frame is the first camera frame; that camera is level, so gravity is its +y axis.
        self.vio = [np.eye(4)]
        for a, c in itertools.pairwise(self.gt):
            d = np.linalg.inv(a) @ c
            step = max(float(np.linalg.norm(d[:3, 3])), 1e-3)
            prev, nxt = self.vio[-1], self.vio[-1] @ d
            yaw = rng.normal(0, math.radians(DEFAULT_DRIFT.yaw_rate_deg_per_sqrt_s) * math.sqrt(step))
            Ry = np.array([[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0], [-math.sin(yaw), 0, math.cos(yaw)]])
            drift = rng.normal(0, DEFAULT_DRIFT.horiz_rate_m_per_sqrt_m * math.sqrt(step), 3)
            out = np.eye(4)
            out[:3, :3] = Ry @ nxt[:3, :3]
            out[:3, 3] = prev[:3, 3] + Ry @ (nxt[:3, 3] - prev[:3, 3]) + drift
            self.vio.append(out)
        self.gps_noise = rng.normal(0, 2.0, (len(self.gt), 2))
        self.i = -1

    def where(self, i: int) -> str:
        p = self.gt[i][:3, 3]
        for r in self.b.rooms:
            if r.contains(p):
                return r.name
        return "corridor"

    async def next_frame(self):
        from openflame.client.fanout import Frame

        self.i += 1
        T = self.gt[self.i]
        img = self.b.render(T)
        _ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])
        lat, lon = geo_of(T[:3, 3] + np.array([*self.gps_noise[self.i], 0.0]))
        intr = Intrinsics(
            model="PINHOLE", width=bld.W, height=bld.H, params=[bld.FOCAL, bld.FOCAL, bld.W / 2, bld.H / 2]
        )
        return Frame(
            jpg.tobytes(), intr, self.vio[self.i], float(self.i), "image/jpeg", GpsFix(lat=lat, lon=lon, accuracy_m=6.0)
        )


def rot_err_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1) / 2
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


# ----------------------------------------------------------------------------- main


async def _client(fed: LocalFederation, walker: Walker, cycles: int, out: dict) -> None:
    from openflame.client.discovery import Discoverer
    from openflame.client.selector import QuarantineRule, Selector

    # A fresh registry signs with a fresh key from version 1: a client state from an earlier run
    # would (rightly) see that as a rollback, so the demo's client starts with no history.
    state = Path(out["work"]) / "client-state"
    shutil.rmtree(state, ignore_errors=True)
    cfg = fed.client_config(state)

    rooms = {r.name: r for r in walker.b.rooms}
    svc_room = {f"{ORGS[r][0]}-{r}": r for r in rooms}
    rows: list[dict] = []
    async with httpx.AsyncClient() as http, Discoverer(cfg, http=http) as disc:
        # An honest node can be wrong once (a glimpse through a door): quarantine takes two
        # disagreeing windows in a row here.
        session = fed.session(disc, http, walker.next_frame, selector=Selector(quarantine=QuarantineRule(strikes=2)))
        switches, last = [], None
        for _ in range(cycles):
            t0 = time.perf_counter()
            rep = await session.step()
            if rep.rediscovered and session.discovery is not None:
                for d in session.discovery.dropped:
                    say(f"  discovery dropped {d.name}: {d.reason}")
            dt = time.perf_counter() - t0
            i = walker.i
            T_gt = walker.gt[i]
            row: dict[str, Any] = {
                "cycle": rep.cycle,
                "where": walker.where(i),
                "found": sorted(session.services),
                "sent": rep.sent_to,
                "selected": rep.selected,
                "status": rep.status,
                "seconds": round(dt, 2),
                "replies": {},
            }
            for r in rep.replies:
                if r.response is None:
                    row["replies"][r.service_id] = r.error
                else:
                    inl = r.response.inliers.num_inliers if r.response.inliers else 0
                    conf = r.response.confidence.value if r.response.confidence else None
                    row["replies"][r.service_id] = f"{r.response.status} {inl} inl" + (
                        f" conf {conf:.2f}" if conf is not None else ""
                    )
            trust = {s.service_id: s.ate_m for s in session.selector.ranking() if s.ate_m is not None}
            row["trust_ate_m"] = {k: round(v, 3) for k, v in trust.items()}
            if rep.selected != last and rep.selected is not None:
                switches.append((rep.cycle, last, rep.selected))
                last = rep.selected
            anchor = session.graph.anchor
            if rep.app_pose is not None and anchor is not None:
                T_gt_app = np.linalg.inv(rooms[svc_room[anchor]].T_B_M) @ T_gt
                row["app_err_m"] = round(float(np.linalg.norm(rep.app_pose[:3, 3] - T_gt_app[:3, 3])), 3)
                row["app_err_deg"] = round(rot_err_deg(rep.app_pose[:3, :3], T_gt_app[:3, :3]), 2)
                row["app_pose_B"] = (rooms[svc_room[anchor]].T_B_M @ rep.app_pose)[:3, 3].tolist()
            if rep.map_pose is not None and rep.selected is not None:
                T_gt_map = np.linalg.inv(rooms[svc_room[rep.selected]].T_B_M) @ T_gt
                row["map_err_m"] = round(float(np.linalg.norm(rep.map_pose[:3, 3] - T_gt_map[:3, 3])), 3)
            rows.append(row)
            replies = ", ".join(f"{k}: {v}" for k, v in row["replies"].items()) or "-"
            err = f" | app err {row['app_err_m']:.2f} m {row['app_err_deg']:.1f} deg" if "app_err_m" in row else ""
            say(
                f"cycle {rep.cycle:2d} [{row['where']:8s}] found {len(row['found'])} | sent {len(rep.sent_to)} | "
                f"{replies} | selected {rep.selected or '-'}"
                f"{f' (ATE {trust[rep.selected]:.3f} m)' if rep.selected in trust else ''}{err}"
            )
        stitch = []
        for a in session.stitcher.services():
            for b2 in session.stitcher.services():
                if a >= b2:
                    continue
                T = session.stitcher.transform(a, b2)
                if T is None:
                    continue
                truth = np.linalg.inv(rooms[svc_room[a]].T_B_M) @ rooms[svc_room[b2]].T_B_M
                stitch.append(
                    {
                        "pair": [a, b2],
                        "trans_err_m": round(float(np.linalg.norm(T.t - truth[:3, 3])), 3),
                        "rot_err_deg": round(rot_err_deg(T.R, truth[:3, :3]), 2),
                        "answers": [session.stitcher.answers(a), session.stitcher.answers(b2)],
                    }
                )
        out.update(
            rows=rows,
            switches=switches,
            stitching=stitch,
            anchor=session.graph.anchor,
            quarantined=dict(session.selector.quarantined),
        )


def plot(b: bld.Building, walker: Walker, rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11, 4.5))
    for q in b.quads:
        if abs(q.normal[2]) < 0.5:  # walls only
            p0, p1 = q.origin[:2], (q.origin + q.a)[:2]
            ax.plot([p0[0], p1[0]], [p0[1], p1[1]], color="0.3", lw=1)
    for r in b.rooms:
        ax.text(*r.centre, r.name, ha="center", color="0.5")
    gt = np.array([T[:3, 3] for T in walker.gt[: len(rows)]])
    ax.plot(gt[:, 0], gt[:, 1], "k-", lw=2, label="ground truth")
    vio = np.array([(walker.gt[0] @ V)[:3, 3] for V in walker.vio[: len(rows)]])
    ax.plot(vio[:, 0], vio[:, 1], "--", color="tab:orange", label="VIO alone (drifting)")
    # Cycles without an app pose (before the first selection, between maps) break the line.
    est = np.array([r.get("app_pose_B", [np.nan] * 3) for r in rows], dtype=float)
    if np.isfinite(est).any():
        ax.plot(est[:, 0], est[:, 1], "o-", ms=3, color="tab:blue", label="OpenFLAME (stitched app frame)")
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title("OpenFLAME demo: a walk through three organizations' rooms")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


class LocalFederation:
    """Registry (SQLite), CoreDNS and VPS nodes as real processes on loopback.

    ``start()`` brings up DNS and the registry; ``add_room()`` onboards one organization: its
    domain proof (dns-01 through its own zone on the same CoreDNS), its node key, its node
    process and the node's signed self-registration. The fault tests drive the same object
    (kill the registry, restart CoreDNS, stop a node) that the demo uses.
    """

    def __init__(self, work: Path, node_env: dict[str, str] | None = None, extra_domains: tuple[str, ...] = ()) -> None:
        self.work = work.resolve()
        self.logs = self.work / "logs"
        self.zone_dir = self.work / "zones"
        self.dns_cfg = self.work / "dns.toml"
        self.procs: dict[str, Proc] = {}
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
        self.dns_port, self.registry_port = free_port(), free_port()
        self.registry_url = f"http://127.0.0.1:{self.registry_port}"
        self.start_dns()
        self.reg_env = {
            "OPENFLAME_REGISTRY_DATA_DIR": str(self.work / "registry"),
            "OPENFLAME_REGISTRY_APEX": APEX,
            "OPENFLAME_REGISTRY_PUBLIC_URL": self.registry_url,
            "OPENFLAME_REGISTRY_PORT": str(self.registry_port),
            "OPENFLAME_REGISTRY_PUBLISHER": "dns",
            "OPENFLAME_REGISTRY_PUBLISHER_OPTIONS": json.dumps(
                {"zone_dir": str(self.zone_dir), "config": str(self.dns_cfg)}
            ),
            "OPENFLAME_REGISTRY_CHALLENGE_RESOLVERS": json.dumps([f"127.0.0.1:{self.dns_port}"]),
            "OPENFLAME_REGISTRY_DEBOUNCE_SECONDS": "0.1",
            "OPENFLAME_REGISTRY_SWEEP_SECONDS": "1",
        }
        shutil.rmtree(self.work / "registry", ignore_errors=True)
        init = subprocess.run(
            cli("registry", "init"), env={**os.environ, **self.reg_env}, capture_output=True, text=True, timeout=120
        )
        if init.returncode != 0:
            raise RuntimeError(f"registry init failed: {init.stderr}")
        self.admin = {"Authorization": f"Bearer {json.loads(init.stdout)['admin_token']}"}
        self.start_registry()
        self.api = httpx.Client(base_url=self.registry_url, timeout=30)
        self.keyset = self.api.get("/.well-known/openflame/keys.json").json()
        return self

    def start_dns(self) -> None:
        from openflame.dns.coredns import CoreDnsServer, CorefileOptions, build_coredns, served_origins

        binary = build_coredns(log=say)
        origins = [o for o in served_origins(self.zone_dir) if o not in self.extra_domains] + self.extra_domains
        self.coredns = CoreDnsServer(
            CorefileOptions(self.zone_dir, origins, self.dns_port, reload="1s"), binary, self.work / "coredns"
        ).start()

    def stop_dns(self) -> None:
        if self.coredns is not None:
            self.coredns.stop()
            self.coredns = None

    def start_registry(self) -> None:
        reg = Proc(
            "registry", cli("registry", "serve", "--log-level", "warning"), self.logs / "registry.log", self.reg_env
        ).start()
        self.procs["registry"] = reg
        reg.wait_http(f"{self.registry_url}/health")

    def kill(self, name: str) -> None:
        """SIGKILL a process (a crash, not a shutdown)."""
        p = self.procs[name]
        if p.proc is not None and p.proc.poll() is None:
            p.proc.kill()
            p.proc.wait(10)

    # ------------------------------------------------------------------ organizations and nodes

    def onboard(self, slug: str, name: str, domain: str) -> dict[str, str]:
        """Create the organization and prove its domain by dns-01; returns its token header."""
        self.api.post(
            "/v1/admin/organizations", json={"slug": slug, "name": name}, headers=self.admin
        ).raise_for_status()
        tok = self.api.post(
            f"/v1/admin/organizations/{slug}/tokens", json={"scopes": ["read", "write"]}, headers=self.admin
        ).json()["token"]
        h = {"Authorization": f"Bearer {tok}"}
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
                    "altitude": {"min_m": 280.0, "max_m": 283.0},
                    "floors": ["1"],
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
    ) -> str:
        """Onboard the room's organization (or ``org``: slug, name, domain), start its node (or
        ``command``, which is given ``--port``) and register it with a signed request. With
        ``token``, the organization is already onboarded."""
        slug, name, domain = org or ORGS[room.name]
        sid = f"{slug}-{room.name}"
        h = token or self.onboard(slug, name, domain)
        key = SigningKey.generate()
        key.save(self.work / "nodes" / sid / "node.pem")
        self.api.post(
            "/v1/org/node-keys", json={"public_hex": key.public_key.public_hex, "label": sid}, headers=h
        ).raise_for_status()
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
                        }
                    }
                )
            )
            args = [*cli("node", "serve", "--map", str(map_dir), "--config", str(cfg))]
        else:
            args = command
        node = Proc(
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
            "policy": Policy(max_services_per_cycle=3),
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


def run(work: Path, cycles: int | None, seed: int, conf: str, step_m: float, keep: bool) -> int:
    import logging

    logging.getLogger("httpx").setLevel(logging.WARNING)
    t_start = time.time()
    fed = LocalFederation(work, DEMO_NODE_ENV)
    try:
        say("== 1. building and maps")
        b = bld.Building(seed)
        maps = build_maps(b, maps_cache(seed), conf, seed, log_dir=fed.logs)
        say(f"  COLMAP's log: {fed.logs}/colmap-*")

        say("== 2. DNS and registry")
        fed.start()
        say(f"  CoreDNS on 127.0.0.1:{fed.dns_port}; registry on {fed.registry_url} (SQLite), publishing to DNS")

        say("== 3. organizations, nodes, self-registration")
        for room in b.rooms:
            sid = fed.add_room(room, maps[room.name])
            n = fed.nodes[sid]
            say(
                f"  {sid}: {n['domain']} verified by dns-01, node on :{n['port']}, registered "
                f"(manifest v{n['version']}, {n['cells']} cells)"
            )
        last_room = b.rooms[-1]
        last_sid = f"{ORGS[last_room.name][0]}-{last_room.name}"
        fed.wait_published(last_sid, last_room)
        reg_to_dns = time.time() - fed.nodes[last_sid]["registered_at"]
        say(f"  DNS answers {last_sid}'s PTR {reg_to_dns:.2f} s after its node started (load, self-register, publish)")

        say("== 4. the walk")
        walker = Walker(b, seed, step_m)
        n = min(cycles or len(walker.gt), len(walker.gt))
        out: dict[str, Any] = {"work": str(fed.work)}
        asyncio.run(_client(fed, walker, n, out))

        say("== 5. summary")
        rows = out["rows"]
        app = [(r["app_err_m"], r["app_err_deg"]) for r in rows if "app_err_m" in r]
        selected = sorted({r["selected"] for r in rows if r["selected"]})
        summary = {
            "cycles": len(rows),
            "services_selected": selected,
            "switches": out["switches"],
            "anchor_frame": out["anchor"],
            "quarantined": out["quarantined"],
            "app_pose_error_m": _stats([a for a, _ in app]),
            "app_pose_error_deg": _stats([d for _, d in app]),
            "stitching": out["stitching"],
            "node_start_to_dns_s": round(reg_to_dns, 3),
            "mean_cycle_s": round(float(np.mean([r["seconds"] for r in rows])), 2),
            "total_s": round(time.time() - t_start, 1),
        }
        png = fed.work / "trajectory.png"
        plot(b, walker, rows, png)
        (fed.work / "summary.json").write_text(json.dumps({"summary": summary, "cycles": rows}, indent=1))
        for s in summary["stitching"]:
            say(f"  stitched {s['pair'][0]} <-> {s['pair'][1]}: {s['trans_err_m']:.3f} m, {s['rot_err_deg']:.2f} deg")
        if app:
            say(
                f"  app-frame pose error: median {summary['app_pose_error_m']['p50']:.3f} m / "
                f"{summary['app_pose_error_deg']['p50']:.2f} deg over {len(app)} cycles"
            )
        moves = ", ".join(f"cycle {c}: {a or '-'} -> {sel}" for c, a, sel in out["switches"])
        say(f"  switches: {moves or 'none'}")
        say(f"  plot: {png}   details: {fed.work / 'summary.json'}")
        say("summary: " + json.dumps(summary))
        ok = len(selected) == len(b.rooms) and len(summary["stitching"]) >= len(b.rooms) - 1
        if not ok:
            say("demo: FAILED: not every room's service was selected and stitched")
        return 0 if ok else 1
    finally:
        fed.stop()
        if not keep:
            shutil.rmtree(fed.zone_dir, ignore_errors=True)


def _stats(xs: list[float]) -> dict[str, float] | None:
    if not xs:
        return None
    a = np.array(xs)
    return {
        "p5": round(float(np.percentile(a, 5)), 3),
        "p50": round(float(np.median(a)), 3),
        "p95": round(float(np.percentile(a, 95)), 3),
        "max": round(float(a.max()), 3),
    }
