// OpenFLAME WebXR example: discovery over DoH, verified manifests, selection and stitching.
//
// WebXR immersive-ar: each frame's viewer pose comes from the XR frame (handed to the SDK as
// WebXR gives it, with the XR frame's time in ms), the camera image from raw camera access
// ("camera-access") when the browser has it, else from getUserMedia beside the session; the
// selected service's waypoints are drawn in XR space. Without WebXR AR, getUserMedia gives the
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
    discoverer: disc, nextFrame, policy, periodMs: 1000 * (cfgJson.period_s ?? 1.0), timeoutMs: 1000 * (cfgJson.timeout_s ?? 2.0),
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

async function openCamera() {
  const video = $("video");
  video.srcObject = await navigator.mediaDevices.getUserMedia({ video: { facingMode: "environment", width: 640, height: 480 } });
  video.hidden = false;
  await video.play();
  return video;
}

/** The video's current image into ``canvas``; its intrinsics (configured, else a phone's typical field of view). */
function grab(video, canvas, cfgJson) {
  canvas.width = video.videoWidth;
  canvas.height = video.videoHeight;
  canvas.getContext("2d").drawImage(video, 0, 0);
  const w = canvas.width, h = canvas.height;
  if (cfgJson.intrinsics) return cfgJson.intrinsics;
  const f = cfgJson.focal_px ?? 0.8 * Math.max(w, h);
  return { model: "PINHOLE", width: w, height: h, params: [f, f, w / 2, h / 2] };
}

async function startCamera(cfgJson) {
  const video = await openCamera();
  const canvas = $("frame");
  const nextFrame = async () => {
    const intrinsics = grab(video, canvas, cfgJson);
    return {
      image: await jpegOf(canvas), contentType: "image/jpeg", intrinsics,
      vioPose: window.openflameSupplyPose?.() ?? [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1],
      time: performance.now(), gps: state.gps ?? cfgJson.fallback_fix ?? null,
    };
  };
  state.session = await makeSession(cfgJson, nextFrame);
  $("status").textContent = "camera (poses from the page)";
  state.session.run();
}

// ------------------------------------------------------------------ WebXR immersive-ar

// The selected service's waypoints (its map frame), drawn in XR space: the stitched map-from-VIO
// transform (VIO = the XR reference space) takes each into the reference space, the view's
// matrices project it. window.__openflame_xr holds what the last frame drew (for tests).
async function loadMarks(cfgJson, session, sid) {
  const svc = session.services.get(sid);
  const base = (cfgJson.endpoints?.[sid] ?? svc.manifest.endpoint.url).replace(/\/+$/, "");
  const tok = cfgJson.tokens?.[sid];
  const r = await fetch(`${base}/v1/waypoints`, { headers: tok ? { Authorization: `Bearer ${tok}` } : {} });
  if (!r.ok) throw new Error(`${sid}'s waypoints: HTTP ${r.status}`);
  const doc = await r.json();
  if (doc.frame_id !== svc.manifest.map.frame_id) throw new Error(`${sid}'s waypoints are for frame ${doc.frame_id}`);
  return doc.waypoints.map((w) => ({ id: w.id, name: w.name, p: [w.position.x, w.position.y, w.position.z] }));
}

function mul4(A, v) { // column-major 4x4 times a 4-vector
  return [0, 1, 2, 3].map((r) => A[r] * v[0] + A[4 + r] * v[1] + A[8 + r] * v[2] + A[12 + r] * v[3]);
}

function markRenderer(gl) {
  const sh = (type, src) => { const s = gl.createShader(type); gl.shaderSource(s, src); gl.compileShader(s); return s; };
  const prog = gl.createProgram();
  gl.attachShader(prog, sh(gl.VERTEX_SHADER, "attribute vec2 p; void main() { gl_Position = vec4(p, 0.0, 1.0); gl_PointSize = 14.0; }"));
  gl.attachShader(prog, sh(gl.FRAGMENT_SHADER, "precision mediump float; void main() { gl_FragColor = vec4(1.0, 0.8, 0.1, 1.0); }"));
  gl.linkProgram(prog);
  const buf = gl.createBuffer();
  return (ndc) => {
    if (!ndc.length) return;
    gl.useProgram(prog);
    gl.bindBuffer(gl.ARRAY_BUFFER, buf);
    gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(ndc.flat()), gl.DYNAMIC_DRAW);
    const loc = gl.getAttribLocation(prog, "p");
    gl.enableVertexAttribArray(loc);
    gl.vertexAttribPointer(loc, 2, gl.FLOAT, false, 0, 0);
    gl.drawArrays(gl.POINTS, 0, ndc.length);
  };
}

async function startXr(cfgJson) {
  // raw camera access where the browser has it; else the camera by getUserMedia beside the session
  const xr = await navigator.xr.requestSession("immersive-ar", { optionalFeatures: ["camera-access", "local-floor"] });
  const glCanvas = document.createElement("canvas");
  glCanvas.width = cfgJson.xr_width ?? 640;
  glCanvas.height = cfgJson.xr_height ?? 480;
  const gl = glCanvas.getContext("webgl2", { xrCompatible: true });
  const layer = new XRWebGLLayer(xr, gl);
  await xr.updateRenderState({ baseLayer: layer });
  // the XR space is the VIO frame: any fixed one does; local-floor where there is one, else local
  const space = await xr.requestReferenceSpace("local-floor").catch(() => xr.requestReferenceSpace("local"));
  const raw = !!xr.enabledFeatures?.includes("camera-access") && typeof XRWebGLBinding !== "undefined";
  const binding = raw ? new XRWebGLBinding(xr, gl) : null;
  const video = raw ? null : await openCamera();
  const fb = gl.createFramebuffer();
  const draw = markRenderer(gl);
  const xrState = { camera: raw ? "camera-access" : "getUserMedia", selected: null, marks: [], view: null, drawn: 0 };
  window.__openflame_xr = xrState;
  let marks = [];
  let pending = null; // the session's request for the next frame
  const onFrame = (time, frame) => {
    xr.requestAnimationFrame(onFrame);
    const pose = frame.getViewerPose(space);
    const view = pose?.views[0];
    if (!view) return;
    // the selected service's waypoints, in XR space
    gl.bindFramebuffer(gl.FRAMEBUFFER, layer.framebuffer);
    gl.clearColor(0, 0, 0, 0);
    gl.clear(gl.COLOR_BUFFER_BIT);
    const vp = layer.getViewport(view);
    const X = state.session?.selected ? state.session.stitcher.mapFromVio(state.session.selected) : null;
    const drawn = [];
    if (X && marks.length) {
      const inv = X.inverse(); // VIO (= this reference space) from map
      const V = view.transform.inverse.matrix, P = view.projectionMatrix;
      for (const m of marks) {
        const q = inv.apply(m.p);
        const c = mul4(P, mul4(V, [q[0], q[1], q[2], 1]));
        if (c[3] <= 0) continue; // behind the viewer
        const nx = c[0] / c[3], ny = c[1] / c[3];
        drawn.push({ id: m.id, name: m.name, xyz: q, ndc: [nx, ny], u: vp.x + (nx + 1) / 2 * vp.width, v: vp.y + (1 - ny) / 2 * vp.height });
      }
      gl.viewport(vp.x, vp.y, vp.width, vp.height);
      draw(drawn.map((d) => d.ndc));
    }
    Object.assign(xrState, {
      selected: state.session?.selected ?? null, marks: drawn, drawn: xrState.drawn + (drawn.length ? 1 : 0),
      view: { matrix: Array.from(view.transform.matrix), projection: Array.from(view.projectionMatrix), viewport: [vp.x, vp.y, vp.width, vp.height] },
    });
    if (!pending) return;
    const canvas = $("frame");
    let intr, vioPose;
    if (raw) {
      if (!view.camera) return;
      const { width: w, height: h } = view.camera;
      const tex = binding.getCameraImage(view.camera);
      gl.bindFramebuffer(gl.FRAMEBUFFER, fb);
      gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, tex, 0);
      const px = new Uint8ClampedArray(w * h * 4);
      gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, px);
      gl.bindFramebuffer(gl.FRAMEBUFFER, null);
      canvas.width = w;
      canvas.height = h;
      const img = new ImageData(w, h);
      for (let y = 0; y < h; y++) img.data.set(px.subarray((h - 1 - y) * w * 4, (h - y) * w * 4), y * w * 4); // GL rows are bottom-up
      canvas.getContext("2d").putImageData(img, 0, 0);
      // intrinsics from the projection matrix (column-major), in pixels of the camera image
      const P = view.projectionMatrix;
      intr = { model: "PINHOLE", width: w, height: h, params: [P[0] * w / 2, P[5] * h / 2, (1 - P[8]) * w / 2, (1 + P[9]) * h / 2] };
      vioPose = { matrix: Float32Array.from(view.transform.matrix) }; // the camera is the view
    } else {
      if (video.readyState < 2) return;
      intr = grab(video, canvas, cfgJson);
      vioPose = { matrix: Float32Array.from(pose.transform.matrix) }; // the camera rides on the viewer
    }
    const take = pending;
    pending = null;
    jpegOf(canvas).then((image) => take({
      image, contentType: "image/jpeg", intrinsics: intr, vioPose, // WebXR's column-major matrix, as it is
      time, gps: state.gps ?? cfgJson.fallback_fix ?? null, // XRFrame time: milliseconds
    }));
  };
  xr.requestAnimationFrame(onFrame);
  state.session = await makeSession(cfgJson, () => new Promise((resolve) => { pending = resolve; }));
  state.session.addEventListener("selected", (e) => {
    marks = [];
    loadMarks(cfgJson, state.session, e.detail.serviceId).then((m) => { marks = m; log(`${m.length} waypoints of ${e.detail.serviceId}`); },
      (err) => log(`waypoints: ${err.message}`));
  });
  xr.addEventListener("end", () => state.session?.stop());
  $("status").textContent = `WebXR immersive-ar (${xrState.camera})`;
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
