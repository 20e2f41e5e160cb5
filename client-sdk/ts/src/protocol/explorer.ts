/**
 * What a registry's explorer page reads (docs/protocol.md §19), as openflame.protocol.explorer:
 * ``GET /v1/explorer/services`` (every live service with its coverage and published cells) and
 * ``GET /v1/explorer/config`` (the tile source), validated field by field (unknown fields refused,
 * every field present). ``coverage``, ``building`` and ``levels`` are the service spec's, carried
 * as registered: checked to be objects (a list of them), typed as the page reads them.
 */
import type { BuildingRef, LevelRef, PolygonGeometry, TileSource } from "./nodeinfo.js";
import { nullable, parseTileSource, record } from "./nodeinfo.js";
import { bool, int, join, list, num, obj, req, str } from "./validate.js";

export interface ExplorerConfig { tiles: TileSource }

export interface ExplorerService {
  service_id: string;
  name: string;
  organization: { slug: string; name: string; domain: string | null };
  coverage: { geometry: PolygonGeometry } | null;
  building: BuildingRef | null;
  levels: LevelRef[] | null;
  precision: number;
  cells: string[];
  version: number;
  manifest_url: string;
  manifest_sha256: string;
  lease_expires_at: number;
  host: string;
  port: number;
}

export interface ExplorerServices {
  apex: string;
  precision: number;
  truncated: boolean;
  services: ExplorerService[];
}

const SHA256_RE = /^[0-9a-f]{64}$/;
const s = (v: unknown, l: string): string => str(v, l);

function service(v: unknown, loc: string): ExplorerService {
  const o = obj(v, loc, ["service_id", "name", "organization", "coverage", "building", "levels", "precision", "cells",
    "version", "manifest_url", "manifest_sha256", "lease_expires_at", "host", "port"]);
  const f = (k: string) => join(loc, k);
  const ol = f("organization");
  const org = obj(req(o, "organization", loc), ol, ["slug", "name", "domain"]);
  return {
    service_id: s(req(o, "service_id", loc), f("service_id")),
    name: s(req(o, "name", loc), f("name")),
    organization: { slug: s(req(org, "slug", ol), join(ol, "slug")), name: s(req(org, "name", ol), join(ol, "name")), domain: nullable(org, "domain", ol, s) },
    coverage: nullable(o, "coverage", loc, record) as ExplorerService["coverage"],
    building: nullable(o, "building", loc, record) as BuildingRef | null,
    levels: nullable(o, "levels", loc, (x, l) => list(x, l, record)) as LevelRef[] | null,
    precision: int(req(o, "precision", loc), f("precision"), { ge: 1 }),
    cells: list(req(o, "cells", loc), f("cells"), s),
    version: int(req(o, "version", loc), f("version"), { ge: 1 }),
    manifest_url: s(req(o, "manifest_url", loc), f("manifest_url")),
    manifest_sha256: str(req(o, "manifest_sha256", loc), f("manifest_sha256"), { pattern: SHA256_RE }),
    lease_expires_at: num(req(o, "lease_expires_at", loc), f("lease_expires_at")),
    host: s(req(o, "host", loc), f("host")),
    port: int(req(o, "port", loc), f("port"), { ge: 1, le: 65535 }),
  };
}

/** ``GET /v1/explorer/services`` as the page reads it; a ``ValidationError`` names the field at fault. */
export function parseExplorerServices(v: unknown): ExplorerServices {
  const o = obj(typeof v === "string" ? JSON.parse(v) : v, "", ["apex", "precision", "truncated", "services"]);
  return {
    apex: s(req(o, "apex", ""), "apex"),
    precision: int(req(o, "precision", ""), "precision", { ge: 1 }),
    truncated: bool(req(o, "truncated", ""), "truncated"),
    services: list(req(o, "services", ""), "services", service),
  };
}

/** ``GET /v1/explorer/config``. */
export function parseExplorerConfig(v: unknown): ExplorerConfig {
  const o = obj(typeof v === "string" ? JSON.parse(v) : v, "", ["tiles"]);
  return { tiles: parseTileSource(req(o, "tiles", ""), "tiles") };
}
