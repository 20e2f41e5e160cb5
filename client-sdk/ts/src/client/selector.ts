/**
 * Selector: which service's answers agree with the device's own VIO (paper §5), as
 * openflame.client.selector with the same defaults and rules: window 10, min_frames 3, min
 * motion 0.1 m, horizon 30 s, fresh 3 s, leave-one-out trimming above 0.1 m, and the quarantine
 * rule (claimed confidence → error bound; a window over max(floor, factor * bound) is a strike).
 * Poses are 4x4 row-major camera-to-frame matrices (number[16]).
 */
import { kabsch, EPS, umeyamaWeighted } from "../protocol/geometry.js";
import { matMul3, matVec3, transpose3, type Mat3, type Vec3 } from "../protocol/pose.js";

export type ScoreStatus = "ok" | "not_yet" | "quarantined";

export interface QuarantineRule {
  errorAtZeroConfidenceM: number;
  factor: number;
  floorM: number;
  strikes: number;
}

export const DEFAULT_QUARANTINE: QuarantineRule = { errorAtZeroConfidenceM: 2.0, factor: 3.0, floorM: 0.25, strikes: 1 };

export function boundM(rule: QuarantineRule, confidence: number): number {
  return Math.max(rule.floorM, rule.factor * rule.errorAtZeroConfidenceM * (1 - confidence));
}

export interface TrustScore {
  serviceId: string;
  status: ScoreStatus;
  ateM: number | null;
  frames: number;
  scale: number | null;
  meanConfidence: number | null;
  reason: string;
  pinnedAteM: number | null;
  fresh: boolean;
  lastStamp: number | null;
  leftOut: number | null;
}

function score(p: Partial<TrustScore> & { serviceId: string; status: ScoreStatus; frames: number }): TrustScore {
  return { ateM: null, scale: null, meanConfidence: null, reason: "", pinnedAteM: null, fresh: true, lastStamp: null, leftOut: null, ...p };
}

interface Track {
  metricScale: boolean;
  head: number;
  last: number;
  strikes: number;
  quarantined: string | null;
  score: TrustScore | null;
  dirty: boolean;
  judge: boolean;
  vio: Vec3[];
  pos: Vec3[];
  rot: Mat3[]; // map -> VIO rotation of each answer
  conf: number[];
  stamp: number[];
  valid: boolean[];
}

export interface SelectorOptions {
  window?: number;
  minFrames?: number;
  minMotionM?: number;
  quarantine?: Partial<QuarantineRule>;
  horizonS?: number;
  freshS?: number;
  trim?: boolean;
  trimAboveM?: number;
}

interface Fit {
  ate: number;
  pinned: number;
  s: number;
  ok: boolean;
  spread: number;
}

const fmtG = (x: number): string => String(Number(x.toPrecision(6)));

export class Selector {
  readonly window: number;
  readonly minFrames: number;
  readonly minMotionM: number;
  readonly rule: QuarantineRule;
  readonly horizonS: number;
  readonly freshS: number;
  readonly trim: boolean;
  readonly trimAboveM: number;
  now = -Infinity;
  private tracks = new Map<string, Track>();

  constructor(o: SelectorOptions = {}) {
    this.window = o.window ?? 10;
    this.minFrames = o.minFrames ?? 3;
    this.minMotionM = o.minMotionM ?? 0.1;
    this.rule = { ...DEFAULT_QUARANTINE, ...(o.quarantine ?? {}) };
    this.horizonS = o.horizonS ?? 30.0;
    this.freshS = o.freshS ?? 3.0;
    this.trim = o.trim ?? true;
    this.trimAboveM = o.trimAboveM ?? 0.1;
    if (this.window < this.minFrames || this.minFrames < 3) throw new RangeError("need window >= min_frames >= 3 (an alignment needs three frames)");
    if (!(this.horizonS > 0 && this.freshS > 0)) throw new RangeError("horizon_s and fresh_s must be > 0");
  }

  private track(id: string, metricScale: boolean): Track {
    let tr = this.tracks.get(id);
    if (!tr) {
      const W = this.window;
      tr = {
        metricScale, head: 0, last: -Infinity, strikes: 0, quarantined: null, score: null, dirty: true, judge: false,
        vio: Array.from({ length: W }, () => [0, 0, 0] as Vec3), pos: Array.from({ length: W }, () => [0, 0, 0] as Vec3),
        rot: Array.from({ length: W }, () => [1, 0, 0, 0, 1, 0, 0, 0, 1]), conf: new Array(W).fill(0), stamp: new Array(W).fill(0),
        valid: new Array(W).fill(false),
      };
      this.tracks.set(id, tr);
    }
    return tr;
  }

  /** Record one answer (4x4 camera-to-VIO and camera-to-map poses of one frame, its stamp in s). */
  add(serviceId: string, stamp: number, vioPose: number[], mapPose: number[], confidence: number, opts: { metricScale?: boolean } = {}): void {
    const metric = opts.metricScale ?? true;
    if (!(confidence >= 0 && confidence <= 1)) throw new RangeError(`confidence must be in [0, 1], got ${confidence}`);
    if (vioPose.length !== 16 || mapPose.length !== 16) throw new RangeError("poses must be 4x4 matrices");
    if (!Number.isFinite(vioPose.reduce((a, b) => a + b, 0) + mapPose.reduce((a, b) => a + b, 0) + stamp)) {
      throw new RangeError("poses and stamp must be finite");
    }
    const tr = this.track(serviceId, metric);
    tr.metricScale = metric;
    const h = tr.head;
    const Rd: Mat3 = [vioPose[0]!, vioPose[1]!, vioPose[2]!, vioPose[4]!, vioPose[5]!, vioPose[6]!, vioPose[8]!, vioPose[9]!, vioPose[10]!];
    const Rc: Mat3 = [mapPose[0]!, mapPose[1]!, mapPose[2]!, mapPose[4]!, mapPose[5]!, mapPose[6]!, mapPose[8]!, mapPose[9]!, mapPose[10]!];
    tr.vio[h] = [vioPose[3]!, vioPose[7]!, vioPose[11]!];
    tr.pos[h] = [mapPose[3]!, mapPose[7]!, mapPose[11]!];
    tr.rot[h] = matMul3(Rd, transpose3(Rc));
    tr.conf[h] = confidence;
    tr.stamp[h] = stamp;
    tr.valid[h] = true;
    tr.head = (h + 1) % this.window;
    tr.last = Math.max(tr.last, stamp);
    tr.dirty = tr.judge = true;
    this.now = Math.max(this.now, stamp);
  }

  advance(now: number): void {
    this.now = Math.max(this.now, now);
  }

  release(serviceId: string): void {
    const tr = this.tracks.get(serviceId);
    if (tr) {
      tr.quarantined = null;
      tr.strikes = 0;
      tr.dirty = true;
      tr.judge = false;
    }
  }

  score(serviceId: string): TrustScore {
    this.refresh();
    const tr = this.tracks.get(serviceId);
    if (!tr || !tr.score) return score({ serviceId, status: "not_yet", frames: 0, reason: "no answers yet" });
    return tr.score;
  }

  isQuarantined(serviceId: string): boolean {
    return !!this.tracks.get(serviceId)?.quarantined;
  }

  get quarantined(): Map<string, string> {
    const out = new Map<string, string>();
    for (const [s, tr] of this.tracks) if (tr.quarantined) out.set(s, tr.quarantined);
    return out;
  }

  /** Scored services answering now by ATE, then stale scored ones, then not_yet, then quarantined. */
  ranking(): TrustScore[] {
    this.refresh();
    const rank = (x: TrustScore): number => (x.status === "ok" ? (x.fresh ? 0 : 1) : x.status === "not_yet" ? 2 : 3);
    const scores = [...this.tracks.values()].map((t) => t.score).filter((s): s is TrustScore => s !== null);
    return scores.sort((a, b) => rank(a) - rank(b) || (a.ateM ?? 0) - (b.ateM ?? 0) || (a.serviceId < b.serviceId ? -1 : a.serviceId > b.serviceId ? 1 : 0));
  }

  /** The scored service with the lowest ATE among those usable; null while none is scored. */
  best(usable?: ((id: string) => boolean) | Iterable<string>): TrustScore | null {
    let ok: ((id: string) => boolean) | null = null;
    if (typeof usable === "function") ok = usable;
    else if (usable) {
      const set = new Set(usable);
      ok = (id) => set.has(id);
    }
    for (const s of this.ranking()) {
      if (s.status !== "ok") return null;
      if (!ok || ok(s.serviceId)) return s;
    }
    return null;
  }

  // ------------------------------------------------------------------ scoring

  private refresh(): void {
    if (!this.tracks.size) return;
    const cut = this.now - this.horizonS;
    for (const tr of this.tracks.values()) {
      for (let k = 0; k < this.window; k++) {
        if (tr.valid[k] && tr.stamp[k]! < cut) {
          tr.valid[k] = false;
          tr.dirty = true;
        }
      }
    }
    const freshCut = this.now - this.freshS;
    for (const tr of this.tracks.values()) {
      if (!tr.dirty && tr.score && tr.score.fresh !== tr.last >= freshCut) tr.score = { ...tr.score, fresh: tr.last >= freshCut };
    }
    for (const [name, tr] of this.tracks) {
      if (!tr.dirty) continue;
      tr.dirty = false;
      const nk = tr.valid.filter(Boolean).length;
      if (!tr.quarantined && nk >= this.minFrames) {
        this.scoreOne(name, tr, freshCut);
        continue;
      }
      let conf: number | null = null;
      if (nk) {
        let s = 0;
        for (let k = 0; k < this.window; k++) if (tr.valid[k]) s += tr.conf[k]!;
        conf = s / nk;
      }
      const last = nk ? tr.last : null;
      if (tr.quarantined) {
        tr.score = score({ serviceId: name, status: "quarantined", frames: nk, meanConfidence: conf, reason: tr.quarantined, lastStamp: last });
      } else {
        let why = `${nk}/${this.minFrames} frames`;
        if (!nk && tr.last > -Infinity) why = `no answers within the last ${fmtG(this.horizonS)} s`;
        tr.score = score({ serviceId: name, status: "not_yet", frames: nk, meanConfidence: conf, reason: why, lastStamp: last });
        tr.judge = false;
      }
    }
  }

  private fit(tr: Track, w: number[], sim: boolean): Fit {
    const W = this.window;
    let n = 0;
    const mp: Vec3 = [0, 0, 0], mv: Vec3 = [0, 0, 0];
    for (let k = 0; k < W; k++) {
      const wk = w[k]!;
      if (!wk) continue;
      n += wk;
      for (let i = 0; i < 3; i++) {
        mp[i] += wk * tr.pos[k]![i]!;
        mv[i] += wk * tr.vio[k]![i]!;
      }
    }
    for (let i = 0; i < 3; i++) {
      mp[i] /= n;
      mv[i] /= n;
    }
    const Pc: Vec3[] = [], Vc: Vec3[] = [];
    let spread = 0, varP = 0;
    const cov = new Array<number>(9).fill(0);
    const Rsum = new Array<number>(9).fill(0);
    for (let k = 0; k < W; k++) {
      const p: Vec3 = [tr.pos[k]![0] - mp[0], tr.pos[k]![1] - mp[1], tr.pos[k]![2] - mp[2]];
      const v: Vec3 = [tr.vio[k]![0] - mv[0], tr.vio[k]![1] - mv[1], tr.vio[k]![2] - mv[2]];
      Pc.push(p);
      Vc.push(v);
      const wk = w[k]!;
      if (!wk) continue;
      spread += wk * (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
      varP += wk * (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]);
      for (let i = 0; i < 3; i++) for (let j = 0; j < 3; j++) cov[3 * i + j] += wk * v[i]! * p[j]!;
      const Rk = tr.rot[k]!;
      for (let i = 0; i < 9; i++) Rsum[i] += wk * Rk[i]!;
    }
    spread = Math.sqrt(spread / n);
    for (let i = 0; i < 9; i++) cov[i] /= n;
    varP /= n;
    const al = kabsch(cov);
    const s = sim ? al.traceDS / (varP > 0 ? varP : 1) : 1;
    const R = al.R;
    const Rp = kabsch(Rsum).R;
    let ate = 0;
    const z: Vec3[] = [];
    let zz = 0, zd = 0;
    for (let k = 0; k < W; k++) {
      const rp = matVec3(R, Pc[k]!);
      const zk = matVec3(Rp, Pc[k]!);
      z.push(zk);
      const wk = w[k]!;
      if (!wk) continue;
      const d0 = Vc[k]![0] - s * rp[0], d1 = Vc[k]![1] - s * rp[1], d2 = Vc[k]![2] - s * rp[2];
      ate += wk * (d0 * d0 + d1 * d1 + d2 * d2);
      zz += wk * (zk[0] * zk[0] + zk[1] * zk[1] + zk[2] * zk[2]);
      zd += wk * (zk[0] * Vc[k]![0] + zk[1] * Vc[k]![1] + zk[2] * Vc[k]![2]);
    }
    const sp = sim && zz > 0 ? Math.max(zd / zz, 0) : 1;
    let pinned = 0;
    for (let k = 0; k < W; k++) {
      const wk = w[k]!;
      if (!wk) continue;
      const e0 = sp * z[k]![0] - Vc[k]![0], e1 = sp * z[k]![1] - Vc[k]![1], e2 = sp * z[k]![2] - Vc[k]![2];
      pinned += wk * (e0 * e0 + e1 * e1 + e2 * e2);
    }
    return { ate: Math.sqrt(ate / n), pinned: Math.sqrt(pinned / n), s, ok: al.rank >= 2, spread };
  }

  private scoreOne(name: string, tr: Track, freshCut: number): void {
    const W = this.window;
    const w = tr.valid.map((v) => (v ? 1 : 0));
    const n = w.reduce((a: number, b) => a + b, 0);
    const sim = !tr.metricScale;
    const f = this.fit(tr, w, sim);
    let { ate, pinned, s } = f;
    let left = -1;
    if (this.trim && n >= this.minFrames + 1 && Math.max(ate, pinned) > this.trimAboveM) {
      let bestJ = -1, best = Infinity, bestFit: Fit | null = null;
      for (let j = 0; j < W; j++) {
        if (!w[j]) continue;
        const wl = [...w];
        wl[j] = 0;
        const g = this.fit(tr, wl, sim);
        const worst = g.ok ? Math.max(g.ate, g.pinned) : Infinity;
        if (worst < best) {
          best = worst;
          bestJ = j;
          bestFit = g;
        }
      }
      if (bestFit && Number.isFinite(best)) {
        ate = bestFit.ate;
        pinned = bestFit.pinned;
        s = bestFit.s;
        left = bestJ;
        w[bestJ] = 0;
      }
    }
    let cs = 0, ws = 0;
    for (let k = 0; k < W; k++) {
      cs += w[k]! * tr.conf[k]!;
      ws += w[k]!;
    }
    const c = cs / ws;
    const last = tr.last;
    const fresh = last >= freshCut;
    if (f.spread < this.minMotionM || !f.ok) {
      const why = f.spread < this.minMotionM
        ? `too little motion: VIO spread ${f.spread.toFixed(3)} m < ${this.minMotionM} m`
        : "degenerate point sets (covariance rank < 2): too little motion to align";
      tr.score = score({ serviceId: name, status: "not_yet", frames: n, meanConfidence: c, reason: why, fresh, lastStamp: last });
      tr.judge = false;
      return;
    }
    const sc = sim && s > 0 ? 1 / s : null;
    const out = left >= 0 ? tr.stamp[left]! : null;
    if (tr.judge) {
      tr.judge = false;
      const bound = boundM(this.rule, c);
      tr.strikes = Math.max(ate, pinned) > bound ? tr.strikes + 1 : 0;
      if (tr.strikes >= this.rule.strikes) {
        const what = ate >= pinned ? `ATE ${ate.toFixed(2)} m` : `ATE ${pinned.toFixed(2)} m with its own orientations`;
        tr.quarantined = `claimed confidence ${c.toFixed(2)} (error bound ${bound.toFixed(2)} m) but measured ${what} in ${tr.strikes} window(s)`;
        tr.score = score({ serviceId: name, status: "quarantined", ateM: ate, frames: n, scale: sc, meanConfidence: c, reason: tr.quarantined, pinnedAteM: pinned, fresh, lastStamp: last, leftOut: out });
        return;
      }
    }
    tr.score = score({ serviceId: name, status: "ok", ateM: ate, frames: n, scale: sc, meanConfidence: c, pinnedAteM: pinned, fresh, lastStamp: last, leftOut: out });
  }
}

export { EPS, umeyamaWeighted };
