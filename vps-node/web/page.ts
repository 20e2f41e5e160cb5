/**
 * The node page (served by the node at /): the service, its coverage on a map, the map's
 * statistics, access mode and retention; the 3D map with waypoint tagging; try a photo.
 * Everything comes from this node (same origin): /v1/node, /v1/map, /v1/map/points,
 * /v1/waypoints, /v1/localize; placing the map on the Earth (POST /v1/map/georegistration, with
 * the write token) from control points picked between the 3D map and the world map (their fit
 * previewed by a dry run before saving), or by hand: the footprint dragged, turned and, for a map
 * without metric scale, stretched over the tile layer.
 */
import "@openflame/web-common/common.css";
import "./style.css";
import { $, ApiError, apiError, expose, fetchJson, fillFacts, fmt, iso, say } from "@openflame/web-common/common";
import { L, Map2D, type Geometry } from "@openflame/web-common/map2d";
import { MapViewer, type MapCamera, type Pick } from "@openflame/web-common/viewer";
import type { georegistration, nodeinfo, pose, waypoints } from "@openflame/sdk";

type MapInfo = nodeinfo.MapInfo;
type NodeInfo = nodeinfo.NodeInfo;
type GeoPose = pose.GeoPose;
type Waypoint = waypoints.Waypoint;
type WaypointDocument = waypoints.WaypointDocument;

/** The map origin's GeoPose (protocol §10). */
type GeoAnchor = GeoPose;

/** A control point: a spot of the map (map coordinates) and where it is on the Earth. */
interface ControlPoint {
  map: [number, number, number];
  lat: number;
  lon: number;
  h: number;
  residual_m: number | null; // from the last fit the node made
}

type GeoAnswer = georegistration.GeoRegistration;

/** A placement by hand: the map's centre (``GeoState.centre``, map coordinates) at lat/lon/h, the
 * levelled map turned by ``yaw`` about the vertical (radians, counter-clockwise seen from above:
 * from East towards North) and scaled by ``scale`` (map units to metres; 1 for a metric map). */
interface Placement {
  lat: number;
  lon: number;
  h: number;
  yaw: number;
  scale: number;
}

interface GeoState {
  adding: boolean;
  map: Pick | null;
  world: { lat: number; lon: number } | null;
  points: ControlPoint[];
  saved: GeoAnswer | null;
  preview: GeoAnswer | null; // the node's fit of the control points, not saved (a dry run)
  previewing: number; // dry runs asked for (a later answer replaces an earlier one only)
  up: [number, number, number] | null; // the map's up axis (a gravity-aligned map), else null
  metric: boolean;
  place: Placement | null; // placing by hand (the footprint is dragged), else null
  dragging: { kind: "move" | "turn"; start: L.LatLng; from: Placement } | null;
  centre: [number, number, number] | null; // the map's centre: its cameras' mean
  handle_map: [number, number, number] | null; // the map point the turn handle is drawn at
  outline: [number, number, number][]; // map points seen from above (a sample of the map's points)
}

const state: {
  info: NodeInfo | null;
  viewer: MapViewer | null;
  map2d: Map2D | null;
  waypoints: Waypoint[];
  revision: number;
  editing: string | null; // waypoint id, or "new"
  pick: Pick | null;
  ready: boolean;
  ready_ms: number | null; // performance.now() once the map and its waypoints are drawn (the benchmark's load time)
  lastPhoto: unknown;
  errors: string[];
  cameras: MapCamera[];
  geo: GeoState;
} = {
  info: null, viewer: null, map2d: null, waypoints: [], revision: 0, editing: null, pick: null, ready: false, ready_ms: null, lastPhoto: null, errors: [],
  cameras: [], geo: {
    adding: false, map: null, world: null, points: [], saved: null, preview: null, previewing: 0,
    up: null, metric: true, place: null, dragging: null, centre: null, handle_map: null, outline: [],
  },
};
expose("node", state);

const TOKEN_KEY = "openflame-node-token";

function token(): string | null {
  const t = ($("token") as HTMLInputElement).value.trim();
  return t || null;
}

function auth(always = false): Record<string, string> {
  const t = token();
  const needed = always || state.info?.access.mode === "token";
  return t && needed ? { Authorization: `Bearer ${t}` } : {};
}

// ------------------------------------------------------------------ the service

/** The building and its levels (protocol 1.3), one row per level; the deprecated floors and
 * altitude of a service without levels as before. */
function levelFacts(c: NodeInfo["coverage"]): [string, string][] {
  const b = c?.building;
  if (b) {
    const rows: [string, string][] = [["building", `${b.name ? `${iso(b.name)} (${iso(b.id)})` : iso(b.id)}${b.osm ? `, OSM ${iso(b.osm)}` : ""}`]];
    for (const lv of c?.levels ?? []) {
      const a = lv.altitude;
      rows.push([`level ${lv.ordinal}`, `${iso(lv.name)}: ${fmt(a.min_m, 1)}–${fmt(a.max_m, 1)} m (${iso(a.datum ?? "wgs84-ellipsoid")})`]);
    }
    return rows;
  }
  return [
    ["floors", c?.floors?.map(iso).join(", ") ?? "—"],
    ["altitude", c?.altitude ? `${fmt(c.altitude.min_m, 1)}–${fmt(c.altitude.max_m, 1)} m` : "—"],
  ];
}

function showInfo(info: NodeInfo): void {
  $("name").textContent = info.name ?? info.service_id ?? "OpenFLAME node";
  document.title = `${iso($("name").textContent)} — OpenFLAME node`;
  const org = info.organization;
  $("org").textContent = org ? `${iso(org.name)}${org.domain ? ` (${iso(org.domain)})` : ""}` : info.manifest_error ? `organization unknown: ${iso(info.manifest_error)}` : "organization not published (no registration)";
  const reg = info.registration;
  fillFacts($("service"), [
    ["service id", info.service_id ?? "—"],
    ["endpoint", info.endpoint_url ?? location.origin],
    ["registry", reg ? `${reg.registered ? "registered" : "not registered"} with ${iso(reg.registry)}${reg.last_error ? ` (${iso(reg.last_error)})` : ""}` : "not configured"],
    ["manifest", info.manifest ? `version ${info.manifest.version}` : "—"],
    ...levelFacts(info.coverage),
  ]);
  const m = info.map;
  const anchor = m.geo_anchor ? `${m.geo_anchor.position.lat.toFixed(6)}, ${m.geo_anchor.position.lon.toFixed(6)}, h ${fmt(m.geo_anchor.position.h, 1)} m` : "none (map coordinates only)";
  fillFacts($("mapstats"), [
    ["frame", m.frame_id],
    ["images", String(m.images)],
    ["points", m.points3D.toLocaleString("en")],
    ["features", `${iso(m.features ?? "?")}${m.retrieval && m.retrieval !== "none" ? ` + ${iso(m.retrieval)} retrieval` : ""}${m.masking ? `, ${iso(m.masking)} masking` : ""} (${iso(m.conf)})`],
    ["built", `${iso(m.created_utc)} (${iso(m.source)})`],
    ["scale", m.metric_scale ? "metric (1 unit = 1 m)" : "arbitrary (not metric)"],
    ["geo anchor", anchor],
    ["placement accuracy", m.geo_anchor && m.geo_accuracy_m !== null && m.geo_accuracy_m !== undefined ? `${fmt(m.geo_accuracy_m, 3)} m (stated)` : "—"],
    ["map version", m.version !== undefined ? String(m.version) : "—"],
  ]);
  const a = info.access;
  fillFacts($("access"), [
    ["access", a.mode === "token" ? `token: a JWT from ${a.issuer ? iso(a.issuer) : "the organization's issuer"}` : "public: anyone may localize"],
    ["retention", info.privacy.stores_images ? `query photos kept ${info.privacy.retention_days} days` : "query photos are never stored"],
    ["waypoint writes", a.waypoint_writes ? `a token with scope ${iso(a.write_scope)}` : "off on this node"],
    ["upload limit", `${(info.limits.max_image_bytes / 1048576).toFixed(1)} MiB, ${(info.limits.max_pixels / 1e6).toFixed(1)} Mpx`],
  ]);
  ($("wp-geojson") as HTMLAnchorElement).hidden = !info.waypoints.geojson;
  showCoverage(info);
}

function showCoverage(info: NodeInfo): void {
  const el = $("coverage");
  const map = (state.map2d ??= new Map2D(el, info.tiles));
  const g = info.coverage?.geometry;
  if (g) {
    map.polygon("coverage", g, { color: "#0b6bcb", weight: 2, fillOpacity: 0.15, className: "of-coverage" }, info.name ?? "coverage");
  }
  const a = info.map.geo_anchor;
  if (a) map.dot("anchor", a.position.lat, a.position.lon, { color: "#12263f", radius: 4 }, "map origin (geo anchor)");
  showFootprint();
  if (g || a) map.fit();
  $("coverage-note").textContent = g ? (info.tiles.url ? "" : "No map tiles configured: the polygon on a plain background.") : "This node has no registered coverage.";
}

// ------------------------------------------------------------------ the 3D map

async function loadMap(): Promise<void> {
  const st = $("viewer-status");
  say(st, "loading the map…");
  const info = await fetchJson<MapInfo>("/v1/map", { headers: auth() }, "map");
  const r = await fetch(info.points.url, { headers: auth(), cache: "no-cache" });
  if (!r.ok) throw await apiError(r, "map points");
  const buf = await r.arrayBuffer();
  const n = buf.byteLength / 15;
  if (!Number.isInteger(n)) throw new Error(`map points: ${buf.byteLength} bytes is not 15 bytes a point`);
  const viewer = (state.viewer ??= new MapViewer($("viewer")));
  const xyz = new Float32Array(buf, 0, n * 3);
  viewer.setPoints(xyz, new Uint8Array(buf, n * 12, n * 3));
  viewer.setCameras(info.cameras, info.up ? [info.up.x, info.up.y, info.up.z] : null);
  state.cameras = info.cameras;
  const g = state.geo;
  g.up = info.up ? [info.up.x, info.up.y, info.up.z] : null;
  g.metric = info.metric_scale;
  const step = Math.max(1, Math.floor(n / 400));
  g.outline = [];
  for (let i = 0; i < n; i += step) g.outline.push([xyz[3 * i]!, xyz[3 * i + 1]!, xyz[3 * i + 2]!]);
  g.centre = info.cameras.length > 0 ? [0, 1, 2].map((k) => info.cameras.reduce((a, c) => a + c.t[k]!, 0) / info.cameras.length) as [number, number, number] : null;
  ($("geo-place") as HTMLButtonElement).disabled = g.up === null || g.centre === null;
  if (g.up === null) $("geo-place-info").textContent = "This map is not gravity-aligned (no map.up): place it with three or more control points.";
  showFootprint();
  viewer.onPick = onPick;
  viewer.onPickMarker = (id) => edit(id);
  $("viewer-note").textContent = `${n.toLocaleString("en")} of ${info.points.total.toLocaleString("en")} points, ${info.cameras.length} cameras`;
  say(st, "");
}

// ------------------------------------------------------------------ waypoints

async function loadWaypoints(): Promise<void> {
  const doc = await fetchJson<WaypointDocument>("/v1/waypoints", { headers: auth() }, "waypoints");
  state.waypoints = doc.waypoints;
  state.revision = doc.revision;
  showWaypoints();
}

function showWaypoints(): void {
  const body = $("wp-list");
  body.replaceChildren();
  for (const w of state.waypoints) {
    const tr = document.createElement("tr");
    tr.dataset["id"] = w.id;
    if (w.id === state.editing) tr.className = "selected";
    const p = w.position;
    for (const text of [w.name, w.tags.map(iso).join(", "), `${p.x.toFixed(2)}, ${p.y.toFixed(2)}, ${p.z.toFixed(2)}`]) {
      const td = document.createElement("td");
      td.textContent = text;
      tr.append(td);
    }
    tr.tabIndex = 0;
    tr.addEventListener("click", () => edit(w.id));
    tr.addEventListener("keydown", (e) => { if (e.key === "Enter") edit(w.id); });
    body.append(tr);
  }
  state.viewer?.setWaypoints(state.waypoints.map((w) => ({ id: w.id, name: w.name, position: w.position })), state.editing);
}

function openForm(title: string, w: Waypoint | null): void {
  $("wp-form").hidden = false;
  ($("wp-name") as HTMLInputElement).value = w?.name ?? "";
  ($("wp-tags") as HTMLInputElement).value = w?.tags.join(", ") ?? "";
  ($("wp-desc") as HTMLInputElement).value = w?.description ?? "";
  $("wp-delete").hidden = w === null;
  state.pick = w ? { ...w.position, kind: "point" } : null;
  showWhere(title);
}

function showWhere(title: string): void {
  const p = state.pick;
  $("wp-where").textContent = `${title}: ${p ? `x ${p.x.toFixed(3)}, y ${p.y.toFixed(3)}, z ${p.z.toFixed(3)}${p.kind === "plane" ? " (on the floor plane)" : ""}` : "click a point or a spot in the 3D map"}`;
}

function closeForm(): void {
  $("wp-form").hidden = true;
  state.editing = null;
  state.pick = null;
  $("wp-add").setAttribute("aria-pressed", "false");
  showWaypoints();
}

function edit(id: string): void {
  const w = state.waypoints.find((x) => x.id === id);
  if (!w) return;
  state.editing = id;
  openForm(`Waypoint ${iso(w.name)}`, w);
  $("wp-add").setAttribute("aria-pressed", "false");
  showWaypoints();
}

function onPick(p: Pick): void {
  if (state.geo.adding) {
    state.geo.map = p;
    geoProgress();
    return;
  }
  if (state.editing === null) {
    say($("wp-status"), `picked x ${p.x.toFixed(3)}, y ${p.y.toFixed(3)}, z ${p.z.toFixed(3)}: press “Add waypoint” to tag a spot`);
    return;
  }
  state.pick = p;
  showWhere(state.editing === "new" ? "New waypoint" : "Move to");
}

async function saveWaypoint(): Promise<void> {
  const st = $("wp-status");
  const p = state.pick;
  if (!p) {
    say(st, "Click a point or a spot in the 3D map first.", "error");
    return;
  }
  const tags = ($("wp-tags") as HTMLInputElement).value.split(",").map((t) => t.trim()).filter(Boolean);
  const body = { name: ($("wp-name") as HTMLInputElement).value, tags, description: ($("wp-desc") as HTMLInputElement).value, position: { x: p.x, y: p.y, z: p.z } };
  const isNew = state.editing === "new";
  const url = isNew ? "/v1/waypoints" : `/v1/waypoints/${encodeURIComponent(state.editing!)}`;
  const headers = { ...auth(true), "Content-Type": "application/json", "If-Match": `"r${state.revision}"` };
  const r = await fetch(url, { method: isNew ? "POST" : "PUT", headers, body: JSON.stringify(body) });
  if (!r.ok) throw await apiError(r, "the node refused the waypoint");
  const out = (await r.json()) as waypoints.WaypointWritten;
  say(st, `Saved “${iso(out.waypoint.name)}” (revision ${out.revision}).`, "ok");
  closeForm();
  await loadWaypoints();
}

async function deleteWaypoint(): Promise<void> {
  const id = state.editing;
  if (!id || id === "new") return;
  const r = await fetch(`/v1/waypoints/${encodeURIComponent(id)}`, { method: "DELETE", headers: { ...auth(true), "If-Match": `"r${state.revision}"` } });
  if (!r.ok) throw await apiError(r, "the node refused the deletion");
  say($("wp-status"), "Deleted.", "ok");
  closeForm();
  await loadWaypoints();
}

// ------------------------------------------------------------------ place on the Earth

const WGS84_A = 6378137, WGS84_E2 = 6.69437999014e-3;

/** A map point's latitude, longitude and height under ``a`` (the map origin's GeoPose; its
 * quaternion turns map axes into East-North-Up there). Local tangent plane: exact to well under a
 * centimetre over a building's extent, which is all the page draws. */
function mapToGeo(a: GeoAnchor, p: { x: number; y: number; z: number }): { lat: number; lon: number; h: number } {
  const [r00, r01, r02, r10, r11, r12, r20, r21, r22] = quatToR(a.quaternion);
  const e = r00 * p.x + r01 * p.y + r02 * p.z, n = r10 * p.x + r11 * p.y + r12 * p.z, u = r20 * p.x + r21 * p.y + r22 * p.z;
  const phi = (a.position.lat * Math.PI) / 180, s2 = Math.sin(phi) ** 2;
  const N = WGS84_A / Math.sqrt(1 - WGS84_E2 * s2), M = (WGS84_A * (1 - WGS84_E2)) / (1 - WGS84_E2 * s2) ** 1.5;
  return { lat: a.position.lat + ((n / (M + a.position.h)) * 180) / Math.PI, lon: a.position.lon + ((e / ((N + a.position.h) * Math.cos(phi))) * 180) / Math.PI, h: a.position.h + u };
}

/** Where the map lies on the world map: its cameras' centres under its anchor (the footprint). */
function showFootprint(): void {
  const m2 = state.map2d, a = state.info?.map.geo_anchor;
  if (!m2) return;
  m2.drop("footprint");
  // An anchor without an orientation (another party's data, or an older node) places nothing.
  if (!a?.quaternion || !a.position || state.cameras.length === 0) return;
  const group = L.featureGroup();
  for (const c of state.cameras) {
    const g = mapToGeo(a, { x: c.t[0]!, y: c.t[1]!, z: c.t[2]! });
    L.circleMarker([g.lat, g.lon], { radius: 2, color: "#12263f", weight: 1, fillOpacity: 0.6, className: "of-footprint" }).addTo(group);
  }
  m2.put("footprint", group);
}

function geoProgress(): void {
  const g = state.geo;
  if (g.adding && g.map && g.world) {
    const h = Number(($("geo-h") as HTMLInputElement).value);
    g.points.push({ map: [g.map.x, g.map.y, g.map.z], lat: g.world.lat, lon: g.world.lon, h: Number.isFinite(h) ? h : 0, residual_m: null });
    g.saved = null;
    g.map = g.world = null;
    g.adding = false;
    $("geo-add").setAttribute("aria-pressed", "false");
    previewFit();
  }
  const parts: string[] = [];
  if (g.adding) {
    parts.push(g.map ? `map x ${g.map.x.toFixed(3)}, y ${g.map.y.toFixed(3)}, z ${g.map.z.toFixed(3)}` : "click the spot in the 3D map");
    parts.push(g.world ? `world ${g.world.lat.toFixed(7)}, ${g.world.lon.toFixed(7)}` : "click the same spot on the world map");
  }
  $("geo-pending").textContent = parts.join(" · ");
  showControlPoints();
}

/** The fewest control points the node fits: two for a gravity-aligned map (about the vertical). */
function minPoints(): number {
  return state.geo.up ? 2 : 3;
}

/** The node's fit of the control points without saving (a dry run): the live residual preview. */
function previewFit(): void {
  const g = state.geo;
  g.preview = null;
  if (g.points.length < minPoints() || !token()) {
    showControlPoints();
    return;
  }
  const ask = ++g.previewing;
  const body = { control_points: g.points.map((p) => ({ map: p.map, lat: p.lat, lon: p.lon, h: p.h })), dry_run: true };
  fetch("/v1/map/georegistration", { method: "POST", headers: { ...auth(true), "Content-Type": "application/json" }, body: JSON.stringify(body) })
    .then(async (r) => {
      if (!r.ok) throw await apiError(r, "the node cannot fit these points");
      const out = (await r.json()) as GeoAnswer;
      if (ask !== g.previewing) return;
      g.preview = out;
      showControlPoints();
    })
    .catch((e: unknown) => { if (ask === g.previewing) say($("geo-status"), (e as Error).message, "error"); });
}

/** A control point's residual under a placement by hand: metres between where the placement puts
 * its map spot and where it was clicked on the world map. */
function placedResidual(a: GeoAnchor, scale: number, p: ControlPoint): number {
  const q = mapToGeo(a, { x: p.map[0] * scale, y: p.map[1] * scale, z: p.map[2] * scale });
  const phi = (p.lat * Math.PI) / 180;
  const dn = ((q.lat - p.lat) * Math.PI) / 180 * WGS84_A, de = ((q.lon - p.lon) * Math.PI) / 180 * WGS84_A * Math.cos(phi);
  return Math.hypot(dn, de, q.h - p.h);
}

function residualsNow(): { residuals: number[]; rms: number; source: "placement" | "preview" | "saved" } | null {
  const g = state.geo;
  if (g.place) {
    if (g.points.length === 0) return null;
    const a = placementAnchor(g.place);
    const r = g.points.map((p) => placedResidual(a, g.place!.scale, p));
    return { residuals: r, rms: Math.sqrt(r.reduce((x, v) => x + v * v, 0) / r.length), source: "placement" };
  }
  const f = g.saved ?? g.preview;
  if (!f || f.residuals_m.length !== g.points.length) return null;
  return { residuals: f.residuals_m, rms: f.rms_residual_m, source: g.saved ? "saved" : "preview" };
}

function showControlPoints(): void {
  const g = state.geo, body = $("geo-list"), m2 = state.map2d;
  body.replaceChildren();
  m2?.dropPrefix("cp-");
  const now = residualsNow();
  g.points.forEach((p, i) => {
    const tr = document.createElement("tr");
    const r = now?.residuals[i];
    const res = r === undefined ? "—" : `${r.toFixed(3)} m`;
    for (const text of [String(i + 1), p.map.map((v) => v.toFixed(2)).join(", "), `${p.lat.toFixed(7)}, ${p.lon.toFixed(7)}, ${p.h.toFixed(2)}`, res]) {
      const td = document.createElement("td");
      td.textContent = text;
      tr.append(td);
    }
    body.append(tr);
    m2?.dot(`cp-${i}`, p.lat, p.lon, { color: "#e91e63", radius: 5, className: "of-control-point" }, `control point ${i + 1}`);
  });
  if (g.world) m2?.dot("cp-pending", g.world.lat, g.world.lon, { color: "#ff9800", radius: 5 }, "the next control point");
  const rmsEl = $("geo-rms");
  rmsEl.textContent = now
    ? `${now.source === "saved" ? "saved" : "preview, not saved"}: RMS residual ${now.rms.toFixed(3)} m, worst ${Math.max(...now.residuals).toFixed(3)} m` +
      (now.source === "preview" && g.points.length === 2 ? (g.metric ? " (two points: one distance checks the fit)" : " (two points with scale: the residual is the vertical only)") : "")
    : "";
  rmsEl.dataset["source"] = now?.source ?? "";
  ($("geo-save") as HTMLButtonElement).disabled = g.place === null && g.points.length < minPoints();
  const st = $("geo-status");
  if (g.saved) return;
  const need = minPoints();
  if (g.place) say(st, g.points.length > 0 ? "Placing by hand: the residuals are the control points' distances under this placement." : "Placing by hand: drag the footprint, turn it by its orange handle; “Save placement” stores it.");
  else if (g.points.length > 0 && g.points.length < need) say(st, `${g.points.length} control point: at least ${need}${need === 3 ? ", not on one line," : ""} are needed.`);
  else if (g.points.length >= need) say(st, `${g.points.length} control points: “Save placement” fits the map to them${token() ? "" : " (paste the write token for the preview)"}.`);
  else say(st, "");
}

// ---- placing by hand: the footprint dragged and turned (and scaled, without metric scale)

/** The smallest rotation taking the map's up axis to +z (row-major 3x3); georegister.py's twin. */
function levelling(up: [number, number, number]): number[] {
  const n = Math.hypot(...up), u = up.map((v) => v / n) as [number, number, number];
  const c = u[2];
  if (c < -1 + 1e-12) return [1, 0, 0, 0, -1, 0, 0, 0, -1];
  const v = [u[1], -u[0], 0]; // u x z
  const V = [0, -v[2]!, v[1]!, v[2]!, 0, -v[0]!, -v[1]!, v[0]!, 0];
  const VV = matMul(V, V), k = 1 / (1 + c);
  return [0, 1, 2, 3, 4, 5, 6, 7, 8].map((i) => (i % 4 === 0 ? 1 : 0) + V[i]! + VV[i]! * k);
}

function matMul(A: number[], B: number[]): number[] {
  const out = new Array<number>(9).fill(0);
  for (let r = 0; r < 3; r++) for (let c = 0; c < 3; c++) for (let k = 0; k < 3; k++) out[3 * r + c]! += A[3 * r + k]! * B[3 * k + c]!;
  return out;
}

function mulVec(A: number[], v: number[]): [number, number, number] {
  return [0, 1, 2].map((r) => A[3 * r]! * v[0]! + A[3 * r + 1]! * v[1]! + A[3 * r + 2]! * v[2]!) as [number, number, number];
}

/** Map axes to ENU under a placement: Rz(yaw) times the levelling rotation. */
function placementRotation(p: Placement): number[] {
  const c = Math.cos(p.yaw), s = Math.sin(p.yaw);
  return matMul([c, -s, 0, s, c, 0, 0, 0, 1], levelling(state.geo.up!));
}

/** Metres east, north, up to latitude, longitude, height, from a point (local tangent plane). */
function fromEnu(lat: number, lon: number, h: number, e: number[]): { lat: number; lon: number; h: number } {
  const phi = (lat * Math.PI) / 180, s2 = Math.sin(phi) ** 2;
  const N = WGS84_A / Math.sqrt(1 - WGS84_E2 * s2), M = (WGS84_A * (1 - WGS84_E2)) / (1 - WGS84_E2 * s2) ** 1.5;
  return { lat: lat + ((e[1]! / (M + h)) * 180) / Math.PI, lon: lon + ((e[0]! / ((N + h) * Math.cos(phi))) * 180) / Math.PI, h: h + e[2]! };
}

/** Where a placement puts a map point (map units: the scale applies). */
function placedGeo(p: Placement, x: number[]): { lat: number; lon: number; h: number } {
  const c = state.geo.centre!, R = placementRotation(p);
  const e = mulVec(R, [x[0]! - c[0], x[1]! - c[1], x[2]! - c[2]]).map((v) => v * p.scale);
  return fromEnu(p.lat, p.lon, p.h, e);
}

/** The anchor a placement gives: the (scaled) map's origin and its map-to-ENU rotation. */
function placementAnchor(p: Placement): GeoAnchor {
  const position = placedGeo(p, [0, 0, 0]);
  return { position, quaternion: rToQuat(placementRotation(p)) };
}

function rToQuat(m: number[]): { x: number; y: number; z: number; w: number } {
  const [m00, m01, m02, m10, m11, m12, m20, m21, m22] = m as [number, number, number, number, number, number, number, number, number];
  const tr = m00 + m11 + m22;
  let x, y, z, w;
  if (tr > 0) {
    const S = Math.sqrt(tr + 1) * 2;
    w = 0.25 * S; x = (m21 - m12) / S; y = (m02 - m20) / S; z = (m10 - m01) / S;
  } else if (m00 > m11 && m00 > m22) {
    const S = Math.sqrt(1 + m00 - m11 - m22) * 2;
    w = (m21 - m12) / S; x = 0.25 * S; y = (m01 + m10) / S; z = (m02 + m20) / S;
  } else if (m11 > m22) {
    const S = Math.sqrt(1 + m11 - m00 - m22) * 2;
    w = (m02 - m20) / S; x = (m01 + m10) / S; y = 0.25 * S; z = (m12 + m21) / S;
  } else {
    const S = Math.sqrt(1 + m22 - m00 - m11) * 2;
    w = (m10 - m01) / S; x = (m02 + m20) / S; y = (m12 + m21) / S; z = 0.25 * S;
  }
  return { x, y, z, w };
}

/** Where to start placing: the saved anchor's placement, else the coverage's (or view's) centre. */
function initialPlacement(): Placement {
  const g = state.geo, a = state.info?.map.geo_anchor, c = g.centre!;
  const h = Number(($("geo-h") as HTMLInputElement).value);
  if (a?.quaternion && a.position) {
    const at = mapToGeo(a, { x: c[0], y: c[1], z: c[2] });
    // The anchor's rotation is Rz(yaw) L when the anchor levels the map: yaw from R L^T.
    const RL = matMul(quatToR(a.quaternion), transpose(levelling(g.up!)));
    return { lat: at.lat, lon: at.lon, h: at.h, yaw: Math.atan2(RL[3]!, RL[0]!), scale: 1 };
  }
  const ll = state.map2d!.map.getCenter();
  return { lat: ll.lat, lon: ll.lng, h: Number.isFinite(h) ? h : 0, yaw: 0, scale: 1 };
}

function transpose(A: number[]): number[] {
  return [A[0]!, A[3]!, A[6]!, A[1]!, A[4]!, A[7]!, A[2]!, A[5]!, A[8]!];
}

/** The turn handle: a map point straight out from the centre along the levelled map's x axis,
 * at the outline's radius (seen from above). */
function handlePoint(): [number, number, number] {
  const g = state.geo, c = g.centre!, L0 = levelling(g.up!);
  let r = 1;
  for (const x of g.outline) {
    const q = mulVec(L0, [x[0] - c[0], x[1] - c[1], x[2] - c[2]]);
    r = Math.max(r, Math.hypot(q[0], q[1]));
  }
  const d = mulVec(transpose(L0), [r, 0, 0]);
  return [c[0] + d[0], c[1] + d[1], c[2] + d[2]];
}

function showPlacement(): void {
  const g = state.geo, m2 = state.map2d;
  if (!m2) return;
  m2.drop("place");
  if (!g.place) {
    $("geo-place-info").textContent = "";
    return;
  }
  const group = L.featureGroup();
  for (const x of g.outline) {
    const q = placedGeo(g.place, x);
    L.circleMarker([q.lat, q.lon], { radius: 1.5, color: "#6a1b9a", weight: 1, fillOpacity: 0.5, className: "of-place", interactive: false }).addTo(group);
  }
  const c = placedGeo(g.place, g.centre!), hp = placedGeo(g.place, g.handle_map!);
  L.polyline([[c.lat, c.lon], [hp.lat, hp.lon]], { color: "#ff9800", weight: 2, interactive: false }).addTo(group);
  L.circleMarker([c.lat, c.lon], { radius: 5, color: "#6a1b9a", weight: 2, fillOpacity: 0.9, className: "of-place-centre", interactive: false }).addTo(group);
  L.circleMarker([hp.lat, hp.lon], { radius: 8, color: "#ff9800", weight: 2, fillOpacity: 0.9, className: "of-place-handle", interactive: false }).addTo(group);
  m2.put("place", group);
  const p = g.place, deg = (((90 - (p.yaw * 180) / Math.PI) % 360) + 360) % 360;
  $("geo-place-info").textContent = `centre ${p.lat.toFixed(7)}, ${p.lon.toFixed(7)}, h ${p.h.toFixed(2)} m · map x axis heading ${deg.toFixed(1)}° (clockwise from north)` +
    (g.metric ? "" : ` · scale ${p.scale.toFixed(4)} m per map unit`);
}

function placeOn(on: boolean): void {
  const g = state.geo, m2 = state.map2d!;
  g.place = on ? initialPlacement() : null;
  g.dragging = null;
  g.handle_map = on ? handlePoint() : null;
  $("geo-place").setAttribute("aria-pressed", String(on));
  if (on) {
    m2.map.dragging.disable();
    g.adding = false;
    $("geo-add").setAttribute("aria-pressed", "false");
    g.saved = null;
  } else m2.map.dragging.enable();
  showPlacement();
  showControlPoints();
}

/** East and north metres from ``a`` to ``b``. */
function enuDelta(a: L.LatLng, b: L.LatLng): [number, number] {
  const phi = (a.lat * Math.PI) / 180;
  return [((b.lng - a.lng) * Math.PI) / 180 * WGS84_A * Math.cos(phi), ((b.lat - a.lat) * Math.PI) / 180 * WGS84_A];
}

function onPlaceDown(e: L.LeafletMouseEvent): void {
  const g = state.geo;
  if (!g.place) return;
  const m = state.map2d!.map, hp = placedGeo(g.place, g.handle_map!);
  const near = m.latLngToContainerPoint([hp.lat, hp.lon]).distanceTo(e.containerPoint) <= 12;
  g.dragging = { kind: near ? "turn" : "move", start: e.latlng, from: { ...g.place } };
}

function onPlaceMove(e: L.LeafletMouseEvent): void {
  const g = state.geo, d = g.dragging;
  if (!g.place || !d) return;
  const f = d.from;
  if (d.kind === "move") {
    g.place = { ...f, lat: f.lat + (e.latlng.lat - d.start.lat), lon: f.lon + (e.latlng.lng - d.start.lng) };
  } else {
    // Turn (and, without metric scale, stretch) about the centre: the handle follows the mouse.
    const c = L.latLng(f.lat, f.lon);
    const [e0, n0] = enuDelta(c, d.start), [e1, n1] = enuDelta(c, e.latlng);
    const r0 = Math.hypot(e0, n0), r1 = Math.hypot(e1, n1);
    if (r0 < 1e-6 || r1 < 1e-6) return;
    const yaw = f.yaw + Math.atan2(n1, e1) - Math.atan2(n0, e0);
    g.place = { ...f, yaw, scale: g.metric ? 1 : f.scale * (r1 / r0) };
  }
  showPlacement();
  showControlPoints();
}

function onPlaceUp(): void {
  state.geo.dragging = null;
}

async function saveGeo(): Promise<void> {
  const g = state.geo, st = $("geo-status");
  if (!token()) {
    say(st, "Paste the write token above first (a token with the write scope).", "error");
    return;
  }
  const max = Number(($("geo-max") as HTMLInputElement).value);
  let body: Record<string, unknown>;
  if (g.place) {
    // The stated accuracy: the control points' RMS under this placement, else what the organization states.
    const now = residualsNow();
    const stated = Number(($("geo-acc") as HTMLInputElement).value);
    const accuracy = now ? now.rms : Number.isFinite(stated) && stated >= 0 ? stated : 1;
    body = { anchor: placementAnchor(g.place), accuracy_m: accuracy, ...(g.metric ? {} : { scale: g.place.scale }) };
    say(st, "Saving the placement…");
  } else {
    body = { control_points: g.points.map((p) => ({ map: p.map, lat: p.lat, lon: p.lon, h: p.h })), max_rms_m: Number.isFinite(max) && max > 0 ? max : 1 };
    say(st, `Fitting the map to ${g.points.length} control points…`);
  }
  const r = await fetch("/v1/map/georegistration", { method: "POST", headers: { ...auth(true), "Content-Type": "application/json" }, body: JSON.stringify(body) });
  if (!r.ok) throw await apiError(r, "the node refused the placement");
  const out = (await r.json()) as GeoAnswer;
  const byHand = g.place !== null;
  if (byHand) {
    const now = residualsNow();
    out.residuals_m = now?.residuals ?? [];
    placeOn(false);
  }
  g.saved = out;
  showControlPoints();
  const worst = out.residuals_m.length ? Math.max(...out.residuals_m) : 0;
  say(st, byHand
    ? `Saved as map version ${out.version}: placed by hand, stated accuracy ${out.rms_residual_m.toFixed(3)} m${out.residuals_m.length ? ` (the control points' RMS residual; worst ${worst.toFixed(3)} m)` : ""}.`
    : `Saved as map version ${out.version}: RMS residual ${out.rms_residual_m.toFixed(3)} m (worst ${worst.toFixed(3)} m), the placement's stated accuracy.`, "ok");
  await refreshInfo();
  // The registrar registers the new anchor in the background: show the manifest version it gets.
  setTimeout(() => { refreshInfo().catch(() => undefined); }, 3000);
}

async function refreshInfo(): Promise<void> {
  const info = await fetchJson<NodeInfo>("/v1/node", {}, "node");
  state.info = info;
  state.geo.metric = info.map.metric_scale;
  showInfo(info);
  showControlPoints();
}

function onWorldClick(e: L.LeafletMouseEvent): void {
  if (!state.geo.adding) return;
  state.geo.world = { lat: e.latlng.lat, lon: e.latlng.lng };
  geoProgress();
}

// ------------------------------------------------------------------ try a photo

function quatToR(q: { x: number; y: number; z: number; w: number }): number[] {
  const n = Math.hypot(q.x, q.y, q.z, q.w), x = q.x / n, y = q.y / n, z = q.z / n, w = q.w / n;
  return [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w), 2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w), 2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)];
}

interface LocalizeAnswer {
  status: string;
  message?: string;
  pose?: { position: { x: number; y: number; z: number }; orientation: { x: number; y: number; z: number; w: number }; frame_id: string; camera_axes: string };
  confidence?: { value: number; method: string };
  inliers?: { num_inliers: number; num_matches: number };
  timings_ms?: Record<string, number>;
  geopose?: { position: { lat: number; lon: number; h: number } };
}

async function tryPhoto(): Promise<void> {
  const st = $("photo-status");
  const file = ($("photo") as HTMLInputElement).files?.[0];
  if (!file) {
    say(st, "Choose a photo first.", "error");
    return;
  }
  if (state.info && file.size > state.info.limits.max_image_bytes) {
    say(st, `The photo is ${(file.size / 1048576).toFixed(1)} MiB; this node takes at most ${(state.info.limits.max_image_bytes / 1048576).toFixed(1)} MiB.`, "error");
    return;
  }
  const bmp = await createImageBitmap(file);
  const w = bmp.width, h = bmp.height;
  bmp.close();
  const focalText = ($("focal") as HTMLInputElement).value.trim();
  const f = focalText ? Number(focalText) : null;
  const req: Record<string, unknown> = { camera_axes: "opencv", request_id: `page-${Date.now()}` };
  if (f !== null && f > 0) req["intrinsics"] = { model: "PINHOLE", width: w, height: h, params: [f, f, w / 2, h / 2] };
  const form = new FormData();
  form.append("request", JSON.stringify(req));
  form.append("image", file, file.name);
  say(st, `Localizing ${file.name} (${w}×${h})…`);
  $("photo-result").replaceChildren();
  const t0 = performance.now();
  const r = await fetch("/v1/localize", { method: "POST", body: form, headers: auth() });
  const ms = performance.now() - t0;
  const body = (await r.json().catch(() => null)) as (LocalizeAnswer & { error?: string }) | null;
  if (!r.ok && !(body && typeof body.status === "string")) {
    throw new ApiError(r.status, body?.error ?? `http_${r.status}`, `the node refused the photo: ${body && "message" in body ? body.message : `HTTP ${r.status}`}`);
  }
  const a = body as LocalizeAnswer;
  state.lastPhoto = { answer: a, width: w, height: h, focal: f, elapsed_ms: ms };
  const rows: [string, string][] = [["status", a.status]];
  if (a.pose) {
    const p = a.pose.position, q = a.pose.orientation;
    rows.push(["position (map)", `x ${p.x.toFixed(3)}, y ${p.y.toFixed(3)}, z ${p.z.toFixed(3)}`]);
    rows.push(["orientation", `quaternion x ${q.x.toFixed(4)}, y ${q.y.toFixed(4)}, z ${q.z.toFixed(4)}, w ${q.w.toFixed(4)} (camera to map, ${a.pose.camera_axes})`]);
    const fd = f ?? 1.2 * Math.max(w, h);
    state.viewer?.setQueryPose({ R: quatToR(q), t: [p.x, p.y, p.z], width: w, height: h, fx: fd, fy: fd, cx: w / 2, cy: h / 2 });
  }
  if (a.confidence) rows.push(["confidence", `${a.confidence.value.toFixed(3)} (${a.confidence.method})`]);
  if (a.inliers) rows.push(["inliers", `${a.inliers.num_inliers} of ${a.inliers.num_matches} matches`]);
  if (a.geopose) rows.push(["GeoPose", `${a.geopose.position.lat.toFixed(7)}, ${a.geopose.position.lon.toFixed(7)}, h ${a.geopose.position.h.toFixed(2)} m`]);
  rows.push(["time", `${fmt(a.timings_ms?.["total"] ?? null, 0)} ms at the node, ${ms.toFixed(0)} ms here`]);
  if (a.message) rows.push(["message", a.message]);
  fillFacts($("photo-result"), rows);
  $("photo-result").dataset["answer"] = JSON.stringify(a);
  if (a.geopose && state.map2d) state.map2d.dot("photo", a.geopose.position.lat, a.geopose.position.lon, { color: "#ff9800" }, "the photo's estimated position");
  const good = a.status === "ok";
  say(st, good ? "Localized: the orange camera in the 3D map is the photo's estimated pose." : `Not localized: ${iso(a.status)}${a.message ? ` (${iso(a.message)})` : ""}`, good ? "ok" : "error");
}

// ------------------------------------------------------------------ wiring

function guard(el: HTMLElement, f: () => Promise<void>): () => void {
  return () => {
    f().catch((e: unknown) => {
      const msg = e instanceof Error ? e.message : String(e);
      state.errors.push(msg);
      say(el, msg, "error");
    });
  };
}

async function main(): Promise<void> {
  const tok = $("token") as HTMLInputElement;
  tok.value = sessionStorage.getItem(TOKEN_KEY) ?? "";
  tok.addEventListener("change", () => {
    sessionStorage.setItem(TOKEN_KEY, tok.value.trim());
    if (state.info?.access.mode === "token") guard($("viewer-status"), async () => { await loadMap(); await loadWaypoints(); })();
    previewFit();
  });
  $("home").addEventListener("click", () => state.viewer?.home());
  $("wp-add").addEventListener("click", () => {
    state.editing = "new";
    $("wp-add").setAttribute("aria-pressed", "true");
    openForm("New waypoint", null);
    showWaypoints();
  });
  $("wp-cancel").addEventListener("click", closeForm);
  $("wp-form").addEventListener("submit", (e) => { e.preventDefault(); guard($("wp-status"), saveWaypoint)(); });
  $("wp-delete").addEventListener("click", guard($("wp-status"), deleteWaypoint));
  $("geo-add").addEventListener("click", () => {
    const g = state.geo;
    g.adding = !g.adding;
    g.map = g.world = null;
    $("geo-add").setAttribute("aria-pressed", String(g.adding));
    if (g.adding) closeForm();
    geoProgress();
  });
  $("geo-place").addEventListener("click", () => placeOn(state.geo.place === null));
  $("geo-clear").addEventListener("click", () => {
    Object.assign(state.geo, { adding: false, map: null, world: null, points: [], saved: null, preview: null });
    $("geo-add").setAttribute("aria-pressed", "false");
    geoProgress();
  });
  $("geo-save").addEventListener("click", guard($("geo-status"), saveGeo));
  $("photo-form").addEventListener("submit", (e) => { e.preventDefault(); guard($("photo-status"), tryPhoto)(); });
  ($("show-cameras") as HTMLInputElement).addEventListener("change", (e) => {
    const v = state.viewer;
    if (!v) return;
    v.scene.children.filter((c) => c.type === "LineSegments").forEach((c) => { c.visible = (e.target as HTMLInputElement).checked; });
    v.requestRender();
  });
  const info = await fetchJson<NodeInfo>("/v1/node", {}, "node");
  state.info = info;
  showInfo(info);
  state.map2d?.map.on("click", onWorldClick);
  state.map2d?.map.on("mousedown", onPlaceDown);
  state.map2d?.map.on("mousemove", onPlaceMove);
  state.map2d?.map.on("mouseup", onPlaceUp);
  document.addEventListener("mouseup", onPlaceUp);
  ($("geo-h") as HTMLInputElement).addEventListener("input", () => {
    const g = state.geo, h = Number(($("geo-h") as HTMLInputElement).value);
    if (g.place && Number.isFinite(h)) {
      g.place = { ...g.place, h };
      showPlacement();
      showControlPoints();
    }
  });
  const h0 = info.map.geo_anchor?.position.h ?? info.coverage?.altitude?.min_m;
  if (h0 !== undefined) ($("geo-h") as HTMLInputElement).value = h0.toFixed(2);
  try {
    await loadMap();
    await loadWaypoints();
  } catch (e) {
    const msg = e instanceof ApiError && e.status === 401 ? `${e.message}. This map needs an access token: paste one above.` : (e as Error).message;
    say($("viewer-status"), msg, "error");
    state.errors.push(msg);
  }
  // The viewer's own frame was asked for first: this callback runs after it, in the same frame.
  await new Promise((r) => requestAnimationFrame(r));
  state.ready_ms = performance.now();
  state.ready = true;
}

main().catch((e: unknown) => {
  const msg = e instanceof Error ? e.message : String(e);
  state.errors.push(msg);
  $("org").textContent = msg;
  state.ready = true;
});
