// Tick positions and labels for chart axes: pure functions, no DOM.

/** Round ticks covering [lo, hi], about `count` of them: `{ticks, step, decimals}`. */
export function valueTicks(lo, hi, count = 5) {
  if (!Number.isFinite(lo) || !Number.isFinite(hi)) return { ticks: [], step: 1, decimals: 0 };
  if (hi < lo) [lo, hi] = [hi, lo];
  const span = hi - lo || Math.abs(hi) || 1;
  const raw = span / Math.max(1, count);
  const mag = 10 ** Math.floor(Math.log10(raw));
  const norm = raw / mag;
  const step = (norm <= 1 ? 1 : norm <= 2 ? 2 : norm <= 2.5 ? 2.5 : norm <= 5 ? 5 : 10) * mag;
  const decimals = Math.max(0, -Math.floor(Math.log10(step) + 1e-9) + (norm > 2 && norm <= 2.5 ? 1 : 0));
  const ticks = [];
  for (let v = Math.ceil(lo / step - 1e-9) * step; v <= hi + step * 1e-9; v += step) {
    ticks.push(Math.abs(v) < step * 1e-9 ? 0 : v);
    if (ticks.length > 100) break;
  }
  return { ticks, step, decimals };
}

/** A value range padded for drawing: never empty, optionally including zero. */
export function paddedRange(min, max, includeZero = false) {
  if (!Number.isFinite(min) || !Number.isFinite(max)) return [0, 1];
  if (includeZero) {
    min = Math.min(min, 0);
    max = Math.max(max, 0);
  }
  if (max - min < 1e-9) {
    const d = Math.abs(max) * 0.05 || 1;
    return [min - d, max + d];
  }
  const pad = (max - min) * 0.06;
  return [includeZero && min === 0 ? 0 : min - pad, includeZero && max === 0 ? 0 : max + pad];
}

const TIME_STEPS_MS = [1, 2, 5, 10, 15, 30, 60, 120, 300, 600, 900, 1800, 3600, 7200, 10800,
  21600, 43200, 86400].map((s) => s * 1000);

/** Time ticks (ms) on [t0, t1] at least `minGapMs` apart, aligned to local round times. */
export function timeTicks(t0, t1, minGapMs) {
  const step = TIME_STEPS_MS.find((s) => s >= minGapMs) || TIME_STEPS_MS[TIME_STEPS_MS.length - 1];
  // align to the local clock (whole minutes, hours) not to UTC
  const offsetMs = new Date(t0).getTimezoneOffset() * 60000;
  const ticks = [];
  for (let t = Math.ceil((t0 - offsetMs) / step) * step + offsetMs; t <= t1; t += step) {
    ticks.push(t);
    if (ticks.length > 200) break;
  }
  return { ticks, step };
}
