// Map layers drawn over or under the fleet that need only the map's view and state: the metres
// grid and scale bar, markers for drones outside the view, the prism being drawn, and the
// "not live" notice. Each takes the MapView and its 2D context.
import { convexHull, gridLabel, niceStep } from "./geometry.js";

export function drawGrid(map, ctx) {
  const v = map.view;
  const step = niceStep(70 / v.scale);
  const [nTop, eLeft] = v.toWorld(0, 0);
  const [nBot, eRight] = v.toWorld(v.width, v.height);
  ctx.lineWidth = 1;
  ctx.font = "10px ui-monospace, monospace";
  ctx.fillStyle = "#6b7888";
  ctx.textBaseline = "top";
  for (let e = Math.ceil(eLeft / step) * step; e <= eRight; e += step) {
    const [sx] = v.toScreen(0, e);
    ctx.strokeStyle = Math.abs(e) < step / 2 ? "#3a4758" : "#1c2430";
    ctx.beginPath();
    ctx.moveTo(Math.round(sx) + 0.5, 0);
    ctx.lineTo(Math.round(sx) + 0.5, v.height);
    ctx.stroke();
    ctx.fillText(`${gridLabel(e, step)}`, sx + 2, v.height - 12);
  }
  for (let n = Math.ceil(nBot / step) * step; n <= nTop; n += step) {
    const [, sy] = v.toScreen(n, 0);
    ctx.strokeStyle = Math.abs(n) < step / 2 ? "#3a4758" : "#1c2430";
    ctx.beginPath();
    ctx.moveTo(0, Math.round(sy) + 0.5);
    ctx.lineTo(v.width, Math.round(sy) + 0.5);
    ctx.stroke();
    ctx.fillText(`${gridLabel(n, step)}`, 2, sy + 2);
  }
  ctx.fillStyle = "#8593a3";
  ctx.fillText("N ↑  E →  (m)", v.width - 86, 4);
}

export function drawScale(map, ctx) {
  const v = map.view;
  const step = niceStep(80 / v.scale);
  const len = step * v.scale;
  const x0 = v.width - len - 14;
  const y0 = v.height - 22;
  ctx.strokeStyle = "#d9e1ea";
  ctx.lineWidth = 2;
  ctx.beginPath();
  ctx.moveTo(x0, y0);
  ctx.lineTo(x0 + len, y0);
  ctx.stroke();
  ctx.fillStyle = "#d9e1ea";
  ctx.textBaseline = "bottom";
  ctx.fillText(`${gridLabel(step, step)} m`, x0, y0 - 2);
}

export function drawPrismDraft(map, ctx) {
  const pts = map.prism;
  if (!pts.length) return;
  const hull = convexHull(pts);
  ctx.strokeStyle = "#ff8c42";
  ctx.fillStyle = "rgba(255, 140, 66, 0.18)";
  ctx.lineWidth = 1.5;
  ctx.setLineDash([4, 3]);
  if (hull.length >= 3) {
    ctx.beginPath();
    hull.forEach((p, i) => {
      const [x, y] = map.view.toScreen(p[0], p[1]);
      if (i) ctx.lineTo(x, y);
      else ctx.moveTo(x, y);
    });
    ctx.closePath();
    ctx.fill();
    ctx.stroke();
  } else if (pts.length === 2) {
    map.polyline(ctx, pts, (p, i) => p[i][0], (p, i) => p[i][1], 2);
  }
  ctx.setLineDash([]);
  ctx.fillStyle = "#ff8c42";
  for (const p of pts) {
    const [x, y] = map.view.toScreen(p[0], p[1]);
    ctx.fillRect(x - 3, y - 3, 6, 6);
  }
}

/** Positions are not live: say so over the map, so nobody steers by a frozen picture. */
export function drawStale(map, ctx) {
  const v = map.view;
  ctx.fillStyle = "rgba(12, 16, 21, 0.55)";
  ctx.fillRect(0, 0, v.width, v.height);
  ctx.font = "bold 15px system-ui, sans-serif";
  const w = ctx.measureText(map.staleText).width;
  ctx.fillStyle = "rgba(92, 22, 22, 0.92)";
  ctx.fillRect(v.width / 2 - w / 2 - 12, 28, w + 24, 28);
  ctx.fillStyle = "#ffffff";
  ctx.textBaseline = "middle";
  ctx.fillText(map.staleText, v.width / 2 - w / 2, 42);
  ctx.font = "11px ui-monospace, monospace";
}

/** A marker on the edge of the map for each drone outside the view, pointing at it. */
export function drawOffscreen(map, ctx) {
  const v = map.view;
  const m = 14;
  ctx.font = "11px ui-monospace, monospace";
  ctx.textBaseline = "middle";
  for (const d of map.store.vehicles.values()) {
    if (!d.position || map.inView(d.position[0], d.position[1])) continue;
    const [sx, sy] = v.toScreen(d.position[0], d.position[1]);
    const cx = v.width / 2;
    const cy = v.height / 2;
    const dx = sx - cx;
    const dy = sy - cy;
    const k = Math.min((v.width / 2 - m) / Math.abs(dx || 1e-9), (v.height / 2 - m) / Math.abs(dy || 1e-9));
    const ex = cx + dx * k;
    const ey = cy + dy * k;
    const a = Math.atan2(dy, dx);
    ctx.fillStyle = d.lost ? "#444c57" : d.color;
    ctx.beginPath();
    ctx.moveTo(ex + 9 * Math.cos(a), ey + 9 * Math.sin(a));
    ctx.lineTo(ex + 7 * Math.cos(a + 2.5), ey + 7 * Math.sin(a + 2.5));
    ctx.lineTo(ex + 7 * Math.cos(a - 2.5), ey + 7 * Math.sin(a - 2.5));
    ctx.closePath();
    ctx.fill();
    ctx.fillStyle = d.lost ? "#ff5c5c" : "#ffffff";
    const label = d.lost ? `${d.id} LOST` : String(d.id);
    const tx = ex < cx ? ex + 10 : ex - 10 - ctx.measureText(label).width;
    ctx.fillText(label, tx, ey + (ey < cy ? 10 : -10));
  }
}
