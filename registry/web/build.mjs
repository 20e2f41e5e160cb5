// The registry explorer into the registry's package data (openflame.registry's pages/, git-ignored;
// the registry serves it with importlib.resources): `npm run build -w registry/web` at the repository root.
import { buildPages } from "@openflame/web-common/build";

process.chdir(new URL(".", import.meta.url).pathname); // Node 18 (Debian bookworm) has no import.meta.dirname
await buildPages("../src/openflame/registry/pages", [{ key: "registry", entry: "explorer.ts", html: "index.html" }]);
