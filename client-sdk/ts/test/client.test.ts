/**
 * The client's network side in Node, against real local HTTP servers: DNS wire parsing with
 * hostile input, DoH caching (TTLs, negative answers, failures), discovery with the HTTP fallback,
 * fan-out deadlines and what a request carries, the file version store, the configuration.
 */
import assert from "node:assert/strict";
import { createServer, type IncomingMessage, type ServerResponse } from "node:http";
import { mkdtempSync, readFileSync, writeFileSync } from "node:fs";
import { tmpdir } from "node:os";
import { join } from "node:path";
import { after, test } from "node:test";
import { decodeMessage, encodeQuery, DnsWireError } from "../src/client/dnswire.js";
import { DnsCache, DnsUnavailable, DohClient } from "../src/client/doh.js";
import { Discoverer } from "../src/client/discovery.js";
import { fanOut, openglToOpencv, type Frame } from "../src/client/fanout.js";
import { FileVersionStore } from "../src/client/filestore.js";
import { configFromDict, ConfigError } from "../src/client/config.js";
import { isLoopback, Policy } from "../src/client/policy.js";
import { keySetFromDict } from "../src/protocol/keys.js";
import { parseTime } from "../src/protocol/timefmt.js";
import { ManifestVerifier, ManifestRejected } from "../src/protocol/verify.js";
import { bytes, vector } from "./helpers.js";

type Handler = (req: IncomingMessage, body: Buffer, res: ServerResponse) => void;
const servers: { close: () => void }[] = [];
after(() => servers.forEach((s) => s.close()));

async function serve(h: Handler): Promise<string> {
  const srv = createServer((req, res) => {
    const chunks: Buffer[] = [];
    req.on("data", (c: Buffer) => chunks.push(c));
    req.on("end", () => h(req, Buffer.concat(chunks), res));
  });
  await new Promise<void>((r) => srv.listen(0, "127.0.0.1", r));
  servers.push({ close: () => { srv.closeAllConnections(); srv.close(); } });
  const a = srv.address() as { port: number };
  return `http://127.0.0.1:${a.port}`;
}

// ------------------------------------------------------------------ a DNS answer builder

function name(n: string): number[] {
  const out: number[] = [];
  for (const l of n.replace(/\.$/, "").split(".")) out.push(l.length, ...Buffer.from(l));
  return [...out, 0];
}
const u16 = (x: number) => [x >> 8, x & 255];
const u32 = (x: number) => [x >>> 24, (x >> 16) & 255, (x >> 8) & 255, x & 255];
function rr(owner: string, type: number, ttl: number, rdata: number[]): number[] {
  return [...name(owner), ...u16(type), ...u16(1), ...u32(ttl), ...u16(rdata.length), ...rdata];
}
function answer(q: Uint8Array, rcode: number, an: number[][], ns: number[][] = []): Buffer {
  const qd = Array.from(q.subarray(12));
  return Buffer.from([...u16(0), ...u16(0x8180 | rcode), ...u16(1), ...u16(an.length), ...u16(ns.length), ...u16(0), ...qd, ...an.flat(), ...ns.flat()]);
}
const soa = (ttl: number, min: number) => rr("vps.test", 6, ttl, [...name("ns1.vps.test"), ...name("h.vps.test"), ...u32(1), ...u32(2), ...u32(3), ...u32(4), ...u32(min)]);
const txt = (strings: string[]) => strings.flatMap((s) => [s.length, ...Buffer.from(s)]);

function queryOf(req: IncomingMessage, body: Buffer): Uint8Array {
  if (req.method === "POST") return new Uint8Array(body);
  const q = new URL(req.url!, "http://x").searchParams.get("dns")!;
  return new Uint8Array(Buffer.from(q.replace(/-/g, "+").replace(/_/g, "/"), "base64"));
}

test("DNS wire: queries round-trip; hostile answers are refused with a reason", () => {
  const q = encodeQuery("_openflame._tcp.7.f.vps.test", "PTR");
  const m = decodeMessage(answer(q, 0, [rr("_openflame._tcp.7.f.vps.test", 12, 60, name("a._openflame._tcp.vps.test"))]));
  assert.equal(m.rcode, "NOERROR");
  assert.equal(m.question[0]!.name, "_openflame._tcp.7.f.vps.test.");
  assert.equal(m.answer[0]!.ptr, "a._openflame._tcp.vps.test.");
  // compression: the answer's owner points back at the question name
  const comp = Buffer.from([...u16(0), ...u16(0x8180), ...u16(1), ...u16(1), 0, 0, 0, 0, ...Array.from(q.subarray(12)), 0xc0, 12, ...u16(12), ...u16(1), ...u32(5), ...u16(2), 0xc0, 12]);
  const c = decodeMessage(comp);
  assert.equal(c.answer[0]!.name, "_openflame._tcp.7.f.vps.test.");
  assert.equal(c.answer[0]!.ptr, "_openflame._tcp.7.f.vps.test.");
  const loop = Buffer.from(comp);
  loop[loop.length - 1] = loop.length - 2; // a pointer to itself
  assert.throws(() => decodeMessage(loop), DnsWireError);
  assert.throws(() => decodeMessage(comp.subarray(0, comp.length - 3)), /truncated|past/);
  assert.throws(() => encodeQuery("x".repeat(64) + ".vps.test", "PTR"), /1-63/);
  assert.throws(() => encodeQuery(Array(130).fill("ab").join("."), "PTR"), /255/);
  const big = Buffer.from([...u16(0), ...u16(0x8180), ...u16(0), ...u16(1), 0, 0, 0, 0, ...rr("a.b", 16, 5, [200, 1, 2])]);
  assert.throws(() => decodeMessage(big), DnsWireError); // a TXT string longer than its record
});

test("DoH: answers cached for their TTL, NXDOMAIN for the SOA's negative TTL, failures never", async () => {
  let hits = 0;
  let mode = "ok";
  const url = await serve((req, body, res) => {
    hits++;
    const q = queryOf(req, body);
    const qname = decodeMessage(q).question[0]!.name;
    if (mode === "servfail") return res.writeHead(200, { "content-type": "application/dns-message" }).end(answer(q, 2, []));
    if (mode === "html") return res.writeHead(200, { "content-type": "text/html" }).end("<html>");
    if (mode === "huge") return res.writeHead(200, { "content-type": "application/dns-message" }).end(Buffer.alloc(70000));
    if (qname.startsWith("none.")) return res.writeHead(200, { "content-type": "application/dns-message" }).end(answer(q, 3, [], [soa(300, 60)]));
    if (qname.startsWith("nosoa.")) return res.writeHead(200, { "content-type": "application/dns-message" }).end(answer(q, 3, []));
    res.writeHead(200, { "content-type": "application/dns-message" }).end(answer(q, 0, [rr(qname, 16, 300, txt(["a=1"])), rr(qname, 16, 120, txt(["b=2"]))]));
  });
  let now = 1000;
  const cache = new DnsCache(() => now);
  for (const method of ["GET", "POST"] as const) {
    cache.clear();
    hits = 0;
    const c = new DohClient({ doh: [`${url}/dns-query`], method }, cache);
    const a = await c.query("x.vps.test", "TXT");
    assert.equal(a.records.length, 2);
    assert.equal(a.ttl, 120); // the smallest of the RRset
    assert.equal((await c.query("X.vps.test.", "TXT")).fromCache, true);
    assert.equal(hits, 1);
    now += 121;
    assert.equal((await c.query("x.vps.test", "TXT")).fromCache, false);
    const n = await c.query("none.vps.test", "PTR");
    assert.equal(n.rcode, "NXDOMAIN");
    assert.equal(n.ttl, 60); // min(SOA TTL, SOA MINIMUM)
    assert.equal((await c.query("none.vps.test", "PTR")).fromCache, true);
    assert.equal((await c.query("nosoa.vps.test", "PTR")).ttl, 0);
    assert.equal((await c.query("nosoa.vps.test", "PTR")).fromCache, false); // no SOA: not cached
  }
  const c = new DohClient({ doh: [`${url}/dns-query`] }, new DnsCache(() => now));
  for (const m of ["servfail", "html", "huge"]) {
    mode = m;
    await assert.rejects(c.query(`${m}.vps.test`, "TXT"), DnsUnavailable, m);
  }
  // a failing endpoint, then a good one: the second answers; SERVFAIL was not cached
  mode = "ok";
  const dead = await serve((_q, _b, res) => res.writeHead(503).end());
  const two = new DohClient({ doh: [`${dead}/dns-query`, `${url}/dns-query`] }, new DnsCache(() => now));
  assert.equal((await two.query("servfail.vps.test", "TXT")).rcode, "NOERROR");
  assert.equal(two.sent, 2);
  // a server that never answers: a timeout, not a hang
  const hang = await serve(() => undefined);
  const t0 = performance.now();
  await assert.rejects(new DohClient({ doh: [`${hang}/dns-query`], timeoutMs: 300 }).query("a.vps.test", "TXT"), /timeout/);
  assert.ok(performance.now() - t0 < 3000);
});

async function manifestServer(doc: string, rows: (base: string) => unknown[]) {
  let base = "";
  base = await serve((req, _b, res) => {
    if (req.url!.startsWith("/v1/discover")) {
      return res.writeHead(200, { "content-type": "application/json" }).end(JSON.stringify({ method: "spatial", precision: 7, query_cells: 0, truncated: false, services: rows(base) }));
    }
    if (req.url === "/v1/manifests/cmu-lab-a") return res.writeHead(200, { "content-type": "application/json" }).end(doc);
    if (req.url === "/v1/manifests/redirect") return res.writeHead(302, { location: "/v1/manifests/cmu-lab-a" }).end();
    if (req.url === "/v1/manifests/huge") return res.writeHead(200).end(Buffer.alloc(200000, 32));
    res.writeHead(404).end();
  });
  return base;
}

test("discovery: beyond the DNS bound and without DNS, the registry's HTTP discovery, row by row", async () => {
  const V = vector("manifest_signatures.json");
  const keys = await keySetFromDict(V.keyset);
  const row = { service_id: "cmu-lab-a", organization: "cmu.edu", manifest_sha256: V.valid.sha256, manifest_version: 7, host: "vps.cs.cmu.edu", port: 8443 };
  const base = await manifestServer(V.valid.document, (b) => [
    { ...row, manifest_url: `${b}/v1/manifests/cmu-lab-a` },
    { ...row, service_id: "Bad!", manifest_url: `${b}/v1/manifests/x` },
    { ...row, service_id: "redirected", manifest_url: `${b}/v1/manifests/redirect` },
    { ...row, service_id: "huge", manifest_url: `${b}/v1/manifests/huge` },
    { ...row, service_id: "elsewhere", manifest_url: "https://attacker.example/v1/manifests/cmu-lab-a" },
    { ...row, service_id: "queried", manifest_url: `${b}/v1/manifests/cmu-lab-a?x=1` },
  ]);
  const deadDns = await serve((_q, _b, res) => res.writeHead(500).end());
  const disc = new Discoverer({
    registries: [{ apex: "vps.example.org", keys, precision: 7, maxQueryCells: 256, discoveryUrl: `${base}/v1/discover` }],
    dns: new DohClient({ doh: [`${deadDns}/dns-query`] }),
    clock: () => parseTime(V.now),
  });
  const lat = 40.44335, lon = -79.94355;
  for (const radius of [6000, 20]) { // 6 km: QueryTooLarge; 20 m: DoH answers 500
    const res = await disc.discover(lat, lon, radius);
    assert.deepEqual(res.methods, { "vps.example.org": "http" }, `radius ${radius}`);
    assert.deepEqual(res.services.map((s) => s.serviceId), ["cmu-lab-a"]);
    assert.equal(res.services[0]!.via, "http");
    const why = Object.fromEntries(res.dropped.map((d) => [d.name, d.reason]));
    // a manifest only from under the pinned registry's /v1/manifests/: the others dropped unfetched
    assert.deepEqual(why, { "Bad!": "bad_records", redirected: "fetch_failed", huge: "too_large", elsewhere: "bad_records", queried: "bad_records" });
    assert.match(res.dropped.find((d) => d.name === "elsewhere")!.message, /not under the pinned registry/);
  }
  // far away: the coverage does not meet the circle
  const far = await disc.discover(40.5, -79.9, 20);
  assert.equal(far.dropped.find((d) => d.name === "cmu-lab-a")?.reason, "out_of_range");
  // policy applies after verification (the default one when none is given)
  const pol = await disc.discover(lat, lon, 20, new Policy({ deniedDomains: ["cmu.edu"] }));
  assert.equal(pol.services.length, 0);
  assert.match(pol.dropped.find((d) => d.name === "cmu-lab-a")!.reason, /^policy: domain/);
  // neither DNS nor HTTP: partial, method failed
  const none = new Discoverer({
    registries: [{ apex: "vps.example.org", keys, precision: 7, maxQueryCells: 256, discoveryUrl: `${deadDns}/v1/discover` }],
    dns: new DohClient({ doh: [`${deadDns}/dns-query`] }),
  });
  const r = await none.discover(lat, lon, 20);
  assert.equal(r.partial, true);
  assert.deepEqual(r.methods, { "vps.example.org": "failed" });
});

test("fan-out: deadlines, refusals, and a request that carries neither VIO nor (by default) GPS", async () => {
  let seen = "";
  const ok = { status: "ok", service_id: "a", pose: { frame_id: "m", position: { x: 1, y: 2, z: 3 }, orientation: { x: 0, y: 0, z: 0, w: 1 } }, confidence: { value: 0.9, method: "x" } };
  const base = await serve((req, body, res) => {
    seen = body.toString("latin1");
    if (req.url === "/a/v1/localize") return res.writeHead(200, { "content-type": "application/json" }).end(JSON.stringify(ok));
    if (req.url === "/b/v1/localize") return res.writeHead(500).end("boom");
    if (req.url === "/c/v1/localize") return res.writeHead(200).end(JSON.stringify({ ...ok, vio_prior: {} }));
    if (req.url === "/d/v1/localize") return res.writeHead(200).end(JSON.stringify(ok)); // names service a
    if (req.url === "/f/v1/localize") return res.writeHead(503, { "retry-after": "7" }).end("busy");
    // e: never answers
  });
  const frame: Frame = {
    image: new Uint8Array([0xff, 0xd8, 0xff]), intrinsics: { model: "PINHOLE", width: 640, height: 480, params: [500, 500, 320, 240] },
    vioPose: [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1], timestamp: 12.5, gps: { lat: 40, lon: -79, accuracy_m: 5 },
  };
  const t0 = performance.now();
  const reps = await fanOut(frame, ["a", "b", "c", "d", "e", "f"].map((s) => ({ serviceId: s, endpoint: `${base}/${s}/` })), { timeoutMs: 500, concurrency: 2 });
  assert.ok(performance.now() - t0 < 2500, "a hanging service must not delay the others past the deadline");
  assert.deepEqual(reps.map((r) => r.ok), [true, false, false, false, false, false]);
  assert.deepEqual(reps.map((r) => r.errorKind), [null, "http_status", "bad_answer", "bad_answer", "timeout", "http_status"]);
  assert.deepEqual(reps.map((r) => r.retryAfterMs), [null, null, null, null, null, 7000], "a 503's Retry-After, in ms");
  assert.match(reps[1]!.error!, /^HTTP 500: boom/);
  assert.match(reps[2]!.error!, /^invalid answer/);
  assert.match(reps[3]!.error!, /names service 'a'/);
  assert.match(reps[4]!.error!, /^timeout after 500 ms/);
  // the caller's AbortSignal: a hanging request ends at once, as aborted
  const ctl = new AbortController();
  const t1 = performance.now();
  const pending = fanOut(frame, [{ serviceId: "e", endpoint: `${base}/e/` }], { timeoutMs: 10_000, signal: ctl.signal });
  setTimeout(() => ctl.abort(), 50);
  const [aborted] = await pending;
  assert.equal(aborted!.errorKind, "aborted");
  assert.ok(performance.now() - t1 < 2000);
  await fanOut(frame, [{ serviceId: "a", endpoint: `${base}/a` }]);
  assert.match(seen, /name="image"/);
  const req = JSON.parse(/name="request"\r\n\r\n(.*)\r\n/.exec(seen)![1]!);
  assert.deepEqual(Object.keys(req).sort(), ["camera_axes", "intrinsics", "request_id", "timestamp"]);
  await fanOut(frame, [{ serviceId: "a", endpoint: `${base}/a`, token: "tok" }], { shareGps: true });
  assert.deepEqual(JSON.parse(/name="request"\r\n\r\n(.*)\r\n/.exec(seen)![1]!).gps, frame.gps);
  // WebXR poses (OpenGL axes) in OpenCV axes: 180 degrees about x, position unchanged
  assert.deepEqual(openglToOpencv([1, 0, 0, 5, 0, 1, 0, 6, 0, 0, 1, 7, 0, 0, 0, 1]), [1, -0, -0, 5, 0, -1, -0, 6, 0, -0, -1, 7, 0, 0, 0, 1]);
});

test("file version store: rollback protection survives a restart; a corrupt file is an error", async () => {
  const V = vector("manifest_signatures.json");
  const keys = await keySetFromDict(V.keyset);
  const dir = mkdtempSync(join(tmpdir(), "openflame-store-"));
  const path = join(dir, "sub", "versions-vps.example.org.json");
  const s1 = new FileVersionStore(path);
  await new ManifestVerifier(keys, { registry: "vps.example.org", versions: s1, clock: () => parseTime(V.now) }).verify(bytes(V.valid.document));
  assert.deepEqual(JSON.parse(readFileSync(path, "utf-8")), { "cmu-lab-a": [7, V.valid.sha256] });
  const s2 = new FileVersionStore(path); // a new process
  const rb = V.attacks.find((a: any) => a.name === "rollback").document;
  await assert.rejects(new ManifestVerifier(keys, { registry: "vps.example.org", versions: s2, clock: () => parseTime(V.now) }).verify(bytes(rb)),
    (e: unknown) => e instanceof ManifestRejected && e.reason === "rollback");
  writeFileSync(path, "{not json");
  assert.throws(() => new FileVersionStore(path), ConfigError);
  writeFileSync(path, JSON.stringify({ x: ["7", "d"] }));
  assert.throws(() => new FileVersionStore(path), /corrupt/);
});

test("policy: plain http only on loopback unless allowed; loopback names", () => {
  const p = new Policy();
  assert.equal(p.check("a", "cmu.edu", "vps.cmu.edu", "https"), null);
  assert.match(p.check("a", "cmu.edu", "vps.cmu.edu", "http")!, /plain-http/);
  for (const h of ["127.0.0.1", "127.9.9.9", "localhost", "a.localhost", "[::1]", "::ffff:127.0.0.1"]) assert.ok(isLoopback(h), h);
  for (const h of ["128.0.0.1", "localhost.evil.org", "::2", "10.0.0.1", "1.2.3.4.5"]) assert.ok(!isLoopback(h), h);
  assert.equal(new Policy({ httpsOnly: false }).check("a", "cmu.edu", "vps.cmu.edu", "http"), null);
});

test("configuration: errors name the field", async () => {
  const V = vector("manifest_signatures.json");
  const good = { registries: [{ apex: "vps.example.org", keys: V.keyset, url: "https://registry.example" }], resolver: { doh: ["https://dns.example/dns-query"] } };
  const cfg = await configFromDict(good);
  assert.equal(cfg.registries[0]!.precision, 7);
  assert.equal(cfg.registries[0]!.maxQueryCells, 256);
  assert.equal(cfg.resolver.method, "GET");
  for (const [bad, msg] of [
    [{ registries: [] }, /non-empty/],
    [{ registries: [{ apex: "-bad-", keys: V.keyset }] }, /registries\[0\]\.apex/],
    [{ registries: [{ apex: "a.b", keys: { keys: [{ ...V.keyset.keys[0], keyid: "0".repeat(64) }] } }] }, /registries\[0\]\.keys/],
    [{ registries: [{ apex: "a.b", keys: V.keyset, precision: 13 }] }, /precision/],
    [{ registries: [{ apex: "a.b", keys: V.keyset, discovery_url: "ftp://x" }] }, /discovery_url/],
    [{ registries: [{ apex: "a.b", keys: V.keyset }] }, /registries\[0\]\.url: the registry's public base URL/],
    [{ ...good, resolver: { doh: ["dns.example"] } }, /resolver\.doh/],
  ] as const) {
    await assert.rejects(configFromDict(bad), (e: Error) => e instanceof ConfigError && (msg as RegExp).test(e.message));
  }
});
