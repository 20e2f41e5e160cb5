/**
 * Fan-out: one camera frame to several services at once (docs/protocol.md §11), as
 * openflame.client.fanout. ``POST <endpoint>/v1/localize`` as multipart/form-data with the
 * ``image`` part and the ``request`` JSON; the request carries the intrinsics, the frame's
 * timestamp and an id, the GPS fix only with ``shareGps``: the VIO pose never leaves the device.
 * Each request has its own deadline (AbortController), the wait for the concurrency cap included.
 */
import type { GpsFix, Intrinsics, LocalizationRequest, LocalizationResponse } from "../protocol/localization.js";
import { parseLocalizationResponse } from "../protocol/localization.js";
import { strictParse } from "../protocol/canonical.js";
import type { CameraAxes } from "../protocol/pose.js";
import { readLimited, Semaphore, type FetchLike } from "./http.js";

export interface Frame {
  image: Uint8Array | Blob;
  /** Absent: a photo without EXIF; the node estimates the focal length. */
  intrinsics?: Intrinsics;
  /** 4x4 row-major camera-to-VIO pose, OpenCV camera axes (see ``openglToOpencv``). */
  vioPose: number[];
  timestamp: number;
  contentType?: string;
  gps?: GpsFix | null;
}

export interface Target {
  serviceId: string;
  endpoint: string;
  token?: string | null;
}

export interface Reply {
  serviceId: string;
  response: LocalizationResponse | null;
  error: string | null;
  elapsedMs: number;
  ok: boolean;
}

const MAX_ANSWER_BYTES = 1024 * 1024;

export function buildRequest(frame: Frame, requestId: string, cameraAxes: CameraAxes = "opencv", shareGps = false): LocalizationRequest {
  const req: LocalizationRequest = { timestamp: frame.timestamp, request_id: requestId, camera_axes: cameraAxes };
  if (frame.intrinsics !== undefined) req.intrinsics = frame.intrinsics;
  if (shareGps && frame.gps) req.gps = frame.gps;
  return req;
}

function reply(serviceId: string, response: LocalizationResponse | null, error: string | null, t0: number): Reply {
  return { serviceId, response, error, elapsedMs: performance.now() - t0, ok: !!response && response.status === "ok" };
}

async function one(f: FetchLike, frame: Frame, t: Target, sem: Semaphore, timeoutS: number, shareGps: boolean): Promise<Reply> {
  const t0 = performance.now();
  const req = buildRequest(frame, `${t.serviceId}-${frame.timestamp.toFixed(6)}`, "opencv", shareGps);
  const url = t.endpoint.replace(/\/+$/, "") + "/v1/localize";
  const ctl = new AbortController();
  const timer = setTimeout(() => ctl.abort(), Math.max(1, timeoutS * 1000));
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
      return reply(t.serviceId, null, `HTTP ${r.status}: ${new TextDecoder().decode(body.subarray(0, 200))}`, t0);
    }
    let resp: LocalizationResponse;
    try {
      resp = parseLocalizationResponse(strictParse(body));
    } catch (e) {
      return reply(t.serviceId, null, `invalid answer: ${(e as Error).message}`, t0);
    }
    if (resp.service_id != null && resp.service_id !== t.serviceId) {
      return reply(t.serviceId, null, `answer names service '${resp.service_id}'`, t0);
    }
    return reply(t.serviceId, resp, null, t0);
  } catch (e) {
    if (ctl.signal.aborted) return reply(t.serviceId, null, `timeout after ${timeoutS.toFixed(2)} s`, t0);
    return reply(t.serviceId, null, `${(e as Error).name}: ${(e as Error).message}`, t0);
  } finally {
    clearTimeout(timer);
    if (held) sem.release();
  }
}

/** Send ``frame`` to every target; one Reply per target, in the targets' order. */
export async function fanOut(frame: Frame, targets: Target[], o: { timeoutS?: number; concurrency?: number; shareGps?: boolean; fetch?: FetchLike } = {}): Promise<Reply[]> {
  const concurrency = o.concurrency ?? 4;
  if (concurrency < 1) throw new RangeError("concurrency must be >= 1");
  const sem = new Semaphore(concurrency);
  const f = o.fetch ?? globalThis.fetch.bind(globalThis);
  return Promise.all(targets.map((t) => one(f, frame, t, sem, o.timeoutS ?? 1.0, o.shareGps ?? false)));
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
