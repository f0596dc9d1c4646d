// Small 2-D helpers shared by the views (world coordinates are fleet NED metres).

/** Signed area of a polygon given as [[a, b], ...] (positive = counter-clockwise in a, b). */
export function signedArea(points) {
  let s = 0;
  for (let i = 0; i < points.length; i++) {
    const [x1, y1] = points[i];
    const [x2, y2] = points[(i + 1) % points.length];
    s += x1 * y2 - x2 * y1;
  }
  return s / 2;
}

/** Convex hull of [[x, y], ...] (monotone chain), collinear points dropped; [] if degenerate. */
export function convexHull(points) {
  const pts = points.map((p) => [p[0], p[1]]).sort((a, b) => a[0] - b[0] || a[1] - b[1]);
  if (pts.length < 3) return [];
  const cross = (o, a, b) => (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
  const half = (list) => {
    const out = [];
    for (const p of list) {
      while (out.length >= 2 && cross(out[out.length - 2], out[out.length - 1], p) <= 1e-9) out.pop();
      out.push(p);
    }
    out.pop();
    return out;
  };
  const hull = [...half(pts), ...half(pts.slice().reverse())];
  return hull.length >= 3 ? hull : [];
}

export function pointInPolygon(px, py, points) {
  let inside = false;
  for (let i = 0, j = points.length - 1; i < points.length; j = i++) {
    const [xi, yi] = points[i];
    const [xj, yj] = points[j];
    if ((yi > py) !== (yj > py) && px < ((xj - xi) * (py - yi)) / (yj - yi) + xi) inside = !inside;
  }
  return inside;
}

/** Distance from (px, py) to segment a-b. */
export function segmentDistance(px, py, ax, ay, bx, by) {
  const dx = bx - ax;
  const dy = by - ay;
  const len2 = dx * dx + dy * dy;
  let u = len2 > 0 ? ((px - ax) * dx + (py - ay) * dy) / len2 : 0;
  u = Math.max(0, Math.min(1, u));
  return Math.hypot(px - (ax + u * dx), py - (ay + u * dy));
}

/** Horizontal clearance from point (x, y) to an API obstacle's surface (negative inside). */
export function obstacleClearance(obs, x, y) {
  if (obs.kind === "prism" && Array.isArray(obs.vertices) && obs.vertices.length >= 3) {
    const v = obs.vertices;
    let d = Infinity;
    for (let i = 0; i < v.length; i++) {
      const a = v[i];
      const b = v[(i + 1) % v.length];
      d = Math.min(d, segmentDistance(x, y, a[0], a[1], b[0], b[1]));
    }
    return pointInPolygon(x, y, v) ? -d : d;
  }
  const c = obs.center || [0, 0];
  return Math.hypot(x - c[0], y - c[1]) - (obs.radius || 0);
}

/** A "nice" grid step (1, 2, 5 × 10^k) at least `min` long. */
export function niceStep(min) {
  if (!(min > 0) || !Number.isFinite(min)) return 1;
  const p = 10 ** Math.floor(Math.log10(min));
  for (const m of [1, 2, 5, 10]) if (m * p >= min) return m * p;
  return 10 * p;
}

/** Label for a grid value without float noise (0.30000000000000004 -> "0.3"). */
export function gridLabel(v, step) {
  const digits = step >= 1 ? 0 : Math.min(6, Math.ceil(-Math.log10(step)));
  return (Math.abs(v) < step / 1e6 ? 0 : v).toFixed(digits);
}

/** Draw an arrow from (x1, y1) to (x2, y2) in screen pixels. */
export function arrow(ctx, x1, y1, x2, y2, head = 6) {
  const len = Math.hypot(x2 - x1, y2 - y1);
  if (len < 1) return;
  const a = Math.atan2(y2 - y1, x2 - x1);
  ctx.beginPath();
  ctx.moveTo(x1, y1);
  ctx.lineTo(x2, y2);
  const h = Math.min(head, len * 0.6);
  ctx.moveTo(x2, y2);
  ctx.lineTo(x2 - h * Math.cos(a - 0.45), y2 - h * Math.sin(a - 0.45));
  ctx.moveTo(x2, y2);
  ctx.lineTo(x2 - h * Math.cos(a + 0.45), y2 - h * Math.sin(a + 0.45));
  ctx.stroke();
}

/**
 * Trace the outline of a convex polygon grown by `d` (its Minkowski sum with a disk): edges
 * pushed out along their normals joined by arcs at the vertices. Points in screen pixels.
 */
export function traceGrownPolygon(ctx, pts, d) {
  const n = pts.length;
  if (n < 3) return;
  const ccw = signedArea(pts) > 0;
  const p = ccw ? pts : pts.slice().reverse();
  const normals = [];
  for (let i = 0; i < n; i++) {
    const [x1, y1] = p[i];
    const [x2, y2] = p[(i + 1) % n];
    const len = Math.hypot(x2 - x1, y2 - y1) || 1;
    // outward normal of a counter-clockwise edge (in a y-down pixel frame "ccw" is mirrored,
    // and the arc direction below follows the same orientation, so the result is consistent)
    normals.push([(y2 - y1) / len, -(x2 - x1) / len]);
  }
  ctx.beginPath();
  for (let i = 0; i < n; i++) {
    const prev = normals[(i - 1 + n) % n];
    const next = normals[i];
    const a0 = Math.atan2(prev[1], prev[0]);
    const a1 = Math.atan2(next[1], next[0]);
    ctx.arc(p[i][0], p[i][1], d, a0, a1, false);
  }
  ctx.closePath();
}
