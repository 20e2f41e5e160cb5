"""``openflame demo``: a whole federation on this machine, driven end to end.

1. Generate the building (``building.py``: two storeys, four rooms, a staircase; ``--floors 1``:
   the ground floor alone) and build each room's map from a posed scan with the node's
   posed-capture builder (cached: a second run skips it).
2. Start CoreDNS (built if missing) on the registry's zone directory and on each organization's
   own zone (its A records and its dns-01 challenge), and the registry (SQLite) publishing to it.
3. Four organizations prove their domains, enroll their node keys, and their nodes start and
   self-register with signed requests, each service with its building and level.
4. A client walks through the ground-floor rooms, up the stairs and round the studio with a
   drifting VIO and a noisy GPS whose fix carries an altitude: it discovers the services of its
   floor by DNS, verifies manifests, sends frames, selects by trust and stitches the maps' frames.
5. It prints each cycle, the images each node received per floor (by the node's own counters)
   and a summary (pose and stitching errors against the ground truth), writes a plot per floor,
   checks its pass conditions (:func:`checks`; exit 1 when one fails) and stops every process it
   started.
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
from .federation import (
    ANCHOR,
    BUILDING,
    DEMO_NODE_ENV,
    ORGS,
    LocalFederation,
    build_maps,
    geo_of,
    level_of,
    maps_cache,
    say,
)

#: The fix's altitude, as a phone's barometer-aided GNSS gives it (docs/decisions.md, "The demo's
#: altitude"): the camera's true height above the WGS 84 ellipsoid, plus one calibration offset
#: per walk (the barometer referenced to the GNSS altitude once, at the door) and a jitter per fix
#: (the pressure sensor's noise); the phone reports a vertical accuracy larger than that error's
#: spread, as platforms' estimates tend to be.
ALT_OFFSET_SD_M = 0.15
ALT_JITTER_SD_M = 0.1
VERTICAL_ACCURACY_M = 0.4
#: The demo's bounds on a stitched pair of maps against the ground truth (the demo fails beyond).
STITCH_MAX_M = 1.5
STITCH_MAX_DEG = 10.0


class Walker:
    """The device: ground-truth poses along the path, a drifting VIO and a noisy GPS with altitude.

    VIO drift is 4-DoF, as in real visual-inertial odometry (gravity keeps roll and pitch):
    a random walk in heading about the gravity axis and in position, at the rates fitted to
    EuRoC V1_02 (openflame.testbed.simulator.DEFAULT_DRIFT), per metre walked. The ground floor's
    part of the walk draws the same random numbers on both buildings (its VIO and GPS are those of
    the one-storey demo); the rest, and the altitude, draw after it or from streams of their own.
    """

    def __init__(self, b: bld.Building, seed: int, step_m: float) -> None:
        self.b = b
        self.gt = bld.walk(b, step_m)
        n0 = len(bld.walk(b, step_m, upto_level=0))
        rng = np.random.default_rng(seed)
        # The VIO frame is the first camera frame; that camera is level, so gravity is its +y axis.
        self.vio = [np.eye(4)]
        self._drift(rng, self.gt[:n0])
        self.gps_noise = rng.normal(0, 2.0, (n0, 2))
        if len(self.gt) > n0:
            self._drift(rng, self.gt[n0 - 1 :])
            self.gps_noise = np.vstack([self.gps_noise, rng.normal(0, 2.0, (len(self.gt) - n0, 2))])
        alt = np.random.default_rng([seed, 3])
        offset = alt.normal(0, ALT_OFFSET_SD_M)
        self.altitude = [ANCHOR.position.h + T[2, 3] + offset + e for T, e in
                         zip(self.gt, alt.normal(0, ALT_JITTER_SD_M, len(self.gt)), strict=True)]  # fmt: skip
        self.i = -1

    def _drift(self, rng: np.random.Generator, poses: list[np.ndarray]) -> None:
        from .simulator import DEFAULT_DRIFT

        for a, c in itertools.pairwise(poses):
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

    def where(self, i: int) -> str:
        p = self.gt[i][:3, 3]
        for r in self.b.rooms:
            if r.contains(p):
                return r.name
        return "stairs" if self.b.in_stairwell(p) else "corridor"

    def floor(self, i: int) -> int | None:
        """The ordinal of the storey the camera is on; None on the stairs, between two."""
        z = self.gt[i][2, 3] - bld.EYE
        return next((lv.ordinal for lv in self.b.levels if abs(z - lv.z0) < 1e-6), None)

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
        return Frame(jpg.tobytes(), intr, self.vio[self.i], float(self.i), "image/jpeg", self.fix(lat, lon))

    def fix(self, lat: float, lon: float) -> GpsFix:
        alt = self.altitude[self.i]
        return GpsFix(lat=lat, lon=lon, accuracy_m=6.0, altitude_m=alt, vertical_accuracy_m=VERTICAL_ACCURACY_M)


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
        # disagreeing windows in a row here. The VIO frame is the first camera's (OpenCV axes,
        # level): up is its -y.
        session = fed.session(
            disc, http, walker.next_frame, selector=Selector(quarantine=QuarantineRule(strikes=2)), vio_up=(0, -1, 0)
        )
        switches, last = [], None
        received = {sid: fed.images_received(sid) for sid in fed.nodes}
        dropped: dict[str, str] = {}
        floor_shown: int | None = walker.floor(0)
        for _ in range(cycles):
            t0 = time.perf_counter()
            rep = await session.step()
            if rep.rediscovered and session.discovery is not None:
                # Said once per change: discovery runs again as the altitude moves.
                now_dropped = {d.name: d for d in session.discovery.dropped}
                for name, d in now_dropped.items():
                    if dropped.get(name) != d.reason:
                        say(f"  discovery dropped {name}: {d.reason} ({d.message})" if d.message else
                            f"  discovery dropped {name}: {d.reason}")  # fmt: skip
                for name in sorted(set(dropped) - set(now_dropped)):
                    if name in session.services:  # (not merely out of the queried cells now)
                        say(f"  discovery keeps {name} again")
                dropped = {name: d.reason for name, d in now_dropped.items()}
            dt = time.perf_counter() - t0
            i = walker.i
            T_gt = walker.gt[i]
            # What reached each node this cycle, by the node's own count (not the client's word).
            now = {sid: fed.images_received(sid) for sid in fed.nodes}
            got = {sid: now[sid] - received[sid] for sid in now if now[sid] > received[sid]}
            received = now
            floor = walker.floor(i)
            if floor != floor_shown and floor is not None:
                say(f"  -- the walker is on floor {floor} now (it was on floor {floor_shown}) --")
                floor_shown = floor
            row: dict[str, Any] = {
                "cycle": rep.cycle,
                "where": walker.where(i),
                "floor": floor,
                "altitude_m": round(walker.altitude[i], 2),
                "true_altitude_m": round(ANCHOR.position.h + float(T_gt[2, 3]), 2),
                "found": sorted(session.services),
                "sent": rep.sent_to,
                "images_sent": sorted(r.service_id for r in rep.replies if not (r.error or "").startswith("not sent")),
                "images_received": got,
                "selected": rep.selected,
                "level": rep.level.to_json() if rep.level is not None else None,
                "floor_change_m": None if rep.floor_change is None else round(rep.floor_change, 2),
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
            at = f"{row['where']:8s} {'L' + str(floor) if floor is not None else '  '}"
            say(
                f"cycle {rep.cycle:3d} [{at}] found {len(row['found'])} | sent {len(rep.sent_to)} | "
                f"{replies} | selected {rep.selected or '-'}"
                f"{f' (ATE {trust[rep.selected]:.3f} m)' if rep.selected in trust else ''}{err}"
                + (f" | floor {rep.level.ordinal}" if rep.level is not None else "")
                + (f" | VIO climbed {rep.floor_change:+.1f} m: rediscovered" if rep.floor_change is not None else "")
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
    """The walk in plan, one panel per storey (the staircase's half landing and below on the
    ground floor's), and the camera's height with the selected service's floor under it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(rows)
    levels = b.levels
    fig, axes = plt.subplots(
        len(levels) + 1, 1, figsize=(11, 3.6 * len(levels) + 2.4), height_ratios=[3.6] * len(levels) + [2.0]
    )
    gt = np.array([T[:3, 3] for T in walker.gt[:n]])
    vio = np.array([(walker.gt[0] @ V)[:3, 3] for V in walker.vio[:n]])
    # Cycles without an app pose (before the first selection, between maps) break the line.
    est = np.array([r.get("app_pose_B", [np.nan] * 3) for r in rows], dtype=float).reshape(-1, 3)
    on = [gt[:, 2] - bld.EYE <= bld.HEIGHT / 2, gt[:, 2] - bld.EYE > bld.HEIGHT / 2][: len(levels)]
    if len(levels) == 1:
        on = [np.ones(n, bool)]
    for ax, lv, mask in zip(axes[:-1], levels, on, strict=True):
        for q in b.quads:
            zs = (q.origin[2], q.origin[2] + q.b[2])
            if abs(q.normal[2]) < 0.5 and min(zs) < lv.z1 - 1e-6 and max(zs) > lv.z0 + 1e-6:  # its walls
                p0, p1 = q.origin[:2], (q.origin + q.a)[:2]
                ax.plot([p0[0], p1[0]], [p0[1], p1[1]], color="0.3", lw=1)
        for r in b.rooms:
            if r.level == lv.ordinal:
                ax.text(*r.centre, f"{r.name}\n{ORGS[r.name][1]}", ha="center", color="0.5", fontsize=8)
        if b.storeys > 1:
            ax.text(sum(bld.STAIR_X[::2]) / 2, bld.STAIR_Y[3] + 0.3, "stairs", ha="center", color="0.5", fontsize=8)

        def part(a: np.ndarray, m: np.ndarray = mask) -> np.ndarray:
            return np.where(m[:, None], a, np.nan)

        ax.plot(*part(gt)[:, :2].T, "k-", lw=2, label="ground truth")
        ax.plot(*part(vio)[:, :2].T, "--", color="tab:orange", label="VIO alone (drifting)")
        if np.isfinite(part(est)).any():
            ax.plot(*part(est)[:, :2].T, "o-", ms=3, color="tab:blue", label="OpenFLAME (stitched app frame)")
        ax.set_aspect("equal")
        ax.set_ylabel("north (m)")
        ax.set_title(f"floor {lv.ordinal} ({lv.name})", fontsize=10)
        ax.legend(loc="lower right", fontsize=7)
    axes[-2].set_xlabel("east (m)")
    ax = axes[-1]
    ax.plot(range(1, n + 1), gt[:, 2] - bld.EYE, "k-", label="floor under the camera (truth)")
    alt = np.array([r["altitude_m"] for r in rows]) - ANCHOR.position.h - bld.EYE
    ax.plot(range(1, n + 1), alt, ".", ms=3, color="tab:green", label="fix altitude (minus eye height)")
    svc_level = {f"{ORGS[r.name][0]}-{r.name}": r.z0 for r in b.rooms}
    sel = np.array([svc_level.get(r["selected"], np.nan) for r in rows], dtype=float)
    ax.plot(range(1, n + 1), sel, "s", ms=3, color="tab:blue", label="selected service's floor")
    ax.set_xlabel("cycle")
    ax.set_ylabel("height (m)")
    ax.legend(loc="upper left", fontsize=7)
    fig.suptitle(f"OpenFLAME demo: a walk through {len(b.rooms)} rooms of {len({ORGS[r.name][0] for r in b.rooms})} "
                 f"organizations on {len(levels)} floor{'s' if len(levels) > 1 else ''}")  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def checks(b: bld.Building, rows: list[dict], stitching: list[dict]) -> dict[str, Any]:
    """The demo's pass conditions, each with what it saw (``ok`` is the verdict)."""
    svc = {f"{ORGS[r.name][0]}-{r.name}": r for r in b.rooms}
    out: dict[str, Any] = {}
    # 1. Every room's service is selected while the walker is in that room (so on its floor).
    missed = [sid for sid, r in svc.items() if not any(x["where"] == r.name and x["selected"] == sid for x in rows)]
    out["every_room_selected_on_its_floor"] = {"ok": not missed, "missed": missed}
    # 2. No image reaches a service of another floor while the walker is on a floor with a known
    # altitude (by the nodes' own counts).
    strays: dict[str, int] = {}
    for x in rows:
        if x["floor"] is None or x["altitude_m"] is None:
            continue
        for sid, k in x["images_received"].items():
            if svc[sid].level != x["floor"]:
                key = f"{sid} (floor {svc[sid].level}) from floor {x['floor']}"
                strays[key] = strays.get(key, 0) + k
    upstairs_from_ground = sum(k for key, k in strays.items() if key.endswith("from floor 0"))
    out["no_images_upstairs_while_downstairs"] = {"ok": upstairs_from_ground == 0, "images": upstairs_from_ground}
    out["images_to_another_floor"] = strays  # reported; upstairs -> ground is not one of the checks
    # 3. Every pair of rooms next in the walk is stitched within the demo's bounds; across the
    # stairs too (a ground-floor map with an upstairs one).
    bad = [s for s in stitching if s["trans_err_m"] > STITCH_MAX_M or s["rot_err_deg"] > STITCH_MAX_DEG]
    across = [s for s in stitching if len({svc[sid].level for sid in s["pair"]}) > 1]
    out["stitched"] = {"ok": len(stitching) >= len(b.rooms) - 1 and not bad, "pairs": len(stitching),
                       "beyond_bounds": [s["pair"] for s in bad]}  # fmt: skip
    if b.storeys > 1:
        good = [s for s in across if s not in bad]
        out["stitched_across_the_stairs"] = {"ok": bool(good), "pairs": [s["pair"] for s in good]}
    out["ok"] = all(v["ok"] for v in out.values() if isinstance(v, dict) and "ok" in v)
    return out


def images_table(b: bld.Building, rows: list[dict], field: str) -> dict[str, dict[str, int]]:
    """Images per service, by the walker's floor (``stairs``: between two)."""
    table: dict[str, dict[str, int]] = {f"{ORGS[r.name][0]}-{r.name}": {} for r in b.rooms}
    for x in rows:
        where = "stairs" if x["floor"] is None else f"floor {x['floor']}"
        items = x[field].items() if isinstance(x[field], dict) else ((sid, 1) for sid in x[field])
        for sid, k in items:
            table[sid][where] = table[sid].get(where, 0) + k
    return table


def run(
    work: Path, cycles: int | None, seed: int, conf: str, step_m: float, keep: bool, storeys: int = 2
) -> int:
    import logging

    logging.getLogger("httpx").setLevel(logging.WARNING)
    t_start = time.time()
    fed = LocalFederation(work, DEMO_NODE_ENV)
    try:
        say("== 1. building and maps")
        b = bld.Building(seed, storeys=storeys)
        say(f"  {len(b.rooms)} rooms on {storeys} floor{'s' if storeys > 1 else ''}, {len(b.quads)} textured quads")
        t_maps = time.time()
        maps = build_maps(b, maps_cache(seed), conf, seed, log_dir=fed.logs)
        maps_s = time.time() - t_maps
        say(f"  COLMAP's log: {fed.logs}/colmap-*")

        say("== 2. DNS and registry")
        fed.start()
        say(f"  CoreDNS on 127.0.0.1:{fed.dns_port}; registry on {fed.registry_url} (SQLite), publishing to DNS")

        say("== 3. organizations, nodes, self-registration")
        for room in b.rooms:
            sid = fed.add_room(room, maps[room.name])
            n = fed.nodes[sid]
            lv = level_of(room)
            say(
                f"  {sid}: {n['domain']} verified by dns-01, node on :{n['port']}, registered "
                f"(manifest v{n['version']}, {n['cells']} cells, {BUILDING['id']} floor {lv['ordinal']} "
                f"{lv['altitude']['min_m']:.1f}-{lv['altitude']['max_m']:.1f} m)"
            )
        last_room = b.rooms[-1]
        last_sid = f"{ORGS[last_room.name][0]}-{last_room.name}"
        fed.wait_published(last_sid, last_room)
        reg_to_dns = time.time() - fed.nodes[last_sid]["registered_at"]
        say(f"  DNS answers {last_sid}'s PTR {reg_to_dns:.2f} s after its node started (load, self-register, publish)")

        say("== 4. the walk")
        walker = Walker(b, seed, step_m)
        say(
            f"  the fix's altitude: true height + offset (sd {ALT_OFFSET_SD_M} m, once) + jitter (sd "
            f"{ALT_JITTER_SD_M} m), vertical accuracy {VERTICAL_ACCURACY_M} m"
        )
        n = min(cycles or len(walker.gt), len(walker.gt))
        out: dict[str, Any] = {"work": str(fed.work)}
        asyncio.run(_client(fed, walker, n, out))

        say("== 5. summary")
        rows = out["rows"]
        app = [(r["app_err_m"], r["app_err_deg"]) for r in rows if "app_err_m" in r]
        selected = sorted({r["selected"] for r in rows if r["selected"]})
        svc_level = {f"{ORGS[r.name][0]}-{r.name}": r.level for r in b.rooms}
        verdict = checks(b, rows, out["stitching"])
        summary = {
            "cycles": len(rows),
            "floors": storeys,
            "services_selected": selected,
            "switches": out["switches"],
            "floor_switches": [
                [c, svc_level[a], svc_level[sel]] for c, a, sel in out["switches"]
                if a is not None and svc_level[a] != svc_level[sel]
            ],
            "anchor_frame": out["anchor"],
            "quarantined": out["quarantined"],
            "app_pose_error_m": _stats([a for a, _ in app]),
            "app_pose_error_deg": _stats([d for _, d in app]),
            "stitching": out["stitching"],
            "images_received": images_table(b, rows, "images_received"),
            "images_sent": images_table(b, rows, "images_sent"),
            "checks": verdict,
            "node_start_to_dns_s": round(reg_to_dns, 3),
            "maps_s": round(maps_s, 1),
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
        moves = ", ".join(
            f"cycle {c}: {a or '-'} -> {sel}" + (f" (floor {svc_level[a]} -> {svc_level[sel]})"
                                                 if a and svc_level[a] != svc_level[sel] else "")
            for c, a, sel in out["switches"]
        )  # fmt: skip
        say(f"  switches: {moves or 'none'}")
        cols = [f"floor {lv.ordinal}" for lv in b.levels] + (["stairs"] if storeys > 1 else [])
        say("  images per service, by the walker's floor (as the nodes counted them; the client's count in brackets):")
        say("    " + f"{'service':24s}" + "".join(f"{c:>12s}" for c in cols) + f"{'total':>12s}")
        for sid, per in summary["images_received"].items():
            sent = summary["images_sent"][sid]
            cells = "".join(f"{f'{per.get(c, 0)} ({sent.get(c, 0)})':>12s}" for c in cols)
            tot = f"{sum(per.values())} ({sum(sent.values())})"
            say("    " + f"{sid + ' L' + str(svc_level[sid]):24s}" + cells + f"{tot:>12s}")
        say(f"  plot: {png}   details: {fed.work / 'summary.json'}")
        say("summary: " + json.dumps(summary))
        named = {k: c for k, c in verdict.items() if isinstance(c, dict) and "ok" in c}
        for name, c in named.items():
            seen = json.dumps({k: v for k, v in c.items() if k != "ok"})
            say(f"  check {name}: {'ok' if c['ok'] else 'FAILED'} {seen}")
        if not verdict["ok"]:
            say("demo: FAILED: " + ", ".join(k for k, c in named.items() if not c["ok"]))
        return 0 if verdict["ok"] else 1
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
