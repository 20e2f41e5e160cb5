/**
 * What an app hands the session per camera frame, in WebXR's units: time in milliseconds
 * (DOMHighResTimeStamp, ``XRFrame`` time, ``performance.now()``), the VIO pose as WebXR gives it
 * (an ``XRRigidTransform`` or its column-major ``Float32Array``, OpenGL camera axes) or as a
 * row-major ``number[]`` in OpenCV camera axes (the SDK's own convention, as the Python SDK's).
 */
import type { GpsFix, Intrinsics } from "../protocol/localization.js";

/** The part of WebXR's ``XRRigidTransform`` the SDK reads (``matrix``: column-major 4x4). */
export interface XRRigidTransformLike {
  readonly matrix: Float32Array | Float64Array;
}

/**
 * A camera-to-VIO pose:
 * - ``number[]`` (16): row-major, OpenCV camera axes (x right, y down, z forward);
 * - ``Float32Array`` / ``Float64Array`` (16): column-major as WebGL and WebXR lay matrices out;
 * - an ``XRRigidTransform`` (e.g. ``XRViewerPose.transform``): its ``matrix``.
 * Typed arrays and transforms are in OpenGL camera axes (y up, z backward: WebXR's) unless the
 * frame says ``vioAxes: "opencv"``.
 */
export type PoseInput = number[] | Float32Array | Float64Array | XRRigidTransformLike;

export type CameraAxesName = "opencv" | "opengl";

/** One camera frame for ``Session.localize`` (or a ``nextFrame`` callback). */
export interface FrameInput {
  image: Uint8Array | Blob;
  /** Absent: a photo without EXIF; the node estimates the focal length. */
  intrinsics?: Intrinsics;
  vioPose: PoseInput;
  /** The camera axes of ``vioPose``; default: "opencv" for ``number[]``, "opengl" otherwise. */
  vioAxes?: CameraAxesName;
  /** When the image was taken, in milliseconds (``XRFrame`` time / ``performance.now()``). */
  time?: number;
  /** @deprecated the same in seconds; give ``time`` (milliseconds) instead. */
  timestamp?: number;
  contentType?: string;
  gps?: GpsFix | null;
}

/** Why a frame was refused before anything was sent. */
export class FrameError extends TypeError {
  override name = "FrameError";
}

const isXr = (p: PoseInput): p is XRRigidTransformLike => typeof p === "object" && p !== null && !Array.isArray(p) && "matrix" in p && !(p instanceof Float32Array) && !(p instanceof Float64Array);

/** The frame's pose as the SDK computes with it: 16 numbers, row-major, OpenCV camera axes. */
export function vioPoseRowMajor(p: PoseInput, axes?: CameraAxesName): number[] {
  let m: number[];
  let defaultAxes: CameraAxesName;
  if (Array.isArray(p)) {
    m = p;
    defaultAxes = "opencv";
  } else {
    const a = isXr(p) ? p.matrix : p;
    if (!(a instanceof Float32Array) && !(a instanceof Float64Array)) throw new FrameError("vioPose must be number[16], a Float32Array(16) or an XRRigidTransform");
    if (a.length !== 16) throw new FrameError(`vioPose has ${a.length} numbers, not 16`);
    m = [];
    for (let r = 0; r < 4; r++) for (let c = 0; c < 4; c++) m.push(a[c * 4 + r]!); // column-major -> row-major
    defaultAxes = "opengl";
  }
  if (m.length !== 16 || !m.every((x) => Number.isFinite(x))) throw new FrameError("vioPose must be 16 finite numbers");
  if ((axes ?? defaultAxes) === "opengl") {
    // camera axes OpenGL -> OpenCV: negate the camera's y and z columns (180 degrees about x)
    m = [...m];
    for (const r of [0, 4, 8]) {
      m[r + 1] = -m[r + 1]!;
      m[r + 2] = -m[r + 2]!;
    }
  }
  return m;
}

/** Whether a row-major 4x4 looks like a column-major one given as row-major (a translation in
 * the bottom row instead of the right column). */
export function looksTransposed(m: number[]): boolean {
  const bottom = Math.abs(m[12]!) + Math.abs(m[13]!) + Math.abs(m[14]!);
  return bottom > 1e-6 && Math.abs(m[15]! - 1) < 1e-9;
}

/** The frame's time in seconds (what the selector and the protocol use inside). */
export function frameSeconds(f: { time?: number; timestamp?: number }): number {
  if (f.time !== undefined) {
    if (!Number.isFinite(f.time)) throw new FrameError("frame time must be a finite number of milliseconds");
    return f.time / 1000;
  }
  if (f.timestamp !== undefined && Number.isFinite(f.timestamp)) return f.timestamp;
  throw new FrameError("a frame needs its time: `time` in milliseconds (XRFrame time, performance.now())");
}
