// The build of every OpenFLAME page (node page, registry explorer, AR verifier, benchmark viewer):
// each page one minified ES module, one stylesheet and its HTML in one folder, three.js, Leaflet
// and the SDK bundled in, so a page loads nothing from any other host; sizes.json gives each
// module's bytes, plain and gzipped.
import { build } from "esbuild";
import { copyFileSync, mkdirSync, readFileSync, rmSync, writeFileSync } from "node:fs";
import { basename } from "node:path";
import { gzipSync } from "node:zlib";

/**
 * Build `pages` ({ entry, html, key }: paths relative to the working directory) into `outdir`,
 * emptied first (it holds build output only). Returns { key: { js_bytes, js_gzip_bytes } }.
 */
export async function buildPages(outdir, pages) {
  rmSync(outdir, { recursive: true, force: true });
  mkdirSync(outdir, { recursive: true });
  const sizes = {};
  await Promise.all(pages.map(async (p) => {
    await build({
      entryPoints: [p.entry], bundle: true, minify: true, format: "esm", platform: "browser", target: ["es2022"],
      outdir, loader: { ".png": "dataurl", ".svg": "dataurl" }, legalComments: "linked", logLevel: "warning",
    });
    copyFileSync(p.html, `${outdir}/${basename(p.html)}`);
    const js = readFileSync(`${outdir}/${basename(p.entry).replace(/\.ts$/, "")}.js`);
    sizes[p.key] = { js_bytes: js.length, js_gzip_bytes: gzipSync(js, { level: 9 }).length };
  }));
  writeFileSync(`${outdir}/sizes.json`, JSON.stringify(sizes) + "\n");
  console.log(`web: ${Object.entries(sizes).map(([k, v]) => `${k} ${v.js_gzip_bytes} B gz`).join(", ")} (${outdir})`);
  return sizes;
}
