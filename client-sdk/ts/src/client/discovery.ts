/**
 * Discovery (docs/protocol.md §5, §6, §9, §12), as openflame.client.discovery: for each pinned
 * registry the query cells' PTRs over DoH (a concurrency cap bounds the burst), each instance's
 * SRV and TXT, each manifest fetched (65 536-byte cap, no redirects) and verified against the
 * pinned keys, the TXT digest and the rollback store, the coverage checked against the circle,
 * then the app's policy (the default one when none is given: https only outside loopback). A
 * manifest is fetched only from under the pinned registry's /v1/manifests/ (a forged TXT url is
 * dropped unfetched, bad_records). Beyond the DNS bound (QueryTooLarge) or when DoH is unreachable, the
 * registry's HTTP discovery is used, each row checked on its own; if that fails too, the radius
 * is clamped to the bound and the result marked partial. Every service left out is reported with
 * a stable reason.
 */
import { coverageDistanceM, coverageMeetsCircle } from "../protocol/coverage.js";
import * as covering from "../protocol/covering.js";
import * as dnssd from "../protocol/dnssd.js";
import * as levels from "../protocol/levels.js";
import { QueryTooLarge, RecordError, ValidationError } from "../protocol/errors.js";
import { strictParse } from "../protocol/canonical.js";
import type { KeySet } from "../protocol/keys.js";
import { parseDiscoveryAnswer, parseDiscoveryRow } from "../protocol/localization.js";
import { coverageShape, endpointHost, MAX_MANIFEST_BYTES, type ServiceManifest } from "../protocol/manifest.js";
import { parseTime } from "../protocol/timefmt.js";
import { ManifestRejected, ManifestVerifier, MemoryVersionStore, type RejectReason, type VersionStore } from "../protocol/verify.js";
import { DnsUnavailable, DohClient, type DnsAnswer } from "./doh.js";
import { fetchWithDeadline, HttpError, readLimited, Semaphore, type FailureKind, type FetchLike } from "./http.js";
import { Policy } from "./policy.js";

export interface RegistryPin {
  apex: string;
  keys: KeySet;
  precision: number;
  maxQueryCells: number;
  discoveryUrl: string | null;
  /** The registry's public base URL: manifests are fetched only from under <url>/v1/manifests/
   * (a DNS answer cannot send the device anywhere else); default: the base of discoveryUrl. */
  url?: string | null;
}

export function registryBaseUrl(pin: RegistryPin): string | null {
  if (pin.url) return pin.url.replace(/\/+$/, "");
  const d = pin.discoveryUrl?.replace(/\/+$/, "");
  return d && d.endsWith("/v1/discover") ? d.slice(0, -"/v1/discover".length) : null;
}

const URL_PARTS = /^([A-Za-z][A-Za-z0-9+.-]*):\/\/([^/?#]*)([^?#]*)(\?[^#]*)?(#.*)?$/; // RFC 3986 appendix B
const DEFAULT_PORT: Record<string, number> = { http: 80, https: 443 };

/** (scheme, host, port, path, has a query or fragment) of an http(s) URL as written, or null. */
function splitUrl(u: string): [string, string, number, string, boolean] | null {
  if (!u || !/^[\x21-\x7e]+$/.test(u)) return null;
  const m = URL_PARTS.exec(u);
  if (!m) return null;
  const scheme = m[1]!.toLowerCase(), authority = m[2]!, path = m[3]!;
  if (!(scheme in DEFAULT_PORT) || authority.includes("@")) return null;
  let host: string, rest: string;
  if (authority.startsWith("[")) {
    const end = authority.indexOf("]");
    if (end < 0) return null;
    host = authority.slice(0, end + 1);
    rest = authority.slice(end + 1);
  } else {
    const i = authority.indexOf(":");
    host = i < 0 ? authority : authority.slice(0, i);
    rest = i < 0 ? "" : authority.slice(i);
  }
  let port = DEFAULT_PORT[scheme]!;
  if (rest) {
    if (!/^:[1-9][0-9]{0,4}$/.test(rest) || Number(rest.slice(1)) > 65535) return null;
    port = Number(rest.slice(1));
  }
  if (!host) return null;
  return [scheme, host.toLowerCase(), port, path, m[4] !== undefined || m[5] !== undefined];
}

/**
 * Whether ``manifestUrl`` may be fetched for the registry whose public base URL is ``base``
 * (docs/protocol.md §12, vectors in tests/vectors/manifest_urls.json): the same origin (default
 * ports equal), the path ``<base path>/v1/manifests/<one unreserved segment>``, compared as
 * written: no query, fragment, user-info, percent-encoding or dot segment.
 */
export function manifestUrlUnder(base: string, manifestUrl: string): boolean {
  const b = splitUrl(base), m = splitUrl(manifestUrl);
  if (!b || !m || b[4] || m[4]) return false;
  if (b[0] !== m[0] || b[1] !== m[1] || b[2] !== m[2]) return false;
  if (b[3].includes("\\") || b[3].split("/").some((seg) => seg === "." || seg === "..")) return false;
  const prefix = b[3].replace(/\/+$/, "") + "/v1/manifests/";
  if (!m[3].startsWith(prefix)) return false;
  const rest = m[3].slice(prefix.length);
  return /^[A-Za-z0-9._~-]+$/.test(rest) && rest !== "." && rest !== "..";
}

/** Whether a TXT url= lies under the pinned registry's /v1/manifests/ (``manifestUrlUnder``). */
export function manifestUrlOk(pin: RegistryPin, manifestUrl: string): boolean {
  const base = registryBaseUrl(pin);
  return base !== null && manifestUrlUnder(base, manifestUrl);
}

export interface DiscoveredService {
  serviceId: string;
  registry: string;
  instance: dnssd.ServiceInstance;
  manifest: ServiceManifest;
  digest: string;
  via: "dns" | "http";
  /** The vertical rule's verdict (docs/protocol.md §8.2): ``meets`` or ``unknown``. */
  level?: levels.LevelVerdict;
}

/** Why a discovered service was left out: a verifier reason (docs/protocol.md §9), or one of
 * discovery's own, or the app's policy (``policy: <what>``). */
export type DropReason =
  | RejectReason
  | "bad_records" // a PTR, SRV or TXT that does not parse, or a manifest URL outside the pinned registry
  | "out_of_range" // the coverage does not meet the error circle
  | "other_level" // its levels (or its DNS level hint) exclude the floor the device is on
  | "endpoint_mismatch" // the SRV host is not the manifest's endpoint
  | "fetch_failed" // the manifest could not be fetched (see ``kind``)
  | "dns_failed" // the instance's SRV / TXT could not be resolved (see ``kind``)
  | `policy: ${string}`;

export interface Dropped {
  name: string;
  registry: string;
  reason: DropReason;
  message: string;
  /** For fetch_failed and dns_failed: how the request failed. */
  kind?: FailureKind;
  cause?: unknown;
}

/** Where a discovery failed: a step that produced no answer (not a service left out for cause). */
export type DiscoveryStage = "dns" | "http_discovery" | "manifest" | "instance";

/** One failure of a discovery: which registry, which step, how (``kind``), and the underlying
 * error (``cause``: a TypeError of fetch, an HttpError, a DnsUnavailable ...). */
export interface DiscoveryError {
  apex: string;
  stage: DiscoveryStage;
  kind: FailureKind;
  message: string;
  /** The DNS name or URL concerned, when there is one. */
  name?: string;
  cause?: unknown;
}

export type DiscoveryMethod = "dns" | "http" | "dns-clamped" | "failed";

export interface DiscoveryResult {
  services: DiscoveredService[];
  dropped: Dropped[];
  /** Something did not answer (see ``errors``): what was found is not all there is. */
  partial: boolean;
  /** Every failure of this discovery, structured (``notes`` has them as text too). */
  errors: DiscoveryError[];
  methods: Record<string, DiscoveryMethod>;
  namesQueried: number;
  dnsSent: number;
  /** Manifest documents fetched over HTTP (not those reused by digest). */
  manifestsFetched?: number;
  elapsedMs: number;
  notes: string[];
}

export function serviceSummary(s: DiscoveredService): Record<string, unknown> {
  const m = s.manifest;
  return {
    service_id: s.serviceId, registry: s.registry, organization: m.organization.domain, endpoint: m.endpoint.url,
    host: s.instance.host, port: s.instance.port, version: m.version, sha256: s.digest, frame_id: m.map.frame_id,
    metric_scale: m.map.metric_scale, geo_registered: !!m.map.geo_anchor, expires: m.expires, via: s.via,
    building: m.coverage.building?.id ?? null, levels: (m.coverage.levels ?? []).map((l) => l.ordinal),
    level_verdict: s.level?.verdict ?? null,
  };
}

export interface DiscovererOptions {
  registries: RegistryPin[];
  dns: DohClient;
  /** The rollback store of one registry (IndexedDB in a browser, a file in Node). */
  versionStore?: (apex: string) => VersionStore;
  fetch?: FetchLike;
  concurrency?: number;
  /** Per HTTP request (HTTP discovery, a manifest), milliseconds; default 5000. */
  httpTimeoutMs?: number;
  /** @deprecated seconds; use ``httpTimeoutMs``. */
  httpTimeoutS?: number;
  clock?: () => Date;
}

/** Options of one ``discover`` call: ``signal`` aborts it (the promise then rejects with
 * ``signal.reason``); ``deadlineMs`` bounds the whole call (what answered by then is returned,
 * marked partial, with ``timeout`` errors for the rest). */
export interface DiscoverOptions {
  policy?: Policy;
  /** What the device knows of its height (the fix's altitude and vertical accuracy, a level the
   * app names): services on floors it cannot be on are left out, same floor first. */
  vertical?: levels.Vertical | null;
  signal?: AbortSignal;
  deadlineMs?: number;
}

const kindOf = (e: unknown): FailureKind =>
  e instanceof HttpError || e instanceof DnsUnavailable ? e.kind : "unreachable";

/** The largest HTTP discovery answer read (the registry lists at most 1000 services of ~300 bytes). */
const MAX_DISCOVERY_BYTES = 1 << 20;

/**
 * Between two instance names of one service: the version-2 name over the version-1 one, and among
 * version-2 names the one of the default shard, else the smaller (deterministic).
 */
function prefer(name: string, current: string, sid: string, apex: string): boolean {
  const legacy = dnssd.legacyInstanceName(sid, apex);
  if ((name === legacy) !== (current === legacy)) return current === legacy;
  const def = dnssd.instanceName(sid, apex);
  if ((name === def) !== (current === def)) return name === def;
  return name < current;
}

export class Discoverer {
  readonly registries: RegistryPin[];
  readonly dns: DohClient;
  readonly httpTimeoutMs: number;
  private sem: Semaphore;
  private fetchFn: FetchLike;
  private verifiers = new Map<string, ManifestVerifier>();
  private manifests = new Map<string, [string, ServiceManifest]>();
  private storeFor: (apex: string) => VersionStore;
  private clock: () => Date;
  private verticals = new WeakMap<DiscoveryResult, levels.Vertical>();

  constructor(o: DiscovererOptions) {
    this.registries = o.registries;
    this.dns = o.dns;
    this.httpTimeoutMs = o.httpTimeoutMs ?? (o.httpTimeoutS !== undefined ? o.httpTimeoutS * 1000 : 5000);
    this.sem = new Semaphore(o.concurrency ?? 32);
    this.fetchFn = o.fetch ?? globalThis.fetch.bind(globalThis);
    this.storeFor = o.versionStore ?? (() => new MemoryVersionStore());
    this.clock = o.clock ?? (() => new Date());
  }

  verifier(pin: RegistryPin): ManifestVerifier {
    let v = this.verifiers.get(pin.apex);
    if (!v) {
      v = new ManifestVerifier(pin.keys, { registry: pin.apex, versions: this.storeFor(pin.apex), clock: this.clock });
      this.verifiers.set(pin.apex, v);
    }
    return v;
  }

  /**
   * The services whose coverage meets the circle (lat, lon, radiusM), from every pinned registry.
   * Never rejects for a network failure: those are in ``errors`` (and ``partial``); rejects only
   * when ``signal`` aborts. ``policy`` may be given as the fourth argument (the older form).
   */
  async discover(lat: number, lon: number, radiusM: number, options?: Policy | DiscoverOptions): Promise<DiscoveryResult> {
    const o: DiscoverOptions = options instanceof Policy ? { policy: options } : (options ?? {});
    const policy = o.policy;
    o.signal?.throwIfAborted();
    const t0 = performance.now();
    const sent0 = this.dns.sent;
    const res: DiscoveryResult = { services: [], dropped: [], partial: false, errors: [], methods: {}, namesQueried: 0, dnsSent: 0, manifestsFetched: 0, elapsedMs: 0, notes: [] };
    if (o.vertical) this.verticals.set(res, o.vertical);
    // one signal for the whole call: the caller's, and the deadline's
    const ctl = new AbortController();
    const onAbort = (): void => ctl.abort(o.signal!.reason);
    o.signal?.addEventListener("abort", onAbort, { once: true });
    const timer = o.deadlineMs !== undefined ? setTimeout(() => ctl.abort(new HttpError(`deadline of ${o.deadlineMs} ms passed`, undefined, "timeout")), Math.max(1, o.deadlineMs)) : null;
    try {
      for (const pin of this.registries) await this.discoverOne(pin, lat, lon, radiusM, res, ctl.signal);
    } finally {
      if (timer !== null) clearTimeout(timer);
      o.signal?.removeEventListener("abort", onAbort);
    }
    o.signal?.throwIfAborted();
    if (ctl.signal.aborted) {
      // the deadline: what failed for it is already an error; say so once more for the call
      res.partial = true;
      res.notes.push(`deadline of ${o.deadlineMs} ms passed; results are partial`);
      for (const e of res.errors) if (e.kind === "aborted") e.kind = "timeout";
      for (const d of res.dropped) if (d.kind === "aborted") d.kind = "timeout";
    }
    const pol = policy ?? new Policy(); // the defaults apply too (httpsOnly)
    const keep: DiscoveredService[] = [];
    for (const s of res.services) {
      const scheme = new URL(s.manifest.endpoint.url).protocol.replace(/:$/, "");
      const why = pol.check(s.serviceId, s.manifest.organization.domain, endpointHost(s.manifest), scheme);
      if (why) res.dropped.push({ name: s.serviceId, registry: s.registry, reason: why, message: why });
      else keep.push(s);
    }
    const rank = (x: DiscoveredService): number => (x.level?.verdict === "meets" ? 0 : 1);
    keep.sort((a, b) => rank(a) - rank(b)); // same floor first; stable otherwise
    res.services = keep;
    res.dnsSent = this.dns.sent - sent0;
    res.elapsedMs = performance.now() - t0;
    return res;
  }

  private fail(res: DiscoveryResult, err: DiscoveryError): void {
    res.errors.push(err);
    res.partial = true;
  }

  private async discoverOne(pin: RegistryPin, lat: number, lon: number, r: number, res: DiscoveryResult, signal: AbortSignal): Promise<void> {
    let plan: covering.QueryPlan;
    try {
      plan = covering.queryCells(lat, lon, r, pin.precision, pin.maxQueryCells);
    } catch (e) {
      if (!(e instanceof QueryTooLarge)) throw e;
      res.notes.push(`${pin.apex}: ${e.message}`);
      if (await this.httpDiscovery(pin, lat, lon, r, res, signal)) return;
      plan = this.clampedPlan(pin, lat, lon, r);
      res.partial = true;
      res.methods[pin.apex] = "dns-clamped";
      res.notes.push(`${pin.apex}: HTTP discovery unavailable; DNS radius clamped, results are partial`);
    }
    try {
      await this.dnsDiscovery(pin, plan, lat, lon, r, res, signal);
      if (!(pin.apex in res.methods)) res.methods[pin.apex] = "dns";
    } catch (e) {
      if (!(e instanceof DnsUnavailable)) throw e;
      res.notes.push(`${pin.apex}: DNS unavailable (${e.message})`);
      this.fail(res, { apex: pin.apex, stage: "dns", kind: e.kind, message: e.message, cause: e.cause ?? e });
      if (!(await this.httpDiscovery(pin, lat, lon, r, res, signal))) {
        res.methods[pin.apex] = "failed";
      }
    }
  }

  private clampedPlan(pin: RegistryPin, lat: number, lon: number, r: number): covering.QueryPlan {
    let lo = 0, hi = Math.min(r, covering.MAX_QUERY_RADIUS_M);
    let best = covering.queryCells(lat, lon, 0, pin.precision, pin.maxQueryCells);
    for (let i = 0; i < 20; i++) {
      const mid = (lo + hi) / 2;
      try {
        best = covering.queryCells(lat, lon, mid, pin.precision, pin.maxQueryCells);
        lo = mid;
      } catch (e) {
        if (!(e instanceof QueryTooLarge)) throw e;
        hi = mid;
      }
    }
    return best;
  }

  private q(name: string, type: "PTR" | "SRV" | "TXT", signal: AbortSignal): Promise<DnsAnswer> {
    return this.sem.with(() => this.dns.query(name, type, signal));
  }

  private async dnsDiscovery(pin: RegistryPin, plan: covering.QueryPlan, lat: number, lon: number, r: number, res: DiscoveryResult, signal: AbortSignal): Promise<void> {
    const names = plan.allCells.map((c) => dnssd.browseName(c, pin.apex));
    res.namesQueried += names.length;
    const answers = await Promise.allSettled(names.map((n) => this.q(n, "PTR", signal)));
    const failed = answers.filter((a): a is PromiseRejectedResult => a.status === "rejected");
    for (const f of failed) if (!(f.reason instanceof DnsUnavailable)) throw f.reason;
    if (failed.length && failed.length === answers.length) throw failed[0]!.reason;
    if (failed.length) {
      res.notes.push(`${pin.apex}: ${failed.length} of ${names.length} PTR queries failed; results are partial`);
      const e = failed[0]!.reason as DnsUnavailable;
      this.fail(res, { apex: pin.apex, stage: "dns", kind: e.kind, message: `${failed.length} of ${names.length} PTR queries failed: ${e.message}`, cause: e.cause ?? e });
    }
    // PTR targets of either version (docs/protocol.md §6): one instance name per service id,
    // the version-2 (sharded) name when both are published.
    const targets = new Map<string, string>();
    for (const a of answers) {
      if (a.status !== "fulfilled") continue;
      for (const rd of a.value.records) {
        const target = rd.ptr!;
        let sid: string;
        try {
          sid = dnssd.parseInstanceName(target, pin.apex)[0];
        } catch (e) {
          if (!(e instanceof RecordError)) throw e;
          res.dropped.push({ name: target, registry: pin.apex, reason: "bad_records", message: e.message });
          continue;
        }
        const name = target.replace(/\.+$/, "").toLowerCase();
        const current = targets.get(sid);
        if (current === undefined || prefer(name, current, sid, pin.apex)) targets.set(sid, name);
      }
    }
    const ids = [...targets.keys()];
    const found = await Promise.all(ids.map((sid) => this.instance(pin, sid, targets.get(sid)!, res, signal)));
    const entries: [string, dnssd.ServiceInstance][] = [];
    ids.forEach((sid, i) => {
      if (found[i]) entries.push([sid, found[i]!]);
    });
    await this.verifyAll(pin, entries, lat, lon, r, "dns", res, signal);
  }

  private async instance(pin: RegistryPin, sid: string, name: string, res: DiscoveryResult, signal: AbortSignal): Promise<dnssd.ServiceInstance | null> {
    res.namesQueried += 2;
    let srv: DnsAnswer, txt: DnsAnswer;
    try {
      [srv, txt] = await Promise.all([this.q(name, "SRV", signal), this.q(name, "TXT", signal)]);
    } catch (e) {
      if (!(e instanceof DnsUnavailable)) throw e;
      res.dropped.push({ name: sid, registry: pin.apex, reason: "dns_failed", message: e.message, kind: e.kind, cause: e.cause ?? e });
      this.fail(res, { apex: pin.apex, stage: "instance", kind: e.kind, name, message: e.message, cause: e.cause ?? e });
      return null;
    }
    if (!srv.records.length || !txt.records.length) {
      res.dropped.push({ name: sid, registry: pin.apex, reason: "bad_records", message: `${name} has no ${!srv.records.length ? "SRV" : "TXT"}` });
      return null;
    }
    try {
      return dnssd.parseInstance(sid, srv.records[0]!.srv!, txt.records[0]!.txt!);
    } catch (e) {
      if (!(e instanceof RecordError)) throw e;
      res.dropped.push({ name: sid, registry: pin.apex, reason: "bad_records", message: e.message });
      return null;
    }
  }

  private async httpDiscovery(pin: RegistryPin, lat: number, lon: number, r: number, res: DiscoveryResult, signal: AbortSignal): Promise<boolean> {
    if (!pin.discoveryUrl) return false;
    let body;
    try {
      const u = new URL(pin.discoveryUrl);
      u.searchParams.set("lat", String(lat));
      u.searchParams.set("lon", String(lon));
      u.searchParams.set("radius", String(r));
      const raw = await fetchWithDeadline(this.fetchFn, u.toString(), { redirect: "error" }, this.httpTimeoutMs, async (resp) => {
        if (!resp.ok) throw new HttpError(`HTTP ${resp.status}`, resp.status, "http_status");
        const b = await readLimited(resp, MAX_DISCOVERY_BYTES);
        if (b.length > MAX_DISCOVERY_BYTES) throw new HttpError(`answer is larger than ${MAX_DISCOVERY_BYTES} bytes`, resp.status, "too_large");
        return b;
      }, signal);
      body = parseDiscoveryAnswer(strictParse(raw));
    } catch (e) {
      const message = (e as Error).message.split("\n")[0]!;
      res.notes.push(`${pin.apex}: HTTP discovery failed: ${message}`);
      this.fail(res, { apex: pin.apex, stage: "http_discovery", kind: e instanceof HttpError ? e.kind : "bad_answer", name: pin.discoveryUrl, message, cause: e });
      return false;
    }
    if (body.truncated) res.notes.push(`${pin.apex}: HTTP discovery listed only the first ${body.services.length} services (truncated)`);
    const entries: [string, dnssd.ServiceInstance][] = [];
    for (const raw of body.services) {
      try {
        const row = parseDiscoveryRow(raw);
        if (!row.manifest_sha256) throw new RecordError("HTTP discovery row has no manifest_sha256");
        const sid = dnssd.validateServiceId(row.service_id);
        entries.push([sid, dnssd.makeInstance(sid, row.host, row.port, row.manifest_url, row.manifest_sha256, row.manifest_version)]);
      } catch (e) {
        if (!(e instanceof ValidationError) && !(e instanceof RecordError)) throw e;
        const name = typeof raw === "object" && raw !== null && "service_id" in raw ? String((raw as Record<string, unknown>)["service_id"]) : "?";
        res.dropped.push({ name, registry: pin.apex, reason: "bad_records", message: e.message.split("\n")[0]! });
      }
    }
    res.methods[pin.apex] = "http";
    await this.verifyAll(pin, entries, lat, lon, r, "http", res, signal);
    return true;
  }

  private async verifyAll(pin: RegistryPin, entries: [string, dnssd.ServiceInstance][], lat: number, lon: number, r: number, via: "dns" | "http", res: DiscoveryResult, signal: AbortSignal): Promise<void> {
    const vt = this.verticals.get(res) ?? null;
    entries = entries.filter(([sid, inst]) => {
      if (!levels.hintExcludes(inst.levelHint, vt)) return true;
      // The TXT hint is a superset of the signed levels: the manifest would exclude it too.
      const why = `the DNS level hint (${dnssd.levelHintStrings(inst.levelHint!).join(" ")}) excludes the device's floor`;
      res.dropped.push({ name: sid, registry: pin.apex, reason: "other_level", message: why });
      return false;
    });
    const out = await Promise.all(entries.map(([sid, inst]) => this.verify(pin, sid, inst, lat, lon, r, via, signal, vt, res)));
    for (const item of out) {
      if ("manifest" in item) {
        res.services.push(item);
        continue;
      }
      res.dropped.push(item);
      if (item.reason === "fetch_failed") {
        this.fail(res, { apex: pin.apex, stage: "manifest", kind: item.kind ?? "unreachable", name: item.name, message: item.message, cause: item.cause });
      }
    }
  }

  private fetchManifest(url: string, signal: AbortSignal): Promise<Uint8Array> {
    return this.sem.with(() =>
      fetchWithDeadline(this.fetchFn, url, { redirect: "error" }, this.httpTimeoutMs, async (resp) => {
        if (!resp.ok) throw new HttpError(`HTTP ${resp.status}`, resp.status, "http_status");
        return readLimited(resp, MAX_MANIFEST_BYTES); // the verifier reports too_large
      }, signal),
    );
  }

  private async verify(pin: RegistryPin, sid: string, inst: dnssd.ServiceInstance, lat: number, lon: number, r: number, via: "dns" | "http", signal: AbortSignal, vt: levels.Vertical | null = null, res?: DiscoveryResult): Promise<DiscoveredService | Dropped> {
    const key = `${pin.apex}|${sid}`;
    const cached = this.manifests.get(key);
    let manifest: ServiceManifest | null = null;
    if (cached && cached[0] === inst.manifestSha256) {
      // the same digest as the last verified document: the same bytes, so no fetch; expiry still counts
      const ver = this.verifier(pin);
      if (parseTime(cached[1].expires).getTime() > ver.clock().getTime() - ver.clockSkewS * 1000) manifest = cached[1];
    }
    if (!manifest) {
      if (!manifestUrlOk(pin, inst.manifestUrl)) {
        // never fetch from where a DNS answer points, only from the pinned registry
        return { name: sid, registry: pin.apex, reason: "bad_records", message: `${inst.manifestUrl} is not under the pinned registry's ${registryBaseUrl(pin)}/v1/manifests/` };
      }
      let doc: Uint8Array;
      try {
        if (res) res.manifestsFetched = (res.manifestsFetched ?? 0) + 1;
        doc = await this.fetchManifest(inst.manifestUrl, signal);
      } catch (e) {
        return { name: sid, registry: pin.apex, reason: "fetch_failed", message: `${inst.manifestUrl}: ${(e as Error).message}`, kind: kindOf(e), cause: e };
      }
      try {
        const v = await this.verifier(pin).verify(doc, { sha256: inst.manifestSha256, serviceId: sid });
        manifest = v.manifest;
        this.manifests.set(key, [v.digest, manifest]);
      } catch (e) {
        if (e instanceof ManifestRejected) return { name: sid, registry: pin.apex, reason: e.reason, message: e.detail };
        throw e;
      }
    }
    if (endpointHost(manifest) !== inst.host.toLowerCase()) {
      return { name: sid, registry: pin.apex, reason: "endpoint_mismatch", message: `SRV host ${inst.host} is not the manifest's endpoint` };
    }
    if (!coverageMeetsCircle(coverageShape(manifest), lat, lon, r)) {
      return { name: sid, registry: pin.apex, reason: "out_of_range", message: "coverage does not meet the error circle" };
    }
    const c = manifest.coverage;
    const level = levels.levelVerdict(c.building?.id ?? null, c.levels ?? null, vt);
    if (level.verdict === "excluded") return { name: sid, registry: pin.apex, reason: "other_level", message: level.reason };
    return { serviceId: sid, registry: pin.apex, instance: inst, manifest, digest: inst.manifestSha256, via, level };
  }
}

export function coverageDistance(s: DiscoveredService, lat: number, lon: number): number {
  return coverageDistanceM(coverageShape(s.manifest), lat, lon);
}
