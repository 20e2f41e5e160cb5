/**
 * DNS over HTTPS (RFC 8484, ``application/dns-message``): the browser's way to DNS. GET with
 * ``?dns=<base64url>`` and id 0, so the request is a CORS "simple" request (no preflight) and
 * HTTP caches can share answers; POST on request.
 *
 * Caching as the Python client's DnsCache: answers for their TTL (the smallest of the RRset),
 * NXDOMAIN/NODATA for the SOA's negative TTL (RFC 2308 §5: min(SOA TTL, SOA MINIMUM); no SOA,
 * no caching); SERVFAIL and timeouts are not cached.
 */
import { base64url, decodeMessage, encodeQuery, type RR, type RRType } from "./dnswire.js";
import { fetchWithDeadline, HttpError, readLimited, type FailureKind, type FetchLike } from "./http.js";

/** No DoH endpoint answered: ``kind`` is the last endpoint's failure, ``cause`` its error. */
export class DnsUnavailable extends Error {
  override name = "DnsUnavailable";
  readonly kind: FailureKind;
  constructor(message: string, kind: FailureKind = "unreachable", options?: { cause?: unknown }) {
    super(message, options);
    this.kind = kind;
  }
}

export interface DnsAnswer {
  rcode: string; // NOERROR | NXDOMAIN
  records: RR[];
  ttl: number;
  fromCache: boolean;
}

export class DnsCache {
  hits = 0;
  misses = 0;
  private d = new Map<string, [number, DnsAnswer]>();
  constructor(readonly clock: () => number = () => performance.now() / 1000, readonly maxEntries = 8192) {}

  get(name: string, type: string): DnsAnswer | null {
    const k = `${name}|${type}`;
    const e = this.d.get(k);
    if (!e || e[0] <= this.clock()) {
      this.d.delete(k);
      this.misses++;
      return null;
    }
    this.hits++;
    return { ...e[1], ttl: Math.max(0, Math.floor(e[0] - this.clock())), fromCache: true };
  }

  put(name: string, type: string, a: DnsAnswer): void {
    if (a.ttl <= 0) return;
    if (this.d.size >= this.maxEntries) {
      let minK: string | null = null, minT = Infinity;
      for (const [k, [t]] of this.d) if (t < minT) [minK, minT] = [k, t];
      if (minK !== null) this.d.delete(minK);
    }
    this.d.set(`${name}|${type}`, [this.clock() + a.ttl, a]);
  }

  clear(): void {
    this.d.clear();
  }
}

export interface ResolverConfig {
  /** DoH endpoints tried in order, e.g. ["https://dns.example.org/dns-query"]. */
  doh: string[];
  /** Per query and endpoint, in milliseconds (default 2000). */
  timeoutMs?: number;
  /** @deprecated seconds; use ``timeoutMs``. */
  timeoutS?: number;
  method?: "GET" | "POST";
}

const MAX_MESSAGE = 65535;

export class DohClient {
  sent = 0; // queries that went to the network
  readonly timeoutMs: number;
  readonly method: "GET" | "POST";

  constructor(readonly cfg: ResolverConfig, readonly cache: DnsCache = new DnsCache(), private readonly fetchFn: FetchLike = globalThis.fetch.bind(globalThis)) {
    if (!cfg.doh.length) throw new DnsUnavailable("no DoH endpoints configured");
    for (const u of cfg.doh) if (!/^https?:\/\//.test(u)) throw new DnsUnavailable(`DoH endpoint '${u}' must be an http(s) URL`);
    this.timeoutMs = cfg.timeoutMs ?? (cfg.timeoutS !== undefined ? cfg.timeoutS * 1000 : 2000);
    this.method = cfg.method ?? "GET";
  }

  /** One lookup, cached; rejects with DnsUnavailable (``kind``, ``cause``) when no endpoint answers. */
  async query(name: string, type: RRType, signal?: AbortSignal | null): Promise<DnsAnswer> {
    name = name.replace(/\.+$/, "").toLowerCase() + ".";
    const hit = this.cache.get(name, type);
    if (hit) return hit;
    const q = encodeQuery(name, type);
    let last: unknown = null;
    for (const url of this.cfg.doh) {
      this.sent++;
      let body: Uint8Array;
      try {
        const init: RequestInit = this.method === "GET"
          ? { method: "GET", headers: { accept: "application/dns-message" } }
          : { method: "POST", headers: { accept: "application/dns-message", "content-type": "application/dns-message" }, body: q as BufferSource };
        const target = this.method === "GET" ? `${url}${url.includes("?") ? "&" : "?"}dns=${base64url(q)}` : url;
        body = await fetchWithDeadline(this.fetchFn, target, { ...init, redirect: "error" }, this.timeoutMs, async (r) => {
          if (!r.ok) throw new HttpError(`HTTP ${r.status}`, r.status, "http_status");
          const ct = (r.headers.get("content-type") ?? "").split(";")[0]!.trim().toLowerCase();
          if (ct !== "application/dns-message") throw new HttpError(`content type '${ct}' is not application/dns-message`, r.status, "bad_content_type");
          const b = await readLimited(r, MAX_MESSAGE);
          if (b.length > MAX_MESSAGE) throw new HttpError("answer is larger than 65535 bytes", r.status, "too_large");
          return b;
        }, signal);
      } catch (e) {
        if (e instanceof HttpError && e.kind === "aborted") throw new DnsUnavailable(`${name} ${type}: aborted`, "aborted", { cause: e });
        last = e;
        continue;
      }
      let msg;
      try {
        msg = decodeMessage(body);
      } catch (e) {
        last = new HttpError(`${url}: ${(e as Error).message}`, undefined, "bad_answer", { cause: e });
        continue;
      }
      if (msg.rcode !== "NOERROR" && msg.rcode !== "NXDOMAIN") {
        last = new DnsUnavailable(`${url} answered ${msg.rcode} for ${name} ${type}`, "servfail");
        continue;
      }
      const rrs = msg.answer.filter((rr) => rr.type === type && rr.name === name);
      let ans: DnsAnswer;
      if (rrs.length) {
        ans = { rcode: "NOERROR", records: rrs, ttl: Math.min(...rrs.map((r) => r.ttl)), fromCache: false };
      } else {
        const soa = msg.authority.find((rr) => rr.type === "SOA");
        ans = { rcode: msg.rcode, records: [], ttl: soa?.soa ? Math.min(soa.ttl, soa.soa.minimum) : 0, fromCache: false };
      }
      this.cache.put(name, type, ans);
      return ans;
    }
    const kind: FailureKind = last instanceof HttpError || last instanceof DnsUnavailable ? last.kind : "unreachable";
    throw new DnsUnavailable(`no DoH endpoint answered ${name} ${type}: ${last instanceof Error ? last.message : String(last)}`, kind, { cause: last });
  }
}
