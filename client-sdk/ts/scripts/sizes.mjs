// Bundle sizes (bench/ts_bench.py): the whole browser bundle, and what an app that only discovers
// (configFromDict + createDiscoverer) or runs a session ships, tree-shaken by esbuild as a bundler
// does with the package (minified, ES2022, gzip -9). Run in an SDK folder (client-sdk/ts or a copy of
// another commit's): node scripts/sizes.mjs [sdk folder]; prints JSON.
import { build } from "esbuild";
import { resolve } from "node:path";
import { gzipSync } from "node:zlib";

const dir = resolve(process.argv[2] ?? ".");
const entries = {
  whole: 'export * from "./src/index.ts";',
  discovery_only: 'export { configFromDict, createDiscoverer } from "./src/index.ts";',
  session: 'export { configFromDict, createDiscoverer, Session } from "./src/index.ts";',
};
const out = {};
for (const [name, contents] of Object.entries(entries)) {
  const r = await build({
    stdin: { contents, resolveDir: dir, sourcefile: `${name}.ts`, loader: "ts" },
    bundle: true, minify: true, treeShaking: true, format: "esm", platform: "browser", target: ["es2022"],
    write: false, logLevel: "error", absWorkingDir: dir,
  });
  const js = r.outputFiles[0].contents;
  out[name] = { minified_bytes: js.length, gzip_bytes: gzipSync(js, { level: 9 }).length };
}
process.stdout.write(JSON.stringify(out) + "\n");
