// The emulated immersive-ar device of tests/client/test_webxr_iwer.py (not part of the SDK): iwer's
// runtime installed over Chromium's navigator.xr before the app starts, and a scripted path: each
// page frame, the fake camera's current frame number is read from the strip coded in its bottom
// rows (the AR verifier's code: 16 blocks, dark 0 / light 1, the low 4 bits the number's popcount
// mod 16) and the headset is put at that frame's pose (xr-path.json: position and quaternion in
// the XR space, OpenGL camera axes; optional fovy, the vertical field of view), so the viewer pose of an XR frame is the camera's of the image.
import { metaQuest3, XRDevice } from "iwer";

const device = new XRDevice(metaQuest3, { stereoEnabled: false, ipd: 0 }); // one view, at the viewer
device.installRuntime({ forceInstall: true });
const st = { frame: null, decoded: 0, rejected: 0, ready: false };
window.__xr_harness = st;

fetch("./xr-path.json").then((r) => r.json()).then((path) => {
  const { bits, rows } = path.code;
  if (path.fovy) device.fovy = path.fovy; // the headset's vertical field of view (radians), as the camera's
  const probe = document.createElement("canvas");
  const ctx = probe.getContext("2d", { willReadFrequently: true });
  st.ready = true;
  const tick = () => {
    requestAnimationFrame(tick);
    const video = document.getElementById("video");
    if (!video || video.readyState < 2 || !video.videoWidth) return;
    const w = video.videoWidth, h = video.videoHeight;
    probe.width = w;
    probe.height = 1;
    ctx.drawImage(video, 0, h - Math.ceil(rows / 2), w, 1, 0, 0, w, 1); // one row in the middle of the strip
    const px = ctx.getImageData(0, 0, w, 1).data;
    let value = 0;
    for (let b = 0; b < bits; b++) {
      const x = Math.floor((b + 0.5) * (w / bits));
      value = (value << 1) | (px[x * 4] + px[x * 4 + 1] + px[x * 4 + 2] > 3 * 128 ? 1 : 0);
    }
    const num = value >> 4;
    const pop = num.toString(2).split("").filter((c) => c === "1").length % 16;
    if ((value & 15) !== pop || num >= path.poses.length) {
      st.rejected++;
      return;
    }
    if (num !== st.frame) {
      const [p, q] = path.poses[num];
      device.position.set(p[0], p[1], p[2]);
      device.quaternion.set(q[0], q[1], q[2], q[3]);
      st.frame = num;
    }
    st.decoded++;
  };
  requestAnimationFrame(tick);
});
