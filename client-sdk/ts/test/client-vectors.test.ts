/**
 * The client-side vectors generated from the Python SDK (tests/vectors/client_*.json): geometry,
 * the selector and the stitcher replayed event by event, and the client's checks. Same results
 * within 1e-9 (numbers) and exactly (statuses, reasons, verdicts).
 */
import assert from "node:assert/strict";
import { test } from "node:test";
import { coverageDistanceM, coverageMeetsCircle, parseCoverage } from "../src/protocol/coverage.js";
import * as g from "../src/protocol/geometry.js";
import { keySetFromDict } from "../src/protocol/keys.js";
import { parseDiscoveryAnswer, parseDiscoveryRow, parseLocalizationResponse } from "../src/protocol/localization.js";
import { strictParse } from "../src/protocol/canonical.js";
import { parseTime } from "../src/protocol/timefmt.js";
import { makeInstance, validateServiceId } from "../src/protocol/dnssd.js";
import { ManifestRejected, ManifestVerifier, MemoryVersionStore } from "../src/protocol/verify.js";
import { Selector, type TrustScore } from "../src/client/selector.js";
import { FrameGraph, Stitcher } from "../src/client/stitcher.js";
import { Policy } from "../src/client/policy.js";
import { Session } from "../src/client/session.js";
import { manifestUrlOk, manifestUrlUnder } from "../src/client/discovery.js";
import { estimateTimeOffset, PoseBuffer, TimeOffsetError } from "../src/client/timing.js";
import type { Reply } from "../src/client/fanout.js";
import { parseManifest } from "../src/protocol/manifest.js";
import { assertAllChecked, bytes, close, closeArr, hex, mark, vector } from "./helpers.js";

const OWNER = "client-vectors.test.js";

test("geometry: Umeyama, robust averages, headings, nearest rotation", () => {
  const F = "client_geometry.json";
  const V = vector(F);
  V.umeyama.forEach((c: any, i: number) => {
    if (c.error) {
      assert.throws(() => g.umeyama(c.x, c.y, c.with_scale), (e: Error) => e.message.startsWith(c.error));
    } else {
      const T = g.umeyama(c.x, c.y, c.with_scale);
      closeArr(T.R, c.result.R, 1e-9, `${c.name} R`);
      closeArr(T.t, c.result.t, 1e-8, `${c.name} t`);
      close(T.s, c.result.s, 1e-9, `${c.name} s`);
    }
    mark(F, "umeyama", i);
  });
  V.huber_quat_mean.forEach((c: any, i: number) => {
    const m = g.huberQuatMean(c.q, c.w);
    const sgn = Math.sign(m[0] * c.mean[0] + m[1] * c.mean[1] + m[2] * c.mean[2] + m[3] * c.mean[3]);
    closeArr(m.map((x) => x * sgn), c.mean, 1e-9, c.name);
    mark(F, "huber_quat_mean", i);
  });
  V.huber_mean.forEach((c: any, i: number) => {
    closeArr(g.huberMean(c.P, c.w), c.mean, 1e-9, c.name);
    mark(F, "huber_mean", i);
  });
  V.weighted_median.forEach((c: any, i: number) => {
    assert.equal(g.weightedMedian(c.r, c.w), c.median);
    mark(F, "weighted_median", i);
  });
  V.average_headings.forEach((c: any, i: number) => {
    closeArr(g.averageHeadings(c.Rs, c.up_target, c.up_source, c.w), c.R, 1e-9, c.name);
    mark(F, "average_headings", i);
  });
  V.project_to_so3.forEach((c: any, i: number) => {
    closeArr(g.projectToSO3(c.M), c.R, 1e-9, "project");
    mark(F, "project_to_so3", i);
  });
  V.quat_from_matrix.forEach((c: any, i: number) => {
    closeArr(g.quatFromMatrix(c.R), c.q, 1e-9, "quat");
    mark(F, "quat_from_matrix", i);
  });
});

function sameScore(got: TrustScore, want: any, where: string): void {
  assert.equal(got.serviceId, want.service_id, where);
  assert.equal(got.status, want.status, `${where} ${want.service_id}`);
  assert.equal(got.frames, want.frames, `${where} frames`);
  assert.equal(got.fresh, want.fresh, `${where} fresh`);
  assert.equal(got.reason, want.reason, `${where} reason`);
  for (const [k, w] of [["ateM", "ate_m"], ["pinnedAteM", "pinned_ate_m"], ["scale", "scale"], ["meanConfidence", "mean_confidence"], ["lastStamp", "last_stamp"], ["leftOut", "left_out"]] as const) {
    const a = got[k], b = want[w];
    if (b === null) assert.equal(a, null, `${where} ${w}`);
    else close(a as number, b, 1e-9 + 1e-7 * Math.abs(b), `${where} ${want.service_id} ${w}`);
  }
}

test("selector: every scenario replayed, same rankings and quarantines", () => {
  const F = "client_selector.json";
  vector(F).scenarios.forEach((sc: any, i: number) => {
    const sel = new Selector(sc.options);
    sc.events.forEach((e: any, k: number) => {
      if (e.op === "advance") sel.advance(e.now);
      else if (e.op === "add") sel.add(e.service_id, e.stamp, e.vio, e.map, e.confidence, { metricScale: e.metric_scale });
      else {
        const r = sel.ranking();
        assert.equal(r.length, e.ranking.length, `${sc.name} event ${k}`);
        r.forEach((s, j) => sameScore(s, e.ranking[j], `${sc.name} event ${k}`));
        assert.deepEqual(Object.fromEntries(sel.quarantined), e.quarantined, `${sc.name} event ${k}`);
      }
    });
    mark(F, "scenarios", i);
  });
});

function sameSim3(got: g.Sim3 | null, want: any, where: string): void {
  if (want === null) return assert.equal(got, null, where);
  assert.ok(got, `${where}: null, want a transform`);
  closeArr(got.R, want.R, 1e-8, `${where} R`);
  closeArr(got.t, want.t, 1e-7, `${where} t`);
  close(got.s, want.s, 1e-8, `${where} s`);
}

test("stitcher and frame graph: replayed, same transforms and app poses", () => {
  const F = "client_stitcher.json";
  const st = new Stitcher();
  const graph = new FrameGraph(st);
  let last: number[] = [];
  let checks = 0;
  vector(F).events.forEach((e: any, k: number) => {
    if (e.op === "add") {
      st.add(e.service_id, e.vio, e.map, { metricScale: e.metric_scale, mapUp: e.map_up });
      last = e.vio;
    } else {
      for (const [sid, want] of Object.entries(e.map_from_vio)) sameSim3(st.mapFromVio(sid), want, `event ${k} X_${sid}`);
      sameSim3(st.transform("a", "b"), e.transform["a<-b"], `event ${k} a<-b`);
      sameSim3(st.transform("a", "c"), e.transform["a<-c"], `event ${k} a<-c`);
      assert.equal(graph.use(e.use), e.linked, `event ${k} use`);
      const app = graph.appPose(last);
      if (e.app_pose === null) assert.equal(app, null);
      else closeArr(app!, e.app_pose, 1e-7, `event ${k} app pose`);
      checks++;
    }
    mark(F, "events", k);
  });
  assert.ok(checks > 10);
});

test("client checks: the whole manifest rejection matrix", async () => {
  const F = "client_checks.json";
  const V = vector(F);
  mark(F, "now", 0);
  for (const [i, c] of (V.manifests as any[]).entries()) {
    const raw = c.document_hex ? hex(c.document_hex) : bytes(c.document);
    const store = new MemoryVersionStore();
    if (c.stored) store.put("cmu-lab-a", c.stored[0], c.stored[1]);
    const v = new ManifestVerifier(await keySetFromDict(c.keyset), { registry: "vps.example.org", versions: store, clock: () => parseTime(V.now) });
    let result: string;
    try {
      const out = await v.verify(raw, { sha256: c.expected_sha256, serviceId: c.expected_service_id });
      result = "ok";
      assert.deepEqual(store.get("cmu-lab-a"), c.stored_after, c.name);
      assert.deepEqual([out.manifest.version, out.digest], c.stored_after);
    } catch (e) {
      if (!(e instanceof ManifestRejected)) throw e;
      result = e.reason;
      assert.deepEqual(store.get("cmu-lab-a"), c.stored ?? null, `${c.name}: a rejected manifest must not touch the store`);
    }
    assert.equal(result, c.result, c.name);
    mark(F, "manifests", i);
  }
});

test("client checks: HTTP discovery answers, row by row", () => {
  const F = "client_checks.json";
  vector(F).discovery_answers.forEach((c: any, i: number) => {
    let ans;
    try {
      ans = parseDiscoveryAnswer(strictParse(c.body));
    } catch {
      assert.equal(c.answer, "refused", c.name);
      mark(F, "discovery_answers", i);
      return;
    }
    assert.equal(c.answer, "ok", c.name);
    assert.equal(ans.truncated, c.truncated);
    const rows = ans.services.map((r) => {
      try {
        const d = parseDiscoveryRow(r);
        if (!d.manifest_sha256) throw new Error("no sha");
        validateServiceId(d.service_id);
        makeInstance(d.service_id, d.host, d.port, d.manifest_url, d.manifest_sha256, d.manifest_version);
        return { kept: d.service_id };
      } catch {
        const name = typeof r === "object" && r !== null && "service_id" in r ? String((r as any).service_id) : "?";
        return { dropped: name, reason: "bad_records" };
      }
    });
    assert.deepEqual(rows, c.rows, c.name);
    mark(F, "discovery_answers", i);
  });
});

test("client checks: localization answers", () => {
  const F = "client_checks.json";
  vector(F).localization_answers.forEach((c: any, i: number) => {
    let got = "ok";
    try {
      parseLocalizationResponse(strictParse(c.body));
    } catch {
      got = "invalid";
    }
    assert.equal(got, c.result, c.name);
    mark(F, "localization_answers", i);
  });
});

test("client checks: an answer's GeoPose against the signed anchor", () => {
  const F = "client_checks.json";
  const V = vector(F);
  const valid = vector("manifest_signatures.json").valid.signed;
  V.geopose_checks.forEach((c: any, i: number) => {
    const manifest = parseManifest({ ...valid, map: { ...valid.map, geo_anchor: c.anchor } });
    const s = new Session({ discoverer: {} as never, nextFrame: async () => { throw new Error("unused"); } });
    s.services.set("cmu-lab-a", { serviceId: "cmu-lab-a", manifest } as never);
    const rep: Reply = {
      serviceId: "cmu-lab-a", error: null, elapsedMs: 1, ok: true,
      response: parseLocalizationResponse({ status: "ok", pose: c.pose, confidence: { value: 0.9, method: "x" }, geopose: c.geopose }),
    };
    const out = s.checkGeopose(rep);
    assert.equal(out.ok, c.kept, c.name);
    if (!c.kept) assert.equal(out.error, c.error, c.name);
    mark(F, "geopose_checks", i);
  });
});

test("client checks: coverage distances and the circle filter", () => {
  const F = "client_checks.json";
  vector(F).coverage_distances.forEach((c: any, i: number) => {
    const shape = parseCoverage(c.geometry);
    close(coverageDistanceM(shape, c.lat, c.lon), c.distance_m, 1e-6, c.name);
    assert.equal(coverageMeetsCircle(shape, c.lat, c.lon, c.radius_m), c.meets, c.name);
    mark(F, "coverage_distances", i);
  });
});

test("client checks: policy", () => {
  const F = "client_checks.json";
  vector(F).policy.forEach((c: any, i: number) => {
    const o = c.options;
    const p = new Policy({
      allowedTlds: o.allowed_tlds ?? null, deniedTlds: o.denied_tlds, allowedDomains: o.allowed_domains ?? null,
      deniedDomains: o.denied_domains, quarantined: o.quarantined, maxServicesPerCycle: o.max_services_per_cycle, subset: o.subset,
      httpsOnly: o.https_only,
    });
    for (const x of c.checks) assert.equal(p.check(x.service_id, x.domain, x.host, x.scheme), x.result, `${JSON.stringify(o)} ${x.service_id}`);
    const chosen = p.choose(["lab-a", "lab-b", "lab-c", "lab-d", "lab-e"], { trust: new Map(Object.entries(c.trust)), distanceM: new Map(Object.entries(c.distance_m)) });
    assert.deepEqual(chosen, c.chosen, JSON.stringify(o));
    mark(F, "policy", i);
  });
});

test("the manifest-URL rule (docs/protocol.md §12): every case of manifest_urls.json, as the Python client", () => {
  const V = vector("manifest_urls.json");
  V.cases.forEach((c: { base: string; url: string; ok: boolean; why: string }, i: number) => {
    assert.equal(manifestUrlUnder(c.base, c.url), c.ok, `${c.why}: ${c.base} / ${c.url}`);
    // through a pin: its base URL, or the base of its discovery URL
    const pin = { apex: "vps.example.org", keys: null as never, precision: 7, maxQueryCells: 256, discoveryUrl: `${c.base.replace(/\/+$/, "")}/v1/discover`, url: null };
    if (!c.base.includes("?")) assert.equal(manifestUrlOk(pin, c.url), c.ok, `pin: ${c.why}`);
    mark("manifest_urls.json", "cases", i);
  });
});

test("timing: the time-offset estimate and PoseBuffer, as the Python SDK's (times in ms at the API)", () => {
  const F = "client_timing.json";
  const V = vector(F);
  const ms = (s: { stamps: number[]; quats_xyzw: number[][] }) => ({ timesMs: s.stamps.map((t) => t * 1000), quatsXyzw: s.quats_xyzw });
  V.offsets.forEach((c: any, i: number) => {
    if (c.error) {
      const key = /share no time span|too few poses|turns too little/.exec(c.error)![0];
      assert.throws(() => estimateTimeOffset(ms(c.ref), ms(c.est)), (e: Error) => e instanceof TimeOffsetError && e.message.includes(key), c.name);
    } else {
      const r = estimateTimeOffset(ms(c.ref), ms(c.est));
      close(r.offsetMs, c.result.offset_s * 1000, 1e-4, `${c.name}: offset`);
      close(r.residualDeg, c.result.residual_deg, 1e-6, `${c.name}: residual`);
      assert.equal(r.samples, c.result.samples, c.name);
    }
    mark(F, "offsets", i);
  });
  const pb = V.pose_buffer;
  for (const b of pb.buffers) {
    const buf = new PoseBuffer(b.offset_s * 1000, b.keep_s * 1000);
    pb.stamps.forEach((t: number, k: number) => buf.add(t * 1000, pb.poses[k]));
    for (const q of b.queries) {
      const got = buf.at(q.frame_time * 1000);
      if (q.pose === null) assert.equal(got, null, `at ${q.frame_time}`);
      else closeArr(got!, q.pose, 1e-9, `offset ${b.offset_s} at ${q.frame_time}`);
    }
  }
  mark(F, "pose_buffer", 0);
});

test("every case of the client vector files is checked here (runs last)", () => {
  assertAllChecked(OWNER);
});
