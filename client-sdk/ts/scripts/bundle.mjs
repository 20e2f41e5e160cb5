// Browser bundle: one minified ES module, dist/openflame.min.js, and its gzipped size.
import { build } from "esbuild";
import { readFileSync, writeFileSync } from "node:fs";
import { gzipSync } from "node:zlib";

await build({
  entryPoints: ["src/index.ts"],
  bundle: true,
  minify: true,
  format: "esm",
  platform: "browser",
  target: ["es2022"],
  outfile: "dist/openflame.min.js",
  legalComments: "eof",
  logLevel: "warning",
});
// The benchmark's browser side (bench/ts_bench.py): not part of the SDK, not counted in its size.
await build({
  entryPoints: ["bench/core.ts"], bundle: true, minify: true, format: "esm", platform: "browser",
  target: ["es2022"], outfile: "dist/bench.min.js", logLevel: "warning",
});
const raw = readFileSync("dist/openflame.min.js");
const gz = gzipSync(raw, { level: 9 }).length;
writeFileSync("dist/bundle-size.json", JSON.stringify({ minified_bytes: raw.length, gzip_bytes: gz }) + "\n");
console.log(`bundle: dist/openflame.min.js ${raw.length} bytes minified, ${gz} bytes gzipped`);
