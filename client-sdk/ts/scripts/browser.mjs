// Open a page in headless Chromium (Debian's /usr/bin/chromium, driven by playwright-core) and
// print, as one JSON object, what the page leaves in window.__openflame_result, with every
// console message and page error. A fresh profile each run.
//
//   node scripts/browser.mjs --url http://127.0.0.1:8000/e2e.html [--spki BASE64] [--timeout 120]
//
// --spki trusts exactly one self-signed certificate (the local DoH front's), nothing else.
import { mkdtempSync, rmSync } from "node:fs";
import { tmpdir } from "node:os";
import { join } from "node:path";
import { parseArgs } from "node:util";
import { chromium } from "playwright-core";

const { values } = parseArgs({
  options: { url: { type: "string" }, spki: { type: "string" }, timeout: { type: "string", default: "120" } },
});
if (!values.url) {
  console.error("usage: browser.mjs --url URL [--spki BASE64] [--timeout S]");
  process.exit(2);
}
const args = [
  "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
  "--disable-component-update", "--disable-sync",
];
if (values.spki) args.push(`--ignore-certificate-errors-spki-list=${values.spki}`);
const profile = mkdtempSync(join(tmpdir(), "openflame-chromium-"));
const logs = [];
let ctx;
let code = 0;
try {
  // launchPersistentContext is how Playwright takes a --user-data-dir (a fresh one here);
  // headless: true passes --headless.
  ctx = await chromium.launchPersistentContext(profile, {
    executablePath: process.env.OPENFLAME_CHROMIUM ?? "/usr/bin/chromium",
    headless: true,
    args,
  });
  const page = ctx.pages()[0] ?? (await ctx.newPage());
  page.on("console", (m) => logs.push({ type: m.type(), text: m.text() }));
  page.on("pageerror", (e) => logs.push({ type: "pageerror", text: String(e) }));
  page.on("requestfailed", (r) => logs.push({ type: "requestfailed", text: `${r.url()}: ${r.failure()?.errorText}` }));
  await page.goto(values.url, { waitUntil: "load" });
  const handle = await page.waitForFunction(() => window.__openflame_result, null, { timeout: Number(values.timeout) * 1000 });
  const result = await handle.jsonValue();
  process.stdout.write(JSON.stringify({ result, console: logs, browser: ctx.browser()?.version() ?? null }) + "\n");
} catch (e) {
  process.stdout.write(JSON.stringify({ error: String(e), console: logs }) + "\n");
  code = 1;
} finally {
  await ctx?.close().catch(() => undefined);
  rmSync(profile, { recursive: true, force: true });
}
process.exit(code);
