/** Timestamps on the wire: RFC 3339, UTC, whole seconds, 'Z' (docs/protocol.md §7). */
export const TIME_RE = /^\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}Z$/;

export function parseTime(s: string): Date {
  if (typeof s !== "string" || !TIME_RE.test(s)) {
    throw new RangeError(`timestamp '${s}' is not RFC 3339 UTC with whole seconds (YYYY-MM-DDTHH:MM:SSZ)`);
  }
  const d = new Date(s);
  // Date accepts 2026-02-30 by rolling over; the Python reference refuses it.
  if (Number.isNaN(d.getTime()) || d.toISOString().slice(0, 19) + "Z" !== s) {
    throw new RangeError(`timestamp '${s}' is not a valid date and time`);
  }
  return d;
}

export function formatTime(d: Date): string {
  return d.toISOString().slice(0, 19) + "Z";
}
