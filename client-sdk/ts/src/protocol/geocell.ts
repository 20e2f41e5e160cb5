/**
 * Geohash cells and their DNS names (docs/protocol.md §2), as openflame.protocol.geocell.
 *
 * Cell ``dr5ru7`` under apex ``vps.example.org`` is ``7.u.r.5.r.d.vps.example.org``. Encoding
 * bisects with ``>=`` at the midpoint (as pygeohash's C codec); bounds are dyadic and exact.
 */
import { GeoCellError } from "./errors.js";

export const ALPHABET = "0123456789bcdefghjkmnpqrstuvwxyz";
export const MAX_PRECISION = 12;
const LABEL_RE = /^[a-z0-9_]([a-z0-9-]{0,61}[a-z0-9])?$/;

export interface CellBounds {
  minLat: number;
  minLon: number;
  maxLat: number;
  maxLon: number;
}

const repr = (s: string): string => `'${s}'`;

export function validateGeohash(cell: string): string {
  if (typeof cell !== "string") throw new GeoCellError(`geohash must be a string, got ${typeof cell}`);
  cell = cell.toLowerCase();
  if (cell.length < 1 || cell.length > MAX_PRECISION) {
    throw new GeoCellError(`geohash ${repr(cell)} must have 1 to ${MAX_PRECISION} characters`);
  }
  const bad = [...new Set([...cell].filter((c) => !ALPHABET.includes(c)))].sort();
  if (bad.length) {
    throw new GeoCellError(
      `geohash ${repr(cell)} has characters outside the geohash alphabet: [${bad.map(repr).join(", ")}]`,
    );
  }
  return cell;
}

export function validateApex(apex: string): string {
  apex = apex.trim().replace(/\.+$/, "").toLowerCase();
  if (!apex) throw new GeoCellError("apex must be a non-empty DNS name");
  for (const label of apex.split(".")) {
    if (!LABEL_RE.test(label)) {
      throw new GeoCellError(
        `apex ${repr(apex)}: label ${repr(label)} must be 1-63 of [a-z0-9-], not starting or ending with '-'`,
      );
    }
  }
  if (apex.length + 2 * MAX_PRECISION + 1 > 253) {
    throw new GeoCellError(`apex ${repr(apex)} is too long to hold precision-${MAX_PRECISION} cells`);
  }
  return apex;
}

export function encode(lat: number, lon: number, precision: number): string {
  if (!Number.isInteger(precision) || precision < 1 || precision > MAX_PRECISION) {
    throw new GeoCellError(`precision must be 1..${MAX_PRECISION}, got ${precision}`);
  }
  if (!(lat >= -90 && lat <= 90) || !(lon >= -180 && lon <= 180)) {
    throw new GeoCellError(`point (${lat}, ${lon}) is outside lat [-90, 90] / lon [-180, 180]`);
  }
  let latLo = -90, latHi = 90, lonLo = -180, lonHi = 180;
  let out = "";
  let even = true; // the first bit of the hash is a longitude bit
  let ch = 0, bit = 0;
  while (out.length < precision) {
    if (even) {
      const mid = (lonLo + lonHi) * 0.5;
      if (lon >= mid) { ch = (ch << 1) | 1; lonLo = mid; } else { ch <<= 1; lonHi = mid; }
    } else {
      const mid = (latLo + latHi) * 0.5;
      if (lat >= mid) { ch = (ch << 1) | 1; latLo = mid; } else { ch <<= 1; latHi = mid; }
    }
    even = !even;
    if (++bit === 5) {
      out += ALPHABET[ch];
      ch = 0;
      bit = 0;
    }
  }
  return out;
}

export function bounds(cell: string): CellBounds {
  cell = validateGeohash(cell);
  let latLo = -90, latHi = 90, lonLo = -180, lonHi = 180;
  let even = true;
  for (const c of cell) {
    const v = ALPHABET.indexOf(c);
    for (let m = 16; m >= 1; m >>= 1) {
      if (even) {
        const mid = (lonLo + lonHi) * 0.5;
        if (v & m) lonLo = mid; else lonHi = mid;
      } else {
        const mid = (latLo + latHi) * 0.5;
        if (v & m) latLo = mid; else latHi = mid;
      }
      even = !even;
    }
  }
  return { minLat: latLo, minLon: lonLo, maxLat: latHi, maxLon: lonHi };
}

export function children(cell: string): string[] {
  if (cell) {
    cell = validateGeohash(cell);
    if (cell.length === MAX_PRECISION) throw new GeoCellError(`cell ${repr(cell)} is already at the deepest precision`);
  }
  return [...ALPHABET].map((c) => cell + c);
}

export function ancestors(cell: string): string[] {
  cell = validateGeohash(cell);
  const out: string[] = [];
  for (let i = 1; i < cell.length; i++) out.push(cell.slice(0, i));
  return out;
}

export function cellToName(cell: string, apex: string): string {
  cell = validateGeohash(cell);
  return [...cell].reverse().join(".") + "." + validateApex(apex);
}

export function nameToCell(name: string, apex: string): string {
  apex = validateApex(apex);
  name = name.trim().replace(/\.+$/, "").toLowerCase();
  const suffix = "." + apex;
  if (!name.endsWith(suffix)) throw new GeoCellError(`name ${repr(name)} is not under the apex ${repr(apex)}`);
  const labels = name.slice(0, -suffix.length).split(".");
  if (labels.some((l) => l.length !== 1)) {
    throw new GeoCellError(`name ${repr(name)}: every label below the apex must be one geohash character`);
  }
  return validateGeohash(labels.reverse().join(""));
}
