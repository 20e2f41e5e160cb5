/**
 * The session loop (paper §5), as openflame.client.session: every ``periodS`` (1 s) a cycle
 * rediscovers when the fix moved past the last discovery's radius, keeps sending to the selected
 * service alone while it stays usable (else fans out to a policy-chosen subset), feeds ``ok``
 * answers to the selector and the stitcher, selects the best usable service, links it into the
 * frame graph and emits the app pose, the map pose and a GeoPose when the map is geo-registered.
 *
 * Usable: discovered now, not quarantined (selector or policy), fewer than
 * ``maxConsecutiveFailures`` failed answers in a row, and a score that is ok, fresh and within
 * ``trustAteM``. An ``ok`` answer whose GeoPose disagrees with its pose and the manifest's signed
 * anchor by more than 0.1 m or 0.5° is dropped. ``shareGps`` is off by default.
 *
 * Events (an EventTarget; ``event.detail`` holds the data): discovered, answer, selected,
 * trust_lost, quarantined, pose, error.
 */
import { mapUpAxis } from "../protocol/manifest.js";
import { distanceM, mapPoseToGeoPose, poseFromWire, poseMatrix, withCameraAxes, type GeoPose } from "../protocol/pose.js";
import type { GpsFix } from "../protocol/localization.js";
import { coverageDistance, type DiscoveredService, type Discoverer, type DiscoveryResult } from "./discovery.js";
import { fanOut, type Frame, type Reply, type Target } from "./fanout.js";
import type { FetchLike } from "./http.js";
import { Policy } from "./policy.js";
import { Selector, type TrustScore } from "./selector.js";
import { FrameGraph, Stitcher } from "./stitcher.js";

export interface CycleReport {
  cycle: number;
  sentTo: string[];
  replies: Reply[];
  selected: string | null;
  appPose: number[] | null; // 4x4 camera-to-app frame
  mapPose: number[] | null; // 4x4 camera-to-map of the selected service
  geopose: GeoPose | null;
  rediscovered: boolean;
  status: "ok" | "not_yet" | "no_services";
}

export interface SessionOptions {
  discoverer: Discoverer;
  nextFrame: () => Promise<Frame>;
  policy?: Policy;
  periodS?: number;
  timeoutS?: number;
  concurrency?: number;
  trustAteM?: number;
  maxConsecutiveFailures?: number;
  tokens?: Record<string, string>;
  shareGps?: boolean;
  geoposeToleranceM?: number;
  geoposeToleranceDeg?: number;
  endpointFor?: (s: DiscoveredService) => string;
  selector?: Selector;
  stitcher?: Stitcher;
  fetch?: FetchLike;
}

export class Session extends EventTarget {
  readonly discoverer: Discoverer;
  readonly nextFrame: () => Promise<Frame>;
  readonly policy: Policy;
  readonly periodS: number;
  readonly timeoutS: number;
  readonly concurrency: number;
  readonly trustAteM: number;
  readonly maxConsecutiveFailures: number;
  readonly tokens: Record<string, string>;
  readonly shareGps: boolean;
  readonly geoposeToleranceM: number;
  readonly geoposeToleranceDeg: number;
  readonly selector: Selector;
  readonly stitcher: Stitcher;
  readonly graph: FrameGraph;
  services = new Map<string, DiscoveredService>();
  discovery: DiscoveryResult | null = null;
  selected: string | null = null;
  cycle = 0;
  private fix: GpsFix | null = null;
  private stopped = false;
  private quarantineSeen = new Set<string>();
  private failures = new Map<string, number>();
  private distance = new Map<string, number>();
  private endpointFor: (s: DiscoveredService) => string;
  private fetchFn: FetchLike | undefined;

  constructor(o: SessionOptions) {
    super();
    this.discoverer = o.discoverer;
    this.nextFrame = o.nextFrame;
    this.policy = o.policy ?? new Policy();
    this.periodS = o.periodS ?? 1.0;
    this.timeoutS = o.timeoutS ?? 1.0;
    this.concurrency = o.concurrency ?? 4;
    this.trustAteM = o.trustAteM ?? 0.5;
    this.maxConsecutiveFailures = o.maxConsecutiveFailures ?? 2;
    this.tokens = o.tokens ?? {};
    this.shareGps = o.shareGps ?? false;
    this.geoposeToleranceM = o.geoposeToleranceM ?? 0.1;
    this.geoposeToleranceDeg = o.geoposeToleranceDeg ?? 0.5;
    this.endpointFor = o.endpointFor ?? ((s) => s.manifest.endpoint.url);
    this.selector = o.selector ?? new Selector();
    this.stitcher = o.stitcher ?? new Stitcher();
    this.graph = new FrameGraph(this.stitcher);
    this.fetchFn = o.fetch;
  }

  private emit(kind: string, detail: Record<string, unknown>): void {
    this.dispatchEvent(new CustomEvent(kind, { detail }));
  }

  stop(): void {
    this.stopped = true;
  }

  /** Run cycles every periodS until stop() (or ``cycles`` cycles). */
  async run(cycles?: number): Promise<void> {
    this.stopped = false;
    while (!this.stopped && (cycles === undefined || this.cycle < cycles)) {
      const t0 = performance.now();
      try {
        await this.step();
      } catch (e) {
        this.emit("error", { message: `${(e as Error).name}: ${(e as Error).message}` });
      }
      const delay = this.periodS * 1000 - (performance.now() - t0);
      if (delay > 0 && !this.stopped) await new Promise((r) => setTimeout(r, delay));
    }
  }

  usable(sid: string | null): boolean {
    if (sid === null || !this.services.has(sid) || this.policy.quarantined.has(sid)) return false;
    if ((this.failures.get(sid) ?? 0) >= this.maxConsecutiveFailures) return false;
    const s = this.selector.score(sid);
    return s.status === "ok" && s.fresh && s.ateM !== null && s.ateM <= this.trustAteM;
  }

  checkGeopose(rep: Reply): Reply {
    const r = rep.response, svc = this.services.get(rep.serviceId);
    if (!rep.ok || !r || !r.geopose || !svc) return rep;
    const mf = svc.manifest.map;
    if (!mf.geo_anchor || !mf.metric_scale) return rep;
    const want = mapPoseToGeoPose(poseFromWire(r.pose!), mf.geo_anchor);
    const got = r.geopose;
    const d = Math.hypot(distanceM(want.position.lat, want.position.lon, got.position.lat, got.position.lon), want.position.h - got.position.h);
    const qa = want.quaternion, qb = got.quaternion;
    const dot = Math.abs(qa.x * qb.x + qa.y * qb.y + qa.z * qb.z + qa.w * qb.w);
    const ang = (2 * Math.acos(Math.min(1, dot)) * 180) / Math.PI;
    if (d <= this.geoposeToleranceM && ang <= this.geoposeToleranceDeg) return rep;
    return { ...rep, response: null, ok: false, error: `geopose disagrees with the pose and the manifest's geo anchor by ${d.toFixed(2)} m, ${ang.toFixed(1)} deg` };
  }

  private moved(fix: GpsFix): boolean {
    const f = this.fix!;
    return distanceM(fix.lat, fix.lon, f.lat, f.lon) > Math.max(f.accuracy_m, 1.0);
  }

  async step(): Promise<CycleReport> {
    this.cycle++;
    const frame = await this.nextFrame();
    this.selector.advance(frame.timestamp);
    let rediscovered = false;
    const fix = frame.gps ?? null;
    if (fix && (this.discovery === null || this.fix === null || this.moved(fix))) {
      this.discovery = await this.discoverer.discover(fix.lat, fix.lon, fix.accuracy_m, this.policy);
      this.services = new Map(this.discovery.services.map((s) => [s.serviceId, s]));
      this.distance = new Map([...this.services].map(([sid, s]) => [sid, coverageDistance(s, fix.lat, fix.lon)]));
      this.fix = fix;
      rediscovered = true;
      this.emit("discovered", { result: this.discovery });
    }
    if (!this.services.size) {
      return this.report({ cycle: this.cycle, sentTo: [], replies: [], selected: null, appPose: null, mapPose: null, geopose: null, rediscovered, status: "no_services" });
    }
    let chosen: string[];
    if (this.usable(this.selected)) {
      chosen = [this.selected!];
    } else {
      const trust = new Map<string, number>();
      for (const s of this.selector.ranking()) if (s.status === "ok" && s.ateM !== null) trust.set(s.serviceId, s.ateM);
      const cands = [...this.services.keys()].filter((s) => !this.selector.isQuarantined(s));
      chosen = this.policy.choose(cands, { trust, distanceM: this.distance });
    }
    const targets: Target[] = chosen.map((s) => ({ serviceId: s, endpoint: this.endpointFor(this.services.get(s)!), token: this.tokens[s] ?? null }));
    let replies = await fanOut(frame, targets, { timeoutS: this.timeoutS, concurrency: this.concurrency, shareGps: this.shareGps, ...(this.fetchFn ? { fetch: this.fetchFn } : {}) });
    replies = replies.map((r) => this.checkGeopose(r));
    for (const rep of replies) {
      this.emit("answer", { reply: rep });
      this.failures.set(rep.serviceId, rep.ok ? 0 : (this.failures.get(rep.serviceId) ?? 0) + 1);
      if (!rep.ok) continue;
      const r = rep.response!;
      const pose = poseMatrix(withCameraAxes(poseFromWire(r.pose!), "opencv"));
      const mf = this.services.get(rep.serviceId)!.manifest.map;
      this.selector.add(rep.serviceId, frame.timestamp, frame.vioPose, pose, r.confidence!.value, { metricScale: mf.metric_scale });
      this.stitcher.add(rep.serviceId, frame.vioPose, pose, { metricScale: mf.metric_scale, mapUp: mapUpAxis(mf) });
    }
    for (const [sid, why] of this.selector.quarantined) {
      if (!this.quarantineSeen.has(sid)) {
        this.quarantineSeen.add(sid);
        this.emit("quarantined", { serviceId: sid, reason: why });
      }
    }
    if (this.selected !== null && !this.usable(this.selected)) {
      this.emit("trust_lost", { serviceId: this.selected, score: this.selector.score(this.selected) });
      this.selected = null;
    }
    if (this.selected === null) {
      const best: TrustScore | null = this.selector.best((id) => this.usable(id));
      if (best && this.graph.use(best.serviceId)) {
        this.selected = best.serviceId;
        this.emit("selected", { serviceId: best.serviceId, score: best });
      }
    }
    let appPose: number[] | null = null, mapPose: number[] | null = null, geo: GeoPose | null = null;
    if (this.selected !== null) {
      appPose = this.graph.appPose(frame.vioPose);
      const X = this.stitcher.mapFromVio(this.selected);
      if (X) {
        mapPose = X.applyPose(frame.vioPose);
        const mf = this.services.get(this.selected)!.manifest.map;
        if (mf.geo_anchor) {
          const R = [mapPose[0]!, mapPose[1]!, mapPose[2]!, mapPose[4]!, mapPose[5]!, mapPose[6]!, mapPose[8]!, mapPose[9]!, mapPose[10]!];
          geo = mapPoseToGeoPose({ R, t: [mapPose[3]!, mapPose[7]!, mapPose[11]!], cameraAxes: "opencv" }, mf.geo_anchor, mf.metric_scale ? 1 : 1 / X.s);
        }
      }
    }
    return this.report({ cycle: this.cycle, sentTo: chosen, replies, selected: this.selected, appPose, mapPose, geopose: geo, rediscovered, status: appPose ? "ok" : "not_yet" });
  }

  private report(r: CycleReport): CycleReport {
    this.emit("pose", { report: r });
    return r;
  }
}
