/**
 * DNS-SD record shapes and parsing (docs/protocol.md §6), as openflame.protocol.dnssd.
 * Every error names the record and the field.
 */
import { sha256Sync, utf8 } from "./bytes.js";
import { RecordError } from "./errors.js";
import * as geocell from "./geocell.js";

export const SERVICE_TYPE = "_openflame._tcp";
export const CELL_TTL = 60;
export const INSTANCE_TTL = 300;
export const NEGATIVE_TTL = 60;
/** The TXT version a registry of this protocol version publishes at sharded instance names. */
export const TXT_VERSION = "2";
/** The TXT version of version-1 instance names (`<id>._openflame._tcp.<apex>`). */
export const LEGACY_TXT_VERSION = "1";
/** What a client of this version accepts. */
export const ACCEPTED_TXT_VERSIONS: readonly string[] = ["1", "2"];
/** Geohash characters in an instance's shard: 2 gives 1 024 shards. */
export const SHARD_CHARS = 2;
/** Endpoint hosts: the manifest's DomainName (lower case, two labels or more, no IP literals). */
export const HOST_RE = /^(?=.{1,253}$)([a-z0-9]([a-z0-9-]{0,61}[a-z0-9])?\.)+[a-z]([a-z0-9-]{0,61}[a-z0-9])?$/;
export const SERVICE_ID_RE = /^[a-z0-9](?:[a-z0-9-]{0,61}[a-z0-9])?$/;
const SHA256_RE = /^[0-9a-f]{64}$/;

export interface ServiceInstance {
  serviceId: string;
  host: string;
  port: number;
  manifestUrl: string;
  manifestSha256: string;
  manifestVersion: number | null;
  /** The TXT level hint (protocol 1.3, docs/protocol.md §6.1); absent in older records. */
  levelHint?: LevelHint | null;
}

/** What DNS says of a service's levels: the altitude band of all its levels (rounded outward to
 * 0.1 m) and its ordinal span with its building id. A superset of the signed levels. */
export interface LevelHint {
  minM: number | null;
  maxM: number | null;
  datum: string;
  building: string | null;
  ordinalLo: number | null;
  ordinalHi: number | null;
}

const ALT_HINT_RE = /^(-?[0-9]{1,6}(?:\.[0-9]{1,3})?):(-?[0-9]{1,6}(?:\.[0-9]{1,3})?)(?::(egm96-geoid|wgs84-ellipsoid))?$/;
const LVL_HINT_RE = /^(-?[0-9]{1,4}):(-?[0-9]{1,4})@([A-Za-z0-9._:-]{1,64})$/;

/** The hint of parsed TXT pairs, null when there is none; a malformed part is ignored (it never drops a service). */
export function levelHintFromTxt(pairs: Record<string, string>): LevelHint | null {
  const h: LevelHint = { minM: null, maxM: null, datum: "wgs84-ellipsoid", building: null, ordinalLo: null, ordinalHi: null };
  let any = false;
  const a = ALT_HINT_RE.exec(pairs["alt"] ?? "");
  if (a && Number(a[1]) <= Number(a[2])) {
    Object.assign(h, { minM: Number(a[1]), maxM: Number(a[2]), datum: a[3] ?? "wgs84-ellipsoid" });
    any = true;
  }
  const l = LVL_HINT_RE.exec(pairs["lvl"] ?? "");
  if (l && Number(l[1]) <= Number(l[2])) {
    Object.assign(h, { ordinalLo: Number(l[1]), ordinalHi: Number(l[2]), building: l[3]! });
    any = true;
  }
  return any ? h : null;
}

/** The hint's TXT strings, as openflame.protocol.dnssd.LevelHint.txt_strings writes them. */
export function levelHintStrings(h: LevelHint): string[] {
  const out: string[] = [];
  if (h.minM !== null && h.maxM !== null) out.push(`alt=${h.minM.toFixed(1)}:${h.maxM.toFixed(1)}${h.datum === "wgs84-ellipsoid" ? "" : `:${h.datum}`}`);
  if (h.building !== null && h.ordinalLo !== null && h.ordinalHi !== null) out.push(`lvl=${h.ordinalLo}:${h.ordinalHi}@${h.building}`);
  return out;
}

export function validateServiceId(serviceId: unknown): string {
  if (typeof serviceId !== "string" || !SERVICE_ID_RE.test(serviceId)) {
    throw new RecordError(
      `service id ${JSON.stringify(serviceId)} must be one DNS label: 1-63 of [a-z0-9-], not starting or ending with '-'`,
    );
  }
  return serviceId;
}

export function browseName(cell: string, apex: string): string {
  return `${SERVICE_TYPE}.${geocell.cellToName(cell, apex)}`;
}

/**
 * The shard a registry puts a service's instance under: the first `chars` characters, in the
 * geohash alphabet, of SHA-256 of the service id (`"<id>/<attempt>"` for a later attempt).
 */
export function instanceShard(serviceId: string, chars = SHARD_CHARS, attempt = 0): string {
  if (!Number.isInteger(chars) || chars < 1 || chars > 4) throw new RecordError(`shard length ${chars} is outside 1..4`);
  const sid = validateServiceId(serviceId);
  const d = sha256Sync(utf8(attempt === 0 ? sid : `${sid}/${attempt}`));
  const n = ((d[0]! << 24) | (d[1]! << 16) | (d[2]! << 8) | d[3]!) >>> 0;
  let out = "";
  for (let i = 0; i < chars; i++) out += geocell.ALPHABET[Math.floor(n / 2 ** (27 - 5 * i)) & 31];
  return out;
}

/** The name of a service's SRV and TXT records (version 2: under its shard, by default instanceShard). */
export function instanceName(serviceId: string, apex: string, shard?: string): string {
  const s = shard ?? instanceShard(serviceId);
  const name = `${validateServiceId(serviceId)}.${SERVICE_TYPE}.${geocell.cellToName(s, apex)}`;
  if (name.length > 253) throw new RecordError(`instance name '${name.slice(0, 40)}'... is longer than 253 characters`);
  return name;
}

/** The version-1 name of a service's SRV and TXT records: directly under the apex. */
export function legacyInstanceName(serviceId: string, apex: string): string {
  return `${validateServiceId(serviceId)}.${SERVICE_TYPE}.${geocell.validateApex(apex)}`;
}

/**
 * [service id, shard] of an instance name of either version (shard null: version 1). A PTR target
 * must lie under the pinned apex, as `<id>._openflame._tcp.<apex>` or
 * `<id>._openflame._tcp.<shard name>.<apex>`; anything else is a RecordError.
 */
export function parseInstanceName(name: string, apex: string): [string, string | null] {
  let a: string;
  try {
    a = geocell.validateApex(apex);
  } catch (e) {
    throw new RecordError((e as Error).message);
  }
  if (typeof name !== "string") throw new RecordError(`PTR target ${JSON.stringify(name)} is not a name`);
  name = name.trim().replace(/\.+$/, "").toLowerCase();
  const shown = JSON.stringify(name.slice(0, 80));
  if (!name.endsWith("." + a)) throw new RecordError(`PTR target ${shown} is not an instance under '${a}'`);
  const labels = name.slice(0, -a.length - 1).split(".");
  if (labels.length < 3 || `${labels[1]}.${labels[2]}` !== SERVICE_TYPE) {
    throw new RecordError(`PTR target ${shown} is not an instance <id>.${SERVICE_TYPE}[.<shard>].${a}`);
  }
  const sid = validateServiceId(labels[0]);
  if (labels.length === 3) return [sid, null];
  const shard = labels.slice(3);
  if (shard.length > geocell.MAX_PRECISION || shard.some((x) => x.length !== 1 || !geocell.ALPHABET.includes(x))) {
    throw new RecordError(`PTR target ${shown}: the shard below ${SERVICE_TYPE} is not a geohash prefix`);
  }
  return [sid, shard.reverse().join("")];
}

/** The service id of an instance name of either version; see parseInstanceName. */
export function serviceIdFromInstance(name: string, apex: string): string {
  return parseInstanceName(name, apex)[0];
}

/** An endpoint host, checked against HOST_RE (what an SRV target can carry); without a final dot. */
export function checkHost(host: unknown): string {
  if (typeof host !== "string") throw new RecordError(`host ${JSON.stringify(host)} is not a string`);
  const h = host.endsWith(".") ? host.slice(0, -1) : host;
  if (!HOST_RE.test(h)) {
    throw new RecordError(
      `host '${host.slice(0, 80)}' must be a fully qualified DNS name of lower-case letters, digits, hyphens and dots`,
    );
  }
  return h;
}

export function checkUrl(url: string, what = "manifest url"): URL {
  let u: URL | null = null;
  try {
    u = new URL(url);
  } catch {
    u = null;
  }
  if (!u || (u.protocol !== "https:" && u.protocol !== "http:") || !u.host || !/^https?:\/\/[^/?#]/i.test(url)) {
    throw new RecordError(`${what} '${url}' must be an absolute http(s) URL`);
  }
  return u;
}

export function makeInstance(
  serviceId: string, host: string, port: number, manifestUrl: string, manifestSha256: string,
  manifestVersion: number | null = null, levelHint: LevelHint | null = null,
): ServiceInstance {
  validateServiceId(serviceId);
  checkHost(host);
  if (!Number.isInteger(port) || port < 1 || port > 65535) throw new RecordError(`port ${port} is outside 1..65535`);
  checkUrl(manifestUrl);
  if (!SHA256_RE.test(manifestSha256)) throw new RecordError("manifest sha256 must be 64 lower-case hex characters");
  return levelHint ? { serviceId, host, port, manifestUrl, manifestSha256, manifestVersion, levelHint } : { serviceId, host, port, manifestUrl, manifestSha256, manifestVersion };
}

export function srvText(inst: ServiceInstance): string {
  return `0 0 ${inst.port} ${inst.host.replace(/\.$/, "")}.`;
}

export function txtStrings(inst: ServiceInstance, txtvers = TXT_VERSION): string[] {
  const out = [`txtvers=${txtvers}`, `url=${inst.manifestUrl}`, `sha256=${inst.manifestSha256}`];
  if (inst.manifestVersion !== null) out.push(`ver=${inst.manifestVersion}`);
  if (inst.levelHint && txtvers !== LEGACY_TXT_VERSION) out.push(...levelHintStrings(inst.levelHint));
  for (const s of out) {
    if (new TextEncoder().encode(s).length > 255) throw new RecordError(`TXT string '${s.slice(0, 40)}'... is longer than 255 bytes`);
  }
  return out;
}

/** The TXT rdata in zone-file presentation form (quotes and backslashes escaped). */
export function txtText(inst: ServiceInstance, txtvers = TXT_VERSION): string {
  return txtStrings(inst, txtvers).map((s) => `"${txtEscape(s)}"`).join(" ");
}

function txtEscape(s: string): string {
  if (/^[ !#-\[\]-~]*$/.test(s)) return s;
  let out = "";
  for (const b of utf8(s)) {
    if (b === 0x22 || b === 0x5c) out += "\\" + String.fromCharCode(b);
    else if (b >= 0x20 && b < 0x7f) out += String.fromCharCode(b);
    else out += "\\" + String(b).padStart(3, "0");
  }
  return out;
}

export interface DnsRecord {
  name: string;
  ttl: number;
  type: "PTR" | "SRV" | "TXT";
  rdata: string;
}

/**
 * Every record a service contributes (as openflame.protocol.dnssd.records_for_service): the
 * instance under `shard` (default instanceShard); with `legacy` the version-1 records too.
 */
export function recordsForService(inst: ServiceInstance, cells: readonly string[], apex: string, shard?: string, legacy = false): DnsRecord[] {
  const name = instanceName(inst.serviceId, apex, shard);
  const names = cells.map((c) => browseName(c, apex));
  const out: DnsRecord[] = names.map((n) => ({ name: n, ttl: CELL_TTL, type: "PTR", rdata: name + "." }));
  out.push({ name, ttl: INSTANCE_TTL, type: "SRV", rdata: srvText(inst) });
  out.push({ name, ttl: INSTANCE_TTL, type: "TXT", rdata: txtText(inst) });
  if (legacy) {
    const old = legacyInstanceName(inst.serviceId, apex);
    for (const n of names) out.push({ name: n, ttl: CELL_TTL, type: "PTR", rdata: old + "." });
    out.push({ name: old, ttl: INSTANCE_TTL, type: "SRV", rdata: srvText(inst) });
    out.push({ name: old, ttl: INSTANCE_TTL, type: "TXT", rdata: txtText(inst, LEGACY_TXT_VERSION) });
  }
  return out;
}

export interface SrvData {
  priority: number;
  weight: number;
  port: number;
  target: string;
}

/** (host, port) of an SRV record, from its parsed fields or its zone-file text. */
export function parseSrv(rdata: SrvData | string): [string, number] {
  let srv: SrvData;
  if (typeof rdata === "string") {
    const m = /^\s*(\d+)\s+(\d+)\s+(\d+)\s+(\S+)\s*$/.exec(rdata);
    if (!m) throw new RecordError(`SRV '${rdata}' does not parse`);
    srv = { priority: +m[1]!, weight: +m[2]!, port: +m[3]!, target: m[4]! };
    if (srv.port > 65535 || srv.priority > 65535 || srv.weight > 65535) throw new RecordError(`SRV '${rdata}' does not parse`);
  } else {
    srv = rdata;
  }
  const host = srv.target.replace(/\.$/, "");
  if (host === "" || srv.port === 0) {
    throw new RecordError("SRV says the service is not available here (target '.' or port 0)");
  }
  return [checkHost(host.toLowerCase()), srv.port];
}

/** The key/value pairs of an OpenFLAME TXT record, checked (RFC 6763 §6.4 rules). */
export function parseTxt(strings: (Uint8Array | string)[]): Record<string, string> {
  const pairs = new Map<string, string>();
  const dec = new TextDecoder("utf-8", { fatal: true });
  for (let raw of strings) {
    if (typeof raw !== "string") {
      try {
        raw = dec.decode(raw);
      } catch {
        throw new RecordError("TXT string is not UTF-8");
      }
    }
    const i = raw.indexOf("=");
    const key = (i < 0 ? raw : raw.slice(0, i)).toLowerCase();
    if (!key || pairs.has(key)) continue;
    pairs.set(key, i < 0 ? "" : raw.slice(i + 1));
  }
  const txtvers = pairs.get("txtvers");
  if (txtvers === undefined) throw new RecordError("TXT lacks 'txtvers'");
  if (!ACCEPTED_TXT_VERSIONS.includes(txtvers)) {
    throw new RecordError(`TXT txtvers='${txtvers.slice(0, 20)}' is not supported (want one of ${ACCEPTED_TXT_VERSIONS.join(", ")})`);
  }
  for (const key of ["url", "sha256"]) {
    if (!pairs.get(key)) throw new RecordError(`TXT lacks '${key}'`);
  }
  checkUrl(pairs.get("url")!);
  const digest = pairs.get("sha256")!.toLowerCase();
  if (!SHA256_RE.test(digest)) throw new RecordError("TXT sha256 is not 64 hex characters");
  pairs.set("sha256", digest);
  const ver = pairs.get("ver");
  if (ver !== undefined && !/^[0-9]+$/.test(ver)) throw new RecordError(`TXT ver='${ver}' is not a non-negative integer`);
  return Object.fromEntries(pairs);
}

export function parseInstance(serviceId: string, srv: SrvData | string, txt: (Uint8Array | string)[]): ServiceInstance {
  const [host, port] = parseSrv(srv);
  const pairs = parseTxt(txt);
  const ver = pairs["ver"] !== undefined ? Number(pairs["ver"]) : null;
  return makeInstance(serviceId, host, port, pairs["url"]!, pairs["sha256"]!, ver, levelHintFromTxt(pairs));
}
