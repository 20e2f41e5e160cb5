/**
 * The service manifest (docs/protocol.md §8), validated as openflame.protocol.manifest's models
 * do: unknown fields refused (except inside ``extensions``), types, patterns, lengths, and the
 * cross-field rules (expires after issued, endpoint under the organization's domain, map.up a
 * unit vector agreeing with the geo anchor, stores_images iff retention_days > 0).
 *
 * JSON types are taken strictly: a number where a string is expected (or ``1`` for ``true``) is
 * refused. The reference's pydantic (lax mode) coerces a few such values; a registry never
 * signs them, so both refuse every manifest a registry could produce wrongly and accept every
 * one it produces.
 */
import { parseCoverage, type Shape } from "./coverage.js";
import { SERVICE_ID_RE } from "./dnssd.js";
import { CoverageError, ValidationError } from "./errors.js";
import { parseGeoPose, parseVector3, quatToMatrix, type GeoPose } from "./pose.js";
import { displayText } from "./text.js";
import { parseTime, TIME_RE } from "./timefmt.js";
import { bool, fail, int, join, lit, list, num, obj, opt, req, str, type Obj } from "./validate.js";

export const MANIFEST_TYPE = "openflame/service-manifest";
export const SPEC_VERSION = "1.0";
export const MAX_MANIFEST_BYTES = 64 * 1024;
export const MAX_SAFE_INTEGER = 2 ** 53 - 1;
export const UP_NORM_TOLERANCE = 1e-3;
export const UP_AGREEMENT_DEG = 1.0;
const DOMAIN_RE = /^([a-z0-9]([a-z0-9-]{0,61}[a-z0-9])?\.)+[a-z]([a-z0-9-]{0,61}[a-z0-9])?$/;
const PLAIN_TEXT = /^[^\x00-\x1f\x7f]*$/;
const HEX64 = /^[0-9a-f]{64}$/;

export interface ServiceManifest {
  _type: string;
  spec_version: string;
  service_id: string;
  version: number;
  issued: string;
  expires: string;
  registry: string;
  organization: { domain: string; name: string };
  endpoint: { url: string };
  node_key: { keytype: "ed25519"; scheme: "ed25519"; keyval: { public: string } };
  coverage: Coverage;
  map: { frame_id: string; metric_scale: boolean; geo_anchor?: GeoPose; up?: { x: number; y: number; z: number } };
  capabilities: { apis: string[]; image_formats: string[]; max_image_bytes: number; max_pixels: number; confidence_methods: string[] };
  access: { mode: "public" | "token"; token_issuer?: string };
  privacy: { stores_images: boolean; retention_days: number };
  extensions: Record<string, unknown>;
}

export interface AltitudeRange { min_m: number; max_m: number; datum: string }
/** The building a service's coverage lies in (protocol 1.3, docs/protocol.md §8.1). */
export interface Building { id: string; name?: string; osm?: string }
/** One storey of a building: name, ordinal (0 = ground floor, negative below) and altitude range. */
export interface Level { name: string; ordinal: number; altitude: AltitudeRange }
export interface Coverage {
  geometry: Record<string, unknown>;
  /** Deprecated since 1.3: use ``levels``. */
  altitude?: AltitudeRange;
  /** Deprecated since 1.3: use ``levels``. */
  floors?: string[];
  building?: Building;
  levels?: Level[];
}

export const BUILDING_ID_RE = /^[A-Za-z0-9._:-]{1,64}$/;
export const OSM_REF_RE = /^(node|way|relation)\/[1-9][0-9]{0,15}$/;
export const MAX_LEVELS = 64;
export const ORDINAL_LIMIT = 1000;
export const ALTITUDE_LIMIT_M = 100_000;
const DATUMS = ["wgs84-ellipsoid", "egm96-geoid", "local-floor"] as const;

/** The endpoint URL's host, lower-cased, as Python's ``urlsplit(url).hostname``. */
export function urlHost(url: string): string {
  try {
    return new URL(url).hostname.replace(/^\[|\]$/g, "").toLowerCase();
  } catch {
    return "";
  }
}

function domain(v: unknown, loc: string): string {
  return str(v, loc, { max: 253, pattern: DOMAIN_RE });
}

function timestamp(v: unknown, loc: string): string {
  const s = str(v, loc, { pattern: TIME_RE });
  try {
    parseTime(s);
  } catch (e) {
    fail(loc, (e as Error).message);
  }
  return s;
}

function anchorUp(a: GeoPose | undefined): [number, number, number] | null {
  if (!a) return null;
  const q = a.quaternion;
  const R = quatToMatrix([q.x, q.y, q.z, q.w]);
  return [R[6]!, R[7]!, R[8]!];
}

/** The map's up axis in map coordinates: ``up``, else the one its geo anchor implies, else null. */
export function mapUpAxis(m: ServiceManifest["map"]): [number, number, number] | null {
  if (m.up) {
    const n = Math.hypot(m.up.x, m.up.y, m.up.z);
    return [m.up.x / n, m.up.y / n, m.up.z / n];
  }
  return anchorUp(m.geo_anchor);
}

function parseMap(v: unknown, loc: string): ServiceManifest["map"] {
  const o = obj(v, loc, ["frame_id", "metric_scale", "geo_anchor", "up"]);
  const out: ServiceManifest["map"] = {
    frame_id: str(req(o, "frame_id", loc), join(loc, "frame_id"), { min: 1, max: 128 }),
    metric_scale: bool(req(o, "metric_scale", loc), join(loc, "metric_scale")),
  };
  const ga = opt(o, "geo_anchor", loc, parseGeoPose);
  if (ga) out.geo_anchor = ga;
  const up = opt(o, "up", loc, parseVector3);
  if (up) {
    const u = [up.x, up.y, up.z];
    if (!u.every(Number.isFinite)) fail(loc, "map.up must be finite");
    const n = Math.hypot(...u);
    if (Math.abs(n - 1) > UP_NORM_TOLERANCE) fail(loc, `map.up must be a unit vector, its length is ${n.toPrecision(6)}`);
    const implied = anchorUp(ga ?? undefined);
    if (implied) {
      const cos = (u[0]! * implied[0] + u[1]! * implied[1] + u[2]! * implied[2]) / n;
      const angle = (Math.acos(Math.max(-1, Math.min(1, cos))) * 180) / Math.PI;
      if (angle > UP_AGREEMENT_DEG) {
        fail(loc, `map.up is ${angle.toFixed(2)} degrees from the up axis the geo_anchor implies (at most ${UP_AGREEMENT_DEG} allowed)`);
      }
    }
    out.up = up;
  }
  return out;
}

function parseAltitude(x: unknown, l: string): AltitudeRange {
  const a = obj(x, l, ["min_m", "max_m", "datum"]);
  const r = {
    min_m: num(req(a, "min_m", l), join(l, "min_m")),
    max_m: num(req(a, "max_m", l), join(l, "max_m")),
    datum: a["datum"] === undefined ? "wgs84-ellipsoid" : lit(a["datum"], join(l, "datum"), DATUMS),
  };
  if (r.min_m > r.max_m) fail(l, "Value error, altitude min_m is above max_m");
  return r;
}

const fmt = (v: number): string => String(Number(v.toPrecision(6)));

function parseBuilding(x: unknown, l: string): Building {
  const b = obj(x, l, ["id", "name", "osm"]);
  const out: Building = { id: str(req(b, "id", l), join(l, "id"), { pattern: BUILDING_ID_RE }) };
  const name = opt(b, "name", l, (v, nl) => displayText(str(v, nl, { min: 1, max: 200 }), nl, "building name"));
  if (name !== null) out.name = name;
  const osm = opt(b, "osm", l, (v, ol) => str(v, ol, { pattern: OSM_REF_RE }));
  if (osm !== null) out.osm = osm;
  return out;
}

function parseLevel(x: unknown, l: string): Level {
  const o = obj(x, l, ["name", "ordinal", "altitude"]);
  const name = displayText(str(req(o, "name", l), join(l, "name"), { min: 1, max: 32 }), join(l, "name"), "level name");
  const ordinal = int(req(o, "ordinal", l), join(l, "ordinal"), { ge: -ORDINAL_LIMIT, le: ORDINAL_LIMIT });
  const altitude = parseAltitude(req(o, "altitude", l), join(l, "altitude"));
  for (const v of [altitude.min_m, altitude.max_m]) {
    if (!Number.isFinite(v) || Math.abs(v) > ALTITUDE_LIMIT_M) fail(l, `Value error, level '${name}': altitude must be finite and within +-${ALTITUDE_LIMIT_M} m`);
  }
  if (!(altitude.min_m < altitude.max_m)) fail(l, `Value error, level '${name}': altitude min_m must be below max_m`);
  return { name, ordinal, altitude };
}

/** The cross-level rules of one service's levels (openflame.protocol.manifest.check_levels). */
export function checkLevels(levels: Level[], loc = "levels"): void {
  for (let i = 1; i < levels.length; i++) {
    const prev = levels[i - 1]!, cur = levels[i]!;
    if (cur.altitude.datum !== prev.altitude.datum) {
      fail(loc, `Value error, levels must share one altitude datum: level '${cur.name}' has '${cur.altitude.datum}', level '${prev.name}' '${prev.altitude.datum}'`);
    }
    if (cur.ordinal <= prev.ordinal) {
      fail(loc, `Value error, level ordinals must be unique and ascending: level '${cur.name}' (ordinal ${cur.ordinal}) follows level '${prev.name}' (ordinal ${prev.ordinal})`);
    }
    if (cur.altitude.min_m < prev.altitude.max_m) {
      fail(loc, `Value error, level altitude ranges must ascend without overlapping: level '${cur.name}' starts at ${fmt(cur.altitude.min_m)} m, below the top of level '${prev.name}' (${fmt(prev.altitude.max_m)} m)`);
    }
  }
}

/** Validate a manifest's ``coverage`` object (geometry, building, levels, the deprecated altitude and floors). */
export function parseCoverageObject(v: unknown, loc = "coverage"): Coverage {
  const o = obj(v, loc, ["geometry", "altitude", "floors", "building", "levels"]);
  const g = req(o, "geometry", loc);
  const gl = join(loc, "geometry");
  if (typeof g !== "object" || g === null || Array.isArray(g)) fail(gl, "Input should be a valid dictionary");
  const gt = (g as Obj)["type"];
  if (gt !== "Polygon" && gt !== "MultiPolygon") fail(gl, "Value error, coverage geometry must be a GeoJSON Polygon or MultiPolygon");
  try {
    parseCoverage(g);
  } catch (e) {
    if (e instanceof CoverageError) fail(gl, `Value error, ${e.message}`);
    throw e;
  }
  const out: Coverage = { geometry: g as Record<string, unknown> };
  const alt = opt(o, "altitude", loc, parseAltitude);
  if (alt) out.altitude = alt;
  const floors = opt(o, "floors", loc, (x, l) => list(x, l, (f, fl) => str(f, fl, { min: 1, max: 32 }), { max: 200 }));
  if (floors) out.floors = floors;
  const building = opt(o, "building", loc, parseBuilding);
  if (building) out.building = building;
  const levels = opt(o, "levels", loc, (x, l) => list(x, l, parseLevel, { min: 1, max: MAX_LEVELS }));
  if (levels) {
    if (!building) fail(loc, "Value error, coverage levels need a building");
    checkLevels(levels, loc);
    out.levels = levels;
  }
  return out;
}

/** Validate the ``signed`` body of a manifest envelope; throws ValidationError naming the field. */
export function parseManifest(v: unknown): ServiceManifest {
  const fields = ["_type", "type", "spec_version", "service_id", "version", "issued", "expires", "registry", "organization", "endpoint", "node_key", "coverage", "map", "capabilities", "access", "privacy", "extensions"];
  const o = obj(v, "", fields);
  const tkey = "_type" in o ? "_type" : "type";
  const m: ServiceManifest = {
    _type: o[tkey] === undefined ? MANIFEST_TYPE : lit(o[tkey], tkey, [MANIFEST_TYPE] as const),
    spec_version: o["spec_version"] === undefined ? SPEC_VERSION : lit(o["spec_version"], "spec_version", [SPEC_VERSION] as const),
    service_id: str(req(o, "service_id", ""), "service_id", { pattern: SERVICE_ID_RE }),
    version: int(req(o, "version", ""), "version", { ge: 1, le: MAX_SAFE_INTEGER }),
    issued: timestamp(req(o, "issued", ""), "issued"),
    expires: timestamp(req(o, "expires", ""), "expires"),
    registry: domain(req(o, "registry", ""), "registry"),
    organization: (() => {
      const x = obj(req(o, "organization", ""), "organization", ["domain", "name"]);
      return {
        domain: domain(req(x, "domain", "organization"), "organization.domain"),
        name: str(req(x, "name", "organization"), "organization.name", { min: 1, max: 200, pattern: PLAIN_TEXT }),
      };
    })(),
    endpoint: (() => {
      const x = obj(req(o, "endpoint", ""), "endpoint", ["url"]);
      const url = str(req(x, "url", "endpoint"), "endpoint.url", { max: 2000 });
      if (!/^https?:$/.test((() => { try { return new URL(url).protocol; } catch { return ""; } })()) || !urlHost(url)) {
        fail("endpoint.url", "Value error, endpoint url must be an absolute http(s) URL");
      }
      return { url };
    })(),
    node_key: (() => {
      const x = obj(req(o, "node_key", ""), "node_key", ["keytype", "scheme", "keyval"]);
      const kv = obj(req(x, "keyval", "node_key"), "node_key.keyval", ["public"]);
      return {
        keytype: x["keytype"] === undefined ? "ed25519" : lit(x["keytype"], "node_key.keytype", ["ed25519"] as const),
        scheme: x["scheme"] === undefined ? "ed25519" : lit(x["scheme"], "node_key.scheme", ["ed25519"] as const),
        keyval: { public: str(req(kv, "public", "node_key.keyval"), "node_key.keyval.public", { pattern: HEX64 }) },
      };
    })(),
    coverage: parseCoverageObject(req(o, "coverage", ""), "coverage"),
    map: parseMap(req(o, "map", ""), "map"),
    capabilities: (() => {
      const l = "capabilities";
      const x = obj(req(o, l, ""), l, ["apis", "image_formats", "max_image_bytes", "max_pixels", "confidence_methods"]);
      return {
        apis: list(req(x, "apis", l), `${l}.apis`, (a, al) => lit(a, al, ["openflame-localize/1", "oscp-geopose/2", "openflame-legacy/1"] as const), { min: 1 }),
        image_formats: x["image_formats"] === undefined ? ["image/jpeg"] : list(x["image_formats"], `${l}.image_formats`, (a, al) => lit(a, al, ["image/jpeg", "image/png"] as const)),
        max_image_bytes: x["max_image_bytes"] === undefined ? 8 * 1024 * 1024 : int(x["max_image_bytes"], `${l}.max_image_bytes`, { ge: 1, le: MAX_SAFE_INTEGER }),
        max_pixels: x["max_pixels"] === undefined ? 12_000_000 : int(x["max_pixels"], `${l}.max_pixels`, { ge: 1, le: MAX_SAFE_INTEGER }),
        confidence_methods: x["confidence_methods"] === undefined ? [] : list(x["confidence_methods"], `${l}.confidence_methods`, (a, al) => str(a, al)),
      };
    })(),
    access: (() => {
      const x = obj(req(o, "access", ""), "access", ["mode", "token_issuer"]);
      const mode = lit(req(x, "mode", "access"), "access.mode", ["public", "token"] as const);
      const issuer = opt(x, "token_issuer", "access", (a, al) => str(a, al));
      if (mode === "token" && !issuer) fail("access", "Value error, access mode 'token' needs a token_issuer");
      return issuer ? { mode, token_issuer: issuer } : { mode };
    })(),
    privacy: (() => {
      if (o["privacy"] === undefined) return { stores_images: false, retention_days: 0 };
      const x = obj(o["privacy"], "privacy", ["stores_images", "retention_days"]);
      const p = {
        stores_images: x["stores_images"] === undefined ? false : bool(x["stores_images"], "privacy.stores_images"),
        retention_days: x["retention_days"] === undefined ? 0 : int(x["retention_days"], "privacy.retention_days", { ge: 0, le: 3650 }),
      };
      if (p.stores_images !== p.retention_days > 0) fail("privacy", "Value error, stores_images must be true exactly when retention_days > 0");
      return p;
    })(),
    extensions: (() => {
      const x = o["extensions"];
      if (x === undefined) return {};
      if (typeof x !== "object" || x === null || Array.isArray(x)) fail("extensions", "Input should be a valid dictionary");
      return x as Record<string, unknown>;
    })(),
  };
  if (parseTime(m.expires) <= parseTime(m.issued)) fail("", "Value error, expires must be after issued");
  const host = urlHost(m.endpoint.url), dom = m.organization.domain;
  if (host !== dom && !host.endsWith("." + dom)) {
    fail("", `Value error, endpoint host '${host}' is not under the organization's domain '${dom}'`);
  }
  return m;
}

const shapes = new WeakMap<ServiceManifest, Shape>();

/** The parsed coverage of a validated manifest (cached). */
export function coverageShape(m: ServiceManifest): Shape {
  let s = shapes.get(m);
  if (!s) {
    s = parseCoverage(m.coverage.geometry);
    shapes.set(m, s);
  }
  return s;
}

export function endpointHost(m: ServiceManifest): string {
  return urlHost(m.endpoint.url);
}

export { ValidationError };
