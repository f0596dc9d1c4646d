// Replay controls: pick a recording (GET /api/recordings), play (POST /api/replay), pause /
// resume, stop, seek with the slider, change speed (PUT /api/replay). The views stay the same:
// replayed ticks arrive as ordinary WS state frames with "replay" set.
import { get, post, put } from "./api.js";

const $ = (id) => document.getElementById(id);

export class ReplayPanel {
  constructor(report) {
    this.report = report;
    this.status = null;          // last GET /api/replay or frame "replay"
    this.seeking = false;
    $("rec-refresh").addEventListener("click", () => this.loadRecordings());
    $("rp-play").addEventListener("click", () => this.play());
    $("rp-pause").addEventListener("click", () => this.togglePause());
    $("rp-stop").addEventListener("click", () => this.call("stop"));
    $("rp-speed").addEventListener("change", () => this.setSpeed());
    const seek = $("rp-seek");
    seek.addEventListener("input", () => {
      this.seeking = true;
      $("rp-pos").textContent = `${Number(seek.value).toFixed(1)} s`;
    });
    seek.addEventListener("change", () => this.seek(Number(seek.value)));
    this.render();
  }

  async loadRecordings() {
    try {
      const body = await get("/api/recordings");
      const sel = $("rec-select");
      const keep = sel.value;
      const recs = body?.recordings || [];
      if (!recs.length) {
        sel.replaceChildren(new Option("(no recordings)", ""));
      } else {
        sel.replaceChildren(...recs.map((r) => {
          const dur = typeof r.duration_s === "number" ? ` · ${r.duration_s.toFixed(0)} s` : "";
          const size = ` · ${(r.size_bytes / 1024).toFixed(0)} KiB`;
          return new Option(`${r.name}${dur}${size}`, r.name);
        }));
        if (recs.some((r) => r.name === keep)) sel.value = keep;
      }
      this.render();
      return recs;
    } catch (err) {
      this.report.error(`Recordings not listed: ${err.message}`, "replay");
      return [];
    }
  }

  async play() {
    const name = $("rec-select").value;
    if (!name) return;
    try {
      this.update(await post("/api/replay", { name, speed: Number($("rp-speed").value), shadow: false }));
      this.report.info(`replaying ${name}`, "replay");
    } catch (err) {
      this.report.error(`Replay not started: ${err.message}`, "replay");
    }
  }

  async call(verb) {
    try {
      this.update(await post(`/api/replay/${verb}`));
    } catch (err) {
      this.report.error(`Replay ${verb} refused: ${err.message}`, "replay");
    }
  }

  togglePause() {
    return this.call(this.status?.paused ? "resume" : "pause");
  }

  async seek(position) {
    try {
      this.update(await post("/api/replay/seek", { position_s: position }));
    } catch (err) {
      this.report.error(`Seek refused: ${err.message}`, "replay");
    } finally {
      this.seeking = false;
    }
  }

  async setSpeed() {
    if (!this.status?.active) return;
    try {
      this.update(await put("/api/replay", { speed: Number($("rp-speed").value) }));
    } catch (err) {
      this.report.error(`Speed not changed: ${err.message}`, "replay");
    }
  }

  async poll() {
    try {
      this.update(await get("/api/replay"));
    } catch {
      // shown by the connection badge already
    }
  }

  /** Take a replay status (GET /api/replay body or a frame's "replay"). */
  update(status) {
    if (!status || typeof status !== "object" || !("active" in status)) return;
    this.status = { ...this.status, ...status };
    this.render();
  }

  render() {
    const s = this.status || { active: false };
    const seek = $("rp-seek");
    $("rp-pause").disabled = !s.active;
    $("rp-stop").disabled = !s.active;
    seek.disabled = !s.active;
    $("rp-play").disabled = !$("rec-select").value;
    $("rp-pause").textContent = s.paused ? "Resume" : "Pause";
    $("replay-badge").hidden = !s.active;
    if (s.active && !this.seeking) {
      const dur = Number(s.duration_s) || 0;
      seek.max = String(Math.max(dur, 0.1));
      seek.value = String(Number(s.position_s) || 0);
      $("rp-pos").textContent = `${(Number(s.position_s) || 0).toFixed(1)} / ${dur.toFixed(1)} s ×${s.speed ?? "?"}`;
      $("replay-badge").textContent = s.paused ? "REPLAY (paused)" : `REPLAY ×${s.speed ?? 1}`;
    } else if (!s.active) {
      $("rp-pos").textContent = "—";
    }
  }
}
