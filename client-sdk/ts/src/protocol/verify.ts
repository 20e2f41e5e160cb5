/**
 * Manifest verification (docs/protocol.md §9), as openflame.protocol.signing.ManifestVerifier:
 * the same checks in the same order with the same reason codes.
 */
import { fromHex, sha256Hex } from "./bytes.js";
import { canonicalBytes, isPlainObject, strictParse } from "./canonical.js";
import { CanonicalJSONError, ValidationError } from "./errors.js";
import { ed25519Verify, type KeySet } from "./keys.js";
import { MAX_MANIFEST_BYTES, parseManifest, type ServiceManifest } from "./manifest.js";
import { parseTime } from "./timefmt.js";

export const DEFAULT_CLOCK_SKEW_S = 300;
export const MAX_SIGNATURES = 16;

export type RejectReason =
  | "too_large" | "digest_mismatch" | "malformed" | "untrusted_key" | "bad_signature" | "invalid"
  | "wrong_service" | "wrong_registry" | "not_yet_valid" | "expired" | "rollback";

export class ManifestRejected extends Error {
  override name = "ManifestRejected";
  constructor(readonly reason: RejectReason, readonly detail: string) {
    super(`${reason}: ${detail}`);
  }
}

/** Remembers the newest (version, digest) accepted per service, to refuse rollback. */
export interface VersionStore {
  get(serviceId: string): Promise<[number, string] | null> | [number, string] | null;
  put(serviceId: string, version: number, digest: string): Promise<void> | void;
}

export class MemoryVersionStore implements VersionStore {
  private seen = new Map<string, [number, string]>();
  get(serviceId: string): [number, string] | null {
    return this.seen.get(serviceId) ?? null;
  }
  put(serviceId: string, version: number, digest: string): void {
    this.seen.set(serviceId, [version, digest]);
  }
}

export interface Envelope {
  signed: Record<string, unknown>;
  signatures: [string, Uint8Array][];
  message: Uint8Array;
}

export class EnvelopeError extends Error {
  override name = "EnvelopeError";
}

/** The one envelope parser (strict JSON, exactly ``signed`` and 1-16 ``{keyid, sig}``). */
export function parseEnvelope(document: Uint8Array, maxSignatures = MAX_SIGNATURES): Envelope {
  let env: unknown;
  try {
    env = strictParse(document);
  } catch (e) {
    throw new EnvelopeError((e as Error).message);
  }
  if (!isPlainObject(env) || Object.keys(env).length !== 2 || !("signed" in env) || !("signatures" in env)) {
    throw new EnvelopeError("envelope must be an object with exactly 'signed' and 'signatures'");
  }
  const signed = env["signed"], sigs = env["signatures"];
  if (!isPlainObject(signed)) throw new EnvelopeError("'signed' must be an object");
  if (!Array.isArray(sigs) || sigs.length < 1 || sigs.length > maxSignatures) {
    throw new EnvelopeError(`'signatures' must be a list of 1 to ${maxSignatures} entries`);
  }
  const out: [string, Uint8Array][] = [];
  for (const s of sigs) {
    if (
      !isPlainObject(s) || Object.keys(s).length !== 2 || typeof s["keyid"] !== "string" || typeof s["sig"] !== "string" ||
      s["sig"].length !== 128 || !/^[0-9a-f]+$/.test(s["sig"])
    ) {
      throw new EnvelopeError("each signature is {'keyid': hex, 'sig': 128 lowercase hex characters}");
    }
    out.push([s["keyid"], fromHex(s["sig"])]);
  }
  let message: Uint8Array;
  try {
    message = canonicalBytes(signed);
  } catch (e) {
    if (e instanceof CanonicalJSONError) throw new EnvelopeError(e.message);
    throw e;
  }
  return { signed, signatures: out, message };
}

export interface VerifiedManifest {
  manifest: ServiceManifest;
  digest: string;
  keyids: string[];
}

export interface VerifierOptions {
  registry?: string;
  maxBytes?: number;
  versions?: VersionStore;
  clock?: () => Date;
  clockSkewS?: number;
}

export class ManifestVerifier {
  readonly registry: string | null;
  readonly maxBytes: number;
  readonly versions: VersionStore;
  readonly clock: () => Date;
  readonly clockSkewS: number;

  constructor(readonly trusted: KeySet, opts: VerifierOptions = {}) {
    this.registry = opts.registry ? opts.registry.replace(/\.+$/, "").toLowerCase() : null;
    this.maxBytes = opts.maxBytes ?? MAX_MANIFEST_BYTES;
    this.versions = opts.versions ?? new MemoryVersionStore();
    this.clock = opts.clock ?? (() => new Date());
    this.clockSkewS = opts.clockSkewS ?? DEFAULT_CLOCK_SKEW_S;
  }

  async verify(document: Uint8Array, expect: { sha256?: string | null; serviceId?: string | null } = {}): Promise<VerifiedManifest> {
    if (document.length > this.maxBytes) {
      throw new ManifestRejected("too_large", `${document.length} bytes exceeds the ${this.maxBytes}-byte limit`);
    }
    const digest = await sha256Hex(document);
    if (expect.sha256 != null && digest !== expect.sha256.toLowerCase()) {
      throw new ManifestRejected("digest_mismatch", `document SHA-256 ${digest} differs from DNS ${expect.sha256}`);
    }
    let env: Envelope;
    try {
      env = parseEnvelope(document);
    } catch (e) {
      if (e instanceof EnvelopeError) throw new ManifestRejected("malformed", e.message);
      throw e;
    }
    const now = this.clock();
    const good = await this.checkSignatures(env.message, env.signatures, now);
    let m: ServiceManifest;
    try {
      m = parseManifest(env.signed);
    } catch (e) {
      if (e instanceof ValidationError) throw new ManifestRejected("invalid", e.message);
      throw e;
    }
    if (expect.serviceId != null && m.service_id !== expect.serviceId) {
      throw new ManifestRejected("wrong_service", `manifest is for '${m.service_id}', DNS named '${expect.serviceId}'`);
    }
    if (this.registry !== null && m.registry !== this.registry) {
      throw new ManifestRejected("wrong_registry", `manifest is from '${m.registry}', not '${this.registry}'`);
    }
    const skew = this.clockSkewS * 1000;
    if (parseTime(m.issued).getTime() > now.getTime() + skew) {
      throw new ManifestRejected("not_yet_valid", `issued ${m.issued} is in the future`);
    }
    if (parseTime(m.expires).getTime() <= now.getTime() - skew) {
      throw new ManifestRejected("expired", `expired at ${m.expires}`);
    }
    const seen = await this.versions.get(m.service_id);
    if (seen) {
      const [lastVersion, lastDigest] = seen;
      if (m.version < lastVersion) {
        throw new ManifestRejected("rollback", `version ${m.version} is older than ${lastVersion} seen before`);
      }
      if (m.version === lastVersion && digest !== lastDigest) {
        throw new ManifestRejected("rollback", `version ${m.version} seen before with other content`);
      }
    }
    await this.versions.put(m.service_id, m.version, digest);
    return { manifest: m, digest, keyids: good };
  }

  private async checkSignatures(message: Uint8Array, sigs: [string, Uint8Array][], now: Date): Promise<string[]> {
    const good: string[] = [];
    let trustedSeen = false;
    for (const [keyid, sig] of sigs) {
      const tk = this.trusted.keys.get(keyid);
      if (!tk || good.includes(keyid)) continue;
      if (tk.expires && tk.expires.getTime() <= now.getTime()) continue;
      trustedSeen = true;
      if (await ed25519Verify(tk.key.keyval.public, sig, message)) good.push(keyid);
    }
    if (good.length >= this.trusted.threshold) return good;
    if (!trustedSeen) throw new ManifestRejected("untrusted_key", "no signature is by a trusted, unexpired registry key");
    throw new ManifestRejected("bad_signature", `${good.length} valid signatures from trusted keys, ${this.trusted.threshold} needed`);
  }
}
