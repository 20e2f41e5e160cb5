/**
 * The node's scan API (docs/protocol.md §20), as openflame.protocol.scans: what the Scan page
 * sends (a frame's pose and intrinsics in the ``X-OpenFLAME-Frame`` header, the GPS fixes) and
 * what the node answers (a scan's status, a stored frame, the fixes kept, a build started),
 * validated field by field (unknown fields refused, as the Python models). A job carries the keys
 * of its state only: ``recording`` has ``state``; ``building`` adds ``stage``, ``frames``,
 * ``started``; ``done`` adds ``map``, ``images``, ``points3D``, ``finished``; ``failed`` adds
 * ``error``, ``finished``. The request bodies are held to JSON's types here; the Python reader
 * also takes a number written as a string.
 */
import { fail, finite, fromText, int, join, list, lit, num, obj, req, str, type Obj } from "./validate.js";

/** A scan's id: 16 lowercase hex digits. */
export const SCAN_ID_PATTERN = /^[0-9a-f]{16}$/;
/** The longest ``stage`` and ``error`` a job reports. */
export const MAX_STAGE = 200;
export const MAX_ERROR = 1000;

/** One frame's pose and intrinsics: nerfstudio's frame entry, sent in ``X-OpenFLAME-Frame``. */
export interface ScanFrame {
  /** 4x4 camera-to-world, row-major, OpenGL camera axes (WebXR's viewer pose). */
  transform_matrix: number[][];
  fl_x: number;
  fl_y: number;
  cx: number;
  cy: number;
  w: number;
  h: number;
  /** The frame's time, seconds. */
  t?: number | null;
}

export interface GpsFix { t: number; lat: number; lon: number; accuracy_m: number; alt?: number | null }
/** ``PUT /v1/scans/{id}/gps``: the scan's GPS fixes (replacing those sent before). */
export interface ScanGps { fixes: GpsFix[] }

export type ScanState = "recording" | "building" | "done" | "failed";
export interface ScanJob {
  state: ScanState;
  stage?: string | null;
  frames?: number | null;
  started?: number | null;
  map?: string | null;
  images?: number | null;
  points3D?: number | null;
  error?: string | null;
  finished?: number | null;
}
export interface ScanLimits { max_frames: number; max_frame_bytes: number; max_scan_bytes: number }

/** ``POST /v1/scans`` (201) and ``GET /v1/scans/{id}``: the frames held, the caps, the build job. */
export interface ScanStatus {
  id: string;
  frames: number[];
  bytes: number;
  gps_fixes: number;
  limits: ScanLimits;
  job: ScanJob;
}
/** ``PUT /v1/scans/{id}/frames/{index}``: the frame stored; the scan's frames and bytes now. */
export interface FrameStored { index: number; frames: number; bytes: number }
/** ``PUT /v1/scans/{id}/gps``: the fixes kept. */
export interface GpsStored { gps_fixes: number }

// ---------------------------------------------------------------- validation

const nat = (v: unknown, l: string): number => int(v, l, { ge: 0 });
/** A number strictly between ``lo`` and ``hi`` (pydantic's ``gt``/``lt``). */
function open(v: unknown, l: string, lo: number, hi: number): number {
  const x = num(v, l);
  if (!(x > lo)) fail(l, `Input should be greater than ${lo}`);
  if (!(x < hi)) fail(l, `Input should be less than ${hi}`);
  return x;
}
/** An optional key: absent stays absent, present is checked (null allowed). */
function maybe<T>(out: Obj, o: Obj, k: string, loc: string, f: (v: unknown, l: string) => T): void {
  if (k in o) out[k] = o[k] === null ? null : f(o[k], join(loc, k));
}

function isRotation(m: number[][]): boolean {
  for (let i = 0; i < 3; i++) {
    for (let j = 0; j < 3; j++) {
      const dot = m[i]![0]! * m[j]![0]! + m[i]![1]! * m[j]![1]! + m[i]![2]! * m[j]![2]!;
      if (Math.abs(dot - (i === j ? 1 : 0)) > 1e-3) return false;
    }
  }
  const [a, b, c] = [m[0]!, m[1]!, m[2]!];
  const det = a[0]! * (b[1]! * c[2]! - b[2]! * c[1]!) - a[1]! * (b[0]! * c[2]! - b[2]! * c[0]!) + a[2]! * (b[0]! * c[1]! - b[1]! * c[0]!);
  return det > 0;
}

/** The ``X-OpenFLAME-Frame`` header (an object or its JSON text); a ``ValidationError`` names the field. */
export function parseScanFrame(v: unknown): ScanFrame {
  const o = obj(fromText(v), "", ["transform_matrix", "fl_x", "fl_y", "cx", "cy", "w", "h", "t"]);
  const m = list(req(o, "transform_matrix", ""), "transform_matrix", (r, lr) => list(r, lr, (x, lx) => num(x, lx)));
  const rigid = "a 4x4 rigid transform (last row 0 0 0 1) is needed";
  if (m.length !== 4 || m.some((r) => r.length !== 4) || !m.every((r) => r.every(Number.isFinite))) fail("transform_matrix", rigid);
  if ([0, 0, 0, 1].some((x, i) => Math.abs(m[3]![i]! - x) > 1e-6)) fail("transform_matrix", rigid);
  if (!isRotation(m)) fail("transform_matrix", "the rotation part is not a rotation");
  const out: ScanFrame = {
    transform_matrix: m,
    fl_x: open(req(o, "fl_x", ""), "fl_x", 0, 1e6),
    fl_y: open(req(o, "fl_y", ""), "fl_y", 0, 1e6),
    cx: open(req(o, "cx", ""), "cx", -1e6, 1e6),
    cy: open(req(o, "cy", ""), "cy", -1e6, 1e6),
    w: int(req(o, "w", ""), "w", { ge: 16, le: 8192 }),
    h: int(req(o, "h", ""), "h", { ge: 16, le: 8192 }),
  };
  maybe(out as unknown as Obj, o, "t", "", finite);
  return out;
}

function gpsFix(v: unknown, loc: string): GpsFix {
  const o = obj(v, loc, ["t", "lat", "lon", "accuracy_m", "alt"]);
  const out: GpsFix = {
    t: finite(req(o, "t", loc), join(loc, "t")),
    lat: num(req(o, "lat", loc), join(loc, "lat"), { ge: -90, le: 90 }),
    lon: num(req(o, "lon", loc), join(loc, "lon"), { ge: -180, le: 180 }),
    accuracy_m: num(req(o, "accuracy_m", loc), join(loc, "accuracy_m"), { ge: 0, le: 1e5 }),
  };
  maybe(out as unknown as Obj, o, "alt", loc, finite);
  return out;
}

/** ``PUT /v1/scans/{id}/gps``'s body. */
export function parseScanGps(v: unknown): ScanGps {
  const o = obj(fromText(v), "", ["fixes"]);
  return { fixes: list(req(o, "fixes", ""), "fixes", gpsFix, { max: 10_000 }) };
}

const JOB = ["state", "stage", "frames", "started", "map", "images", "points3D", "error", "finished"];

/** A build job (``job`` of a status, the answer of ``POST /v1/scans/{id}/build``). */
export function parseScanJob(v: unknown, loc = ""): ScanJob {
  const o = obj(fromText(v), loc, JOB);
  const out: ScanJob = { state: lit(req(o, "state", loc), join(loc, "state"), ["recording", "building", "done", "failed"] as const) };
  const w = out as unknown as Obj;
  maybe(w, o, "stage", loc, (x, l) => str(x, l, { max: MAX_STAGE }));
  maybe(w, o, "frames", loc, nat);
  maybe(w, o, "started", loc, (x, l) => num(x, l));
  maybe(w, o, "map", loc, (x, l) => str(x, l));
  maybe(w, o, "images", loc, nat);
  maybe(w, o, "points3D", loc, nat);
  maybe(w, o, "error", loc, (x, l) => str(x, l, { max: MAX_ERROR }));
  maybe(w, o, "finished", loc, (x, l) => num(x, l));
  return out;
}

/** ``POST /v1/scans`` and ``GET /v1/scans/{id}``; a ``ValidationError`` names the field at fault. */
export function parseScanStatus(v: unknown): ScanStatus {
  const o = obj(fromText(v), "", ["id", "frames", "bytes", "gps_fixes", "limits", "job"]);
  const li = obj(req(o, "limits", ""), "limits", ["max_frames", "max_frame_bytes", "max_scan_bytes"]);
  return {
    id: str(req(o, "id", ""), "id", { pattern: SCAN_ID_PATTERN }),
    frames: list(req(o, "frames", ""), "frames", (x, l) => int(x, l)),
    bytes: nat(req(o, "bytes", ""), "bytes"),
    gps_fixes: nat(req(o, "gps_fixes", ""), "gps_fixes"),
    limits: {
      max_frames: nat(req(li, "max_frames", "limits"), "limits.max_frames"),
      max_frame_bytes: nat(req(li, "max_frame_bytes", "limits"), "limits.max_frame_bytes"),
      max_scan_bytes: nat(req(li, "max_scan_bytes", "limits"), "limits.max_scan_bytes"),
    },
    job: parseScanJob(req(o, "job", ""), "job"),
  };
}

/** ``PUT /v1/scans/{id}/frames/{index}``'s answer. */
export function parseFrameStored(v: unknown): FrameStored {
  const o = obj(fromText(v), "", ["index", "frames", "bytes"]);
  return { index: nat(req(o, "index", ""), "index"), frames: nat(req(o, "frames", ""), "frames"), bytes: nat(req(o, "bytes", ""), "bytes") };
}

/** ``PUT /v1/scans/{id}/gps``'s answer. */
export function parseGpsStored(v: unknown): GpsStored {
  const o = obj(fromText(v), "", ["gps_fixes"]);
  return { gps_fixes: nat(req(o, "gps_fixes", ""), "gps_fixes") };
}
