// Service health badge: GET /api/health (healthy / degraded / stopped) polled every 2 s; the
// reasons are its tooltip. "stopped" means the control loop is not completing ticks and the
// watchdog is holding the vehicles, which the operator must see at a glance.
import { get } from "./api.js";

const CLASSES = { healthy: "badge-ok", degraded: "badge-warn", stopped: "badge-bad" };

/** Text, badge class and tooltip for a /api/health body (pure: the tests call it). */
export function describeHealth(h) {
  const status = h && typeof h.status === "string" ? h.status : "unknown";
  const reasons = Array.isArray(h?.reasons) ? h.reasons : [];
  const age = h?.loop?.last_tick_age_s;
  const tick = typeof age === "number" ? `last tick ${age.toFixed(1)} s ago` : "no tick yet";
  return {
    text: `health: ${status}`,
    cls: CLASSES[status] || "badge-warn",
    title: [tick, ...reasons].join("\n"),
  };
}

export class HealthBadge {
  constructor(el) {
    this.el = el;
    this.last = null;
  }

  show(h) {
    const d = describeHealth(h);
    this.last = h;
    this.el.textContent = d.text;
    this.el.className = `badge ${d.cls}`;
    this.el.title = d.title;
    this.el.dataset.status = h?.status || "unknown";
  }

  async poll() {
    try {
      this.show(await get("/api/health"));
    } catch (err) {
      this.el.textContent = "health: ?";
      this.el.className = "badge badge-bad";
      this.el.title = `the service did not answer: ${err.message}`;
      this.el.dataset.status = "unreachable";
    }
  }
}
