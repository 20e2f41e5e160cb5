/**
 * Every client-side protocol vector of tests/vectors, checked with the same result as the Python
 * reference. The last test fails when a vector file gains a case no test here checked, or a new
 * vector file appears that is neither checked nor listed as not client-side.
 */
import assert from "node:assert/strict";
import { test } from "node:test";
import { canonicalString, strictParse } from "../src/protocol/canonical.js";
import * as coverage from "../src/protocol/coverage.js";
import * as covering from "../src/protocol/covering.js";
import * as dnssd from "../src/protocol/dnssd.js";
import { RecordError } from "../src/protocol/errors.js";
import * as geocell from "../src/protocol/geocell.js";
import { ed25519Verify, keyId, keySetFromDict, publicKey, setWebCryptoEd25519 } from "../src/protocol/keys.js";
import * as pose from "../src/protocol/pose.js";
import * as levels from "../src/protocol/levels.js";
import { parseCoverageObject, parseManifest, MAX_LEVELS, ORDINAL_LIMIT, ALTITUDE_LIMIT_M } from "../src/protocol/manifest.js";
import { ManifestRejected, ManifestVerifier, MemoryVersionStore } from "../src/protocol/verify.js";
import { parseTime } from "../src/protocol/timefmt.js";
import { sha256Hex } from "../src/protocol/bytes.js";
import { assertAllChecked, bytes, close, closeArr, hex, mark, vector } from "./helpers.js";

test("independent vectors: RFC 8785, RFC 8032, geohash", async () => {
  const V = vector("independent.json");
  V.rfc8785.forEach((c: { input: string; canonical: string }, i: number) => {
    assert.equal(canonicalString(strictParse(c.input)), c.canonical);
    mark("independent.json", "rfc8785", i);
  });
  for (const [i, c] of V.rfc8032_ed25519.entries()) {
    for (const web of [undefined, false]) {
      setWebCryptoEd25519(web);
      assert.equal(await ed25519Verify(c.public_hex, hex(c.signature_hex), hex(c.message_hex)), true);
      const bad = hex(c.signature_hex);
      bad[0]! ^= 1;
      assert.equal(await ed25519Verify(c.public_hex, bad, hex(c.message_hex)), false);
    }
    setWebCryptoEd25519(undefined);
    mark("independent.json", "rfc8032_ed25519", i);
  }
  V.geohash.forEach((c: { lat?: number; lon?: number; cell: string; apex?: string; name?: string }, i: number) => {
    if (c.lat !== undefined) assert.equal(geocell.encode(c.lat, c.lon!, c.cell.length), c.cell);
    if (c.apex !== undefined) {
      assert.equal(geocell.cellToName(c.cell, c.apex), c.name);
      assert.equal(geocell.nameToCell(c.name!, c.apex), c.cell);
    }
    mark("independent.json", "geohash", i);
  });
});

test("geocell names and bounds", () => {
  const V = vector("geocell_names.json");
  V.cells.forEach((c: any, i: number) => {
    assert.equal(geocell.encode(c.lat, c.lon, c.precision), c.cell);
    assert.equal(geocell.cellToName(c.cell, c.apex), c.name);
    assert.equal(geocell.nameToCell(c.name.toUpperCase() + ".", c.apex), c.cell);
    const b = geocell.bounds(c.cell);
    assert.deepEqual([b.minLat, b.minLon, b.maxLat, b.maxLon], c.bounds);
    mark("geocell_names.json", "cells", i);
  });
  V.bad_names.forEach((c: any, i: number) => {
    assert.throws(() => geocell.nameToCell(c.name, c.apex), (e: Error) => e.message.includes(c.error));
    mark("geocell_names.json", "bad_names", i);
  });
});

test("query cells and the discovery bound", () => {
  const V = vector("query_cells.json");
  assert.equal(V.effective_radius.relative_margin, covering.RADIUS_MARGIN_REL);
  assert.equal(V.effective_radius.absolute_margin_m, covering.RADIUS_MARGIN_ABS_M);
  assert.equal(V.effective_radius.earth_radius_m, covering.EARTH_RADIUS_M);
  mark("query_cells.json", "effective_radius", 0);
  V.cases.forEach((c: any, i: number) => {
    const plan = covering.queryCells(c.lat, c.lon, c.radius_m, c.precision, c.max_cells);
    assert.deepEqual(plan.cells, c.cells, `case ${i}`);
    assert.deepEqual(plan.ancestors, c.ancestors, `case ${i}`);
    mark("query_cells.json", "cases", i);
  });
  V.errors.forEach((c: any, i: number) => {
    assert.throws(() => covering.queryCells(c.lat, c.lon, c.radius_m, c.precision, c.max_cells), (e: Error) => e.name === c.error);
    mark("query_cells.json", "errors", i);
  });
});

test("coverings and invalid coverages", () => {
  const V = vector("coverings.json");
  V.cases.forEach((c: any, i: number) => {
    const shape = coverage.parseCoverage(c.geometry);
    const cov = covering.coverPolygon(shape, coverage.shapeMeetsBox, c.precision, c.max_cells);
    assert.equal(cov.precision, c.result_precision, c.name);
    assert.deepEqual(cov.cells, c.cells, c.name);
    mark("coverings.json", "cases", i);
  });
  V.invalid.forEach((c: any, i: number) => {
    assert.throws(() => coverage.parseCoverage(c.geometry), (e: Error) => e.message.toLowerCase().includes(c.error.toLowerCase()), c.name);
    mark("coverings.json", "invalid", i);
  });
});

test("DNS-SD records and TXT parsing", () => {
  const V = vector("dnssd_records.json");
  assert.deepEqual([V.ttl.cell_ptr, V.ttl.instance, V.ttl.negative], [dnssd.CELL_TTL, dnssd.INSTANCE_TTL, dnssd.NEGATIVE_TTL]);
  mark("dnssd_records.json", "ttl", 0);
  const s = V.service;
  mark("dnssd_records.json", "service", 0);
  const inst = dnssd.makeInstance(s.service_id, s.host, s.port, s.manifest_url, s.manifest_sha256, s.manifest_version);
  assert.equal(dnssd.instanceShard(s.service_id), s.shard);
  const want = dnssd.recordsForService(inst, s.cells, s.apex);
  assert.equal(want.length, V.records.length);
  V.records.forEach((r: any, i: number) => {
    assert.deepEqual(r, want[i]);
    mark("dnssd_records.json", "records", i);
  });
  const both = dnssd.recordsForService(inst, s.cells, s.apex, undefined, true);
  const legacy = both.slice(want.length);
  assert.equal(legacy.length, V.legacy_records.length);
  V.legacy_records.forEach((r: any, i: number) => {
    assert.deepEqual(r, legacy[i]);
    mark("dnssd_records.json", "legacy_records", i);
  });
  // the records of either version parse back into the instance
  for (const recs of [V.records, V.legacy_records]) {
    const srv = recs.find((r: any) => r.type === "SRV").rdata;
    const txt = [...recs.find((r: any) => r.type === "TXT").rdata.matchAll(/"([^"]*)"/g)].map((m: any) => m[1]);
    assert.equal(dnssd.serviceIdFromInstance(recs[0].rdata, s.apex), s.service_id);
    assert.deepEqual(dnssd.parseInstance(s.service_id, srv, txt), inst);
  }
  V.shards.forEach((c: any, i: number) => {
    assert.equal(dnssd.instanceShard(c.service_id, c.chars, c.attempt), c.shard, JSON.stringify(c));
    mark("dnssd_records.json", "shards", i);
  });
  V.instance_names.forEach((c: any, i: number) => {
    if (c.ok) {
      assert.deepEqual(dnssd.parseInstanceName(c.name, s.apex), [c.service_id, c.shard], c.name);
    } else {
      assert.throws(() => dnssd.parseInstanceName(c.name, s.apex), (e: Error) => e instanceof RecordError && e.message.includes(c.error), c.name);
    }
    mark("dnssd_records.json", "instance_names", i);
  });
  assert.deepEqual(
    [V.txt_versions.published, V.txt_versions.legacy, V.txt_versions.accepted],
    [dnssd.TXT_VERSION, dnssd.LEGACY_TXT_VERSION, [...dnssd.ACCEPTED_TXT_VERSIONS]],
  );
  mark("dnssd_records.json", "txt_versions", 0);
  V.txt_cases.forEach((c: any, i: number) => {
    if (c.ok) {
      const p = dnssd.parseTxt(c.strings);
      const given = c.strings.find((x: string) => x.toLowerCase().startsWith("txtvers=")).slice(8);
      assert.equal(p["txtvers"], given);
      assert.match(p["sha256"]!, /^[0-9a-f]{64}$/);
      assert.equal(p["url"], c.strings.find((x: string) => x.toLowerCase().startsWith("url=")).slice(4));
    } else {
      assert.throws(() => dnssd.parseTxt(c.strings), (e: Error) => e.message.includes(c.error), JSON.stringify(c));
      assert.throws(() => dnssd.parseTxt(c.strings.map(bytes)), (e: Error) => e.message.includes(c.error));
    }
    mark("dnssd_records.json", "txt_cases", i);
  });
});

test("the DNS level hint: records, parsing, the hint of a coverage (protocol 1.3)", () => {
  const V = vector("dnssd_records.json");
  const h = V.hinted_service;
  const toHint = (x: any): dnssd.LevelHint | null =>
    x === null ? null : { minM: x.min_m, maxM: x.max_m, datum: x.datum, building: x.building, ordinalLo: x.ordinal_lo, ordinalHi: x.ordinal_hi };
  const inst = dnssd.makeInstance(h.service_id, h.host, h.port, h.manifest_url, h.manifest_sha256, h.manifest_version, toHint(h.level_hint));
  assert.deepEqual(dnssd.recordsForService(inst, h.cells, h.apex, undefined, true), h.records);
  const v2 = h.records.find((r: any) => r.type === "TXT" && r.rdata.includes('"txtvers=2"'));
  const srv = h.records.find((r: any) => r.type === "SRV").rdata;
  const strings = [...v2.rdata.matchAll(/"([^"]*)"/g)].map((m: any) => m[1]);
  assert.deepEqual(dnssd.parseInstance(h.service_id, srv, strings), inst);
  mark("dnssd_records.json", "hinted_service", 0);
  V.level_hints.forEach((c: any, i: number) => {
    assert.deepEqual(dnssd.levelHintFromTxt(dnssd.parseTxt(c.strings)), toHint(c.hint), c.comment);
    assert.deepEqual(dnssd.levelHintFromTxt(dnssd.parseTxt(c.strings.map(bytes))), toHint(c.hint), c.comment);
    mark("dnssd_records.json", "level_hints", i);
  });
  V.coverage_hints.forEach((c: any, i: number) => {
    const hint = levels.levelHintOfCoverage(parseCoverageObject(structuredClone(c.coverage)));
    assert.deepEqual(hint ? dnssd.levelHintStrings(hint) : [], c.strings, c.name);
    mark("dnssd_records.json", "coverage_hints", i);
  });
});

test("manifest canonical bytes, signatures and the attack matrix", async () => {
  const V = vector("manifest_signatures.json");
  const now = parseTime(V.now);
  for (const [i, [name, k]] of Object.entries(V.test_keys as Record<string, any>).entries()) {
    assert.equal(await sha256Hex(bytes(name)), k.seed_hex);
    assert.equal(await keyId(publicKey(k.public_hex)), k.keyid);
    mark("manifest_signatures.json", "test_keys", i);
  }
  const keys = await keySetFromDict(V.keyset);
  mark("manifest_signatures.json", "keyset", 0);
  assert.equal(canonicalString(V.valid.signed), V.valid.canonical_signed);
  const env = strictParse(V.valid.document) as any;
  assert.equal(canonicalString(env), V.valid.document);
  assert.equal(env.signatures[0].sig, V.valid.signature);
  assert.equal(await sha256Hex(bytes(V.valid.document)), V.valid.sha256);
  const key1 = V.keyset.keys.find((k: any) => k.keyid === env.signatures[0].keyid);
  assert.ok(await ed25519Verify(key1.keyval.public, hex(V.valid.signature), bytes(V.valid.canonical_signed)));
  const fresh = () => new ManifestVerifier(keys, { registry: "vps.example.org", clock: () => now });
  const ok = await fresh().verify(bytes(V.valid.document), { sha256: V.valid.sha256, serviceId: V.valid.signed.service_id });
  assert.equal(ok.manifest.version, V.valid.signed.version);
  assert.equal(ok.digest, V.valid.sha256);
  mark("manifest_signatures.json", "valid", 0);
  for (const [i, a] of (V.attacks as any[]).entries()) {
    let v = fresh();
    if (a.reason === "rollback") {
      const store = new MemoryVersionStore();
      store.put(V.valid.signed.service_id, V.valid.signed.version, V.valid.sha256);
      v = new ManifestVerifier(keys, { registry: "vps.example.org", clock: () => now, versions: store });
    }
    await assert.rejects(
      v.verify(bytes(a.document), { sha256: a.expected_sha256 }),
      (e: unknown) => e instanceof ManifestRejected && e.reason === a.reason,
      a.name,
    );
    mark("manifest_signatures.json", "attacks", i);
  }
});

test("pose conversions and GeoPose", () => {
  const V = vector("pose_conversions.json");
  V.conversions.forEach((c: any, i: number) => {
    const R = pose.quatToMatrix(c.cam_from_world.quaternion_xyzw);
    const p = pose.fromCamFromWorld(R, c.cam_from_world.translation);
    closeArr(pose.matrixToQuat(p.R), c.camera_to_map_opencv.quaternion_xyzw, 1e-12, "opencv q");
    closeArr(p.t, c.camera_to_map_opencv.position, 1e-12, "opencv t");
    const gl = pose.withCameraAxes(p, "opengl");
    closeArr(pose.matrixToQuat(gl.R), c.camera_to_map_opengl.quaternion_xyzw, 1e-12, "opengl q");
    closeArr(gl.t, c.camera_to_map_opengl.position, 1e-12, "opengl t");
    mark("pose_conversions.json", "conversions", i);
  });
  V.geopose.forEach((c: any, i: number) => {
    const g = pose.mapPoseToGeoPose(
      { R: pose.quatToMatrix(c.camera_to_map_quaternion_xyzw), t: c.camera_to_map_position, cameraAxes: "opencv" }, V.anchor,
    );
    close(g.position.lat, c.geopose.position.lat, 1e-11, "lat");
    close(g.position.lon, c.geopose.position.lon, 1e-11, "lon");
    close(g.position.h, c.geopose.position.h, 1e-6, "h");
    const q = c.geopose.quaternion;
    closeArr([g.quaternion.x, g.quaternion.y, g.quaternion.z, g.quaternion.w], [q.x, q.y, q.z, q.w], 1e-9, "q");
    mark("pose_conversions.json", "geopose", i);
  });
  mark("pose_conversions.json", "anchor", 0);
});

test("buildings and levels in a coverage (protocol 1.3)", () => {
  const V = vector("coverage_levels.json");
  assert.deepEqual([V.limits.max_levels, V.limits.ordinal_limit, V.limits.altitude_limit_m], [MAX_LEVELS, ORDINAL_LIMIT, ALTITUDE_LIMIT_M]);
  mark("coverage_levels.json", "limits", 0);
  V.valid.forEach((c: any, i: number) => {
    assert.deepEqual(parseCoverageObject(structuredClone(c.coverage)), c.parsed, c.name);
    mark("coverage_levels.json", "valid", i);
  });
  V.invalid.forEach((c: any, i: number) => {
    assert.throws(() => parseCoverageObject(structuredClone(c.coverage)), (e: Error) => e.message.includes(c.error), `${c.name}: ${c.error}`);
    mark("coverage_levels.json", "invalid", i);
  });
  const m = parseManifest(structuredClone(V.manifest));
  assert.deepEqual(m.coverage.levels!.map((l) => l.ordinal), [0, 1]);
  assert.equal(m.coverage.building!.id, "cmu-gates");
  mark("coverage_levels.json", "manifest", 0);
});

test("the vertical rule: verdicts and the kept, ranked services (protocol 1.3)", () => {
  const V = vector("client_levels.json");
  assert.deepEqual([V.k_sigma, V.max_vertical_accuracy_m], [levels.K_SIGMA, levels.MAX_VERTICAL_ACCURACY_M]);
  mark("client_levels.json", "k_sigma", 0);
  mark("client_levels.json", "max_vertical_accuracy_m", 0);
  const geom = vector("coverage_levels.json").manifest.coverage.geometry;
  const services = V.services.map((s: any, i: number) => {
    const c = parseCoverageObject({ geometry: geom, ...(s.building ? { building: s.building } : {}), ...(s.levels ? { levels: s.levels } : {}) });
    mark("client_levels.json", "services", i);
    return { id: s.service_id, building: c.building?.id ?? null, levels: c.levels ?? null };
  });
  V.cases.forEach((c: any, i: number) => {
    const device: levels.Vertical = { altitudeM: c.altitude_m, verticalAccuracyM: c.vertical_accuracy_m, datum: c.datum, level: c.level ?? null };
    const { kept, verdicts } = levels.keepAndRank(services, device);
    assert.deepEqual(kept, c.kept, c.device);
    assert.deepEqual(Object.fromEntries([...verdicts].map(([k, v]) => [k, { verdict: v.verdict, ordinals: v.ordinals }])), c.verdicts, c.device);
    const byHint = V.services.filter((_s: any, j: number) => {
      const sv = services[j]!;
      return levels.hintExcludes(levels.levelHintOfCoverage({ geometry: geom, ...(sv.building ? { building: { id: sv.building } } : {}), ...(sv.levels ? { levels: sv.levels } : {}) }), device);
    }).map((s: any) => s.service_id);
    assert.deepEqual(byHint, c.excluded_by_dns_hint, c.device);
    mark("client_levels.json", "cases", i);
  });
});

test("the level a pose is on (levelAt), as the Python client", () => {
  const V = vector("client_levels.json");
  const geom = vector("coverage_levels.json").manifest.coverage.geometry;
  V.level_at.forEach((c: any, i: number) => {
    const s = V.services.find((x: any) => x.service_id === c.service_id);
    const cov = parseCoverageObject({ geometry: geom, ...(s.building ? { building: s.building } : {}), ...(s.levels ? { levels: s.levels } : {}) });
    const d = c.device ? V.cases.find((x: any) => x.device === c.device) : null;
    const device: levels.Vertical | null = d ? { altitudeM: d.altitude_m, verticalAccuracyM: d.vertical_accuracy_m, datum: d.datum, level: d.level ?? null } : null;
    assert.deepEqual(levels.levelAt(cov, c.height_m, c.datum, device), c.level, JSON.stringify(c));
    mark("client_levels.json", "level_at", i);
  });
});

test("every case of every client-side vector file is checked here (runs last)", () => {
  assertAllChecked("vectors.test.js");
});

test("the synchronous SHA-256 (instance shards) agrees with WebCrypto at every padding boundary", async () => {
  const { sha256Sync, toHex } = await import("../src/protocol/bytes.js");
  for (const n of [0, 1, 55, 56, 63, 64, 65, 119, 120, 1000]) {
    const data = new Uint8Array(n).map((_, i) => (i * 131 + 7) & 255);
    assert.equal(toHex(sha256Sync(data)), await sha256Hex(data), `length ${n}`);
  }
});
