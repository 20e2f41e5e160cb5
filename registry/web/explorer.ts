/**
 * The registry explorer (served by the registry at /): every live service's coverage polygon on a
 * map; a service's signed manifest, its signature checked in the browser against the registry's
 * published key set (the SDK's verifier), and its published cells; for a point and a radius, the
 * query cells a client asks DNS for (the SDK's covering, the same cells `openflame geo cells`
 * prints) and the services that answer (the registry's HTTP discovery, the answer DNS gives).
 * Services that name a building (protocol 1.3) are grouped by it, with a floor switcher: the
 * building's levels stacked by ordinal, each with its services; the map draws the chosen level's.
 */
import "@openflame/web-common/common.css";
import "./style.css";
import { ManifestRejected, ManifestVerifier, covering, geocell, keys } from "@openflame/sdk";
import { $, expose, fetchJson, fillFacts, fmt, iso, say } from "@openflame/web-common/common";
import { L, Map2D, type Geometry } from "@openflame/web-common/map2d";
import type { explorer, nodeinfo } from "@openflame/sdk";

type ExplorerConfig = explorer.ExplorerConfig;
type ExplorerService = explorer.ExplorerService;
type ExplorerServices = explorer.ExplorerServices;
type BuildingRef = nodeinfo.BuildingRef;

interface RegistryInfo {
  apex: string;
  precision: number;
  max_query_cells: number;
  max_publish_cells: number;
  keys_url: string;
}

/** One building as the page groups it: by its OpenStreetMap element when a service names one,
 * else by its id; each level (an ordinal) with the services that cover it. */
interface BuildingGroup {
  key: string;
  id: string;
  name: string | null;
  osm: string | null;
  levels: { ordinal: number; names: string[]; services: string[] }[];
}

interface Discovered {
  method: string;
  query_cells: number;
  truncated: boolean;
  services: { service_id: string; organization: string; manifest_version: number }[];
}

const COLORS = ["#0b6bcb", "#c2185b", "#2e7d32", "#ef6c00", "#6a1b9a", "#00838f", "#5d4037", "#283593"];

const state: {
  ready: boolean;
  info: RegistryInfo | null;
  services: ExplorerService[];
  selected: string | null;
  verified: Record<string, { ok: boolean; reason: string; keyids?: string[] }>;
  query: { names: string[]; cells: string[]; answering: string[]; method: string } | null;
  buildings: BuildingGroup[];
  /** The level shown of each building (its key -> ordinal). */
  floor: Record<string, number>;
  errors: string[];
} = { ready: false, info: null, services: [], selected: null, verified: {}, query: null, buildings: [], floor: {}, errors: [] };
expose("explorer", state);

let map: Map2D;
let keyset: Awaited<ReturnType<typeof keys.keySetFromDict>> | null = null;

function color(i: number): string {
  return COLORS[i % COLORS.length]!;
}

/** A service's name with the domain its organization proved beside it (what the manifest names),
 * so a look-alike name cannot pass for another organization's. */
function named(s: ExplorerService): string {
  return `${iso(s.name)} — ${s.organization.domain ? iso(s.organization.domain) : "no verified domain"}`;
}

function buildingKey(b: BuildingRef): string {
  return b.osm ? `osm:${b.osm}` : `id:${b.id}`;
}

function groupBuildings(services: ExplorerService[]): BuildingGroup[] {
  const groups = new Map<string, BuildingGroup>();
  for (const s of services) {
    if (!s.building || !s.levels?.length) continue;
    const key = buildingKey(s.building);
    let g = groups.get(key);
    if (!g) {
      g = { key, id: s.building.id, name: s.building.name ?? null, osm: s.building.osm ?? null, levels: [] };
      groups.set(key, g);
    }
    g.name ??= s.building.name ?? null;
    for (const lv of s.levels) {
      let l = g.levels.find((x) => x.ordinal === lv.ordinal);
      if (!l) g.levels.push(l = { ordinal: lv.ordinal, names: [], services: [] });
      if (!l.names.includes(lv.name)) l.names.push(lv.name);
      if (!l.services.includes(s.service_id)) l.services.push(s.service_id);
    }
  }
  for (const g of groups.values()) g.levels.sort((a, b) => b.ordinal - a.ordinal);  // top floor first
  return [...groups.values()].sort((a, b) => a.key < b.key ? -1 : a.key > b.key ? 1 : 0);
}

function levelText(s: ExplorerService, ordinal: number): string {
  const lv = s.levels?.find((x) => x.ordinal === ordinal);
  if (!lv) return "";
  return `${iso(lv.name)}, ${fmt(lv.altitude.min_m, 1)}–${fmt(lv.altitude.max_m, 1)} m (${iso(lv.altitude.datum ?? "wgs84-ellipsoid")})`;
}

function drawService(s: ExplorerService): void {
  if (!s.coverage?.geometry) return;
  const i = state.services.indexOf(s);
  const layer = map.polygon(`svc:${s.service_id}`, s.coverage.geometry,
    { color: color(i), weight: 2, fillOpacity: 0.2, className: `of-svc of-svc-${s.service_id}` }, `${named(s)} (${iso(s.service_id)})`);
  layer.on("click", (e) => { L.DomEvent.stopPropagation(e); void select(s.service_id); });
}

/** Show level ``ordinal`` of building ``key``: its services drawn, the building's other levels' not. */
function showFloor(key: string, ordinal: number): void {
  const g = state.buildings.find((x) => x.key === key);
  if (!g) return;
  state.floor[key] = ordinal;
  const here = new Set(g.levels.find((l) => l.ordinal === ordinal)?.services ?? []);
  for (const l of g.levels) for (const sid of l.services) if (!here.has(sid)) map.drop(`svc:${sid}`);
  for (const sid of here) {
    const s = state.services.find((x) => x.service_id === sid);
    if (s) drawService(s);
  }
  const box = document.querySelector<HTMLElement>(`section.of-building[data-key="${CSS.escape(key)}"]`);
  if (!box) return;
  for (const btn of box.querySelectorAll<HTMLButtonElement>("button.of-floor")) {
    btn.setAttribute("aria-pressed", String(Number(btn.dataset["ordinal"]) === ordinal));
  }
  for (const li of box.querySelectorAll<HTMLElement>("li.of-level")) li.classList.toggle("current", Number(li.dataset["ordinal"]) === ordinal);
  const list = box.querySelector<HTMLElement>("ul.of-floor-services")!;
  list.replaceChildren(...[...here].map((sid) => {
    const s = state.services.find((x) => x.service_id === sid)!;
    const li = document.createElement("li");
    li.dataset["id"] = sid;
    li.textContent = `${named(s)} · ${iso(s.organization.name)} · ${levelText(s, ordinal)}`;
    li.tabIndex = 0;
    li.addEventListener("click", () => { void select(sid); });
    return li;
  }));
  const lv = g.levels.find((l) => l.ordinal === ordinal);
  box.querySelector<HTMLElement>(".of-floor-title")!.textContent = `Level ${ordinal}${lv ? ` (${lv.names.map(iso).join(" / ")})` : ""}: ${here.size} service(s)`;
}

function showBuildings(): void {
  state.buildings = groupBuildings(state.services);
  const host = $("bldg-list");
  host.replaceChildren();
  $("bldg-card").hidden = state.buildings.length === 0;
  for (const g of state.buildings) {
    const sec = document.createElement("section");
    sec.className = "of-building";
    sec.dataset["key"] = g.key;
    const h = document.createElement("h3");
    h.className = "small";
    h.textContent = `${g.name ? `${iso(g.name)} (${iso(g.id)})` : iso(g.id)}${g.osm ? ` · OSM ${iso(g.osm)}` : ""}`;
    const bar = document.createElement("div");
    bar.className = "of-floorbar";
    bar.setAttribute("role", "group");
    bar.setAttribute("aria-label", "floor");
    const stack = document.createElement("ol");
    stack.className = "of-levels plain";
    for (const l of g.levels) {  // top floor first, as a building stands
      const btn = document.createElement("button");
      btn.type = "button";
      btn.className = "of-floor secondary";
      btn.dataset["ordinal"] = String(l.ordinal);
      btn.textContent = `${l.ordinal}: ${l.names.map(iso).join(" / ")}`;
      btn.addEventListener("click", () => showFloor(g.key, l.ordinal));
      bar.append(btn);
      const li = document.createElement("li");
      li.className = "of-level";
      li.dataset["ordinal"] = String(l.ordinal);
      const names = l.services.map((sid) => state.services.find((x) => x.service_id === sid)!).map((s) => `${named(s)} (${levelText(s, l.ordinal)})`);
      li.textContent = `${l.ordinal} · ${l.names.map(iso).join(" / ")}: ${names.join("; ")}`;
      li.addEventListener("click", () => showFloor(g.key, l.ordinal));
      stack.append(li);
    }
    const title = document.createElement("p");
    title.className = "of-floor-title";
    const list = document.createElement("ul");
    list.className = "of-floor-services plain";
    sec.append(h, bar, title, list, stack);
    host.append(sec);
  }
}

function showServices(): void {
  const body = $("svc-list");
  body.replaceChildren();
  showBuildings();
  const inBuilding = new Set(state.buildings.flatMap((g) => g.levels.flatMap((l) => l.services)));
  state.services.forEach((s) => {
    if (!inBuilding.has(s.service_id)) drawService(s);
    const tr = document.createElement("tr");
    tr.dataset["id"] = s.service_id;
    tr.tabIndex = 0;
    const where = s.building && s.levels?.length ? `${s.building.name ?? s.building.id}: ${s.levels.map((l) => l.name).join(", ")}` : "—";
    for (const text of [s.name, s.organization.domain ?? "—", s.organization.name, String(s.cells.length), String(s.version), where]) {
      const td = document.createElement("td");
      td.textContent = text;
      tr.append(td);
    }
    tr.addEventListener("click", () => { void select(s.service_id); });
    tr.addEventListener("keydown", (e) => { if (e.key === "Enter") void select(s.service_id); });
    body.append(tr);
  });
  // Each building opens on its lowest level at or above the ground (else its highest).
  for (const g of state.buildings) {
    const asc = [...g.levels].sort((a, b) => a.ordinal - b.ordinal);
    showFloor(g.key, (asc.find((l) => l.ordinal >= 0) ?? asc[asc.length - 1]!).ordinal);
  }
  if (state.services.length) map.fit(state.services.map((s) => `svc:${s.service_id}`));
}

async function select(sid: string): Promise<void> {
  const s = state.services.find((x) => x.service_id === sid);
  if (!s || !state.info) return;
  state.selected = sid;
  if (s.building && s.levels?.length) {
    const key = buildingKey(s.building);
    if (!s.levels.some((l) => l.ordinal === state.floor[key])) showFloor(key, s.levels[0]!.ordinal);
  }
  for (const tr of $("svc-list").querySelectorAll("tr")) tr.classList.toggle("selected", (tr as HTMLElement).dataset["id"] === sid);
  $("svc-hint").hidden = true;
  const st = $("svc-status");
  say(st, "checking the manifest's signature…");
  map.dropPrefix("cell:");
  s.cells.forEach((c) => {
    const b = geocell.bounds(c);
    map.rect(`cell:${c}`, b.minLat, b.minLon, b.maxLat, b.maxLon, { color: "#555", weight: 1, dashArray: "4 3", fillOpacity: 0.04, className: "of-pubcell" }, `published cell ${iso(c)}`);
  });
  $("svc-cells-box").hidden = false;
  $("svc-cells-summary").textContent = `Published cells (${s.cells.length}, precision ${s.precision})`;
  $("svc-cells").replaceChildren(...s.cells.map((c) => {
    const li = document.createElement("li");
    li.textContent = `${iso(geocell.cellToName(c, state.info!.apex))}  (${iso(c)})`;
    return li;
  }));
  const rows: [string, string][] = [
    ["name", s.name], ["verified domain", s.organization.domain ?? "none"], ["service id", s.service_id],
    ["organization", `${iso(s.organization.name)} (${iso(s.organization.slug)})`],
    ["endpoint", `${iso(s.host)}:${s.port}`], ["lease until", new Date(s.lease_expires_at * 1000).toISOString()],
    ["manifest", `version ${s.version}, SHA-256 ${s.manifest_sha256.slice(0, 16)}…`],
  ];
  if (s.building) {
    rows.push(["building", `${s.building.name ? `${iso(s.building.name)} (${iso(s.building.id)})` : iso(s.building.id)}${s.building.osm ? `, OSM ${iso(s.building.osm)}` : ""}`]);
    for (const lv of s.levels ?? []) rows.push([`level ${lv.ordinal}`, levelText(s, lv.ordinal)]);
  }
  let doc: Uint8Array;
  try {
    const r = await fetch(s.manifest_url, { cache: "no-cache" });
    if (!r.ok) throw new Error(`the registry answered HTTP ${r.status} for the manifest`);
    doc = new Uint8Array(await r.arrayBuffer());
  } catch (e) {
    fillFacts($("svc-facts"), rows);
    say(st, `manifest: ${(e as Error).message}`, "error");
    return;
  }
  $("svc-manifest-box").hidden = false;
  $("svc-manifest").textContent = JSON.stringify(JSON.parse(new TextDecoder().decode(doc)), null, 1);
  try {
    const v = await new ManifestVerifier(keyset!, { registry: state.info.apex }).verify(doc, { sha256: s.manifest_sha256, serviceId: sid });
    const m = v.manifest;
    state.verified[sid] = { ok: true, reason: "valid", keyids: v.keyids };
    rows.push(
      ["signature", `valid: signed by ${v.keyids.map((k) => iso(k.slice(0, 12))).join(", ")} (this registry's published keys)`],
      ["manifest's domain", m.organization.domain], ["expires", m.expires], ["access", m.access?.mode ?? "public"],
      ["map frame", `${iso(m.map.frame_id)}${m.map.metric_scale ? ", metric" : ""}${m.map.geo_anchor ? ", geo-anchored" : ""}`],
    );
    fillFacts($("svc-facts"), rows);
    say(st, "The manifest's signature and digest verify.", "ok");
  } catch (e) {
    const reason = e instanceof ManifestRejected ? e.reason : "error";
    state.verified[sid] = { ok: false, reason };
    rows.push(["signature", `REJECTED (${reason}): ${(e as Error).message}`]);
    fillFacts($("svc-facts"), rows);
    say(st, `The manifest is rejected: ${reason}: ${(e as Error).message}`, "error");
  }
}

async function query(lat: number, lon: number, radius: number): Promise<void> {
  const info = state.info!;
  const st = $("q-status");
  map.dropPrefix("q:");
  map.circle("q:circle", lat, lon, Math.max(radius, 0.5), { color: "#ff9800", weight: 2, fillOpacity: 0.08, className: "of-query-circle" });
  let plan: covering.QueryPlan | null = null;
  try {
    plan = covering.queryCells(lat, lon, radius, info.precision, info.max_query_cells);
  } catch (e) {
    say(st, `${(e as Error).message}. A client asks the registry's HTTP discovery instead.`, "error");
  }
  const names = plan ? plan.allCells.map((c) => geocell.cellToName(c, info.apex)) : [];
  if (plan) {
    for (const c of plan.cells) {
      const b = geocell.bounds(c);
      map.rect(`q:${c}`, b.minLat, b.minLon, b.maxLat, b.maxLon, { color: "#ff9800", weight: 1, fillOpacity: 0.12, className: "of-qcell" }, `query cell ${c}`);
    }
    $("q-summary").textContent = `DNS names a client asks for (${plan.cells.length} cells at precision ${plan.precision} and ${plan.ancestors.length} ancestors)`;
    $("q-names").replaceChildren(...names.map((n) => {
      const li = document.createElement("li");
      li.textContent = n;
      return li;
    }));
    ($("q-details") as HTMLDetailsElement).open = true;
  }
  const d = await fetchJson<Discovered>(`/v1/discover?lat=${lat}&lon=${lon}&radius=${radius}`, {}, "discovery");
  const list = $("q-services");
  list.replaceChildren(...(d.services.length ? d.services.map((s) => {
    const li = document.createElement("li");
    const known = state.services.find((x) => x.service_id === s.service_id);
    li.textContent = `${known ? named(known) : iso(s.service_id)} (${iso(s.service_id)}, ${iso(s.organization)}, manifest v${s.manifest_version})`;
    li.dataset["id"] = s.service_id;
    return li;
  }) : [Object.assign(document.createElement("li"), { textContent: "none: no service is published at these cells" })]));
  state.query = { names, cells: plan?.cells ?? [], answering: d.services.map((s) => s.service_id), method: d.method };
  if (plan) say(st, `${names.length} DNS names; ${d.services.length} service(s) answer (registry ${d.method} discovery${d.truncated ? ", truncated" : ""}).`, "ok");
}

async function main(): Promise<void> {
  const info = await fetchJson<RegistryInfo>("/.well-known/openflame/registry.json", {}, "registry description");
  state.info = info;
  $("apex").textContent = `${iso(info.apex)} · precision ${info.precision} · at most ${info.max_query_cells} query cells`;
  const cfg = await fetchJson<ExplorerConfig>("/v1/explorer/config", {}, "explorer settings");
  map = new Map2D($("map"), cfg.tiles);
  if (!cfg.tiles.url) say($("map-status"), "No map tiles configured: coverage polygons and geohash cells on a plain background.");
  keyset = await keys.keySetFromDict(await fetchJson<unknown>(info.keys_url.replace(/^https?:\/\/[^/]+/, ""), {}, "registry keys"));
  const list = await fetchJson<ExplorerServices>("/v1/explorer/services", {}, "services");
  state.services = list.services;
  $("counts").textContent = `${list.services.length}${list.truncated ? "+" : ""} live services`;
  showServices();
  map.map.on("click", (e) => {
    ($("q-lat") as HTMLInputElement).value = e.latlng.lat.toFixed(7);
    ($("q-lon") as HTMLInputElement).value = e.latlng.lng.toFixed(7);
    $("q-form").dispatchEvent(new Event("submit", { cancelable: true }));
  });
  $("q-form").addEventListener("submit", (e) => {
    e.preventDefault();
    const lat = Number(($("q-lat") as HTMLInputElement).value), lon = Number(($("q-lon") as HTMLInputElement).value);
    const r = Number(($("q-radius") as HTMLInputElement).value);
    if (![lat, lon, r].every(Number.isFinite)) {
      say($("q-status"), "Enter a latitude, a longitude and a radius.", "error");
      return;
    }
    query(lat, lon, r).catch((err: unknown) => {
      state.errors.push(String(err));
      say($("q-status"), (err as Error).message, "error");
    });
  });
  state.ready = true;
}

main().catch((e: unknown) => {
  state.errors.push(String(e));
  say($("map-status"), (e as Error).message, "error");
  state.ready = true;
});
