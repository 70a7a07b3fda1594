// A small canvas time chart: lines from TimeRings, min/max-decimated to the pixel
// width, value and time axes, an optional cursor (replay), an HTML legend with values.

import { decimate } from "./decimate.js";
import { valueTicks, paddedRange, timeTicks } from "./axes.js";
import { clock, fixed } from "./format.js";
import { el, setText } from "./dom.js";

const MARGIN = { left: 58, right: 12, top: 10, bottom: 26 };
const FONT = "600 13px system-ui, -apple-system, 'Segoe UI', Roboto, sans-serif";
const INK = "#000";
const GRID = "#c8c8c8";

export class TimeChart {
  /**
   * @param {HTMLCanvasElement} canvas
   * @param {object} opts  `lines: [{key, label, color, dash?}]`, `unit`, `decimals`,
   *   `includeZero`, `legend` (an element to fill with the lines' names and values)
   */
  constructor(canvas, opts) {
    this.canvas = canvas;
    this.opts = opts;
    this.rings = new Map();
    this.t0 = 0;
    this.t1 = 1;
    this.cursor = null;
    this.legendValues = new Map();
    if (opts.legend) {
      opts.legend.replaceChildren();
      for (const line of opts.lines) {
        const swatch = el("span", { class: `swatch swatch-${line.swatch || "solid"}` });
        swatch.style.backgroundColor = line.color;
        const value = el("span", { class: "legend-value", "data-line": line.key }, "—");
        this.legendValues.set(line.key, value);
        opts.legend.append(el("span", { class: "legend-item" }, swatch, `${line.label} `, value,
          el("span", { class: "unit" }, ` ${opts.unit}`)));
      }
    }
  }

  /** The number of pixel columns of the plot area (what `max_points` should ask for). */
  columns() {
    const w = this.canvas.clientWidth || this.canvas.width || 600;
    return Math.max(50, Math.round(w - MARGIN.left - MARGIN.right));
  }

  setRing(key, ring) {
    this.rings.set(key, ring);
  }

  ring(key) {
    return this.rings.get(key);
  }

  clear() {
    this.rings.clear();
  }

  setRange(t0, t1) {
    this.t0 = t0;
    this.t1 = t1 > t0 ? t1 : t0 + 1000;
  }

  setCursor(t) {
    this.cursor = Number.isFinite(t) ? t : null;
  }

  draw() {
    const c = this.canvas;
    const cssW = c.clientWidth;
    const cssH = c.clientHeight;
    if (!cssW || !cssH) return; // not laid out (hidden): nothing to draw
    const dpr = window.devicePixelRatio || 1;
    const pw = Math.round(cssW * dpr);
    const ph = Math.round(cssH * dpr);
    if (c.width !== pw || c.height !== ph) {
      c.width = pw;
      c.height = ph;
    }
    const g = c.getContext("2d");
    if (!g) return;
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    g.clearRect(0, 0, cssW, cssH);
    const plotW = Math.max(10, cssW - MARGIN.left - MARGIN.right);
    const plotH = Math.max(10, cssH - MARGIN.top - MARGIN.bottom);
    const { t0, t1 } = this;

    const decs = [];
    let lo = Infinity;
    let hi = -Infinity;
    for (const line of this.opts.lines) {
      const d = decimate(this.rings.get(line.key), t0, t1, Math.round(plotW));
      decs.push([line, d]);
      if (d.min < lo) lo = d.min;
      if (d.max > hi) hi = d.max;
    }
    const [y0, y1] = paddedRange(lo, hi, this.opts.includeZero);
    const yOf = (v) => MARGIN.top + plotH - ((v - y0) / (y1 - y0)) * plotH;
    const xOf = (t) => MARGIN.left + ((t - t0) / (t1 - t0)) * plotW;

    g.font = FONT;
    g.lineWidth = 1;
    // value axis
    const vt = valueTicks(y0, y1, Math.max(2, Math.floor(plotH / 40)));
    g.textAlign = "right";
    g.textBaseline = "middle";
    for (const v of vt.ticks) {
      const y = Math.round(yOf(v)) + 0.5;
      g.strokeStyle = GRID;
      g.beginPath();
      g.moveTo(MARGIN.left, y);
      g.lineTo(MARGIN.left + plotW, y);
      g.stroke();
      g.fillStyle = INK;
      g.fillText(v.toFixed(vt.decimals), MARGIN.left - 6, y);
    }
    // time axis
    const tt = timeTicks(t0, t1, ((t1 - t0) / plotW) * 90);
    g.textAlign = "center";
    g.textBaseline = "top";
    for (const t of tt.ticks) {
      const x = Math.round(xOf(t)) + 0.5;
      g.strokeStyle = GRID;
      g.beginPath();
      g.moveTo(x, MARGIN.top);
      g.lineTo(x, MARGIN.top + plotH);
      g.stroke();
      const label = clock(t, tt.step < 60000);
      const half = g.measureText(label).width / 2;
      // a label cut by the edge, or under the value axis' labels, reads wrong
      if (x - half < MARGIN.left - 12 || x + half > cssW) continue;
      g.fillStyle = INK;
      g.fillText(label, x, MARGIN.top + plotH + 6);
    }
    g.strokeStyle = INK;
    g.strokeRect(MARGIN.left + 0.5, MARGIN.top + 0.5, plotW, plotH);

    // lines: one vertical stroke per column (first, min, max, last), broken at gaps
    const colMs = (t1 - t0) / plotW;
    const gapMs = Math.max(5000, 4 * colMs);
    g.save();
    g.beginPath();
    g.rect(MARGIN.left, MARGIN.top, plotW, plotH);
    g.clip();
    let any = false;
    for (const [line, d] of decs) {
      if (!d.cols.length) continue;
      any = true;
      g.strokeStyle = line.color;
      g.lineWidth = 2.5;
      g.lineJoin = "round";
      g.setLineDash(line.dash || []);
      g.beginPath();
      let prev = null;
      for (const col of d.cols) {
        const x = MARGIN.left + col.x + 0.5;
        if (prev === null || col.tFirst - prev.tLast > gapMs) g.moveTo(x, yOf(col.first));
        else g.lineTo(x, yOf(col.first));
        if (col.min !== col.max) {
          g.lineTo(x, yOf(col.min));
          g.lineTo(x, yOf(col.max));
        }
        g.lineTo(x, yOf(col.last));
        prev = col;
      }
      g.stroke();
    }
    g.setLineDash([]);
    if (this.cursor !== null && this.cursor >= t0 && this.cursor <= t1) {
      const x = Math.round(xOf(this.cursor)) + 0.5;
      g.strokeStyle = INK;
      g.lineWidth = 2;
      g.beginPath();
      g.moveTo(x, MARGIN.top);
      g.lineTo(x, MARGIN.top + plotH);
      g.stroke();
    }
    g.restore();
    if (!any) {
      g.fillStyle = "#444";
      g.textAlign = "center";
      g.textBaseline = "middle";
      g.fillText("no data in this window", MARGIN.left + plotW / 2, MARGIN.top + plotH / 2);
    }

    // legend: the value at the cursor, else the newest
    for (const line of this.opts.lines) {
      const node = this.legendValues.get(line.key);
      if (!node) continue;
      const ring = this.rings.get(line.key);
      let v = NaN;
      if (ring && ring.size) {
        v = this.cursor !== null ? ring.valueAt(this.cursor) : ring.v[ring.index(ring.size - 1)];
      }
      setText(node, fixed(v, this.opts.decimals ?? 1));
    }
  }
}
