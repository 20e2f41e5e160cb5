// The few WebXR types the Scan page uses (TypeScript's DOM library has none; the WebXR Device API
// and its Raw Camera Access module: https://immersive-web.github.io/webxr/).
interface XRRigidTransform { readonly matrix: Float32Array; readonly inverse: XRRigidTransform }
interface XRView { readonly transform: XRRigidTransform; readonly projectionMatrix: Float32Array }
interface XRViewerPose { readonly transform: XRRigidTransform; readonly views: readonly XRView[] }
interface XRReferenceSpace { readonly __brand?: "XRReferenceSpace" }
interface XRFrame { getViewerPose(space: XRReferenceSpace): XRViewerPose | null }
interface XRViewport { readonly x: number; readonly y: number; readonly width: number; readonly height: number }
interface XRSession {
  readonly enabledFeatures?: readonly string[];
  requestAnimationFrame(cb: (time: number, frame: XRFrame) => void): number;
  requestReferenceSpace(type: string): Promise<XRReferenceSpace>;
  updateRenderState(state: { baseLayer?: XRWebGLLayer }): Promise<void>;
  end(): Promise<void>;
}
interface XRSystem {
  isSessionSupported(mode: string): Promise<boolean>;
  requestSession(mode: string, init?: { optionalFeatures?: string[]; requiredFeatures?: string[]; domOverlay?: { root: Element } }): Promise<XRSession>;
}
declare class XRWebGLLayer {
  constructor(session: XRSession, gl: WebGL2RenderingContext);
  readonly framebuffer: WebGLFramebuffer | null;
  getViewport(view: XRView): XRViewport | null;
}
declare class XRWebGLBinding {
  constructor(session: XRSession, gl: WebGL2RenderingContext);
}
interface Navigator { readonly xr?: XRSystem }
