/**
 * A session that recovers by itself (issue 30): DoH down for the first cycle, back for the next
 * ones, the device never moving: the session rediscovers, selects and stitches within three
 * cycles of DoH's return, and one typed error event said why the first discovery failed. Against
 * real local HTTP servers: a DoH server answering RFC 8484 GETs with DNS wire messages, the
 * registry's manifest URL with the signed vector manifest, and a node's /v1/localize.
 */
import assert from "node:assert/strict";
import { createServer, type IncomingMessage, type ServerResponse } from "node:http";
import { after, test } from "node:test";
import { decodeMessage } from "../src/client/dnswire.js";
import { DohClient } from "../src/client/doh.js";
import { Discoverer, type DiscoveryError } from "../src/client/discovery.js";
import { HttpError } from "../src/client/http.js";
import { Session, type SessionError, type SummaryState } from "../src/client/session.js";
import * as dnssd from "../src/protocol/dnssd.js";
import { Sim3 } from "../src/protocol/geometry.js";
import { keySetFromDict } from "../src/protocol/keys.js";
import { matrixToQuat, quatToMatrix } from "../src/protocol/pose.js";
import { parseTime } from "../src/protocol/timefmt.js";
import { vector } from "./helpers.js";

type Handler = (req: IncomingMessage, res: ServerResponse) => void;
const servers: { close: () => void }[] = [];
after(() => servers.forEach((s) => s.close()));

async function serve(h: Handler): Promise<string> {
  const srv = createServer((req, res) => {
    req.resume();
    req.on("end", () => h(req, res));
  });
  await new Promise<void>((r) => srv.listen(0, "127.0.0.1", r));
  servers.push({ close: () => { srv.closeAllConnections(); srv.close(); } });
  return `http://127.0.0.1:${(srv.address() as { port: number }).port}`;
}

// DNS wire answers, as a DoH server writes them (RFC 1035 §4, RFC 8484)
const u16 = (x: number) => [x >> 8, x & 255];
const u32 = (x: number) => [x >>> 24, (x >> 16) & 255, (x >> 8) & 255, x & 255];
function wname(n: string): number[] {
  const out: number[] = [];
  for (const l of n.replace(/\.$/, "").split(".")) out.push(l.length, ...Buffer.from(l));
  return [...out, 0];
}
const rr = (owner: string, type: number, ttl: number, rdata: number[]) => [...wname(owner), ...u16(type), ...u16(1), ...u32(ttl), ...u16(rdata.length), ...rdata];
function message(q: Uint8Array, rcode: number, an: number[][], ns: number[][] = []): Buffer {
  return Buffer.from([...u16(0), ...u16(0x8180 | rcode), ...u16(1), ...u16(an.length), ...u16(ns.length), ...u16(0), ...Array.from(q.subarray(12)), ...an.flat(), ...ns.flat()]);
}

const APEX = "vps.example.org";
const V = vector("manifest_signatures.json");
const SID: string = V.valid.signed.service_id;
const LAT = 40.44335, LON = -79.94355;

/** The registry (manifests), a DoH server with an on/off switch, and a node that answers with
 * the poses of one fixed map-from-VIO transform. */
async function world() {
  const registry = await serve((req, res) => {
    if (req.url === `/v1/manifests/${SID}`) return res.writeHead(200, { "content-type": "application/json" }).end(V.valid.document);
    res.writeHead(404).end();
  });
  const inst = dnssd.instanceName(SID, APEX);
  const doh = { down: false, queries: 0 };
  const dohUrl = await serve((req, res) => {
    doh.queries++;
    if (doh.down) return req.socket.destroy(); // no answer at all: what a dead resolver looks like to fetch
    const q = new Uint8Array(Buffer.from(new URL(req.url!, "http://x").searchParams.get("dns")!.replace(/-/g, "+").replace(/_/g, "/"), "base64"));
    const { name, type } = decodeMessage(q).question[0]!;
    const soa = rr(APEX, 6, 60, [...wname(`ns1.${APEX}`), ...wname(`h.${APEX}`), ...u32(1), ...u32(2), ...u32(3), ...u32(4), ...u32(60)]);
    const ok = (records: number[][]) => res.writeHead(200, { "content-type": "application/dns-message" }).end(message(q, 0, records));
    const n = name.replace(/\.$/, "");
    if (type === "PTR" && n.startsWith("_openflame._tcp.")) return ok([rr(n, 12, 60, wname(inst))]);
    if (n === inst && type === "SRV") return ok([rr(n, 33, 300, [...u16(0), ...u16(0), ...u16(8443), ...wname("vps.cs.cmu.edu")])]);
    if (n === inst && type === "TXT") {
      const strings = ["txtvers=2", `url=${registry}/v1/manifests/${SID}`, `sha256=${V.valid.sha256}`, "ver=7"];
      return ok([rr(n, 16, 300, strings.flatMap((s) => [s.length, ...Buffer.from(s)]))]);
    }
    res.writeHead(200, { "content-type": "application/dns-message" }).end(message(q, 3, [], [soa]));
  });
  let seed = 11;
  const rnd = () => ((seed = (seed * 16807) % 2147483647) / 2147483647) * 2 - 1;
  const X = new Sim3(quatToMatrix([rnd(), rnd(), rnd(), rnd()]), [rnd() * 5, rnd() * 5, rnd()], 1);
  const node = await serve((_req, res) => {
    const T = X.applyPose(lastVio);
    const [x, y, z, w] = matrixToQuat([T[0]!, T[1]!, T[2]!, T[4]!, T[5]!, T[6]!, T[8]!, T[9]!, T[10]!]);
    res.writeHead(200, { "content-type": "application/json" }).end(JSON.stringify({
      status: "ok", service_id: SID, confidence: { value: 0.9, method: "inlier-calibrated" },
      pose: { frame_id: V.valid.signed.map.frame_id, camera_axes: "opencv", position: { x: T[3], y: T[7], z: T[11] }, orientation: { x, y, z, w } },
    }));
  });
  const keys = await keySetFromDict(V.keyset);
  const discoverer = new Discoverer({
    registries: [{ apex: APEX, keys, precision: 7, maxQueryCells: 256, discoveryUrl: null, url: registry }],
    dns: new DohClient({ doh: [`${dohUrl}/dns-query`], timeoutMs: 2000 }),
    clock: () => parseTime(V.now),
  });
  return { doh, node, discoverer, X };
}

let lastVio: number[] = [];
const vio = (k: number): number[] => {
  const yaw = 0.15 * k, c = Math.cos(yaw), s = Math.sin(yaw);
  return [c, -s, 0, 0.4 * k, s, c, 0, 0.2 * Math.sin(k), 0, 0, 1, 0.01 * k, 0, 0, 0, 1];
};

test("DoH down for the first cycle, then back: rediscovered without moving, selected within three cycles, one error event", async () => {
  const { doh, node, discoverer, X } = await world();
  const session = new Session({ discoverer, endpointFor: () => node });
  const errors: SessionError[] = [];
  const summaries: SummaryState[] = [];
  session.addEventListener("error", (e) => errors.push(e.detail)); // typed: e.detail is a SessionError
  session.addEventListener("summary", (e) => summaries.push(e.detail.state));
  const reports = [];
  doh.down = true;
  for (let k = 1; k <= 6; k++) {
    if (k === 2) doh.down = false;
    lastVio = vio(k);
    reports.push(await session.localize({
      image: new Uint8Array([0xff, 0xd8, 0xff]), intrinsics: { model: "PINHOLE", width: 640, height: 480, params: [500, 500, 320, 240] },
      vioPose: lastVio, time: 1000 * k, gps: { lat: LAT, lon: LON, accuracy_m: 5 }, // the same fix every cycle
    }));
  }
  assert.equal(reports[0]!.status, "no_services");
  assert.equal(reports[0]!.rediscovered, true);
  assert.equal(reports[1]!.rediscovered, true, "the failed discovery is retried the next cycle although the device did not move");
  assert.deepEqual(reports.slice(2).map((r) => r.rediscovered), [false, false, false, false], "a complete discovery is not repeated");
  const sel = reports.findIndex((r) => r.selected === SID) + 1;
  assert.ok(sel >= 2 && sel <= 4, `selected at cycle ${sel} (DoH back at cycle 2): ${reports.map((r) => r.status)}`);
  const last = reports.at(-1)!;
  assert.equal(last.status, "ok");
  assert.ok(last.answer?.ok, "the selected service's answer to this frame");
  // the stitched map pose is the node's map-from-VIO applied to this frame's VIO pose
  const want = X.applyPose(lastVio);
  last.mapPose!.forEach((x, i) => assert.ok(Math.abs(x - want[i]!) < 1e-6, `mapPose[${i}] ${x} != ${want[i]}`));
  // one error event, structured: which registry, which step, how, and fetch's own error as cause
  assert.equal(errors.length, 1, JSON.stringify(errors.map((e) => e.message)));
  const e = errors[0]!;
  assert.equal(e.source, "discovery");
  if (e.source !== "discovery") return;
  assert.equal(e.retryInCycles, 1);
  const first: DiscoveryError = e.errors[0]!;
  assert.deepEqual([first.apex, first.stage, first.kind], [APEX, "dns", "unreachable"]);
  assert.ok(first.cause instanceof HttpError && first.cause.cause instanceof TypeError, "the cause is kept, not flattened to text");
  // the UI's summary: searching while discovery failed, then found but not yet trusted, then trusted
  assert.deepEqual(summaries, sel === 2 ? ["searching", "trusted"] : ["searching", "poor", "trusted"], `summaries: ${summaries}`);
});

test("a discovery that keeps failing is retried after 1, 2, 4 ... cycles; each failed try is one error event", async () => {
  const { doh, node, discoverer } = await world();
  doh.down = true;
  const session = new Session({ discoverer, endpointFor: () => node, maxDiscoveryBackoffCycles: 4 });
  let errors = 0;
  session.addEventListener("error", () => errors++);
  const tried: number[] = [];
  for (let k = 1; k <= 12; k++) {
    const r = await session.localize({ image: new Uint8Array([0xff, 0xd8]), vioPose: vio(k), time: 1000 * k, gps: { lat: LAT, lon: LON, accuracy_m: 5 } });
    if (r.rediscovered) tried.push(k);
  }
  assert.deepEqual(tried, [1, 2, 4, 8, 12], "backoff 1, 2, 4, then capped at 4 cycles");
  assert.equal(errors, tried.length);
});

test("discover(): failures are structured (kind, cause), never a rejection; an AbortSignal rejects; a deadline returns what answered", async () => {
  const { discoverer, doh } = await world();
  const html = await serve((_q, res) => res.writeHead(200, { "content-type": "text/html" }).end("<html>"));
  const hang = await serve(() => undefined);
  const keys = discoverer.registries[0]!.keys;
  const pin = { ...discoverer.registries[0]!, keys };
  const bad = new Discoverer({ registries: [pin], dns: new DohClient({ doh: [`${html}/dns-query`] }), clock: () => parseTime(V.now) });
  const r = await bad.discover(LAT, LON, 5);
  assert.equal(r.partial, true);
  assert.deepEqual(r.errors.map((e) => [e.stage, e.kind]), [["dns", "bad_content_type"]]);
  assert.deepEqual(r.methods, { [APEX]: "failed" });
  const slow = new Discoverer({ registries: [pin], dns: new DohClient({ doh: [`${hang}/dns-query`], timeoutMs: 30_000 }), clock: () => parseTime(V.now) });
  const t0 = performance.now();
  const d = await slow.discover(LAT, LON, 5, { deadlineMs: 200 });
  assert.ok(performance.now() - t0 < 3000, "the deadline bounds the call");
  assert.equal(d.partial, true);
  assert.deepEqual(d.errors.map((e) => e.kind), ["timeout"]);
  const ctl = new AbortController();
  const p = slow.discover(LAT, LON, 5, { signal: ctl.signal });
  setTimeout(() => ctl.abort(new Error("user left")), 50);
  await assert.rejects(p, /user left/);
  // the good world: complete, no errors
  doh.down = false;
  const ok = await discoverer.discover(LAT, LON, 5);
  assert.deepEqual([ok.partial, ok.errors, ok.services.map((s) => s.serviceId)], [false, [], [SID]]);
});

test("frames in WebXR's units: XRRigidTransform / column-major Float32Array accepted; a time in the wrong unit warns once", async () => {
  const { node, discoverer, X } = await world();
  let wall = 0;
  const session = new Session({ discoverer, endpointFor: () => node, now: () => wall });
  const warnings: string[] = [];
  session.addEventListener("warning", (e) => warnings.push(e.detail.kind));
  // WebXR's matrix of a row-major OpenCV pose: column-major, OpenGL camera axes
  const webxr = (P: number[]): Float32Array => {
    const gl = [...P];
    for (const r of [0, 4, 8]) { gl[r + 1] = -gl[r + 1]!; gl[r + 2] = -gl[r + 2]!; }
    const m = new Float32Array(16);
    for (let r = 0; r < 4; r++) for (let c = 0; c < 4; c++) m[c * 4 + r] = gl[r * 4 + c]!;
    return m;
  };
  let last = null;
  for (let k = 1; k <= 6; k++) {
    wall += 1000; // a second of wall time per frame, but the frame's time says 1 ms: seconds given as ms
    lastVio = vio(k);
    const m = webxr(lastVio);
    last = await session.localize({ image: new Uint8Array([0xff, 0xd8]), vioPose: k % 2 ? { matrix: m } : m, time: k, gps: { lat: LAT, lon: LON, accuracy_m: 5 } });
  }
  assert.deepEqual(warnings, ["time_unit"], "warned once");
  // the session read the typed arrays as WebXR means them: the stitched pose is the node's
  assert.equal(last!.status, "ok");
  const want = X.applyPose(lastVio);
  last!.mapPose!.forEach((x, i) => assert.ok(Math.abs(x - want[i]!) < 1e-4, `mapPose[${i}] ${x} != ${want[i]} (Float32 precision)`));
  const colMajor = webxr(vio(2));
  // a column-major pose given as number[] (translation in the bottom row): a pose_layout warning
  const s2 = new Session({ discoverer, endpointFor: () => node });
  const w2: string[] = [];
  s2.addEventListener("warning", (e) => w2.push(e.detail.kind));
  await s2.localize({ image: new Uint8Array([0xff, 0xd8]), vioPose: Array.from(colMajor), vioAxes: "opengl", time: 5, gps: { lat: LAT, lon: LON, accuracy_m: 5 } });
  assert.deepEqual(w2, ["pose_layout"]);
});

test("a node's 503 with Retry-After is not asked again before then; then it is", async () => {
  const { discoverer } = await world();
  let wall = 0, asked = 0;
  const fetchStub = async (): Promise<Response> => {
    asked++;
    return new Response("busy", { status: 503, headers: { "retry-after": "3" } });
  };
  const session = new Session({ discoverer, endpointFor: () => "http://node.invalid/", fetch: fetchStub as typeof fetch, now: () => wall });
  const sent: string[][] = [];
  for (let k = 1; k <= 6; k++) {
    const r = await session.localize({ image: new Uint8Array([0xff, 0xd8]), vioPose: vio(k), time: 1000 * k, gps: { lat: LAT, lon: LON, accuracy_m: 5 } });
    sent.push(r.sentTo);
    wall += 1000; // one second per cycle
  }
  // asked at 0 s (told: 3 s), benched at 1 and 2 s, asked again at 3 s, benched at 4 and 5 s
  assert.deepEqual(sent.map((s) => s.length), [1, 0, 0, 1, 0, 0]);
  assert.equal(asked, 2);
});

test("localize(frame, {deadlineMs}) bounds the whole call; {signal} aborts it", async () => {
  const { discoverer } = await world();
  const hang = await serve(() => undefined);
  const slow = new Discoverer({ registries: discoverer.registries, dns: new DohClient({ doh: [`${hang}/dns-query`], timeoutMs: 30_000 }), clock: () => parseTime(V.now) });
  const session = new Session({ discoverer: slow, endpointFor: () => hang, timeoutMs: 30_000 });
  const errors: SessionError[] = [];
  session.addEventListener("error", (e) => errors.push(e.detail));
  const frame = { image: new Uint8Array([0xff, 0xd8]), vioPose: vio(1), time: 1000, gps: { lat: LAT, lon: LON, accuracy_m: 5 } };
  const t0 = performance.now();
  const r = await session.localize(frame, { deadlineMs: 300 });
  assert.ok(performance.now() - t0 < 3000, "the deadline bounds the call");
  assert.equal(r.status, "no_services");
  assert.equal(errors.length, 1);
  assert.ok(errors[0]!.source === "discovery" && errors[0]!.errors.every((e) => e.kind === "timeout"), JSON.stringify(errors[0]!.message));
  const ctl = new AbortController();
  const p = session.localize({ ...frame, time: 2000 }, { signal: ctl.signal });
  setTimeout(() => ctl.abort(new Error("left the page")), 50);
  await assert.rejects(p, /left the page/);
});
