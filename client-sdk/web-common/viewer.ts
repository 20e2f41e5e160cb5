/**
 * The node page's 3D viewer (three.js, bundled): the map's points with their colours, the map
 * images' camera frusta, waypoints, and a query's estimated camera; orbit controls; rendering on
 * demand (a frame only when something moved); while the view is being dragged or zoomed it draws
 * an even sample of at most ``interactivePoints`` points (the points are stored in a shuffled
 * order, so any prefix is an even sample), and the whole map as soon as the motion ends. Picking is done in screen space: the point drawn
 * nearest the click (within a few pixels, the front-most of those), else the spot where the
 * click's ray meets the horizontal plane through the orbit centre.
 *
 * Coordinates are the map's own (the frame the node's poses are in); ``up`` is the map's up
 * axis (the bundle's ``up``, else estimated from the map cameras, which people hold upright).
 */
import * as THREE from "three";
import "./viewer.css";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
import type { nodeinfo } from "@openflame/sdk";

/** A map image's camera as ``GET /v1/map`` serves it (protocol/nodeinfo.ts). */
type MapCamera = nodeinfo.MapCamera;
export type { MapCamera };

export interface Marker {
  id: string;
  name: string;
  position: { x: number; y: number; z: number };
}

export interface Pick {
  x: number;
  y: number;
  z: number;
  kind: "point" | "plane";
}

export interface FrameStats {
  frames: number;
  points: number;
  median_ms: number;
  p95_ms: number;
  mean_ms: number;
}

const PICK_PX = 8;

/** The points in a fixed pseudo-random order (the same map gives the same order every time). */
function shuffled(xyz: Float32Array, rgb: Uint8Array, n: number): [Float32Array, Uint8Array] {
  const x = new Float32Array(xyz.subarray(0, 3 * n)), c = new Uint8Array(rgb.subarray(0, 3 * n));
  let seed = 0x9e3779b9;
  for (let i = n - 1; i > 0; i--) {
    seed = (Math.imul(seed ^ (seed >>> 16), 0x45d9f3b) + 0x2545f491) >>> 0;
    const j = seed % (i + 1);
    for (let k = 0; k < 3; k++) {
      const a = 3 * i + k, b = 3 * j + k;
      const tx = x[a]!; x[a] = x[b]!; x[b] = tx;
      const tc = c[a]!; c[a] = c[b]!; c[b] = tc;
    }
  }
  return [x, c];
}

function frustumLines(c: MapCamera, depth: number): number[] {
  const corners = [[0, 0], [c.width, 0], [c.width, c.height], [0, c.height]].map(([u, v]) => {
    const ray = [((u! - c.cx) / c.fx) * depth, ((v! - c.cy) / c.fy) * depth, depth];
    return [0, 1, 2].map((i) => c.R[i * 3]! * ray[0]! + c.R[i * 3 + 1]! * ray[1]! + c.R[i * 3 + 2]! * ray[2]! + c.t[i]!);
  });
  const out: number[] = [];
  for (let i = 0; i < 4; i++) {
    out.push(...c.t, ...corners[i]!);
    out.push(...corners[i]!, ...corners[(i + 1) % 4]!);
  }
  // a tick on the image's top edge, so "up" in the photo is visible
  const top = corners[0]!.map((a, i) => (a + corners[1]![i]!) / 2);
  const mid = corners[0]!.map((a, i) => (a + corners[2]![i]!) / 2);
  out.push(...top, ...top.map((a, i) => a + (top[i]! - mid[i]!) * 0.4));
  return out;
}

export class MapViewer {
  readonly renderer: THREE.WebGLRenderer;
  readonly scene = new THREE.Scene();
  readonly camera: THREE.PerspectiveCamera;
  readonly controls: OrbitControls;
  readonly canvas: HTMLCanvasElement;
  onPick: ((p: Pick) => void) | null = null;
  onPickMarker: ((id: string) => void) | null = null;
  private xyz: Float32Array = new Float32Array(0);
  private count = 0;
  private up = new THREE.Vector3(0, 0, 1);
  private centre = new THREE.Vector3();
  private radius = 10;
  private points: THREE.Points | null = null;
  private frusta: THREE.LineSegments | null = null;
  private query: THREE.Group | null = null;
  private markers = new THREE.Group();
  private markerList: Marker[] = [];
  private selected: string | null = null;
  private labels: HTMLElement;
  private pending = false;
  private down: { x: number; y: number } | null = null;
  frames = 0;
  /** Most points drawn while the view moves (the whole map is drawn when it stops). */
  interactivePoints = 25_000;
  private moving = false;

  constructor(readonly container: HTMLElement) {
    this.renderer = new THREE.WebGLRenderer({ antialias: false, powerPreference: "high-performance" });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    this.renderer.setClearColor(0x101418);
    this.canvas = this.renderer.domElement;
    this.canvas.setAttribute("aria-label", "3D view of the map: drag to orbit, scroll or pinch to zoom, click to pick");
    this.canvas.tabIndex = 0;
    container.style.position = "relative";
    container.append(this.canvas);
    this.labels = document.createElement("div");
    this.labels.className = "viewer-labels";
    container.append(this.labels);
    this.camera = new THREE.PerspectiveCamera(60, 4 / 3, 0.01, 1000);
    this.controls = new OrbitControls(this.camera, this.canvas);
    this.controls.enableDamping = false;
    this.controls.addEventListener("change", () => this.requestRender());
    this.controls.addEventListener("start", () => { this.moving = true; });
    this.controls.addEventListener("end", () => { this.moving = false; this.requestRender(); });
    this.scene.add(this.markers);
    this.canvas.addEventListener("pointerdown", (e) => { this.down = { x: e.clientX, y: e.clientY }; });
    this.canvas.addEventListener("pointerup", (e) => this.click(e));
    new ResizeObserver(() => this.resize()).observe(container);
    this.resize();
  }

  resize(): void {
    const w = Math.max(200, this.container.clientWidth);
    const h = Math.max(220, Math.min(Math.round(w * 0.7), Math.round(window.innerHeight * 0.7)));
    this.renderer.setSize(w, h, true);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.requestRender();
  }

  /** The points: xyz float32 triples and rgb uint8 triples. */
  setPoints(xyz: Float32Array, rgb: Uint8Array): void {
    this.count = Math.floor(xyz.length / 3);
    [xyz, rgb] = shuffled(xyz, rgb, this.count);
    this.xyz = xyz;
    if (this.points) {
      this.scene.remove(this.points);
      this.points.geometry.dispose();
    }
    const g = new THREE.BufferGeometry();
    g.setAttribute("position", new THREE.BufferAttribute(xyz, 3));
    g.setAttribute("color", new THREE.BufferAttribute(rgb, 3, true));
    g.computeBoundingSphere();
    const robust = this.robustSphere();
    const mat = new THREE.PointsMaterial({ size: 2.5, sizeAttenuation: false, vertexColors: true });
    this.points = new THREE.Points(g, mat);
    this.scene.add(this.points);
    this.fitTo(robust ?? g.boundingSphere);
  }

  /** Centre (per-axis median) and radius (90th percentile distance) of the points: a few stray
   * points far out do not shrink the map to a speck. Sampled: at most 20 000 points. */
  private robustSphere(): THREE.Sphere | null {
    if (this.count === 0) return null;
    const step = Math.max(1, Math.floor(this.count / 20000));
    const axes: number[][] = [[], [], []];
    for (let i = 0; i < this.count; i += step) for (let k = 0; k < 3; k++) axes[k]!.push(this.xyz[3 * i + k]!);
    const med = axes.map((a) => a.sort((x, y) => x - y)[Math.floor(a.length / 2)]!);
    const d: number[] = [];
    for (let i = 0; i < this.count; i += step) d.push(Math.hypot(this.xyz[3 * i]! - med[0]!, this.xyz[3 * i + 1]! - med[1]!, this.xyz[3 * i + 2]! - med[2]!));
    d.sort((x, y) => x - y);
    return new THREE.Sphere(new THREE.Vector3(med[0], med[1], med[2]), d[Math.floor(0.9 * (d.length - 1))]!);
  }

  /** The map images' cameras, drawn as frusta; ``up`` defaults to their average up. */
  setCameras(cams: MapCamera[], up?: number[] | null): void {
    if (this.frusta) {
      this.scene.remove(this.frusta);
      this.frusta.geometry.dispose();
    }
    const depth = Math.max(0.05, this.radius * 0.04);
    const lines = cams.flatMap((c) => frustumLines(c, depth));
    const g = new THREE.BufferGeometry();
    g.setAttribute("position", new THREE.Float32BufferAttribute(lines, 3));
    this.frusta = new THREE.LineSegments(g, new THREE.LineBasicMaterial({ color: 0x4fc3f7 }));
    this.scene.add(this.frusta);
    let u = up ? new THREE.Vector3(up[0], up[1], up[2]) : new THREE.Vector3();
    if (!up) for (const c of cams) u.add(new THREE.Vector3(-c.R[1]!, -c.R[4]!, -c.R[7]!)); // minus the image y axis
    if (u.lengthSq() < 1e-9) u = new THREE.Vector3(0, 0, 1);
    this.setUp(u.normalize());
  }

  setUp(up: THREE.Vector3): void {
    this.up.copy(up);
    this.camera.up.copy(up);
    this.home();
  }

  private fitTo(s: THREE.Sphere | null): void {
    if (!s) return;
    this.centre.copy(s.center);
    this.radius = Math.max(0.5, s.radius);
    this.camera.near = this.radius / 500;
    this.camera.far = this.radius * 50;
    this.camera.updateProjectionMatrix();
    this.home();
  }

  /** The starting view: from above and to the side of the map, looking at its centre. */
  home(): void {
    const side = new THREE.Vector3(1, 0, 0);
    if (Math.abs(side.dot(this.up)) > 0.9) side.set(0, 1, 0);
    side.sub(this.up.clone().multiplyScalar(side.dot(this.up))).normalize();
    const eye = this.centre.clone().add(side.multiplyScalar(this.radius * 1.1)).add(this.up.clone().multiplyScalar(this.radius * 0.9));
    this.camera.position.copy(eye);
    this.controls.target.copy(this.centre);
    this.controls.update();
    this.requestRender();
  }

  /** The estimated camera of a query (camera-to-map, OpenCV axes), drawn in orange; null clears it. */
  setQueryPose(pose: { R: number[]; t: number[]; width: number; height: number; fx: number; fy: number; cx: number; cy: number } | null): void {
    if (this.query) {
      this.scene.remove(this.query);
      this.query = null;
    }
    if (pose) {
      const g = new THREE.BufferGeometry();
      g.setAttribute("position", new THREE.Float32BufferAttribute(frustumLines({ name: "query", ...pose }, Math.max(0.1, this.radius * 0.09)), 3));
      this.query = new THREE.Group();
      this.query.add(new THREE.LineSegments(g, new THREE.LineBasicMaterial({ color: 0xff9800 })));
      const dot = new THREE.Mesh(new THREE.SphereGeometry(Math.max(0.02, this.radius * 0.012)), new THREE.MeshBasicMaterial({ color: 0xff9800 }));
      dot.position.set(pose.t[0]!, pose.t[1]!, pose.t[2]!);
      this.query.add(dot);
      this.scene.add(this.query);
    }
    this.requestRender();
  }

  setWaypoints(list: Marker[], selected: string | null = null): void {
    this.markerList = list;
    this.selected = selected;
    for (const m of [...this.markers.children]) {
      this.markers.remove(m);
      (m as THREE.Mesh).geometry.dispose();
    }
    const r = Math.max(0.03, this.radius * 0.015);
    for (const w of list) {
      const mesh = new THREE.Mesh(new THREE.SphereGeometry(r, 12, 8), new THREE.MeshBasicMaterial({ color: w.id === selected ? 0xffeb3b : 0xe91e63 }));
      mesh.position.set(w.position.x, w.position.y, w.position.z);
      this.markers.add(mesh);
    }
    this.requestRender();
  }

  /** Where a map point is drawn, in CSS pixels from the canvas's top left (and whether in front). */
  project(p: { x: number; y: number; z: number }): { x: number; y: number; visible: boolean } {
    const v = new THREE.Vector3(p.x, p.y, p.z).project(this.camera);
    const r = this.canvas.getBoundingClientRect();
    return { x: ((v.x + 1) / 2) * r.width, y: ((1 - v.y) / 2) * r.height, visible: v.z > -1 && v.z < 1 };
  }

  requestRender(): void {
    if (this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => {
      this.pending = false;
      this.render();
    });
  }

  render(interactive = this.moving): void {
    this.points?.geometry.setDrawRange(0, interactive ? Math.min(this.count, this.interactivePoints) : Infinity);
    this.renderer.render(this.scene, this.camera);
    this.frames++;
    this.drawLabels();
  }

  private drawLabels(): void {
    const frag: HTMLElement[] = [];
    for (const w of this.markerList) {
      const s = this.project(w.position);
      if (!s.visible) continue;
      const el = document.createElement("span");
      el.className = w.id === this.selected ? "viewer-label selected" : "viewer-label";
      el.textContent = w.name;
      el.style.transform = `translate(${Math.round(s.x + 8)}px, ${Math.round(s.y - 10)}px)`;
      frag.push(el);
    }
    this.labels.replaceChildren(...frag);
  }

  private click(e: PointerEvent): void {
    const d = this.down;
    this.down = null;
    if (!d || e.button !== 0 || Math.hypot(e.clientX - d.x, e.clientY - d.y) > 5) return;
    const r = this.canvas.getBoundingClientRect();
    const px = e.clientX - r.left, py = e.clientY - r.top;
    for (const w of this.markerList) {
      const s = this.project(w.position);
      if (s.visible && Math.hypot(s.x - px, s.y - py) < 12) {
        this.onPickMarker?.(w.id);
        return;
      }
    }
    this.onPick?.(this.pickAt(px, py, r.width, r.height));
  }

  /** The pick at CSS pixel (px, py) of a canvas of w x h. */
  pickAt(px: number, py: number, w: number, h: number): Pick {
    this.camera.updateMatrixWorld();
    const m = new THREE.Matrix4().multiplyMatrices(this.camera.projectionMatrix, this.camera.matrixWorldInverse).elements;
    let best = -1, bestD = Infinity;
    const cand: [number, number, number][] = [];
    for (let i = 0; i < this.count; i++) {
      const x = this.xyz[3 * i]!, y = this.xyz[3 * i + 1]!, z = this.xyz[3 * i + 2]!;
      const cw = m[3]! * x + m[7]! * y + m[11]! * z + m[15]!;
      if (cw <= 0) continue;
      const sx = (((m[0]! * x + m[4]! * y + m[8]! * z + m[12]!) / cw + 1) / 2) * w;
      const sy = ((1 - (m[1]! * x + m[5]! * y + m[9]! * z + m[13]!) / cw) / 2) * h;
      const dd = Math.hypot(sx - px, sy - py);
      if (dd <= PICK_PX) cand.push([i, dd, cw]);
      if (dd < bestD) { bestD = dd; best = i; }
    }
    if (cand.length) {
      const near = Math.min(...cand.map((c) => c[1]));
      const front = cand.filter((c) => c[1] <= near + 2).sort((a, b) => a[2] - b[2])[0]!;
      best = front[0];
      return { x: this.xyz[3 * best]!, y: this.xyz[3 * best + 1]!, z: this.xyz[3 * best + 2]!, kind: "point" };
    }
    const ray = new THREE.Raycaster();
    ray.setFromCamera(new THREE.Vector2((px / w) * 2 - 1, 1 - (py / h) * 2), this.camera);
    const plane = new THREE.Plane().setFromNormalAndCoplanarPoint(this.up, this.controls.target);
    const hit = new THREE.Vector3();
    if (ray.ray.intersectPlane(plane, hit) === null) hit.copy(this.controls.target);
    return { x: hit.x, y: hit.y, z: hit.z, kind: "plane" };
  }

  /** Frame time: ``frames`` frames orbiting the map, each drawn and finished (a 1-pixel read waits
   * for the GPU), as the benchmark measures it; ``interactive``: as drawn while the view moves. */
  measure(frames: number, interactive = false): FrameStats {
    const gl = this.renderer.getContext();
    const px = new Uint8Array(4);
    const times: number[] = [];
    const start = this.camera.position.clone().sub(this.controls.target);
    for (let i = 0; i < frames; i++) {
      const a = (2 * Math.PI * i) / frames;
      this.camera.position.copy(this.controls.target).add(start.clone().applyAxisAngle(this.up, a));
      this.camera.lookAt(this.controls.target);
      const t0 = performance.now();
      this.points?.geometry.setDrawRange(0, interactive ? Math.min(this.count, this.interactivePoints) : Infinity);
      this.renderer.render(this.scene, this.camera);
      gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px);
      times.push(performance.now() - t0);
    }
    this.points?.geometry.setDrawRange(0, Infinity);
    this.controls.update();
    times.sort((a, b) => a - b);
    const q = (f: number) => times[Math.min(times.length - 1, Math.floor(f * times.length))]!;
    return { frames, points: this.count, median_ms: q(0.5), p95_ms: q(0.95), mean_ms: times.reduce((a, b) => a + b, 0) / times.length };
  }
}
