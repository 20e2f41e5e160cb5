/** fetch with a deadline (AbortController) and a bound on the body's bytes. */

export class HttpError extends Error {
  override name = "HttpError";
  constructor(message: string, readonly status?: number) {
    super(message);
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

/** ``fetch`` that fails after ``timeoutS`` (the whole exchange, body included, via ``read``). */
export async function fetchWithDeadline<T>(
  f: FetchLike, url: string, init: RequestInit, timeoutS: number, read: (r: Response) => Promise<T>,
): Promise<T> {
  const ctl = new AbortController();
  const timer = setTimeout(() => ctl.abort(), Math.max(1, timeoutS * 1000));
  try {
    const res = await f(url, { ...init, signal: ctl.signal });
    return await read(res);
  } catch (e) {
    if (ctl.signal.aborted) throw new HttpError(`timeout after ${timeoutS.toFixed(2)} s`);
    if (e instanceof HttpError) throw e;
    throw new HttpError(`${(e as Error).name}: ${(e as Error).message}`);
  } finally {
    clearTimeout(timer);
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
