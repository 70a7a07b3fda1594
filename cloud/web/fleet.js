// The fleet page: every vehicle the receiver knows, online ones first, refreshed from
// /api/v1/vehicles every 2 s.

import { API, getJSON, poll } from "./api.js";
import { el, setText, setData, banner, loadCaller } from "./dom.js";
import { fixed, relativeTime, bytes, clock, MISSING } from "./format.js";

const REFRESH_MS = 2000;
const SEVERITY_RANK = { info: 1, warning: 2, critical: 3 };

const list = document.getElementById("fleet");
const emptyNote = document.getElementById("fleet-empty");
const cards = new Map(); // vehicle id -> {root, parts}
let vehicles = [];

const num = (v) => (typeof v === "number" && Number.isFinite(v) ? v : NaN);
const field = (latest, topic, name) => {
  const rec = latest && latest[topic];
  return rec && rec.data && typeof rec.data === "object" ? num(rec.data[name]) : NaN;
};

function metric(key, label, unit) {
  const value = el("span", { "data-metric": key }, MISSING);
  return [el("div", {}, el("dt", {}, label), el("dd", {}, value, unit ? el("span", { class: "unit" }, unit) : null)), value];
}

function makeCard(id) {
  const link = el("a", { href: `/vehicles/${encodeURIComponent(id)}`, "data-link": "car" }, id);
  const state = el("span", { class: "badge state-badge", "data-metric": "state" }, "—");
  const [soc, socV] = metric("soc_pct", "SOC", "%");
  const [speed, speedV] = metric("speed_kmh", "Speed", "km/h");
  const [power, powerV] = metric("power_w", "Pack", "W");
  const lastSeen = el("b", { "data-metric": "last_seen" }, MISSING);
  const lag = el("b", { "data-metric": "lag" }, MISSING);
  const alerts = el("span", { class: "alert-count", "data-metric": "alerts" }, "no alerts");
  const root = el("article", { class: "vehicle", "data-vehicle": id, "data-online": "false" },
    el("div", { class: "vehicle-head" }, link, state),
    el("dl", {}, soc, speed, power),
    el("div", { class: "meta" }, "last seen ", lastSeen, " · uplink lag ", lag),
    el("div", { class: "meta" }, alerts));
  return { root, parts: { state, socV, speedV, powerV, lastSeen, lag, alerts } };
}

/**
 * When the vehicle was last heard of: the newer of the receiver's last_seen_ns (its
 * last hello) and its newest record, so a car streaming right now reads "just now".
 */
export function lastSeenMs(v) {
  let ms = typeof v.last_seen_ns === "number" ? v.last_seen_ns / 1e6 : NaN;
  for (const rec of Object.values(v.latest || {})) {
    if (rec && typeof rec.t_ns === "number" && !(rec.t_ns / 1e6 <= ms)) ms = rec.t_ns / 1e6;
  }
  return ms;
}

function speedKmh(latest) {
  const gps = field(latest, "/gps/velocity", "speed_m_s");
  if (Number.isFinite(gps)) return gps * 3.6;
  return field(latest, "/twin/state", "speed_m_s") * 3.6;
}

function render(now) {
  const sorted = vehicles.slice().sort((a, b) =>
    (a.online === b.online ? 0 : a.online ? -1 : 1) || (a.id < b.id ? -1 : a.id > b.id ? 1 : 0));
  const seen = new Set();
  let prev = null;
  for (const v of sorted) {
    if (typeof v.id !== "string") continue;
    seen.add(v.id);
    let card = cards.get(v.id);
    if (!card) {
      card = makeCard(v.id);
      cards.set(v.id, card);
    }
    const { root, parts } = card;
    const latest = v.latest || {};
    setData(root, "online", v.online ? "true" : "false");
    setText(parts.state, v.online ? "online" : "offline");
    setText(parts.socV, fixed(field(latest, "/twin/state", "soc") * 100, 0));
    setText(parts.speedV, fixed(speedKmh(latest), 0));
    setText(parts.powerV, fixed(field(latest, "/power/bus", "power_w"), 0));
    const seenMs = lastSeenMs(v);
    setText(parts.lastSeen, relativeTime(seenMs, now));
    parts.lastSeen.title = Number.isFinite(seenMs) ? new Date(seenMs).toLocaleString() : "";
    setText(parts.lag, typeof v.lag_bytes === "number" ? bytes(v.lag_bytes) : MISSING);
    const active = Array.isArray(v.alerts) ? v.alerts : [];
    let worst = "";
    for (const a of active) {
      if ((SEVERITY_RANK[a.severity] || 0) > (SEVERITY_RANK[worst] || 0)) worst = a.severity;
    }
    setData(parts.alerts, "count", String(active.length));
    setData(parts.alerts, "severity", worst || "none");
    setText(parts.alerts, active.length
      ? `${active.length} active alert${active.length > 1 ? "s" : ""} (${worst})` : "no alerts");
    parts.alerts.title = active.map((a) => String(a.message ?? a.rule ?? "")).join("\n");
    // keep the DOM in the sorted order, moving only what moved
    const want = prev ? prev.nextSibling : list.firstChild;
    if (want !== root) list.insertBefore(root, want);
    prev = root;
  }
  for (const [id, card] of cards) {
    if (!seen.has(id)) {
      card.root.remove();
      cards.delete(id);
    }
  }
  emptyNote.hidden = sorted.length > 0;
  if (emptyNote.parentNode === list && list.lastChild !== emptyNote) list.append(emptyNote);
  setText(document.getElementById("fleet-online"), String(sorted.filter((v) => v.online).length));
  setText(document.getElementById("fleet-total"), String(sorted.length));
}

async function refresh() {
  const answer = await getJSON(`${API}/vehicles`);
  vehicles = Array.isArray(answer) ? answer : [];
  banner(null);
  setText(document.getElementById("fleet-updated"), clock(Date.now()));
  render(Date.now());
}

loadCaller();
poll(refresh, REFRESH_MS, (exc) => banner(`Cannot refresh the fleet: ${exc.message}. Retrying…`));
// "last seen 3 s ago" ages between two answers too
setInterval(() => render(Date.now()), 1000);
