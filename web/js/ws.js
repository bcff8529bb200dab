// The live push socket (/api/v1/ws/poses). A browser cannot set headers on a WebSocket, so
// each connection first fetches a short-lived ticket over REST. It reconnects by itself
// with back-off (a fresh ticket each time) and reports its state: "connecting", "live",
// "stale" (connected but silent for STALE_MS while nodes were live) or "down".

import { api } from "./api.js";

const STALE_MS = 3000;
const BACKOFF_MS = [250, 500, 1000, 2000, 4000];

export class PushSocket {
  /**
   * @param {(msgs: object[]) => void} onMessages every message, as a list, as it arrives
   * @param {(state: string, detail: string) => void} onState connection changes
   */
  constructor(onMessages, onState) {
    this.onMessages = onMessages;
    this.onState = onState;
    this.site = null;
    this.ws = null;
    this.attempt = 0;
    this.lastMessage = 0;
    this.state = "down";
    this.closed = true;
    this.timer = null;
    this.watch = setInterval(() => this._checkStale(), 1000);
  }

  /** Subscribe to `site` (null: every site); reconnects now. */
  open(site) {
    this.site = site;
    this.closed = false;
    this._drop();
    this._connect();
  }

  close() {
    this.closed = true;
    this._drop();
    this._set("down", "signed out");
  }

  _drop() {
    clearTimeout(this.timer);
    if (this.ws) {
      this.ws.onclose = this.ws.onmessage = this.ws.onerror = null;
      this.ws.close();
      this.ws = null;
    }
  }

  _set(state, detail = "") {
    if (state !== this.state || detail) {
      this.state = state;
      this.onState(state, detail);
    }
  }

  async _connect() {
    this._set("connecting", this.attempt ? `reconnecting (attempt ${this.attempt + 1})` : "");
    let ticket;
    try {
      ticket = (await api.post("/ws/tickets")).ticket;
    } catch (exc) {
      // fetch() rejects with a TypeError when nothing answers (the gateway restarting)
      this._retry(exc.describe ? exc.describe() : exc instanceof TypeError ? "gateway unreachable" : String(exc));
      return;
    }
    if (this.closed) return;
    const url = new URL("/api/v1/ws/poses", location.href);
    url.protocol = location.protocol === "https:" ? "wss:" : "ws:";
    url.searchParams.set("ticket", ticket);
    if (this.site) url.searchParams.set("site", this.site);
    const ws = new WebSocket(url);
    this.ws = ws;
    ws.onopen = () => {
      this.attempt = 0;
      this.lastMessage = performance.now();
      this._set("live");
    };
    ws.onmessage = (ev) => {
      this.lastMessage = performance.now();
      if (this.state !== "live") this._set("live");
      const data = JSON.parse(ev.data);
      this.onMessages(Array.isArray(data) ? data : [data]);
    };
    ws.onclose = (ev) => {
      this.ws = null;
      if (!this.closed) this._retry(ev.code === 4401 ? `refused: ${ev.reason}` : "connection lost");
    };
  }

  _retry(detail) {
    const delay = BACKOFF_MS[Math.min(this.attempt, BACKOFF_MS.length - 1)];
    this._set("down", `${detail}, retrying in ${delay < 1000 ? `${delay} ms` : `${delay / 1000} s`}`);
    this.attempt += 1;
    this.timer = setTimeout(() => this._connect(), delay);
  }

  _checkStale() {
    if (this.state === "live" && performance.now() - this.lastMessage > STALE_MS && this.expectData?.()) {
      this._set("stale", `no data for ${Math.round((performance.now() - this.lastMessage) / 1000)} s`);
    }
  }
}
