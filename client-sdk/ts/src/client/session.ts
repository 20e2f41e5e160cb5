/**
 * The session loop (paper §5), as openflame.client.session: every ``periodMs`` (1000 ms) a cycle
 * rediscovers when the fix moved past the last discovery's radius, or when the last discovery
 * failed or was partial (after 1, 2, 4 ... cycles, at most ``maxDiscoveryBackoffCycles``), keeps
 * sending to the selected service alone while it stays usable (else fans out to a policy-chosen
 * subset), feeds ``ok`` answers to the selector and the stitcher, selects the best usable service,
 * links it into the frame graph and emits the app pose, the map pose and a GeoPose when the map
 * is geo-registered.
 *
 * Usable: discovered now, not quarantined (selector or policy), fewer than
 * ``maxConsecutiveFailures`` failed answers in a row, and a score that is ok, fresh and within
 * ``trustAteM``. An ``ok`` answer whose GeoPose disagrees with its pose and the manifest's signed
 * anchor by more than 0.1 m or 0.5° is dropped. A node's 503 with Retry-After benches it for that
 * long (at most 300 s). ``shareGps`` is off by default.
 *
 * Events (typed: ``SessionEventMap``; ``event.detail`` holds the data): discovered, answer,
 * selected, trustLost, quarantined, pose, summary, warning, error.
 *
 * Floors (protocol 1.3): the fix's ``altitude_m`` and ``vertical_accuracy_m``, or a level the app
 * names (``nameLevel``), go to discovery, which leaves out services on floors the device cannot be
 * on. Between fixes the VIO carries the height (along ``vioUp``, default +y as in WebXR, ARKit and
 * ARCore; null: the selected map's up seen in the VIO frame); when it has moved more than
 * ``floorChangeM`` (1.5 m) from the last fix the altitude (or the named level) is shifted by that
 * much and discovery reruns, so the floor left gets no more frames. Event: floorChange.
 *
 * Times in the public API are milliseconds (``FrameInput.time``, ``periodMs``, ``timeoutMs``);
 * the selector and the wire keep seconds inside.
 */
import * as levels from "../protocol/levels.js";
import { mapUpAxis, type Level } from "../protocol/manifest.js";
import { distanceM, mapPoseToGeoPose, poseFromWire, poseMatrix, withCameraAxes, type GeoPose } from "../protocol/pose.js";
import type { GpsFix } from "../protocol/localization.js";
import { coverageDistance, type DiscoveredService, type Discoverer, type DiscoveryError, type DiscoveryResult } from "./discovery.js";
import { fanOut, type Reply, type Target } from "./fanout.js";
import { frameSeconds, looksTransposed, vioPoseRowMajor, type FrameInput } from "./frame.js";
import type { FetchLike } from "./http.js";
import { Policy } from "./policy.js";
import { Selector, type TrustScore } from "./selector.js";
import { FrameGraph, Stitcher } from "./stitcher.js";

export type CycleStatus = "ok" | "not_yet" | "no_services";

export interface CycleReport {
  cycle: number;
  /** The frame's time, milliseconds. */
  time: number;
  sentTo: string[];
  replies: Reply[];
  selected: string | null;
  appPose: number[] | null; // 4x4 row-major camera-to-app frame, OpenCV camera axes
  mapPose: number[] | null; // 4x4 row-major camera-to-map of the selected service
  geopose: GeoPose | null;
  rediscovered: boolean;
  status: CycleStatus;
  /** The level of the selected service the pose is on (its building id, ordinal and name). */
  level?: levels.LevelRef | null;
  /** Metres the VIO rose (or fell) from the last fix when this cycle saw a floor change. */
  floorChange?: number | null;
}

/** What ``Session.localize`` answers for one frame. */
export interface LocalizeResult extends CycleReport {
  /** The selected service's answer to this frame (null: not asked this cycle, or none selected). */
  answer: Reply | null;
}

/** What an app's UI can show: a service found and trusted, found but not (yet) trusted, none
 * here (a complete discovery found nothing), or still searching (no fix yet, or discovery failed
 * and is being retried). */
export type SummaryState = "trusted" | "poor" | "none" | "searching";

export type WarningKind = "time_unit" | "pose_layout";

export type SessionError =
  | { source: "discovery"; message: string; errors: DiscoveryError[]; result: DiscoveryResult; retryInCycles: number }
  | { source: "cycle"; message: string; cause: unknown };

export interface SessionEventDetails {
  discovered: { result: DiscoveryResult };
  answer: { reply: Reply };
  selected: { serviceId: string; score: TrustScore };
  trustLost: { serviceId: string; score: TrustScore };
  quarantined: { serviceId: string; reason: string };
  pose: { report: CycleReport };
  summary: { state: SummaryState; serviceId: string | null; services: number };
  warning: { kind: WarningKind; message: string };
  error: SessionError;
  floorChange: { dzM: number; vertical: levels.Vertical | null };
}

/** The session's events, for ``addEventListener`` (each a ``CustomEvent`` with a typed ``detail``). */
export type SessionEventMap = { [K in keyof SessionEventDetails]: CustomEvent<SessionEventDetails[K]> };

export interface SessionOptions {
  discoverer: Discoverer;
  /** For ``run()``: where each cycle's frame comes from (``localize(frame)`` needs none). */
  nextFrame?: () => Promise<FrameInput>;
  policy?: Policy;
  /** Between the starts of two cycles of ``run()``, milliseconds; default 1000. */
  periodMs?: number;
  /** Per localization request, milliseconds; default 1000. */
  timeoutMs?: number;
  /** @deprecated seconds; use ``periodMs``. */
  periodS?: number;
  /** @deprecated seconds; use ``timeoutMs``. */
  timeoutS?: number;
  /** The longest wait between two tries of a failed discovery, in cycles; default 30. */
  maxDiscoveryBackoffCycles?: number;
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
  /** The wall clock the time-unit check compares frame times with (ms); default performance.now. */
  now?: () => number;
  /** A level the app names (a manifest's building id and an ordinal). */
  level?: levels.NamedLevel | null;
  /** The VIO displacement that counts as a floor change, metres; default 1.5 (half a storey). */
  floorChangeM?: number;
  /** The VIO frame's up axis; default [0, 1, 0] (WebXR, ARKit, ARCore); null: from the selected map. */
  vioUp?: [number, number, number] | null;
}

/** Options of a call that waits: ``signal`` aborts it (it rejects with ``signal.reason``);
 * ``deadlineMs`` bounds the whole call, discovery and localization requests together (what has
 * not answered by then counts as a timeout). */
export interface WaitOptions {
  signal?: AbortSignal;
  deadlineMs?: number;
}

export type Listener<E> = ((ev: E) => void) | { handleEvent(ev: E): void };

/** Whether what the device knows of its height changed enough to rediscover (as the Python session). */
function verticalMoved(a: levels.Vertical | null, b: levels.Vertical | null, tolM = 0.5): boolean {
  if (!a || !b) return (a === null) !== (b === null);
  if ((a.level?.building ?? null) !== (b.level?.building ?? null) || (a.level?.ordinal ?? null) !== (b.level?.ordinal ?? null)) return true;
  if ((a.datum ?? "wgs84-ellipsoid") !== (b.datum ?? "wgs84-ellipsoid")) return true;
  for (const [x, y] of [[a.altitudeM, b.altitudeM], [a.verticalAccuracyM, b.verticalAccuracyM]] as const) {
    if ((x == null) !== (y == null) || (x != null && y != null && Math.abs(x - y) > tolM)) return true;
  }
  return false;
}

export class Session extends EventTarget {
  readonly discoverer: Discoverer;
  readonly nextFrame: (() => Promise<FrameInput>) | null;
  readonly policy: Policy;
  readonly periodMs: number;
  readonly timeoutMs: number;
  readonly maxDiscoveryBackoffCycles: number;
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
  /** The cycle at which a failed or partial discovery is tried again (null: none pending). */
  discoveryRetryAt: number | null = null;
  private discoveryFailures = 0;
  private fix: GpsFix | null = null;
  private stopped = false;
  private quarantineSeen = new Set<string>();
  private failures = new Map<string, number>();
  private benchedUntil = new Map<string, number>();
  private distance = new Map<string, number>();
  private endpointFor: (s: DiscoveredService) => string;
  private fetchFn: FetchLike | undefined;
  private now: () => number;
  private lastTimes: { frameMs: number; wallMs: number } | null = null;
  private warned = new Set<WarningKind>();
  private lastSummary: string | null = null;
  level: levels.NamedLevel | null;
  readonly floorChangeM: number;
  readonly vioUp: [number, number, number] | null;
  /** What discovery was last given. */
  vertical: levels.Vertical | null = null;
  private anchor: levels.Vertical | null = null;
  private vioH0: number | null = null;
  private lastDz = 0;
  private fixAlt: string | null = null;
  private seenUp: [number, number, number] | null = null;
  private rediscoverFlag = false;
  private knownLevels = new Map<string, Map<number, Level>>();

  constructor(o: SessionOptions) {
    super();
    this.discoverer = o.discoverer;
    this.nextFrame = o.nextFrame ?? null;
    this.policy = o.policy ?? new Policy();
    this.periodMs = o.periodMs ?? (o.periodS !== undefined ? o.periodS * 1000 : 1000);
    this.timeoutMs = o.timeoutMs ?? (o.timeoutS !== undefined ? o.timeoutS * 1000 : 1000);
    this.maxDiscoveryBackoffCycles = o.maxDiscoveryBackoffCycles ?? 30;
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
    this.now = o.now ?? (() => performance.now());
    this.level = o.level ?? null;
    this.floorChangeM = o.floorChangeM ?? 1.5;
    this.vioUp = o.vioUp === undefined ? [0, 1, 0] : o.vioUp;
  }

  /** Name the level the device is on (a manifest's building id and an ordinal), or null to stop
   * naming one; takes effect at the next cycle. */
  nameLevel(building: string | null, ordinal = 0): void {
    this.level = building === null ? null : { building, ordinal };
    this.rediscoverFlag = true;
  }

  /** The privacy budget's floor rule: never an image to a service on a floor the device cannot be on. */
  maySend(sid: string): boolean {
    const svc = this.services.get(sid);
    if (!svc) return false;
    const c = svc.manifest.coverage;
    return levels.levelVerdict(c.building?.id ?? null, c.levels ?? null, this.vertical).verdict !== "excluded";
  }

  private up(): [number, number, number] | null {
    if (this.vioUp) {
      const n = Math.hypot(...this.vioUp);
      return [this.vioUp[0] / n, this.vioUp[1] / n, this.vioUp[2] / n];
    }
    const sid = this.selected;
    const svc = sid !== null ? this.services.get(sid) : undefined;
    const u = svc ? mapUpAxis(svc.manifest.map) : null;
    const X = u && sid !== null ? this.stitcher.mapFromVio(sid) : null;
    if (u && X) {
      const R = X.R; // map-from-VIO rotation, row-major: VIO up = R^T u
      const v: [number, number, number] = [R[0]! * u[0] + R[3]! * u[1] + R[6]! * u[2], R[1]! * u[0] + R[4]! * u[1] + R[7]! * u[2], R[2]! * u[0] + R[5]! * u[1] + R[8]! * u[2]];
      const n = Math.hypot(...v);
      this.seenUp = [v[0] / n, v[1] / n, v[2] / n];
    }
    return this.seenUp;
  }

  private shifted(v: levels.Vertical, dz: number): levels.Vertical {
    const alt = v.altitudeM == null ? null : v.altitudeM + dz;
    const vacc = v.verticalAccuracyM == null ? null : v.verticalAccuracyM + 0.05 * Math.abs(dz);
    let named: levels.NamedLevel | null = null;
    if (v.level) {
      const known = this.knownLevels.get(v.level.building) ?? new Map<number, Level>();
      const here = known.get(v.level.ordinal);
      if (here) {
        const target = (here.altitude.min_m + here.altitude.max_m) / 2 + dz;
        for (const l of known.values()) {
          if (l.altitude.datum === here.altitude.datum && l.altitude.min_m <= target && target < l.altitude.max_m) named = { building: v.level.building, ordinal: l.ordinal };
        }
      }
    }
    return { altitudeM: alt, verticalAccuracyM: vacc, datum: v.datum ?? "wgs84-ellipsoid", level: named };
  }

  private current(vh: number | null): levels.Vertical | null {
    const a = this.anchor;
    if (!a || vh === null || this.vioH0 === null) return a;
    const dz = vh - this.vioH0;
    return Math.abs(dz) <= this.floorChangeM ? a : this.shifted(a, dz);
  }

  /** The level of service ``sid`` a pose is on (by the GeoPose's height, else what the session knows of its height). */
  levelOf(sid: string, geo: GeoPose | null): levels.LevelRef | null {
    const svc = this.services.get(sid);
    return svc ? levels.levelAt(svc.manifest.coverage, geo ? geo.position.h : null, "wgs84-ellipsoid", this.vertical) : null;
  }

  /** @deprecated seconds; ``periodMs``. */
  get periodS(): number {
    return this.periodMs / 1000;
  }

  /** @deprecated seconds; ``timeoutMs``. */
  get timeoutS(): number {
    return this.timeoutMs / 1000;
  }

  override addEventListener<K extends keyof SessionEventMap>(type: K, listener: Listener<SessionEventMap[K]> | null, options?: boolean | AddEventListenerOptions): void;
  override addEventListener(type: string, listener: EventListenerOrEventListenerObject | null, options?: boolean | AddEventListenerOptions): void;
  override addEventListener(type: string, listener: EventListenerOrEventListenerObject | null, options?: boolean | AddEventListenerOptions): void {
    super.addEventListener(type, listener, options);
  }

  override removeEventListener<K extends keyof SessionEventMap>(type: K, listener: Listener<SessionEventMap[K]> | null, options?: boolean | EventListenerOptions): void;
  override removeEventListener(type: string, listener: EventListenerOrEventListenerObject | null, options?: boolean | EventListenerOptions): void;
  override removeEventListener(type: string, listener: EventListenerOrEventListenerObject | null, options?: boolean | EventListenerOptions): void {
    super.removeEventListener(type, listener, options);
  }

  private emit<K extends keyof SessionEventDetails>(kind: K, detail: SessionEventDetails[K]): void {
    this.dispatchEvent(new CustomEvent(kind, { detail }));
  }

  stop(): void {
    this.stopped = true;
  }

  /** Run cycles every periodMs until stop(), ``signal`` aborts, or ``cycles`` cycles ran. */
  async run(o: number | { cycles?: number; signal?: AbortSignal } = {}): Promise<void> {
    const { cycles, signal } = typeof o === "number" ? { cycles: o, signal: undefined } : o;
    if (!this.nextFrame) throw new TypeError("run() needs the nextFrame option; or call localize(frame) per frame");
    this.stopped = false;
    const sleep = (ms: number): Promise<void> => new Promise((r) => {
      const t = setTimeout(done, ms);
      function done(): void {
        clearTimeout(t);
        signal?.removeEventListener("abort", done);
        r();
      }
      signal?.addEventListener("abort", done, { once: true });
    });
    while (!this.stopped && !signal?.aborted && (cycles === undefined || this.cycle < cycles)) {
      const t0 = performance.now();
      try {
        await this.step(signal ? { signal } : {});
      } catch (e) {
        if (signal?.aborted) break;
        this.emit("error", { source: "cycle", message: `${(e as Error).name}: ${(e as Error).message}`, cause: e });
      }
      const delay = this.periodMs - (performance.now() - t0);
      if (delay > 0 && !this.stopped) await sleep(delay);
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

  /** One cycle with the next frame of ``nextFrame``. */
  async step(o: WaitOptions = {}): Promise<CycleReport> {
    if (!this.nextFrame) throw new TypeError("step() needs the nextFrame option; or call localize(frame)");
    return this.cycleWith(await this.nextFrame(), o);
  }

  /**
   * The common case in one call: hand a frame (image, VIO pose, time in ms), get the selected
   * service's answer and the stitched pose. Discovery runs (and reruns) as the session needs it.
   */
  async localize(frame: FrameInput, o: WaitOptions = {}): Promise<LocalizeResult> {
    const r = await this.cycleWith(frame, o);
    return { ...r, answer: r.selected !== null ? (r.replies.find((x) => x.serviceId === r.selected) ?? null) : null };
  }

  private warnOnce(kind: WarningKind, message: string): void {
    if (this.warned.has(kind)) return;
    this.warned.add(kind);
    this.emit("warning", { kind, message });
  }

  /** A frame's clock against the wall clock: 1000x apart is a time in the wrong unit. */
  private checkTime(frame: FrameInput, frameMs: number): void {
    const wall = this.now();
    const last = this.lastTimes;
    this.lastTimes = { frameMs, wallMs: wall };
    if (!last) return;
    const df = frameMs - last.frameMs, dw = wall - last.wallMs;
    if (dw < 50 || df <= 0) return;
    const ratio = df / dw;
    const field = frame.time !== undefined ? "time (milliseconds)" : "timestamp (seconds)";
    if (ratio > 30) this.warnOnce("time_unit", `frame ${field} advanced ${df.toFixed(0)} ms in ${dw.toFixed(0)} ms of wall time: is it in ${frame.time !== undefined ? "microseconds" : "milliseconds"}? Give \`time\` in milliseconds (XRFrame time, performance.now())`);
    else if (ratio < 1 / 30) this.warnOnce("time_unit", `frame ${field} advanced ${df.toFixed(3)} ms in ${dw.toFixed(0)} ms of wall time: is it in seconds? Give \`time\` in milliseconds (XRFrame time, performance.now())`);
  }

  private async discover(fix: GpsFix, o: WaitOptions): Promise<void> {
    const v = this.vertical;
    const known = v !== null && (v.altitudeM != null || v.level != null);
    this.discovery = await this.discoverer.discover(fix.lat, fix.lon, fix.accuracy_m, {
      policy: this.policy, ...(o.signal ? { signal: o.signal } : {}), ...(o.deadlineMs !== undefined ? { deadlineMs: o.deadlineMs } : {}),
      ...(known ? { vertical: v } : {}),
    });
    this.services = new Map(this.discovery.services.map((s) => [s.serviceId, s]));
    for (const svc of this.services.values()) { // every level seen of each building, for named-level shifts
      const c = svc.manifest.coverage;
      if (!c.building) continue;
      const m = this.knownLevels.get(c.building.id) ?? new Map<number, Level>();
      for (const l of c.levels ?? []) if (!m.has(l.ordinal)) m.set(l.ordinal, l);
      this.knownLevels.set(c.building.id, m);
    }
    this.distance = new Map([...this.services].map(([sid, s]) => [sid, coverageDistance(s, fix.lat, fix.lon)]));
    this.fix = fix;
    this.emit("discovered", { result: this.discovery });
    if (this.discovery.partial) {
      // failed or partial: try again after 1, 2, 4 ... cycles, whether or not the device moves
      this.discoveryFailures++;
      const wait = Math.min(2 ** (this.discoveryFailures - 1), this.maxDiscoveryBackoffCycles);
      this.discoveryRetryAt = this.cycle + wait;
      const errors = this.discovery.errors;
      const first = errors[0];
      const message = first ? `discovery ${this.discovery.services.length ? "partial" : "failed"}: ${first.apex} ${first.stage} ${first.kind}: ${first.message}${errors.length > 1 ? ` (and ${errors.length - 1} more)` : ""}` : `discovery partial: ${this.discovery.notes.join("; ")}`;
      this.emit("error", { source: "discovery", message, errors, result: this.discovery, retryInCycles: wait });
    } else {
      this.discoveryFailures = 0;
      this.discoveryRetryAt = null;
    }
  }

  private async cycleWith(frame: FrameInput, o: WaitOptions): Promise<CycleReport> {
    o.signal?.throwIfAborted();
    const started = performance.now();
    this.cycle++;
    const seconds = frameSeconds(frame);
    const vio = vioPoseRowMajor(frame.vioPose, frame.vioAxes);
    if (looksTransposed(vio)) this.warnOnce("pose_layout", "vioPose has a translation in its bottom row: a column-major matrix given as number[]? number[] is row-major; pass WebXR's Float32Array or XRRigidTransform as is");
    this.checkTime(frame, seconds * 1000);
    this.selector.advance(seconds);
    let rediscovered = false;
    const fix = frame.gps ?? null;
    const retry = this.discoveryRetryAt !== null && this.cycle >= this.discoveryRetryAt;
    // Floors: the anchor is the last fix's vertical; the VIO's displacement since then moves it.
    const up = this.up();
    const vh = up ? up[0] * vio[3]! + up[1] * vio[7]! + up[2] * vio[11]! : null;
    let anchorChanged = false;
    if (fix) {
      const fv: levels.Vertical = { altitudeM: fix.altitude_m ?? null, verticalAccuracyM: fix.vertical_accuracy_m ?? null, datum: fix.altitude_datum ?? "wgs84-ellipsoid", level: this.level };
      const key = `${fix.altitude_m ?? ""}|${fix.vertical_accuracy_m ?? ""}`;
      const newAlt = fix.altitude_m != null && key !== this.fixAlt;
      const cur = this.current(vh);
      if (!this.anchor || (newAlt && (!cur || cur.verticalAccuracyM == null || (fv.verticalAccuracyM != null && fv.verticalAccuracyM <= cur.verticalAccuracyM)))) {
        this.anchor = fv;
        this.vioH0 = vh;
        this.fixAlt = key;
        anchorChanged = true;
      }
    }
    if (this.rediscoverFlag) {
      const b = this.current(vh) ?? {};
      this.anchor = { altitudeM: b.altitudeM ?? null, verticalAccuracyM: b.verticalAccuracyM ?? null, datum: b.datum ?? "wgs84-ellipsoid", level: this.level };
      this.vioH0 = vh;
      anchorChanged = true;
    }
    if (this.vioH0 === null && vh !== null && this.anchor) this.vioH0 = vh;
    const dz = vh === null || this.vioH0 === null ? 0 : vh - this.vioH0;
    const fc = this.floorChangeM;
    const floorDz = !anchorChanged && (Math.abs(dz) > fc || Math.abs(this.lastDz) > fc) && Math.abs(dz - this.lastDz) > 0.25 ? dz : null;
    const vertical = this.current(vh);
    if (vertical) this.level = vertical.level ?? null;
    if (floorDz !== null) this.emit("floorChange", { dzM: floorDz, vertical });
    const here = fix ?? this.fix;
    if (here && (this.discovery === null || this.fix === null || retry || (fix !== null && this.moved(fix)) || this.rediscoverFlag || floorDz !== null || verticalMoved(vertical, this.vertical))) {
      this.rediscoverFlag = false;
      this.vertical = vertical;
      this.lastDz = dz;
      await this.discover(here, o);
      rediscovered = true;
    }
    const base = { cycle: this.cycle, time: seconds * 1000, rediscovered, floorChange: floorDz };
    if (!this.services.size) {
      return this.report({ ...base, sentTo: [], replies: [], selected: null, appPose: null, mapPose: null, geopose: null, status: "no_services", level: null });
    }
    const wall = this.now();
    const benched = (sid: string): boolean => (this.benchedUntil.get(sid) ?? -Infinity) > wall;
    let chosen: string[];
    if (this.usable(this.selected) && !benched(this.selected!)) {
      chosen = [this.selected!];
    } else {
      const trust = new Map<string, number>();
      for (const s of this.selector.ranking()) if (s.status === "ok" && s.ateM !== null) trust.set(s.serviceId, s.ateM);
      const cands = [...this.services.keys()].filter((s) => !this.selector.isQuarantined(s) && !benched(s));
      const levelRank = new Map([...this.services].map(([sid, s]) => [sid, s.level?.verdict === "meets" ? 0 : 1]));
      chosen = this.policy.choose(cands, { trust, distanceM: this.distance, levelRank });
    }
    chosen = chosen.filter((sid) => this.maySend(sid));
    const targets: Target[] = chosen.map((s) => ({ serviceId: s, endpoint: this.endpointFor(this.services.get(s)!), token: this.tokens[s] ?? null }));
    const wireFrame: FrameInput = { ...frame, vioPose: vio, vioAxes: "opencv" };
    let replies = await fanOut(wireFrame, targets, {
      // what is left of the call's deadline after discovery, at most the per-request timeout
      timeoutMs: o.deadlineMs !== undefined ? Math.max(1, Math.min(o.deadlineMs - (performance.now() - started), this.timeoutMs)) : this.timeoutMs,
      concurrency: this.concurrency, shareGps: this.shareGps,
      ...(this.fetchFn ? { fetch: this.fetchFn } : {}), ...(o.signal ? { signal: o.signal } : {}),
    });
    o.signal?.throwIfAborted();
    replies = replies.map((r) => this.checkGeopose(r));
    for (const rep of replies) {
      this.emit("answer", { reply: rep });
      this.failures.set(rep.serviceId, rep.ok ? 0 : (this.failures.get(rep.serviceId) ?? 0) + 1);
      if (rep.retryAfterMs != null) this.benchedUntil.set(rep.serviceId, wall + rep.retryAfterMs);
      if (!rep.ok) continue;
      const r = rep.response!;
      const pose = poseMatrix(withCameraAxes(poseFromWire(r.pose!), "opencv"));
      const mf = this.services.get(rep.serviceId)!.manifest.map;
      this.selector.add(rep.serviceId, seconds, vio, pose, r.confidence!.value, { metricScale: mf.metric_scale });
      this.stitcher.add(rep.serviceId, vio, pose, { metricScale: mf.metric_scale, mapUp: mapUpAxis(mf) });
    }
    for (const [sid, why] of this.selector.quarantined) {
      if (!this.quarantineSeen.has(sid)) {
        this.quarantineSeen.add(sid);
        this.emit("quarantined", { serviceId: sid, reason: why });
      }
    }
    if (this.selected !== null && !this.usable(this.selected)) {
      this.emit("trustLost", { serviceId: this.selected, score: this.selector.score(this.selected) });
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
      appPose = this.graph.appPose(vio);
      const X = this.stitcher.mapFromVio(this.selected);
      if (X) {
        mapPose = X.applyPose(vio);
        const mf = this.services.get(this.selected)!.manifest.map;
        if (mf.geo_anchor) {
          const R = [mapPose[0]!, mapPose[1]!, mapPose[2]!, mapPose[4]!, mapPose[5]!, mapPose[6]!, mapPose[8]!, mapPose[9]!, mapPose[10]!];
          geo = mapPoseToGeoPose({ R, t: [mapPose[3]!, mapPose[7]!, mapPose[11]!], cameraAxes: "opencv" }, mf.geo_anchor, mf.metric_scale ? 1 : 1 / X.s);
        }
      }
    }
    const level = this.selected !== null ? this.levelOf(this.selected, geo) : null;
    return this.report({ ...base, sentTo: chosen, replies, selected: this.selected, appPose, mapPose, geopose: geo, status: appPose ? "ok" : "not_yet", level });
  }

  private report(r: CycleReport): CycleReport {
    this.emit("pose", { report: r });
    const searched = this.discovery !== null && !this.discovery.partial;
    const state: SummaryState = r.selected !== null ? "trusted" : this.services.size ? "poor" : searched ? "none" : "searching";
    const key = `${state}|${r.selected ?? ""}`;
    if (key !== this.lastSummary) {
      this.lastSummary = key;
      this.emit("summary", { state, serviceId: r.selected, services: this.services.size });
    }
    return r;
  }
}
