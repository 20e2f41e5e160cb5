/**
 * What every OpenFLAME page shares: element lookup, fetches that turn the servers' ErrorOut
 * bodies (docs/protocol.md §17) into messages a person reads, a status line, number formatting.
 */

export function $<T extends HTMLElement = HTMLElement>(id: string): T {
  const el = document.getElementById(id);
  if (!el) throw new Error(`page element #${id} is missing`);
  return el as T;
}

/** A refused request: the server's ErrorOut code and message, with the HTTP status. */
export class ApiError extends Error {
  override name = "ApiError";
  constructor(readonly status: number, readonly code: string, message: string) {
    super(message);
  }
}

/** The error of a non-2xx answer, from its ErrorOut body when it has one. */
export async function apiError(r: Response, what: string): Promise<ApiError> {
  let code = `http_${r.status}`, message = `${what}: HTTP ${r.status}`;
  try {
    const body = (await r.json()) as { error?: unknown; message?: unknown; status?: unknown };
    if (typeof body.error === "string") code = body.error;
    if (typeof body.message === "string") message = `${what}: ${body.message} (${code}, HTTP ${r.status})`;
    else if (typeof body.status === "string") message = `${what}: ${body.status} (HTTP ${r.status})`;
  } catch {
    // not JSON: keep the status line
  }
  return new ApiError(r.status, code, message);
}

/** GET or send JSON; throws ApiError on refusal. */
export async function fetchJson<T>(url: string, init: RequestInit = {}, what = url): Promise<T> {
  let r: Response;
  try {
    r = await fetch(url, { cache: "no-cache", ...init });
  } catch (e) {
    throw new ApiError(0, "unreachable", `${what}: the server did not answer (${(e as Error).message})`);
  }
  if (!r.ok) throw await apiError(r, what);
  return (await r.json()) as T;
}

export type StatusKind = "info" | "ok" | "error";

/** Show a message in a status element (role=status or role=alert), coloured by kind. */
export function say(el: HTMLElement, text: string, kind: StatusKind = "info"): void {
  el.textContent = text;
  el.dataset["kind"] = kind;
  if (kind === "error") el.setAttribute("role", "alert");
  else el.setAttribute("role", "status");
}

export function fmt(x: number | null | undefined, digits = 2): string {
  return x === null || x === undefined || !Number.isFinite(x) ? "—" : x.toFixed(digits);
}

/** Another party's words inside a longer text: wrapped in a Unicode bidi isolate (U+2068 FIRST
 * STRONG ISOLATE ... U+2069 POP DIRECTIONAL ISOLATE), so a right-to-left override or embedding
 * inside it cannot reorder what follows it (a domain shown beside a name, say). */
export function iso(s: string | null | undefined): string {
  return `\u2068${s ?? ""}\u2069`;
}

/** For the one HTML-string sink left (Leaflet's attribution, an operator's setting): as text. */
export function escapeHtml(s: string): string {
  return s.replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]!);
}

/** A definition list from rows of [label, value] (values are text, never HTML). */
export function fillFacts(dl: HTMLElement, rows: [string, string][]): void {
  dl.replaceChildren();
  for (const [k, v] of rows) {
    const dt = document.createElement("dt");
    dt.textContent = k;
    const dd = document.createElement("dd");
    dd.textContent = v;
    dl.append(dt, dd);
  }
}

/** What the tests and the benchmark read: window.__openflame[name]. */
export function expose(name: string, value: unknown): void {
  const w = window as unknown as { __openflame?: Record<string, unknown> };
  (w.__openflame ??= {})[name] = value;
}
