/** Node side of bench/ts_bench.py: reads the job (JSON) on stdin, prints the results (JSON). */
import { readFileSync } from "node:fs";
import { benchCycle, benchDiscovery, type CycleData, type DiscoveryBench } from "./core.js";

const job = JSON.parse(readFileSync(0, "utf-8")) as { cycles: CycleData[]; discovery?: DiscoveryBench };
const out: Record<string, unknown> = { node: process.version };
out["cycles"] = job.cycles.map((d) => ({ services: d.services, window: d.window, ...benchCycle(d) }));
if (job.discovery) out["discovery"] = await benchDiscovery(job.discovery);
process.stdout.write(JSON.stringify(out) + "\n");
