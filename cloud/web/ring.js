// A fixed-capacity ring of time-stamped values (with the min and max each point stands
// for), so a chart holds a bounded number of points however long the page stays open.

export class TimeRing {
  /**
   * @param {number} capacity  most points kept; the oldest is overwritten beyond it
   * @param {number} coalesceMs  a point closer than this to the previous one is merged
   *   into it (min/max widened, value replaced): bounds the points per window at any rate
   */
  constructor(capacity, coalesceMs = 0) {
    this.cap = Math.max(2, Math.floor(capacity));
    this.coalesceMs = coalesceMs;
    this.t = new Float64Array(this.cap);
    this.v = new Float64Array(this.cap);
    this.lo = new Float64Array(this.cap);
    this.hi = new Float64Array(this.cap);
    this.head = 0;
    this.size = 0;
  }

  /** Physical index of the i-th oldest point. */
  index(i) {
    return (this.head + i) % this.cap;
  }

  get lastT() {
    return this.size ? this.t[this.index(this.size - 1)] : -Infinity;
  }

  get firstT() {
    return this.size ? this.t[this.head] : Infinity;
  }

  /** Append a point; points not newer than the last one are ignored (returns false). */
  push(t, v, lo = v, hi = v) {
    if (!Number.isFinite(t) || !Number.isFinite(v)) return false;
    if (!Number.isFinite(lo)) lo = v;
    if (!Number.isFinite(hi)) hi = v;
    if (this.size) {
      const last = this.index(this.size - 1);
      const lastT = this.t[last];
      if (t <= lastT) return false;
      if (t - lastT < this.coalesceMs) {
        this.v[last] = v;
        if (lo < this.lo[last]) this.lo[last] = lo;
        if (hi > this.hi[last]) this.hi[last] = hi;
        return true;
      }
    }
    let j;
    if (this.size < this.cap) {
      j = this.index(this.size);
      this.size += 1;
    } else {
      j = this.head;
      this.head = (this.head + 1) % this.cap;
    }
    this.t[j] = t;
    this.v[j] = v;
    this.lo[j] = lo;
    this.hi[j] = hi;
    return true;
  }

  /** Drop every point older than `t`. */
  trimBefore(t) {
    while (this.size && this.t[this.head] < t) {
      this.head = (this.head + 1) % this.cap;
      this.size -= 1;
    }
  }

  clear() {
    this.head = 0;
    this.size = 0;
  }

  /** Logical index of the first point at or after `t` (size when none). */
  lowerBound(t) {
    let a = 0;
    let b = this.size;
    while (a < b) {
      const m = (a + b) >> 1;
      if (this.t[this.index(m)] < t) a = m + 1;
      else b = m;
    }
    return a;
  }

  /** The value of the newest point at or before `t` (NaN before the first point). */
  valueAt(t) {
    let a = 0;
    let b = this.size;
    while (a < b) {
      const m = (a + b) >> 1;
      if (this.t[this.index(m)] <= t) a = m + 1;
      else b = m;
    }
    return a === 0 ? NaN : this.v[this.index(a - 1)];
  }
}

/**
 * A ring filled from an API `series` answer (`t_ns`, `values`, and when bucketed `min`
 * and `max`), times in ms; `scale` multiplies every value (m/s to km/h, 0..1 to %).
 */
export function ringFromSeries(series, capacity, coalesceMs = 0, scale = 1) {
  const ts = (series && series.t_ns) || [];
  const vs = (series && series.values) || [];
  const los = series && Array.isArray(series.min) ? series.min : null;
  const his = series && Array.isArray(series.max) ? series.max : null;
  const ring = new TimeRing(Math.max(capacity, ts.length + 1), coalesceMs);
  for (let i = 0; i < ts.length; i += 1) {
    const v = vs[i] * scale;
    const lo = los ? los[i] * scale : v;
    const hi = his ? his[i] * scale : v;
    ring.push(ts[i] / 1e6, v, Math.min(lo, hi), Math.max(lo, hi));
  }
  return ring;
}
