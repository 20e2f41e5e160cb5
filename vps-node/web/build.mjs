// The node's pages into its package data (openflame.node's pages/, git-ignored; the node serves them
// with importlib.resources): `npm run build -w vps-node/web` at the repository root.
import { buildPages } from "@openflame/web-common/build";

process.chdir(new URL(".", import.meta.url).pathname); // Node 18 (Debian bookworm) has no import.meta.dirname
await buildPages("../src/openflame/node/pages", [
  { key: "node", entry: "page.ts", html: "index.html" },
  { key: "scan", entry: "scan.ts", html: "scan.html" },
]);
