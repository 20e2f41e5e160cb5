/**
 * The AR verifier (served by `openflame web` beside the WebXR example): the SDK's session
 * discovers the services around the fix, verifies their manifests, sends camera frames to them,
 * selects by trust and stitches; the page draws the selected service's waypoints (GET
 * /v1/waypoints on its node) over the camera image where that map puts them, with the current
 * service, every service's trust score (ATE after alignment) and the node's confidence shown, so
 * an organization walking its space sees whether its map holds.
 *
 * An app's content anchored to landmarks (``content`` in config.json: ``[{id, landmark, label}]``)
 * is drawn where the SDK's ``waypoints.resolveLandmark`` places the landmark id in the app frame,
 * through the selected service: the landmarks are fetched again whenever that service's answers
 * come from another map version (the node's ``OpenFLAME-Map-Version``), so content stays on its
 * landmark after the node swaps in an updated or re-scanned map.
 *
 * Camera poses (the device's VIO) come from ``window.openflameSupplyPose()`` or, in replay mode
 * (``?replay=FILE.json`` beside the page), from a recorded walk: one camera-to-VIO pose per video
 * frame, the frame's number coded in rows below the image (see ``decodeFrame``). Between answers
 * the marks follow the VIO through the stitched map-from-VIO transform, as an AR app's would.
 */
import "@openflame/web-common/common.css";
import "./style.css";
import * as of from "../../src/index.js";
import { $, expose, fetchJson, fillFacts, fmt, iso, say } from "@openflame/web-common/common";

interface Replay {
  poses: number[][]; // per frame: 4x4 row-major camera-to-VIO, OpenCV camera axes
  image: { width: number; height: number }; // the camera image: the top rows of each video frame
  intrinsics: of.Intrinsics;
  code: { bits: number; rows: number }; // the frame number: `bits` blocks across the rows below the image
}

interface AppConfig {
  client: unknown;
  endpoints?: Record<string, string>;
  policy?: { https_only?: boolean; max_services_per_cycle?: number };
  tokens?: Record<string, string>;
  fallback_fix?: of.GpsFix;
  focal_px?: number;
  period_s?: number;
  timeout_s?: number;
  content?: { id: string; landmark: string; label?: string }[];
}

interface Placed {
  id: string;
  landmark: string;
  u: number;
  v: number;
  z: number;
}

type Waypoint = of.waypoints.Waypoint;

interface Mark {
  id: string;
  name: string;
  u: number;
  v: number;
  z: number;
  ring_px: number;
}

const state: {
  ready: boolean;
  started: boolean;
  selected: string | null;
  cycles: number;
  answers: Record<string, { ok: number; failed: number; confidence: number | null; status: string }>;
  waypoints: Record<string, Waypoint[]>;
  overlay: { frame: number | null; service: string | null; marks: Mark[]; content: Placed[]; map_version: number | null; landmarks_version: number | null; at: number } | null;
  map_versions: Record<string, { last: number | null; counts: Record<string, number> }>;
  landmarks: Record<string, { doc: of.waypoints.WaypointDocument; map_version: number | null }>;
  frames_drawn: number;
  errors: string[];
} = {
  ready: false, started: false, selected: null, cycles: 0, answers: {}, waypoints: {}, overlay: null, frames_drawn: 0, errors: [],
  map_versions: {}, landmarks: {},
};
expose("ar", state);

const log = (s: string): void => {
  const el = $("log");
  el.textContent = `${new Date().toISOString().slice(11, 19)} ${s}\n${el.textContent ?? ""}`.slice(0, 6000);
};

/** The frame number coded below the image: ``bits`` blocks, dark 0 / light 1, most significant
 * first; the low 4 bits are a check (the popcount of the number, mod 16). null when it does not
 * check (a frame caught mid-change). */
export function decodeFrame(px: Uint8ClampedArray, width: number, top: number, rows: number, bits: number): number | null {
  const y = top + Math.floor(rows / 2);
  const bw = width / bits;
  let value = 0;
  for (let b = 0; b < bits; b++) {
    let sum = 0, n = 0;
    for (let dx = -2; dx <= 2; dx++) {
      const x = Math.floor((b + 0.5) * bw) + dx;
      const i = ((y - top) * width + x) * 4;
      sum += 0.299 * px[i]! + 0.587 * px[i + 1]! + 0.114 * px[i + 2]!;
      n++;
    }
    value = value * 2 + (sum / n > 128 ? 1 : 0);
  }
  const num = value >> 4, check = value & 15;
  let pop = 0;
  for (let v = num; v; v >>= 1) pop += v & 1;
  return pop % 16 === check ? num : null;
}

function project(mapPose: number[], p: { x: number; y: number; z: number }, K: number[]): { u: number; v: number; z: number } | null {
  const d = [p.x - mapPose[3]!, p.y - mapPose[7]!, p.z - mapPose[11]!];
  // camera = R^T (p - t), R = camera-to-map rotation (row-major in the 4x4)
  const xc = mapPose[0]! * d[0]! + mapPose[4]! * d[1]! + mapPose[8]! * d[2]!;
  const yc = mapPose[1]! * d[0]! + mapPose[5]! * d[1]! + mapPose[9]! * d[2]!;
  const zc = mapPose[2]! * d[0]! + mapPose[6]! * d[1]! + mapPose[10]! * d[2]!;
  if (zc <= 0.05) return null;
  return { u: (K[0]! * xc) / zc + K[2]!, v: (K[1]! * yc) / zc + K[3]!, z: zc };
}

async function main(): Promise<void> {
  const cfg = await fetchJson<AppConfig>("./config.json", {}, "config.json");
  const params = new URLSearchParams(location.search);
  const replayName = params.get("replay");
  let replay: Replay | null = null;
  if (replayName !== null) {
    if (!/^[\w.-]+\.json$/.test(replayName)) throw new Error("replay: a JSON file name beside this page");
    replay = await fetchJson<Replay>(`./${replayName}`, {}, "replay");
  }
  const client = await of.configFromDict(cfg.client);
  const disc = of.createDiscoverer(client, { versionStore: (apex) => new of.IndexedDbVersionStore(apex) });
  const p = cfg.policy ?? {};
  const policy = new of.Policy({ httpsOnly: p.https_only ?? true, maxServicesPerCycle: p.max_services_per_cycle ?? 3 });
  const endpoints = cfg.endpoints ?? {};
  const endpointFor = (s: of.DiscoveredService): string => endpoints[s.serviceId] ?? s.manifest.endpoint.url;
  $("status").textContent = replay ? `replay: ${replay.poses.length} recorded poses` : "camera; poses from the page";
  const video = $("video") as HTMLVideoElement;
  const view = $("view") as HTMLCanvasElement;
  const frame = document.createElement("canvas"); // the camera image alone: what is sent
  const grab = document.createElement("canvas"); // the whole video frame, code rows included
  let K = [0, 0, 0, 0];
  let intr: of.Intrinsics | null = null;
  let session: of.Session | null = null;
  let waiting: ((f: of.Frame) => void) | null = null;
  const t0 = performance.now();

  const draw = (): void => {
    if (!state.started) return;
    requestAnimationFrame(draw);
    const vw = video.videoWidth, vh = video.videoHeight;
    if (!vw || !vh) return;
    const ih = replay ? replay.image.height : vh;
    if (grab.width !== vw || grab.height !== vh) Object.assign(grab, { width: vw, height: vh });
    if (frame.width !== vw || frame.height !== ih) Object.assign(frame, { width: vw, height: ih });
    if (view.width !== vw || view.height !== ih) Object.assign(view, { width: vw, height: ih });
    const g = grab.getContext("2d", { willReadFrequently: true })!;
    g.drawImage(video, 0, 0);
    let index: number | null = null, vio: number[];
    if (replay) {
      const strip = g.getImageData(0, ih, vw, vh - ih).data;
      index = decodeFrame(strip, vw, ih, vh - ih, replay.code.bits);
      if (index === null || index >= replay.poses.length) return; // a frame caught mid-change: skip it
      vio = replay.poses[index]!;
      intr = replay.intrinsics;
    } else {
      const f = cfg.focal_px ?? 0.8 * Math.max(vw, vh);
      intr = { model: "PINHOLE", width: vw, height: vh, params: [f, f, vw / 2, vh / 2] };
      vio = (window as unknown as { openflameSupplyPose?: () => number[] }).openflameSupplyPose?.() ?? [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1];
    }
    const P = intr.params;
    K = intr.model === "SIMPLE_PINHOLE" || intr.model === "SIMPLE_RADIAL" || intr.model === "RADIAL" ? [P[0]!, P[0]!, P[1]!, P[2]!] : [P[0]!, P[1]!, P[2]!, P[3]!];
    frame.getContext("2d")!.drawImage(grab, 0, 0, vw, ih, 0, 0, vw, ih);
    const v = view.getContext("2d")!;
    v.drawImage(frame, 0, 0);
    state.frames_drawn++;
    if (waiting) {
      const take = waiting;
      waiting = null;
      const fr = intr;
      const pose = vio;
      frame.toBlob((b) => take({
        image: b!, contentType: "image/jpeg", intrinsics: fr, vioPose: pose, timestamp: (performance.now() - t0) / 1000,
        gps: cfg.fallback_fix ?? null,
      }), "image/jpeg", 0.92);
    }
    overlay(v, index, vio);
  };

  const overlay = (v: CanvasRenderingContext2D, index: number | null, vio: number[]): void => {
    const sid = state.selected;
    const X = sid && session ? session.stitcher.mapFromVio(sid) : null;
    const marks: Mark[] = [];
    if (sid && X) {
      const mapPose = X.applyPose(vio);
      const ate = session!.selector.score(sid).ateM ?? 0;
      for (const w of state.waypoints[sid] ?? []) {
        const s = project(mapPose, w.position, K);
        if (!s) continue;
        const ring = (K[0]! * ate) / s.z;
        marks.push({ id: w.id, name: w.name, u: s.u, v: s.v, z: s.z, ring_px: ring });
        v.lineWidth = 3;
        v.strokeStyle = "#ffeb3b";
        v.beginPath();
        v.arc(s.u, s.v, 7, 0, 2 * Math.PI);
        v.stroke();
        v.lineWidth = 1.5;
        v.strokeStyle = "rgba(255, 235, 59, 0.7)";
        v.beginPath();
        v.arc(s.u, s.v, Math.max(10, ring), 0, 2 * Math.PI);
        v.stroke();
        v.font = "600 15px system-ui, sans-serif";
        v.fillStyle = "rgba(0,0,0,0.65)";
        const label = `${iso(w.name)} (${s.z.toFixed(1)} m)`;
        const width = v.measureText(label).width + 10;
        // beside the mark, on its left when the right side would run off the picture
        const x = s.u + 10 + width <= v.canvas.width ? s.u + 10 : Math.max(0, s.u - 10 - width);
        v.fillRect(x, s.v - 24, width, 20);
        v.fillStyle = "#fff";
        v.fillText(label, x + 5, s.v - 9);
      }
    }
    const content: Placed[] = [];
    const lm = sid ? state.landmarks[sid] : undefined;
    const appPose = session && sid && lm ? session.graph.appPose(vio) : null;
    if (sid && lm && appPose) {
      const frameId = session!.services.get(sid)?.manifest.map.frame_id;
      for (const c of cfg.content ?? []) {
        let p: [number, number, number] | null = null;
        try {
          p = of.waypoints.resolveLandmark(session!, lm.doc, c.landmark, frameId);
        } catch (e) {
          if (!state.errors.includes(String(e))) state.errors.push(String(e));
        }
        if (!p) continue;
        const s = project(appPose, { x: p[0], y: p[1], z: p[2] }, K);
        if (!s) continue;
        content.push({ id: c.id, landmark: c.landmark, u: s.u, v: s.v, z: s.z });
        v.lineWidth = 3;
        v.strokeStyle = "#00e5ff";
        v.strokeRect(s.u - 9, s.v - 9, 18, 18);
        v.font = "600 15px system-ui, sans-serif";
        const label = `${iso(c.label ?? c.id)} @ ${iso(c.landmark)}`;
        const width = v.measureText(label).width + 10;
        const x = s.u + 12 + width <= v.canvas.width ? s.u + 12 : Math.max(0, s.u - 12 - width);
        v.fillStyle = "rgba(0, 60, 70, 0.75)";
        v.fillRect(x, s.v + 4, width, 20);
        v.fillStyle = "#fff";
        v.fillText(label, x + 5, s.v + 19);
      }
    }
    state.overlay = {
      frame: index, service: sid, marks, content, map_version: sid ? state.map_versions[sid]?.last ?? null : null,
      landmarks_version: lm?.map_version ?? null, at: performance.now(),
    };
  };

  const nextFrame = (): Promise<of.Frame> => new Promise((resolve) => { waiting = resolve; });

  const showTrust = (): void => {
    if (!session) return;
    $("trust").replaceChildren(...session.selector.ranking().map((s) => {
      const tr = document.createElement("tr");
      if (s.serviceId === state.selected) tr.className = "sel";
      const a = state.answers[s.serviceId];
      for (const text of [s.serviceId, s.status, fmt(s.ateM, 3), `${a?.ok ?? 0} / ${a?.failed ?? 0}`, fmt(a?.confidence ?? null, 2)]) {
        const td = document.createElement("td");
        td.textContent = text;
        tr.append(td);
      }
      return tr;
    }));
  };

  const showNow = (r: of.CycleReport | null): void => {
    const sid = state.selected;
    const svc = sid ? session?.services.get(sid) : null;
    const score = sid && session ? session.selector.score(sid) : null;
    const rows: [string, string][] = [
      ["service", svc ? `${iso(sid)} (${iso(svc.manifest.map.frame_id)})` : "none selected yet"],
      ["organization", svc ? `${iso(svc.manifest.organization.name)} (${iso(svc.manifest.organization.domain)})` : "—"],
      ["pose error estimate", score?.ateM != null ? `${(score.ateM * 100).toFixed(1)} cm ATE over ${score.frames} answers` : "—"],
      ["node confidence", sid && state.answers[sid]?.confidence != null ? state.answers[sid]!.confidence!.toFixed(2) : "—"],
      ["cycle", `${state.cycles}${r ? `, ${r.status}, sent to ${r.sentTo.map(iso).join(", ") || "—"}` : ""}`],
      ["waypoints", sid ? `${(state.waypoints[sid] ?? []).length} on this map, ${state.overlay?.marks.length ?? 0} in view` : "—"],
    ];
    if (r?.mapPose) rows.push(["camera (map)", `x ${fmt(r.mapPose[3])}, y ${fmt(r.mapPose[7])}, z ${fmt(r.mapPose[11])}`]);
    if (r?.geopose) rows.push(["GeoPose", `${r.geopose.position.lat.toFixed(7)}, ${r.geopose.position.lon.toFixed(7)}`]);
    fillFacts($("now"), rows);
  };

  const loadWaypoints = async (sid: string): Promise<void> => {
    const svc = session!.services.get(sid)!;
    const base = endpointFor(svc).replace(/\/+$/, "");
    const tok = cfg.tokens?.[sid];
    const doc = await fetchJson<of.waypoints.WaypointDocument>(`${base}/v1/waypoints`, { headers: tok ? { Authorization: `Bearer ${tok}` } : {} }, `${sid}'s waypoints`);
    if (doc.frame_id !== svc.manifest.map.frame_id) throw new Error(`${sid}'s waypoints are for frame ${doc.frame_id}, its manifest says ${svc.manifest.map.frame_id}`);
    state.waypoints[sid] = doc.waypoints;
    log(`${iso(sid)}: ${doc.waypoints.length} waypoints`);
    if ((cfg.content ?? []).length > 0) {
      const version = state.map_versions[sid]?.last ?? null;
      const lm = await of.waypoints.fetchWaypoints(base, {
        ...(tok ? { token: tok } : {}), fetch: (u, init) => fetch(u, { ...init, cache: "no-store" }),
      });
      state.landmarks[sid] = { doc: lm, map_version: version };
      log(`${iso(sid)}: landmarks of map version ${version ?? "?"}`);
    }
  };

  const start = async (): Promise<void> => {
    ($("start") as HTMLButtonElement).disabled = true;
    ($("stop") as HTMLButtonElement).disabled = false;
    video.srcObject = await navigator.mediaDevices.getUserMedia({ video: true, audio: false });
    await video.play();
    state.started = true;
    requestAnimationFrame(draw);
    session = new of.Session({
      discoverer: disc, nextFrame, policy, periodS: cfg.period_s ?? 1.0, timeoutS: cfg.timeout_s ?? 5.0, endpointFor,
      ...(cfg.tokens ? { tokens: cfg.tokens } : {}),
    });
    session.addEventListener("discovered", (e) => {
      const r = (e as CustomEvent).detail.result as of.DiscoveryResult;
      $("discovery").textContent = [`${r.services.length} verified services (${Object.values(r.methods).join(", ")}), ${r.elapsedMs.toFixed(0)} ms`,
        ...r.services.map((s) => `✓ ${iso(s.serviceId)} (${iso(s.manifest.organization.domain)})`),
        ...r.dropped.map((d) => `✗ ${iso(d.name)}: ${iso(d.reason)}`)].join("\n");
    });
    session.addEventListener("answer", (e) => {
      const rep = (e as CustomEvent).detail.reply as of.Reply;
      const a = (state.answers[rep.serviceId] ??= { ok: 0, failed: 0, confidence: null, status: "" });
      if (rep.ok) a.ok++;
      else a.failed++;
      a.status = rep.ok ? "ok" : rep.response?.status ?? rep.error ?? "error";
      a.confidence = rep.response?.confidence?.value ?? a.confidence;
      if (rep.ok && rep.mapVersion !== undefined) {
        const mv = (state.map_versions[rep.serviceId] ??= { last: null, counts: {} });
        const changed = mv.last !== null && mv.last !== rep.mapVersion;
        mv.last = rep.mapVersion;
        mv.counts[String(rep.mapVersion)] = (mv.counts[String(rep.mapVersion)] ?? 0) + 1;
        // Another map version answers: its waypoints (the landmarks moved with it) replace the old ones.
        if (changed && rep.serviceId === state.selected) {
          log(`${iso(rep.serviceId)}: map version ${rep.mapVersion} answers`);
          loadWaypoints(rep.serviceId).catch((err: unknown) => { state.errors.push(String(err)); say($("msg"), (err as Error).message, "error"); });
        }
      }
    });
    session.addEventListener("selected", (e) => {
      const sid = (e as CustomEvent).detail.serviceId as string;
      state.selected = sid;
      log(`selected ${iso(sid)}`);
      loadWaypoints(sid).catch((err: unknown) => { state.errors.push(String(err)); say($("msg"), (err as Error).message, "error"); });
    });
    session.addEventListener("trustLost", (e) => { log(`trust lost: ${iso((e as CustomEvent).detail.serviceId)}`); state.selected = null; });
    session.addEventListener("quarantined", (e) => log(`quarantined ${iso((e as CustomEvent).detail.serviceId)}: ${iso((e as CustomEvent).detail.reason)}`));
    session.addEventListener("error", (e) => { const m = (e as CustomEvent).detail.message as string; log(`error: ${iso(m)}`); say($("msg"), m, "error"); });
    session.addEventListener("pose", (e) => {
      state.cycles++;
      const r = (e as CustomEvent).detail.report as of.CycleReport;
      if (r.selected !== state.selected && r.selected === null) state.selected = null;
      showTrust();
      showNow(r);
    });
    say($("msg"), cfg.fallback_fix ? "" : "No GPS fix configured: discovery waits for the browser's location.");
    void session.run();
  };

  $("start").addEventListener("click", () => {
    start().catch((e: unknown) => { state.errors.push(String(e)); say($("msg"), `camera: ${(e as Error).message}`, "error"); ($("start") as HTMLButtonElement).disabled = false; });
  });
  $("stop").addEventListener("click", () => {
    session?.stop();
    state.started = false;
    (video.srcObject as MediaStream | null)?.getTracks().forEach((t) => t.stop());
    ($("stop") as HTMLButtonElement).disabled = true;
    ($("start") as HTMLButtonElement).disabled = false;
  });
  showNow(null);
  state.ready = true;
}

main().catch((e: unknown) => {
  state.errors.push(String(e));
  $("status").textContent = `failed to start: ${(e as Error).message}`;
  state.ready = true;
});
