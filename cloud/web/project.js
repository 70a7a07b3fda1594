// The track map's geometry: an equirectangular projection around the track's mean
// point, fitted into a box with north up. Pure functions, no DOM.

export const usable = (lat, lon) => Number.isFinite(lat) && Number.isFinite(lon) &&
  Math.abs(lat) <= 90 && Math.abs(lon) <= 180 && !(lat === 0 && lon === 0);

/**
 * A projection fitted to the points (lats[i], lons[i]) in a `width` x `height` box with
 * `pad` units of margin: `{toXY(lat, lon) -> [x, y], points: [[x, y], ...], metresPerUnit}`.
 * Points without a usable fix (NaN, out of range, 0/0) are left out.
 */
export function fitTrack(lats, lons, width, height, pad = 10) {
  let n = 0;
  let sumLat = 0;
  let sumLon = 0;
  const m = Math.min(lats.length, lons.length);
  for (let i = 0; i < m; i += 1) {
    if (usable(lats[i], lons[i])) {
      sumLat += lats[i];
      sumLon += lons[i];
      n += 1;
    }
  }
  const lat0 = n ? sumLat / n : 0;
  const lon0 = n ? sumLon / n : 0;
  const k = Math.cos((lat0 * Math.PI) / 180);
  let minX = Infinity;
  let maxX = -Infinity;
  let minY = Infinity;
  let maxY = -Infinity;
  for (let i = 0; i < m; i += 1) {
    if (!usable(lats[i], lons[i])) continue;
    const x = (lons[i] - lon0) * k;
    const y = lats[i] - lat0;
    if (x < minX) minX = x;
    if (x > maxX) maxX = x;
    if (y < minY) minY = y;
    if (y > maxY) maxY = y;
  }
  if (!n) {
    minX = maxX = minY = maxY = 0;
  }
  const innerW = Math.max(1, width - 2 * pad);
  const innerH = Math.max(1, height - 2 * pad);
  // at least ~100 m across, so a car standing still is a dot, not an infinite zoom
  const minSpanDeg = 100 / 111320;
  const degPerUnit = Math.max((maxX - minX) / innerW, (maxY - minY) / innerH, minSpanDeg / innerW);
  const scale = 1 / degPerUnit;
  const cx = (minX + maxX) / 2;
  const cy = (minY + maxY) / 2;
  const toXY = (lat, lon) => [
    width / 2 + ((lon - lon0) * k - cx) * scale,
    height / 2 - ((lat - lat0) - cy) * scale,
  ];
  const points = [];
  for (let i = 0; i < m; i += 1) {
    if (usable(lats[i], lons[i])) points.push(toXY(lats[i], lons[i]));
  }
  return { toXY, points, metresPerUnit: degPerUnit * 111320, usable };
}

/**
 * SVG path data through the points ("M x y L x y ..."), rounded to 0.1 unit; a new
 * subpath starts at every i where `breaks[i]` is true (a gap in the recording).
 */
export function pathData(points, breaks = null) {
  if (!points.length) return "";
  const r = (v) => Math.round(v * 10) / 10;
  let d = `M${r(points[0][0])} ${r(points[0][1])}`;
  for (let i = 1; i < points.length; i += 1) {
    d += `${breaks && breaks[i] ? "M" : "L"}${r(points[i][0])} ${r(points[i][1])}`;
  }
  return d;
}

/**
 * Latitude and longitude series (API `series` answers of /gps/fix) joined on their
 * times: `{t: [ms], lat: [], lon: []}`.
 */
export function joinFixes(latSeries, lonSeries) {
  const lonByT = new Map();
  const lt = (lonSeries && lonSeries.t_ns) || [];
  for (let i = 0; i < lt.length; i += 1) lonByT.set(lt[i], lonSeries.values[i]);
  const out = { t: [], lat: [], lon: [] };
  const at = (latSeries && latSeries.t_ns) || [];
  for (let i = 0; i < at.length; i += 1) {
    const lon = lonByT.get(at[i]);
    if (lon === undefined) continue;
    out.t.push(at[i] / 1e6);
    out.lat.push(latSeries.values[i]);
    out.lon.push(lon);
  }
  return out;
}

/** Distance in metres between two fixes (equirectangular: fine at track scale). */
export function metresBetween(lat1, lon1, lat2, lon2) {
  const k = Math.cos((((lat1 + lat2) / 2) * Math.PI) / 180);
  const dx = (lon2 - lon1) * k * 111320;
  const dy = (lat2 - lat1) * 111320;
  return Math.hypot(dx, dy);
}
