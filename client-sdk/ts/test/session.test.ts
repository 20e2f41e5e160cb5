/**
 * The session loop, as the Python SDK's: selection never gets stuck on a failing or departed
 * service (the failure of issue 12 replayed), events fire, and a frame goes only to the selected
 * service while it stays usable.
 */
import assert from "node:assert/strict";
import { test } from "node:test";
import { Session } from "../src/client/session.js";
import type { DiscoveredService, Discoverer } from "../src/client/discovery.js";
import type { Frame } from "../src/client/fanout.js";
import { Sim3 } from "../src/protocol/geometry.js";
import { matrixToQuat, quatToMatrix } from "../src/protocol/pose.js";
import { parseManifest } from "../src/protocol/manifest.js";
import { vector } from "./helpers.js";

function service(sid: string): DiscoveredService {
  const signed = structuredClone(vector("manifest_signatures.json").valid.signed);
  signed.service_id = sid;
  delete signed.map.geo_anchor;
  const manifest = parseManifest(signed);
  return { serviceId: sid, registry: "vps.example.org", manifest, digest: "0".repeat(64), via: "dns",
    instance: { serviceId: sid, host: "vps.cs.cmu.edu", port: 8443, manifestUrl: "https://r/m", manifestSha256: "0".repeat(64), manifestVersion: 7 } };
}

function mapsOf(ids: string[]): Map<string, Sim3> {
  let seed = 7;
  const rnd = () => ((seed = (seed * 16807) % 2147483647) / 2147483647) * 2 - 1;
  return new Map(ids.map((id) => {
    const q = [rnd(), rnd(), rnd(), rnd()];
    return [id, new Sim3(quatToMatrix(q), [rnd() * 10, rnd() * 10, rnd()], 1)];
  }));
}

test("issue 12 replayed: two scored services stop (one failing, one departed); the third is selected within 3 cycles of its first good answer", async () => {
  const ids = ["a-lab", "b-museum", "c-office"];
  const X = mapsOf(ids);
  let cycle = 0;
  const vio = (k: number): number[] => {
    const yaw = 0.2 * k, c = Math.cos(yaw), s = Math.sin(yaw);
    return [c, -s, 0, 0.7 * k, s, c, 0, 0.3 * Math.sin(k), 0, 0, 1, 0.02 * k, 0, 0, 0, 1];
  };
  let cAsked = 0, cFirstGood = 0;
  const plan = (sid: string, k: number): "good" | "bad" | "failed" | "down" => {
    if (sid === "a-lab") return k <= 6 ? "good" : "failed"; // walks out of its map
    if (sid === "b-museum") return k <= 6 ? "good" : "down"; // departs
    if (k <= 6) return "failed"; // not in view yet
    cAsked++; // then one wrong first answer (low confidence), then good ones
    if (cAsked === 2) cFirstGood = k;
    return cAsked === 1 ? "bad" : "good";
  };
  const sent: string[][] = [];
  const fetchStub = async (url: string | URL | Request, init?: RequestInit): Promise<Response> => {
    const sid = String(url).split("/")[3]!;
    const form = init!.body as FormData;
    const req = JSON.parse(String(form.get("request")));
    assert.equal(req.gps, undefined, "share_gps is off by default");
    assert.equal(req.vio_prior, undefined);
    sent[cycle - 1]!.push(sid);
    const what = plan(sid, cycle);
    if (what === "down") return new Response("gone", { status: 503 });
    if (what === "failed") return Response.json({ status: "failed", service_id: sid, message: "no pose" });
    let T = X.get(sid)!.applyPose(vio(cycle));
    if (what === "bad") T = new Sim3([1, 0, 0, 0, 1, 0, 0, 0, 1], [1.5, -1.0, 0.3]).applyPose(T);
    const R = [T[0]!, T[1]!, T[2]!, T[4]!, T[5]!, T[6]!, T[8]!, T[9]!, T[10]!];
    const [x, y, z, w] = matrixToQuat(R);
    return Response.json({
      status: "ok", service_id: sid, confidence: { value: what === "bad" ? 0.2 : 0.9, method: "inlier-calibrated" },
      pose: { frame_id: "m", camera_axes: "opencv", position: { x: T[3], y: T[7], z: T[11] }, orientation: { x, y, z, w } },
    });
  };
  const services = ids.map(service);
  const discoverer = { discover: async () => ({ services, dropped: [], partial: false, errors: [], methods: {}, namesQueried: 0, dnsSent: 0, elapsedMs: 0, notes: [] }) } as unknown as Discoverer;
  const nextFrame = async (): Promise<Frame> => ({
    image: new Uint8Array([0xff, 0xd8]), intrinsics: { model: "PINHOLE", width: 640, height: 480, params: [500, 500, 320, 240] },
    vioPose: vio(cycle), timestamp: cycle, gps: { lat: 40.44335, lon: -79.94355, accuracy_m: 5 },
  });
  const session = new Session({ discoverer, nextFrame, endpointFor: (s) => `http://x/${s.serviceId}/`, fetch: fetchStub as typeof fetch, periodMs: 0 });
  const events: string[] = [];
  for (const k of ["discovered", "selected", "trustLost", "quarantined"]) session.addEventListener(k, (e) => events.push(`${k}:${(e as CustomEvent).detail.serviceId ?? ""}`));
  const selected: (string | null)[] = [];
  for (cycle = 1; cycle <= 16; cycle++) {
    sent.push([]);
    const r = await session.step();
    selected.push(r.selected);
  }
  assert.equal(events[0], "discovered:");
  const first = selected.findIndex((s) => s !== null);
  assert.ok(first >= 0 && first <= 3, `a service is selected by cycle 3: ${selected}`);
  const keeper = selected[first]!;
  assert.ok(["a-lab", "b-museum"].includes(keeper));
  // while the selected service stays usable, the frame goes to it alone
  assert.deepEqual(sent[first + 1], [keeper]);
  // the third's first answer is wrong; from its first good answer on it has 3 cycles
  const firstGood = cFirstGood;
  assert.ok(firstGood > 0);
  const when = selected.findIndex((s, i) => i + 1 >= firstGood && s === "c-office") + 1;
  assert.ok(when >= firstGood && when <= firstGood + 2, `c-office selected at cycle ${when} (selected: ${selected})`);
  assert.ok(events.includes(`trustLost:${keeper}`) && events.includes("selected:c-office"), events.join(" "));
  assert.ok(!events.some((e) => e.startsWith("quarantined")), "an honest service with one bad answer is not quarantined");
  assert.equal(session.selector.score("c-office").leftOut, firstGood - 1, "the wrong first answer is the one left out");
});
