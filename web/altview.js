// Side view: altitude (-z) against north x, or against time. Same store as the map.
import { Chart, paddedRange } from "./chart.js";

export class AltitudeView {
  constructor(canvas, store) {
    this.chart = new Chart(canvas, { l: 34, r: 8, t: 16, b: 18 });
    this.store = store;
    this.axis = "x";            // "x" (north) or "t" (time)
    this.window = 60;           // seconds shown in time mode
    this.range = null;          // smoothed [x0, x1, y0, y1]
    this.showPlans = true;
  }

  setAxis(axis) {
    this.axis = axis;
    this.range = null;
  }

  /** Grow at once, shrink slowly, so the axes do not jitter with every frame. */
  smooth(target) {
    if (!this.range) {
      this.range = target.slice();
      return this.range;
    }
    const r = this.range;
    const k = 0.05;
    r[0] = target[0] < r[0] ? target[0] : r[0] + (target[0] - r[0]) * k;
    r[1] = target[1] > r[1] ? target[1] : r[1] + (target[1] - r[1]) * k;
    r[2] = target[2] < r[2] ? target[2] : r[2] + (target[2] - r[2]) * k;
    r[3] = target[3] > r[3] ? target[3] : r[3] + (target[3] - r[3]) * k;
    return r;
  }

  draw() {
    const s = this.store;
    const c = this.chart;
    const ctx = c.ctx;
    let xlo = Infinity;
    let xhi = -Infinity;
    let alo = 0;
    let ahi = 1;
    const take = (x, z) => {
      if (!Number.isFinite(x) || !Number.isFinite(z)) return;
      xlo = Math.min(xlo, x);
      xhi = Math.max(xhi, x);
      alo = Math.min(alo, -z);
      ahi = Math.max(ahi, -z);
    };
    const timeMode = this.axis === "t";
    for (const v of s.vehicles.values()) if (v.position) take(timeMode ? s.t : v.position[0], v.position[2]);
    if (!timeMode) {
      for (const p of s.referencePath) take(p[0], p[2]);
      for (const p of s.waypoints) take(p[0], p[2]);
    } else {
      xhi = Math.max(s.t, this.window);
      xlo = xhi - this.window;
      for (const v of s.vehicles.values()) {
        const tr = v.trail;
        for (let i = Math.max(0, tr.length - 300); i < tr.length; i += 4) take(s.t, tr.get(i, 2));
      }
    }
    if (!Number.isFinite(xlo)) {
      xlo = 0;
      xhi = 10;
    }
    const [x0, x1] = timeMode ? [xlo, Math.max(xhi, xlo + 1)] : paddedRange(xlo, xhi, 10);
    let [y0, y1] = paddedRange(alo, ahi, 4);
    if (alo >= 0) {
      // nothing below the ground: keep the ground line near the bottom edge
      y1 = Math.max(y1, 4) + Math.max(0, -0.5 - y0);
      y0 = Math.max(y0, -0.5);
    }
    const r = this.smooth([x0, x1, y0, y1]);
    if (timeMode) {
      // time always scrolls: only the altitude axis is smoothed
      r[0] = x0;
      r[1] = x1;
    }
    c.setRange(r[0], r[1], r[2], r[3]);
    c.begin(timeMode ? "altitude (m) vs time" : "altitude (m) vs north x", timeMode ? "t (s)" : "x (m)");

    // ground
    c.hline(0, "#5b4a2f", "ground");

    if (!timeMode) {
      // obstacles as vertical bands over their north extent, between z_min and z_max if given
      for (const o of s.obstacles) {
        let lo;
        let hi;
        if (o.kind === "prism" && o.vertices?.length) {
          lo = Math.min(...o.vertices.map((p) => p[0]));
          hi = Math.max(...o.vertices.map((p) => p[0]));
        } else if (o.center) {
          lo = o.center[0] - o.radius;
          hi = o.center[0] + o.radius;
        } else continue;
        const top = o.z_min == null ? r[3] : -o.z_min;
        const bottom = o.z_max == null ? r[2] : -o.z_max;
        ctx.fillStyle = "rgba(133, 147, 163, 0.18)";
        ctx.fillRect(c.sx(lo), c.sy(top), c.sx(hi) - c.sx(lo), c.sy(bottom) - c.sy(top));
      }
      if (s.referencePath.length > 1) {
        ctx.strokeStyle = "rgba(240, 180, 41, 0.45)";
        ctx.setLineDash([6, 4]);
        ctx.beginPath();
        s.referencePath.forEach((p, i) => (i ? ctx.lineTo(c.sx(p[0]), c.sy(-p[2])) : ctx.moveTo(c.sx(p[0]), c.sy(-p[2]))));
        ctx.stroke();
        ctx.setLineDash([]);
      }
      ctx.strokeStyle = "#f0b429";
      for (const p of s.waypoints) ctx.strokeRect(c.sx(p[0]) - 4, c.sy(-p[2]) - 4, 8, 8);
    }

    // trails
    ctx.lineWidth = 1;
    for (const v of s.vehicles.values()) {
      const tr = v.trail;
      if (tr.length < 2) continue;
      ctx.strokeStyle = v.color;
      ctx.globalAlpha = 0.6;
      ctx.beginPath();
      let started = false;
      for (let i = 0; i < tr.length; i++) {
        const hx = timeMode ? tr.get(i, 3) : tr.get(i, 0);
        if (timeMode && hx < r[0]) continue;
        const px = c.sx(hx);
        const py = c.sy(-tr.get(i, 2));
        if (started) ctx.lineTo(px, py);
        else {
          ctx.moveTo(px, py);
          started = true;
        }
      }
      ctx.stroke();
    }
    ctx.globalAlpha = 1;

    if (!timeMode && this.showPlans) {
      ctx.setLineDash([2, 3]);
      for (const [key, plan] of Object.entries(s.plans)) {
        if (!Array.isArray(plan) || plan.length < 2) continue;
        const v = s.vehicles.get(Number(key));
        ctx.strokeStyle = v ? v.color : "#fff";
        ctx.beginPath();
        plan.forEach((p, i) => (i ? ctx.lineTo(c.sx(p[0]), c.sy(-p[2])) : ctx.moveTo(c.sx(p[0]), c.sy(-p[2]))));
        ctx.stroke();
      }
      ctx.setLineDash([]);
    }

    if (s.reference?.position && !timeMode) {
      const p = s.reference.position;
      ctx.fillStyle = "#f0b429";
      ctx.fillRect(c.sx(p[0]) - 4, c.sy(-p[2]) - 4, 8, 8);
    }

    ctx.font = "10px ui-monospace, monospace";
    for (const v of s.vehicles.values()) {
      if (!v.position) continue;
      const px = c.sx(timeMode ? s.t : v.position[0]);
      const py = c.sy(-v.position[2]);
      ctx.fillStyle = v.lost ? "#444c57" : v.color;
      ctx.beginPath();
      ctx.arc(px, py, 4, 0, 2 * Math.PI);
      ctx.fill();
      ctx.fillStyle = "#d9e1ea";
      ctx.textBaseline = "bottom";
      ctx.fillText(String(v.id), px + 5, py - 2);
    }
    c.end();
  }
}
