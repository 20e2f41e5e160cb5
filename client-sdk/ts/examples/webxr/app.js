// OpenFLAME WebXR example: discovery over DoH, verified manifests, selection and stitching.
//
// WebXR immersive-ar with raw camera access ("camera-access") when the browser has it: each
// frame's camera image and viewer pose come from the XR frame. Otherwise getUserMedia gives the
// camera and the page supplies the poses (window.openflameSupplyPose, default: identity, i.e. no
// VIO; answers still come back but selection needs motion). config.json is served beside this
// page (openflame web writes one for the local demo federation).
import * as of from "./openflame.min.js";

const $ = (id) => document.getElementById(id);
const log = (s) => { const el = $("log"); el.textContent = `${new Date().toISOString().slice(11, 19)} ${s}\n` + el.textContent.slice(0, 4000); };
const state = { session: null, gps: null, stop: false };

function fmt(x, d = 3) { return x === null || x === undefined ? "—" : Number(x).toFixed(d); }

function showTrust(sel) {
  $("trust").innerHTML = sel.ranking().map((s) =>
    `<tr class="${s.serviceId === state.session?.selected ? "sel" : ""}"><td>${s.serviceId}</td><td>${s.status}</td>` +
    `<td>${fmt(s.ateM)}</td><td>${s.frames}</td><td>${s.fresh ? "yes" : "no"}</td></tr>`).join("");
}

function showPose(r) {
  const lines = [`cycle ${r.cycle}: ${r.status}, sent to ${r.sentTo.join(", ") || "—"}`];
  if (r.appPose) lines.push(`app frame: x ${fmt(r.appPose[3])} y ${fmt(r.appPose[7])} z ${fmt(r.appPose[11])}`);
  if (r.geopose) lines.push(`GeoPose: ${fmt(r.geopose.position.lat, 7)}, ${fmt(r.geopose.position.lon, 7)}, h ${fmt(r.geopose.position.h, 2)} m`);
  for (const rep of r.replies) lines.push(`${rep.serviceId}: ${rep.ok ? "ok" : rep.response?.status ?? rep.error} (${fmt(rep.elapsedMs, 0)} ms)`);
  $("pose").textContent = lines.join("\n");
}

function watchGps() {
  if (!navigator.geolocation) return;
  navigator.geolocation.watchPosition(
    (p) => { state.gps = { lat: p.coords.latitude, lon: p.coords.longitude, accuracy_m: Math.max(p.coords.accuracy, 1) }; },
    (e) => log(`GPS: ${e.message}`), { enableHighAccuracy: true },
  );
}

async function makeSession(cfgJson, nextFrame) {
  const cfg = await of.configFromDict(cfgJson.client);
  const disc = of.createDiscoverer(cfg, { versionStore: (apex) => new of.IndexedDbVersionStore(apex) });
  const endpoints = cfgJson.endpoints ?? {}; // service id -> URL (a local federation's loopback nodes)
  const p = cfgJson.policy ?? {};
  const policy = new of.Policy({ httpsOnly: p.https_only ?? true, maxServicesPerCycle: p.max_services_per_cycle ?? 3 });
  const session = new of.Session({
    discoverer: disc, nextFrame, policy, periodS: cfgJson.period_s ?? 1.0, timeoutS: 2.0,
    endpointFor: (s) => endpoints[s.serviceId] ?? s.manifest.endpoint.url,
  });
  session.addEventListener("discovered", (e) => {
    const r = e.detail.result;
    $("discovery").textContent = [`${r.services.length} services (${Object.values(r.methods).join(", ")}), ${r.elapsedMs.toFixed(0)} ms`,
      ...r.services.map((s) => `✓ ${s.serviceId} (${s.manifest.organization.domain})`),
      ...r.dropped.map((d) => `✗ ${d.name}: ${d.reason}`)].join("\n");
  });
  session.addEventListener("selected", (e) => { $("selected").textContent = e.detail.serviceId; log(`selected ${e.detail.serviceId}`); });
  session.addEventListener("trustLost", (e) => log(`trust lost: ${e.detail.serviceId}`));
  session.addEventListener("quarantined", (e) => log(`quarantined ${e.detail.serviceId}: ${e.detail.reason}`));
  session.addEventListener("error", (e) => log(`error: ${e.detail.message}`));
  session.addEventListener("pose", (e) => { showPose(e.detail.report); showTrust(session.selector); });
  return session;
}

function jpegOf(canvas) {
  return new Promise((resolve) => canvas.toBlob((b) => resolve(b), "image/jpeg", 0.9));
}

// ------------------------------------------------------------------ getUserMedia fallback

async function startCamera(cfgJson) {
  const video = $("video");
  video.srcObject = await navigator.mediaDevices.getUserMedia({ video: { facingMode: "environment", width: 640, height: 480 } });
  video.hidden = false;
  await video.play();
  const canvas = $("frame");
  const t0 = performance.now();
  const nextFrame = async () => {
    canvas.width = video.videoWidth;
    canvas.height = video.videoHeight;
    canvas.getContext("2d").drawImage(video, 0, 0);
    const w = canvas.width, h = canvas.height;
    const f = cfgJson.focal_px ?? 0.8 * Math.max(w, h); // a phone's typical field of view, unless configured
    return {
      image: await jpegOf(canvas), contentType: "image/jpeg",
      intrinsics: { model: "PINHOLE", width: w, height: h, params: [f, f, w / 2, h / 2] },
      vioPose: window.openflameSupplyPose?.() ?? [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1],
      timestamp: (performance.now() - t0) / 1000, gps: state.gps ?? cfgJson.fallback_fix ?? null,
    };
  };
  state.session = await makeSession(cfgJson, nextFrame);
  $("status").textContent = "camera (poses from the page)";
  state.session.run();
}

// ------------------------------------------------------------------ WebXR immersive-ar

async function startXr(cfgJson) {
  const xr = await navigator.xr.requestSession("immersive-ar", { requiredFeatures: ["camera-access"], optionalFeatures: ["local-floor"] });
  const gl = document.createElement("canvas").getContext("webgl2", { xrCompatible: true });
  await xr.updateRenderState({ baseLayer: new XRWebGLLayer(xr, gl) });
  const space = await xr.requestReferenceSpace("local");
  const binding = new XRWebGLBinding(xr, gl);
  const fb = gl.createFramebuffer();
  let pending = null; // the next XR frame's capture, taken when the session asks for a frame
  const t0 = performance.now();
  const onFrame = (time, frame) => {
    xr.requestAnimationFrame(onFrame);
    if (!pending) return;
    const pose = frame.getViewerPose(space);
    const view = pose?.views[0];
    if (!view?.camera) return;
    const { width: w, height: h } = view.camera;
    const tex = binding.getCameraImage(view.camera);
    gl.bindFramebuffer(gl.FRAMEBUFFER, fb);
    gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, tex, 0);
    const px = new Uint8ClampedArray(w * h * 4);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, px);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    const canvas = $("frame");
    canvas.width = w;
    canvas.height = h;
    const ctx = canvas.getContext("2d");
    const img = new ImageData(w, h);
    for (let y = 0; y < h; y++) img.data.set(px.subarray((h - 1 - y) * w * 4, (h - y) * w * 4), y * w * 4); // GL rows are bottom-up
    ctx.putImageData(img, 0, 0);
    // intrinsics from the projection matrix (column-major), in pixels of the camera image
    const P = view.projectionMatrix;
    const intr = { model: "PINHOLE", width: w, height: h, params: [P[0] * w / 2, P[5] * h / 2, (1 - P[8]) * w / 2, (1 + P[9]) * h / 2] };
    const M = view.transform.matrix; // camera-to-reference, column-major, OpenGL camera axes
    const rowMajor = [M[0], M[4], M[8], M[12], M[1], M[5], M[9], M[13], M[2], M[6], M[10], M[14], 0, 0, 0, 1];
    const take = pending;
    pending = null;
    jpegOf(canvas).then((image) => take({
      image, contentType: "image/jpeg", intrinsics: intr, vioPose: of.openglToOpencv(rowMajor),
      timestamp: (performance.now() - t0) / 1000, gps: state.gps ?? cfgJson.fallback_fix ?? null,
    }));
  };
  xr.requestAnimationFrame(onFrame);
  state.session = await makeSession(cfgJson, () => new Promise((resolve) => { pending = resolve; }));
  xr.addEventListener("end", () => state.session?.stop());
  $("status").textContent = "WebXR immersive-ar";
  state.session.run();
}

// ------------------------------------------------------------------ start

async function main() {
  const cfgJson = await (await fetch("./config.json")).json();
  watchGps();
  const xrOk = !!navigator.xr && (await navigator.xr.isSessionSupported("immersive-ar").catch(() => false));
  $("xr").hidden = !xrOk;
  $("cam").hidden = !navigator.mediaDevices?.getUserMedia;
  $("status").textContent = xrOk ? "WebXR immersive-ar available" : "no WebXR AR here: camera fallback";
  const go = (f) => async () => {
    $("xr").disabled = $("cam").disabled = true;
    $("stop").disabled = false;
    try { await f(cfgJson); } catch (e) { log(`${e.name}: ${e.message}`); $("status").textContent = "failed"; }
  };
  $("xr").onclick = go(startXr);
  $("cam").onclick = go(startCamera);
  $("stop").onclick = () => { state.session?.stop(); $("stop").disabled = true; $("status").textContent = "stopped"; };
  window.__openflame_result = { ready: true, webxr_ar: xrOk, registries: cfgJson.client.registries.length };
}

main().catch((e) => { log(`${e.name}: ${e.message}`); $("status").textContent = "failed to start"; window.__openflame_result = { ready: false, error: String(e) }; });
