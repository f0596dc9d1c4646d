// The dashboard's model of the live (or replayed) fleet, fed by WebSocket "state" frames.
// Everything that accumulates lives in fixed-size rings; the renderers only read from here.
import { Ring } from "./ring.js";

export const TRAIL_POINTS = 600;     // per drone: 60 s at 10 Hz
export const SERIES_POINTS = 4096;   // per plot series: > 120 s at 30 frames/s (time-scaled stubs)
const REF_TRAIL_POINTS = 600;

const PALETTE = ["#4aa3ff", "#3fbf7f", "#f0b429", "#e86bd2", "#5ce1e6", "#ff8c42", "#a98bff",
  "#9ccc65", "#ff6f91", "#4dd0e1", "#ffd54f", "#81c784", "#ba68c8", "#64b5f6", "#e57373", "#aed581"];

export function droneColor(id) {
  return PALETTE[(Number(id) - 1 + PALETTE.length * 64) % PALETTE.length];
}

export class Store {
  constructor() {
    this.vehicles = new Map();      // id -> live record
    this.reference = null;          // {position, velocity}
    this.referencePath = [];        // whole path (kept from the last frame that carried it)
    this.referenceTrail = new Ring(REF_TRAIL_POINTS, 3);
    this.waypoints = [];
    this.plans = {};
    this.obstacles = [];
    this.storedObstacles = [];    // GET /api/obstacles: the full list (frames carry the near ones)
    this.obstaclesVersion = null;
    this.onObstaclesChanged = () => {};
    this.sensingRange = 0;
    this.mission = { state: "unknown", progress: 0 };
    this.metrics = {};
    this.warnings = [];
    this.replay = null;
    this.t = 0;
    this.tick = 0;
    this.frames = 0;
    this.lastFrameWall = 0;         // performance.now() of the last frame
    this.safety = { separation_m: null, clearance_m: null };
    this.avoidance = { r_drone: 0.3, margin: 0.2 };  // until GET /api/controller answers
    this.series = {
      solve: new Ring(SERIES_POINTS, 2),
      deadline: new Ring(SERIES_POINTS, 2),
      separation: new Ring(SERIES_POINTS, 2),
      clearance: new Ring(SERIES_POINTS, 2),
      formation: new Ring(SERIES_POINTS, 2),
      fallback: new Ring(SERIES_POINTS, 2),   // (t, 1 = shifted plan, 2 = brake) when not solved
      inputs: new Map(),            // id -> Ring
    };
    this.listeners = new Set();
    this.version = 0;               // bumped per frame so renderers know something changed
  }

  onFrame(fn) {
    this.listeners.add(fn);
  }

  /** Forget time histories (a replay seek, or time restarting for a new mission). */
  resetHistory() {
    for (const v of this.vehicles.values()) v.trail.clear();
    this.referenceTrail.clear();
    const s = this.series;
    for (const r of [s.solve, s.deadline, s.separation, s.clearance, s.formation, s.fallback]) r.clear();
    for (const r of s.inputs.values()) r.clear();
  }

  /** Apply one WS {"type": "state"} frame. */
  applyState(f) {
    const now = performance.now();
    const t = Number(f.t) || 0;
    if (this.frames > 0 && t < this.t - 0.5) this.resetHistory();
    this.t = t;
    this.tick = f.tick ?? this.tick;
    this.frames++;
    this.lastFrameWall = now;

    const seen = new Set();
    for (const v of f.vehicles || []) {
      const id = Number(v.id);
      seen.add(id);
      let rec = this.vehicles.get(id);
      if (!rec) {
        rec = { id, trail: new Ring(TRAIL_POINTS, 4), color: droneColor(id) };
        this.vehicles.set(id, rec);
      }
      rec.position = v.position || null;
      rec.velocity = v.velocity || null;
      rec.armed = Boolean(v.armed);
      rec.mode = v.mode ?? "";
      rec.lost = Boolean(v.lost);
      rec.input = v.input || null;
      rec.recvWall = now;
      rec.lastSeenWall = now;
      if (rec.position) {
        const [x, y, z] = rec.position;
        rec.trail.push(x, y, z, t);
      }
    }
    // Vehicles missing from frames for a while are dropped (a fleet reconfigured, a replay ended).
    for (const [id, rec] of this.vehicles) {
      if (!seen.has(id) && now - rec.lastSeenWall > 10000) this.vehicles.delete(id);
    }

    if (f.reference) {
      this.reference = { position: f.reference.position, velocity: f.reference.velocity };
      if (Array.isArray(f.reference.path) && f.reference.path.length) this.referencePath = f.reference.path;
      const p = f.reference.position;
      if (p) this.referenceTrail.push(p[0], p[1], p[2]);
    } else {
      this.reference = null;
    }
    this.waypoints = Array.isArray(f.waypoints) ? f.waypoints : [];
    this.plans = f.plans || {};
    const near = Array.isArray(f.obstacles) ? f.obstacles : [];
    if (typeof f.obstacles_version === "number" && f.obstacles_version !== this.obstaclesVersion) {
      this.obstaclesVersion = f.obstacles_version;
      this.onObstaclesChanged();
    }
    if (this.storedObstacles.length && typeof f.obstacles_total === "number" && f.obstacles_total > near.length) {
      // near ones as predicted now, the others as of the last GET /api/obstacles
      const ids = new Set(near.map((o) => o.id));
      this.obstacles = near.concat(this.storedObstacles.filter((o) => !ids.has(o.id)));
    } else {
      this.obstacles = near;
    }
    if (typeof f.sensing_range_m === "number") this.sensingRange = f.sensing_range_m;
    if (f.mission) this.mission = f.mission;
    this.metrics = f.metrics || {};
    this.warnings = Array.isArray(f.warnings) ? f.warnings : [];
    this.replay = f.replay || null;

    const m = this.metrics;
    const s = this.series;
    if (typeof m.solve_ms === "number") s.solve.push(t, m.solve_ms);
    if (typeof m.deadline_ms === "number") s.deadline.push(t, m.deadline_ms);
    if (typeof m.min_separation_m === "number") s.separation.push(t, m.min_separation_m);
    if (typeof m.min_clearance_m === "number") s.clearance.push(t, m.min_clearance_m);
    if (typeof m.formation_error_m === "number") s.formation.push(t, m.formation_error_m);
    // metrics.source (service extension): which command went out this tick
    if (m.source === "shifted" || m.source === "brake") s.fallback.push(t, m.source === "brake" ? 2 : 1);
    if (m.input_norms) {
      for (const [key, value] of Object.entries(m.input_norms)) {
        const id = Number(key);
        let ring = s.inputs.get(id);
        if (!ring) {
          ring = new Ring(SERIES_POINTS, 2);
          s.inputs.set(id, ring);
        }
        if (typeof value === "number") ring.push(t, value);
      }
    }
    this.version++;
    for (const fn of this.listeners) fn(f);
  }

  /** Safety line for drone-drone distance: the service's figure, else 2 r_drone + margin. */
  separationLimit() {
    if (typeof this.safety.separation_m === "number") return this.safety.separation_m;
    return 2 * this.avoidance.r_drone + this.avoidance.margin;
  }

  /** Safety line for drone-obstacle clearance: the service's figure, else r_drone + margin. */
  clearanceLimit() {
    if (typeof this.safety.clearance_m === "number") return this.safety.clearance_m;
    return this.avoidance.r_drone + this.avoidance.margin;
  }

  /** Active warnings: the frame's list plus metric minima below the safety lines. */
  activeWarnings() {
    const out = this.warnings.slice();
    const m = this.metrics;
    const sep = this.separationLimit();
    const clr = this.clearanceLimit();
    if (!out.some((w) => w.kind === "separation") && typeof m.min_separation_m === "number" && m.min_separation_m < sep) {
      out.push({ kind: "separation", ids: [], distance_m: m.min_separation_m, derived: true });
    }
    if (!out.some((w) => w.kind === "clearance") && typeof m.min_clearance_m === "number" && m.min_clearance_m < clr) {
      out.push({ kind: "clearance", ids: [], distance_m: m.min_clearance_m, derived: true });
    }
    return out;
  }
}
