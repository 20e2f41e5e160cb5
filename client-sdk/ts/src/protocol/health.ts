/**
 * The ``GET /health`` answers of the node and the registry (docs/protocol.md §22), as
 * openflame.protocol.health, for a monitor in a browser or in Node: validated field by field
 * (unknown fields refused, every field present, as the Python models). ``publication.dns`` is the
 * DNS publisher's report, present only when the registry's publisher gives one.
 */
import { nullable } from "./nodeinfo.js";
import { bool, fail, fromText, int, join, list, lit, num, obj, req, str, type Obj } from "./validate.js";

export interface MapHealth { version: number | null; frame_id: string; metric_scale: boolean; images: number; points3D: number }
export interface RegistrarStatus {
  registry: string;
  registered: boolean;
  lease_expires_at: number | null;
  last_error: string | null;
  register: number;
  renew: number;
  deregister: number;
  errors: number;
  /** Changed specs handed to the registrar (a new map version or anchor). */
  updates: number;
}
export interface AdmissionStatus {
  inflight: number;
  queued: number;
  per_client: number;
  wait_s: number;
  running: number;
  waiting: number;
  refused: Record<string, number>;
}
/** The node's ``GET /health``. */
export interface NodeHealth {
  status: "ok";
  map: MapHealth;
  conf: string;
  place_gate: number | null;
  confidence_method: string;
  masking: string | null;
  access: string;
  privacy: { stores_images: boolean; retention_days: number };
  registration: RegistrarStatus | null;
  admission: AdmissionStatus;
}

export interface SkippedService { service_id: string; reason: string }
export interface DnsPublicationStatus {
  zones: number;
  services: number;
  cursor: number | null;
  skipped: SkippedService[];
  legacy_pending: boolean;
  signed: boolean;
}
export interface PublicationStatus {
  role: "publisher" | "standby";
  published: number;
  cursor: number | null;
  generation: number | null;
  services: number | null;
  last_error: string | null;
  skipped: SkippedService[];
  dns?: DnsPublicationStatus | null;
}
/** The registry's ``GET /health``. */
export interface RegistryHealth { status: "ok"; publication: PublicationStatus; organizations: number; services_live: number }

// ---------------------------------------------------------------- validation

const nat = (v: unknown, l: string): number => int(v, l, { ge: 0 });
const s = (v: unknown, l: string): string => str(v, l);
const n = (v: unknown, l: string): number => num(v, l);
const i = (v: unknown, l: string): number => int(v, l);
/** Each named field with its check, at ``loc``. */
function fields<T>(o: Obj, loc: string, checks: Record<string, (v: unknown, l: string) => unknown>): T {
  const out: Obj = {};
  for (const [k, f] of Object.entries(checks)) out[k] = f(req(o, k, loc), join(loc, k));
  return out as T;
}
const orNull = <T>(f: (v: unknown, l: string) => T) => (v: unknown, l: string): T | null => (v === null ? null : f(v, l));

function registrar(v: unknown, loc: string): RegistrarStatus {
  const c = { registry: s, registered: (x: unknown, l: string) => bool(x, l), lease_expires_at: orNull(n), last_error: orNull(s),
    register: nat, renew: nat, deregister: nat, errors: nat, updates: nat };
  return fields(obj(v, loc, Object.keys(c)), loc, c);
}

function admission(v: unknown, loc: string): AdmissionStatus {
  const refused = (x: unknown, l: string): Record<string, number> => {
    if (typeof x !== "object" || x === null || Array.isArray(x)) fail(l, "Input should be a valid dictionary");
    return Object.fromEntries(Object.entries(x).map(([k, c]) => [k, int(c, join(l, k))]));
  };
  const c = { inflight: nat, queued: nat, per_client: nat, wait_s: (x: unknown, l: string) => num(x, l, { ge: 0 }),
    running: nat, waiting: nat, refused };
  return fields(obj(v, loc, Object.keys(c)), loc, c);
}

/** The node's ``GET /health`` (an object or its JSON text); a ``ValidationError`` names the field. */
export function parseNodeHealth(v: unknown): NodeHealth {
  const o = obj(fromText(v), "", ["status", "map", "conf", "place_gate", "confidence_method", "masking", "access", "privacy",
    "registration", "admission"]);
  const mc = { version: orNull((x, l) => int(x, l, { ge: 1 })), frame_id: s, metric_scale: (x: unknown, l: string) => bool(x, l),
    images: nat, points3D: nat };
  const pr = obj(req(o, "privacy", ""), "privacy", ["stores_images", "retention_days"]);
  const stores = pr.stores_images === undefined ? false : bool(pr.stores_images, "privacy.stores_images");
  const days = pr.retention_days === undefined ? 0 : int(pr.retention_days, "privacy.retention_days", { ge: 0, le: 3650 });
  if (stores !== days > 0) fail("privacy", "stores_images must be true exactly when retention_days > 0");
  return {
    status: lit(req(o, "status", ""), "status", ["ok"] as const),
    map: fields(obj(req(o, "map", ""), "map", Object.keys(mc)), "map", mc),
    conf: s(req(o, "conf", ""), "conf"),
    place_gate: nullable(o, "place_gate", "", n),
    confidence_method: s(req(o, "confidence_method", ""), "confidence_method"),
    masking: nullable(o, "masking", "", s),
    access: s(req(o, "access", ""), "access"),
    privacy: { stores_images: stores, retention_days: days },
    registration: nullable(o, "registration", "", registrar),
    admission: admission(req(o, "admission", ""), "admission"),
  };
}

function skipped(v: unknown, l: string): SkippedService[] {
  return list(v, l, (x, lx) => {
    const c = { service_id: s, reason: s };
    return fields<SkippedService>(obj(x, lx, Object.keys(c)), lx, c);
  });
}

function dnsStatus(v: unknown, loc: string): DnsPublicationStatus {
  const c = { zones: nat, services: nat, cursor: orNull(i), skipped, legacy_pending: (x: unknown, l: string) => bool(x, l),
    signed: (x: unknown, l: string) => bool(x, l) };
  return fields(obj(v, loc, Object.keys(c)), loc, c);
}

/** The registry's ``GET /health``; a ``ValidationError`` names the field at fault. */
export function parseRegistryHealth(v: unknown): RegistryHealth {
  const o = obj(fromText(v), "", ["status", "publication", "organizations", "services_live"]);
  const c = { role: (x: unknown, l: string) => lit(x, l, ["publisher", "standby"] as const), published: nat, cursor: orNull(i),
    generation: orNull(i), services: orNull(nat), last_error: orNull(s), skipped };
  const p = obj(req(o, "publication", ""), "publication", [...Object.keys(c), "dns"]);
  const publication = fields<PublicationStatus>(p, "publication", c);
  if ("dns" in p) publication.dns = p.dns === null ? null : dnsStatus(p.dns, "publication.dns");
  return {
    status: lit(req(o, "status", ""), "status", ["ok"] as const),
    publication,
    organizations: nat(req(o, "organizations", ""), "organizations"),
    services_live: nat(req(o, "services_live", ""), "services_live"),
  };
}
