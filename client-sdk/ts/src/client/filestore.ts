/** The rollback version store in Node: a JSON file per registry, written atomically (temp file,
 * fsync, rename, mode 0600), as openflame.client.config.FileVersionStore. A corrupt file is an
 * error, never a silent fresh start (that would drop rollback protection). */
import { mkdirSync, openSync, readFileSync, renameSync, writeSync, fsyncSync, closeSync, existsSync, unlinkSync } from "node:fs";
import { dirname, basename, join } from "node:path";
import type { VersionStore } from "../protocol/verify.js";
import { ConfigError } from "./config.js";

export class FileVersionStore implements VersionStore {
  private seen = new Map<string, [number, string]>();

  constructor(readonly path: string) {
    if (existsSync(path)) {
      try {
        const data = JSON.parse(readFileSync(path, "utf-8")) as Record<string, unknown>;
        if (typeof data !== "object" || data === null || Array.isArray(data)) throw new Error("not an object");
        for (const [k, v] of Object.entries(data)) {
          if (!Array.isArray(v) || !Number.isInteger(v[0]) || typeof v[1] !== "string") throw new Error(`entry ${k} is not [version, digest]`);
          this.seen.set(k, [v[0] as number, v[1]]);
        }
      } catch (e) {
        throw new ConfigError(`${path}: version store is corrupt (${(e as Error).message}); fix or remove it deliberately`);
      }
    }
  }

  get(serviceId: string): [number, string] | null {
    return this.seen.get(serviceId) ?? null;
  }

  put(serviceId: string, version: number, digest: string): void {
    this.seen.set(serviceId, [version, digest]);
    const dir = dirname(this.path);
    mkdirSync(dir, { recursive: true });
    const sorted = Object.fromEntries([...this.seen].sort(([a], [b]) => (a < b ? -1 : 1)));
    const tmp = join(dir, `.${basename(this.path)}.${process.pid}.${Date.now()}.tmp`);
    const fd = openSync(tmp, "w", 0o600);
    try {
      writeSync(fd, JSON.stringify(sorted));
      fsyncSync(fd);
      closeSync(fd);
      renameSync(tmp, this.path);
    } catch (e) {
      try { closeSync(fd); } catch { /* closed */ }
      if (existsSync(tmp)) unlinkSync(tmp);
      throw e;
    }
  }
}
