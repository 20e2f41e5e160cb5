/** The servers' other bodies (tests/vectors/scan_bodies.json, georegistration_bodies.json,
 * health_bodies.json, waypoint_writes.json), checked with the same results as the Python reference
 * (tests/protocol/test_server_body_vectors.py). */
import assert from "node:assert/strict";
import { test } from "node:test";
import { parseGeoRegistration, parseGeoRegistrationIn } from "../src/protocol/georegistration.js";
import { parseNodeHealth, parseRegistryHealth } from "../src/protocol/health.js";
import { parseFrameStored, parseGpsStored, parseScanFrame, parseScanGps, parseScanJob, parseScanStatus } from "../src/protocol/scans.js";
import { parseWaypointDeleted, parseWaypointWritten } from "../src/protocol/waypoints.js";
import { assertAllChecked, mark, vector } from "./helpers.js";

const PARSE: Record<string, Record<string, (v: unknown) => unknown>> = {
  "scan_bodies.json": { frame: parseScanFrame, gps: parseScanGps, status: parseScanStatus, job: parseScanJob,
    stored: parseFrameStored, gps_stored: parseGpsStored },
  "georegistration_bodies.json": { request: parseGeoRegistrationIn, answer: parseGeoRegistration },
  "health_bodies.json": { node: parseNodeHealth, registry: parseRegistryHealth },
  "waypoint_writes.json": { written: parseWaypointWritten, deleted: parseWaypointDeleted },
};

/** What a reader gets: waypoints.ts gives a plain waypoint ``kind: null`` (the node leaves it out). */
function expected(f: string, kind: string, body: unknown): unknown {
  if (f !== "waypoint_writes.json" || kind !== "written") return body;
  const b = body as { waypoint: Record<string, unknown> };
  return { ...b, waypoint: { kind: null, ...b.waypoint } };
}

test("valid bodies are accepted as they are (keys left out stay out)", () => {
  for (const [f, parse] of Object.entries(PARSE)) {
    vector(f).valid.forEach((c: { kind: string; body: unknown }, i: number) => {
      assert.deepEqual(parse[c.kind]!(c.body), expected(f, c.kind, c.body), `${f} valid ${i}`);
      assert.deepEqual(parse[c.kind]!(JSON.stringify(c.body)), expected(f, c.kind, c.body), `${f} valid ${i} from text`);
      mark(f, "valid", i);
    });
  }
});

test("invalid bodies are refused naming the field", () => {
  for (const [f, parse] of Object.entries(PARSE)) {
    vector(f).invalid.forEach((c: { kind: string; body: unknown; error: string }, i: number) => {
      assert.throws(() => parse[c.kind]!(c.body), (e: Error) => e.message.includes(c.error), `${f} invalid ${i}: ${c.error}`);
      mark(f, "invalid", i);
    });
  }
});

test("NaN and Infinity in the text are refused (JSON has neither)", () => {
  for (const [f, parse] of Object.entries(PARSE)) {
    vector(f).invalid_text.forEach((c: { kind: string; text: string }, i: number) => {
      assert.throws(() => parse[c.kind]!(c.text), SyntaxError, `${f} invalid_text ${i}`);
      mark(f, "invalid_text", i);
    });
  }
});

test("every field of an answer is required", () => {
  const cases: [string, string][] = [["health_bodies.json", "node"], ["health_bodies.json", "registry"],
    ["scan_bodies.json", "status"], ["georegistration_bodies.json", "answer"], ["waypoint_writes.json", "written"],
    ["waypoint_writes.json", "deleted"]];
  for (const [f, kind] of cases) {
    const body = vector(f).valid.find((c: { kind: string }) => c.kind === kind).body as Record<string, unknown>;
    for (const k of Object.keys(body)) {
      const { [k]: _, ...rest } = body;
      assert.throws(() => PARSE[f]![kind]!(rest), (e: Error) => e.message.includes(k), `${f} ${kind} ${k}`);
    }
  }
});

test("a non-finite number handed over as an object is refused where the Python model refuses it", () => {
  const frame = vector("scan_bodies.json").valid[0].body as Record<string, unknown>;
  assert.throws(() => parseScanFrame({ ...frame, t: Number.NaN }), /t: Input should be a finite number/);
  const answer = vector("georegistration_bodies.json").valid.find((c: { kind: string }) => c.kind === "answer").body;
  const nanAnchor = { ...answer.anchor, position: { ...answer.anchor.position, h: Number.NaN } };
  assert.throws(() => parseGeoRegistration({ ...answer, anchor: nanAnchor }), /not finite/);
});

test("every server body vector was checked", () => assertAllChecked("server-bodies.test.js"));
