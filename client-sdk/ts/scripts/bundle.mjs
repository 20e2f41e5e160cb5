// Browser bundle: one minified ES module, dist/openflame.min.js, and its gzipped size.
import { build } from "esbuild";
import { readFileSync, rmSync, writeFileSync } from "node:fs";
import { buildPages } from "@openflame/web-common/build";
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
// The emulated WebXR device of tests/client/test_webxr_iwer.py (iwer): a test asset, not the SDK.
await build({
  entryPoints: ["browser/xr-harness.js"], bundle: true, minify: true, format: "esm", platform: "browser",
  target: ["es2022"], outfile: "dist/xr-harness.min.js", logLevel: "warning",
});
const raw = readFileSync("dist/openflame.min.js");
const gz = gzipSync(raw, { level: 9 }).length;
writeFileSync("dist/bundle-size.json", JSON.stringify({ minified_bytes: raw.length, gzip_bytes: gz }) + "\n");
console.log(`bundle: dist/openflame.min.js ${raw.length} bytes minified, ${gz} bytes gzipped`);

// The SDK's example pages (the AR verifier, docs/app-guide.md; the benchmark viewer, bench/web_bench.py),
// built as the parts' pages are (client-sdk/web-common/build.mjs) into dist/web/<page>/.
rmSync("dist/web", { recursive: true, force: true });
await buildPages("dist/web/ar", [{ key: "ar", entry: "web/ar/ar.ts", html: "web/ar/ar.html" }]);
await buildPages("dist/web/bench", [{ key: "bench", entry: "web/bench/viewer.ts", html: "web/bench/viewer.html" }]);
