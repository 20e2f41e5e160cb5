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
   GeoPose when that map is geo-registered.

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

from openflame.protocol import covering
from openflame.protocol.geodesy import distance_m
from openflame.protocol.localization import GpsFix
from openflame.protocol.pose import GeoPose, RigidPose, map_pose_to_geopose

from .discovery import DiscoveredService, Discoverer, DiscoveryResult
from .fanout import Backoff, Frame, Reply, Target, fan_out
from .policy import Policy
from .selector import Selector
from .stitcher import FrameGraph, Stitcher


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

    async def step(self) -> CycleReport:
        self.cycle += 1
        frame = await self.next_frame()
        self.selector.advance(frame.timestamp)
        rediscovered = False
        fix = frame.gps
        if fix is not None and (
            self.discovery is None or self._fix is None or self._moved(fix)
        ):
            self.discovery = await self.discoverer.discover(fix.lat, fix.lon, fix.accuracy_m, self.policy)
            self.services = {s.service_id: s for s in self.discovery.services}
            self._distance = {
                sid: covering.coverage_distance_m(s.manifest.coverage.shape(), fix.lat, fix.lon)
                for sid, s in self.services.items()
            }
            self._fix, rediscovered = fix, True
            self._emit("discovered", result=self.discovery)
        if not self.services:
            return CycleReport(self.cycle, [], [], None, None, None, None, rediscovered, "no_services")

        if self.usable(self.selected) and not self.backoff.remaining(self.selected):  # type: ignore[arg-type]
            chosen = [self.selected]
        else:
            trust = {s.service_id: s.ate_m for s in self.selector.ranking() if s.status == "ok" and s.ate_m is not None}
            cands = [
                s for s in self.services if not self.selector.is_quarantined(s) and not self.backoff.remaining(s)
            ]
            chosen = self.policy.choose(cands, trust=trust, distance_m=self._distance)
        where = self.endpoint_for or (lambda svc: svc.manifest.endpoint.url)
        targets = [Target(s, where(self.services[s]), self.tokens.get(s)) for s in chosen]
        replies = await fan_out(
            self.http, frame, targets, timeout_s=self.timeout_s, concurrency=self.concurrency, share_gps=self.share_gps,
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
        report = CycleReport(self.cycle, chosen, replies, self.selected, app_pose, map_pose, geo, rediscovered, status)
        self._emit("pose", report=report)
        return report
