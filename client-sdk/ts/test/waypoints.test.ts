/** The waypoint document with landmarks (tests/vectors/waypoints.json), checked with the same
 * results as the Python reference (tests/protocol/test_waypoint_vectors.py). */
import assert from "node:assert/strict";
import { test } from "node:test";
import { Sim3 } from "../src/protocol/geometry.js";
import type { Mat3, Vec3 } from "../src/protocol/pose.js";
import { LandmarkError, landmarkPosition, parseWaypointDocument, resolveLandmark } from "../src/protocol/waypoints.js";
import { assertAllChecked, closeArr, mark, vector } from "./helpers.js";

const V = vector("waypoints.json");
const F = "waypoints.json";

test("documents parse, with their landmarks", () => {
  V.documents.forEach((c: { document: unknown; landmarks: string[] }, i: number) => {
    const doc = parseWaypointDocument(c.document);
    assert.deepEqual(doc.waypoints.filter((w) => w.kind !== null).map((w) => w.id), c.landmarks);
    // And from the JSON text, as fetched.
    assert.deepEqual(parseWaypointDocument(JSON.stringify(c.document)).waypoints.length, doc.waypoints.length);
    mark(F, "documents", i);
  });
});

test("bad documents are refused naming the fault", () => {
  V.bad_documents.forEach((c: { document: unknown; error: string }, i: number) => {
    assert.throws(() => parseWaypointDocument(c.document), (e: Error) => e.message.includes(c.error), c.error);
    mark(F, "bad_documents", i);
  });
});

test("landmarks placed in the app frame", () => {
  V.landmark_positions.forEach((c: any, i: number) => {
    const doc = parseWaypointDocument(V.documents[c.document].document);
    const T = new Sim3(c.app_from_map.R as Mat3, c.app_from_map.t as Vec3, c.app_from_map.s);
    closeArr(landmarkPosition(doc, c.landmark, T, { frameId: c.frame_id }), c.app_position, 1e-9, c.landmark);
    closeArr(landmarkPosition(doc, c.landmark, T.matrix()), c.app_position, 1e-9, c.landmark);
    const wrong = landmarkPosition(doc, c.landmark, T.inverse());
    assert.ok(Math.hypot(...wrong.map((v, k) => v - c.app_position[k])) > 1e-3);
    // Through a session: the selected service's link into the app frame.
    const session = { selected: doc.service_id, graph: { appFromMap: (sid: string) => (sid === doc.service_id ? T : null) } };
    closeArr(resolveLandmark(session, doc, c.landmark)!, c.app_position, 1e-9, c.landmark);
    assert.equal(resolveLandmark({ ...session, selected: "another" }, doc, c.landmark), null);
    assert.equal(resolveLandmark({ ...session, graph: { appFromMap: () => null } }, doc, c.landmark), null);
    mark(F, "landmark_positions", i);
  });
});

test("landmark errors", () => {
  V.landmark_errors.forEach((c: any, i: number) => {
    const doc = parseWaypointDocument(V.documents[c.document].document);
    assert.throws(() => landmarkPosition(doc, c.landmark, new Sim3(), { frameId: c.frame_id }), (e: Error) => e instanceof LandmarkError && e.message.includes(c.error));
    mark(F, "landmark_errors", i);
  });
});

test("every waypoint vector case was checked", () => {
  assertAllChecked("waypoints.test.js");
});
