/**
 * The 3D viewer's benchmark page (bench/web_bench.py): the node page's MapViewer with N synthetic
 * points (?points=100000) spread over a room's walls, floor and ceiling with their colours, and
 * 20 map cameras; it draws `frames` frames orbiting the map, each finished on the GPU (a 1-pixel
 * read), after 10 warm-up frames, with every point and then as drawn while the view moves (an
 * even sample of at most viewer.interactivePoints), and exposes the frame times as
 * window.__openflame.bench.
 */
import { expose } from "@openflame/web-common/common";
import { MapViewer, type MapCamera } from "@openflame/web-common/viewer";

// The bench's fixed width through the CSSOM (a style attribute in the HTML would need the CSP's
// 'unsafe-inline', which the pages do not allow).
document.getElementById("viewer")!.style.width = "1280px";
const q = new URLSearchParams(location.search);
const n = Math.max(1, Number(q.get("points") ?? 100000));
const frames = Math.max(10, Number(q.get("frames") ?? 120));

let seed = 2026;
function rand(): number { // mulberry32: the same points every run
  seed = (seed + 0x6d2b79f5) | 0;
  let t = Math.imul(seed ^ (seed >>> 15), 1 | seed);
  t = (t + Math.imul(t ^ (t >>> 7), 61 | t)) ^ t;
  return ((t ^ (t >>> 14)) >>> 0) / 4294967296;
}

const xyz = new Float32Array(3 * n), rgb = new Uint8Array(3 * n);
const [W, D, H] = [8, 6, 3];
for (let i = 0; i < n; i++) {
  const face = Math.floor(rand() * 6), a = rand(), b = rand(), noise = (rand() - 0.5) * 0.02;
  const p = face === 0 ? [a * W, noise, b * H] : face === 1 ? [a * W, D + noise, b * H] : face === 2 ? [noise, a * D, b * H]
    : face === 3 ? [W + noise, a * D, b * H] : face === 4 ? [a * W, b * D, noise] : [a * W, b * D, H + noise];
  xyz.set(p, 3 * i);
  rgb.set([40 + 200 * a, 40 + 200 * b, 60 + 40 * face], 3 * i);
}
const cams: MapCamera[] = [];
for (let k = 0; k < 20; k++) {
  const yaw = (2 * Math.PI * k) / 20, c = Math.cos(yaw), s = Math.sin(yaw);
  // camera-to-map, OpenCV axes: x right, y down, z forward (looking outwards)
  cams.push({ name: `cam${k}`, width: 640, height: 480, fx: 500, fy: 500, cx: 320, cy: 240,
    R: [s, 0, c, -c, 0, s, 0, -1, 0], t: [W / 2 + c, D / 2 + s, 1.5] });
}

const viewer = new MapViewer(document.getElementById("viewer")!);
viewer.setPoints(xyz, rgb);
viewer.setCameras(cams, [0, 0, 1]);
viewer.measure(10);
const stats = viewer.measure(frames);
const interactive = viewer.measure(frames, true);
const gl = viewer.renderer.getContext();
const dbg = gl.getExtension("WEBGL_debug_renderer_info");
expose("bench", {
  ...stats,
  interactive: { ...interactive, drawn: Math.min(n, viewer.interactivePoints) },
  canvas: [gl.drawingBufferWidth, gl.drawingBufferHeight],
  renderer: dbg ? String(gl.getParameter(dbg.UNMASKED_RENDERER_WEBGL)) : String(gl.getParameter(gl.RENDERER)),
});
