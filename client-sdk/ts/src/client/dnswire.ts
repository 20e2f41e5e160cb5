/**
 * DNS wire format (RFC 1035) for DNS-over-HTTPS: one query out, one answer in, parsed with
 * bounds on everything (hostile input is normal input): at most 65 535 bytes, name compression
 * pointers only backwards and at most 128 hops, names at most 255 bytes.
 *
 * Only what discovery reads is decoded: PTR, SRV, TXT and SOA rdata; other types keep raw bytes.
 */

export const TYPES = { A: 1, NS: 2, CNAME: 5, SOA: 6, PTR: 12, TXT: 16, AAAA: 28, SRV: 33, OPT: 41 } as const;
export type RRType = keyof typeof TYPES;
const TYPE_NAMES = new Map<number, string>(Object.entries(TYPES).map(([k, v]) => [v, k]));
export const RCODES = ["NOERROR", "FORMERR", "SERVFAIL", "NXDOMAIN", "NOTIMP", "REFUSED"];

export class DnsWireError extends Error {
  override name = "DnsWireError";
}

export interface Soa {
  mname: string;
  rname: string;
  serial: number;
  refresh: number;
  retry: number;
  expire: number;
  minimum: number;
}

export interface RR {
  name: string; // lower case, with the trailing dot
  type: string;
  ttl: number;
  ptr?: string;
  srv?: { priority: number; weight: number; port: number; target: string };
  txt?: Uint8Array[];
  soa?: Soa;
  address?: string; // A and AAAA
}

export interface DnsMessage {
  id: number;
  flags: number;
  rcode: string;
  truncated: boolean;
  question: { name: string; type: string }[];
  answer: RR[];
  authority: RR[];
}

/** The query message: id 0 (RFC 8484 §4.1, cache-friendly), RD set, one question. */
export function encodeQuery(name: string, type: RRType): Uint8Array {
  const labels = name.replace(/\.$/, "").split(".").filter((l) => l.length);
  const enc = new TextEncoder();
  const parts: number[] = [0, 0, 0x01, 0x00, 0, 1, 0, 0, 0, 0, 0, 0];
  let len = 1;
  for (const l of labels) {
    const b = enc.encode(l.toLowerCase());
    if (b.length < 1 || b.length > 63) throw new DnsWireError(`label '${l}' must be 1-63 bytes`);
    len += b.length + 1;
    parts.push(b.length, ...b);
  }
  if (len > 255) throw new DnsWireError(`name '${name}' is longer than 255 bytes`);
  parts.push(0, 0, TYPES[type], 0, 1);
  return new Uint8Array(parts);
}

class Reader {
  private v: DataView;
  constructor(readonly b: Uint8Array, public off = 0) {
    this.v = new DataView(b.buffer, b.byteOffset, b.byteLength);
  }
  need(n: number): void {
    if (this.off + n > this.b.length) throw new DnsWireError("message is truncated");
  }
  u8(): number {
    this.need(1);
    return this.b[this.off++]!;
  }
  u16(): number {
    this.need(2);
    const x = this.v.getUint16(this.off);
    this.off += 2;
    return x;
  }
  u32(): number {
    this.need(4);
    const x = this.v.getUint32(this.off);
    this.off += 4;
    return x;
  }
  name(): string {
    const labels: string[] = [];
    let off = this.off, jumped = false, hops = 0, total = 1;
    const dec = new TextDecoder();
    for (;;) {
      if (off >= this.b.length) throw new DnsWireError("name runs past the message");
      const l = this.b[off]!;
      if ((l & 0xc0) === 0xc0) {
        if (off + 1 >= this.b.length) throw new DnsWireError("name runs past the message");
        const ptr = ((l & 0x3f) << 8) | this.b[off + 1]!;
        if (ptr >= off || ++hops > 128) throw new DnsWireError("bad compression pointer");
        if (!jumped) this.off = off + 2;
        jumped = true;
        off = ptr;
        continue;
      }
      if (l & 0xc0) throw new DnsWireError("unknown label type");
      if (l === 0) {
        if (!jumped) this.off = off + 1;
        break;
      }
      if (off + 1 + l > this.b.length) throw new DnsWireError("name runs past the message");
      total += l + 1;
      if (total > 255) throw new DnsWireError("name longer than 255 bytes");
      labels.push(dec.decode(this.b.subarray(off + 1, off + 1 + l)).toLowerCase());
      off += 1 + l;
    }
    return labels.join(".") + ".";
  }
}

function readRR(r: Reader): RR {
  const name = r.name();
  const t = r.u16();
  r.u16(); // class
  const ttl = r.u32();
  const rdlen = r.u16();
  r.need(rdlen);
  const end = r.off + rdlen;
  const type = TYPE_NAMES.get(t) ?? `TYPE${t}`;
  const rr: RR = { name, type, ttl: ttl > 0x7fffffff ? 0 : ttl };
  if (type === "PTR" || type === "CNAME" || type === "NS") {
    rr.ptr = r.name();
  } else if (type === "SRV") {
    rr.srv = { priority: r.u16(), weight: r.u16(), port: r.u16(), target: r.name() };
  } else if (type === "TXT") {
    rr.txt = [];
    while (r.off < end) {
      const l = r.u8();
      r.need(l);
      if (r.off + l > end) throw new DnsWireError("TXT string runs past its record");
      rr.txt.push(r.b.slice(r.off, r.off + l));
      r.off += l;
    }
  } else if (type === "A" && rdlen === 4) {
    rr.address = Array.from(r.b.subarray(r.off, r.off + 4)).join(".");
  } else if (type === "AAAA" && rdlen === 16) {
    const b = r.b.subarray(r.off, r.off + 16);
    rr.address = Array.from({ length: 8 }, (_, i) => ((b[2 * i]! << 8) | b[2 * i + 1]!).toString(16)).join(":");
  } else if (type === "SOA") {
    rr.soa = { mname: r.name(), rname: r.name(), serial: r.u32(), refresh: r.u32(), retry: r.u32(), expire: r.u32(), minimum: r.u32() };
  }
  if (r.off > end) throw new DnsWireError(`${type} rdata runs past its length`);
  r.off = end;
  return rr;
}

export function decodeMessage(b: Uint8Array): DnsMessage {
  if (b.length > 65535) throw new DnsWireError("message is larger than 65535 bytes");
  const r = new Reader(b);
  const id = r.u16(), flags = r.u16();
  const qd = r.u16(), an = r.u16(), ns = r.u16();
  r.u16(); // additional: not read
  const question: DnsMessage["question"] = [];
  for (let i = 0; i < qd; i++) {
    const name = r.name();
    const t = r.u16();
    r.u16();
    question.push({ name, type: TYPE_NAMES.get(t) ?? `TYPE${t}` });
  }
  const answer: RR[] = [], authority: RR[] = [];
  for (let i = 0; i < an; i++) answer.push(readRR(r));
  for (let i = 0; i < ns; i++) authority.push(readRR(r));
  return { id, flags, rcode: RCODES[flags & 0xf] ?? `RCODE${flags & 0xf}`, truncated: (flags & 0x0200) !== 0, question, answer, authority };
}

/** base64url without padding (RFC 8484 §4.1 GET ``dns`` parameter). */
export function base64url(b: Uint8Array): string {
  let s = "";
  for (const x of b) s += String.fromCharCode(x);
  return btoa(s).replace(/\+/g, "-").replace(/\//g, "_").replace(/=+$/, "");
}
