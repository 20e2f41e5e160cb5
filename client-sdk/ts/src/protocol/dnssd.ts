/**
 * DNS-SD record shapes and parsing (docs/protocol.md §6), as openflame.protocol.dnssd.
 * Every error names the record and the field.
 */
import { RecordError } from "./errors.js";
import * as geocell from "./geocell.js";

export const SERVICE_TYPE = "_openflame._tcp";
export const CELL_TTL = 60;
export const INSTANCE_TTL = 300;
export const NEGATIVE_TTL = 60;
export const TXT_VERSION = "1";
export const SERVICE_ID_RE = /^[a-z0-9](?:[a-z0-9-]{0,61}[a-z0-9])?$/;
const SHA256_RE = /^[0-9a-f]{64}$/;

export interface ServiceInstance {
  serviceId: string;
  host: string;
  port: number;
  manifestUrl: string;
  manifestSha256: string;
  manifestVersion: number | null;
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

export function instanceName(serviceId: string, apex: string): string {
  return `${validateServiceId(serviceId)}.${SERVICE_TYPE}.${geocell.validateApex(apex)}`;
}

export function serviceIdFromInstance(name: string, apex: string): string {
  name = name.trim().replace(/\.+$/, "").toLowerCase();
  const suffix = `.${SERVICE_TYPE}.${geocell.validateApex(apex)}`;
  if (!name.endsWith(suffix)) {
    throw new RecordError(`PTR target '${name}' is not an instance under '${suffix.slice(1)}'`);
  }
  return validateServiceId(name.slice(0, -suffix.length));
}

const HOST_LABEL = /^[a-z0-9_]([a-z0-9_-]{0,61}[a-z0-9_])?$/i;

function checkHost(host: string): void {
  const h = host.replace(/\.$/, "");
  const labels = h.split(".");
  if (!h || h.length > 253 || labels.some((l) => l.length === 0 || l.length > 63)) {
    throw new RecordError(`host '${host}' is not a DNS name`);
  }
  if (labels.length < 2) throw new RecordError(`host '${host}' must be a fully qualified DNS name`);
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
  manifestVersion: number | null = null,
): ServiceInstance {
  validateServiceId(serviceId);
  checkHost(host);
  if (!Number.isInteger(port) || port < 1 || port > 65535) throw new RecordError(`port ${port} is outside 1..65535`);
  checkUrl(manifestUrl);
  if (!SHA256_RE.test(manifestSha256)) throw new RecordError("manifest sha256 must be 64 lower-case hex characters");
  return { serviceId, host, port, manifestUrl, manifestSha256, manifestVersion };
}

export function srvText(inst: ServiceInstance): string {
  return `0 0 ${inst.port} ${inst.host.replace(/\.$/, "")}.`;
}

export function txtStrings(inst: ServiceInstance): string[] {
  const out = [`txtvers=${TXT_VERSION}`, `url=${inst.manifestUrl}`, `sha256=${inst.manifestSha256}`];
  if (inst.manifestVersion !== null) out.push(`ver=${inst.manifestVersion}`);
  for (const s of out) {
    if (new TextEncoder().encode(s).length > 255) throw new RecordError(`TXT string '${s.slice(0, 40)}'... is longer than 255 bytes`);
  }
  return out;
}

export function txtText(inst: ServiceInstance): string {
  return txtStrings(inst).map((s) => `"${s}"`).join(" ");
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
  return [host, srv.port];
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
  if (txtvers !== TXT_VERSION) throw new RecordError(`TXT txtvers='${txtvers}' is not supported (want ${TXT_VERSION})`);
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
  return makeInstance(serviceId, host, port, pairs["url"]!, pairs["sha256"]!, ver);
}
