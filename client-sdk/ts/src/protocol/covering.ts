/**
 * Discovery query cells (docs/protocol.md §5), as openflame.protocol.covering.query_cells:
 * every precision-P cell whose closed box is within the effective radius of the fix (exact
 * great-circle distance to the box on a sphere), plus all their ancestors.
 */
import { QueryTooLarge } from "./errors.js";
import * as geocell from "./geocell.js";

export const DEFAULT_PRECISION = 7;
export const DEFAULT_MAX_QUERY_CELLS = 256;
export const MAX_QUERY_RADIUS_M = 5000.0;
export const GUARANTEED_RADIUS_M = 500.0;
export const EARTH_RADIUS_M = 6_371_008.8;
export const RADIUS_MARGIN_REL = 0.006;
export const RADIUS_MARGIN_ABS_M = 1.0;

export interface QueryPlan {
  precision: number;
  cells: string[]; // the cells at the precision, sorted
  ancestors: string[]; // every proper prefix, shortest first
  allCells: string[]; // ancestors then cells
}

const RAD = Math.PI / 180;

function hav(lat1: number, lon1: number, lat2: number, lon2: number): number {
  const a = Math.sin((lat2 - lat1) / 2), b = Math.sin((lon2 - lon1) / 2);
  const s = a * a + Math.cos(lat1) * Math.cos(lat2) * b * b;
  return 2 * Math.asin(Math.sqrt(Math.min(Math.max(s, 0), 1)));
}

/** Exact great-circle distance (m) from a point to a closed lon/lat box. */
export function distanceToBoxM(lat: number, lon: number, box: geocell.CellBounds): number {
  const pLat = lat * RAD, pLon = lon * RAD;
  const la1 = box.minLat * RAD, lo1 = box.minLon * RAD, la2 = box.maxLat * RAD, lo2 = box.maxLon * RAD;
  const twoPi = 2 * Math.PI;
  let rel = (pLon - lo1) % twoPi;
  if (rel < 0) rel += twoPi; // numpy's mod: the sign of the divisor
  const width = lo2 - lo1;
  const lonInside = rel <= width + 1e-15;
  const latInside = pLat >= la1 && pLat <= la2;
  let d = Infinity;
  for (const edgeLat of [la1, la2]) {
    for (const lo of [lo1, lo2, lonInside ? pLon : lo1]) d = Math.min(d, hav(pLat, pLon, edgeLat, lo));
  }
  for (const edgeLon of [lo1, lo2]) {
    const phi = Math.atan2(Math.sin(pLat), Math.cos(pLat) * Math.cos(edgeLon - pLon));
    const inside = phi >= la1 && phi <= la2;
    for (const la of [la1, la2, inside ? phi : la1]) d = Math.min(d, hav(pLat, pLon, la, edgeLon));
  }
  if (lonInside && latInside) d = 0;
  return d * EARTH_RADIUS_M;
}

export function effectiveRadiusM(radiusM: number): number {
  return radiusM * (1.0 + RADIUS_MARGIN_REL) + RADIUS_MARGIN_ABS_M;
}

const fmt0 = (x: number): string => x.toFixed(0);

export function queryCells(
  lat: number, lon: number, radiusM: number,
  precision = DEFAULT_PRECISION, maxCells = DEFAULT_MAX_QUERY_CELLS,
): QueryPlan {
  if (!(lat >= -90 && lat <= 90) || !(lon >= -180 && lon <= 180)) {
    throw new RangeError(`fix (${lat}, ${lon}) is outside lat [-90, 90] / lon [-180, 180]`);
  }
  if (!Number.isFinite(radiusM) || radiusM < 0) {
    throw new RangeError(`accuracy radius must be a finite number >= 0, got ${radiusM}`);
  }
  if (radiusM > MAX_QUERY_RADIUS_M) {
    throw new QueryTooLarge(
      `accuracy radius ${fmt0(radiusM)} m exceeds the ${fmt0(MAX_QUERY_RADIUS_M)} m limit ` +
        "of DNS discovery; use the registry's HTTP discovery",
    );
  }
  if (!Number.isInteger(precision) || precision < 1 || precision > geocell.MAX_PRECISION) {
    throw new RangeError(`precision must be 1..${geocell.MAX_PRECISION}`);
  }
  const r = effectiveRadiusM(radiusM);
  const levels: string[][] = [];
  let level = [""];
  for (let p = 0; p < precision; p++) {
    const cand = level.flatMap((parent) => geocell.children(parent));
    level = cand.filter((c) => distanceToBoxM(lat, lon, geocell.bounds(c)) <= r);
    if (level.length > maxCells) {
      throw new QueryTooLarge(
        `a ${fmt0(radiusM)} m circle at (${lat.toFixed(5)}, ${lon.toFixed(5)}) needs more than ` +
          `${maxCells} cells at precision ${precision}; use the registry's HTTP discovery or a smaller radius`,
        level.length,
      );
    }
    levels.push(level);
  }
  const ancestors = levels.slice(0, -1).flatMap((l) => [...l].sort());
  const cells = [...levels[levels.length - 1]!].sort();
  return { precision, cells, ancestors, allCells: [...ancestors, ...cells] };
}

export const DEFAULT_MAX_PUBLISH_CELLS = 128;

/** The cells a registry publishes a coverage at (§4): the deepest precision <= P within the cap. */
export function coverPolygon(
  shape: import("./coverage.js").Shape, meets: (s: import("./coverage.js").Shape, b: geocell.CellBounds) => boolean,
  precision = DEFAULT_PRECISION, maxCells = DEFAULT_MAX_PUBLISH_CELLS,
): { precision: number; cells: string[] } {
  let best: { precision: number; cells: string[] } | null = null;
  let level = [""];
  for (let p = 1; p <= precision; p++) {
    const cand = level.flatMap((parent) => geocell.children(parent));
    level = cand.filter((c) => meets(shape, geocell.bounds(c)));
    if (level.length > maxCells) break;
    best = { precision: p, cells: [...level].sort() };
  }
  if (!best) throw new RangeError(`coverage meets more than ${maxCells} cells even at precision 1; split it or raise the cap`);
  return best;
}
