/**
 * Pose conventions, conversions and OGC GeoPose 1.0 Basic-Quaternion (docs/protocol.md §10), as
 * openflame.protocol.pose and openflame.protocol.geodesy. Matrices are row-major ``number[]``
 * (3x3: 9 entries; 4x4: 16). WGS 84 geodesy is closed-form (ECEF) and iterative (the inverse,
 * to below 1e-9 m), Vincenty's inverse for distances.
 */
import { ValidationError } from "./errors.js";
import { fail, join, num, obj, req, str, lit, type Obj } from "./validate.js";

export type Mat3 = number[]; // 9, row-major
export type Vec3 = [number, number, number];
export type Quat = [number, number, number, number]; // x, y, z, w
export type CameraAxes = "opencv" | "opengl";


export interface GeoPose {
  position: { lat: number; lon: number; h: number };
  quaternion: { x: number; y: number; z: number; w: number };
}

export interface MapPose {
  frame_id: string;
  convention: "camera_to_map";
  camera_axes: CameraAxes;
  position: { x: number; y: number; z: number };
  orientation: { x: number; y: number; z: number; w: number };
}

export const QUATERNION_NORM_TOLERANCE = 1e-3;

// ---------------------------------------------------------------- wire validation

export function parseQuaternion(v: unknown, loc: string): GeoPose["quaternion"] {
  const o = obj(v, loc, ["x", "y", "z", "w"]);
  return { x: num(req(o, "x", loc), join(loc, "x")), y: num(req(o, "y", loc), join(loc, "y")), z: num(req(o, "z", loc), join(loc, "z")), w: num(req(o, "w", loc), join(loc, "w")) };
}

export function parseVector3(v: unknown, loc: string): { x: number; y: number; z: number } {
  const o = obj(v, loc, ["x", "y", "z"]);
  return { x: num(req(o, "x", loc), join(loc, "x")), y: num(req(o, "y", loc), join(loc, "y")), z: num(req(o, "z", loc), join(loc, "z")) };
}

export function parseGeoPose(v: unknown, loc: string): GeoPose {
  const o = obj(v, loc, ["position", "quaternion"]);
  const pl = join(loc, "position");
  const p = obj(req(o, "position", loc), pl, ["lat", "lon", "h"]);
  const position = {
    lat: num(req(p, "lat", pl), join(pl, "lat"), { ge: -90, le: 90 }),
    lon: num(req(p, "lon", pl), join(pl, "lon"), { ge: -180, le: 180 }),
    h: num(req(p, "h", pl), join(pl, "h")),
  };
  const q = parseQuaternion(req(o, "quaternion", loc), join(loc, "quaternion"));
  const n = Math.hypot(q.x, q.y, q.z, q.w);
  if (!Number.isFinite(n) || Math.abs(n - 1) > QUATERNION_NORM_TOLERANCE) {
    fail(loc, `GeoPose quaternion must be a unit quaternion, its length is ${n.toPrecision(6)}`);
  }
  return { position, quaternion: q };
}

export function parseMapPose(v: unknown, loc: string): MapPose {
  const o: Obj = obj(v, loc, ["frame_id", "convention", "camera_axes", "position", "orientation"]);
  return {
    frame_id: str(req(o, "frame_id", loc), join(loc, "frame_id")),
    convention: o["convention"] === undefined ? "camera_to_map" : lit(o["convention"], join(loc, "convention"), ["camera_to_map"] as const),
    camera_axes: o["camera_axes"] === undefined ? "opencv" : lit(o["camera_axes"], join(loc, "camera_axes"), ["opencv", "opengl"] as const),
    position: parseVector3(req(o, "position", loc), join(loc, "position")),
    orientation: parseQuaternion(req(o, "orientation", loc), join(loc, "orientation")),
  };
}

// ---------------------------------------------------------------- rotations

export function quatToMatrix(q: Quat | number[]): Mat3 {
  const n = Math.hypot(q[0]!, q[1]!, q[2]!, q[3]!);
  const x = q[0]! / n, y = q[1]! / n, z = q[2]! / n, w = q[3]! / n;
  return [
    1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
    2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
    2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
  ];
}

/** [x, y, z, w] of a rotation matrix with w >= 0 (Shepperd's method, as the reference). */
export function matrixToQuat(R: Mat3): Quat {
  const [r00, r01, r02, r10, r11, r12, r20, r21, r22] = R as [number, number, number, number, number, number, number, number, number];
  const tr = r00 + r11 + r22;
  let q: Quat;
  if (tr > 0) {
    const s = 2 * Math.sqrt(tr + 1);
    q = [(r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s, 0.25 * s];
  } else if (r00 > r11 && r00 > r22) {
    const s = 2 * Math.sqrt(1 + r00 - r11 - r22);
    q = [0.25 * s, (r01 + r10) / s, (r02 + r20) / s, (r21 - r12) / s];
  } else if (r11 > r22) {
    const s = 2 * Math.sqrt(1 + r11 - r00 - r22);
    q = [(r01 + r10) / s, 0.25 * s, (r12 + r21) / s, (r02 - r20) / s];
  } else {
    const s = 2 * Math.sqrt(1 + r22 - r00 - r11);
    q = [(r02 + r20) / s, (r12 + r21) / s, 0.25 * s, (r10 - r01) / s];
  }
  const n = Math.hypot(...q);
  q = q.map((v) => v / n) as Quat;
  return q[3] < 0 ? (q.map((v) => -v) as Quat) : q;
}

export function matMul3(A: Mat3, B: Mat3): Mat3 {
  const C = new Array<number>(9);
  for (let i = 0; i < 3; i++) {
    for (let j = 0; j < 3; j++) C[3 * i + j] = A[3 * i]! * B[j]! + A[3 * i + 1]! * B[3 + j]! + A[3 * i + 2]! * B[6 + j]!;
  }
  return C;
}

export function transpose3(A: Mat3): Mat3 {
  return [A[0]!, A[3]!, A[6]!, A[1]!, A[4]!, A[7]!, A[2]!, A[5]!, A[8]!];
}

export function matVec3(A: Mat3, v: Vec3 | number[]): Vec3 {
  return [
    A[0]! * v[0]! + A[1]! * v[1]! + A[2]! * v[2]!,
    A[3]! * v[0]! + A[4]! * v[1]! + A[5]! * v[2]!,
    A[6]! * v[0]! + A[7]! * v[1]! + A[8]! * v[2]!,
  ];
}

/** Camera-to-map rigid pose: ``p_map = R p_cam + t``. */
export interface RigidPose {
  R: Mat3;
  t: Vec3;
  cameraAxes: CameraAxes;
}

const FLIP_YZ: Mat3 = [1, 0, 0, 0, -1, 0, 0, 0, -1];

export function withCameraAxes(p: RigidPose, axes: CameraAxes): RigidPose {
  if (axes === p.cameraAxes) return p;
  return { R: matMul3(p.R, FLIP_YZ), t: [...p.t] as Vec3, cameraAxes: axes };
}

export function fromCamFromWorld(Rcw: Mat3, tcw: Vec3): RigidPose {
  const Rt = transpose3(Rcw);
  const t = matVec3(Rt, tcw);
  return { R: Rt, t: [-t[0], -t[1], -t[2]], cameraAxes: "opencv" };
}

export function poseFromWire(p: MapPose): RigidPose {
  const q = p.orientation;
  return { R: quatToMatrix([q.x, q.y, q.z, q.w]), t: [p.position.x, p.position.y, p.position.z], cameraAxes: p.camera_axes };
}

export function poseToWire(p: RigidPose, frameId: string): MapPose {
  const [x, y, z, w] = matrixToQuat(p.R);
  return { frame_id: frameId, convention: "camera_to_map", camera_axes: p.cameraAxes, position: { x: p.t[0], y: p.t[1], z: p.t[2] }, orientation: { x, y, z, w } };
}

/** 4x4 row-major matrix of a rigid pose. */
export function poseMatrix(p: { R: Mat3; t: Vec3 }): number[] {
  const R = p.R, t = p.t;
  return [R[0]!, R[1]!, R[2]!, t[0], R[3]!, R[4]!, R[5]!, t[1], R[6]!, R[7]!, R[8]!, t[2], 0, 0, 0, 1];
}

// ---------------------------------------------------------------- WGS 84 geodesy

const A = 6378137.0;
const F = 1 / 298.257223563;
const E2 = F * (2 - F);
const B = A * (1 - F);
const RAD = Math.PI / 180;

export function geodeticToEcef(lat: number, lon: number, h: number): Vec3 {
  const la = lat * RAD, lo = lon * RAD;
  const s = Math.sin(la), c = Math.cos(la);
  const N = A / Math.sqrt(1 - E2 * s * s);
  return [(N + h) * c * Math.cos(lo), (N + h) * c * Math.sin(lo), (N * (1 - E2) + h) * s];
}

export function ecefToGeodetic(p: Vec3): [number, number, number] {
  const [x, y, z] = p;
  const lon = Math.atan2(y, x);
  const r = Math.hypot(x, y);
  if (r < 1e-9) return [z >= 0 ? 90 : -90, lon / RAD, Math.abs(z) - B];
  // Bowring's start, then Newton-like fixed point on the latitude (converges in a few steps).
  let lat = Math.atan2(z, r * (1 - E2));
  let h = 0;
  for (let k = 0; k < 10; k++) {
    const s = Math.sin(lat);
    const N = A / Math.sqrt(1 - E2 * s * s);
    h = r / Math.cos(lat) - N;
    const next = Math.atan2(z, r * (1 - (E2 * N) / (N + h)));
    const done = Math.abs(next - lat) < 1e-15;
    lat = next;
    if (done) break;
  }
  const s = Math.sin(lat), c = Math.cos(lat);
  const N = A / Math.sqrt(1 - E2 * s * s);
  // the height from the better-conditioned formula for the latitude band
  h = Math.abs(c) > 0.1 ? r / c - N : z / s - N * (1 - E2);
  return [lat / RAD, lon / RAD, h];
}

/** Rotation whose columns are the East, North, Up unit vectors at (lat, lon) in ECEF. */
export function ecefFromEnuRotation(lat: number, lon: number): Mat3 {
  const la = lat * RAD, lo = lon * RAD;
  const sl = Math.sin(la), cl = Math.cos(la), so = Math.sin(lo), co = Math.cos(lo);
  return [-so, -sl * co, cl * co, co, -sl * so, cl * so, 0, cl, sl];
}

/** Geodesic distance (m) on WGS 84 by Vincenty's inverse formula (sub-millimetre; falls back
 * to a spherical estimate for nearly antipodal points where it does not converge). */
export function distanceM(lat1: number, lon1: number, lat2: number, lon2: number): number {
  const L = (lon2 - lon1) * RAD;
  const U1 = Math.atan((1 - F) * Math.tan(lat1 * RAD)), U2 = Math.atan((1 - F) * Math.tan(lat2 * RAD));
  const sU1 = Math.sin(U1), cU1 = Math.cos(U1), sU2 = Math.sin(U2), cU2 = Math.cos(U2);
  let lam = L, sinS = 0, cosS = 0, sig = 0, cos2a = 0, cos2sm = 0;
  for (let i = 0; i < 200; i++) {
    const sl = Math.sin(lam), cl = Math.cos(lam);
    sinS = Math.hypot(cU2 * sl, cU1 * sU2 - sU1 * cU2 * cl);
    if (sinS === 0) return 0;
    cosS = sU1 * sU2 + cU1 * cU2 * cl;
    sig = Math.atan2(sinS, cosS);
    const sina = (cU1 * cU2 * sl) / sinS;
    cos2a = 1 - sina * sina;
    cos2sm = cos2a !== 0 ? cosS - (2 * sU1 * sU2) / cos2a : 0;
    const C = (F / 16) * cos2a * (4 + F * (4 - 3 * cos2a));
    const prev = lam;
    lam = L + (1 - C) * F * sina * (sig + C * sinS * (cos2sm + C * cosS * (-1 + 2 * cos2sm * cos2sm)));
    if (Math.abs(lam - prev) < 1e-12) {
      const u2 = (cos2a * (A * A - B * B)) / (B * B);
      const AA = 1 + (u2 / 16384) * (4096 + u2 * (-768 + u2 * (320 - 175 * u2)));
      const BB = (u2 / 1024) * (256 + u2 * (-128 + u2 * (74 - 47 * u2)));
      const dS = BB * sinS * (cos2sm + (BB / 4) * (cosS * (-1 + 2 * cos2sm * cos2sm) - (BB / 6) * cos2sm * (-3 + 4 * sinS * sinS) * (-3 + 4 * cos2sm * cos2sm)));
      return B * AA * (sig - dS);
    }
  }
  return sig * 6371008.8;
}

/** The GeoPose of a camera from its map pose and the map's geo anchor (§10). */
export function mapPoseToGeoPose(pose: RigidPose, anchor: GeoPose, scale = 1.0): GeoPose {
  const a = anchor.position, qa = anchor.quaternion;
  const Renu0Map = quatToMatrix([qa.x, qa.y, qa.z, qa.w]);
  const Recef0 = ecefFromEnuRotation(a.lat, a.lon);
  const o = geodeticToEcef(a.lat, a.lon, a.h);
  const d = matVec3(Recef0, matVec3(Renu0Map, [scale * pose.t[0], scale * pose.t[1], scale * pose.t[2]]));
  const [lat, lon, h] = ecefToGeodetic([o[0] + d[0], o[1] + d[1], o[2] + d[2]]);
  const Renu = matMul3(transpose3(ecefFromEnuRotation(lat, lon)), matMul3(Recef0, matMul3(Renu0Map, pose.R)));
  const [x, y, z, w] = matrixToQuat(Renu);
  return { position: { lat, lon, h }, quaternion: { x, y, z, w } };
}

export { ValidationError };
