/**
 * Canonical JSON (RFC 8785, JCS) and strict parsing (docs/protocol.md §7), as
 * openflame.protocol.canonical: duplicate object keys, NaN/Infinity (and numbers that overflow
 * to them), integer literals outside the IEEE double safe range (the reference parses them exactly
 * and then cannot canonicalize them), and bytes that are not UTF-8 are errors.
 * Canonicalization is the ``canonicalize`` package (RFC 8785's reference JavaScript form: ES
 * number serialization and UTF-16 key order).
 */
import canonicalizeModule from "canonicalize";
import { CanonicalJSONError } from "./errors.js";

export type Json = null | boolean | number | string | Json[] | { [k: string]: Json };

const MAX_DEPTH = 512;
// The package is CommonJS (module.exports = serialize); under Node ESM and esbuild the default
// import is that function, which its typings call the default export.
const canonicalize = canonicalizeModule as unknown as (v: unknown) => string | undefined;

export function canonicalString(value: unknown): string {
  checkCanonicalizable(value, 0);
  const s = canonicalize(value);
  if (s === undefined) throw new CanonicalJSONError("value cannot be canonicalized");
  return s;
}

export function canonicalBytes(value: unknown): Uint8Array {
  return new TextEncoder().encode(canonicalString(value));
}

function checkCanonicalizable(v: unknown, depth: number): void {
  if (depth > MAX_DEPTH) throw new CanonicalJSONError("value cannot be canonicalized: nested too deeply");
  if (typeof v === "number") {
    if (!Number.isFinite(v)) throw new CanonicalJSONError(`value cannot be canonicalized: ${v} is not JSON`);
  } else if (Array.isArray(v)) {
    for (const x of v) checkCanonicalizable(x, depth + 1);
  } else if (v !== null && typeof v === "object") {
    for (const x of Object.values(v)) checkCanonicalizable(x, depth + 1);
  } else if (v !== null && typeof v !== "string" && typeof v !== "boolean") {
    throw new CanonicalJSONError(`value cannot be canonicalized: ${typeof v}`);
  }
}

/** Parse JSON bytes strictly (see the module doc). Objects have no prototype surprises: keys
 * such as ``__proto__`` are plain own properties. */
export function strictParse(raw: Uint8Array | string): Json {
  let text: string;
  if (typeof raw === "string") {
    text = raw;
  } else {
    try {
      text = new TextDecoder("utf-8", { fatal: true, ignoreBOM: true }).decode(raw);
    } catch (e) {
      throw new CanonicalJSONError(`not UTF-8: ${(e as Error).message}`);
    }
  }
  return new Parser(text).parseDocument();
}

class Parser {
  private i = 0;
  constructor(private readonly s: string) {}

  fail(what: string): never {
    throw new CanonicalJSONError(`not JSON: ${what} at char ${this.i}`);
  }

  ws(): void {
    const s = this.s;
    while (this.i < s.length) {
      const c = s.charCodeAt(this.i);
      if (c === 0x20 || c === 0x09 || c === 0x0a || c === 0x0d) this.i++;
      else break;
    }
  }

  parseDocument(): Json {
    this.ws();
    const v = this.value(0);
    this.ws();
    if (this.i !== this.s.length) this.fail("extra data");
    return v;
  }

  value(depth: number): Json {
    if (depth > MAX_DEPTH) this.fail("nested too deeply");
    const c = this.s[this.i];
    if (c === "{") return this.object(depth);
    if (c === "[") return this.array(depth);
    if (c === '"') return this.string();
    if (c === "t") return this.literal("true", true);
    if (c === "f") return this.literal("false", false);
    if (c === "n") return this.literal("null", null);
    if (c === "N" || c === "I") this.fail("NaN and Infinity are not JSON");
    if (c === "-" || (c !== undefined && c >= "0" && c <= "9")) return this.number();
    return this.fail("expecting value");
  }

  literal<T extends Json>(word: string, v: T): T {
    if (this.s.startsWith(word, this.i)) {
      this.i += word.length;
      return v;
    }
    return this.fail("expecting value");
  }

  number(): number {
    const re = /-?(0|[1-9][0-9]*)(\.[0-9]+)?([eE][+-]?[0-9]+)?/y;
    re.lastIndex = this.i;
    const m = re.exec(this.s);
    if (!m) this.fail("expecting value");
    if (m[0] === "-" ) this.fail("expecting value");
    this.i += m[0].length;
    const v = Number(m[0]);
    if (!Number.isFinite(v)) this.fail(`number ${m[0]} is not a finite double`);
    if (m[2] === undefined && m[3] === undefined && Math.abs(v) > Number.MAX_SAFE_INTEGER) {
      this.fail(`integer ${m[0]} is outside the IEEE double safe range`);
    }
    return v;
  }

  string(): string {
    const s = this.s;
    this.i++; // opening quote
    let out = "";
    let start = this.i;
    for (;;) {
      if (this.i >= s.length) this.fail("unterminated string");
      const c = s.charCodeAt(this.i);
      if (c === 0x22) {
        out += s.slice(start, this.i);
        this.i++;
        return out;
      }
      if (c < 0x20) this.fail("invalid control character in string");
      if (c === 0x5c) {
        out += s.slice(start, this.i);
        const e = s[this.i + 1];
        const map: Record<string, string> = { '"': '"', "\\": "\\", "/": "/", b: "\b", f: "\f", n: "\n", r: "\r", t: "\t" };
        if (e !== undefined && e in map) {
          out += map[e];
          this.i += 2;
        } else if (e === "u") {
          const hex = s.slice(this.i + 2, this.i + 6);
          if (!/^[0-9a-fA-F]{4}$/.test(hex)) this.fail("invalid \\u escape");
          out += String.fromCharCode(parseInt(hex, 16));
          this.i += 6;
        } else {
          this.fail("invalid escape");
        }
        start = this.i;
      } else {
        this.i++;
      }
    }
  }

  array(depth: number): Json[] {
    this.i++;
    const out: Json[] = [];
    this.ws();
    if (this.s[this.i] === "]") {
      this.i++;
      return out;
    }
    for (;;) {
      this.ws();
      out.push(this.value(depth + 1));
      this.ws();
      const c = this.s[this.i++];
      if (c === "]") return out;
      if (c !== ",") this.fail("expecting ',' or ']'");
    }
  }

  object(depth: number): { [k: string]: Json } {
    this.i++;
    const out: { [k: string]: Json } = {};
    const seen = new Set<string>();
    this.ws();
    if (this.s[this.i] === "}") {
      this.i++;
      return out;
    }
    for (;;) {
      this.ws();
      if (this.s[this.i] !== '"') this.fail("expecting property name");
      const k = this.string();
      if (seen.has(k)) throw new CanonicalJSONError(`duplicate object key '${k}'`);
      seen.add(k);
      this.ws();
      if (this.s[this.i++] !== ":") this.fail("expecting ':'");
      this.ws();
      const v = this.value(depth + 1);
      Object.defineProperty(out, k, { value: v, enumerable: true, writable: true, configurable: true });
      this.ws();
      const c = this.s[this.i++];
      if (c === "}") return out;
      if (c !== ",") this.fail("expecting ',' or '}'");
    }
  }
}

export function isPlainObject(v: unknown): v is { [k: string]: Json } {
  return typeof v === "object" && v !== null && !Array.isArray(v);
}
