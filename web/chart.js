// Minimal 2-D chart frame on a canvas: autoscaled axes with nice ticks, drawn by the altitude
// view and the time plots. Keeps its canvas sized to the CSS box at device pixel ratio.
import { gridLabel, niceStep } from "./geometry.js";

export class Chart {
  constructor(canvas, pad = { l: 38, r: 8, t: 16, b: 18 }) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.pad = pad;
    this.width = 1;
    this.height = 1;
    this.dpr = 1;
    this.x0 = 0; this.x1 = 1; this.y0 = 0; this.y1 = 1;
    new ResizeObserver(() => this.resize()).observe(canvas);
    this.resize();
  }

  resize() {
    const r = this.canvas.getBoundingClientRect();
    this.dpr = window.devicePixelRatio || 1;
    this.canvas.width = Math.max(1, Math.round(r.width * this.dpr));
    this.canvas.height = Math.max(1, Math.round(r.height * this.dpr));
    this.width = r.width;
    this.height = r.height;
    this.resized = true;
  }

  setRange(x0, x1, y0, y1) {
    this.x0 = x0;
    this.x1 = x1 > x0 ? x1 : x0 + 1;
    this.y0 = y0;
    this.y1 = y1 > y0 ? y1 : y0 + 1;
  }

  sx(x) {
    const { l, r } = this.pad;
    return l + ((x - this.x0) / (this.x1 - this.x0)) * (this.width - l - r);
  }

  sy(y) {
    const { t, b } = this.pad;
    return this.height - b - ((y - this.y0) / (this.y1 - this.y0)) * (this.height - t - b);
  }

  /** Clear, draw grid + tick labels + title; leaves a clip to the plot area set (restore()). */
  begin(title, xUnit = "") {
    const ctx = this.ctx;
    ctx.setTransform(this.dpr, 0, 0, this.dpr, 0, 0);
    ctx.clearRect(0, 0, this.width, this.height);
    ctx.font = "10px ui-monospace, monospace";
    ctx.lineWidth = 1;
    const { l, r, t, b } = this.pad;
    const xs = niceStep(((this.x1 - this.x0) * 60) / Math.max(1, this.width - l - r));
    const ys = niceStep(((this.y1 - this.y0) * 24) / Math.max(1, this.height - t - b));
    ctx.fillStyle = "#6b7888";
    ctx.textBaseline = "top";
    for (let x = Math.ceil(this.x0 / xs) * xs; x <= this.x1 + 1e-9; x += xs) {
      const px = Math.round(this.sx(x)) + 0.5;
      ctx.strokeStyle = "#1c2430";
      ctx.beginPath();
      ctx.moveTo(px, t);
      ctx.lineTo(px, this.height - b);
      ctx.stroke();
      const label = gridLabel(x, xs);
      if (px + 2 + ctx.measureText(label).width < this.width - 1) ctx.fillText(label, px + 2, this.height - b + 3);
    }
    ctx.textBaseline = "middle";
    for (let y = Math.ceil(this.y0 / ys) * ys; y <= this.y1 + 1e-9; y += ys) {
      const py = Math.round(this.sy(y)) + 0.5;
      ctx.strokeStyle = "#1c2430";
      ctx.beginPath();
      ctx.moveTo(l, py);
      ctx.lineTo(this.width - r, py);
      ctx.stroke();
      const label = gridLabel(y, ys);
      ctx.fillText(label, l - 4 - ctx.measureText(label).width, py);
    }
    ctx.fillStyle = "#8593a3";
    ctx.textBaseline = "top";
    ctx.fillText(title, l, 2);
    if (xUnit) ctx.fillText(xUnit, this.width - r - ctx.measureText(xUnit).width, 2);
    ctx.save();
    ctx.beginPath();
    ctx.rect(l, t, this.width - l - r, this.height - t - b);
    ctx.clip();
  }

  end() {
    this.ctx.restore();
  }

  /** Dashed horizontal line at value y, labelled above it (or below, for the lower of two). */
  hline(y, color, label, align = "right", below = false) {
    if (!Number.isFinite(y)) return;
    const ctx = this.ctx;
    const py = this.sy(y);
    ctx.strokeStyle = color;
    ctx.setLineDash([5, 4]);
    ctx.lineWidth = 1;
    ctx.beginPath();
    ctx.moveTo(this.pad.l, py);
    ctx.lineTo(this.width - this.pad.r, py);
    ctx.stroke();
    ctx.setLineDash([]);
    if (label) {
      // under the line only where there is room above the x axis
      if (below && py + 13 > this.height - this.pad.b) below = false;
      ctx.fillStyle = color;
      ctx.textBaseline = below ? "top" : "bottom";
      const x = align === "right" ? this.width - this.pad.r - ctx.measureText(label).width - 2 : this.pad.l + 2;
      ctx.fillText(label, x, below ? py + 2 : py - 1);
    }
  }
}

/** Round a data range outwards; keeps a minimum span so flat series stay readable. */
export function paddedRange(lo, hi, minSpan = 1) {
  if (!Number.isFinite(lo) || !Number.isFinite(hi)) return [0, minSpan];
  if (hi - lo < minSpan) {
    const mid = (hi + lo) / 2;
    lo = mid - minSpan / 2;
    hi = mid + minSpan / 2;
  }
  const pad = (hi - lo) * 0.08;
  return [lo - pad, hi + pad];
}
