// Browser bundle: one minified ES module, dist/openflame.min.js, and its gzipped size.
import { build } from "esbuild";
import { copyFileSync, mkdirSync, readFileSync, rmSync, writeFileSync } from "node:fs";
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

// The web pages the parts serve (docs/node-guide.md, docs/registry.md, docs/app-guide.md): each page
// one folder under dist/web with its HTML, one minified ES module and one stylesheet; three.js,
// Leaflet and the SDK bundled in, so a page loads nothing from any other host.
const pages = [
  { dir: "node", entry: "web/node/page.ts", html: "web/node/index.html" },
  { dir: "node", entry: "web/node/scan.ts", html: "web/node/scan.html", key: "scan" },
  { dir: "registry", entry: "web/registry/explorer.ts", html: "web/registry/index.html" },
  { dir: "ar", entry: "web/ar/ar.ts", html: "web/ar/ar.html" },
  { dir: "bench", entry: "web/bench/viewer.ts", html: "web/bench/viewer.html" },
];
rmSync("dist/web", { recursive: true, force: true });
mkdirSync("dist/web/node", { recursive: true });
const sizes = {};
await Promise.all(pages.map(async (p) => {
  const out = `dist/web/${p.dir}`;
  mkdirSync(out, { recursive: true });
  await build({
    entryPoints: [p.entry], bundle: true, minify: true, format: "esm", platform: "browser", target: ["es2022"],
    outdir: out, loader: { ".png": "dataurl", ".svg": "dataurl" }, legalComments: "linked", logLevel: "warning",
  });
  copyFileSync(p.html, `${out}/${p.html.split("/").pop()}`);
  const base = p.entry.split("/").pop().replace(/\.ts$/, "");
  const js = readFileSync(`${out}/${base}.js`);
  sizes[p.key ?? p.dir] = { js_bytes: js.length, js_gzip_bytes: gzipSync(js, { level: 9 }).length };
}));
writeFileSync("dist/web/sizes.json", JSON.stringify(sizes) + "\n");
console.log(`web: ${Object.entries(sizes).map(([k, v]) => `${k} ${v.js_gzip_bytes} B gz`).join(", ")}`);
