/** fetch with a deadline (AbortController), the caller's AbortSignal, and a bound on the body's bytes. */

/** Why a request failed, as a stable string an app can switch on. */
export type FailureKind =
  | "timeout" // the deadline passed
  | "aborted" // the caller's AbortSignal fired
  | "unreachable" // no answer at all (connection refused, TLS, CORS, offline): the fetch itself failed
  | "http_status" // an HTTP status other than the expected one
  | "bad_content_type" // an answer of the wrong media type
  | "too_large" // a body past its byte cap
  | "bad_answer" // a body that does not parse
  | "servfail"; // a DNS answer other than NOERROR / NXDOMAIN

export class HttpError extends Error {
  override name = "HttpError";
  readonly kind: FailureKind;
  constructor(message: string, readonly status?: number, kind?: FailureKind, options?: { cause?: unknown }) {
    super(message, options);
    this.kind = kind ?? (status !== undefined ? "http_status" : "bad_answer");
  }
}

export type FetchLike = typeof fetch;

/** Read at most ``limit`` bytes of a body (one more tells the caller it was longer). */
export async function readLimited(res: Response, limit: number): Promise<Uint8Array> {
  const len = Number(res.headers.get("content-length") ?? "NaN");
  if (Number.isFinite(len) && len > limit + 1) {
    await res.body?.cancel().catch(() => undefined);
    return new Uint8Array(limit + 1);
  }
  if (!res.body) return new Uint8Array(await res.arrayBuffer()).slice(0, limit + 1);
  const reader = res.body.getReader();
  const chunks: Uint8Array[] = [];
  let n = 0;
  for (;;) {
    const { done, value } = await reader.read();
    if (done) break;
    chunks.push(value);
    n += value.length;
    if (n > limit) {
      await reader.cancel().catch(() => undefined);
      break;
    }
  }
  const out = new Uint8Array(Math.min(n, limit + 1));
  let off = 0;
  for (const c of chunks) {
    const take = Math.min(c.length, out.length - off);
    out.set(c.subarray(0, take), off);
    off += take;
    if (off >= out.length) break;
  }
  return out;
}

/** ``fetch`` that fails after ``timeoutMs`` (the whole exchange, body included, via ``read``) or
 * when ``signal`` aborts; the error says which (``kind``) and keeps the underlying one (``cause``). */
export async function fetchWithDeadline<T>(
  f: FetchLike, url: string, init: RequestInit, timeoutMs: number, read: (r: Response) => Promise<T>, signal?: AbortSignal | null,
): Promise<T> {
  if (signal?.aborted) throw new HttpError("aborted", undefined, "aborted", { cause: signal.reason });
  const ctl = new AbortController();
  let timedOut = false;
  const timer = setTimeout(() => { timedOut = true; ctl.abort(); }, Math.max(1, timeoutMs));
  const onAbort = (): void => ctl.abort();
  signal?.addEventListener("abort", onAbort, { once: true });
  try {
    const res = await f(url, { ...init, signal: ctl.signal });
    return await read(res);
  } catch (e) {
    if (timedOut) throw new HttpError(`timeout after ${Math.round(timeoutMs)} ms`, undefined, "timeout", { cause: e });
    if (signal?.aborted) throw new HttpError("aborted", undefined, "aborted", { cause: signal.reason });
    if (e instanceof HttpError) throw e;
    const cause = (e as { cause?: unknown }).cause;
    const why = cause instanceof Error ? ` (${cause.message})` : "";
    throw new HttpError(`${(e as Error).name}: ${(e as Error).message}${why}`, undefined, "unreachable", { cause: e });
  } finally {
    clearTimeout(timer);
    signal?.removeEventListener("abort", onAbort);
  }
}

/** A counting semaphore (the fan-out and discovery concurrency caps). */
export class Semaphore {
  private waiting: (() => void)[] = [];
  constructor(private free: number) {}
  async acquire(): Promise<void> {
    if (this.free > 0) {
      this.free--;
      return;
    }
    await new Promise<void>((r) => this.waiting.push(r));
  }
  release(): void {
    const next = this.waiting.shift();
    if (next) next();
    else this.free++;
  }
  async with<T>(f: () => Promise<T>): Promise<T> {
    await this.acquire();
    try {
      return await f();
    } finally {
      this.release();
    }
  }
}
