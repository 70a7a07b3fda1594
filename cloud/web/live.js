// The live WebSocket (/api/v1/live): one JSON record per message, reconnected with
// backoff when it drops (code 4008: this page fell behind and must re-fetch).

import { API, apiURL } from "./api.js";

const FIRST_RETRY_MS = 500;
const MAX_RETRY_MS = 30000;
const STABLE_MS = 10000; // connected this long: the next drop starts the backoff over

export class LiveSocket {
  /**
   * @param {object} opts  `vehicle` (optional), `topics` (array, optional),
   *   `onMessage(record)`, `onOpen(reconnected: boolean)`, `onState("open"|"closed", code)`
   */
  constructor(opts) {
    this.opts = opts;
    this.ws = null;
    this.retryMs = FIRST_RETRY_MS;
    this.timer = null;
    this.openedAt = 0;
    this.everOpened = false;
    this.closed = false;
  }

  url() {
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const q = {};
    if (this.opts.vehicle) q.vehicle = this.opts.vehicle;
    if (this.opts.topics && this.opts.topics.length) q.topics = this.opts.topics.join(",");
    return `${scheme}://${location.host}${apiURL(`${API}/live`, q)}`;
  }

  start() {
    this.closed = false;
    this.connect();
    return this;
  }

  connect() {
    let ws;
    try {
      ws = new WebSocket(this.url());
    } catch {
      this.retry(0);
      return;
    }
    this.ws = ws;
    ws.onopen = () => {
      this.openedAt = Date.now();
      const again = this.everOpened;
      this.everOpened = true;
      this.state("open", 0);
      if (this.opts.onOpen) this.opts.onOpen(again);
    };
    ws.onmessage = (ev) => {
      if (typeof ev.data !== "string") return;
      let rec;
      try {
        rec = JSON.parse(ev.data);
      } catch {
        return;
      }
      if (rec && typeof rec.topic === "string" && rec.data && typeof rec.data === "object") {
        this.opts.onMessage(rec);
      }
    };
    ws.onclose = (ev) => {
      if (this.ws !== ws) return;
      this.ws = null;
      this.state("closed", ev.code);
      if (!this.closed) this.retry(ev.code);
    };
    ws.onerror = () => {}; // onclose follows and reconnects
  }

  retry(code) {
    if (this.openedAt && Date.now() - this.openedAt > STABLE_MS) this.retryMs = FIRST_RETRY_MS;
    this.openedAt = 0;
    const jitter = 0.8 + Math.random() * 0.4;
    const wait = (code === 4008 ? Math.max(this.retryMs, 1000) : this.retryMs) * jitter;
    this.retryMs = Math.min(MAX_RETRY_MS, this.retryMs * 2);
    clearTimeout(this.timer);
    this.timer = setTimeout(() => {
      if (!this.closed) this.connect();
    }, wait);
  }

  state(s, code) {
    if (this.opts.onState) this.opts.onState(s, code);
  }

  stop() {
    this.closed = true;
    clearTimeout(this.timer);
    if (this.ws) this.ws.close(1000);
    this.ws = null;
  }
}
