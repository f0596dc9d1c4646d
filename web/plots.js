// Rolling time plots: solve time vs the tick deadline, minimum separation / clearance vs their
// safety lines, formation error, and |u| per drone. Data come from the store's rings.
import { Chart, paddedRange } from "./chart.js";

function drawSeries(chart, ring, color, t0) {
  const ctx = chart.ctx;
  ctx.strokeStyle = color;
  ctx.lineWidth = 1.3;
  ctx.beginPath();
  let started = false;
  // Find the first sample inside the window by scanning back from the newest (rings are in time order).
  let i = ring.length - 1;
  while (i > 0 && ring.get(i - 1, 0) >= t0) i--;
  if (i > 0) i--;
  for (; i < ring.length; i++) {
    const v = ring.get(i, 1);
    if (!Number.isFinite(v)) continue;
    const px = chart.sx(ring.get(i, 0));
    const py = chart.sy(v);
    if (started) ctx.lineTo(px, py);
    else {
      ctx.moveTo(px, py);
      started = true;
    }
  }
  ctx.stroke();
}

/** Ticks flown on a fallback: ticks along the bottom (orange = shifted plan, red = brake). */
function drawFallbacks(chart, ring, t0) {
  const ctx = chart.ctx;
  const y = chart.height - chart.pad.b;
  for (let i = ring.length - 1; i >= 0; i--) {
    const t = ring.get(i, 0);
    if (t < t0) break;
    ctx.fillStyle = ring.get(i, 1) === 2 ? "#ff5c5c" : "#ff8c42";
    ctx.fillRect(chart.sx(t) - 1, y - 6, 2, 6);
  }
}

function windowMax(ring, t0) {
  let hi = -Infinity;
  let lo = Infinity;
  for (let i = ring.length - 1; i >= 0; i--) {
    if (ring.get(i, 0) < t0) break;
    const v = ring.get(i, 1);
    if (Number.isFinite(v)) {
      hi = Math.max(hi, v);
      lo = Math.min(lo, v);
    }
  }
  return [lo, hi];
}

/** Series names on a header row of their own, under the title (see LEGEND_PAD). */
function legend(chart, items) {
  const ctx = chart.ctx;
  let x = chart.width - chart.pad.r;
  const y = 14;
  ctx.textBaseline = "top";
  const widths = items.map(([label]) => ctx.measureText(label).width);
  for (let k = items.length - 1; k >= 0; k--) {
    x -= widths[k];
    ctx.fillStyle = items[k][1];
    ctx.fillText(items[k][0], x, y);
    x -= 10;
  }
}

// Charts with a legend get a second header row so names never sit on the data or line labels.
const LEGEND_PAD = { l: 38, r: 8, t: 28, b: 18 };

export class Plots {
  constructor(canvases, store) {
    this.store = store;
    this.window = 60;
    this.charts = {
      solve: new Chart(canvases.solve, LEGEND_PAD),
      dist: new Chart(canvases.dist, LEGEND_PAD),
      ferr: new Chart(canvases.ferr),
      input: new Chart(canvases.input),
    };
    this.drawn = -1;
  }

  draw(force = false) {
    const s = this.store;
    const resized = Object.values(this.charts).some((c) => c.resized);
    if (this.drawn === s.version && !resized && !force) return;
    this.drawn = s.version;
    for (const c of Object.values(this.charts)) c.resized = false;
    const t1 = Math.max(s.t, this.window);
    const t0 = t1 - this.window;
    const sr = s.series;

    // solve time vs deadline
    {
      const c = this.charts.solve;
      const [, hi] = windowMax(sr.solve, t0);
      const deadline = sr.deadline.last(1);
      const top = Math.max(Number.isFinite(hi) ? hi : 0, Number.isFinite(deadline) ? deadline * 1.15 : 10);
      c.setRange(t0, t1, 0, top * 1.05);
      c.begin("solve time (ms)");
      c.hline(deadline, "#ff5c5c", "deadline", "left");
      drawSeries(c, sr.solve, "#4aa3ff", t0);
      drawFallbacks(c, sr.fallback, t0);
      c.end();
      legend(c, [["solve", "#4aa3ff"], ["shifted", "#ff8c42"], ["brake", "#ff5c5c"]]);
    }
    // minimum distances vs safety lines
    {
      const c = this.charts.dist;
      const sep = s.separationLimit();
      const clr = s.clearanceLimit();
      const [lo1, hi1] = windowMax(sr.separation, t0);
      const [lo2, hi2] = windowMax(sr.clearance, t0);
      const lo = Math.min(0, lo1, lo2);
      const hi = Math.max(sep, clr, Number.isFinite(hi1) ? hi1 : 0, Number.isFinite(hi2) ? hi2 : 0);
      c.setRange(t0, t1, lo, hi * 1.1 + 0.1);
      c.begin("min distance (m)");
      c.hline(sep, "#ff5c5c", "sep. limit", "left");
      // the lower line's label goes under it, so the two never overlap when the lines are close
      c.hline(clr, "#ff8c42", "clear. limit", "right", clr <= sep);
      drawSeries(c, sr.separation, "#4aa3ff", t0);
      drawSeries(c, sr.clearance, "#3fbf7f", t0);
      c.end();
      legend(c, [["separation", "#4aa3ff"], ["clearance", "#3fbf7f"]]);
    }
    // formation error
    {
      const c = this.charts.ferr;
      const [, hi] = windowMax(sr.formation, t0);
      c.setRange(t0, t1, 0, Math.max(0.5, Number.isFinite(hi) ? hi * 1.1 : 0));
      c.begin("formation error (m)");
      drawSeries(c, sr.formation, "#e86bd2", t0);
      c.end();
    }
    // input magnitude per drone
    {
      const c = this.charts.input;
      let hi = 0.5;
      for (const ring of sr.inputs.values()) {
        const [, h] = windowMax(ring, t0);
        if (Number.isFinite(h)) hi = Math.max(hi, h);
      }
      const [, top] = paddedRange(0, hi, 0.5);
      c.setRange(t0, t1, 0, top);
      c.begin("|u| per drone (m/s²)");
      for (const [id, ring] of sr.inputs) {
        const v = s.vehicles.get(id);
        drawSeries(c, ring, v ? v.color : "#ffffff", t0);
      }
      c.end();
    }
  }
}
