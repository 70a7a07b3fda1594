// The track map: an SVG path of the car's /gps/fix history and a dot at its position,
// projected by project.js (no tiles, no network).

import { fitTrack, pathData, metresBetween, usable } from "./project.js";
import { setText } from "./dom.js";

const MAX_POINTS = 20000;   // a live track longer than this drops its oldest quarter
const MIN_STEP_M = 1.0;     // live fixes closer than this to the last one add nothing
const GAP_MS = 30000;       // fixes further apart than this are not joined by a line

const SCALE_STEPS_M = [5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000, 20000, 50000];

export class TrackMap {
  /** @param {SVGSVGElement} svg  holding `#track`, `#car-dot`, `#gate`, `#scale-bar` */
  constructor(svg) {
    this.svg = svg;
    const vb = (svg.getAttribute("viewBox") || "0 0 400 300").split(/[\s,]+/).map(Number);
    this.w = vb[2] || 400;
    this.h = vb[3] || 300;
    this.track = svg.querySelector("#track");
    this.dot = svg.querySelector("#car-dot");
    this.gate = svg.querySelector("#gate");
    this.scaleBar = svg.querySelector("#scale-bar");
    this.scaleText = svg.querySelector("#scale-text");
    this.empty = svg.querySelector("#map-empty");
    this.lats = [];
    this.lons = [];
    this.ts = [];
    this.dotPos = null; // [lat, lon, tMs]
    this.gatePos = null; // {lat, lon, radius_m}
    this.fit = null;
    this.fittedAt = 0;
    this.fittedLen = -1;
    this.dirty = true;
  }

  /** Replace the track (arrays of degrees, and the fixes' times in ms when known). */
  setTrack(lats, lons, ts = []) {
    this.lats = Array.from(lats);
    this.lons = Array.from(lons);
    this.ts = Array.from(ts);
    this.fittedLen = -1; // a new track: refit at the next render
    this.dirty = true;
  }

  /** Add a live fix to the track when the car moved. */
  appendFix(lat, lon, tMs = NaN) {
    if (!usable(lat, lon)) return;
    const n = this.lats.length;
    if (n && metresBetween(this.lats[n - 1], this.lons[n - 1], lat, lon) < MIN_STEP_M) return;
    this.lats.push(lat);
    this.lons.push(lon);
    this.ts.length = n; // a track set without times gets NaN ones from here
    this.ts.push(tMs);
    if (this.lats.length > MAX_POINTS) {
      const drop = Math.floor(MAX_POINTS / 4);
      this.lats.splice(0, drop);
      this.lons.splice(0, drop);
      this.ts.splice(0, drop);
    }
    this.dirty = true;
  }

  /** Move the dot (null hides it). */
  setDot(lat, lon, tMs = NaN) {
    if (!usable(lat, lon)) {
      this.dotPos = null;
    } else {
      this.dotPos = [lat, lon, tMs];
    }
    this.dirty = true;
  }

  /** The start/finish gate (`{lat, lon, radius_m}` of /laps), or null. */
  setGate(gate) {
    const ok = gate && Number.isFinite(gate.lat) && Number.isFinite(gate.lon);
    this.gatePos = ok ? gate : null;
    this.dirty = true;
  }

  /**
   * Redraw what changed: the track at most once a second (it is the heavy part), the dot
   * every time (a refit when it leaves the box). `force` redraws the track now.
   */
  render(force = false) {
    if (!this.dirty && !force) return;
    const now = Date.now();
    const dotOutside = this.dotPos && this.fit && !this.inside(this.fit.toXY(this.dotPos[0], this.dotPos[1]));
    if (force || !this.fit || this.fittedLen === -1 || dotOutside || (this.trackChanged() && now - this.fittedAt >= 1000)) {
      this.refit();
      this.fittedAt = now;
    }
    this.placeDot();
    this.dirty = this.trackChanged();
  }

  trackChanged() {
    return this.fittedLen !== this.lats.length || this.fittedFirst !== this.lats[0] ||
      this.fittedLast !== this.lats[this.lats.length - 1];
  }

  inside([x, y]) {
    return x >= 4 && x <= this.w - 4 && y >= 4 && y <= this.h - 4;
  }

  refit() {
    const lats = [];
    const lons = [];
    const ts = [];
    for (let i = 0; i < this.lats.length; i += 1) {
      if (!usable(this.lats[i], this.lons[i])) continue;
      lats.push(this.lats[i]);
      lons.push(this.lons[i]);
      ts.push(this.ts[i]);
    }
    const n = lats.length;
    if (this.dotPos) {
      lats.push(this.dotPos[0]);
      lons.push(this.dotPos[1]);
    }
    const fit = fitTrack(lats, lons, this.w, this.h, 16);
    this.fit = fit;
    this.fittedLen = this.lats.length;
    this.fittedFirst = this.lats[0];
    this.fittedLast = this.lats[this.lats.length - 1];
    // thin to points at least half a unit apart (the path stays small at any length);
    // a gap in time starts a new subpath instead of a line across the map
    const pts = [];
    const breaks = [];
    let lastT = NaN;
    let gap = false;
    for (let i = 0; i < n; i += 1) {
      const p = fit.points[i];
      const t = ts[i];
      if (Number.isFinite(t) && Number.isFinite(lastT) && t - lastT > GAP_MS) gap = true;
      if (Number.isFinite(t)) lastT = t;
      const q = pts[pts.length - 1];
      if (!q || gap || i === n - 1 || Math.abs(p[0] - q[0]) + Math.abs(p[1] - q[1]) >= 0.5) {
        pts.push(p);
        breaks.push(gap);
        gap = false;
      }
    }
    this.track.setAttribute("d", pathData(pts, breaks));
    this.track.dataset.points = String(n);
    if (this.empty) this.empty.setAttribute("visibility", fit.points.length ? "hidden" : "visible");

    if (this.gate) {
      if (this.gatePos && fit.points.length) {
        const [x, y] = fit.toXY(this.gatePos.lat, this.gatePos.lon);
        const r = Number.isFinite(this.gatePos.radius_m) ? this.gatePos.radius_m / fit.metresPerUnit : 4;
        this.gate.setAttribute("cx", x.toFixed(1));
        this.gate.setAttribute("cy", y.toFixed(1));
        this.gate.setAttribute("r", Math.max(3, Math.min(60, r)).toFixed(1));
        this.gate.setAttribute("visibility", "visible");
      } else {
        this.gate.setAttribute("visibility", "hidden");
      }
    }

    if (this.scaleBar) {
      if (fit.points.length) {
        // a round distance about a quarter of the map wide
        const target = (this.w / 4) * fit.metresPerUnit;
        const m = SCALE_STEPS_M.reduce((best, s) => (Math.abs(s - target) < Math.abs(best - target) ? s : best));
        const len = m / fit.metresPerUnit;
        const x0 = 12;
        const y0 = this.h - 10;
        this.scaleBar.setAttribute("d", `M${x0} ${y0 - 5}V${y0}H${(x0 + len).toFixed(1)}V${y0 - 5}`);
        setText(this.scaleText, m >= 1000 ? `${m / 1000} km` : `${m} m`);
      } else {
        this.scaleBar.setAttribute("d", "");
        setText(this.scaleText, "");
      }
    }
  }

  placeDot() {
    if (this.dotPos && this.fit) {
      const [x, y] = this.fit.toXY(this.dotPos[0], this.dotPos[1]);
      this.dot.setAttribute("cx", x.toFixed(1));
      this.dot.setAttribute("cy", y.toFixed(1));
      this.dot.setAttribute("visibility", "visible");
      this.dot.dataset.lat = this.dotPos[0].toFixed(6);
      this.dot.dataset.lon = this.dotPos[1].toFixed(6);
      this.dot.dataset.tMs = Number.isFinite(this.dotPos[2]) ? String(Math.round(this.dotPos[2])) : "";
    } else {
      this.dot.setAttribute("visibility", "hidden");
    }
  }
}
