// Text for numbers, times and sizes on the dashboard: pure functions, no DOM.

export const MISSING = "—";

/** `v` with `decimals` fixed decimals, or the missing mark when it is not a finite number. */
export function fixed(v, decimals) {
  if (typeof v !== "number" || !Number.isFinite(v)) return MISSING;
  const s = v.toFixed(decimals);
  // -0.0 reads as a sign error on a pit wall
  return /^-0(\.0+)?$/.test(s) ? s.slice(1) : s;
}

/** How long ago `ms` (ms since the epoch) was, seen at `nowMs`: "3 s ago", "2 min ago". */
export function relativeTime(ms, nowMs) {
  if (typeof ms !== "number" || !Number.isFinite(ms)) return "never";
  const s = Math.max(0, (nowMs - ms) / 1000);
  if (s < 2) return "just now";
  if (s < 90) return `${Math.round(s)} s ago`;
  if (s < 90 * 60) return `${Math.round(s / 60)} min ago`;
  if (s < 36 * 3600) return `${Math.round(s / 3600)} h ago`;
  return `${Math.round(s / 86400)} d ago`;
}

/** A byte count in B, kB, MB or GB (powers of 1000). */
export function bytes(n) {
  if (typeof n !== "number" || !Number.isFinite(n)) return MISSING;
  const units = ["B", "kB", "MB", "GB", "TB"];
  let v = n;
  let i = 0;
  while (Math.abs(v) >= 1000 && i < units.length - 1) {
    v /= 1000;
    i += 1;
  }
  return i === 0 ? `${v} B` : `${v.toFixed(v < 10 ? 2 : 1)} ${units[i]}`;
}

const pad2 = (n) => String(n).padStart(2, "0");

/** Local wall-clock time of `ms`: "14:03:27" (or "14:03" without seconds). */
export function clock(ms, withSeconds = true) {
  if (typeof ms !== "number" || !Number.isFinite(ms)) return MISSING;
  const d = new Date(ms);
  const hm = `${pad2(d.getHours())}:${pad2(d.getMinutes())}`;
  return withSeconds ? `${hm}:${pad2(d.getSeconds())}` : hm;
}

/** Local date and time of `ms`: "2026-12-18 14:03". */
export function dateTime(ms) {
  if (typeof ms !== "number" || !Number.isFinite(ms)) return MISSING;
  const d = new Date(ms);
  return `${d.getFullYear()}-${pad2(d.getMonth() + 1)}-${pad2(d.getDate())} ${clock(ms, false)}`;
}

/** A lap or session duration in seconds as "m:ss.s" (or "h:mm:ss" from an hour on). */
export function duration(s) {
  if (typeof s !== "number" || !Number.isFinite(s) || s < 0) return MISSING;
  if (s >= 3600) {
    const t = Math.round(s);
    return `${Math.floor(t / 3600)}:${pad2(Math.floor(t / 60) % 60)}:${pad2(t % 60)}`;
  }
  const tenths = Math.round(s * 10);
  const m = Math.floor(tenths / 600);
  const rest = (tenths - m * 600) / 10;
  return `${m}:${rest.toFixed(1).padStart(4, "0")}`;
}

/**
 * The decimal ns string for a query bound at `ms`: rounded down for a lower bound and
 * up for an upper one, so an inclusive [from_ns, to_ns] never cuts a wanted record off.
 */
export function nsParam(ms, bound) {
  if (bound === "to") return (BigInt(Math.ceil(ms)) * 1000000n + 999999n).toString();
  return (BigInt(Math.floor(ms)) * 1000000n).toString();
}
