/**
 * What a node's page reads of its node (docs/protocol.md §19), as openflame.protocol.nodeinfo:
 * ``GET /v1/node`` (the service as the page shows it) and ``GET /v1/map`` (the map's statistics,
 * bounds and cameras), validated field by field (unknown fields refused, every field present, as
 * the Python models). ``coverage``, ``registration`` and the manifest's ``organization`` are other
 * documents' objects, carried as they are: checked to be objects, typed as the page reads them.
 */
import type { GeoPose } from "./pose.js";
import { parseGeoPose, parseVector3 } from "./pose.js";
import { bool, fail, int, join, list, num, obj, req, str, type Obj } from "./validate.js";

/** A coverage polygon (GeoJSON, WGS 84 [lon, lat]). */
export type PolygonGeometry = { type: "Polygon"; coordinates: number[][][] } | { type: "MultiPolygon"; coordinates: number[][][][] };
export interface BuildingRef { id: string; name?: string; osm?: string }
export interface LevelRef { name: string; ordinal: number; altitude: { min_m: number; max_m: number; datum?: string } }
/** A service spec's coverage as registered (openflame.protocol.registration). */
export interface SpecCoverage {
  geometry?: PolygonGeometry;
  floors?: string[];
  altitude?: { min_m: number; max_m: number; datum?: string };
  building?: BuildingRef;
  levels?: LevelRef[];
}

export interface TileSource { url: string | null; attribution: string }

export interface MapSummary {
  frame_id: string;
  conf: string;
  features: string | null;
  retrieval: string | null;
  masking: string | null;
  metric_scale: boolean;
  geo_anchor: GeoPose | null;
  geo_accuracy_m: number | null;
  version: number | null;
  up: { x: number; y: number; z: number } | null;
  source: string;
  created: number;
  created_utc: string;
  images: number;
  points3D: number;
}

export interface NodeInfo {
  service_id: string | null;
  name: string | null;
  organization: { name?: string; domain?: string } | null;
  endpoint_url: string | null;
  coverage: SpecCoverage | null;
  map: MapSummary;
  access: { mode: string; issuer: string | null; write_scope: string; waypoint_writes: boolean };
  privacy: { stores_images: boolean; retention_days: number };
  limits: { max_image_bytes: number; max_pixels: number };
  registration: { registered: boolean; registry: string; last_error: string | null } | null;
  manifest: { url: string; version: number | null; organization: Record<string, unknown> | null; expires: string | null; registry: string | null } | null;
  manifest_error: string | null;
  tiles: TileSource;
  waypoints: { count: number; revision: number; max: number; geojson: boolean };
}

/** A map image's camera: pinhole intrinsics and its pose camera-to-map (OpenCV axes). */
export interface MapCamera {
  name: string;
  width: number;
  height: number;
  fx: number;
  fy: number;
  cx: number;
  cy: number;
  R: number[]; // camera-to-map rotation, row-major 3x3
  t: number[]; // the camera centre in the map
}

export interface MapInfo extends MapSummary {
  bounds: { min: number[]; max: number[] };
  points: { url: string; count: number; total: number; layout: string };
  cameras: MapCamera[];
}

// ---------------------------------------------------------------- validation

/** A field that must be present and may be null (pydantic's ``X | None`` without a default).
 * @internal (shared with explorer.ts) */
export function nullable<T>(o: Obj, k: string, loc: string, f: (v: unknown, loc: string) => T): T | null {
  const v = req(o, k, loc);
  return v === null ? null : f(v, join(loc, k));
}

/** Any JSON object (another document's, carried as it is).
 * @internal (shared with explorer.ts) */
export function record(v: unknown, loc: string): Record<string, unknown> {
  if (typeof v !== "object" || v === null || Array.isArray(v)) fail(loc, "Input should be a valid dictionary");
  return v as Record<string, unknown>;
}

const s = (v: unknown, l: string): string => str(v, l);
const nat = (v: unknown, l: string): number => int(v, l, { ge: 0 });
const fixed = (n: number) => (v: unknown, l: string): number[] => list(v, l, (x, lx) => num(x, lx), { min: n, max: n });

/** A page's tile layer (`tiles` of /v1/node and /v1/explorer/config). */
export function parseTileSource(v: unknown, loc: string): TileSource {
  const o = obj(v, loc, ["url", "attribution"]);
  return { url: nullable(o, "url", loc, s), attribution: s(req(o, "attribution", loc), join(loc, "attribution")) };
}

const SUMMARY = ["frame_id", "conf", "features", "retrieval", "masking", "metric_scale", "geo_anchor", "geo_accuracy_m",
  "version", "up", "source", "created", "created_utc", "images", "points3D"];

function summary(o: Obj, loc: string): MapSummary {
  const f = (k: string) => join(loc, k);
  return {
    frame_id: s(req(o, "frame_id", loc), f("frame_id")),
    conf: s(req(o, "conf", loc), f("conf")),
    features: nullable(o, "features", loc, s),
    retrieval: nullable(o, "retrieval", loc, s),
    masking: nullable(o, "masking", loc, s),
    metric_scale: bool(req(o, "metric_scale", loc), f("metric_scale")),
    geo_anchor: nullable(o, "geo_anchor", loc, parseGeoPose),
    geo_accuracy_m: nullable(o, "geo_accuracy_m", loc, (x, l) => num(x, l)),
    version: nullable(o, "version", loc, (x, l) => int(x, l)),
    up: nullable(o, "up", loc, parseVector3),
    source: s(req(o, "source", loc), f("source")),
    created: num(req(o, "created", loc), f("created")),
    created_utc: s(req(o, "created_utc", loc), f("created_utc")),
    images: nat(req(o, "images", loc), f("images")),
    points3D: nat(req(o, "points3D", loc), f("points3D")),
  };
}

export function parseMapSummary(v: unknown, loc = ""): MapSummary {
  return summary(obj(v, loc, SUMMARY), loc);
}

function camera(v: unknown, loc: string): MapCamera {
  const o = obj(v, loc, ["name", "width", "height", "fx", "fy", "cx", "cy", "R", "t"]);
  const n = (k: string) => num(req(o, k, loc), join(loc, k));
  return {
    name: s(req(o, "name", loc), join(loc, "name")),
    width: nat(req(o, "width", loc), join(loc, "width")),
    height: nat(req(o, "height", loc), join(loc, "height")),
    fx: n("fx"), fy: n("fy"), cx: n("cx"), cy: n("cy"),
    R: fixed(9)(req(o, "R", loc), join(loc, "R")),
    t: fixed(3)(req(o, "t", loc), join(loc, "t")),
  };
}

/** ``GET /v1/map`` as the page reads it; a ``ValidationError`` names the field at fault. */
export function parseMapInfo(v: unknown): MapInfo {
  const o = obj(typeof v === "string" ? JSON.parse(v) : v, "", [...SUMMARY, "bounds", "points", "cameras"]);
  const b = obj(req(o, "bounds", ""), "bounds", ["min", "max"]);
  const p = obj(req(o, "points", ""), "points", ["url", "count", "total", "layout"]);
  return {
    ...summary(o, ""),
    bounds: { min: fixed(3)(req(b, "min", "bounds"), "bounds.min"), max: fixed(3)(req(b, "max", "bounds"), "bounds.max") },
    points: {
      url: s(req(p, "url", "points"), "points.url"),
      count: nat(req(p, "count", "points"), "points.count"),
      total: nat(req(p, "total", "points"), "points.total"),
      layout: s(req(p, "layout", "points"), "points.layout"),
    },
    cameras: list(req(o, "cameras", ""), "cameras", camera),
  };
}

/** ``GET /v1/node`` as the page reads it; a ``ValidationError`` names the field at fault. */
export function parseNodeInfo(v: unknown): NodeInfo {
  const o = obj(typeof v === "string" ? JSON.parse(v) : v, "", ["service_id", "name", "organization", "endpoint_url",
    "coverage", "map", "access", "privacy", "limits", "registration", "manifest", "manifest_error", "tiles", "waypoints"]);
  const a = obj(req(o, "access", ""), "access", ["mode", "issuer", "write_scope", "waypoint_writes"]);
  const pr = obj(req(o, "privacy", ""), "privacy", ["stores_images", "retention_days"]);
  const stores = pr.stores_images === undefined ? false : bool(pr.stores_images, "privacy.stores_images");
  const days = pr.retention_days === undefined ? 0 : int(pr.retention_days, "privacy.retention_days", { ge: 0, le: 3650 });
  if (stores !== days > 0) fail("privacy", "stores_images must be true exactly when retention_days > 0");
  const li = obj(req(o, "limits", ""), "limits", ["max_image_bytes", "max_pixels"]);
  const w = obj(req(o, "waypoints", ""), "waypoints", ["count", "revision", "max", "geojson"]);
  const manifest = nullable(o, "manifest", "", (x, l) => {
    const m = obj(x, l, ["url", "version", "organization", "expires", "registry"]);
    return {
      url: s(req(m, "url", l), join(l, "url")),
      version: nullable(m, "version", l, (y, ly) => int(y, ly)),
      organization: nullable(m, "organization", l, record),
      expires: nullable(m, "expires", l, s),
      registry: nullable(m, "registry", l, s),
    };
  });
  return {
    service_id: nullable(o, "service_id", "", s),
    name: nullable(o, "name", "", s),
    organization: nullable(o, "organization", "", record) as NodeInfo["organization"],
    endpoint_url: nullable(o, "endpoint_url", "", s),
    coverage: nullable(o, "coverage", "", record) as SpecCoverage | null,
    map: parseMapSummary(req(o, "map", ""), "map"),
    access: {
      mode: s(req(a, "mode", "access"), "access.mode"),
      issuer: nullable(a, "issuer", "access", s),
      write_scope: s(req(a, "write_scope", "access"), "access.write_scope"),
      waypoint_writes: bool(req(a, "waypoint_writes", "access"), "access.waypoint_writes"),
    },
    privacy: { stores_images: stores, retention_days: days },
    limits: {
      max_image_bytes: nat(req(li, "max_image_bytes", "limits"), "limits.max_image_bytes"),
      max_pixels: nat(req(li, "max_pixels", "limits"), "limits.max_pixels"),
    },
    registration: nullable(o, "registration", "", record) as NodeInfo["registration"],
    manifest,
    manifest_error: nullable(o, "manifest_error", "", s),
    tiles: parseTileSource(req(o, "tiles", ""), "tiles"),
    waypoints: {
      count: nat(req(w, "count", "waypoints"), "waypoints.count"),
      revision: nat(req(w, "revision", "waypoints"), "waypoints.revision"),
      max: nat(req(w, "max", "waypoints"), "waypoints.max"),
      geojson: bool(req(w, "geojson", "waypoints"), "waypoints.geojson"),
    },
  };
}
