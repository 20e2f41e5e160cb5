import { readFileSync, readdirSync } from "node:fs";
import { dirname, resolve } from "node:path";
import { fileURLToPath } from "node:url";

/** The repository's tests/vectors (this file runs from client-sdk/ts/dist/test/). */
export const VECTORS = resolve(dirname(fileURLToPath(import.meta.url)), "../../../../tests/vectors");

// eslint-disable-next-line @typescript-eslint/no-explicit-any
export function vector(name: string): any {
  return JSON.parse(readFileSync(resolve(VECTORS, name), "utf-8"));
}

export function vectorFiles(): string[] {
  return readdirSync(VECTORS).filter((f) => f.endsWith(".json")).sort();
}

/** Which cases of which vector file a test checked: the coverage test compares with the files. */
export const checked = new Map<string, Set<number>>();

export function mark(file: string, section: string, index: number): void {
  const k = `${file}#${section}`;
  if (!checked.has(k)) checked.set(k, new Set());
  checked.get(k)!.add(index);
}

export function close(a: number, b: number, tol: number, what = ""): void {
  if (!(Math.abs(a - b) <= tol)) throw new Error(`${what}: ${a} != ${b} (tolerance ${tol})`);
}

export function closeArr(a: number[], b: number[], tol: number, what = ""): void {
  if (a.length !== b.length) throw new Error(`${what}: length ${a.length} != ${b.length}`);
  a.forEach((x, i) => close(x, b[i]!, tol, `${what}[${i}]`));
}

export const hex = (s: string): Uint8Array => new Uint8Array(Buffer.from(s, "hex"));
export const bytes = (s: string): Uint8Array => new TextEncoder().encode(s);

/** Which TypeScript test file checks each vector file; files that concern other parts only are
 * listed with the reason. A vector file in neither list fails the suite. */
export const OWNERS: Record<string, string> = {
  "independent.json": "vectors.test.js",
  "geocell_names.json": "vectors.test.js",
  "query_cells.json": "vectors.test.js",
  "coverings.json": "vectors.test.js",
  "dnssd_records.json": "vectors.test.js",
  "manifest_signatures.json": "vectors.test.js",
  "pose_conversions.json": "vectors.test.js",
  "coverage_levels.json": "vectors.test.js",
  "client_levels.json": "vectors.test.js",
  "client_floors.json": "floors.test.js",
  "client_geometry.json": "client-vectors.test.js",
  "client_selector.json": "client-vectors.test.js",
  "client_stitcher.json": "client-vectors.test.js",
  "client_checks.json": "client-vectors.test.js",
  "manifest_urls.json": "client-vectors.test.js",
  "client_timing.json": "client-vectors.test.js",
  "waypoints.json": "waypoints.test.js",
  "nodeinfo_bodies.json": "bodies.test.js",
  "explorer_answers.json": "bodies.test.js",
  "scan_bodies.json": "server-bodies.test.js",
  "georegistration_bodies.json": "server-bodies.test.js",
  "health_bodies.json": "server-bodies.test.js",
  "waypoint_writes.json": "server-bodies.test.js",
};

export const NOT_CLIENT: Record<string, string> = {
  "node_requests.json": "signed node requests: the registry verifies them",
  "access_tokens.json": "access tokens: the node verifies them; a client only carries one",
};

/** Fails unless every case of every vector file this test file owns was marked. */
export function assertAllChecked(owner: string): void {
  const missing: string[] = [];
  for (const file of vectorFiles()) {
    if (!(file in OWNERS) && !(file in NOT_CLIENT)) missing.push(`${file}: no TypeScript test checks it (add it to OWNERS)`);
    if (OWNERS[file] !== owner) continue;
    const data = vector(file);
    for (const [section, value] of Object.entries(data)) {
      if (section === "description" || typeof value !== "object" || value === null) continue;
      const got = checked.get(`${file}#${section}`)?.size ?? 0;
      if (Array.isArray(value) ? got !== value.length : got === 0) {
        missing.push(`${file}#${section}: ${Array.isArray(value) ? value.length - got : 1} case(s) not checked`);
      }
    }
  }
  if (missing.length) throw new Error("vector cases the TypeScript suite skips:\n  " + missing.join("\n  "));
}
