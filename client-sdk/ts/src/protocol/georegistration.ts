/**
 * ``POST /v1/map/georegistration`` (docs/protocol.md §21), as openflame.protocol.georegistration:
 * the request (control points, or a placed anchor with its accuracy and scale) and the node's
 * answer (the anchor, the fit's RMS and residuals, the scale applied), validated field by field
 * (unknown fields refused, as the Python models). The request is held to JSON's types here; the
 * Python reader also takes a number written as a string.
 */
import type { GeoPose } from "./pose.js";
import { parseGeoPose } from "./pose.js";
import { bool, fail, finite, fromText, int, join, list, num, obj, req, type Obj } from "./validate.js";

/** The most control points one request may give. */
export const MAX_CONTROL_POINTS = 1000;

/** A spot of the map (map coordinates) and where it is on the Earth (WGS 84, ellipsoidal height). */
export interface ControlPoint { map: number[]; lat: number; lon: number; h?: number }

/** Control points (fitted; ``dry_run``: the fit only, nothing saved) or a placed anchor. */
export interface GeoRegistrationIn {
  control_points?: ControlPoint[] | null;
  max_rms_m?: number;
  anchor?: GeoPose | null;
  accuracy_m?: number | null;
  /** Map units to metres, for a map without metric scale. */
  scale?: number | null;
  dry_run?: boolean;
}

/** The node's answer; ``version`` is null for a dry run, ``residuals_m`` empty for a placed anchor. */
export interface GeoRegistration {
  version: number | null;
  anchor: GeoPose;
  rms_residual_m: number;
  residuals_m: number[];
  scale: number;
  waypoints_scaled: number;
}

// ---------------------------------------------------------------- validation

function positive(v: unknown, l: string, le: number): number {
  const x = num(v, l, { le });
  if (!(x > 0)) fail(l, "Input should be greater than 0");
  return x;
}
function finiteAnchor(g: GeoPose, loc: string): GeoPose {
  const p = g.position, q = g.quaternion;
  if (![p.lat, p.lon, p.h, q.x, q.y, q.z, q.w].every(Number.isFinite)) fail(loc, "anchor: not finite");
  return g;
}

function controlPoint(v: unknown, loc: string): ControlPoint {
  const o = obj(v, loc, ["map", "lat", "lon", "h"]);
  const out: ControlPoint = {
    map: list(req(o, "map", loc), join(loc, "map"), finite, { min: 3, max: 3 }),
    lat: num(req(o, "lat", loc), join(loc, "lat"), { ge: -90, le: 90 }),
    lon: num(req(o, "lon", loc), join(loc, "lon"), { ge: -180, le: 180 }),
  };
  if ("h" in o) out.h = finite(o.h, join(loc, "h"));
  return out;
}

/** The request body (an object or its JSON text); a ``ValidationError`` names the field at fault.
 * Which of control points and anchor is given, and how many points, the node checks. */
export function parseGeoRegistrationIn(v: unknown): GeoRegistrationIn {
  const o = obj(fromText(v), "", ["control_points", "max_rms_m", "anchor", "accuracy_m", "scale", "dry_run"]);
  const out: Obj = {};
  const orNull = <T>(k: string, f: (x: unknown, l: string) => T) => {
    if (k in o) out[k] = o[k] === null ? null : f(o[k], k);
  };
  orNull("control_points", (x, l) => list(x, l, controlPoint, { max: MAX_CONTROL_POINTS }));
  if ("max_rms_m" in o) out.max_rms_m = positive(o.max_rms_m, "max_rms_m", 1000);
  orNull("anchor", (x, l) => finiteAnchor(parseGeoPose(x, l), l));
  orNull("accuracy_m", (x, l) => num(x, l, { ge: 0, le: 10000 }));
  orNull("scale", (x, l) => positive(x, l, 1e6));
  if ("dry_run" in o) out.dry_run = bool(o.dry_run, "dry_run");
  return out as GeoRegistrationIn;
}

/** The node's answer; a ``ValidationError`` names the field at fault. */
export function parseGeoRegistration(v: unknown): GeoRegistration {
  const o = obj(fromText(v), "", ["version", "anchor", "rms_residual_m", "residuals_m", "scale", "waypoints_scaled"]);
  const version = req(o, "version", "");
  return {
    version: version === null ? null : int(version, "version", { ge: 1 }),
    anchor: finiteAnchor(parseGeoPose(req(o, "anchor", ""), "anchor"), "anchor"),
    rms_residual_m: num(req(o, "rms_residual_m", ""), "rms_residual_m", { ge: 0 }),
    residuals_m: list(req(o, "residuals_m", ""), "residuals_m", (x, l) => num(x, l), { max: MAX_CONTROL_POINTS }),
    scale: positive(req(o, "scale", ""), "scale", Infinity),
    waypoints_scaled: int(req(o, "waypoints_scaled", ""), "waypoints_scaled", { ge: 0 }),
  };
}
