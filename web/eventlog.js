// Event log: server events (link lost/regained, fallbacks, mode changes, command failures, ...)
// and the dashboard's own (connection, command results), capped so it never grows unbounded.

const MAX_ENTRIES = 300;

export class EventLog {
  constructor(list) {
    this.list = list;
    this.count = 0;
  }

  /** @param {{t?: number, kind?: string, vehicle?: number|null, message: string, level?: string}} e */
  add(e) {
    // A repeat of the newest line (a fallback every tick, say) bumps its count and time instead
    // of pushing older lines - a link loss, a mode change - out of the log.
    const key = `${e.level || "info"}|${e.kind || ""}|${e.vehicle ?? ""}|${e.message}`;
    const last = this.list.lastElementChild;
    if (last && last.dataset.key === key) {
      const n = Number(last.dataset.repeat || 1) + 1;
      last.dataset.repeat = String(n);
      last.querySelector(".t").textContent = new Date().toTimeString().slice(0, 8);
      let badge = last.querySelector(".repeat");
      if (!badge) {
        badge = document.createElement("span");
        badge.className = "repeat";
        last.appendChild(badge);
      }
      badge.textContent = ` ×${n}`;
      this.count++;
      return;
    }
    const li = document.createElement("li");
    li.dataset.key = key;
    li.className = e.level || "info";
    if (e.kind) li.dataset.kind = e.kind;
    const t = document.createElement("span");
    t.className = "t mono";
    // one clock for every line (when it arrived here); the service's own time goes in the tooltip
    const wall = new Date();
    t.textContent = wall.toTimeString().slice(0, 8);
    t.title = typeof e.t === "number" ? `service time ${e.t.toFixed(2)} s` : "dashboard";
    li.appendChild(t);
    const who = e.vehicle == null ? "" : `#${e.vehicle} `;
    const kind = e.kind ? `[${e.kind.replace(/_/g, " ")}] ` : "";
    li.appendChild(document.createTextNode(`${who}${kind}${e.message}`));
    this.list.appendChild(li);
    this.count++;
    while (this.list.childElementCount > MAX_ENTRIES) this.list.firstElementChild.remove();
    // keep the newest visible unless the operator scrolled up to read
    const nearBottom = this.list.scrollHeight - this.list.scrollTop - this.list.clientHeight < 60;
    if (nearBottom) this.list.scrollTop = this.list.scrollHeight;
  }

  clear() {
    this.list.replaceChildren();
  }
}
