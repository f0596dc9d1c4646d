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
    const li = document.createElement("li");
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
