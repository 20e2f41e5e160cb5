/**
 * Fan-out: one camera frame to several services at once (docs/protocol.md §11), as
 * openflame.client.fanout. ``POST <endpoint>/v1/localize`` as multipart/form-data with the
 * ``image`` part and the ``request`` JSON; the request carries the intrinsics, the frame's
 * timestamp and an id, the GPS fix only with ``shareGps``: the VIO pose never leaves the device.
 * Each request has its own deadline (AbortController), the wait for the concurrency cap included.
 */
import type { LocalizationRequest, LocalizationResponse } from "../protocol/localization.js";
import { parseLocalizationResponse } from "../protocol/localization.js";
import { strictParse } from "../protocol/canonical.js";
import type { CameraAxes } from "../protocol/pose.js";
import { frameSeconds, type FrameInput } from "./frame.js";
import { readLimited, Semaphore, type FailureKind, type FetchLike } from "./http.js";

/** A camera frame (see FrameInput: time in milliseconds, the VIO pose as WebXR gives it). */
export type Frame = FrameInput;

export interface Target {
  serviceId: string;
  endpoint: string;
  token?: string | null;
}

export interface Reply {
  serviceId: string;
  response: LocalizationResponse | null;
  error: string | null;
  /** How the request failed, when it did not get an answer. */
  errorKind?: FailureKind | null;
  /** The HTTP status, when there was one. */
  httpStatus?: number | null;
  /** A 503's Retry-After, in milliseconds (capped at MAX_RETRY_AFTER_MS); the session sends the
   * service nothing until then. */
  retryAfterMs?: number | null;
  elapsedMs: number;
  ok: boolean;
}

const MAX_ANSWER_BYTES = 1024 * 1024;
/** The longest Retry-After honoured (a node cannot bench a client for longer). */
export const MAX_RETRY_AFTER_MS = 300_000;

/** A Retry-After header (RFC 9110 §10.2.3: delay-seconds or an HTTP-date) in milliseconds from
 * ``now``; null when absent or unreadable; at most MAX_RETRY_AFTER_MS. */
export function parseRetryAfter(v: string | null, now: number = Date.now()): number | null {
  if (v === null) return null;
  const t = v.trim();
  let ms: number;
  if (/^\d+$/.test(t)) ms = Number(t) * 1000;
  else {
    const at = Date.parse(t);
    if (!Number.isFinite(at) || !/GMT$/.test(t)) return null;
    ms = at - now;
  }
  return Math.min(Math.max(0, ms), MAX_RETRY_AFTER_MS);
}

export function buildRequest(frame: Frame, requestId: string, cameraAxes: CameraAxes = "opencv", shareGps = false): LocalizationRequest {
  const req: LocalizationRequest = { timestamp: frameSeconds(frame), request_id: requestId, camera_axes: cameraAxes };
  if (frame.intrinsics !== undefined) req.intrinsics = frame.intrinsics;
  if (shareGps && frame.gps) {
    // the horizontal fix only: a node needs no more (and a node before 1.3 refuses unknown fields)
    const g = frame.gps;
    req.gps = g.h !== undefined ? { lat: g.lat, lon: g.lon, accuracy_m: g.accuracy_m, h: g.h } : { lat: g.lat, lon: g.lon, accuracy_m: g.accuracy_m };
  }
  return req;
}

function reply(serviceId: string, response: LocalizationResponse | null, error: string | null, t0: number, extra: Partial<Reply> = {}): Reply {
  return { serviceId, response, error, errorKind: null, httpStatus: null, retryAfterMs: null, ...extra, elapsedMs: performance.now() - t0, ok: !!response && response.status === "ok" };
}

async function one(f: FetchLike, frame: Frame, t: Target, sem: Semaphore, timeoutMs: number, shareGps: boolean, signal: AbortSignal | undefined): Promise<Reply> {
  const t0 = performance.now();
  const req = buildRequest(frame, `${t.serviceId}-${req0(frame)}`, "opencv", shareGps);
  const url = t.endpoint.replace(/\/+$/, "") + "/v1/localize";
  const ctl = new AbortController();
  let timedOut = false;
  const timer = setTimeout(() => { timedOut = true; ctl.abort(); }, Math.max(1, timeoutMs));
  const onAbort = (): void => ctl.abort();
  if (signal?.aborted) ctl.abort();
  signal?.addEventListener("abort", onAbort, { once: true });
  let held = false;
  try {
    const acquired = sem.acquire().then(() => {
      held = true;
      if (ctl.signal.aborted) {
        sem.release();
        held = false;
      }
    });
    await Promise.race([acquired, new Promise((_, rej) => ctl.signal.addEventListener("abort", () => rej(new Error("abort"))))]);
    const form = new FormData();
    const blob = frame.image instanceof Blob ? frame.image : new Blob([frame.image as BlobPart], { type: frame.contentType ?? "image/jpeg" });
    form.append("image", blob, "frame");
    form.append("request", JSON.stringify(req));
    const headers: Record<string, string> = t.token ? { authorization: `Bearer ${t.token}` } : {};
    const r = await f(url, { method: "POST", body: form, headers, signal: ctl.signal, redirect: "error" });
    const body = await readLimited(r, MAX_ANSWER_BYTES);
    if (r.status !== 200 && r.status !== 401) {
      const retryAfterMs = r.status === 503 ? parseRetryAfter(r.headers.get("retry-after")) : null;
      return reply(t.serviceId, null, `HTTP ${r.status}: ${new TextDecoder().decode(body.subarray(0, 200))}`, t0, { errorKind: "http_status", httpStatus: r.status, retryAfterMs });
    }
    let resp: LocalizationResponse;
    try {
      resp = parseLocalizationResponse(strictParse(body));
    } catch (e) {
      return reply(t.serviceId, null, `invalid answer: ${(e as Error).message}`, t0, { errorKind: "bad_answer", httpStatus: r.status });
    }
    if (resp.service_id != null && resp.service_id !== t.serviceId) {
      return reply(t.serviceId, null, `answer names service '${resp.service_id}'`, t0, { errorKind: "bad_answer", httpStatus: r.status });
    }
    return reply(t.serviceId, resp, null, t0, { httpStatus: r.status });
  } catch (e) {
    if (timedOut) return reply(t.serviceId, null, `timeout after ${Math.round(timeoutMs)} ms`, t0, { errorKind: "timeout" });
    if (ctl.signal.aborted) return reply(t.serviceId, null, "aborted", t0, { errorKind: "aborted" });
    return reply(t.serviceId, null, `${(e as Error).name}: ${(e as Error).message}`, t0, { errorKind: "unreachable" });
  } finally {
    clearTimeout(timer);
    signal?.removeEventListener("abort", onAbort);
    if (held) sem.release();
  }
}

const req0 = (f: Frame): string => frameSeconds(f).toFixed(6);

export interface FanOutOptions {
  /** Per request, milliseconds (the wait for the concurrency cap included); default 1000. */
  timeoutMs?: number;
  /** @deprecated seconds; use ``timeoutMs``. */
  timeoutS?: number;
  concurrency?: number;
  shareGps?: boolean;
  fetch?: FetchLike;
  /** Aborts every request still waiting (their replies say ``aborted``). */
  signal?: AbortSignal;
}

/** Send ``frame`` to every target; one Reply per target, in the targets' order. */
export async function fanOut(frame: Frame, targets: Target[], o: FanOutOptions = {}): Promise<Reply[]> {
  const concurrency = o.concurrency ?? 4;
  if (concurrency < 1) throw new RangeError("concurrency must be >= 1");
  frameSeconds(frame); // a frame without a time is refused before anything is sent
  const sem = new Semaphore(concurrency);
  const f = o.fetch ?? globalThis.fetch.bind(globalThis);
  const timeoutMs = o.timeoutMs ?? (o.timeoutS !== undefined ? o.timeoutS * 1000 : 1000);
  return Promise.all(targets.map((t) => one(f, frame, t, sem, timeoutMs, o.shareGps ?? false, o.signal)));
}

/** A WebXR / ARKit / ARCore camera pose (OpenGL axes: y up, z backward) in OpenCV axes. */
export function openglToOpencv(T: number[]): number[] {
  const out = [...T];
  for (const r of [0, 4, 8]) {
    out[r + 1] = -T[r + 1]!;
    out[r + 2] = -T[r + 2]!;
  }
  return out;
}
