/** A small validator in the style of the reference's pydantic models: each check names the
 * field path (``map.up: ...``), unknown fields are refused. */
import { ValidationError } from "./errors.js";

export type Obj = Record<string, unknown>;

export function fail(loc: string, msg: string): never {
  throw new ValidationError(loc ? `${loc}: ${msg}` : msg);
}

export function obj(v: unknown, loc: string, fields: string[]): Obj {
  if (typeof v !== "object" || v === null || Array.isArray(v)) fail(loc, "Input should be a valid dictionary or object");
  for (const k of Object.keys(v)) if (!fields.includes(k)) fail(loc ? `${loc}.${k}` : k, "Extra inputs are not permitted");
  return v as Obj;
}

export function req(o: Obj, k: string, loc: string): unknown {
  if (!(k in o)) fail(join(loc, k), "Field required");
  return o[k];
}

export const join = (loc: string, k: string | number): string => (loc ? `${loc}.${k}` : String(k));

export function str(v: unknown, loc: string, opts: { min?: number; max?: number; pattern?: RegExp } = {}): string {
  if (typeof v !== "string") fail(loc, "Input should be a valid string");
  const n = [...v].length;
  if (opts.min !== undefined && n < opts.min) fail(loc, `String should have at least ${opts.min} characters`);
  if (opts.max !== undefined && n > opts.max) fail(loc, `String should have at most ${opts.max} characters`);
  if (opts.pattern && !opts.pattern.test(v)) fail(loc, `String should match pattern '${opts.pattern.source}'`);
  return v;
}

export function num(v: unknown, loc: string, opts: { ge?: number; le?: number } = {}): number {
  if (typeof v !== "number") fail(loc, "Input should be a valid number");
  if (opts.ge !== undefined && !(v >= opts.ge)) fail(loc, `Input should be greater than or equal to ${opts.ge}`);
  if (opts.le !== undefined && !(v <= opts.le)) fail(loc, `Input should be less than or equal to ${opts.le}`);
  return v;
}

/** A finite number (pydantic's ``allow_inf_nan=False``). */
export function finite(v: unknown, loc: string): number {
  const x = num(v, loc);
  if (!Number.isFinite(x)) fail(loc, "Input should be a finite number");
  return x;
}

/** A body as a reader gets it: an object, or its JSON text. */
export const fromText = (v: unknown): unknown => (typeof v === "string" ? JSON.parse(v) : v);

export function int(v: unknown, loc: string, opts: { ge?: number; le?: number } = {}): number {
  if (typeof v !== "number" || !Number.isInteger(v)) fail(loc, "Input should be a valid integer");
  return num(v, loc, opts);
}

export function bool(v: unknown, loc: string): boolean {
  if (typeof v !== "boolean") fail(loc, "Input should be a valid boolean");
  return v;
}

export function lit<T extends string>(v: unknown, loc: string, allowed: readonly T[]): T {
  if (typeof v !== "string" || !(allowed as readonly string[]).includes(v)) {
    fail(loc, `Input should be ${allowed.map((a) => `'${a}'`).join(" or ")}`);
  }
  return v as T;
}

export function list<T>(v: unknown, loc: string, item: (x: unknown, loc: string) => T, opts: { min?: number; max?: number } = {}): T[] {
  if (!Array.isArray(v)) fail(loc, "Input should be a valid list");
  if (opts.min !== undefined && v.length < opts.min) fail(loc, `List should have at least ${opts.min} item`);
  if (opts.max !== undefined && v.length > opts.max) fail(loc, `List should have at most ${opts.max} items`);
  return v.map((x, i) => item(x, join(loc, i)));
}

export function opt<T>(o: Obj, k: string, loc: string, f: (v: unknown, loc: string) => T): T | null {
  return o[k] === undefined || o[k] === null ? null : f(o[k], join(loc, k));
}
