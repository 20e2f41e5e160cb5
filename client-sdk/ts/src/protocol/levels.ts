/**
 * The vertical rule (docs/protocol.md §8.2): whether a device can be on a service's levels. The
 * twin of openflame.protocol.levels; tests/vectors/client_levels.json holds the cases both pass.
 *
 * 1. A service without levels is on every floor: ``unknown``.
 * 2. The app named a level of the service's building: ``meets`` when the service has that
 *    ordinal, else ``excluded`` (a named level says nothing about other buildings).
 * 3. No altitude or no vertical accuracy: ``unknown``.
 * 4. Levels in another datum than the altitude (or ``local-floor``): ``unknown``.
 * 5. ``meets`` when [alt - K vacc, alt + K vacc] meets a level's range, else ``excluded``.
 */
import type { LevelHint } from "./dnssd.js";
import type { Coverage, Level } from "./manifest.js";

export const K_SIGMA = 2.0;
export const MAX_VERTICAL_ACCURACY_M = 1000.0;
export type Datum = "wgs84-ellipsoid" | "egm96-geoid" | "local-floor";
export type Verdict = "meets" | "unknown" | "excluded";

/** A level the app names: a manifest's building id and an ordinal there. */
export interface NamedLevel { building: string; ordinal: number }

/** What the device knows of its height; every field may be absent. ``datum`` defaults to
 * ``wgs84-ellipsoid`` (the W3C Geolocation API's ``altitude``). */
export interface Vertical {
  altitudeM?: number | null;
  verticalAccuracyM?: number | null;
  datum?: Datum;
  level?: NamedLevel | null;
}

export interface LevelVerdict { verdict: Verdict; ordinals: number[]; reason: string }

/** ``[alt - K vacc, alt + K vacc]``, or null when there is no usable altitude. */
export function verticalInterval(d: Vertical): [number, number] | null {
  const a = d.altitudeM, v = d.verticalAccuracyM;
  if (a === undefined || a === null || v === undefined || v === null) return null;
  if (!Number.isFinite(a) || !Number.isFinite(v) || v < 0) throw new RangeError("altitude and vertical accuracy must be finite, the accuracy >= 0");
  if (v > MAX_VERTICAL_ACCURACY_M || (d.datum ?? "wgs84-ellipsoid") === "local-floor") return null;
  return [a - K_SIGMA * v, a + K_SIGMA * v];
}

/** Whether a device can be on a service's levels. */
export function levelVerdict(building: string | null | undefined, levels: Level[] | null | undefined, device?: Vertical | null): LevelVerdict {
  if (!levels || levels.length === 0) return { verdict: "unknown", ordinals: [], reason: "the service declares no levels" };
  const d = device ?? {};
  const named = d.level;
  if (named && building && named.building === building) {
    if (levels.some((l) => l.ordinal === named.ordinal)) {
      return { verdict: "meets", ordinals: [named.ordinal], reason: `the app names level ${named.ordinal} of ${building}` };
    }
    return { verdict: "excluded", ordinals: [], reason: `the app names level ${named.ordinal} of ${building}; the service has levels ${levels.map((l) => l.ordinal).join(", ")}` };
  }
  const iv = verticalInterval(d);
  if (!iv) return { verdict: "unknown", ordinals: [], reason: "the device has no usable altitude" };
  const datum = levels[0]!.altitude.datum, mine = d.datum ?? "wgs84-ellipsoid";
  if (datum !== mine) return { verdict: "unknown", ordinals: [], reason: `the levels are in ${datum}, the altitude in ${mine}` };
  const [lo, hi] = iv;
  const hit = levels.filter((l) => l.altitude.min_m <= hi && lo <= l.altitude.max_m).map((l) => l.ordinal);
  if (hit.length) return { verdict: "meets", ordinals: hit, reason: `altitude ${lo.toFixed(1)}..${hi.toFixed(1)} m meets level(s) ${hit.join(", ")}` };
  return { verdict: "excluded", ordinals: [], reason: `altitude ${lo.toFixed(1)}..${hi.toFixed(1)} m (${datum}) meets none of the service's levels` };
}

/** The service ids the device can be with, same floor first (``meets`` before ``unknown``, each
 * in the given order), and every service's verdict. */
export function keepAndRank(
  services: { id: string; building?: string | null; levels?: Level[] | null }[],
  device?: Vertical | null,
): { kept: string[]; verdicts: Map<string, LevelVerdict> } {
  const verdicts = new Map(services.map((s) => [s.id, levelVerdict(s.building, s.levels, device)] as const));
  const rank = (id: string): number => (verdicts.get(id)!.verdict === "meets" ? 0 : 1);
  const kept = services.map((s) => s.id).filter((id) => verdicts.get(id)!.verdict !== "excluded");
  kept.sort((a, b) => rank(a) - rank(b));
  return { kept, verdicts };
}

/** Whether the DNS level hint alone shows the device cannot be on the service's levels (only
 * when the manifest's levels would be excluded too: the hint is a superset of them). */
export function hintExcludes(hint: LevelHint | null | undefined, device: Vertical | null | undefined): boolean {
  if (!hint || !device) return false;
  const named = device.level;
  if (named && hint.building !== null && named.building === hint.building) {
    return !(hint.ordinalLo! <= named.ordinal && named.ordinal <= hint.ordinalHi!);
  }
  if (named && hint.building === null) return false;
  const iv = verticalInterval(device);
  if (!iv || hint.minM === null || hint.maxM === null || hint.datum !== (device.datum ?? "wgs84-ellipsoid")) return false;
  return iv[1] < hint.minM || hint.maxM < iv[0];
}

/** The DNS level hint of a coverage (what a registry publishes; openflame.protocol.levels.level_hint). */
export function levelHintOfCoverage(c: Coverage): LevelHint | null {
  const lv = c.levels;
  if (!lv || lv.length === 0 || !c.building) return null;
  const datum = lv[0]!.altitude.datum;
  const band = datum === "local-floor"
    ? { minM: null, maxM: null, datum: "wgs84-ellipsoid" }
    : {
        minM: Math.floor(Math.min(...lv.map((l) => l.altitude.min_m)) * 10) / 10,
        maxM: Math.ceil(Math.max(...lv.map((l) => l.altitude.max_m)) * 10) / 10,
        datum,
      };
  return { ...band, building: c.building.id, ordinalLo: lv[0]!.ordinal, ordinalHi: lv[lv.length - 1]!.ordinal };
}

/** The level a pose is on: the building id, the ordinal and the level's name. */
export interface LevelRef { building: string; ordinal: number; name: string }

/** The level of a service a pose is on (openflame.protocol.levels.level_at): by the pose's height
 * when the levels are in its datum (``min_m <= h < max_m``, the top level's ``max_m`` included),
 * else the one level the device's vertical meets, or the service's only level; null otherwise. */
export function levelAt(c: Coverage, heightM: number | null = null, datum = "wgs84-ellipsoid", device: Vertical | null = null): LevelRef | null {
  const b = c.building, lv = c.levels;
  if (!lv || lv.length === 0 || !b) return null;
  if (heightM !== null && Number.isFinite(heightM) && datum === lv[0]!.altitude.datum && datum !== "local-floor") {
    for (let i = 0; i < lv.length; i++) {
      const x = lv[i]!, top = i === lv.length - 1;
      if (x.altitude.min_m <= heightM && (heightM < x.altitude.max_m || (top && heightM <= x.altitude.max_m))) return { building: b.id, ordinal: x.ordinal, name: x.name };
    }
    return null;
  }
  const v = levelVerdict(b.id, lv, device);
  if (v.verdict === "meets" && v.ordinals.length === 1) {
    const x = lv.find((l) => l.ordinal === v.ordinals[0])!;
    return { building: b.id, ordinal: x.ordinal, name: x.name };
  }
  return lv.length === 1 ? { building: b.id, ordinal: lv[0]!.ordinal, name: lv[0]!.name } : null;
}
