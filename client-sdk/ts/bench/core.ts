/**
 * Benchmarks shared by Node and the browser (bench/ts_bench.py runs both): selector + stitcher
 * time per cycle, and discovery time cold and warm against a DoH endpoint.
 *
 * One cycle is bench/client_bench.py's: every service gets one answer; the selector scores them
 * all and picks the best; the stitcher updates every service's map-from-VIO and the transform
 * from the best service to each other one (what Session.step does).
 */
import { Selector } from "../src/client/selector.js";
import { Stitcher } from "../src/client/stitcher.js";
import { configFromDict, createDiscoverer } from "../src/client/config.js";
import { MemoryVersionStore } from "../src/protocol/verify.js";
import { Policy } from "../src/client/policy.js";

export interface CycleData {
  services: number;
  window: number;
  cycles: number; // steady-state cycles (after `window` warm-up cycles)
  frames: { vio: number[]; answers: number[][] }[];
}

const now = (): number => performance.now();

function runOnce(d: CycleData): { total: number; selector: number; stitcher: number } {
  const sel = new Selector({ window: Math.max(d.window, 3), minFrames: 3 });
  const st = new Stitcher({ window: d.window });
  const ids = Array.from({ length: d.services }, (_, i) => `s${i}`);
  let tSel = 0, tSt = 0;
  d.frames.forEach((f, k) => {
    const t0 = now();
    ids.forEach((sid, i) => sel.add(sid, k, f.vio, f.answers[i]!, 0.8));
    const best = sel.best();
    const t1 = now();
    ids.forEach((sid, i) => st.add(sid, f.vio, f.answers[i]!));
    const b = best ? best.serviceId : ids[0]!;
    for (const sid of ids) {
      st.mapFromVio(sid);
      if (sid !== b) st.transform(b, sid);
    }
    const t2 = now();
    if (k >= d.window) {
      tSel += t1 - t0;
      tSt += t2 - t1;
    }
  });
  return { total: (tSel + tSt) / d.cycles, selector: tSel / d.cycles, stitcher: tSt / d.cycles };
}

/** Per-cycle milliseconds (best of ``repeats`` runs; each run's cycles timed one by one). */
export function benchCycle(d: CycleData, repeats = 7): { total_ms: number; selector_ms: number; stitcher_ms: number } {
  for (let w = 0; w < 3; w++) runOnce(d); // warm the JIT
  let best = { total: Infinity, selector: Infinity, stitcher: Infinity };
  for (let r = 0; r < repeats; r++) {
    const x = runOnce(d);
    if (x.total < best.total) best = x;
  }
  const r4 = (x: number) => Math.round(x * 1e4) / 1e4;
  return { total_ms: r4(best.total), selector_ms: r4(best.selector), stitcher_ms: r4(best.stitcher) };
}

export interface DiscoveryBench {
  config: unknown; // a client configuration (configFromDict)
  lat: number;
  lon: number;
  radius_m: number;
  repeats: number;
  https_only?: boolean; // false for the demo federation (plain-http nodes on loopback addresses)
}

const median = (xs: number[]): number => {
  const s = [...xs].sort((a, b) => a - b);
  return s.length % 2 ? s[(s.length - 1) / 2]! : (s[s.length / 2 - 1]! + s[s.length / 2]!) / 2;
};

/** Cold: a new discoverer (empty DNS cache, no manifest seen); warm: the same one again. */
export async function benchDiscovery(b: DiscoveryBench): Promise<Record<string, number | string[]>> {
  const cfg = await configFromDict(b.config);
  const policy = new Policy({ httpsOnly: b.https_only ?? true });
  const cold: number[] = [], warm: number[] = [];
  let services: string[] = [], sentCold = 0, sentWarm = 0;
  for (let r = 0; r < b.repeats; r++) {
    const d = createDiscoverer(cfg, { versionStore: () => new MemoryVersionStore() });
    const t0 = now();
    const res = await d.discover(b.lat, b.lon, b.radius_m, policy);
    cold.push(now() - t0);
    sentCold = res.dnsSent;
    services = res.services.map((s) => s.serviceId).sort();
    for (let w = 0; w < 3; w++) {
      const t1 = now();
      const again = await d.discover(b.lat, b.lon, b.radius_m, policy);
      warm.push(now() - t1);
      sentWarm = again.dnsSent;
    }
  }
  const r2 = (x: number) => Math.round(x * 100) / 100;
  return {
    cold_ms_median: r2(median(cold)), cold_ms_min: r2(Math.min(...cold)), warm_ms_median: r2(median(warm)),
    warm_ms_min: r2(Math.min(...warm)), dns_queries_cold: sentCold, dns_queries_warm: sentWarm, services, runs: cold.length,
  };
}
