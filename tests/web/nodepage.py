"""What the node page's geo-registration tests share: finding a map point on the 3D canvas."""

from __future__ import annotations

#: ``([a, c]) => {x, y}``: the page position of the visible map point drawn nearest the spot
#: (a, c) of the 3D canvas (fractions of its width and height), after scrolling the canvas into view.
NEAREST_MAP_POINT_JS = """([a, c]) => {
    const v = window.__openflame.node.viewer, xyz = v.xyz;
    v.canvas.scrollIntoView({ block: "center" });
    const r = v.canvas.getBoundingClientRect(), sx = a * r.width, sy = c * r.height;
    let best = null, bd = Infinity;
    for (let i = 0; i < xyz.length / 3; i += 3) {
      const s = v.project({ x: xyz[3 * i], y: xyz[3 * i + 1], z: xyz[3 * i + 2] });
      const d = Math.hypot(s.x - sx, s.y - sy);
      if (s.visible && d < bd) { bd = d; best = { x: r.left + s.x, y: r.top + s.y }; }
    }
    return best;
}"""
