/**
 * Stitcher and frame graph (paper §5), as openflame.client.stitcher: per-service map-from-VIO
 * transforms from a window of 30 answers (recency half-life 3 answers; rotation by the robust
 * medoid + Huber chordal mean; scale by Umeyama Sim(3) for maps without metric scale; translation
 * by the Huber mean), map-to-map transforms (heading-only between gravity-aligned maps), and one
 * continuous app frame across service switches.
 */
import {
  averageHeadings, huberMean, huberQuatMean, quatFromMatrix, Sim3, umeyamaWeighted,
} from "../protocol/geometry.js";
import { matMul3, matVec3, quatToMatrix, transpose3, type Mat3, type Quat, type Vec3 } from "../protocol/pose.js";

interface Obs {
  metricScale: boolean;
  up: Vec3 | null;
  head: number;
  count: number;
  cached: Sim3 | null;
  dirty: boolean;
  RD: Mat3[];
  tD: Vec3[];
  RC: Mat3[];
  tC: Vec3[];
  seq: number[];
  valid: boolean[];
}

function unit(v: number[], what: string): Vec3 {
  const n = v.length === 3 ? Math.hypot(v[0]!, v[1]!, v[2]!) : 0;
  if (!Number.isFinite(n) || n < 1e-9) throw new RangeError(`${what} must be a non-zero finite 3-vector, got ${JSON.stringify(v)}`);
  return [v[0]! / n, v[1]! / n, v[2]! / n];
}

const rot = (T: number[]): Mat3 => [T[0]!, T[1]!, T[2]!, T[4]!, T[5]!, T[6]!, T[8]!, T[9]!, T[10]!];
const trans = (T: number[]): Vec3 => [T[3]!, T[7]!, T[11]!];

export interface StitcherOptions {
  window?: number;
  halfLife?: number;
  minScaleSpreadM?: number;
}

export class Stitcher {
  readonly window: number;
  readonly halfLife: number;
  readonly minScaleSpreadM: number;
  private obs = new Map<string, Obs>();

  constructor(o: StitcherOptions = {}) {
    this.window = o.window ?? 30;
    this.halfLife = o.halfLife ?? 3.0;
    this.minScaleSpreadM = o.minScaleSpreadM ?? 0.2;
    if (this.window < 1) throw new RangeError("window must be >= 1");
  }

  /** One answer: the frame's camera-to-VIO and camera-to-map poses (4x4 row-major). */
  add(serviceId: string, vioPose: number[], mapPose: number[], opts: { metricScale?: boolean; mapUp?: number[] | null } = {}): void {
    if (vioPose.length !== 16 || mapPose.length !== 16) throw new RangeError("poses must be 4x4 matrices");
    if (!Number.isFinite(vioPose.reduce((a, b) => a + b, 0) + mapPose.reduce((a, b) => a + b, 0))) throw new RangeError("poses must be finite");
    const up = opts.mapUp == null ? null : unit(opts.mapUp, "map_up");
    let o = this.obs.get(serviceId);
    if (!o) {
      const W = this.window;
      o = {
        metricScale: opts.metricScale ?? true, up, head: 0, count: 0, cached: null, dirty: true,
        RD: Array.from({ length: W }, () => [1, 0, 0, 0, 1, 0, 0, 0, 1]), tD: Array.from({ length: W }, () => [0, 0, 0] as Vec3),
        RC: Array.from({ length: W }, () => [1, 0, 0, 0, 1, 0, 0, 0, 1]), tC: Array.from({ length: W }, () => [0, 0, 0] as Vec3),
        seq: new Array(W).fill(0), valid: new Array(W).fill(false),
      };
      this.obs.set(serviceId, o);
    }
    o.metricScale = opts.metricScale ?? true;
    o.up = up;
    const h = o.head;
    o.RD[h] = rot(vioPose);
    o.tD[h] = trans(vioPose);
    o.RC[h] = rot(mapPose);
    o.tC[h] = trans(mapPose);
    o.seq[h] = o.count;
    o.valid[h] = true;
    o.head = (h + 1) % this.window;
    o.count += 1;
    o.dirty = true;
  }

  services(): string[] {
    return [...this.obs.keys()];
  }

  answers(serviceId: string): number {
    return this.obs.get(serviceId)?.count ?? 0;
  }

  /** X_i (VIO -> map of service i), or null while it cannot be estimated. */
  mapFromVio(serviceId: string): Sim3 | null {
    const o = this.obs.get(serviceId);
    if (!o) return null;
    if (o.dirty) this.refresh();
    return o.cached;
  }

  /** T_ab: map of b -> map of a (paper eq. 4); heading-only when both maps know up. */
  transform(a: string, b: string): Sim3 | null {
    const Xa = this.mapFromVio(a), Xb = this.mapFromVio(b);
    if (!Xa || !Xb) return null;
    const R = matMul3(Xa.R, transpose3(Xb.R));
    const sc = Xa.s / Xb.s;
    const rb = matVec3(R, Xb.t);
    const T = new Sim3(R, [Xa.t[0] - sc * rb[0], Xa.t[1] - sc * rb[1], Xa.t[2] - sc * rb[2]], sc);
    const oa = this.obs.get(a)!, ob = this.obs.get(b)!;
    if (!oa.up || !ob.up) return T;
    const Rh = averageHeadings([T.R], oa.up, ob.up);
    const w = this.weights(ob);
    let ws = 0;
    const pivot: Vec3 = [0, 0, 0];
    for (let k = 0; k < this.window; k++) {
      ws += w[k]!;
      for (let i = 0; i < 3; i++) pivot[i] += w[k]! * ob.tC[k]![i]!;
    }
    for (let i = 0; i < 3; i++) pivot[i] /= ws;
    const tp = T.apply(pivot);
    const rp = matVec3(Rh, pivot);
    return new Sim3(Rh, [tp[0] - T.s * rp[0], tp[1] - T.s * rp[1], tp[2] - T.s * rp[2]], T.s);
  }

  private weights(o: Obs): number[] {
    let newest = 0;
    for (let k = 0; k < this.window; k++) if (o.valid[k]) newest = Math.max(newest, o.seq[k]!);
    return o.seq.map((s, k) => (!o.valid[k] ? 0 : this.halfLife > 0 ? 0.5 ** ((newest - s) / this.halfLife) : 1));
  }

  private refresh(): void {
    for (const o of this.obs.values()) {
      if (!o.dirty) continue;
      o.dirty = false;
      const W = this.window;
      const w = this.weights(o);
      const q: Quat[] = [];
      for (let k = 0; k < W; k++) q.push(quatFromMatrix(matMul3(o.RC[k]!, transpose3(o.RD[k]!))));
      const R = quatToMatrix(huberQuatMean(q, w));
      let s = 1, usable = true;
      if (!o.metricScale) {
        const vw = o.valid.map((v) => (v ? 1 : 0));
        const cnt = vw.reduce((a: number, b) => a + b, 0);
        const n = Math.max(cnt, 1);
        const m: Vec3 = [0, 0, 0];
        for (let k = 0; k < W; k++) for (let i = 0; i < 3; i++) m[i] += vw[k]! * o.tD[k]![i]!;
        for (let i = 0; i < 3; i++) m[i] /= n;
        let sp = 0;
        for (let k = 0; k < W; k++) {
          const d = [o.tD[k]![0] - m[0], o.tD[k]![1] - m[1], o.tD[k]![2] - m[2]];
          sp += vw[k]! * (d[0]! * d[0]! + d[1]! * d[1]! + d[2]! * d[2]!);
        }
        const spread = Math.sqrt(sp / n);
        const u = umeyamaWeighted(o.tD, o.tC, vw, true);
        usable = cnt >= 3 && spread >= this.minScaleSpreadM && u.ok;
        s = u.s;
      }
      const P: Vec3[] = [];
      for (let k = 0; k < W; k++) {
        const r = matVec3(R, o.tD[k]!);
        P.push([o.tC[k]![0] - s * r[0], o.tC[k]![1] - s * r[1], o.tC[k]![2] - s * r[2]]);
      }
      const t = huberMean(P, w);
      o.cached = usable ? new Sim3(R, t, s) : null;
    }
  }
}

/** One continuous app frame across service switches. */
export class FrameGraph {
  anchor: string | null = null;
  current: string | null = null;
  private appFromMapT = new Map<string, Sim3>();
  private edgeSource = new Map<string, [string, number]>();

  constructor(readonly stitcher: Stitcher, readonly refineAnswers = 10) {}

  appFromMap(serviceId: string): Sim3 | null {
    this.refine(serviceId);
    return this.appFromMapT.get(serviceId) ?? null;
  }

  /** Make serviceId the one whose answers drive the app pose; true once linked. */
  use(serviceId: string): boolean {
    if (!this.stitcher.mapFromVio(serviceId)) return false;
    if (this.anchor === null) {
      this.anchor = serviceId;
      this.appFromMapT.set(serviceId, new Sim3());
    } else if (!this.appFromMapT.has(serviceId)) {
      const parent = this.current !== null && this.appFromMapT.has(this.current) ? this.current : this.anchor;
      const T = this.stitcher.transform(parent, serviceId);
      if (!T) return false;
      this.appFromMapT.set(serviceId, this.appFromMapT.get(parent)!.compose(T));
      this.edgeSource.set(serviceId, [parent, this.stitcher.answers(serviceId)]);
    }
    this.current = serviceId;
    return true;
  }

  private refine(sid: string): void {
    const src = this.edgeSource.get(sid);
    if (!src) return;
    const [parent, start] = src;
    if (this.stitcher.answers(sid) - start >= this.refineAnswers) {
      this.edgeSource.delete(sid);
      return;
    }
    const T = this.stitcher.transform(parent, sid);
    const P = this.appFromMapT.get(parent);
    if (T && P) this.appFromMapT.set(sid, P.compose(T));
  }

  appFromVio(): Sim3 | null {
    if (this.current === null) return null;
    const A = this.appFromMap(this.current), X = this.stitcher.mapFromVio(this.current);
    return A && X ? A.compose(X) : null;
  }

  /** A camera-to-VIO pose (4x4) as a camera-to-app-frame pose. */
  appPose(vioPose: number[]): number[] | null {
    const T = this.appFromVio();
    return T ? T.applyPose(vioPose) : null;
  }
}
