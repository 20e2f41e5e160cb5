/**
 * Waypoints and landmarks (docs/protocol.md §18), as openflame.protocol.waypoints: the
 * ``openflame-waypoints/1`` document a node serves at ``GET /v1/waypoints``, validated field by
 * field (unknown fields refused), and a landmark placed in the app's frame through the service the
 * app uses. A waypoint with a ``kind`` is a landmark: its id outlives the map's versions
 * (``node update`` keeps the frame, ``node align`` moves positions and keeps ids), so content
 * anchored to the id stays where it belongs.
 */
import { Sim3 } from "./geometry.js";
import { ValidationError } from "./errors.js";
import { fail, finite, int, join, lit, list, obj, opt, req, str, type Obj } from "./validate.js";

export const FORMAT = "openflame-waypoints/1";
export const LANDMARK_KINDS = ["door", "elevator", "stairs", "exit", "room", "custom"] as const;
export type LandmarkKind = (typeof LANDMARK_KINDS)[number];
const ID_RE = /^[A-Za-z0-9_-]{1,64}$/;
const TAG_RE = /^[\w.:-](?:[\w .:-]{0,30}[\w.:-])?$/u;

export interface Position {
  x: number;
  y: number;
  z: number;
}

export interface Waypoint {
  id: string;
  name: string;
  kind: LandmarkKind | null;
  tags: string[];
  description: string;
  position: Position;
  created: string;
  updated: string;
}

export interface WaypointDocument {
  format: string;
  service_id: string | null;
  frame_id: string;
  revision: number;
  updated: string | null;
  waypoints: Waypoint[];
}

export class LandmarkError extends Error {
  override name = "LandmarkError";
}

function position(v: unknown, loc: string): Position {
  const o = obj(v, loc, ["x", "y", "z"]);
  return { x: finite(req(o, "x", loc), join(loc, "x")), y: finite(req(o, "y", loc), join(loc, "y")), z: finite(req(o, "z", loc), join(loc, "z")) };
}

function text(v: unknown, loc: string, max: number, min = 0): string {
  const s = str(v, loc, { max }).trim();
  if ([...s].some((c) => c.charCodeAt(0) < 32 || (c.charCodeAt(0) >= 0x7f && c.charCodeAt(0) < 0xa0))) fail(loc, "must not contain control characters");
  if (s.length < min) fail(loc, "must not be blank");
  return s;
}

function waypoint(v: unknown, loc: string): Waypoint {
  const o: Obj = obj(v, loc, ["id", "name", "kind", "tags", "description", "position", "created", "updated"]);
  const tags = o.tags === undefined ? [] : list(o.tags, join(loc, "tags"), (t, l) => str(t, l, { pattern: TAG_RE }), { max: 16 });
  return {
    id: str(req(o, "id", loc), join(loc, "id"), { pattern: ID_RE }),
    name: text(req(o, "name", loc), join(loc, "name"), 80, 1),
    kind: opt(o, "kind", loc, (k, l) => lit(k, l, LANDMARK_KINDS)),
    tags: [...new Set(tags)],
    description: o.description === undefined ? "" : text(o.description, join(loc, "description"), 500),
    position: position(req(o, "position", loc), join(loc, "position")),
    created: str(req(o, "created", loc), join(loc, "created")),
    updated: str(req(o, "updated", loc), join(loc, "updated")),
  };
}

/** A waypoint document as an app reads it; a ``ValidationError`` names the field at fault. */
export function parseWaypointDocument(v: unknown): WaypointDocument {
  const o = obj(typeof v === "string" ? JSON.parse(v) : v, "", ["format", "service_id", "frame_id", "revision", "updated", "waypoints"]);
  const format = o.format === undefined ? FORMAT : str(o.format, "format");
  if (format !== FORMAT) fail("format", `'${format}' is not '${FORMAT}'`);
  const waypoints = o.waypoints === undefined ? [] : list(o.waypoints, "waypoints", waypoint);
  const ids = waypoints.map((w) => w.id);
  if (new Set(ids).size !== ids.length) fail("waypoints", "an id appears twice");
  return {
    format,
    service_id: opt(o, "service_id", "", (x, l) => str(x, l)),
    frame_id: str(req(o, "frame_id", ""), "frame_id"),
    revision: o.revision === undefined ? 0 : int(o.revision, "revision", { ge: 0 }),
    updated: opt(o, "updated", "", (x, l) => str(x, l)),
    waypoints,
  };
}

/** The answer of ``POST /v1/waypoints`` (201) and ``PUT /v1/waypoints/{id}``: the waypoint as stored
 * and the document's revision now (as openflame.protocol.waypoints.WaypointWritten). */
export interface WaypointWritten { waypoint: Waypoint; revision: number }
/** The answer of ``DELETE /v1/waypoints/{id}`` (WaypointDeleted). */
export interface WaypointDeleted { deleted: string; revision: number }

/** A write's answer; a ``ValidationError`` names the field at fault. */
export function parseWaypointWritten(v: unknown): WaypointWritten {
  const o = obj(typeof v === "string" ? JSON.parse(v) : v, "", ["waypoint", "revision"]);
  return { waypoint: waypoint(req(o, "waypoint", ""), "waypoint"), revision: int(req(o, "revision", ""), "revision", { ge: 1 }) };
}

/** A delete's answer; a ``ValidationError`` names the field at fault. */
export function parseWaypointDeleted(v: unknown): WaypointDeleted {
  const o = obj(typeof v === "string" ? JSON.parse(v) : v, "", ["deleted", "revision"]);
  return { deleted: str(req(o, "deleted", ""), "deleted", { pattern: ID_RE }), revision: int(req(o, "revision", ""), "revision", { ge: 1 }) };
}

export function findLandmark(doc: WaypointDocument, id: string): Waypoint {
  const w = doc.waypoints.find((x) => x.id === id);
  if (!w) throw new LandmarkError(`no landmark '${id.slice(0, 64)}' in the waypoints of frame '${doc.frame_id}'`);
  return w;
}

/** A landmark's position in the app's frame: its map position moved by ``appFromMap`` (a Sim3,
 * or a 4x4 row-major matrix). ``frameId`` / ``serviceId``, when given, must be the document's. */
export function landmarkPosition(
  doc: WaypointDocument,
  id: string,
  appFromMap: Sim3 | number[],
  opts: { frameId?: string; serviceId?: string } = {},
): [number, number, number] {
  if (opts.frameId !== undefined && doc.frame_id !== opts.frameId) {
    throw new LandmarkError(`the waypoints are of frame '${doc.frame_id}', the service's map is '${opts.frameId}'`);
  }
  if (opts.serviceId !== undefined && doc.service_id !== null && doc.service_id !== opts.serviceId) {
    throw new LandmarkError(`the waypoints are of service '${doc.service_id}', not '${opts.serviceId}'`);
  }
  const p = findLandmark(doc, id).position;
  if (appFromMap instanceof Sim3) return appFromMap.apply([p.x, p.y, p.z]);
  const T = appFromMap;
  if (T.length !== 16) throw new ValidationError("appFromMap: a Sim3 or a 4x4 row-major matrix");
  return [0, 1, 2].map((r) => T[4 * r]! * p.x + T[4 * r + 1]! * p.y + T[4 * r + 2]! * p.z + T[4 * r + 3]!) as [number, number, number];
}

/** What :func:`resolveLandmark` needs of a session: the selected service and its frame graph. */
export interface LandmarkSession {
  selected: string | null;
  graph: { appFromMap(serviceId: string): Sim3 | null };
}

/** A landmark of the selected service placed in the app's frame, or null while the session has
 * no selected service, or the document belongs to another one, or its map is not linked yet. */
export function resolveLandmark(session: LandmarkSession, doc: WaypointDocument, id: string, frameId?: string): [number, number, number] | null {
  const sid = session.selected;
  if (sid === null || (doc.service_id !== null && doc.service_id !== sid)) return null;
  const T = session.graph.appFromMap(sid);
  return T === null ? null : landmarkPosition(doc, id, T, frameId === undefined ? {} : { frameId });
}

/** ``GET <endpoint>/v1/waypoints`` of a node, at most ``maxBytes`` read, parsed and validated. */
export async function fetchWaypoints(
  endpointUrl: string,
  opts: { token?: string; maxBytes?: number; fetch?: typeof fetch; signal?: AbortSignal } = {},
): Promise<WaypointDocument> {
  const f = opts.fetch ?? fetch;
  const headers: Record<string, string> = { accept: "application/json" };
  if (opts.token) headers.authorization = `Bearer ${opts.token}`;
  const r = await f(endpointUrl.replace(/\/+$/, "") + "/v1/waypoints", { headers, signal: opts.signal });
  if (!r.ok) throw new LandmarkError(`waypoints: HTTP ${r.status}`);
  const body = new Uint8Array(await r.arrayBuffer());
  if (body.length > (opts.maxBytes ?? 2_000_000)) throw new LandmarkError(`waypoints: answer of ${body.length} bytes is too large`);
  return parseWaypointDocument(new TextDecoder().decode(body));
}
