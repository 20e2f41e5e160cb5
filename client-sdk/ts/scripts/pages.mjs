// Drive headless Chromium (Debian's /usr/bin/chromium through playwright-core) for the page tests
// and the web benchmark: one JSON command a line on stdin, one JSON answer a line on stdout
// (tests/browser.py is the other end). A fresh profile each run. Every request to a host that is
// not loopback is aborted and recorded: the tests assert there was none.
//
//   {"id": 1, "op": "open", "args": ["--use-fake-device-for-media-stream"], "viewport": [1280, 900]}
//   {"id": 2, "op": "goto", "url": "http://127.0.0.1:8080/"}
//   {"id": 3, "op": "wait", "js": "window.__openflame?.node?.ready", "timeout": 60}
//   {"id": 4, "op": "eval", "js": "() => document.title"}
//   {"id": 5, "op": "click", "selector": "#wp-add"}   (also: fill, files, mouse, drag, screenshot, logs, close)
import { mkdtempSync, rmSync } from "node:fs";
import { tmpdir } from "node:os";
import { join } from "node:path";
import { createInterface } from "node:readline";
import { chromium } from "playwright-core";

const LOCAL = new Set(["127.0.0.1", "localhost", "[::1]", "::1"]);
const BASE_ARGS = [
  "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
  "--disable-component-update", "--disable-sync", "--disable-default-apps", "--disable-domain-reliability",
  "--enable-unsafe-swiftshader",
];
let ctx = null, page = null, profile = null;
const logs = [];
const outside = [];

// A page's CSP forbids eval, and Playwright evaluates a string predicate with eval: so every
// expression becomes a function here (Playwright sends a function's source with callFunctionOn,
// which the CSP does not govern). An expression that is a function is called with ``arg``.
function asFunction(js) {
  return new Function("arg", `const v = (${js}); return typeof v === "function" ? v(arg) : v;`);
}

function record(type, text) {
  logs.push({ type, text, at: Date.now() });
}

async function open(cmd) {
  profile = mkdtempSync(join(tmpdir(), "openflame-pages-"));
  const [w, h] = cmd.viewport ?? [1280, 900];
  ctx = await chromium.launchPersistentContext(profile, {
    executablePath: process.env.OPENFLAME_CHROMIUM ?? "/usr/bin/chromium", headless: true,
    args: [...BASE_ARGS, ...(cmd.args ?? [])], viewport: { width: w, height: h },
    deviceScaleFactor: cmd.scale ?? 1, ignoreHTTPSErrors: false, permissions: cmd.permissions ?? [],
  });
  await ctx.route("**/*", (route) => {
    const u = new URL(route.request().url());
    if (u.protocol === "data:" || u.protocol === "blob:" || LOCAL.has(u.hostname)) return route.continue();
    outside.push(route.request().url());
    return route.abort("blockedbyclient");
  });
  page = ctx.pages()[0] ?? (await ctx.newPage());
  page.on("console", (m) => record(m.type(), m.text()));
  page.on("pageerror", (e) => record("pageerror", String(e)));
  page.on("requestfailed", (r) => record("requestfailed", `${r.url()}: ${r.failure()?.errorText}`));
  page.on("response", (r) => { if (r.status() >= 400) record("http", `${r.status()} ${r.request().method()} ${r.url()}`); });
  return { browser: ctx.browser()?.version() ?? null };
}

async function run(cmd) {
  const timeout = (cmd.timeout ?? 60) * 1000;
  switch (cmd.op) {
    case "open": return open(cmd);
    case "goto": {
      const t0 = Date.now();
      await page.goto(cmd.url, { waitUntil: cmd.until ?? "load", timeout });
      return { ms: Date.now() - t0 };
    }
    case "reload": await page.reload({ waitUntil: "load", timeout }); return null;
    case "wait": {
      const h = await page.waitForFunction(asFunction(cmd.js), cmd.arg ?? null, { timeout, polling: cmd.polling ?? 100 });
      return await h.jsonValue();
    }
    case "eval": return await page.evaluate(asFunction(cmd.js), cmd.arg ?? null);
    case "click": await page.click(cmd.selector, { timeout }); return null;
    case "fill": await page.fill(cmd.selector, cmd.value, { timeout }); return null;
    case "files": await page.setInputFiles(cmd.selector, cmd.path, { timeout }); return null;
    case "mouse": await page.mouse.click(cmd.x, cmd.y); return null;
    case "drag": { // press at `from`, move in `steps` mouse events to `to`, release (real mouse events)
      await page.mouse.move(cmd.from[0], cmd.from[1]);
      await page.mouse.down();
      await page.mouse.move(cmd.to[0], cmd.to[1], { steps: cmd.steps ?? 12 });
      await page.mouse.up();
      return null;
    }
    case "text": return await page.textContent(cmd.selector, { timeout });
    case "screenshot": {
      const opts = { path: cmd.path, fullPage: !!cmd.fullPage, timeout };
      if (cmd.selector) await page.locator(cmd.selector).screenshot(opts);
      else await page.screenshot(opts);
      return cmd.path;
    }
    case "box": return await page.locator(cmd.selector).boundingBox({ timeout });
    case "logs": return { console: logs.slice(), outside: outside.slice() };
    case "close": await close(); return null;
    default: throw new Error(`unknown op ${cmd.op}`);
  }
}

async function close() {
  await ctx?.close().catch(() => undefined);
  ctx = null;
  if (profile) rmSync(profile, { recursive: true, force: true });
  profile = null;
}

const rl = createInterface({ input: process.stdin });
let chain = Promise.resolve();
rl.on("line", (line) => {
  chain = chain.then(async () => {
    let cmd;
    try {
      cmd = JSON.parse(line);
    } catch (e) {
      process.stdout.write(JSON.stringify({ id: null, ok: false, error: `bad command: ${e}` }) + "\n");
      return;
    }
    try {
      const value = await run(cmd);
      process.stdout.write(JSON.stringify({ id: cmd.id, ok: true, value: value ?? null }) + "\n");
    } catch (e) {
      process.stdout.write(JSON.stringify({ id: cmd.id, ok: false, error: String(e?.stack ?? e) }) + "\n");
    }
  });
});
rl.on("close", () => { chain.then(close).then(() => process.exit(0)); });
