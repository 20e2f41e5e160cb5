/**
 * Floors (protocol 1.3) in the TypeScript client, over real sockets: the shared two-floor vectors
 * (tests/vectors/client_floors.json: signed manifests of two services on one footprint and two
 * floors) behind an in-process DNS-over-HTTPS front and manifest server on loopback, found by the
 * real Discoverer at a fix on each floor, one without altitude, one naming a level; then a session
 * whose device climbs the stairs (VIO height rising 3.5 m over four cycles) re-selects within
 * three cycles, and no frame goes to a floor the device cannot be on.
 */
import assert from "node:assert/strict";
import { createServer, type IncomingMessage, type ServerResponse } from "node:http";
import { after, test } from "node:test";
import { Discoverer, type RegistryPin } from "../src/client/discovery.js";
import { decodeMessage } from "../src/client/dnswire.js";
import { DohClient } from "../src/client/doh.js";
import type { Frame } from "../src/client/fanout.js";
import { Policy } from "../src/client/policy.js";
import { Session } from "../src/client/session.js";
import * as dnssd from "../src/protocol/dnssd.js";
import { keySetFromDict } from "../src/protocol/keys.js";
import type { Vertical } from "../src/protocol/levels.js";
import { matrixToQuat } from "../src/protocol/pose.js";
import { parseTime } from "../src/protocol/timefmt.js";
import { assertAllChecked, mark, vector } from "./helpers.js";

const V = vector("client_floors.json");
const servers: { close: () => void }[] = [];
after(() => servers.forEach((s) => s.close()));

async function serve(h: (req: IncomingMessage, body: Buffer, res: ServerResponse) => void): Promise<string> {
  const srv = createServer((req, res) => {
    const chunks: Buffer[] = [];
    req.on("data", (c: Buffer) => chunks.push(c));
    req.on("end", () => h(req, Buffer.concat(chunks), res));
  });
  await new Promise<void>((r) => srv.listen(0, "127.0.0.1", r));
  servers.push({ close: () => { srv.closeAllConnections(); srv.close(); } });
  return `http://127.0.0.1:${(srv.address() as { port: number }).port}`;
}

// ------------------------------------------------------------------ DNS wire answers from zone-style records

const u16 = (x: number) => [x >> 8, x & 255];
const u32 = (x: number) => [x >>> 24, (x >> 16) & 255, (x >> 8) & 255, x & 255];
function wireName(n: string): number[] {
  const out: number[] = [];
  for (const l of n.replace(/\.$/, "").split(".")) out.push(l.length, ...Buffer.from(l));
  return [...out, 0];
}
function rdataOf(r: dnssd.DnsRecord): number[] {
  if (r.type === "PTR") return wireName(r.rdata);
  if (r.type === "SRV") {
    const [p, w, port, host] = r.rdata.split(" ");
    return [...u16(Number(p)), ...u16(Number(w)), ...u16(Number(port)), ...wireName(host!)];
  }
  return [...r.rdata.matchAll(/"([^"]*)"/g)].flatMap((m) => [m[1]!.length, ...Buffer.from(m[1]!)]);
}
const TYPE: Record<string, number> = { PTR: 12, TXT: 16, SRV: 33 };

async function dohServer(records: dnssd.DnsRecord[]): Promise<string> {
  return serve((req, body, res) => {
    const q = req.method === "POST" ? new Uint8Array(body) : new Uint8Array(Buffer.from(new URL(req.url!, "http://x").searchParams.get("dns")!.replace(/-/g, "+").replace(/_/g, "/"), "base64"));
    const qq = decodeMessage(q).question[0]!;
    const qname = qq.name.replace(/\.$/, "").toLowerCase();
    const an = records.filter((r) => r.name.replace(/\.$/, "").toLowerCase() === qname && String(r.type) === String(qq.type)).map((r) => {
      const rd = rdataOf(r);
      return [...wireName(qname), ...u16(TYPE[r.type]!), ...u16(1), ...u32(r.ttl), ...u16(rd.length), ...rd];
    });
    const soa = [...wireName(V.apex), ...u16(6), ...u16(1), ...u32(60), ...(() => { const d = [...wireName(`ns.${V.apex}`), ...wireName(`h.${V.apex}`), ...u32(1), ...u32(2), ...u32(3), ...u32(4), ...u32(60)]; return [...u16(d.length), ...d]; })()];
    const rcode = an.length ? 0 : 3;
    const msg = Buffer.from([...u16(0), ...u16(0x8180 | rcode), ...u16(1), ...u16(an.length), ...u16(an.length ? 0 : 1), ...u16(0), ...Array.from(q.subarray(12)), ...an.flat(), ...(an.length ? [] : soa)]);
    res.writeHead(200, { "content-type": "application/dns-message" }).end(msg);
  });
}

interface Federation { disc: Discoverer; gets: string[] }

async function federation(hint: boolean): Promise<Federation> {
  const gets: string[] = [];
  const docs = new Map<string, string>(V.services.map((s: any) => [s.service_id, s.document]));
  const base = await serve((req, _b, res) => {
    const sid = req.url!.split("/").pop()!;
    gets.push(sid);
    if (!docs.has(sid)) return res.writeHead(404).end();
    res.writeHead(200, { "content-type": "application/json" }).end(docs.get(sid));
  });
  const records: dnssd.DnsRecord[] = [];
  for (const s of V.services) {
    const pairs = Object.fromEntries(s.hint_strings.map((x: string) => [x.slice(0, x.indexOf("=")), x.slice(x.indexOf("=") + 1)]));
    const inst = dnssd.makeInstance(s.service_id, s.host, s.port, `${base}/v1/manifests/${s.service_id}`, s.manifest_sha256, s.manifest_version, hint ? dnssd.levelHintFromTxt(pairs) : null);
    records.push(...dnssd.recordsForService(inst, V.cells, V.apex));
  }
  const doh = await dohServer(records);
  const keys = await keySetFromDict(vector("manifest_signatures.json").keyset);
  const pin: RegistryPin = { apex: V.apex, keys, precision: 7, maxQueryCells: 256, discoveryUrl: null, url: base };
  const disc = new Discoverer({ registries: [pin], dns: new DohClient({ doh: [`${doh}/dns-query`] }), clock: () => parseTime(V.now) });
  return { disc, gets };
}

const deviceOf = (c: any): Vertical => ({ altitudeM: c.altitude_m ?? null, verticalAccuracyM: c.vertical_accuracy_m ?? null, level: c.level ?? null });

test("the shared two-floor vectors: the right services kept, the other floor's manifest never fetched with the hint", async () => {
  for (const hint of [true, false]) {
    const f = await federation(hint);
    for (const [i, c] of V.cases.entries()) {
      f.gets.length = 0;
      const res = await f.disc.discover(c.lat, c.lon, c.accuracy_m, { policy: new Policy({ httpsOnly: false }), vertical: deviceOf(c) });
      assert.deepEqual(res.services.map((s) => s.serviceId).sort(), c.kept, `${c.fix} (hint ${hint})`);
      const others = V.services.map((s: any) => s.service_id).filter((sid: string) => !c.kept.includes(sid));
      assert.deepEqual(res.dropped.filter((d) => d.reason === "other_level").map((d) => d.name).sort(), others, c.fix);
      // The first discovery of each federation fetches; later ones reuse documents by digest.
      if (i === 0) assert.equal(f.gets.length, hint ? c.fetched_with_hint : c.fetched_without_hint, `${c.fix} (hint ${hint})`);
      if (hint) mark("client_floors.json", "cases", i);
    }
  }
  V.cells.forEach((_c: string, i: number) => mark("client_floors.json", "cells", i));
  V.services.forEach((_s: unknown, i: number) => mark("client_floors.json", "services", i));
});

test("a fresh discoverer per fix: every case fetches what the vector says", async () => {
  for (const hint of [true, false]) {
    for (const c of V.cases) {
      const f = await federation(hint);
      await f.disc.discover(c.lat, c.lon, c.accuracy_m, { policy: new Policy({ httpsOnly: false }), vertical: deviceOf(c) });
      assert.equal(f.gets.length, hint ? c.fetched_with_hint : c.fetched_without_hint, `${c.fix} (hint ${hint})`);
    }
  }
});

// ------------------------------------------------------------------ the climb

/** Camera-to-world (row-major, OpenCV axes) of a level camera at p looking along heading h; world z up. */
function camera(p: [number, number, number], h: number): number[] {
  const f = [Math.cos(h), Math.sin(h), 0], d = [0, 0, -1];
  const r = [d[1]! * f[2]! - d[2]! * f[1]!, d[2]! * f[0]! - d[0]! * f[2]!, d[0]! * f[1]! - d[1]! * f[0]!];
  return [r[0]!, d[0]!, f[0]!, p[0], r[1]!, d[1]!, f[1]!, p[1], r[2]!, d[2]!, f[2]!, p[2], 0, 0, 0, 1];
}

test("a scripted climb re-selects within three cycles; no frame goes to the floor left behind", async () => {
  const f = await federation(true);
  const c0 = V.cases[0]; // the ground-floor fix: its altitude stays (a GPS altitude that does not follow)
  const EYE = 1.5, STOREY = 3.5;
  const path: number[][] = [];
  for (let i = 0; i < 6; i++) path.push(camera([8 + 0.8 * i, 10 + 0.3 * (i % 3), EYE], 0.1 * i));
  for (let i = 0; i < 4; i++) path.push(camera([13 + 0.8 * i, 11, EYE + (STOREY * (i + 1)) / 4], 0.2));
  for (let i = 0; i < 6; i++) path.push(camera([17 + 0.8 * i, 10 + 0.3 * (i % 3), EYE + STOREY], 0.1 * i));
  const onFloor = (sid: string, T: number[]): boolean => {
    const lo = sid === "ground" ? 0 : STOREY;
    return T[11]! >= lo - 0.5 && T[11]! <= lo + STOREY + 0.5;
  };
  let k = -1;
  const sent: string[][] = [];
  const nodes = async (url: string | URL | Request): Promise<Response> => {
    const sid = String(url).split("/")[3]!;
    sent[k]!.push(sid);
    const T = path[k]!;
    if (!onFloor(sid, T)) return Response.json({ status: "out_of_coverage", service_id: sid, message: "not on this floor" });
    // each map: the world shifted (both gravity-aligned, z up, as their manifests' map.up says)
    const t = sid === "ground" ? [3, 0, 0] : [4, -2, 0];
    const [x, y, z, w] = matrixToQuat([T[0]!, T[1]!, T[2]!, T[4]!, T[5]!, T[6]!, T[8]!, T[9]!, T[10]!]);
    return Response.json({
      status: "ok", service_id: sid, confidence: { value: 0.9, method: "sim" },
      pose: { frame_id: `${sid}-map`, camera_axes: "opencv", position: { x: T[3]! - t[0]!, y: T[7]! - t[1]!, z: T[11]! - t[2]! }, orientation: { x, y, z, w } },
    });
  };
  for (const vioUp of [null, [0, 0, 1] as [number, number, number]]) {
    k = -1;
    sent.length = 0;
    const nextFrame = async (): Promise<Frame> => {
      k++;
      sent.push([]);
      const T = path[k]!;
      // the VIO frame: the world shifted (gravity-aligned, no drift)
      const vio = [...T];
      vio[3] = T[3]! - 2;
      vio[7] = T[7]! + 5;
      return {
        image: new Uint8Array([0xff, 0xd8, k]), intrinsics: { model: "PINHOLE", width: 640, height: 480, params: [500, 500, 320, 240] },
        vioPose: vio, timestamp: k, gps: { lat: c0.lat, lon: c0.lon, accuracy_m: 5, altitude_m: c0.altitude_m, vertical_accuracy_m: c0.vertical_accuracy_m },
      };
    };
    const session = new Session({
      discoverer: f.disc, nextFrame, endpointFor: (s) => `http://node/${s.serviceId}/`, fetch: nodes as typeof fetch,
      periodMs: 0, policy: new Policy({ httpsOnly: false, maxServicesPerCycle: 2 }), vioUp,
    });
    const changes: number[] = [];
    session.addEventListener("floorChange", (e) => changes.push(e.detail.dzM));
    let gone = -1; // the cycle whose discovery left the ground floor out
    session.addEventListener("discovered", (e) => {
      if (gone < 0 && !e.detail.result.services.some((x) => x.serviceId === "ground")) gone = k;
    });
    const reports = [];
    for (let i = 0; i < path.length; i++) reports.push(await session.step());
    const label = `vioUp ${JSON.stringify(vioUp)}: ${reports.map((r) => r.selected).join(",")}`;
    assert.equal(reports[5]!.selected, "ground", label);
    assert.deepEqual(reports[5]!.level, { building: "gates", ordinal: 0, name: "Ground" });
    assert.ok(changes.length >= 1, label);
    const top = 9; // the frame at the top of the stairs
    const upAt = reports.findIndex((r) => r.selected === "upstairs");
    assert.ok(upAt >= 0 && upAt <= top + 2, label);
    // from the cycle whose discovery left the ground floor out, no frame reached its node
    assert.ok(gone > 5 && gone <= top + 1, `${label}; gone at ${gone}`);
    for (let i = gone; i < sent.length; i++) assert.ok(!sent[i]!.includes("ground"), `${label}; cycle ${i} sent to ${sent[i]}`);
    assert.deepEqual(reports.at(-1)!.level, { building: "gates", ordinal: 1, name: "1" });
    // downstairs with the altitude known, nothing went upstairs
    for (let i = 0; i < 6; i++) assert.ok(!sent[i]!.includes("upstairs"), `cycle ${i}: ${sent[i]}`);
  }
});

test("every case of client_floors.json is checked here (runs last)", () => {
  assertAllChecked("floors.test.js");
});
