// formation-gcs dashboard: wires the store, the views, the controls and the connection.
// Rendering runs on requestAnimationFrame and only reads the store, so WS frame arrival and
// drawing are decoupled; REST state is polled at 1-2 Hz.
import { auth, get, loadAuth } from "./api.js";
import { AltitudeView } from "./altview.js";
import { Controls } from "./controls.js";
import { CursorReadout } from "./cursor.js";
import { EventLog } from "./eventlog.js";
import { FleetTable } from "./fleet.js";
import { HealthBadge } from "./health.js";
import { MapView } from "./mapview.js";
import { Plots } from "./plots.js";
import { ReplayPanel } from "./replay.js";
import { Ring } from "./ring.js";
import { LiveSocket } from "./socket.js";
import { Store } from "./store.js";

const $ = (id) => document.getElementById(id);

// ?redraw=always draws every animation frame even without new data (bench/dashboard.py measures
// the full drawing cost that way); normally a frame is drawn only when data or the view changed.
const ALWAYS_REDRAW = new URLSearchParams(location.search).get("redraw") === "always";

const store = new Store();
const log = new EventLog($("event-log"));
const stats = { rafFrames: 0, draws: 0, maxPlans: 0, drawMs: new Ring(600, 1), wsFrames: 0, startedAt: performance.now() };

// ---- messages to the operator ------------------------------------------------------------

let errorTimer = 0;
function showError(msg) {
  $("error-text").textContent = msg;
  $("error-text").title = msg;
  $("error-banner").hidden = false;
  clearTimeout(errorTimer);
  errorTimer = setTimeout(() => ($("error-banner").hidden = true), 10000);
}
$("error-close").addEventListener("click", () => ($("error-banner").hidden = true));

const report = {
  error(msg, kind = "dashboard") {
    showError(msg);
    log.add({ kind, message: msg, level: "error" });
  },
  info(msg, kind = "dashboard") {
    log.add({ kind, message: msg, level: "info" });
  },
  refreshMission: () => pollMission(),
};

// ---- token prompt -------------------------------------------------------------------------

let tokenPromptOpen = false;
function promptToken(reason = "") {
  if (tokenPromptOpen) return;
  tokenPromptOpen = true;
  const dlg = $("token-dialog");
  $("token-error").hidden = !reason;
  $("token-error").textContent = reason;
  $("token-input").value = "";
  dlg.showModal();
}
$("token-dialog").addEventListener("close", () => {
  tokenPromptOpen = false;
  if ($("token-dialog").returnValue === "ok") {
    auth.token = $("token-input").value.trim();
    log.add({ kind: "auth", message: "token set for this tab", level: "info" });
    socket.restart();
  }
});
$("btn-token").addEventListener("click", () => promptToken());
auth.onUnauthorized = () => {
  const had = Boolean(auth.token);
  auth.token = "";
  promptToken(had ? "The token was refused; enter a valid one." : "");
};

// ---- views --------------------------------------------------------------------------------

const controls = new Controls(store, report);
const replay = new ReplayPanel(report);
const fleet = new FleetTable($("fleet-table").querySelector("tbody"), $("fleet-count"));
const alt = new AltitudeView($("alt"), store);
const plots = new Plots({
  solve: $("plot-solve"), dist: $("plot-dist"), ferr: $("plot-ferr"), input: $("plot-input"),
}, store);

let selectedObstacle = null;
function showObstaclePanel(o) {
  selectedObstacle = o;
  $("obstacle-panel").hidden = !o;
  if (!o) return;
  $("obs-id").textContent = o.id;
  const where = o.kind === "prism" ? `${o.vertices.length} vertices` : `centre (${o.center.map((v) => v.toFixed(1)).join(", ")}) r ${o.radius}`;
  $("obs-desc").textContent = `${o.kind} · ${where} · ${o.source ?? ""}`;
  $("obs-edit-radius").disabled = o.kind !== "cylinder";
  $("obs-edit-radius").value = o.kind === "cylinder" ? String(o.radius) : "";
  $("obs-vx").value = String(o.velocity?.[0] ?? 0);
  $("obs-vy").value = String(o.velocity?.[1] ?? 0);
}

const cursor = new CursorReadout($("cursor-pos"));
const map = new MapView($("map"), store, {
  onAddObstacle: (x, y) => controls.addObstacle(x, y),
  onMoveObstacle: async (o, dx, dy) => {
    await controls.moveObstacle(o, dx, dy);
    map.moving = null;
    map.dirty = true;
  },
  onSelectObstacle: (o) => showObstaclePanel(o),
  onDraftChange: () => renderDraft(),
  onCursor: (x, y) => cursor.show(x, y),
  draftAltitude: () => Number($("wp-alt").value) || 5,
  onFollowOff: () => ($("tog-follow").checked = false),
  onAddPrism: async (vertices) => {
    await controls.addPrism(vertices);
    prismHint(0);
  },
  onPrismChange: (n, why) => prismHint(n, why),
});
function prismHint(n, why = "") {
  const el = $("prism-hint");
  el.textContent = why || (n ? `${n} corner${n === 1 ? "" : "s"}: double-click or Enter to place, Esc to start over`
    : "click the corners");
}

$("obs-apply").addEventListener("click", async () => {
  if (!selectedObstacle) return;
  const changes = { velocity: [Number($("obs-vx").value) || 0, Number($("obs-vy").value) || 0] };
  if (selectedObstacle.kind === "cylinder") changes.radius = Number($("obs-edit-radius").value);
  const saved = await controls.editObstacle(selectedObstacle.id, changes);
  if (saved) showObstaclePanel(saved);
});
$("obs-delete").addEventListener("click", async () => {
  if (selectedObstacle && (await controls.deleteObstacle(selectedObstacle.id))) {
    map.selectedObstacle = null;
    showObstaclePanel(null);
  }
});
$("obs-close").addEventListener("click", () => {
  map.selectedObstacle = null;
  showObstaclePanel(null);
});

// map tools
for (const b of document.querySelectorAll("button.tool")) {
  b.addEventListener("click", () => setTool(b.dataset.tool));
}
function setTool(tool) {
  for (const b of document.querySelectorAll("button.tool")) b.classList.toggle("active", b.dataset.tool === tool);
  map.setTool(tool);
  $("prism-hint").hidden = tool !== "prism";
  if (tool === "prism") prismHint(0);
  if (tool === "waypoints") {
    if (!map.draft) map.draft = { points: controls.draftFromMission(), selected: -1 };
    $("waypoint-panel").hidden = false;
    renderDraft();
  } else {
    map.draft = null;
    $("waypoint-panel").hidden = true;
  }
}
function renderDraft() {
  const list = $("wp-list");
  const d = map.draft;
  if (!d) return;
  list.replaceChildren(...d.points.map((p, i) => {
    const li = document.createElement("li");
    li.textContent = `N ${p[0].toFixed(1)}  E ${p[1].toFixed(1)}  alt ${(-(p[2] ?? 0)).toFixed(1)}`;
    if (i === d.selected) li.className = "sel";
    li.addEventListener("click", () => {
      d.selected = i;
      renderDraft();
      map.dirty = true;
    });
    return li;
  }));
  $("wp-delete").disabled = d.selected < 0;
  map.dirty = true;
}
$("wp-delete").addEventListener("click", () => {
  const d = map.draft;
  if (!d || d.selected < 0) return;
  d.points.splice(d.selected, 1);
  d.selected = -1;
  renderDraft();
});
$("wp-discard").addEventListener("click", () => {
  map.draft = { points: controls.draftFromMission(), selected: -1 };
  renderDraft();
});
$("wp-apply").addEventListener("click", async () => {
  if (map.draft && (await controls.applyWaypoints(map.draft.points))) setTool("select");
});
document.addEventListener("keydown", (ev) => {
  if (map.tool === "prism" && !(ev.target instanceof HTMLInputElement)) {
    if (ev.key === "Enter") map.finishPrism();
    if (ev.key === "Escape") map.cancelPrism();
  }
  if ((ev.key === "Delete" || ev.key === "Backspace") && map.draft && map.draft.selected >= 0
      && !(ev.target instanceof HTMLInputElement)) {
    $("wp-delete").click();
  }
});

$("btn-fit").addEventListener("click", () => map.fit());
for (const [id, key] of [["tog-sensing", "sensing"], ["tog-plans", "plans"], ["tog-trails", "trails"], ["tog-follow", "follow"]]) {
  const el = $(id);
  map.show[key] = el.checked;
  el.addEventListener("change", () => {
    map.show[key] = el.checked;
    alt.showPlans = map.show.plans;
    map.dirty = true;
  });
}
$("alt-axis").addEventListener("change", () => alt.setAxis($("alt-axis").value));
$("plot-window").addEventListener("change", () => {
  plots.window = Number($("plot-window").value);
  alt.window = plots.window;
  plots.drawn = -1;
});
$("log-clear").addEventListener("click", () => log.clear());

// ---- live connection ----------------------------------------------------------------------

let connState = "connecting";
let connDetail = "";
function onSocketState(state, detail) {
  if (state === "open" && connState !== "open") log.add({ kind: "connection", message: "live connection open", level: "info" });
  if (state === "closed" && connState === "open") log.add({ kind: "connection", message: "live connection lost", level: "warning" });
  connState = state;
  connDetail = detail;
  renderConnection();
}
function renderConnection() {
  const el = $("conn");
  const age = (performance.now() - store.lastFrameWall) / 1000;
  let text;
  let cls;
  if (connState === "open") {
    if (store.frames && age < 2) {
      text = "live";
      cls = "badge-ok";
    } else {
      text = store.frames ? `stale ${age.toFixed(0)} s` : "connected, waiting for data";
      cls = "badge-warn";
    }
  } else if (connState === "connecting") {
    text = "connecting…";
    cls = "badge-warn";
  } else {
    text = `disconnected${connDetail ? ` — ${connDetail}` : ""}`;
    cls = "badge-bad";
  }
  if (el.textContent !== text) el.textContent = text;
  el.className = `badge ${cls}`;
  el.dataset.state = connState === "open" && cls === "badge-ok" ? "live" : connState;
}

function onMessage(msg) {
  if (msg.type === "state") {
    stats.wsFrames++;
    stats.maxPlans = Math.max(stats.maxPlans, Object.keys(msg.plans || {}).length);
    store.applyState(msg);
    if (msg.replay) replay.update(msg.replay);
  } else if (msg.type === "event") {
    log.add(msg);
    if (msg.kind === "mission_state") pollMission();
    if (msg.kind === "command_failed" && msg.level === "error") showError(msg.message);
  }
}
const socket = new LiveSocket(onMessage, onSocketState);

// ---- polling ------------------------------------------------------------------------------

let lastMissionState = null;
async function pollMission() {
  try {
    const m = await get("/api/mission");
    controls.setMission(m);
    $("mission-state").textContent = `mission: ${m.state}`;
    $("mission-state").dataset.state = m.state;
    $("mission-progress").textContent = `${Math.round((m.progress || 0) * 100)}% · ${(m.elapsed_s || 0).toFixed(0)} s`;
    $("mission-message").textContent = m.message || "";
    if (m.state !== lastMissionState) {
      lastMissionState = m.state;
      $("mission-state").className = `badge ${m.state === "aborted" ? "badge-bad" : m.state === "flying" ? "badge-ok" : ""}`;
    }
  } catch (err) {
    $("mission-message").textContent = err.message;
    if (err.status === 0) controls.setUnreachable();
  }
}
async function pollFleet() {
  try {
    const body = await get("/api/fleet");
    fleet.updateFleet(body);
    controls.setFleet(body);
    cursor.setOrigin(body.origin);
    $("fleet-table").classList.remove("stale");
  } catch {
    // the table keeps its last values, dimmed and titled as such; the badge tells why
    $("fleet-table").classList.add("stale");
    $("fleet-count").textContent = "not updating: the service cannot be reached";
  }
}
async function pollMetrics() {
  try {
    const m = await get("/api/metrics");
    if (m?.safety) store.safety = m.safety;
  } catch {
    // optional: safety lines fall back to 2 r_drone + margin and r_drone + margin
  }
}
function every(ms, fn) {
  const run = async () => {
    await fn();
    setTimeout(run, ms);
  };
  run();
}

// ---- render loop --------------------------------------------------------------------------

let drawnVersion = -1;
let lastSlow = 0;
let lastWarnText = "";
function slowUpdates(now) {
  renderConnection();
  // frozen positions are marked on the map (after a first frame; replays count as live)
  const age = (performance.now() - store.lastFrameWall) / 1000;
  const pausedReplay = Boolean(replay.status?.active && replay.status?.paused);
  const stale = store.frames > 0 && (connState !== "open" || (age > 2 && !pausedReplay))
    ? `NOT LIVE — positions ${age.toFixed(0)} s old${connState === "open" ? "" : " (disconnected)"}` : "";
  if (stale !== map.staleText) {
    map.staleText = stale;
    map.dirty = true;
  }
  const warnings = store.activeWarnings();
  const warned = new Set();
  const parts = [];
  for (const w of warnings) {
    for (const id of w.ids || []) if (typeof id === "number") warned.add(id);
    const limit = w.kind === "separation" ? store.separationLimit() : store.clearanceLimit();
    const names = [...(w.ids || []), ...(typeof w.obstacle === "string" ? [w.obstacle] : [])];
    const who = names.length ? ` (${w.kind === "separation" ? "drones" : "drone/obstacle"} ${names.join(" & ")})` : "";
    // The service warns early (below twice the safety line); say which side of the line it is.
    const d = Number(w.distance_m);
    const inside = d < limit;
    const what = w.kind === "separation"
      ? (inside ? "Drones closer than allowed" : "Drones getting close")
      : (inside ? "Inside an obstacle's safety clearance" : "Close to an obstacle");
    parts.push(`${what}${who}: ${d.toFixed(2)} m ${inside ? "<" : "vs"} ${limit.toFixed(2)} m allowed`);
  }
  const text = parts.length ? `⚠ ${parts.join(" · ")}` : "";
  if (text !== lastWarnText) {
    lastWarnText = text;
    $("warning-banner").textContent = text;
    $("warning-banner").title = parts.join("\n");
    $("warning-banner").hidden = !text;
  }
  fleet.updateLive(store, warned);
  const rate = stats.wsFrames / Math.max(1, (now - stats.startedAt) / 1000);
  const source = store.metrics?.source && store.metrics.source !== "solve" ? ` · control: ${store.metrics.source}` : "";
  const info = store.frames ? `t ${store.t.toFixed(1)} s · tick ${store.tick} · ${store.vehicles.size} drones${source}` : "";
  if ($("frame-info").textContent !== info) $("frame-info").textContent = info;
  stats.wsRate = rate;
  if (store.mission?.state && lastMissionState === null) $("mission-state").textContent = `mission: ${store.mission.state}`;
}

function frame(now) {
  stats.rafFrames++;
  if (now - lastSlow > 250) {
    lastSlow = now;
    slowUpdates(now);
  }
  if (ALWAYS_REDRAW || store.version !== drawnVersion || map.dirty) {
    const t0 = performance.now();
    drawnVersion = store.version;
    map.draw();
    alt.draw();
    plots.draw(ALWAYS_REDRAW);
    stats.draws++;
    stats.drawMs.push(performance.now() - t0);
  }
  requestAnimationFrame(frame);
}

// ---- start --------------------------------------------------------------------------------

const health = new HealthBadge($("health"));
// Frames carry only the obstacles near the fleet; the full list is fetched when it changed.
let obstaclesFetch = 0;
store.onObstaclesChanged = () => {
  clearTimeout(obstaclesFetch);
  obstaclesFetch = setTimeout(() => controls.refreshObstacles(), 500);
};

window.gcs = { store, health, map, alt, plots, controls, replay, fleet, log, socket, stats, auth, cursor };

(async () => {
  const required = await loadAuth();
  $("btn-token").hidden = !required;
  if (required && !auth.token) promptToken();
  socket.connect();
  every(1000, pollFleet);
  every(1000, pollMission);
  every(1000, () => replay.poll());
  every(5000, pollMetrics);
  every(2000, () => health.poll());
  controls.loadController();
  replay.loadRecordings();
  controls.refreshObstacles();
  requestAnimationFrame(frame);
})();
