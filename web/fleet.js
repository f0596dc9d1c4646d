// Fleet table: one row per vehicle, built once and then updated cell by cell (no per-frame DOM
// rebuilding). Link/battery data from GET /api/fleet (~1 Hz); positions from the live store.
import { droneColor } from "./store.js";

const COLUMNS = ["id", "autopilot", "mode", "armed", "battery", "link", "heartbeat", "setpoints", "position", "model"];

function fmt(v, digits = 1) {
  return typeof v === "number" && Number.isFinite(v) ? v.toFixed(digits) : "—";
}

/** [cell text, tooltip] of a response_model (GET /api/fleet): north axis in the cell, all in the tooltip. */
function modelText(m) {
  if (!m || !m.axes) return ["—", ""];
  const n = m.axes.north || {};
  const text = `K ${fmt(n.gain, 2)} D ${fmt(n.drag_per_s, 2)} L ${fmt(n.dead_time_s, 2)}${m.identified ? " *" : ""}`;
  const title = Object.entries(m.axes).map(([axis, a]) =>
    `${axis}: K ${fmt(a.gain, 3)}, D ${fmt(a.drag_per_s, 3)}/s, L ${fmt(a.dead_time_s, 3)} s, tau ${fmt(a.tau_s, 3)} s, ` +
    `jerk ${a.jerk_max == null ? "none" : fmt(a.jerk_max, 1)}, ${a.identified ? `identified (R² ${fmt(a.fit_r2, 3)}, ${a.fits} fits)` : "default"}`,
  ).join("\n") + (m.used ? "" : "\n(not used: --no-vehicle-model)");
  return [text, title];
}

export class FleetTable {
  constructor(tbody, countEl) {
    this.tbody = tbody;
    this.countEl = countEl;
    this.rows = new Map();  // id -> {tr, cells: {name: td}}
  }

  row(id) {
    let r = this.rows.get(id);
    if (r) return r;
    const tr = document.createElement("tr");
    tr.dataset.id = String(id);
    const cells = {};
    for (const name of COLUMNS) {
      const td = document.createElement("td");
      if (["battery", "heartbeat", "setpoints", "position"].includes(name)) td.className = "num";
      cells[name] = td;
      tr.appendChild(td);
    }
    const sw = document.createElement("span");
    sw.className = "swatch";
    sw.style.background = droneColor(id);
    cells.id.appendChild(sw);
    cells.id.appendChild(document.createTextNode(String(id)));
    // keep rows sorted by id
    const after = [...this.rows.keys()].filter((k) => k > id).sort((a, b) => a - b)[0];
    this.tbody.insertBefore(tr, after === undefined ? null : this.rows.get(after).tr);
    r = { tr, cells, text: {} };
    this.rows.set(id, r);
    return r;
  }

  set(r, name, text, title) {
    if (r.text[name] === text) return;
    r.text[name] = text;
    r.cells[name].lastChild.textContent = text;
    if (title !== undefined) r.cells[name].title = title;
  }

  /** Apply GET /api/fleet. */
  updateFleet(body) {
    const seen = new Set();
    for (const v of body?.vehicles || []) {
      const id = Number(v.id);
      seen.add(id);
      const r = this.row(id);
      for (const name of COLUMNS.slice(1)) if (!r.cells[name].lastChild) r.cells[name].appendChild(document.createTextNode(""));
      const link = v.link || {};
      const bat = v.battery || {};
      this.set(r, "autopilot", v.autopilot ?? "—");
      this.set(r, "mode", v.mode ?? "—");
      this.set(r, "armed", v.armed ? "armed" : "—");
      const batText = `${fmt(bat.voltage, 1)} V ${bat.remaining == null ? "" : `${bat.remaining}%`}`.trim();
      this.set(r, "battery", batText);
      this.set(r, "link", `${link.lost ? "LOST" : "ok"}${link.drops ? ` (${link.drops} drops)` : ""}`,
        `${link.name ?? ""}: in ${link.packets_in ?? "?"} / out ${link.packets_out ?? "?"} / drops ${link.drops ?? "?"}` +
        (link.command_rtt_ms == null ? "" : ` / rtt ${fmt(link.command_rtt_ms, 0)} ms`));
      this.set(r, "heartbeat", `${fmt(link.heartbeat_age_s, 1)} s`);
      this.set(r, "setpoints", `${fmt(link.setpoint_rate_hz, 1)} Hz`);
      this.set(r, "model", ...modelText(v.response_model));
      r.tr.classList.toggle("lost", Boolean(link.lost));
      if (r.text.position === undefined && v.position) this.setPosition(r, v.position);
    }
    for (const [id, r] of this.rows) {
      if (!seen.has(id)) {
        r.tr.remove();
        this.rows.delete(id);
      }
    }
    this.countEl.textContent = `${this.rows.size} vehicle${this.rows.size === 1 ? "" : "s"}`;
  }

  setPosition(r, p) {
    if (!r.cells.position.lastChild) r.cells.position.appendChild(document.createTextNode(""));
    this.set(r, "position", p ? `${fmt(p[0])}, ${fmt(p[1])}, ${fmt(-p[2])}` : "—");
  }

  /** Live positions and warning flags from the store (called a few times a second, not per frame). */
  updateLive(store, warnedIds) {
    for (const [id, r] of this.rows) {
      const v = store.vehicles.get(id);
      if (v) this.setPosition(r, v.position);
      r.tr.classList.toggle("warn", warnedIds.has(id));
    }
  }
}
