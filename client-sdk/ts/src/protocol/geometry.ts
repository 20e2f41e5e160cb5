/**
 * Rigid and similarity transforms, Umeyama alignment and robust averages (SO(3), R^3), as
 * openflame.protocol.geometry. Matrices are row-major arrays; a window of answers is a list with
 * per-answer weights where 0 marks an empty slot (the reference's batched forms, one window at a
 * time). The 3x3 SVD is one-sided Jacobi (Hestenes), accurate to the last bits for the small
 * singular values that decide whether an alignment is degenerate.
 */
import { matMul3, matVec3, transpose3, type Mat3, type Quat, type Vec3 } from "./pose.js";

export const EPS = 2.220446049250313e-16; // np.finfo(float).eps
export const I3: Mat3 = [1, 0, 0, 0, 1, 0, 0, 0, 1];

export const dot = (a: Vec3 | number[], b: Vec3 | number[]): number => a[0]! * b[0]! + a[1]! * b[1]! + a[2]! * b[2]!;
export const cross = (a: Vec3 | number[], b: Vec3 | number[]): Vec3 => [
  a[1]! * b[2]! - a[2]! * b[1]!, a[2]! * b[0]! - a[0]! * b[2]!, a[0]! * b[1]! - a[1]! * b[0]!,
];
export const norm3 = (a: Vec3 | number[]): number => Math.hypot(a[0]!, a[1]!, a[2]!);

export function det3(A: Mat3): number {
  return A[0]! * (A[4]! * A[8]! - A[5]! * A[7]!) - A[1]! * (A[3]! * A[8]! - A[5]! * A[6]!) + A[2]! * (A[3]! * A[7]! - A[4]! * A[6]!);
}

export interface Svd3 {
  U: Mat3; // columns u1 u2 u3 with u3 = u1 x u2 (det U = +1)
  d: Vec3; // d1 >= d2 >= |d3|; d3 carries the sign that det U = +1 needs
  V: Mat3;
}

/** ``A = U diag(d) V^T`` with U a rotation (see Svd3). */
export function svd3(A: Mat3): Svd3 {
  // columns of W = A V, orthogonalised by Jacobi rotations
  const W = [...A];
  const V = [...I3];
  for (let sweep = 0; sweep < 30; sweep++) {
    let rotated = false;
    for (const [p, q] of [[0, 1], [0, 2], [1, 2]] as const) {
      let alpha = 0, beta = 0, gamma = 0;
      for (let i = 0; i < 3; i++) {
        const wp = W[3 * i + p]!, wq = W[3 * i + q]!;
        alpha += wp * wp;
        beta += wq * wq;
        gamma += wp * wq;
      }
      if (gamma === 0 || Math.abs(gamma) <= EPS * Math.sqrt(alpha * beta)) continue;
      rotated = true;
      const zeta = (beta - alpha) / (2 * gamma);
      const t = (zeta >= 0 ? 1 : -1) / (Math.abs(zeta) + Math.sqrt(1 + zeta * zeta));
      const c = 1 / Math.sqrt(1 + t * t), s = c * t;
      for (let i = 0; i < 3; i++) {
        const wp = W[3 * i + p]!, wq = W[3 * i + q]!;
        W[3 * i + p] = c * wp - s * wq;
        W[3 * i + q] = s * wp + c * wq;
        const vp = V[3 * i + p]!, vq = V[3 * i + q]!;
        V[3 * i + p] = c * vp - s * vq;
        V[3 * i + q] = s * vp + c * vq;
      }
    }
    if (!rotated) break;
  }
  const col = (M: number[], j: number): Vec3 => [M[j]!, M[3 + j]!, M[6 + j]!];
  const sig = [0, 1, 2].map((j) => norm3(col(W, j)));
  const order = [0, 1, 2].sort((a, b) => sig[b]! - sig[a]!);
  const Vs = order.map((j) => col(V, j));
  const Ws = order.map((j) => col(W, j));
  const d1 = sig[order[0]!]!, d2 = sig[order[1]!]!;
  let u1: Vec3, u2: Vec3;
  if (d1 > 0) u1 = Ws[0]!.map((x) => x / d1) as Vec3;
  else u1 = [1, 0, 0];
  if (d2 > 1e-300 && d2 > d1 * 1e-300) {
    u2 = Ws[1]!.map((x) => x / d2) as Vec3;
    // re-orthogonalise against u1 (tiny d2 leaves rounding in the direction)
    const k = dot(u2, u1);
    u2 = u2.map((x, i) => x - k * u1[i]!) as Vec3;
    const n = norm3(u2);
    u2 = u2.map((x) => x / n) as Vec3;
  } else {
    const a: Vec3 = Math.abs(u1[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0];
    const c = cross(u1, a);
    const n = norm3(c);
    u2 = c.map((x) => x / n) as Vec3;
  }
  const u3 = cross(u1, u2);
  const d3 = dot(u3, Ws[2]!);
  const U: Mat3 = [u1[0], u2[0], u3[0], u1[1], u2[1], u3[1], u1[2], u2[2], u3[2]];
  const Vm: Mat3 = [Vs[0]![0], Vs[1]![0], Vs[2]![0], Vs[0]![1], Vs[1]![1], Vs[2]![1], Vs[0]![2], Vs[1]![2], Vs[2]![2]];
  return { U, d: [d1, d2, d3], V: Vm };
}

/** Rotation ``U diag(1, 1, det V) V^T`` and the signed singular values of a 3x3 matrix: the
 * Umeyama / Kabsch rotation (nearest rotation, Frobenius), and ``d . S`` for the scale. */
export function kabsch(M: Mat3): { R: Mat3; traceDS: number; rank: number } {
  const { U, d, V } = svd3(M);
  const sV = det3(V) < 0 ? -1 : 1;
  const Us: Mat3 = [U[0]!, U[1]!, U[2]! * sV, U[3]!, U[4]!, U[5]! * sV, U[6]!, U[7]!, U[8]! * sV];
  const R = matMul3(Us, transpose3(V));
  const rank = [d[0], d[1], Math.abs(d[2])].filter((x) => x > EPS).length;
  return { R, traceDS: d[0] + d[1] + sV * d[2], rank };
}

export function projectToSO3(M: Mat3): Mat3 {
  return kabsch(M).R;
}

export class Sim3 {
  constructor(readonly R: Mat3 = [...I3], readonly t: Vec3 = [0, 0, 0], readonly s = 1) {}

  apply(p: Vec3 | number[]): Vec3 {
    const r = matVec3(this.R, p);
    return [this.s * r[0] + this.t[0], this.s * r[1] + this.t[1], this.s * r[2] + this.t[2]];
  }

  compose(o: Sim3): Sim3 {
    const r = matVec3(this.R, o.t);
    return new Sim3(matMul3(this.R, o.R), [this.s * r[0] + this.t[0], this.s * r[1] + this.t[1], this.s * r[2] + this.t[2]], this.s * o.s);
  }

  inverse(): Sim3 {
    const Rt = transpose3(this.R);
    const r = matVec3(Rt, this.t);
    return new Sim3(Rt, [-r[0] / this.s, -r[1] / this.s, -r[2] / this.s], 1 / this.s);
  }

  /** 4x4 row-major ``[sR t; 0 1]``. */
  matrix(): number[] {
    const R = this.R, s = this.s;
    return [s * R[0]!, s * R[1]!, s * R[2]!, this.t[0], s * R[3]!, s * R[4]!, s * R[5]!, this.t[1], s * R[6]!, s * R[7]!, s * R[8]!, this.t[2], 0, 0, 0, 1];
  }

  /** A 4x4 camera-to-source pose (row-major) as a camera-to-target pose. */
  applyPose(T: number[]): number[] {
    const R: Mat3 = [T[0]!, T[1]!, T[2]!, T[4]!, T[5]!, T[6]!, T[8]!, T[9]!, T[10]!];
    const Rn = matMul3(this.R, R);
    const c = this.apply([T[3]!, T[7]!, T[11]!]);
    return [Rn[0]!, Rn[1]!, Rn[2]!, c[0], Rn[3]!, Rn[4]!, Rn[5]!, c[1], Rn[6]!, Rn[7]!, Rn[8]!, c[2], 0, 0, 0, 1];
  }
}

/** Least-squares ``y ≈ s R x + t`` over weighted points (weights 0/1), as umeyama_batch for one
 * window: ``ok`` false where the weighted cross-covariance has rank below 2. */
export function umeyamaWeighted(x: Vec3[], y: Vec3[], w: number[], withScale: boolean): { R: Mat3; t: Vec3; s: number; ok: boolean } {
  let n = 0;
  const mx: Vec3 = [0, 0, 0], my: Vec3 = [0, 0, 0];
  for (let k = 0; k < x.length; k++) {
    const wk = w[k]!;
    n += wk;
    for (let i = 0; i < 3; i++) {
      mx[i] += wk * x[k]![i]!;
      my[i] += wk * y[k]![i]!;
    }
  }
  n = Math.max(n, 1e-300);
  for (let i = 0; i < 3; i++) {
    mx[i] /= n;
    my[i] /= n;
  }
  const cov = new Array<number>(9).fill(0);
  let varx = 0;
  for (let k = 0; k < x.length; k++) {
    const wk = w[k]!;
    if (wk === 0) continue;
    const xc = [x[k]![0] - mx[0], x[k]![1] - mx[1], x[k]![2] - mx[2]];
    const yc = [y[k]![0] - my[0], y[k]![1] - my[1], y[k]![2] - my[2]];
    varx += wk * (xc[0]! * xc[0]! + xc[1]! * xc[1]! + xc[2]! * xc[2]!);
    for (let i = 0; i < 3; i++) for (let j = 0; j < 3; j++) cov[3 * i + j] += wk * yc[i]! * xc[j]!;
  }
  for (let i = 0; i < 9; i++) cov[i] /= n;
  varx /= n;
  const { R, traceDS, rank } = kabsch(cov);
  const s = withScale ? traceDS / (varx > 0 ? varx : 1) : 1;
  const r = matVec3(R, mx);
  return { R, t: [my[0] - s * r[0], my[1] - s * r[1], my[2] - s * r[2]], s, ok: rank >= 2 };
}

/** Unweighted Umeyama; throws when the points are too few or degenerate (as ``umeyama``). */
export function umeyama(x: Vec3[], y: Vec3[], withScale = false): Sim3 {
  if (x.length !== y.length) throw new RangeError("point sets must both be (N, 3)");
  if (x.length < 2) throw new RangeError(`alignment needs at least 2 points, got ${x.length}`);
  const r = umeyamaWeighted(x, y, x.map(() => 1), withScale);
  if (!r.ok) throw new RangeError("degenerate point sets (covariance rank < 2): too little motion to align");
  return new Sim3(r.R, r.t, r.s);
}

// ------------------------------------------------------------------------------- quaternions

/** A rotation as [x, y, z, w] with w >= 0: the row of K = 4 q q^T with the largest diagonal
 * entry, normalised (the reference's quat_from_matrix_batch). */
export function quatFromMatrix(R: Mat3): Quat {
  const [r0, r1, r2, r3, r4, r5, r6, r7, r8] = R as [number, number, number, number, number, number, number, number, number];
  const xx = 1 + r0 - r4 - r8, yy = 1 - r0 + r4 - r8, zz = 1 - r0 - r4 + r8, ww = 1 + r0 + r4 + r8;
  const xy = r1 + r3, xz = r2 + r6, yz = r5 + r7, xw = r7 - r5, yw = r2 - r6, zw = r3 - r1;
  const diag = [xx, yy, zz, ww];
  let i = 0;
  for (let k = 1; k < 4; k++) if (diag[k]! > diag[i]!) i = k;
  let q: Quat = i === 0 ? [xx, xy, xz, xw] : i === 1 ? [xy, yy, yz, yw] : i === 2 ? [xz, yz, zz, zw] : [xw, yw, zw, ww];
  const n = Math.hypot(...q);
  q = q.map((v) => v / n) as Quat;
  return q[3] < 0 ? (q.map((v) => -v) as Quat) : q;
}

export { quatToMatrix } from "./pose.js";

/** Weighted median of values with weights (the reference's weighted_median, one row). */
export function weightedMedian(r: number[], w: number[]): number {
  const order = r.map((_, i) => i).sort((a, b) => r[a]! - r[b]!);
  let total = 0;
  for (const x of w) total += x;
  let cw = 0;
  for (const i of order) {
    cw += w[i]!;
    if (cw >= 0.5 * total) return r[i]!;
  }
  return r[order[order.length - 1]!]!;
}

const qdot = (a: Quat, b: Quat): number => a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3];
const qangle = (a: Quat, b: Quat): number => 2 * Math.acos(Math.min(Math.abs(qdot(a, b)), 1));

function quatWMean(q: Quat[], w: number[], ref: Quat): Quat {
  const m: Quat = [0, 0, 0, 0];
  for (let k = 0; k < q.length; k++) {
    const sg = qdot(q[k]!, ref) < 0 ? -w[k]! : w[k]!;
    for (let i = 0; i < 4; i++) m[i] += sg * q[k]![i]!;
  }
  const n = Math.hypot(...m);
  return m.map((v) => v / n) as Quat;
}

/** Robust weighted average of rotations: weighted medoid, then Huber-reweighted chordal means
 * (the reference's huber_quat_mean). */
export function huberQuatMean(q: Quat[], w: number[], iters = 3): Quat {
  const N = q.length;
  let j = -1, best = Infinity;
  const ang: number[][] = q.map((a) => q.map((b) => qangle(a, b)));
  for (let i = 0; i < N; i++) {
    if (!(w[i]! > 0)) continue;
    let s = 0;
    for (let k = 0; k < N; k++) s += ang[i]![k]! * w[k]!;
    if (s < best) {
      best = s;
      j = i;
    }
  }
  if (j < 0) j = 0;
  const robust = w.filter((x) => x > 0).length >= 3;
  let m = quatWMean(q, w, q[j]!);
  if (!robust || iters <= 0) return m;
  const c = Math.max(3 * weightedMedian(ang[j]!, w), 1e-9);
  for (let it = 0; it < iters; it++) {
    let anyFar = false;
    const ww = q.map((qi, i) => {
      const a = qangle(qi, m);
      if (a > c && w[i]! > 0) {
        anyFar = true;
        return (w[i]! * c) / Math.max(a, 1e-12);
      }
      return w[i]!;
    });
    if (!anyFar) break;
    m = quatWMean(q, ww, m);
  }
  return m;
}

const dist3 = (a: Vec3, b: Vec3): number => Math.hypot(a[0] - b[0], a[1] - b[1], a[2] - b[2]);

/** Robust weighted mean of points (the reference's huber_mean). */
export function huberMean(P: Vec3[], w: number[], iters = 3): Vec3 {
  const N = P.length;
  const D = P.map((a) => P.map((b) => dist3(a, b)));
  let j = -1, best = Infinity;
  for (let i = 0; i < N; i++) {
    if (!(w[i]! > 0)) continue;
    let s = 0;
    for (let k = 0; k < N; k++) s += D[i]![k]! * w[k]!;
    if (s < best) {
      best = s;
      j = i;
    }
  }
  if (j < 0) j = 0;
  const wmean = (ww: number[]): Vec3 => {
    const m: Vec3 = [0, 0, 0];
    let sw = 0;
    for (let k = 0; k < N; k++) {
      sw += ww[k]!;
      for (let i = 0; i < 3; i++) m[i] += ww[k]! * P[k]![i]!;
    }
    return [m[0] / sw, m[1] / sw, m[2] / sw];
  };
  let m = wmean(w);
  const robust = w.filter((x) => x > 0).length >= 3;
  if (!robust || iters <= 0) return m;
  const c = Math.max(3 * weightedMedian(D[j]!, w), 1e-12);
  for (let it = 0; it < iters; it++) {
    let anyFar = false;
    const ww = P.map((p, i) => {
      const d = dist3(p, m);
      if (d > c && w[i]! > 0) {
        anyFar = true;
        return (w[i]! * c) / Math.max(d, 1e-15);
      }
      return w[i]!;
    });
    if (!anyFar) break;
    m = wmean(ww);
  }
  return m;
}

// ------------------------------------------------------------------------------- headings

/** A rotation Q with Q [0, 0, 1] = up; the other axes a fixed completion. */
export function frameWithUp(up: Vec3 | number[]): Mat3 {
  const n = norm3(up);
  if (!Number.isFinite(n) || n < 1e-9) throw new RangeError(`up axis must be a non-zero finite vector, got ${JSON.stringify(up)}`);
  const z: Vec3 = [up[0]! / n, up[1]! / n, up[2]! / n];
  const a: Vec3 = Math.abs(z[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0];
  let x = cross(a, z);
  const nx = norm3(x);
  x = [x[0] / nx, x[1] / nx, x[2] / nx];
  const y = cross(z, x);
  return [x[0], y[0], z[0], x[1], y[1], z[1], x[2], y[2], z[2]];
}

export function rotZ(th: number): Mat3 {
  const c = Math.cos(th), s = Math.sin(th);
  return [c, -s, 0, s, c, 0, 0, 0, 1];
}

const wrap = (a: number): number => Math.atan2(Math.sin(a), Math.cos(a));

/** Robust average of rotations constrained to map up_source onto up_target (heading about up
 * only): the weighted circular L1 median of each rotation's best heading. */
export function averageHeadings(Rs: Mat3[], upTarget: Vec3 | number[], upSource: Vec3 | number[], weights?: number[], iters = 30): Mat3 {
  const Qt = frameWithUp(upTarget), Qs = frameWithUp(upSource);
  const QtT = transpose3(Qt);
  const th = Rs.map((R) => {
    const M = matMul3(QtT, matMul3(R, Qs));
    return Math.atan2(M[3]! - M[1]!, M[0]! + M[4]!);
  });
  const w = weights ?? th.map(() => 1);
  let ss = 0, cc = 0;
  for (let k = 0; k < th.length; k++) {
    ss += w[k]! * Math.sin(th[k]!);
    cc += w[k]! * Math.cos(th[k]!);
  }
  let m = Math.atan2(ss, cc);
  if (th.length >= 3) {
    for (let it = 0; it < iters; it++) {
      let num = 0, den = 0;
      for (let k = 0; k < th.length; k++) {
        const r = wrap(th[k]! - m);
        const ww = w[k]! / Math.max(Math.abs(r), 1e-9);
        num += ww * r;
        den += ww;
      }
      const step = num / den;
      m += step;
      if (Math.abs(step) < 1e-12) break;
    }
  }
  return matMul3(Qt, matMul3(rotZ(m), transpose3(Qs)));
}

/** Rotation angle (degrees) of a rotation matrix. */
export function rotationAngleDeg(R: Mat3): number {
  const c = Math.max(-1, Math.min(1, (R[0]! + R[4]! + R[8]! - 1) / 2));
  const v = [R[7]! - R[5]!, R[2]! - R[6]!, R[3]! - R[1]!];
  const s = Math.hypot(v[0]!, v[1]!, v[2]!) / 2;
  return (Math.atan2(s, c) * 180) / Math.PI;
}
