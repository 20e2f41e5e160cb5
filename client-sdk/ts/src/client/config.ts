/**
 * Client configuration (docs/protocol.md §12), as openflame.client.config, with the resolver as
 * DoH endpoints (a browser cannot send UDP)::
 *
 *   {"registries": [{"apex": "vps.example.org", "keys": {<key set>}, "precision": 7,
 *                    "max_query_cells": 256, "url": "https://registry.example.org",
 *                    "discovery_url": "https://registry.example.org/v1/discover"}],
 *    "resolver": {"doh": ["https://dns.example.org/dns-query"], "timeout_s": 2.0}}
 */
import * as covering from "../protocol/covering.js";
import * as geocell from "../protocol/geocell.js";
import { keySetFromDict } from "../protocol/keys.js";
import { MemoryVersionStore, type VersionStore } from "../protocol/verify.js";
import { Discoverer, registryBaseUrl, type RegistryPin } from "./discovery.js";
import { DohClient, type ResolverConfig } from "./doh.js";
import type { FetchLike } from "./http.js";

export class ConfigError extends Error {
  override name = "ConfigError";
}

export interface ClientConfig {
  registries: RegistryPin[];
  resolver: ResolverConfig;
}

export async function configFromDict(raw: unknown): Promise<ClientConfig> {
  if (typeof raw !== "object" || raw === null || !Array.isArray((raw as Record<string, unknown>)["registries"]) || !(raw as { registries: unknown[] }).registries.length) {
    throw new ConfigError("config needs 'registries': a non-empty list");
  }
  const o = raw as Record<string, unknown>;
  const pins: RegistryPin[] = [];
  for (const [i, r] of (o["registries"] as unknown[]).entries()) {
    const where = `registries[${i}]`;
    if (typeof r !== "object" || r === null || Array.isArray(r)) throw new ConfigError(`${where} must be an object`);
    const x = r as Record<string, unknown>;
    let apex: string;
    try {
      apex = geocell.validateApex(String(x["apex"] ?? ""));
    } catch (e) {
      throw new ConfigError(`${where}.apex: ${(e as Error).message}`);
    }
    let keys;
    try {
      keys = await keySetFromDict(x["keys"]);
    } catch (e) {
      throw new ConfigError(`${where}.keys: ${(e as Error).message}`);
    }
    const p = x["precision"] ?? covering.DEFAULT_PRECISION, m = x["max_query_cells"] ?? covering.DEFAULT_MAX_QUERY_CELLS;
    if (typeof p !== "number" || !Number.isInteger(p) || p < 1 || p > geocell.MAX_PRECISION) throw new ConfigError(`${where}.precision must be an integer 1..${geocell.MAX_PRECISION}`);
    if (typeof m !== "number" || !Number.isInteger(m) || m < 1) throw new ConfigError(`${where}.max_query_cells must be a positive integer`);
    const urls: Record<string, string | null> = {};
    for (const name of ["discovery_url", "url"]) {
      const u = x[name] ?? null;
      if (u !== null && (typeof u !== "string" || !/^https?:\/\//.test(u))) throw new ConfigError(`${where}.${name} must be an http(s) URL`);
      urls[name] = u as string | null;
    }
    const pin: RegistryPin = { apex, keys, precision: p, maxQueryCells: m, discoveryUrl: urls["discovery_url"]!, url: urls["url"]! };
    if (registryBaseUrl(pin) === null) {
      throw new ConfigError(`${where}.url: the registry's public base URL is needed (manifests are fetched only from under it)`);
    }
    pins.push(pin);
  }
  const res = (o["resolver"] ?? {}) as Record<string, unknown>;
  if (typeof res !== "object" || Array.isArray(res)) throw new ConfigError("resolver must be an object");
  const doh = res["doh"] ?? [];
  if (!Array.isArray(doh) || !doh.every((u) => typeof u === "string" && /^https?:\/\//.test(u))) {
    throw new ConfigError("resolver.doh must be a list of http(s) DoH endpoint URLs");
  }
  const timeout = res["timeout_s"] ?? 2.0;
  if (typeof timeout !== "number" || !(timeout > 0)) throw new ConfigError("resolver.timeout_s must be a positive number");
  const method = res["method"] ?? "GET";
  if (method !== "GET" && method !== "POST") throw new ConfigError("resolver.method must be GET or POST");
  return { registries: pins, resolver: { doh: doh as string[], timeoutMs: timeout * 1000, method } };
}

/** The discoverer of a configuration; ``versionStore`` gives each registry's rollback store. */
export function createDiscoverer(cfg: ClientConfig, o: { versionStore?: (apex: string) => VersionStore; fetch?: FetchLike; clock?: () => Date } = {}): Discoverer {
  if (!cfg.resolver.doh.length && !cfg.registries.some((r) => r.discoveryUrl)) {
    throw new ConfigError("config needs resolver.doh or a registry discovery_url");
  }
  const dns = new DohClient(cfg.resolver.doh.length ? cfg.resolver : { doh: ["http://127.0.0.1:0/unconfigured"] }, undefined, o.fetch);
  return new Discoverer({
    registries: cfg.registries, dns, versionStore: o.versionStore ?? (() => new MemoryVersionStore()),
    ...(o.fetch ? { fetch: o.fetch } : {}), ...(o.clock ? { clock: o.clock } : {}),
  });
}
