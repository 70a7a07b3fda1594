// Min/max decimation to the pixel width: whatever the number of points in the window,
// a chart draws at most one vertical stroke per pixel column, and no peak is lost.

/**
 * The columns of `ring` (a TimeRing) between t0 and t1 (ms) over `width` columns.
 * Each non-empty column: `{x, first, last, min, max, tFirst, tLast}` (x is the column
 * index); also the overall `min` and `max` of the values drawn.
 */
export function decimate(ring, t0, t1, width) {
  const cols = [];
  let min = Infinity;
  let max = -Infinity;
  const w = Math.max(1, Math.floor(width));
  if (!ring || !ring.size || !(t1 > t0)) return { cols, min, max };
  const perMs = w / (t1 - t0);
  let cur = null;
  for (let i = ring.lowerBound(t0); i < ring.size; i += 1) {
    const j = ring.index(i);
    const t = ring.t[j];
    if (t > t1) break;
    const x = Math.min(w - 1, Math.floor((t - t0) * perMs));
    const v = ring.v[j];
    const lo = ring.lo[j];
    const hi = ring.hi[j];
    if (cur === null || cur.x !== x) {
      cur = { x, first: v, last: v, min: lo, max: hi, tFirst: t, tLast: t };
      cols.push(cur);
    } else {
      cur.last = v;
      cur.tLast = t;
      if (lo < cur.min) cur.min = lo;
      if (hi > cur.max) cur.max = hi;
    }
    if (lo < min) min = lo;
    if (hi > max) max = hi;
  }
  return { cols, min, max };
}
