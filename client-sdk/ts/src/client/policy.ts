/**
 * The app's policy (as openflame.client.policy): which services a frame may go to, and how many
 * per cycle. TLD and domain rules match the organization's verified domain and the endpoint host
 * (a domain rule matches the name and every name under it); denials win. ``httpsOnly`` (default
 * on) drops services whose endpoint is plain http://, except on loopback (localhost, 127.0.0.0/8,
 * ::1), where a local test federation runs. The privacy budget
 * ``maxServicesPerCycle`` (default 3); ``subset``: ``trusted`` (best trust first, then unscored),
 * ``nearest`` (smallest coverage distance first) or ``random``; ``quarantined`` ids never contacted.
 */
export type Subset = "trusted" | "nearest" | "random";

export interface PolicyOptions {
  allowedTlds?: Iterable<string> | null;
  deniedTlds?: Iterable<string>;
  allowedDomains?: Iterable<string> | null;
  deniedDomains?: Iterable<string>;
  httpsOnly?: boolean;
  maxServicesPerCycle?: number;
  subset?: Subset;
  quarantined?: Iterable<string>;
}

const norm = (d: string): string => d.trim().replace(/^\.+|\.+$/g, "").toLowerCase();
const under = (name: string, domain: string): boolean => {
  const n = norm(name), d = norm(domain);
  return n === d || n.endsWith("." + d);
};
const cmp = (a: string, b: string): number => (a < b ? -1 : a > b ? 1 : 0);

/** localhost (and names under it), 127.0.0.0/8, ::1 and its IPv4-mapped forms. */
export function isLoopback(host: string): boolean {
  const h = norm(host).replace(/^\[|\]$/g, "");
  if (h === "localhost" || h.endsWith(".localhost")) return true;
  const v4 = /^(\d{1,3})\.(\d{1,3})\.(\d{1,3})\.(\d{1,3})$/.exec(h);
  if (v4) return v4.slice(1).every((x) => Number(x) <= 255) && v4[1] === "127";
  if (h.includes(":")) {
    const mapped = /^(?:0{0,4}:){0,5}(?:0{0,4}:)?ffff:(\d{1,3}(?:\.\d{1,3}){3})$/.exec(h) ?? /^::ffff:(\d{1,3}(?:\.\d{1,3}){3})$/.exec(h);
    if (mapped) return isLoopback(mapped[1]!);
    const parts = h.split("::");
    if (parts.length > 2) return false;
    const head = parts[0] ? parts[0].split(":") : [], tail = parts.length === 2 && parts[1] ? parts[1].split(":") : [];
    const groups = parts.length === 2 ? [...head, ...Array(8 - head.length - tail.length).fill("0"), ...tail] : head;
    if (groups.length !== 8 || !groups.every((g) => /^[0-9a-f]{1,4}$/.test(g))) return false;
    return groups.slice(0, 7).every((g) => parseInt(g, 16) === 0) && parseInt(groups[7]!, 16) === 1;
  }
  return false;
}

export class Policy {
  allowedTlds: Set<string> | null;
  deniedTlds: Set<string>;
  allowedDomains: Set<string> | null;
  deniedDomains: Set<string>;
  httpsOnly: boolean;
  maxServicesPerCycle: number;
  subset: Subset;
  quarantined: Set<string>;

  constructor(o: PolicyOptions = {}) {
    this.maxServicesPerCycle = o.maxServicesPerCycle ?? 3;
    this.httpsOnly = o.httpsOnly ?? true;
    this.subset = o.subset ?? "trusted";
    if (!(this.maxServicesPerCycle >= 1)) throw new RangeError("max_services_per_cycle must be >= 1");
    if (!["trusted", "nearest", "random"].includes(this.subset)) throw new RangeError(`subset must be trusted, nearest or random, got '${this.subset}'`);
    this.allowedTlds = o.allowedTlds == null ? null : new Set([...o.allowedTlds].map(norm));
    this.deniedTlds = new Set([...(o.deniedTlds ?? [])].map(norm));
    this.allowedDomains = o.allowedDomains == null ? null : new Set(o.allowedDomains);
    this.deniedDomains = new Set(o.deniedDomains ?? []);
    this.quarantined = new Set(o.quarantined ?? []);
  }

  /** null when the service may be used, else the reason it may not. */
  check(serviceId: string, domain: string, host: string, scheme = "https"): `policy: ${string}` | null {
    if (this.quarantined.has(serviceId)) return "policy: quarantined";
    if (this.httpsOnly && scheme !== "https" && !isLoopback(host)) return "policy: plain-http endpoint (set https_only=False to allow)";
    for (const name of new Set([norm(domain), norm(host)])) {
      const tld = name.split(".").pop()!;
      if (this.deniedTlds.has(tld)) return `policy: TLD .${tld} is denied`;
      if (this.allowedTlds && !this.allowedTlds.has(tld)) return `policy: TLD .${tld} is not allowed`;
      if ([...this.deniedDomains].some((d) => under(name, d))) return `policy: domain ${name} is denied`;
      if (this.allowedDomains && ![...this.allowedDomains].some((d) => under(name, d))) return `policy: domain ${name} is not allowed`;
    }
    return null;
  }

  /** At most maxServicesPerCycle of the candidates, by the subset rule. */
  choose(candidates: Iterable<string>, opts: { trust?: Map<string, number>; distanceM?: Map<string, number>; random?: () => number; levelRank?: Map<string, number> } = {}): string[] {
    const c = [...new Set(candidates)].filter((s) => !this.quarantined.has(s)).sort(cmp);
    if (this.subset === "random") {
      const rnd = opts.random ?? Math.random;
      for (let i = c.length - 1; i > 0; i--) {
        const j = Math.floor(rnd() * (i + 1));
        [c[i], c[j]] = [c[j]!, c[i]!];
      }
    } else if (this.subset === "nearest") {
      const d = opts.distanceM ?? new Map();
      c.sort((a, b) => (d.get(a) ?? Infinity) - (d.get(b) ?? Infinity));
    } else {
      const t = opts.trust ?? new Map();
      c.sort((a, b) => Number(!t.has(a)) - Number(!t.has(b)) || (t.get(a) ?? 0) - (t.get(b) ?? 0));
    }
    if (opts.levelRank) {
      const r = opts.levelRank; // same floor first, stable: the subset rule's order within a rank
      c.sort((a, b) => (r.get(a) ?? 1) - (r.get(b) ?? 1));
    }
    return c.slice(0, this.maxServicesPerCycle);
  }
}
