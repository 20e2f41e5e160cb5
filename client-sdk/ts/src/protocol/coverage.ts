/**
 * Coverage polygons (GeoJSON, RFC 7946) and their validation (docs/protocol.md §3), as
 * openflame.protocol.coverage, and the client's local filter of §5 (``coverageMeetsCircle``).
 *
 * Geometry is planar in (lon, lat). Validity follows the OGC rules GEOS (shapely) checks: rings
 * that do not cross or touch themselves, rings of one polygon that cross nowhere, holes inside
 * their shell, the polygons of a MultiPolygon with disjoint interiors; then a non-zero area.
 */
import { CoverageError } from "./errors.js";
import { EARTH_RADIUS_M, effectiveRadiusM } from "./covering.js";

export const MAX_COVERAGE_VERTICES = 4096;

export type Pt = [number, number];
export type Ring = Pt[];
export type PolygonRings = Ring[]; // shell first, then holes
/** A parsed coverage: polygons in (lon, lat) degrees. */
export interface Shape {
  polygons: PolygonRings[];
}

function checkPositions(coords: unknown, path: string): void {
  if (!Array.isArray(coords) || coords.length < 4) throw new CoverageError(`${path}: a linear ring needs at least 4 positions`);
  coords.forEach((pos, i) => {
    if (!Array.isArray(pos) || pos.length < 2 || pos.length > 3) {
      throw new CoverageError(`${path}[${i}]: a position is [lon, lat] or [lon, lat, alt]`);
    }
    if (!pos.every((v) => typeof v === "number")) throw new CoverageError(`${path}[${i}]: coordinates must be numbers`);
    if (!pos.every((v) => Number.isFinite(v))) throw new CoverageError(`${path}[${i}]: coordinates must be finite`);
    const [lon, lat] = pos as number[];
    if (!(lon! >= -180 && lon! <= 180)) throw new CoverageError(`${path}[${i}]: longitude ${lon} is outside [-180, 180]`);
    if (!(lat! >= -90 && lat! <= 90)) throw new CoverageError(`${path}[${i}]: latitude ${lat} is outside [-90, 90]`);
  });
  const a = coords[0] as number[], b = coords[coords.length - 1] as number[];
  if (a[0] !== b[0] || a[1] !== b[1]) throw new CoverageError(`${path}: the ring is not closed (first and last positions differ)`);
}

function checkPolygonCoords(rings: unknown, path: string): void {
  if (!Array.isArray(rings) || rings.length === 0) throw new CoverageError(`${path}: a Polygon needs at least one linear ring`);
  rings.forEach((r, j) => checkPositions(r, `${path}[${j}]`));
}

function extractGeometry(obj: unknown): { type: "Polygon" | "MultiPolygon"; coordinates: unknown } {
  if (typeof obj !== "object" || obj === null || !("type" in obj)) throw new CoverageError("coverage must be a GeoJSON object with a 'type'");
  const o = obj as Record<string, unknown>;
  const kind = o["type"];
  if (kind === "Feature") return extractGeometry(o["geometry"]);
  if (kind === "FeatureCollection") {
    const feats = o["features"];
    if (!Array.isArray(feats) || feats.length === 0) throw new CoverageError("FeatureCollection has no features");
    const polys: unknown[] = [];
    for (const f of feats) {
      const g = extractGeometry(f);
      if (g.type === "Polygon") polys.push(g.coordinates);
      else polys.push(...(g.coordinates as unknown[]));
    }
    return { type: "MultiPolygon", coordinates: polys };
  }
  if (kind !== "Polygon" && kind !== "MultiPolygon") {
    throw new CoverageError(`coverage must be a Polygon or MultiPolygon, got ${JSON.stringify(kind)}`);
  }
  if (!("coordinates" in o)) throw new CoverageError(`${kind} has no 'coordinates'`);
  return { type: kind, coordinates: o["coordinates"] };
}

/** Validate a GeoJSON Polygon, MultiPolygon, Feature or FeatureCollection of polygons. */
export function parseCoverage(obj: unknown): Shape {
  const geo = extractGeometry(obj);
  let parts: unknown[];
  if (geo.type === "Polygon") {
    checkPolygonCoords(geo.coordinates, "coordinates");
    parts = [geo.coordinates];
  } else {
    const c = geo.coordinates;
    if (!Array.isArray(c) || c.length === 0) throw new CoverageError("MultiPolygon needs at least one polygon");
    c.forEach((p, k) => checkPolygonCoords(p, `coordinates[${k}]`));
    parts = c;
  }
  const polygons: PolygonRings[] = (parts as number[][][][]).map((poly) => poly.map((ring) => ring.map((p) => [p[0]!, p[1]!] as Pt)));
  const n = polygons.reduce((a, p) => a + p.reduce((b, r) => b + r.length, 0), 0);
  if (n > MAX_COVERAGE_VERTICES) throw new CoverageError(`coverage has ${n} vertices; the limit is ${MAX_COVERAGE_VERTICES}`);
  polygons.forEach((poly, k) => {
    const lons = poly[0]!.map((p) => p[0]);
    if (Math.max(...lons) - Math.min(...lons) > 180) {
      throw new CoverageError(
        `polygon ${k} spans more than 180 degrees of longitude: if it crosses the antimeridian, ` +
          "cut it into a MultiPolygon at +/-180 (RFC 7946 section 3.1.9)",
      );
    }
  });
  const why = invalidity(polygons);
  if (why) throw new CoverageError(`coverage is not a valid polygon: ${why}`);
  if (polygons.reduce((a, p) => a + polygonArea(p), 0) <= 0) throw new CoverageError("coverage has zero area");
  return { polygons };
}

// ---------------------------------------------------------------------------- validity

function dedupe(r: Ring): Ring {
  const out: Ring = [];
  for (const p of r) {
    const q = out[out.length - 1];
    if (!q || q[0] !== p[0] || q[1] !== p[1]) out.push(p);
  }
  return out;
}

const orient = (a: Pt, b: Pt, c: Pt): number => {
  const v = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
  return v > 0 ? 1 : v < 0 ? -1 : 0;
};
const onSeg = (a: Pt, b: Pt, p: Pt): boolean =>
  Math.min(a[0], b[0]) <= p[0] && p[0] <= Math.max(a[0], b[0]) && Math.min(a[1], b[1]) <= p[1] && p[1] <= Math.max(a[1], b[1]);

/** 0: disjoint; 1: they touch (an endpoint on the other, or collinear in one point); 2: they
 * cross properly or overlap along a stretch. */
function segRelation(a: Pt, b: Pt, c: Pt, d: Pt): 0 | 1 | 2 {
  const o1 = orient(a, b, c), o2 = orient(a, b, d), o3 = orient(c, d, a), o4 = orient(c, d, b);
  if (o1 * o2 < 0 && o3 * o4 < 0) return 2;
  if (o1 === 0 && o2 === 0) {
    // collinear: overlap length
    const ax = a[0] !== b[0] ? 0 : 1;
    const lo = Math.max(Math.min(a[ax]!, b[ax]!), Math.min(c[ax]!, d[ax]!));
    const hi = Math.min(Math.max(a[ax]!, b[ax]!), Math.max(c[ax]!, d[ax]!));
    if (lo > hi) return 0;
    return lo === hi ? 1 : 2;
  }
  if ((o1 === 0 && onSeg(a, b, c)) || (o2 === 0 && onSeg(a, b, d)) || (o3 === 0 && onSeg(c, d, a)) || (o4 === 0 && onSeg(c, d, b))) return 1;
  return 0;
}

interface Seg {
  a: Pt;
  b: Pt;
  ring: number; // global ring index
  i: number; // index in its ring
  n: number; // segments in its ring
  minx: number;
  maxx: number;
}

const fmtPt = (p: Pt): string => `[${p[0]} ${p[1]}]`;

function crossingPoint(a: Pt, b: Pt, c: Pt, d: Pt): Pt {
  const den = (a[0] - b[0]) * (c[1] - d[1]) - (a[1] - b[1]) * (c[0] - d[0]);
  if (den === 0) return a;
  const t = ((a[0] - c[0]) * (c[1] - d[1]) - (a[1] - c[1]) * (c[0] - d[0])) / den;
  return [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
}

function invalidity(polygons: PolygonRings[]): string | null {
  const rings: Ring[] = [];
  const owner: number[] = [];
  const isShell: boolean[] = [];
  for (let k = 0; k < polygons.length; k++) {
    const poly = polygons[k]!;
    for (let j = 0; j < poly.length; j++) {
      const r = dedupe(poly[j]!);
      if (r.length < 4) return `Too few points${fmtPt(r[0]!)}`;
      rings.push(r);
      owner.push(k);
      isShell.push(j === 0);
    }
  }
  const segs: Seg[] = [];
  rings.forEach((r, ri) => {
    for (let i = 0; i + 1 < r.length; i++) {
      const a = r[i]!, b = r[i + 1]!;
      segs.push({ a, b, ring: ri, i, n: r.length - 1, minx: Math.min(a[0], b[0]), maxx: Math.max(a[0], b[0]) });
    }
  });
  segs.sort((s, t) => s.minx - t.minx);
  for (let x = 0; x < segs.length; x++) {
    const s = segs[x]!;
    const sminy = Math.min(s.a[1], s.b[1]), smaxy = Math.max(s.a[1], s.b[1]);
    for (let y = x + 1; y < segs.length && segs[y]!.minx <= s.maxx; y++) {
      const t = segs[y]!;
      if (Math.max(t.a[1], t.b[1]) < sminy || Math.min(t.a[1], t.b[1]) > smaxy) continue;
      const rel = segRelation(s.a, s.b, t.a, t.b);
      if (rel === 0) continue;
      if (s.ring === t.ring) {
        const gap = Math.abs(s.i - t.i);
        const adjacent = gap === 1 || gap === s.n - 1;
        if (adjacent && rel === 1) continue; // the shared vertex
        return `${adjacent ? "Self-intersection" : rel === 1 ? "Ring Self-intersection" : "Self-intersection"}${fmtPt(crossingPoint(s.a, s.b, t.a, t.b))}`;
      }
      if (rel === 2) return `Self-intersection${fmtPt(crossingPoint(s.a, s.b, t.a, t.b))}`;
    }
  }
  // Holes inside their shell and outside each other; polygons' interiors disjoint.
  for (let r = 0; r < rings.length; r++) {
    const p = interiorProbe(rings[r]!);
    for (let q = 0; q < rings.length; q++) {
      if (q === r) continue;
      const inside = pointInRing(p, rings[q]!);
      if (owner[q] === owner[r]) {
        if (!isShell[r] && isShell[q] && !inside) return `Hole lies outside shell${fmtPt(p)}`;
        if (!isShell[r] && !isShell[q] && inside) return `Holes are nested${fmtPt(p)}`;
      } else if (isShell[r] && isShell[q] && inside) {
        // r's shell starts inside q's shell: fine only if it lies in one of q's holes
        const inHole = rings.some((h, hi) => owner[hi] === owner[q] && !isShell[hi] && pointInRing(p, h));
        if (!inHole) return `Self-intersection${fmtPt(p)}`;
      }
    }
  }
  return null;
}

/** A point just inside the ring near its first edge's midpoint, for containment tests. */
function interiorProbe(r: Ring): Pt {
  // the midpoint of the first edge: on r's boundary and, where rings only touch at vertices,
  // not on the other rings' boundaries
  const a = r[0]!, b = r[1]!;
  return [(a[0] + b[0]) / 2, (a[1] + b[1]) / 2];
}

/** Even-odd test; points on the boundary count as outside. */
export function pointInRing(p: Pt, r: Ring): boolean {
  let inside = false;
  for (let i = 0, j = r.length - 1; i < r.length; j = i++) {
    const a = r[i]!, b = r[j]!;
    if (a[1] > p[1] !== b[1] > p[1]) {
      const x = ((b[0] - a[0]) * (p[1] - a[1])) / (b[1] - a[1]) + a[0];
      if (p[0] < x) inside = !inside;
    }
  }
  return inside;
}

function ringArea(r: Ring): number {
  let s = 0;
  for (let i = 0; i + 1 < r.length; i++) s += r[i]![0] * r[i + 1]![1] - r[i + 1]![0] * r[i]![1];
  return Math.abs(s) / 2;
}

function polygonArea(p: PolygonRings): number {
  return ringArea(p[0]!) - p.slice(1).reduce((a, h) => a + ringArea(h), 0);
}

// ---------------------------------------------------------------------------- distances

function segDist(px: number, py: number, ax: number, ay: number, bx: number, by: number): number {
  const dx = bx - ax, dy = by - ay;
  const L = dx * dx + dy * dy;
  let t = L > 0 ? ((px - ax) * dx + (py - ay) * dy) / L : 0;
  t = Math.max(0, Math.min(1, t));
  return Math.hypot(px - (ax + t * dx), py - (ay + t * dy));
}

/** Distance (m) from a fix to a coverage (0 inside), on a local equirectangular plane at the fix. */
export function coverageDistanceM(shape: Shape, lat: number, lon: number): number {
  const kx = (Math.PI / 180) * EARTH_RADIUS_M * Math.cos((lat * Math.PI) / 180);
  const ky = (Math.PI / 180) * EARTH_RADIUS_M;
  let best = Infinity;
  for (const poly of shape.polygons) {
    const local: Ring[] = poly.map((ring) =>
      ring.map((p) => {
        let dlon = (p[0] - lon + 180) % 360;
        if (dlon < 0) dlon += 360;
        return [(dlon - 180) * kx, (p[1] - lat) * ky] as Pt;
      }),
    );
    let inside = pointInRing([0, 0], local[0]!);
    for (const h of local.slice(1)) if (pointInRing([0, 0], h)) inside = false;
    if (inside) return 0;
    for (const r of local) {
      for (let i = 0; i + 1 < r.length; i++) {
        best = Math.min(best, segDist(0, 0, r[i]![0], r[i]![1], r[i + 1]![0], r[i + 1]![1]));
      }
    }
  }
  return best;
}

export function coverageMeetsCircle(shape: Shape, lat: number, lon: number, radiusM: number): boolean {
  return coverageDistanceM(shape, lat, lon) <= effectiveRadiusM(radiusM);
}

// ---------------------------------------------------------------------------- publication

function boxMeetsPolygon(poly: PolygonRings, minLon: number, minLat: number, maxLon: number, maxLat: number): boolean {
  const shell = poly[0]!;
  // a vertex of the polygon in the closed box
  for (const r of poly) for (const p of r) if (p[0] >= minLon && p[0] <= maxLon && p[1] >= minLat && p[1] <= maxLat) return true;
  const corners: Pt[] = [[minLon, minLat], [maxLon, minLat], [maxLon, maxLat], [minLon, maxLat]];
  const inPoly = (p: Pt): boolean => pointInRing(p, shell) && !poly.slice(1).some((h) => pointInRing(p, h));
  if (corners.some(inPoly)) return true;
  const edges: [Pt, Pt][] = [[corners[0]!, corners[1]!], [corners[1]!, corners[2]!], [corners[2]!, corners[3]!], [corners[3]!, corners[0]!]];
  for (const r of poly) {
    for (let i = 0; i + 1 < r.length; i++) {
      for (const [a, b] of edges) if (segRelation(r[i]!, r[i + 1]!, a, b) !== 0) return true;
    }
  }
  // the box's centre inside (a box wholly inside a polygon with corners on a hole's edge)
  return inPoly([(minLon + maxLon) / 2, (minLat + maxLat) / 2]);
}

export function shapeMeetsBox(shape: Shape, b: { minLat: number; minLon: number; maxLat: number; maxLon: number }): boolean {
  return shape.polygons.some((p) => boxMeetsPolygon(p, b.minLon, b.minLat, b.maxLon, b.maxLat));
}
