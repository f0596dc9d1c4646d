// Reconnecting WebSocket to /ws (docs/api.md): exponential back-off, visible state, ?token=.
import { auth } from "./api.js";

export class LiveSocket {
  /**
   * @param {(msg: object) => void} onMessage every parsed server message
   * @param {(state: string, detail: string) => void} onState "connecting" | "open" | "closed"
   */
  constructor(onMessage, onState) {
    this.onMessage = onMessage;
    this.onState = onState;
    this.ws = null;
    this.retryMs = 500;
    this.timer = 0;
    this.failuresWithoutOpen = 0;
    this.stopped = false;
    this.messages = 0;
    this.bytes = 0;
  }

  url() {
    const scheme = location.protocol === "https:" ? "wss:" : "ws:";
    const query = auth.token ? `?token=${encodeURIComponent(auth.token)}` : "";
    return `${scheme}//${location.host}/ws${query}`;
  }

  connect() {
    clearTimeout(this.timer);
    this.stopped = false;
    this.onState("connecting", "");
    let opened = false;
    const ws = new WebSocket(this.url());
    this.ws = ws;
    ws.onopen = () => {
      opened = true;
      this.retryMs = 500;
      this.failuresWithoutOpen = 0;
      this.onState("open", "");
    };
    ws.onmessage = (ev) => {
      this.messages++;
      this.bytes += ev.data.length || 0;
      let msg;
      try {
        msg = JSON.parse(ev.data);
      } catch {
        return; // the server never sends non-JSON; ignore rather than break the view
      }
      this.onMessage(msg);
    };
    ws.onclose = (ev) => {
      if (this.ws !== ws) return;
      this.ws = null;
      if (!opened) this.failuresWithoutOpen++;
      if (ev.code === 1008 || ev.code === 4401 || ev.code === 4403) auth.onUnauthorized();
      else if (auth.required && !opened && this.failuresWithoutOpen >= 2) this.checkRefused();
      if (this.stopped) {
        this.onState("closed", "stopped");
        return;
      }
      const wait = this.retryMs;
      this.retryMs = Math.min(this.retryMs * 2, 5000);
      this.onState("closed", `retry in ${(wait / 1000).toFixed(1)} s`);
      this.timer = setTimeout(() => this.connect(), wait);
    };
  }

  /**
   * A server that refuses the token before accepting the socket answers the handshake with
   * HTTP 403, which a browser reports only as close code 1006 — the same as a service that is
   * down. Tell them apart by asking the HTTP side: reachable means the token was refused.
   */
  async checkRefused() {
    try {
      const r = await fetch("/api/auth", { cache: "no-store" });
      if (r.ok) auth.onUnauthorized();
    } catch {
      // service down: keep the token and keep retrying
    }
  }

  /** Reconnect now (e.g. after a new token was entered). */
  restart() {
    const old = this.ws;
    this.ws = null;
    if (old) old.close();
    this.retryMs = 500;
    this.connect();
  }

  stop() {
    this.stopped = true;
    clearTimeout(this.timer);
    if (this.ws) this.ws.close();
  }
}
