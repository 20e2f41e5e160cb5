"""The session loop: discover, fan out, trust, select, stitch, report (paper §5).

Every ``period_s`` (1 s by default) a cycle:

1. rediscovers when there is no discovery yet or the GPS fix has moved past the radius of the
   last discovery;
2. keeps sending to the selected service alone while it stays *usable*; otherwise fans out to
   a policy-chosen subset (privacy budget);
3. feeds every ``ok`` answer to the selector and the stitcher, and moves the selector's clock
   to the frame's timestamp (answers older than its horizon leave every window);
4. selects the best *usable* service, linking it into the frame graph (one continuous app frame);
5. emits the device pose in the app frame, the map pose in the selected service's map, and a
   GeoPose when that map is geo-registered, with the level it is on when the service has levels.

**Floors** (protocol 1.3, docs/app-guide.md "Floors"). What the device knows of its height (the
fix's ``altitude_m`` and ``vertical_accuracy_m``, or a level the app names with
:meth:`Session.name_level`) goes to discovery, which leaves out the services on floors the
device cannot be on (docs/protocol.md §8.2). Between fixes the VIO carries the height: the
session keeps the VIO's height (along ``vio_up``, or the selected map's up axis seen in the VIO
frame) at the last discovery, and when it has moved more than ``floor_change_m`` (half a
storey: stairs, an elevator) it shifts the altitude (or the named level) by that much and
rediscovers. The service of the floor left is then no longer discovered, so no frame goes to it,
and the session fans out to the new floor's services and selects among them as the selector's
window fills (three answers). A fix's altitude replaces the VIO-carried one when it is a new
value whose vertical accuracy is no worse.

A service is usable when it is discovered now, not quarantined (by the selector or the policy),
has fewer than ``max_consecutive_failures`` failed answers in a row, and has a score that is
``ok``, fresh (it answered within the selector's ``fresh_s``) and within ``trust_ate_m``. A
service that fails, leaves the discovery or falls silent therefore never blocks another: the
best usable one is taken, whatever stale scores others still hold.

Apps subscribe to events with :meth:`Session.on` (``"*"`` for all): ``discovered``, ``answer``,
``selected``, ``trust_lost``, ``quarantined``, ``pose``, ``error``.
"""

from __future__ import annotations

import asyncio
import math
from collections import defaultdict
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

import httpx
import numpy as np

from openflame.protocol import covering, levels
from openflame.protocol.geodesy import distance_m
from openflame.protocol.localization import GpsFix
from openflame.protocol.pose import GeoPose, RigidPose, map_pose_to_geopose

from .discovery import DiscoveredService, Discoverer, DiscoveryResult
from .fanout import Backoff, Frame, Reply, Target, fan_out
from .policy import Policy
from .selector import Selector
from .stitcher import FrameGraph, Stitcher


def _vertical_moved(a: levels.Vertical | None, b: levels.Vertical | None, tol_m: float = 0.5) -> bool:
    """Whether what the device knows of its height changed enough to rediscover: a named level, a
    datum, an altitude appearing or going, or an altitude or accuracy moving by more than ``tol_m``."""
    if a is None or b is None:
        return (a is None) != (b is None)
    if a.level != b.level or a.datum != b.datum:
        return True
    for x, y in ((a.altitude_m, b.altitude_m), (a.vertical_accuracy_m, b.vertical_accuracy_m)):
        if (x is None) != (y is None) or (x is not None and y is not None and abs(x - y) > tol_m):
            return True
    return False


@dataclass(frozen=True)
class Event:
    kind: str
    data: dict[str, Any]


@dataclass
class CycleReport:
    cycle: int
    sent_to: list[str]
    replies: list[Reply]
    selected: str | None
    app_pose: np.ndarray | None  # 4x4 camera-to-app frame
    map_pose: np.ndarray | None  # 4x4 camera-to-map of the selected service
    geopose: GeoPose | None
    rediscovered: bool
    status: str  # ok | not_yet | no_services
    level: levels.LevelRef | None = None  # the level of the selected service the pose is on
    floor_change: float | None = None  # metres the VIO rose (or fell) when this cycle saw a floor change


@dataclass
class Session:
    discoverer: Discoverer
    http: httpx.AsyncClient
    next_frame: Callable[[], Awaitable[Frame]]  # the app's camera + VIO + GPS
    policy: Policy = field(default_factory=Policy)
    period_s: float = 1.0
    timeout_s: float = 1.0
    concurrency: int = 4
    trust_ate_m: float = 0.5
    # The selected service keeps the frames only while it answers: this many failed answers in a
    # row (the device walked out of its map, or it is down) drop its trust and fan out again.
    max_consecutive_failures: int = 2
    tokens: dict[str, str] = field(default_factory=dict)
    # Send the GPS fix with each frame (a node may then refuse out-of-coverage frames early). Off
    # by default: the image already goes to the node, the fix is more than it needs.
    share_gps: bool = False
    # An answer's GeoPose may differ from the one its pose and the manifest's signed geo anchor
    # give by this much at most; beyond, the answer is dropped (the node and its manifest disagree).
    geopose_tolerance_m: float = 0.1
    geopose_tolerance_deg: float = 0.5
    # Where to send a service's frames; default its manifest endpoint (override for a tunnel or proxy).
    endpoint_for: Callable[[DiscoveredService], str] | None = None
    selector: Selector = field(default_factory=Selector)
    stitcher: Stitcher = field(default_factory=Stitcher)
    # A level the app names (building id of a manifest, ordinal); see name_level().
    level: levels.NamedLevel | None = None
    # The VIO's vertical displacement since the last discovery that counts as a floor change: half
    # a storey of 3 to 3.5 m.
    floor_change_m: float = 1.5
    # The VIO frame's up axis (ARKit, ARCore and WebXR: +y, (0, 1, 0)). None: the selected map's
    # up axis carried into the VIO frame by the stitcher (known once a gravity-aligned map answered).
    vio_up: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        self.graph = FrameGraph(self.stitcher)
        self.services: dict[str, DiscoveredService] = {}
        self.discovery: DiscoveryResult | None = None
        self._fix: GpsFix | None = None
        self._subs: dict[str, list[Callable[[Event], None]]] = defaultdict(list)
        self.selected: str | None = None
        self.cycle = 0
        self._stop = asyncio.Event()
        self._quarantine_seen: set[str] = set()
        self._failures: dict[str, int] = defaultdict(int)
        self._distance: dict[str, float] = {}
        self.backoff = Backoff()  # services that answered 503 / 429 with Retry-After: not sent to until then
        self.vertical: levels.Vertical | None = None  # what discovery was last given
        self._anchor: levels.Vertical | None = None  # from the last fix (or the level named)
        self._vio_h0: float | None = None  # the VIO height when the anchor was taken
        self._last_dz = 0.0  # the VIO displacement from the anchor at the last discovery
        self._seen_up: np.ndarray | None = None  # the VIO frame's up axis, as the selected map showed it
        self._known_levels: dict[str, dict[int, Any]] = {}  # building id -> ordinal -> Level, as discovered
        self._fix_alt: tuple[float | None, float | None] = (None, None)  # the fix altitude the estimate came from
        self._rediscover = False

    def name_level(self, building: str | None, ordinal: int | None = None) -> None:
        """Name the level the device is on (a manifest's building id and an ordinal), or None to
        stop naming one: discovery keeps that building's services of that level only (and every
        service without levels). Takes effect at the next cycle."""
        self.level = None if building is None else levels.NamedLevel(building, int(ordinal or 0))
        self._rediscover = True

    # ------------------------------------------------------------------ events

    def on(self, kind: str, callback: Callable[[Event], None]) -> None:
        self._subs[kind].append(callback)

    def _emit(self, kind: str, **data: Any) -> None:
        ev = Event(kind, data)
        for cb in [*self._subs.get(kind, []), *self._subs.get("*", [])]:
            cb(ev)

    # ------------------------------------------------------------------ loop

    def stop(self) -> None:
        self._stop.set()

    async def run(self, cycles: int | None = None) -> None:
        """Run cycles every ``period_s`` until :meth:`stop` (or ``cycles`` cycles)."""
        loop = asyncio.get_running_loop()
        while not self._stop.is_set() and (cycles is None or self.cycle < cycles):
            t0 = loop.time()
            try:
                await self.step()
            except Exception as e:  # a failed cycle is reported; the loop goes on
                self._emit("error", message=f"{type(e).__name__}: {e}")
            delay = self.period_s - (loop.time() - t0)
            if delay > 0:
                try:
                    await asyncio.wait_for(self._stop.wait(), delay)
                except TimeoutError:
                    pass

    def usable(self, sid: str | None) -> bool:
        """Whether ``sid`` may be selected now (see the module docstring)."""
        if sid is None or sid not in self.services or sid in self.policy.quarantined:
            return False
        if self._failures[sid] >= self.max_consecutive_failures:
            return False
        s = self.selector.score(sid)
        return s.status == "ok" and s.fresh and s.ate_m is not None and s.ate_m <= self.trust_ate_m

    def _check_geopose(self, rep: Reply) -> Reply:
        """An ``ok`` answer whose GeoPose disagrees with its own pose and the manifest's geo anchor
        becomes an error: the node's map and the registry-signed anchor are not the same."""
        r, svc = rep.response, self.services.get(rep.service_id)
        if not rep.ok or r is None or r.geopose is None or svc is None:
            return rep
        mf = svc.manifest.map
        if mf.geo_anchor is None or not mf.metric_scale:
            return rep
        want = map_pose_to_geopose(RigidPose.from_wire(r.pose), mf.geo_anchor)
        got = r.geopose
        d = math.hypot(
            distance_m(want.position.lat, want.position.lon, got.position.lat, got.position.lon),
            want.position.h - got.position.h,
        )
        qa = np.array([want.quaternion.x, want.quaternion.y, want.quaternion.z, want.quaternion.w])
        qb = np.array([got.quaternion.x, got.quaternion.y, got.quaternion.z, got.quaternion.w])
        ang = math.degrees(2.0 * math.acos(min(1.0, abs(float(qa @ qb)))))
        if d <= self.geopose_tolerance_m and ang <= self.geopose_tolerance_deg:
            return rep
        why = f"geopose disagrees with the pose and the manifest's geo anchor by {d:.2f} m, {ang:.1f} deg"
        return Reply(rep.service_id, None, why, rep.elapsed_ms)

    def _moved(self, fix: GpsFix) -> bool:
        """The fix has moved past the last discovery's accuracy radius (at least 1 m)."""
        assert self._fix is not None
        return distance_m(fix.lat, fix.lon, self._fix.lat, self._fix.lon) > max(self._fix.accuracy_m, 1.0)

    # ------------------------------------------------------------------ floors

    def _up(self) -> np.ndarray | None:
        """The up axis in VIO coordinates: ``vio_up``, else the selected map's up carried into VIO."""
        if self.vio_up is not None:
            u = np.asarray(self.vio_up, float)
            return u / np.linalg.norm(u)
        sid = self.selected
        up = self.services[sid].manifest.map.up_axis() if sid is not None and sid in self.services else None
        X = self.stitcher.map_from_vio(sid) if up is not None else None
        if up is not None and X is not None:
            u = X.R.T @ np.asarray(up, float)  # map-from-VIO rotation: VIO = R^T map
            self._seen_up = u / np.linalg.norm(u)
        return self._seen_up  # the VIO frame's up does not change: the last one seen holds between services

    def _vio_height(self, vio_pose: np.ndarray, up: np.ndarray | None) -> float | None:
        return None if up is None else float(up @ vio_pose[:3, 3])

    def _fix_vertical(self, fix: GpsFix) -> levels.Vertical:
        return levels.Vertical(
            fix.altitude_m, fix.vertical_accuracy_m, fix.altitude_datum or "wgs84-ellipsoid", self.level
        )

    def _current(self, vh: float | None) -> levels.Vertical | None:
        """What the device knows of its height now: the anchor, shifted by the VIO's displacement
        since it was taken once that is beyond ``floor_change_m``."""
        a = self._anchor
        if a is None or vh is None or self._vio_h0 is None:
            return a
        dz = vh - self._vio_h0
        return a if abs(dz) <= self.floor_change_m else self._shifted(a, dz)

    def _shifted(self, v: levels.Vertical, dz: float) -> levels.Vertical:
        """``v`` moved up by ``dz`` metres: the altitude shifted (its accuracy grown by 5 % of the
        climb: VIO's vertical drift), a named level moved to the level of its building that holds
        its middle plus ``dz`` (among the levels every discovery so far showed; dropped when none does)."""
        alt = None if v.altitude_m is None else v.altitude_m + dz
        vacc = None if v.vertical_accuracy_m is None else v.vertical_accuracy_m + 0.05 * abs(dz)
        named = v.level
        if named is not None:
            known = self._known_levels.get(named.building, {})
            here = known.get(named.ordinal)
            named = None
            if here is not None:
                target = (here.altitude.min_m + here.altitude.max_m) / 2 + dz
                for lv in known.values():
                    if lv.altitude.datum == here.altitude.datum and lv.altitude.min_m <= target < lv.altitude.max_m:
                        named = levels.NamedLevel(v.level.building, lv.ordinal)  # type: ignore[union-attr]
        return levels.Vertical(alt, vacc, v.datum, named)

    def may_send(self, sid: str) -> bool:
        """The privacy budget's floor rule: never an image to a service on a floor the device
        cannot be on (by what the session knows of its height now)."""
        svc = self.services.get(sid)
        return svc is not None and not levels.coverage_verdict(svc.manifest.coverage, self.vertical).excluded

    def level_of(self, sid: str, geo: GeoPose | None) -> levels.LevelRef | None:
        """The level of service ``sid`` a pose is on (by the GeoPose's height when the levels are
        in its datum, WGS 84 ellipsoidal, else by what the session knows of its height)."""
        svc = self.services.get(sid)
        if svc is None:
            return None
        h = geo.position.h if geo is not None else None
        return levels.level_at(svc.manifest.coverage, h, "wgs84-ellipsoid", self.vertical)

    async def step(self) -> CycleReport:
        self.cycle += 1
        frame = await self.next_frame()
        self.selector.advance(frame.timestamp)
        rediscovered = False
        fix = frame.gps
        up = self._up()
        vh = self._vio_height(frame.vio_pose, up)
        floor_dz: float | None = None
        anchor_changed = False
        if fix is not None:
            fv = self._fix_vertical(fix)
            new_alt = fix.altitude_m is not None and (fix.altitude_m, fix.vertical_accuracy_m) != self._fix_alt
            cur = self._current(vh)
            if self._anchor is None or (
                new_alt
                and (
                    cur is None
                    or cur.vertical_accuracy_m is None
                    or (fv.vertical_accuracy_m is not None and fv.vertical_accuracy_m <= cur.vertical_accuracy_m)
                )
            ):
                self._anchor, self._vio_h0, anchor_changed = fv, vh, True
                self._fix_alt = (fix.altitude_m, fix.vertical_accuracy_m)
        if self._rediscover:  # the app named a level (or stopped naming one)
            base = self._current(vh) or levels.Vertical()
            self._anchor = levels.Vertical(base.altitude_m, base.vertical_accuracy_m, base.datum, self.level)
            self._vio_h0, anchor_changed = vh, True
        if self._vio_h0 is None and vh is not None and self._anchor is not None:
            self._vio_h0 = vh  # the up axis became known (a gravity-aligned map answered): heights count from here
        dz = 0.0 if vh is None or self._vio_h0 is None else vh - self._vio_h0
        fc = self.floor_change_m
        if not anchor_changed and (abs(dz) > fc or abs(self._last_dz) > fc) and abs(dz - self._last_dz) > 0.25:
            floor_dz = dz
        vertical = self._current(vh)
        if vertical is not None:
            self.level = vertical.level
        if floor_dz is not None:
            self._emit("floor_change", dz_m=floor_dz, vertical=vertical)
        here = fix or self._fix  # a frame without a fix rediscovers a floor change at the last one
        if here is not None and (
            self.discovery is None
            or self._fix is None
            or (fix is not None and self._moved(fix))
            or self._rediscover
            or floor_dz is not None
            or _vertical_moved(vertical, self.vertical)
        ):
            fix = here
            self._rediscover = False
            self.vertical, self._last_dz = vertical, dz
            # Only a vertical that says something is passed: a discoverer of the app's own from
            # before levels (four arguments) keeps working while the device knows no height.
            known = vertical is not None and (vertical.altitude_m is not None or vertical.level is not None)
            kw = {"vertical": vertical} if known else {}
            self.discovery = await self.discoverer.discover(fix.lat, fix.lon, fix.accuracy_m, self.policy, **kw)
            self.services = {s.service_id: s for s in self.discovery.services}
            for svc in self.services.values():  # every level seen of each building, for named-level shifts
                c = svc.manifest.coverage
                if c.building is not None:
                    for lv in c.levels or []:
                        self._known_levels.setdefault(c.building.id, {}).setdefault(lv.ordinal, lv)
            self._distance = {
                sid: covering.coverage_distance_m(s.manifest.coverage.shape(), fix.lat, fix.lon)
                for sid, s in self.services.items()
            }
            self._fix, rediscovered = fix, True
            self._emit("discovered", result=self.discovery)
        if not self.services:
            return CycleReport(
                self.cycle, [], [], None, None, None, None, rediscovered, "no_services", floor_change=floor_dz
            )

        if self.usable(self.selected) and not self.backoff.remaining(self.selected):  # type: ignore[arg-type]
            chosen = [self.selected]
        else:
            trust = {s.service_id: s.ate_m for s in self.selector.ranking() if s.status == "ok" and s.ate_m is not None}
            cands = [s for s in self.services if not self.selector.is_quarantined(s) and not self.backoff.remaining(s)]
            rank = {sid: svc.level.rank if svc.level else 1 for sid, svc in self.services.items()}
            chosen = self.policy.choose(cands, trust=trust, distance_m=self._distance, level_rank=rank)
        chosen = [sid for sid in chosen if sid is not None and self.may_send(sid)]
        where = self.endpoint_for or (lambda svc: svc.manifest.endpoint.url)
        targets = [Target(s, where(self.services[s]), self.tokens.get(s)) for s in chosen]
        replies = await fan_out(
            self.http,
            frame,
            targets,
            timeout_s=self.timeout_s,
            concurrency=self.concurrency,
            share_gps=self.share_gps,
            backoff=self.backoff,
        )
        replies = [self._check_geopose(rep) for rep in replies]

        for rep in replies:
            self._emit("answer", reply=rep)
            self._failures[rep.service_id] = 0 if rep.ok else self._failures[rep.service_id] + 1
            if not rep.ok:
                continue
            r = rep.response
            pose = RigidPose.from_wire(r.pose).with_camera_axes("opencv").matrix()
            metric = self.services[rep.service_id].manifest.map.metric_scale
            self.selector.add(
                rep.service_id, frame.timestamp, frame.vio_pose, pose, r.confidence.value, metric_scale=metric
            )
            up = self.services[rep.service_id].manifest.map.up_axis()
            self.stitcher.add(rep.service_id, frame.vio_pose, pose, metric_scale=metric, map_up=up)
        for sid, why in self.selector.quarantined.items():
            if sid not in self._quarantine_seen:
                self._quarantine_seen.add(sid)
                self._emit("quarantined", service_id=sid, reason=why)

        if self.selected is not None and not self.usable(self.selected):
            self._emit("trust_lost", service_id=self.selected, score=self.selector.score(self.selected))
            self.selected = None
        if self.selected is None:
            best = self.selector.best(self.usable)
            if best is not None and self.graph.use(best.service_id):
                self.selected = best.service_id
                self._emit("selected", service_id=best.service_id, score=best)

        app_pose = map_pose = geo = None
        if self.selected is not None:
            app_pose = self.graph.app_pose(frame.vio_pose)
            X = self.stitcher.map_from_vio(self.selected)
            if X is not None:
                map_pose = X.apply_pose(frame.vio_pose)
                mf = self.services[self.selected].manifest.map
                if mf.geo_anchor is not None:
                    geo = map_pose_to_geopose(
                        RigidPose(map_pose[:3, :3], map_pose[:3, 3]),
                        mf.geo_anchor,
                        1.0 if mf.metric_scale else 1.0 / X.s,
                    )
        status = "ok" if app_pose is not None else "not_yet"
        level = self.level_of(self.selected, geo) if self.selected is not None else None
        report = CycleReport(
            self.cycle, chosen, replies, self.selected, app_pose, map_pose, geo, rediscovered, status, level, floor_dz
        )
        self._emit("pose", report=report)
        return report
