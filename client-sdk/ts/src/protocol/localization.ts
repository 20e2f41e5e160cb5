/**
 * The localization API's request and response (docs/protocol.md §11), validated as
 * openflame.protocol.localization's models (unknown fields refused; an ``ok`` answer carries a
 * pose and a confidence; any other carries no pose).
 */
import { parseGeoPose, parseMapPose, type GeoPose, type MapPose, type CameraAxes } from "./pose.js";
import { fail, int, join, lit, num, obj, opt, req, str } from "./validate.js";

export const CAMERA_MODELS: Record<string, string[]> = {
  SIMPLE_PINHOLE: ["f", "cx", "cy"],
  PINHOLE: ["fx", "fy", "cx", "cy"],
  SIMPLE_RADIAL: ["f", "cx", "cy", "k"],
  RADIAL: ["f", "cx", "cy", "k1", "k2"],
  OPENCV: ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"],
};

export interface Intrinsics {
  model: "SIMPLE_PINHOLE" | "PINHOLE" | "SIMPLE_RADIAL" | "RADIAL" | "OPENCV";
  width: number;
  height: number;
  params: number[];
}

export interface GpsFix {
  lat: number;
  lon: number;
  accuracy_m: number;
  h?: number;
  /** The device's altitude (protocol 1.3), in ``altitude_datum``: W3C ``coords.altitude``. Never sent to a node. */
  altitude_m?: number | null;
  /** Its vertical accuracy (68 %): W3C ``coords.altitudeAccuracy``. */
  vertical_accuracy_m?: number | null;
  /** Default ``wgs84-ellipsoid`` (what the W3C Geolocation API gives). */
  altitude_datum?: "wgs84-ellipsoid" | "egm96-geoid" | "local-floor";
}

export interface LocalizationRequest {
  /** Absent: the node assumes a centred principal point and estimates the focal length. */
  intrinsics?: Intrinsics;
  gps?: GpsFix;
  timestamp?: number;
  request_id?: string;
  camera_axes: CameraAxes;
}

export type Status = "ok" | "uncertain" | "out_of_coverage" | "failed" | "unauthorized";

/** The statuses that carry a pose: ok, and uncertain (below the node's confidence floor: never used as ok). */
export const POSED: ReadonlySet<Status> = new Set<Status>(["ok", "uncertain"]);

export interface LocalizationResponse {
  status: Status;
  service_id?: string | null;
  request_id?: string | null;
  timestamp?: number | null;
  pose?: MapPose | null;
  confidence?: { value: number; method: string } | null;
  inliers?: { num_inliers: number; num_matches: number } | null;
  timings_ms: Record<string, number>;
  geopose?: GeoPose | null;
  message?: string | null;
}

export function checkIntrinsics(v: unknown, loc = "intrinsics"): Intrinsics {
  const o = obj(v, loc, ["model", "width", "height", "params"]);
  const model = lit(req(o, "model", loc), join(loc, "model"), Object.keys(CAMERA_MODELS) as Intrinsics["model"][]);
  const width = int(req(o, "width", loc), join(loc, "width"), { ge: 1, le: 20000 });
  const height = int(req(o, "height", loc), join(loc, "height"), { ge: 1, le: 20000 });
  const p = req(o, "params", loc);
  if (!Array.isArray(p) || !p.every((x) => typeof x === "number")) fail(join(loc, "params"), "Input should be a valid list of numbers");
  const names = CAMERA_MODELS[model]!;
  if (p.length !== names.length) fail(loc, `${model} takes ${names.length} params (${names.join(", ")}), got ${p.length}`);
  if (!p.every(Number.isFinite)) fail(loc, "intrinsics params must be finite");
  if (p[0] <= 0 || ((model === "PINHOLE" || model === "OPENCV") && p[1] <= 0)) fail(loc, "focal lengths must be positive");
  return { model, width, height, params: p as number[] };
}

export function parseLocalizationResponse(v: unknown): LocalizationResponse {
  const fields = ["status", "service_id", "request_id", "timestamp", "pose", "confidence", "inliers", "timings_ms", "geopose", "message"];
  const o = obj(v, "", fields);
  const s = (x: unknown, l: string) => str(x, l);
  const r: LocalizationResponse = {
    status: lit(req(o, "status", ""), "status", ["ok", "uncertain", "out_of_coverage", "failed", "unauthorized"] as const),
    service_id: opt(o, "service_id", "", s),
    request_id: opt(o, "request_id", "", s),
    timestamp: opt(o, "timestamp", "", (x, l) => num(x, l)),
    pose: opt(o, "pose", "", parseMapPose),
    confidence: opt(o, "confidence", "", (x, l) => {
      const c = obj(x, l, ["value", "method"]);
      return { value: num(req(c, "value", l), join(l, "value"), { ge: 0, le: 1 }), method: str(req(c, "method", l), join(l, "method"), { min: 1, max: 64 }) };
    }),
    inliers: opt(o, "inliers", "", (x, l) => {
      const c = obj(x, l, ["num_inliers", "num_matches"]);
      return { num_inliers: int(req(c, "num_inliers", l), join(l, "num_inliers"), { ge: 0 }), num_matches: int(req(c, "num_matches", l), join(l, "num_matches"), { ge: 0 }) };
    }),
    timings_ms: (() => {
      const t = o["timings_ms"];
      if (t === undefined) return {};
      if (typeof t !== "object" || t === null || Array.isArray(t)) fail("timings_ms", "Input should be a valid dictionary");
      for (const [k, x] of Object.entries(t)) num(x, `timings_ms.${k}`);
      return t as Record<string, number>;
    })(),
    geopose: opt(o, "geopose", "", parseGeoPose),
    message: opt(o, "message", "", s),
  };
  if (POSED.has(r.status) && (!r.pose || !r.confidence)) fail("", `Value error, an '${r.status}' answer carries a pose and a confidence`);
  if (!POSED.has(r.status) && r.pose) fail("", `Value error, a '${r.status}' answer carries no pose`);
  return r;
}

/** The registry's HTTP discovery answer (§15) as a client reads it: the rows are checked one by
 * one by the discoverer, so one bad row drops one service. */
export interface DiscoveryAnswer {
  method: "cells" | "spatial";
  precision: number;
  query_cells: number;
  truncated: boolean;
  services: unknown[];
}

export function parseDiscoveryAnswer(v: unknown): DiscoveryAnswer {
  if (typeof v !== "object" || v === null || Array.isArray(v)) fail("", "Input should be a valid dictionary");
  const o = v as Record<string, unknown>; // extra fields are ignored, as pydantic's default
  const services = req(o, "services", "");
  if (!Array.isArray(services)) fail("services", "Input should be a valid list");
  return {
    method: lit(req(o, "method", ""), "method", ["cells", "spatial"] as const),
    precision: int(req(o, "precision", ""), "precision"),
    query_cells: int(req(o, "query_cells", ""), "query_cells"),
    truncated: o["truncated"] === undefined ? false : (() => {
      if (typeof o["truncated"] !== "boolean") fail("truncated", "Input should be a valid boolean");
      return o["truncated"] as boolean;
    })(),
    services,
  };
}

export interface DiscoveryRow {
  service_id: string;
  organization: string;
  manifest_url: string;
  manifest_sha256: string | null;
  manifest_version: number;
  host: string;
  port: number;
}

export function parseDiscoveryRow(v: unknown): DiscoveryRow {
  if (typeof v !== "object" || v === null || Array.isArray(v)) fail("", "Input should be a valid dictionary");
  const o = v as Record<string, unknown>;
  const sha = o["manifest_sha256"];
  if (!("manifest_sha256" in o)) fail("manifest_sha256", "Field required");
  return {
    service_id: str(req(o, "service_id", ""), "service_id"),
    organization: str(req(o, "organization", ""), "organization"),
    manifest_url: str(req(o, "manifest_url", ""), "manifest_url"),
    manifest_sha256: sha === null ? null : str(sha, "manifest_sha256"),
    manifest_version: int(req(o, "manifest_version", ""), "manifest_version"),
    host: str(req(o, "host", ""), "host"),
    port: int(req(o, "port", ""), "port"),
  };
}
