/** The pages' bodies (tests/vectors/nodeinfo_bodies.json, explorer_answers.json), checked with the
 * same results as the Python reference (tests/protocol/test_page_body_vectors.py). */
import assert from "node:assert/strict";
import { test } from "node:test";
import { parseExplorerConfig, parseExplorerServices } from "../src/protocol/explorer.js";
import { parseMapInfo, parseNodeInfo } from "../src/protocol/nodeinfo.js";
import { assertAllChecked, mark, vector } from "./helpers.js";

const PARSE: Record<string, (v: unknown) => unknown> = {
  node: parseNodeInfo, map: parseMapInfo, services: parseExplorerServices, config: parseExplorerConfig,
};
const FILES = ["nodeinfo_bodies.json", "explorer_answers.json"];

test("valid bodies are accepted as they are", () => {
  for (const f of FILES) {
    vector(f).valid.forEach((c: { kind: string; body: unknown }, i: number) => {
      assert.deepEqual(PARSE[c.kind]!(c.body), c.body, `${f} valid ${i}`);
      assert.deepEqual(PARSE[c.kind]!(JSON.stringify(c.body)), c.body, `${f} valid ${i} from text`);
      mark(f, "valid", i);
    });
  }
});

test("invalid bodies are refused naming the field", () => {
  for (const f of FILES) {
    vector(f).invalid.forEach((c: { kind: string; body: unknown; error: string }, i: number) => {
      assert.throws(() => PARSE[c.kind]!(c.body), (e: Error) => e.message.includes(c.error), `${f} invalid ${i}: ${c.error}`);
      mark(f, "invalid", i);
    });
  }
});

test("every field of the node's body is required", () => {
  const body = vector("nodeinfo_bodies.json").valid[0].body as Record<string, unknown>;
  for (const k of Object.keys(body)) {
    const { [k]: _, ...rest } = body;
    assert.throws(() => parseNodeInfo(rest), (e: Error) => e.message.includes(k), k);
  }
});

test("every body vector was checked", () => assertAllChecked("bodies.test.js"));
