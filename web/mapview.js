// Top-down map of the fleet (north up, east right): grid, reference and its path, waypoints,
// obstacles with their safety rings and velocities, sensing ranges, trails, MPC plans, drones,
// and the warnings highlighted. Drawing happens in draw(), called from the rAF loop; pointer and
// wheel input (pan, zoom, editing obstacles and waypoints) is bound by mapinput.js.
import { arrow, convexHull, obstacleClearance, traceGrownPolygon } from "./geometry.js";
import { bindMapInput } from "./mapinput.js";
import { drawGrid, drawOffscreen, drawPrismDraft, drawScale, drawStale } from "./maplayers.js";
import { Viewport } from "./viewport.js";

const VELOCITY_ARROW_S = 2.0;   // a velocity arrow points where the thing will be in this many seconds

export class MapView {
  /**
   * @param {HTMLCanvasElement} canvas
   * @param {import("./store.js").Store} store
   * @param {object} hooks {onAddObstacle(x, y), onMoveObstacle(obs, dx, dy), onSelectObstacle(obs|null),
   *                        onDraftChange(), onCursor(x, y)}
   */
  constructor(canvas, store, hooks) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.store = store;
    this.hooks = hooks;
    this.view = new Viewport();
    this.tool = "select";
    this.show = { sensing: false, plans: true, trails: true, follow: false };
    this.draft = null;             // {points: [[x, y, z]], selected: index | -1} while editing waypoints
    this.selectedObstacle = null;  // id
    this.moving = null;            // {id, dx, dy} obstacle drag preview (world metres)
    this.drag = null;
    this.dirty = true;
    this.fitted = false;
    // Until the operator pans or zooms, the view keeps the fleet, the reference path, the
    // waypoints and the obstacles in sight (re-fitting when something leaves it); "Fit" or a
    // double-click hands the view back to this automatic mode.
    this.autoFit = true;
    this.hover = false;            // pointer over the map
    this.pointer = null;           // [sx, sy] CSS px of the pointer while over the map
    this.prism = null;             // [[x, y], ...] corners clicked so far with the prism tool
    this.staleText = "";           // set while no live frames arrive: drawn across the map
    this.dpr = 1;
    new ResizeObserver(() => this.resize()).observe(canvas);
    this.resize();
    bindMapInput(this);
  }

  resize() {
    const r = this.canvas.getBoundingClientRect();
    this.dpr = window.devicePixelRatio || 1;
    this.canvas.width = Math.max(1, Math.round(r.width * this.dpr));
    this.canvas.height = Math.max(1, Math.round(r.height * this.dpr));
    this.view.width = r.width;
    this.view.height = r.height;
    this.dirty = true;
  }

  setTool(tool) {
    this.tool = tool;
    this.prism = tool === "prism" ? [] : null;
    this.canvas.classList.toggle("tool-obstacle", tool === "obstacle" || tool === "prism");
    this.canvas.classList.toggle("tool-waypoints", tool === "waypoints");
    this.dirty = true;
  }

  /** Bounding box of everything worth seeing, [xmin, xmax, ymin, ymax] or null. */
  extent() {
    const xs = [];
    const ys = [];
    const add = (x, y) => {
      if (Number.isFinite(x) && Number.isFinite(y)) {
        xs.push(x);
        ys.push(y);
      }
    };
    const s = this.store;
    for (const v of s.vehicles.values()) if (v.position) add(v.position[0], v.position[1]);
    for (const p of s.referencePath) add(p[0], p[1]);
    for (const p of s.waypoints) add(p[0], p[1]);
    for (const o of s.obstacles) {
      if (o.kind === "prism") for (const p of o.vertices || []) add(p[0], p[1]);
      else if (o.center) {
        add(o.center[0] - o.radius, o.center[1] - o.radius);
        add(o.center[0] + o.radius, o.center[1] + o.radius);
      }
    }
    if (this.draft) for (const p of this.draft.points) add(p[0], p[1]);
    if (!xs.length) return null;
    return [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  }

  fit() {
    const e = this.extent();
    if (!e) return false;
    this.view.fit(e[0] - 2, e[1] + 2, e[2] - 2, e[3] + 2);
    this.autoFit = true;
    this.dirty = true;
    return true;
  }

  /** Whether world point (x, y) is on the canvas, `inset` CSS pixels inside its edges. */
  inView(x, y, inset = 0) {
    const [sx, sy] = this.view.toScreen(x, y);
    return sx >= inset && sy >= inset && sx <= this.view.width - inset && sy <= this.view.height - inset;
  }

  /** Automatic mode: re-fit when a drone or the reference comes near the edge of the view. */
  keepInView() {
    const s = this.store;
    let out = false;
    for (const v of s.vehicles.values()) if (v.position && !this.inView(v.position[0], v.position[1], 12)) out = true;
    if (s.reference?.position && !this.inView(s.reference.position[0], s.reference.position[1], 12)) out = true;
    if (out) this.fit();
  }

  /** The operator took the view: stop re-fitting automatically. */
  takeView() {
    this.autoFit = false;
  }

  // ---- drawing -----------------------------------------------------------------------------

  draw() {
    const s = this.store;
    if (!this.fitted && s.vehicles.size && this.fit()) this.fitted = true;
    if (this.show.follow) this.follow();
    else if (this.autoFit && this.fitted && !this.drag && !this.hover) this.keepInView();
    // The view can move under a still pointer (the first fit, follow, a zoom): the readout
    // names the point under the pointer in the view being drawn, not the one it moved in.
    if (this.hover && this.pointer) this.hooks.onCursor(...this.view.toWorld(...this.pointer));
    const ctx = this.ctx;
    ctx.setTransform(this.dpr, 0, 0, this.dpr, 0, 0);
    ctx.clearRect(0, 0, this.view.width, this.view.height);
    drawGrid(this, ctx);
    this.drawReference(ctx);
    this.drawWaypoints(ctx, s.waypoints, "#f0b429", Boolean(this.draft));
    const warn = this.warningTargets();
    this.drawObstacles(ctx, warn);
    if (this.show.sensing) this.drawSensing(ctx);
    if (this.show.trails) this.drawTrails(ctx);
    if (this.show.plans) this.drawPlans(ctx);
    this.drawDrones(ctx, warn);
    drawOffscreen(this, ctx);
    if (this.draft) this.drawDraft(ctx);
    if (this.prism) drawPrismDraft(this, ctx);
    drawScale(this, ctx);
    if (this.staleText) drawStale(this, ctx);
    this.dirty = false;
  }

  follow() {
    let n = 0;
    let sx = 0;
    let sy = 0;
    for (const v of this.store.vehicles.values()) {
      if (!v.position) continue;
      sx += v.position[0];
      sy += v.position[1];
      n++;
    }
    if (n) {
      this.view.cn = sx / n;
      this.view.ce = sy / n;
    }
  }



  polyline(ctx, pts, getX, getY, n) {
    ctx.beginPath();
    let started = false;
    for (let i = 0; i < n; i++) {
      const x = getX(pts, i);
      const y = getY(pts, i);
      if (!Number.isFinite(x) || !Number.isFinite(y)) continue;
      const [sx, sy] = this.view.toScreen(x, y);
      if (started) ctx.lineTo(sx, sy);
      else {
        ctx.moveTo(sx, sy);
        started = true;
      }
    }
    ctx.stroke();
  }

  drawReference(ctx) {
    const s = this.store;
    const path = s.referencePath;
    if (path.length > 1) {
      ctx.strokeStyle = "rgba(240, 180, 41, 0.45)";
      ctx.lineWidth = 1.5;
      ctx.setLineDash([6, 4]);
      this.polyline(ctx, path, (p, i) => p[i][0], (p, i) => p[i][1], path.length);
      ctx.setLineDash([]);
    }
    const tr = s.referenceTrail;
    if (tr.length > 1) {
      ctx.strokeStyle = "rgba(240, 180, 41, 0.9)";
      ctx.lineWidth = 1.5;
      this.polyline(ctx, tr, (r, i) => r.get(i, 0), (r, i) => r.get(i, 1), tr.length);
    }
    if (s.reference?.position) {
      const [x, y] = s.reference.position;
      const [sx, sy] = this.view.toScreen(x, y);
      ctx.fillStyle = "#f0b429";
      ctx.beginPath();
      ctx.moveTo(sx, sy - 7);
      ctx.lineTo(sx + 7, sy);
      ctx.lineTo(sx, sy + 7);
      ctx.lineTo(sx - 7, sy);
      ctx.closePath();
      ctx.fill();
      const vel = s.reference.velocity;
      if (vel) {
        ctx.strokeStyle = "#f0b429";
        ctx.lineWidth = 1.5;
        const [ex, ey] = this.view.toScreen(x + vel[0] * VELOCITY_ARROW_S, y + vel[1] * VELOCITY_ARROW_S);
        arrow(ctx, sx, sy, ex, ey);
      }
      ctx.fillStyle = "#f0b429";
      ctx.textBaseline = "middle";
      ctx.fillText("ref", sx + 9, sy - 8);
    }
  }

  drawWaypoints(ctx, pts, color, faded) {
    if (!pts.length) return;
    ctx.globalAlpha = faded ? 0.35 : 1;
    ctx.strokeStyle = color;
    ctx.lineWidth = 1;
    ctx.fillStyle = color;
    ctx.textBaseline = "bottom";
    pts.forEach((p, i) => {
      const [sx, sy] = this.view.toScreen(p[0], p[1]);
      ctx.strokeRect(sx - 5, sy - 5, 10, 10);
      ctx.fillText(`W${i + 1}`, sx + 7, sy - 4);
    });
    ctx.globalAlpha = 1;
  }

  drawDraft(ctx) {
    const pts = this.draft.points;
    ctx.strokeStyle = "#ff8c42";
    ctx.lineWidth = 1.5;
    ctx.setLineDash([4, 3]);
    this.polyline(ctx, pts, (p, i) => p[i][0], (p, i) => p[i][1], pts.length);
    ctx.setLineDash([]);
    ctx.textBaseline = "bottom";
    pts.forEach((p, i) => {
      const [sx, sy] = this.view.toScreen(p[0], p[1]);
      ctx.fillStyle = i === this.draft.selected ? "#ffffff" : "#ff8c42";
      ctx.beginPath();
      ctx.arc(sx, sy, 6, 0, 2 * Math.PI);
      ctx.fill();
      ctx.fillStyle = "#ff8c42";
      ctx.fillText(`${i + 1}`, sx + 8, sy - 4);
    });
  }

  /** Which drones / obstacles the current warnings point at. */
  warningTargets() {
    const drones = new Set();
    const obstacles = new Set();
    const pairs = [];
    const s = this.store;
    for (const w of s.activeWarnings()) {
      const ids = Array.isArray(w.ids) ? w.ids : [];
      const nums = ids.filter((i) => typeof i === "number" || /^\d+$/.test(String(i))).map(Number);
      const strs = ids.filter((i) => typeof i === "string" && !/^\d+$/.test(i));
      // the service names the obstacle in "obstacle" (beside "ids", which then holds the drone)
      if (typeof w.obstacle === "string") strs.push(w.obstacle);
      for (const id of nums) drones.add(id);
      if (w.kind === "separation" && nums.length >= 2) pairs.push([nums[0], nums[1]]);
      if (w.kind === "clearance") {
        for (const id of strs) obstacles.add(id);
        // No obstacle named: highlight the one nearest each warned drone.
        if (!strs.length) {
          for (const id of nums) {
            const v = s.vehicles.get(id);
            if (!v?.position) continue;
            let best = null;
            let bestD = Infinity;
            for (const o of s.obstacles) {
              const d = obstacleClearance(o, v.position[0], v.position[1]);
              if (d < bestD) {
                bestD = d;
                best = o;
              }
            }
            if (best) obstacles.add(best.id);
          }
        }
      }
    }
    return { drones, obstacles, pairs };
  }

  drawObstacles(ctx, warn) {
    const s = this.store;
    const grow = s.avoidance.r_drone + s.avoidance.margin;
    const scale = this.view.scale;
    for (const o of s.obstacles) {
      const moving = this.moving && this.moving.id === o.id ? this.moving : null;
      const dx = moving ? moving.dx : 0;
      const dy = moving ? moving.dy : 0;
      const hot = warn.obstacles.has(o.id);
      const selected = this.selectedObstacle === o.id;
      const body = hot ? "rgba(255, 92, 92, 0.35)" : "rgba(133, 147, 163, 0.28)";
      const edge = hot ? "#ff5c5c" : selected ? "#4aa3ff" : o.source === "lost_vehicle" ? "#e86bd2" : "#a9b4c2";
      let cx;
      let cy;
      if (o.kind === "prism" && Array.isArray(o.vertices) && o.vertices.length >= 3) {
        const pts = o.vertices.map((p) => this.view.toScreen(p[0] + dx, p[1] + dy));
        ctx.beginPath();
        pts.forEach(([px, py], i) => (i ? ctx.lineTo(px, py) : ctx.moveTo(px, py)));
        ctx.closePath();
        ctx.fillStyle = body;
        ctx.fill();
        ctx.strokeStyle = edge;
        ctx.lineWidth = selected || hot ? 2 : 1;
        ctx.stroke();
        ctx.setLineDash([3, 3]);
        ctx.lineWidth = 1;
        traceGrownPolygon(ctx, pts, grow * scale);
        ctx.stroke();
        ctx.setLineDash([]);
        cx = pts.reduce((a, p) => a + p[0], 0) / pts.length;
        cy = pts.reduce((a, p) => a + p[1], 0) / pts.length;
      } else if (o.center) {
        [cx, cy] = this.view.toScreen(o.center[0] + dx, o.center[1] + dy);
        ctx.beginPath();
        ctx.arc(cx, cy, Math.max(1, o.radius * scale), 0, 2 * Math.PI);
        ctx.fillStyle = body;
        ctx.fill();
        ctx.strokeStyle = edge;
        ctx.lineWidth = selected || hot ? 2 : 1;
        ctx.stroke();
        ctx.setLineDash([3, 3]);
        ctx.lineWidth = 1;
        ctx.beginPath();
        ctx.arc(cx, cy, (o.radius + grow) * scale, 0, 2 * Math.PI);
        ctx.stroke();
        ctx.setLineDash([]);
      } else continue;
      const vel = o.velocity || [0, 0];
      if (Math.hypot(vel[0], vel[1]) > 1e-3) {
        ctx.strokeStyle = edge;
        ctx.lineWidth = 1.5;
        arrow(ctx, cx, cy, cx + vel[1] * VELOCITY_ARROW_S * scale, cy - vel[0] * VELOCITY_ARROW_S * scale, 8);
      }
      ctx.fillStyle = edge;
      ctx.textBaseline = "middle";
      ctx.fillText(String(o.id), cx + 3, cy);
    }
  }

  drawSensing(ctx) {
    const r = this.store.sensingRange * this.view.scale;
    if (!(r > 0)) return;
    ctx.lineWidth = 1;
    for (const v of this.store.vehicles.values()) {
      if (!v.position) continue;
      const [sx, sy] = this.view.toScreen(v.position[0], v.position[1]);
      ctx.strokeStyle = v.color;
      ctx.globalAlpha = 0.25;
      ctx.beginPath();
      ctx.arc(sx, sy, r, 0, 2 * Math.PI);
      ctx.stroke();
    }
    ctx.globalAlpha = 1;
  }

  drawTrails(ctx) {
    ctx.lineWidth = 1;
    ctx.globalAlpha = 0.55;
    for (const v of this.store.vehicles.values()) {
      const tr = v.trail;
      if (tr.length < 2) continue;
      ctx.strokeStyle = v.color;
      this.polyline(ctx, tr, (r, i) => r.get(i, 0), (r, i) => r.get(i, 1), tr.length);
    }
    ctx.globalAlpha = 1;
  }

  drawPlans(ctx) {
    ctx.lineWidth = 1.2;
    ctx.setLineDash([2, 3]);
    for (const [key, plan] of Object.entries(this.store.plans)) {
      if (!Array.isArray(plan) || plan.length < 2) continue;
      const v = this.store.vehicles.get(Number(key));
      ctx.strokeStyle = v ? v.color : "#ffffff";
      this.polyline(ctx, plan, (p, i) => p[i][0], (p, i) => p[i][1], plan.length);
    }
    ctx.setLineDash([]);
  }

  /** Prism tool: the convex hull of the corners clicked so far goes to the hooks (>= 3 corners). */
  finishPrism() {
    const hull = this.prism ? convexHull(this.prism) : [];
    if (hull.length >= 3) this.hooks.onAddPrism?.(hull);
    else if (this.prism && this.prism.length) this.hooks.onPrismChange?.(this.prism.length, "a prism needs 3 corners that are not in a line");
    if (this.prism) this.prism = [];
    this.dirty = true;
  }

  cancelPrism() {
    if (this.prism) this.prism = [];
    this.hooks.onPrismChange?.(0);
    this.dirty = true;
  }




  drawDrones(ctx, warn) {
    const s = this.store;
    const rPx = Math.max(4, s.avoidance.r_drone * this.view.scale);
    ctx.font = "11px ui-monospace, monospace";
    for (const [a, b] of warn.pairs) {
      const pa = s.vehicles.get(a)?.position;
      const pb = s.vehicles.get(b)?.position;
      if (!pa || !pb) continue;
      const [x1, y1] = this.view.toScreen(pa[0], pa[1]);
      const [x2, y2] = this.view.toScreen(pb[0], pb[1]);
      ctx.strokeStyle = "#ff5c5c";
      ctx.lineWidth = 2;
      ctx.beginPath();
      ctx.moveTo(x1, y1);
      ctx.lineTo(x2, y2);
      ctx.stroke();
    }
    for (const v of s.vehicles.values()) {
      if (!v.position) continue;
      const [sx, sy] = this.view.toScreen(v.position[0], v.position[1]);
      // A lost drone's velocity is stale: no arrow (its coasting area is the lost_vehicle obstacle).
      if (v.velocity && !v.lost) {
        ctx.strokeStyle = v.color;
        ctx.lineWidth = 1.5;
        const [ex, ey] = this.view.toScreen(
          v.position[0] + v.velocity[0] * VELOCITY_ARROW_S, v.position[1] + v.velocity[1] * VELOCITY_ARROW_S);
        arrow(ctx, sx, sy, ex, ey);
      }
      ctx.beginPath();
      ctx.arc(sx, sy, rPx, 0, 2 * Math.PI);
      ctx.fillStyle = v.lost ? "#444c57" : v.color;
      ctx.fill();
      ctx.lineWidth = 1.5;
      ctx.strokeStyle = v.armed ? "#ffffff" : "#0c1015";
      ctx.stroke();
      if (warn.drones.has(v.id)) {
        ctx.strokeStyle = "#ff5c5c";
        ctx.lineWidth = 2.5;
        ctx.beginPath();
        ctx.arc(sx, sy, rPx + 6, 0, 2 * Math.PI);
        ctx.stroke();
      }
      ctx.textBaseline = "bottom";
      if (v.lost) {
        // on a dark plate: it sits on top of its own lost-vehicle obstacle and its label
        const label = `${v.id} LOST`;
        const w = ctx.measureText(label).width;
        ctx.fillStyle = "rgba(12, 16, 21, 0.85)";
        ctx.fillRect(sx + rPx + 1, sy - rPx - 13, w + 4, 13);
        ctx.fillStyle = "#ff5c5c";
        ctx.fillText(label, sx + rPx + 3, sy - rPx);
      } else {
        ctx.fillStyle = "#ffffff";
        ctx.fillText(String(v.id), sx + rPx + 2, sy - rPx);
      }
    }
  }
}
