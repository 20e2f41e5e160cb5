/**
 * The node's Scan page (served by the node at /scan, docs/node-guide.md "The Scan page"): a phone
 * in a WebXR immersive-ar session records frames with their viewer poses (camera-to-world, OpenGL
 * camera axes, as nerfstudio's transform_matrix) and intrinsics (from the view's projection matrix
 * and viewport), and GPS fixes, and uploads them to this node (/v1/scans, a write token), one
 * frame per request with its index: a failed upload is retried, and at the end only the frames
 * the node does not hold are sent again. Then the node builds a map from them; the page polls the
 * job and shows its progress. Camera frames: raw camera access ("camera-access") where the
 * browser has it, else getUserMedia beside the session (the video assumed to fill the view's
 * height, centred).
 */
import "@openflame/web-common/common.css";
import "./style.css";
import { $, ApiError, apiError, expose, fetchJson, fillFacts, say } from "@openflame/web-common/common";
import type { scans } from "@openflame/sdk";

type ScanStatus = scans.ScanStatus;
interface Frame {
  index: number;
  jpeg: Blob;
  meta: scans.ScanFrame;
}

const params = new URLSearchParams(location.search);
const MIN_MOVE_M = Number(params.get("min_move_m") ?? 0.05);
const MIN_TURN_DEG = Number(params.get("min_turn_deg") ?? 5);
const QUALITY = 0.9;

const st = {
  scan: null as string | null, taken: 0, uploaded: 0, failed: 0, retried: 0, gps: 0,
  camera: "", state: "idle", job: null as ScanStatus["job"] | null, error: null as string | null,
};
expose("scan", st);
const statusEl = $("status");
const token = $<HTMLInputElement>("token");
token.value = sessionStorage.getItem("openflame-token") ?? "";
token.addEventListener("change", () => sessionStorage.setItem("openflame-token", token.value));

function auth(extra: Record<string, string> = {}): Record<string, string> {
  return { Authorization: `Bearer ${token.value.trim()}`, ...extra };
}

function show(): void {
  fillFacts($("facts"), [
    ["scan", st.scan ?? "—"], ["camera", st.camera || "—"], ["frames taken", String(st.taken)],
    ["frames uploaded", String(st.uploaded)], ["GPS fixes", String(st.gps)],
    ["build", st.job ? `${st.job.state}${st.job.stage ? `: ${st.job.stage}` : ""}` : "—"],
  ]);
}

// ------------------------------------------------------------------ uploads (one frame per request)

const queue: Frame[] = [];
const kept = new Map<number, Frame>(); // until the node says it holds them
let pumping = false;
let fatal: ApiError | null = null;

async function send(f: Frame): Promise<void> {
  const r = await fetch(`/v1/scans/${st.scan}/frames/${f.index}`, {
    method: "PUT", body: f.jpeg, headers: auth({ "Content-Type": "image/jpeg", "X-OpenFLAME-Frame": JSON.stringify(f.meta) }),
  });
  if (!r.ok) throw await apiError(r, `frame ${f.index}`);
}

async function pump(): Promise<void> {
  if (pumping) return;
  pumping = true;
  try {
    while (queue.length && !fatal) {
      const f = queue[0]!;
      try {
        await send(f);
        queue.shift();
        st.uploaded++;
      } catch (e) {
        const err = e as ApiError;
        if (err.status >= 400 && err.status < 500) { // refused (a cap, the token): retrying will not help
          fatal = err;
          st.error = err.message;
          say(statusEl, err.message, "error");
          break;
        }
        st.failed++;
        await new Promise((r) => setTimeout(r, 1000));
      }
      show();
    }
  } finally {
    pumping = false;
  }
}

// ------------------------------------------------------------------ GPS

const fixes: scans.GpsFix[] = [];
let watch: number | null = null;

function startGps(): void {
  if (!navigator.geolocation) return;
  watch = navigator.geolocation.watchPosition((p) => {
    const c = p.coords;
    fixes.push({ t: p.timestamp / 1000, lat: c.latitude, lon: c.longitude, accuracy_m: c.accuracy, ...(c.altitude !== null ? { alt: c.altitude } : {}) });
    st.gps = fixes.length;
  }, () => undefined, { enableHighAccuracy: true });
}

// ------------------------------------------------------------------ recording

let session: XRSession | null = null;
let busy = false; // a frame being encoded

function moved(a: Float32Array, b: Float32Array): [number, number] {
  const d = Math.hypot(a[12]! - b[12]!, a[13]! - b[13]!, a[14]! - b[14]!);
  const tr = a[0]! * b[0]! + a[1]! * b[1]! + a[2]! * b[2]! + a[4]! * b[4]! + a[5]! * b[5]! + a[6]! * b[6]! + a[8]! * b[8]! + a[9]! * b[9]! + a[10]! * b[10]!;
  return [d, (Math.acos(Math.max(-1, Math.min(1, (tr - 1) / 2))) * 180) / Math.PI];
}

function rowMajor(m: Float32Array): number[][] {
  return [0, 1, 2, 3].map((r) => [0, 1, 2, 3].map((c) => m[c * 4 + r]!));
}

function jpegOf(canvas: HTMLCanvasElement): Promise<Blob> {
  return new Promise((ok, bad) => canvas.toBlob((b) => (b ? ok(b) : bad(new Error("no JPEG"))), "image/jpeg", QUALITY));
}

async function openCamera(): Promise<HTMLVideoElement> {
  const video = $<HTMLVideoElement>("video");
  video.srcObject = await navigator.mediaDevices.getUserMedia({ video: { facingMode: "environment", width: 640, height: 480 }, audio: false });
  await video.play();
  while (!video.videoWidth) await new Promise((r) => setTimeout(r, 50));
  return video;
}

async function start(): Promise<void> {
  if (!navigator.xr || !(await navigator.xr.isSessionSupported("immersive-ar").catch(() => false))) {
    throw new Error("this browser offers no WebXR immersive-ar session (a phone with ARCore / WebXR is needed)");
  }
  const created = await fetchJson<ScanStatus>("/v1/scans", { method: "POST", headers: auth() }, "a new scan");
  st.scan = created.id;
  const limits = created.limits;
  // dom-overlay: the page (its Stop button, the progress) stays on the phone's screen over the camera
  const xr = await navigator.xr.requestSession("immersive-ar", {
    optionalFeatures: ["camera-access", "local-floor", "dom-overlay"], domOverlay: { root: document.body },
  });
  session = xr;
  const raw = !!xr.enabledFeatures?.includes("camera-access") && typeof XRWebGLBinding !== "undefined";
  const video = raw ? null : await openCamera();
  const glCanvas = document.createElement("canvas");
  glCanvas.width = video?.videoWidth ?? 640;
  glCanvas.height = video?.videoHeight ?? 480;
  const gl = glCanvas.getContext("webgl2", { xrCompatible: true })!;
  const layer = new XRWebGLLayer(xr, gl);
  await xr.updateRenderState({ baseLayer: layer });
  const space = await xr.requestReferenceSpace("local-floor").catch(() => xr.requestReferenceSpace("local"));
  const binding = raw ? new XRWebGLBinding(xr, gl) : null;
  const fb = gl.createFramebuffer();
  st.camera = raw ? "camera-access" : "getUserMedia";
  st.state = "recording";
  startGps();
  const canvas = $<HTMLCanvasElement>("frame");
  let prev: Float32Array | null = null;
  let last: Float32Array | null = null;
  // a frame grabbed, kept only if the viewer is still at the next XR frame too: the camera image and
  // the pose are then of the same moment (getUserMedia's video runs beside the session, not in step)
  let held: { M: Float32Array; meta: scans.ScanFrame } | null = null;
  const isStill = (a: Float32Array, b: Float32Array): boolean => {
    const [d, r] = moved(a, b);
    return d < 1e-4 && r < 0.05;
  };
  const onFrame = (time: number, frame: XRFrame): void => {
    if (st.state !== "recording") return;
    xr.requestAnimationFrame(onFrame);
    const pose = frame.getViewerPose(space);
    const view = pose?.views[0];
    if (!pose || !view || busy || fatal) return;
    const M = Float32Array.from(raw ? view.transform.matrix : pose.transform.matrix);
    if (held) {
      const h = held;
      held = null;
      if (!isStill(M, h.M)) return; // moved while the frame was taken: dropped
      last = h.M;
      const index = st.taken++;
      busy = true;
      jpegOf(canvas).then((jpeg) => {
        const f = { index, jpeg, meta: h.meta };
        kept.set(index, f);
        queue.push(f);
        void pump();
      }).finally(() => { busy = false; show(); });
      return;
    }
    const still = prev !== null && isStill(M, prev); // held still: no motion blur
    prev = M;
    if (!still) return;
    if (last) {
      const [d, a] = moved(M, last);
      if (d < MIN_MOVE_M && a < MIN_TURN_DEG) return;
    }
    if (st.taken >= limits.max_frames) return;
    const P = view.projectionMatrix;
    const vp = layer.getViewport(view)!;
    let w: number, h: number, fx: number, fy: number, cx: number, cy: number;
    if (raw && binding) {
      const cam = (view as XRView & { camera?: { width: number; height: number } }).camera;
      if (!cam) return;
      ({ width: w, height: h } = cam);
      const tex = (binding as unknown as { getCameraImage(c: unknown): WebGLTexture }).getCameraImage(cam);
      gl.bindFramebuffer(gl.FRAMEBUFFER, fb);
      gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, tex, 0);
      const px = new Uint8ClampedArray(w * h * 4);
      gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, px);
      gl.bindFramebuffer(gl.FRAMEBUFFER, null);
      canvas.width = w;
      canvas.height = h;
      const img = new ImageData(w, h);
      for (let y = 0; y < h; y++) img.data.set(px.subarray((h - 1 - y) * w * 4, (h - y) * w * 4), y * w * 4); // GL rows are bottom-up
      canvas.getContext("2d")!.putImageData(img, 0, 0);
      [fx, fy, cx, cy] = [P[0]! * w / 2, P[5]! * h / 2, (1 - P[8]!) * w / 2, (1 + P[9]!) * h / 2];
    } else {
      if (!video || video.readyState < 2) return;
      w = video.videoWidth;
      h = video.videoHeight;
      canvas.width = w;
      canvas.height = h;
      canvas.getContext("2d")!.drawImage(video, 0, 0, w, h);
      // the view's intrinsics in viewport pixels, then scaled so the video fills the view's height, centred
      const s = h / vp.height;
      fx = P[0]! * vp.width / 2 * s;
      fy = P[5]! * vp.height / 2 * s;
      cx = w / 2 + (1 - P[8]! - 1) * vp.width / 2 * s;
      cy = h / 2 + P[9]! * vp.height / 2 * s;
    }
    held = { M, meta: { transform_matrix: rowMajor(M), fl_x: fx, fl_y: fy, cx, cy, w, h, t: time / 1000 } };
  };
  xr.requestAnimationFrame(onFrame);
  say(statusEl, `recording (${st.camera}): walk slowly`, "info");
  ($("start") as HTMLButtonElement).disabled = true;
  ($("stop") as HTMLButtonElement).disabled = false;
  show();
}

async function finish(): Promise<void> {
  st.state = "uploading";
  ($("stop") as HTMLButtonElement).disabled = true;
  if (watch !== null) navigator.geolocation.clearWatch(watch);
  await session?.end().catch(() => undefined);
  while (busy || pumping || queue.length) {
    if (fatal) throw fatal;
    await new Promise((r) => setTimeout(r, 200));
    void pump();
  }
  // resume: whatever the node does not hold is sent again
  for (let round = 0; round < 3; round++) {
    const held = new Set((await fetchJson<ScanStatus>(`/v1/scans/${st.scan}`, { headers: auth() })).frames);
    const missing = [...kept.values()].filter((f) => !held.has(f.index));
    if (!missing.length) break;
    for (const f of missing) {
      await send(f);
      st.retried++;
    }
  }
  if (fixes.length) {
    await fetchJson(`/v1/scans/${st.scan}/gps`, {
      method: "PUT", body: JSON.stringify({ fixes }), headers: auth({ "Content-Type": "application/json" }),
    }, "the GPS fixes");
  }
  await fetchJson(`/v1/scans/${st.scan}/build`, { method: "POST", headers: auth() }, "the build");
  st.state = "building";
  say(statusEl, "the node is building the map…", "info");
  for (;;) {
    const s = await fetchJson<ScanStatus>(`/v1/scans/${st.scan}`, { headers: auth() });
    st.job = s.job;
    show();
    if (s.job.state === "done") {
      st.state = "done";
      say(statusEl, `map built: ${s.job.images ?? "?"} images, ${s.job.points3D ?? "?"} points, in ${s.job.map ?? "?"}`, "ok");
      return;
    }
    if (s.job.state === "failed") throw new Error(`the build failed: ${s.job.error ?? "?"}`);
    await new Promise((r) => setTimeout(r, 1000));
  }
}

function failed(e: unknown): void {
  st.state = "failed";
  st.error = (e as Error).message;
  say(statusEl, st.error, "error");
}

$("start").addEventListener("click", () => void start().catch(failed));
$("stop").addEventListener("click", () => void finish().catch(failed));
show();
