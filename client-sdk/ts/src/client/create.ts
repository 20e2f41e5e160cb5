/** The common case in one call: a configuration (the JSON of docs/app-guide.md) to a session. */
import type { VersionStore } from "../protocol/verify.js";
import { configFromDict, createDiscoverer } from "./config.js";
import type { FetchLike } from "./http.js";
import { Session, type SessionOptions } from "./session.js";

export interface CreateSessionOptions extends Omit<SessionOptions, "discoverer"> {
  /** Each registry's rollback store (default: in memory; IndexedDbVersionStore in a browser,
   * FileVersionStore in Node keep it across runs). */
  versionStore?: (apex: string) => VersionStore;
  fetch?: FetchLike;
  clock?: () => Date;
}

/**
 * A session for a client configuration (parsed and checked by ``configFromDict``: a ConfigError
 * names the field). Then ``session.localize(frame)`` per camera frame, or ``session.run()`` with
 * ``nextFrame``.
 */
export async function createSession(config: unknown, o: CreateSessionOptions = {}): Promise<Session> {
  const cfg = await configFromDict(config);
  const { versionStore, fetch, clock, ...rest } = o;
  const discoverer = createDiscoverer(cfg, {
    ...(versionStore ? { versionStore } : {}), ...(fetch ? { fetch } : {}), ...(clock ? { clock } : {}),
  });
  return new Session({ ...rest, discoverer, ...(fetch ? { fetch } : {}) });
}
