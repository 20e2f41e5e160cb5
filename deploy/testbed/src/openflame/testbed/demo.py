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
import shutil
import time
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np

from openflame.protocol.localization import GpsFix, Intrinsics

from . import building as bld
from .federation import DEMO_NODE_ENV, ORGS, LocalFederation, build_maps, geo_of, maps_cache, say


class Walker:
    """The device: ground-truth poses along the path, a drifting VIO and a noisy GPS.

    VIO drift is 4-DoF, as in real visual-inertial odometry (gravity keeps roll and pitch):
    a random walk in heading about the gravity axis and in position, at the rates fitted to
    EuRoC V1_02 (openflame.testbed.simulator.DEFAULT_DRIFT), per metre walked.
    """

    def __init__(self, b: bld.Building, seed: int, step_m: float) -> None:
        from .simulator import DEFAULT_DRIFT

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
