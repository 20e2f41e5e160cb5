/**
 * Time offsets between a tracking stream and the camera frames it belongs to, as
 * openflame.client.timing (the same vectors: tests/vectors/client_timing.json).
 *
 * Real tracking stamps poses a frame or more away from the camera frame they belong to. A
 * constant offset is estimated from the rotation of the two streams alone: the angle turned over
 * a short lag is the same in every frame a rigid body is described in, and VIO measures it well
 * while its position drifts. ``PoseBuffer`` keeps the recent VIO stream and gives the pose at a
 * camera frame's time plus that offset.
 *
 * Times are milliseconds here (DOMHighResTimeStamp), seconds inside (as the Python SDK's).
 * Convention: ``offsetMs`` is how far the estimate's clock runs ahead: the estimate's pose stamped
 * ``t`` belongs to the reference time ``t - offsetMs``.
 */
import { matrixToQuat, quatToMatrix } from "../protocol/pose.js";
import { vioPoseRowMajor, type CameraAxesName, type PoseInput } from "./frame.js";

/** A stream of orientations: times (ms, increasing) and Hamilton quaternions [x, y, z, w]. */
export interface RotationStream {
  timesMs: ArrayLike<number>;
  quatsXyzw: ArrayLike<ArrayLike<number>>;
}

export interface TimeOffset {
  /** The estimate's clock minus the reference's, milliseconds. */
  offsetMs: number;
  /** RMS disagreement of the turned angles at that offset, degrees. */
  residualDeg: number;
  /** Lag pairs compared. */
  samples: number;
}

/** The streams cannot tell an offset (too short, no common time, too little turning). */
export class TimeOffsetError extends RangeError {
  override name = "TimeOffsetError";
}

type Q = [number, number, number, number];

/** Slerp at ``at`` (seconds) in a sorted stream; ``inside``: ``at`` lies within it. */
function slerpAt(stamps: number[], q: Q[], at: number): { q: Q; inside: boolean } {
  const n = stamps.length;
  const inside = at >= stamps[0]! && at <= stamps[n - 1]!;
  // searchsorted(side="right") - 1, clipped to [0, n - 2]
  let lo = 0, hi = n;
  while (lo < hi) {
    const mid = (lo + hi) >> 1;
    if (stamps[mid]! <= at) lo = mid + 1;
    else hi = mid;
  }
  const j = Math.min(Math.max(lo - 1, 0), n - 2);
  const dt = stamps[j + 1]! - stamps[j]!;
  const u = Math.min(Math.max(dt > 0 ? (at - stamps[j]!) / dt : 0, 0), 1);
  const q0 = q[j]!;
  let q1 = q[j + 1]!;
  let d = q0[0] * q1[0] + q0[1] * q1[1] + q0[2] * q1[2] + q0[3] * q1[3];
  if (d < 0) q1 = [-q1[0], -q1[1], -q1[2], -q1[3]];
  d = Math.abs(d);
  const th = Math.acos(Math.min(Math.max(d, -1), 1));
  const small = th < 1e-6;
  const sn = small ? 1 : Math.sin(th);
  const a = small ? 1 - u : Math.sin((1 - u) * th) / sn;
  const b = small ? u : Math.sin(u * th) / sn;
  const out: Q = [a * q0[0] + b * q1[0], a * q0[1] + b * q1[1], a * q0[2] + b * q1[2], a * q0[3] + b * q1[3]];
  const nn = Math.hypot(...out);
  return { q: [out[0] / nn, out[1] / nn, out[2] / nn, out[3] / nn], inside };
}

const turned = (a: Q, b: Q): number => 2 * Math.acos(Math.min(Math.max(Math.abs(a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]), 0), 1));

function median(xs: number[]): number {
  const s = [...xs].sort((a, b) => a - b);
  const m = s.length >> 1;
  return s.length % 2 ? s[m]! : (s[m - 1]! + s[m]!) / 2;
}

function stream(s: RotationStream): { t: number[]; q: Q[] } {
  const t = Array.from(s.timesMs, (x) => x / 1000);
  const q = Array.from(s.quatsXyzw, (x) => [x[0]!, x[1]!, x[2]!, x[3]!] as Q);
  if (t.length !== q.length) throw new TimeOffsetError(`${t.length} times but ${q.length} quaternions`);
  return { t, q };
}

/**
 * The constant clock offset of ``est`` against ``ref``: on the sparser stream's times, the angle
 * turned over ``lagMs`` is compared with the other stream's over the same interval shifted by a
 * candidate offset (slerp); the offset minimising the mean square difference is found on a grid
 * of ``stepMs`` over ±``maxOffsetMs`` and refined by golden-section search. Throws
 * ``TimeOffsetError`` when the streams share too little time or turn too little.
 */
export function estimateTimeOffset(ref: RotationStream, est: RotationStream, o: { maxOffsetMs?: number; lagMs?: number; stepMs?: number } = {}): TimeOffset {
  const maxOffset = (o.maxOffsetMs ?? 500) / 1000, lag = (o.lagMs ?? 200) / 1000, step = (o.stepMs ?? 5) / 1000;
  const R = stream(ref), E = stream(est);
  const swap = E.t.length > R.t.length;
  const [sparse, dense] = swap ? [R, E] : [E, R];
  const t = sparse.t;
  if (t.length < 10 || dense.t.length < 2) throw new TimeOffsetError("too few poses to estimate a time offset");
  const diffs = t.slice(1).map((x, i) => x - t[i]!);
  const m = Math.max(1, Math.round(lag / Math.max(median(diffs), 1e-9)));
  const count = t.length - m;
  const angSparse: number[] = [], t0: number[] = [], t1: number[] = [];
  for (let i = 0; i < count; i++) {
    angSparse.push(turned(sparse.q[i]!, sparse.q[i + m]!));
    t0.push(t[i]!);
    t1.push(t[i + m]!);
  }
  const cost = (delta: number): [number, number] => {
    const s = swap ? delta : -delta;
    let sum = 0, n = 0;
    for (let i = 0; i < count; i++) {
      const a = slerpAt(dense.t, dense.q, t0[i]! + s), b = slerpAt(dense.t, dense.q, t1[i]! + s);
      if (!(a.inside && b.inside)) continue;
      const e = turned(a.q, b.q) - angSparse[i]!;
      sum += e * e;
      n++;
    }
    return n < 10 ? [Infinity, n] : [sum / n, n];
  };
  // the grid of numpy's arange(-max, max + step / 2, step)
  const grid: number[] = [];
  const steps = Math.ceil((2 * maxOffset + step / 2) / step);
  for (let k = 0; k < steps; k++) grid.push(-maxOffset + k * step);
  const costs = grid.map((d) => cost(d)[0]);
  if (!costs.some((c) => Number.isFinite(c))) {
    throw new TimeOffsetError(`the two trajectories share no time span (no offset within ±${maxOffset * 1000} ms fits)`);
  }
  let k = 0;
  for (let i = 1; i < costs.length; i++) if (costs[i]! < costs[k]!) k = i;
  const mean = angSparse.reduce((a, b) => a + b, 0) / angSparse.length;
  const std = Math.sqrt(angSparse.reduce((a, b) => a + (b - mean) ** 2, 0) / angSparse.length);
  if (std < 1e-4) throw new TimeOffsetError("the trajectory turns too little to estimate a time offset");
  let lo = grid[Math.max(k - 1, 0)]!, hi = grid[Math.min(k + 1, grid.length - 1)]!;
  const g = (Math.sqrt(5) - 1) / 2;
  let a = hi - g * (hi - lo), b = lo + g * (hi - lo);
  let fa = cost(a)[0], fb = cost(b)[0];
  while (hi - lo > 1e-5) {
    if (fa < fb) {
      hi = b; b = a; fb = fa;
      a = hi - g * (hi - lo);
      fa = cost(a)[0];
    } else {
      lo = a; a = b; fa = fb;
      b = lo + g * (hi - lo);
      fb = cost(b)[0];
    }
  }
  const best = (lo + hi) / 2;
  const [c, n] = cost(best);
  return { offsetMs: best * 1000, residualDeg: (Math.sqrt(c) * 180) / Math.PI, samples: n };
}

/**
 * The recent VIO stream, interpolated at a camera frame's time plus a known offset: ``add(timeMs,
 * pose)`` as VIO poses arrive, ``at(frameTimeMs)`` the pose (row-major 4x4, OpenCV camera axes)
 * at ``frameTimeMs + offsetMs`` (slerp and lerp between the two neighbours), or null when that
 * time is outside what the buffer holds.
 */
export class PoseBuffer {
  private d: { t: number; pose: number[] }[] = [];

  constructor(readonly offsetMs = 0, readonly keepMs = 5000) {}

  get size(): number {
    return this.d.length;
  }

  /** A VIO pose at ``timeMs`` (increasing); any PoseInput (WebXR's matrices included). */
  add(timeMs: number, pose: PoseInput, axes?: CameraAxesName): void {
    const m = vioPoseRowMajor(pose, axes);
    if (!Number.isFinite(timeMs)) throw new RangeError("a VIO time is a finite number of milliseconds");
    const t = timeMs / 1000;
    const last = this.d[this.d.length - 1];
    if (last && t <= last.t) throw new RangeError("VIO times must increase");
    this.d.push({ t, pose: m });
    const keep = this.keepMs / 1000;
    while (this.d.length && this.d[0]!.t < t - keep) this.d.shift();
  }

  at(frameTimeMs: number): number[] | null {
    const t = (frameTimeMs + this.offsetMs) / 1000;
    const n = this.d.length;
    if (n < 2 || !(this.d[0]!.t <= t && t <= this.d[n - 1]!.t)) return null;
    const stamps = this.d.map((e) => e.t);
    let lo = 0, hi = n;
    while (lo < hi) {
      const mid = (lo + hi) >> 1;
      if (stamps[mid]! <= t) lo = mid + 1;
      else hi = mid;
    }
    const j = Math.min(Math.max(lo - 1, 0), n - 2);
    const A = this.d[j]!.pose, B = this.d[j + 1]!.pose;
    const rot = (P: number[]) => [P[0]!, P[1]!, P[2]!, P[4]!, P[5]!, P[6]!, P[8]!, P[9]!, P[10]!];
    const qs = [matrixToQuat(rot(A)), matrixToQuat(rot(B))].map((q) => [q[0], q[1], q[2], q[3]] as Q);
    const qi = slerpAt([stamps[j]!, stamps[j + 1]!], qs, t).q;
    const Rm = quatToMatrix(qi);
    const dt = stamps[j + 1]! - stamps[j]!;
    const u = dt > 0 ? Math.min(Math.max((t - stamps[j]!) / dt, 0), 1) : 0;
    const p = [3, 7, 11].map((i) => A[i]! + u * (B[i]! - A[i]!));
    return [Rm[0]!, Rm[1]!, Rm[2]!, p[0]!, Rm[3]!, Rm[4]!, Rm[5]!, p[1]!, Rm[6]!, Rm[7]!, Rm[8]!, p[2]!, 0, 0, 0, 1];
  }
}
