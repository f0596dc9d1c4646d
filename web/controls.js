// Operator controls: mission commands (enabled from GET /api/mission "allowed"), controller
// settings (PUT /api/controller), obstacles (POST/PUT/DELETE /api/obstacles) and the waypoint
// draft (PUT /api/mission). Every failure is reported in words through `report`.
import { del, get, post, put } from "./api.js";

const MISSION_COMMANDS = ["start", "pause", "resume", "abort", "land"];
const EDITABLE_STATES = new Set(["idle", "completed", "aborted", "holding"]);
const HINTS = {
  hold: "the autopilots' own hold (loiter where they are), outside mission control",
  disarm: "stop the motors (only offered with every armed vehicle on the ground)",
};

const $ = (id) => document.getElementById(id);

export class Controls {
  /**
   * @param {import("./store.js").Store} store
   * @param {{error(msg: string, kind?: string): void, info(msg: string, kind?: string): void,
   *          refreshMission(): Promise<void>}} report
   */
  constructor(store, report) {
    this.store = store;
    this.report = report;
    this.mission = null;       // last GET /api/mission body
    this.controller = null;    // last GET /api/controller body
    this.anyArmed = false;
    this.vehicles = [];        // last GET /api/fleet vehicles
    this.reachable = true;     // false while GET /api/mission fails: nothing can be commanded
    this.busy = new Set();
    this.bindMission();
    this.bindController();
  }

  // ---- mission ----------------------------------------------------------------------------

  bindMission() {
    for (const b of document.querySelectorAll("#mission-buttons button")) {
      b.addEventListener("click", () => this.command(b.dataset.cmd, b));
    }
  }

  allowed() {
    return new Set(this.mission?.allowed || []);
  }

  /**
   * Whether a button's command is valid now: {path} for the endpoint to POST, or {why} in words.
   * Mission commands follow GET /api/mission "allowed"; fleet commands (arm, take-off, hold,
   * disarm) follow the fleet's state. Nothing is commanded while a replay is shown.
   */
  route(cmd) {
    if (!this.reachable) return { why: "the service cannot be reached" };
    if (this.store.replay?.active) return { why: "a replay is running: stop it to command the fleet" };
    const allowed = this.allowed();
    const state = this.mission?.state ?? "unknown";
    const missionFlying = allowed.has("pause") || allowed.has("resume");
    if (MISSION_COMMANDS.includes(cmd)) {
      if (allowed.has(cmd)) return { path: `/api/mission/${cmd}` };
      // Landing stays possible for armed vehicles outside a mission (after a manual take-off).
      if (cmd === "land" && this.anyArmed && !allowed.has("abort")) return { path: "/api/fleet/land" };
      return { why: `not allowed while the mission is ${state}` };
    }
    if (cmd === "hold") {
      // The autopilot's own hold (PX4 AUTO.LOITER / ArduPilot LOITER): always offered while
      // something is armed, as the way to stop the fleet where it is.
      return this.anyArmed ? { path: "/api/fleet/hold" } : { why: "no vehicle is armed" };
    }
    if (cmd === "disarm") {
      if (!this.anyArmed) return { why: "no vehicle is armed" };
      if (missionFlying || !EDITABLE_STATES.has(state)) return { why: `not while the mission is ${state}` };
      const airborne = this.vehicles.filter((v) => v.armed && v.landed_state !== "on_ground").map((v) => v.id);
      if (airborne.length) return { why: `vehicle ${airborne.join(", ")} not reported on the ground` };
      return { path: "/api/fleet/disarm" };
    }
    // arm / takeoff are fleet commands; the service may list them in "allowed", else they are
    // offered only while no mission is flying.
    if (allowed.has(cmd) || (!missionFlying && EDITABLE_STATES.has(state))) return { path: `/api/fleet/${cmd}` };
    return { why: `not while the mission is ${state}` };
  }

  updateMissionButtons() {
    for (const b of document.querySelectorAll("#mission-buttons button")) {
      const route = this.route(b.dataset.cmd);
      b.disabled = !route.path || this.busy.has(b.dataset.cmd);
      const what = HINTS[b.dataset.cmd];
      b.title = route.path ? `${what ? `${what}: ` : ""}POST ${route.path}` : route.why;
    }
    const wpApply = $("wp-apply");
    // The service lists "set" when PUT /api/mission is accepted; older bodies may not say.
    const allowed = this.allowed();
    const editable = allowed.size ? allowed.has("set") || (!allowed.has("pause") && EDITABLE_STATES.has(this.mission?.state))
      : EDITABLE_STATES.has(this.mission?.state);
    wpApply.disabled = !editable;
    wpApply.title = editable ? "PUT /api/mission" : `the mission cannot be changed while ${this.mission?.state}`;
  }

  setMission(body) {
    this.mission = body;
    this.reachable = true;
    this.updateMissionButtons();
  }

  /** The service stopped answering: grey every command out until it answers again. */
  setUnreachable() {
    if (!this.reachable) return;
    this.reachable = false;
    this.updateMissionButtons();
  }

  setFleet(body) {
    this.vehicles = body?.vehicles || [];
    this.anyArmed = this.vehicles.some((v) => v.armed);
    this.updateMissionButtons();
  }

  async command(cmd, button) {
    const route = this.route(cmd).path;
    if (!route) return;
    this.busy.add(cmd);
    this.updateMissionButtons();
    try {
      let body;
      if (route.startsWith("/api/fleet/")) {
        body = cmd === "takeoff" ? { ids: null, altitude_m: Number($("takeoff-alt").value) } : { ids: null };
      }
      const result = await post(route, body);
      if (Array.isArray(result?.outcomes)) {
        const failed = result.outcomes.filter((o) => !o.ok);
        for (const o of failed) this.report.error(`${o.command} failed on vehicle ${o.id}: ${o.detail || "no reason given"}`, "command_failed");
        if (!failed.length) this.report.info(`${button.textContent}: accepted by ${result.outcomes.length} vehicle(s)`, "command");
      } else {
        this.report.info(`${button.textContent}: ok${result?.state ? ` (mission ${result.state})` : ""}`, "command");
      }
      if (result?.state) this.setMission(result);
    } catch (err) {
      this.report.error(`${button.textContent} refused: ${err.message}`, "command_failed");
    } finally {
      this.busy.delete(cmd);
      await this.report.refreshMission();
    }
  }

  // ---- controller -------------------------------------------------------------------------

  bindController() {
    $("ctrl-form").addEventListener("submit", (ev) => {
      ev.preventDefault();
      this.applyController();
    });
    $("ctrl-reload").addEventListener("click", () => this.loadController());
  }

  async loadController() {
    try {
      this.fillController(await get("/api/controller"));
      $("ctrl-status").textContent = "";
    } catch (err) {
      $("ctrl-status").textContent = err.message;
    }
  }

  fillController(c) {
    this.controller = c;
    const form = $("ctrl-form");
    // The choices the service offers (the ray engine only where ray is installed).
    for (const [name, list, value] of [["avoidance", c.methods, c.avoidance],
                                       ["controller", c.controllers, c.controller],
                                       ["engine", c.engines, c.engine]]) {
      const sel = form.elements.namedItem(name);
      const options = Array.isArray(list) && list.length ? list : value ? [value] : [];
      if (sel && options.length && [...sel.options].map((o) => o.value).join() !== options.join()) {
        sel.replaceChildren(...options.map((m) => new Option(m, m)));
      }
    }
    for (const el of form.elements) {
      if (!el.name) continue;
      const value = el.name.split(".").reduce((o, k) => (o == null ? undefined : o[k]), c);
      if (value !== undefined && value !== null) el.value = String(value);
    }
    $("ctrl-rate").textContent = `dt ${c.dt} s · ${c.tick_hz} Hz`;
    const ap = c.avoidance_params || {};
    if (typeof ap.r_drone === "number") this.store.avoidance.r_drone = ap.r_drone;
    if (typeof ap.margin === "number") this.store.avoidance.margin = ap.margin;
  }

  /** PUT only the fields the operator changed (the API accepts partial updates). */
  async applyController() {
    if (!this.controller) await this.loadController();
    const form = $("ctrl-form");
    const body = {};
    for (const el of form.elements) {
      if (!el.name) continue;
      const path = el.name.split(".");
      const old = path.reduce((o, k) => (o == null ? undefined : o[k]), this.controller);
      if (old === undefined) continue;  // a field this service does not report, it does not take
      let value = el.value;
      if (el.type === "number") {
        if (value.trim() === "") continue;
        value = Number(value);
      }
      if (value === old || String(value) === String(old)) continue;
      let target = body;
      for (const k of path.slice(0, -1)) target = target[k] ??= {};
      target[path[path.length - 1]] = value;
    }
    const status = $("ctrl-status");
    if (!Object.keys(body).length) {
      status.textContent = "nothing changed";
      return;
    }
    try {
      this.fillController(await put("/api/controller", body));
      status.textContent = "applied";
      this.report.info(`controller updated: ${JSON.stringify(body)}`, "controller");
    } catch (err) {
      status.textContent = err.message;
      this.report.error(`Controller change refused: ${err.message}`, "command_failed");
    }
  }

  // ---- obstacles --------------------------------------------------------------------------

  async addObstacle(x, y) {
    const radius = Number($("obs-radius").value);
    const body = { kind: "cylinder", center: [x, y], radius, velocity: [0, 0], z_min: null, z_max: null };
    try {
      const o = await post("/api/obstacles", body);
      this.report.info(`obstacle ${o.id} added at (${x.toFixed(1)}, ${y.toFixed(1)}), r ${radius} m`, "obstacle");
      await this.refreshObstacles();
      return o;
    } catch (err) {
      this.report.error(`Obstacle not added: ${err.message}`, "command_failed");
      return null;
    }
  }

  async addPrism(vertices) {
    const body = { kind: "prism", vertices, velocity: [0, 0], z_min: null, z_max: null };
    try {
      const o = await post("/api/obstacles", body);
      this.report.info(`prism ${o.id} added with ${vertices.length} corners`, "obstacle");
      await this.refreshObstacles();
      return o;
    } catch (err) {
      this.report.error(`Prism not added: ${err.message}`, "command_failed");
      return null;
    }
  }

  /** Move by (dx, dy) metres: shift the stored obstacle (not the frame's predicted copy). */
  async moveObstacle(obs, dx, dy) {
    try {
      const o = await get(`/api/obstacles/${encodeURIComponent(obs.id)}`);
      if (o.kind === "prism") o.vertices = o.vertices.map(([a, b]) => [a + dx, b + dy]);
      else o.center = [o.center[0] + dx, o.center[1] + dy];
      await put(`/api/obstacles/${encodeURIComponent(obs.id)}`, o);
      this.report.info(`obstacle ${obs.id} moved by (${dx.toFixed(1)}, ${dy.toFixed(1)}) m`, "obstacle");
      await this.refreshObstacles();
    } catch (err) {
      this.report.error(`Obstacle ${obs.id} not moved: ${err.message}`, "command_failed");
    }
  }

  async editObstacle(id, changes) {
    try {
      const o = { ...(await get(`/api/obstacles/${encodeURIComponent(id)}`)), ...changes };
      if (o.kind !== "cylinder") delete o.radius;
      const saved = await put(`/api/obstacles/${encodeURIComponent(id)}`, o);
      this.report.info(`obstacle ${id} updated`, "obstacle");
      await this.refreshObstacles();
      return saved;
    } catch (err) {
      this.report.error(`Obstacle ${id} not changed: ${err.message}`, "command_failed");
      return null;
    }
  }

  async deleteObstacle(id) {
    try {
      await del(`/api/obstacles/${encodeURIComponent(id)}`);
      this.report.info(`obstacle ${id} deleted`, "obstacle");
      await this.refreshObstacles();
      return true;
    } catch (err) {
      this.report.error(`Obstacle ${id} not deleted: ${err.message}`, "command_failed");
      return false;
    }
  }

  /** Show the stored list at once, without waiting for the next WS frame. */
  async refreshObstacles() {
    try {
      const body = await get("/api/obstacles");
      if (Array.isArray(body?.obstacles)) {
        this.store.obstacles = body.obstacles;
        this.store.storedObstacles = body.obstacles;
        this.store.version++;
      }
    } catch {
      // the next frame carries them anyway
    }
  }

  // ---- waypoints --------------------------------------------------------------------------

  /** Starting points for a draft: the mission's own waypoints, else those the frames show. */
  draftFromMission() {
    const m = this.mission?.mission;
    if (m?.type === "waypoints" && Array.isArray(m.waypoints) && m.waypoints.length) {
      if (m.waypoints[0]?.speed) $("wp-speed").value = String(m.waypoints[m.waypoints.length - 1].speed);
      if (m.altitude_m) $("wp-alt").value = String(m.altitude_m);
      return m.waypoints.map((w) => w.position.slice());
    }
    if (m?.altitude_m) $("wp-alt").value = String(m.altitude_m);
    return this.store.waypoints.map((p) => p.slice());
  }

  async applyWaypoints(points) {
    if (points.length < 2) {
      this.report.error("A waypoint mission needs at least 2 waypoints", "command_failed");
      return false;
    }
    const speed = Number($("wp-speed").value);
    const altitude = Number($("wp-alt").value);
    const current = this.mission?.mission;
    const body = {
      type: "waypoints",
      altitude_m: altitude,
      waypoints: points.map((p) => ({ position: [p[0], p[1], p[2] ?? -altitude], speed })),
      end: $("wp-end").value,
    };
    if (current?.formation) body.formation = current.formation;
    try {
      this.setMission(await put("/api/mission", body));
      this.report.info(`mission set: ${points.length} waypoints at ${speed} m/s`, "mission");
      return true;
    } catch (err) {
      this.report.error(`Waypoints refused: ${err.message}`, "command_failed");
      return false;
    }
  }
}
