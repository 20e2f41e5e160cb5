/**
 * Ed25519 public keys, key ids and key sets (docs/protocol.md §7), as openflame.protocol.keys.
 *
 * Verification uses WebCrypto's Ed25519 (Node 20, Chromium 137+, Safari 17+, Firefox 129+) and
 * falls back to @noble/ed25519 in its strict RFC 8032 mode (``zip215: false``, the rules of
 * OpenSSL, which the Python reference uses) where the platform lacks it.
 */
import * as noble from "@noble/ed25519";
import { fromHex, sha256Hex, utf8 } from "./bytes.js";
import { canonicalString, isPlainObject } from "./canonical.js";
import { KeyFormatError } from "./errors.js";
import { parseTime } from "./timefmt.js";

const HEX64 = /^[0-9a-f]{64}$/;

export interface PublicKey {
  keytype: "ed25519";
  scheme: "ed25519";
  keyval: { public: string };
}

export function publicKey(publicHex: string): PublicKey {
  if (!HEX64.test(publicHex)) throw new KeyFormatError("an ed25519 public key is 64 lower-case hex characters");
  return { keytype: "ed25519", scheme: "ed25519", keyval: { public: publicHex } };
}

export function publicKeyFromDict(d: unknown): PublicKey {
  if (!isPlainObject(d) || !isPlainObject(d["keyval"]) || !("public" in d["keyval"]) || !("keytype" in d) || !("scheme" in d)) {
    throw new KeyFormatError("public key object lacks a field");
  }
  if (d["keytype"] !== "ed25519" || d["scheme"] !== "ed25519") {
    throw new KeyFormatError(`unsupported key type ${String(d["keytype"])}/${String(d["scheme"])}; only ed25519`);
  }
  return publicKey(String(d["keyval"]["public"]));
}

export async function keyId(key: PublicKey): Promise<string> {
  return sha256Hex(utf8(canonicalString({ keytype: key.keytype, scheme: key.scheme, keyval: { public: key.keyval.public } })));
}

let webCrypto: boolean | undefined;

/** Whether this platform's WebCrypto has Ed25519 (probed once with RFC 8032 TEST 1). */
export async function hasWebCryptoEd25519(): Promise<boolean> {
  if (webCrypto === undefined) {
    try {
      const pub = fromHex("d75a980182b10ab7d54bfed3c964073a0ee172f3daa62325af021a68f707511a");
      const sig = fromHex(
        "e5564300c360ac729086e2cc806e828a84877f1eb8e5d974d873e065224901555fb8821590a33bacc61e39701cf9b46bd25bf5f0595bbe24655141438e7a100b",
      );
      const k = await crypto.subtle.importKey("raw", pub as BufferSource, { name: "Ed25519" }, false, ["verify"]);
      webCrypto = await crypto.subtle.verify({ name: "Ed25519" }, k, sig as BufferSource, new Uint8Array(0));
    } catch {
      webCrypto = false;
    }
  }
  return webCrypto;
}

/** For tests: force the pure-JavaScript path (false) or re-probe (undefined). */
export function setWebCryptoEd25519(v: boolean | undefined): void {
  webCrypto = v;
}

export async function ed25519Verify(publicHex: string, signature: Uint8Array, message: Uint8Array): Promise<boolean> {
  if (signature.length !== 64) return false;
  const pub = fromHex(publicHex);
  if (await hasWebCryptoEd25519()) {
    try {
      const k = await crypto.subtle.importKey("raw", pub as BufferSource, { name: "Ed25519" }, false, ["verify"]);
      return await crypto.subtle.verify({ name: "Ed25519" }, k, signature as BufferSource, message as BufferSource);
    } catch {
      return false; // an invalid point is a failed verification, as in OpenSSL
    }
  }
  try {
    return await noble.verifyAsync(signature, message, pub, { zip215: false });
  } catch {
    return false;
  }
}

export interface TrustedKey {
  key: PublicKey;
  expires: Date | null;
}

export interface KeySet {
  keys: Map<string, TrustedKey>;
  threshold: number;
}

export async function keySetFromDict(d: unknown): Promise<KeySet> {
  if (!isPlainObject(d) || !Array.isArray(d["keys"])) throw new KeyFormatError("a key set is an object with a 'keys' list");
  const threshold = d["threshold"] ?? 1;
  if (typeof threshold !== "number" || !Number.isInteger(threshold) || threshold < 1) {
    throw new KeyFormatError("key set threshold must be an integer >= 1");
  }
  const keys = new Map<string, TrustedKey>();
  for (const entry of d["keys"]) {
    const key = publicKeyFromDict(entry);
    const id = await keyId(key);
    const e = entry as Record<string, unknown>;
    if (e["keyid"] !== undefined && e["keyid"] !== null && e["keyid"] !== id) {
      throw new KeyFormatError(`key set entry says keyid '${String(e["keyid"])}' but the key's id is ${id}`);
    }
    keys.set(id, { key, expires: e["expires"] ? parseTime(String(e["expires"])) : null });
  }
  if (keys.size < threshold) throw new KeyFormatError(`key set has ${keys.size} keys, fewer than its threshold ${threshold}`);
  return { keys, threshold };
}
