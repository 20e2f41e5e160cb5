/**
 * The app's policy (as openflame.client.policy): which services a frame may go to, and how many
 * per cycle. TLD and domain rules match the organization's verified domain and the endpoint host
 * (a domain rule matches the name and every name under it); denials win. The privacy budget
 * ``maxServicesPerCycle`` (default 3); ``subset``: ``trusted`` (best trust first, then unscored),
 * ``nearest`` (smallest coverage distance first) or ``random``; ``quarantined`` ids never contacted.
 */
export type Subset = "trusted" | "nearest" | "random";

export interface PolicyOptions {
  allowedTlds?: Iterable<string> | null;
  deniedTlds?: Iterable<string>;
  allowedDomains?: Iterable<string> | null;
  deniedDomains?: Iterable<string>;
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

export class Policy {
  allowedTlds: Set<string> | null;
  deniedTlds: Set<string>;
  allowedDomains: Set<string> | null;
  deniedDomains: Set<string>;
  maxServicesPerCycle: number;
  subset: Subset;
  quarantined: Set<string>;

  constructor(o: PolicyOptions = {}) {
    this.maxServicesPerCycle = o.maxServicesPerCycle ?? 3;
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
  check(serviceId: string, domain: string, host: string): string | null {
    if (this.quarantined.has(serviceId)) return "policy: quarantined";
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
  choose(candidates: Iterable<string>, opts: { trust?: Map<string, number>; distanceM?: Map<string, number>; random?: () => number } = {}): string[] {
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
    return c.slice(0, this.maxServicesPerCycle);
  }
}
