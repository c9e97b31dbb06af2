// Live plots: one uPlot per panel, fed from a BucketRing, redrawn on requestAnimationFrame.
//
// Every signal is drawn as its bucket minimum and maximum (two thin lines with the band
// between them filled), so chattering inside a bucket stays visible at any zoom.
// Drag on a plot to zoom in time (all plots follow and the view freezes); double-click to
// return to the live window.  Space/P pauses.

import uPlot from "../core/uplot.js";
import { h, fmt } from "../core/ui.js";

/** Plot definitions: title and the signals drawn in each, by name: the server's signals
 * (GET /api/signals, and the stream's own, core/protocol.js) or BROWSER_SIGNALS.  Units,
 * hence axes (first unit left, others right), come from the signal catalogue. */
export const PLOTS = [
  {
    id: "position", title: "Link position vs reference",
    sigs: [
      { name: "q_true_rad", label: "q (true)", color: "#4fc3f7" },
      { name: "q_rad", label: "q (measured)", color: "#9575cd", show: false },
      { name: "q_des_rad", label: "q_des", color: "#ffb74d", dash: [6, 3] },
    ],
  },
  {
    id: "error", title: "Tracking error",
    sigs: [
      { name: "e_q_rad", label: "e_q = q_des − q", color: "#e57373" },
      { name: "e_tau_s_Nm", label: "e_τs = τs,des − τs", color: "#81c784", show: false },
    ],
  },
  {
    id: "motor", title: "Motor torque (link side)",
    sigs: [
      { name: "tau_m_applied_Nm", label: "τm applied", color: "#ba68c8" },
      { name: "tau_m_Nm", label: "τm commanded", color: "#90a4ae", show: false },
    ],
  },
  {
    id: "spring", title: "Spring torque vs reference",
    sigs: [
      { name: "tau_s_Nm", label: "τs (measured)", color: "#4db6ac" },
      { name: "tau_s_true_Nm", label: "τs (true)", color: "#aed581", show: false },
      { name: "tau_s_des_Nm", label: "τs,des", color: "#ffb74d", dash: [6, 3] },
    ],
  },
  {
    id: "dob", title: "Disturbance estimates",
    sigs: [
      { name: "d2_hat_rad_s2", label: "d̂2", color: "#f06292" },
      { name: "d4_hat_rad_s2", label: "d̂4", color: "#7986cb" },
      { name: "d_force_hat_rad_s2", label: "d̂F", color: "#dce775", show: false },
    ],
  },
  {
    id: "timing", title: "Loop timing", min0: true,
    sigs: [
      { name: "lateness_us", label: "lateness", color: "#ff8a65" },
      { name: "compute_us", label: "compute", color: "#4dd0e1" },
    ],
  },
];

/** Signals computed in the browser (deriveSignals): a streamed signal in `fromUnit`, scaled. */
export const BROWSER_SIGNALS = {
  lateness_us: { from: "lateness_ns", fromUnit: "ns", factor: 1e-3, unit: "µs" },
  compute_us: { from: "compute_ns", fromUnit: "ns", factor: 1e-3, unit: "µs" },
};

/** Where the frame carries the simulator's truth (finite), the error plot shows the true error. */
export const PREFER_TRUTH = { e_q_rad: "e_q_true_rad", e_tau_s_Nm: "e_tau_s_true_Nm" };

/**
 * What the plots need, given the signal catalogue (core/protocol.js signalCatalogue of
 * GET /api/signals): `stream` the names to subscribe to, `ring` the names the plots read,
 * `info` name -> {name, unit, doc} for each of those, `missing` plotted names the server
 * does not have (left out of the plots).
 */
export function plotSignals(catalogue) {
  const info = new Map();
  const stream = new Set();
  const missing = [];
  for (const name of new Set(PLOTS.flatMap((p) => p.sigs.map((s) => s.name)))) {
    const b = BROWSER_SIGNALS[name];
    const src = catalogue.get(b ? b.from : name);
    if (!src || (b && src.unit !== b.fromUnit)) { missing.push(name); continue; }
    info.set(name, b ? { name, unit: b.unit, doc: `${src.doc} (${src.name} × ${b.factor})` } : src);
    stream.add(src.name);
    const truth = PREFER_TRUTH[name];
    if (truth && catalogue.has(truth)) stream.add(truth);
  }
  return { stream: [...stream], ring: [...info.keys()], info, missing };
}

/** Add derived signals to a decoded frame (in place): the true tracking errors and timing in µs. */
export function deriveSignals(frame) {
  const B = frame.buckets;
  // tracking errors: computed by the server per record before the bucket's min/max, so
  // within-bucket extremes are exact; the true error where the simulator gives it
  for (const [name, truth] of Object.entries(PREFER_TRUTH)) {
    const s = frame.index[truth];
    if (s !== undefined && B > 0 && Number.isFinite(frame.min[s][B - 1])) frame.index[name] = s;
  }
  for (const [name, d] of Object.entries(BROWSER_SIGNALS)) {
    const s = frame.index[d.from];
    if (s === undefined) continue;
    const lo = new Float32Array(B);
    const hi = new Float32Array(B);
    for (let b = 0; b < B; b++) { lo[b] = frame.min[s][b] * d.factor; hi[b] = frame.max[s][b] * d.factor; }
    frame.index[name] = frame.min.length;
    frame.min.push(lo);
    frame.max.push(hi);
  }
  return frame;
}

function hexA(color, alpha) {
  const a = Math.round(alpha * 255).toString(16).padStart(2, "0");
  return color + a;
}

/** Finite [min, max] over arr[i0, i1) or null. */
function finiteRange(arr, i0, i1, acc) {
  let lo = acc ? acc[0] : Infinity;
  let hi = acc ? acc[1] : -Infinity;
  for (let i = i0; i < i1; i++) {
    const v = arr[i];
    if (v < lo) lo = v;   // NaN compares false both ways: skipped
    if (v > hi) hi = v;
  }
  return [lo, hi];
}

function lowerBound(t, x, i0, i1) {
  while (i0 < i1) {
    const m = (i0 + i1) >> 1;
    if (t[m] < x) i0 = m + 1; else i1 = m;
  }
  return i0;
}

/** The uPlot scale of a unit. */
const scaleOf = (unit) => `u:${unit}`;

class Plot {
  /** @param {Map<string, {unit: string, doc: string}>} info the signals' units and meanings */
  constructor(def, container, owner, info) {
    this.def = def;
    this.owner = owner;
    // one axis per unit, in order of appearance: the first left, the others right
    const sigs = def.sigs.map((s) => ({ ...s, unit: info.get(s.name).unit, doc: info.get(s.name).doc }));
    this.axes = [...new Set(sigs.map((s) => s.unit))].map((unit, i) => ({
      scale: scaleOf(unit), unit: unit || "1", side: i === 0 ? 3 : 1, min0: !!def.min0,
    }));
    this.root = h("section", { class: "plot", id: `plot-${def.id}`, "aria-label": def.title });
    this.legend = h("div", { class: "plot-legend" });
    this.readout = h("span", { class: "plot-readout" });
    const units = this.axes.map((a) => a.unit).join(", ");
    this.root.append(
      h("header", { class: "plot-head" }, h("h3", {}, def.title, h("span", { class: "unit" }, ` [${units}]`)),
        this.legend, this.readout),
    );
    this.body = h("div", { class: "plot-body" });
    this.root.append(this.body);
    container.append(this.root);

    // series: [x, (sig min, sig max)...]
    const series = [{ label: "t", value: (u, v) => (v == null ? "–" : `${v.toFixed(3)} s`) }];
    const bands = [];
    this.groups = [];
    sigs.forEach((s) => {
      const show = s.show !== false;
      const base = { scale: scaleOf(s.unit), stroke: s.color, width: 1, show, points: { show: false }, dash: s.dash, spanGaps: false };
      const iMin = series.length;
      series.push({ ...base, label: `${s.label} min` });
      series.push({ ...base, label: `${s.label} max` });
      bands.push({ series: [iMin + 1, iMin], fill: hexA(s.color, 0.28) });
      this.groups.push({ sig: s, iMin, iMax: iMin + 1, show });
    });
    const axes = [
      { stroke: "#9aa4b2", grid: { stroke: "#2a313c", width: 1 }, ticks: { stroke: "#2a313c" }, size: 26,
        values: (u, vals) => vals.map((v) => `${+v.toFixed(3)}`), font: "11px system-ui" },
    ];
    this.axes.forEach((a) => {
      axes.push({
        scale: a.scale, side: a.side === 1 ? 1 : 3, stroke: "#9aa4b2", font: "11px system-ui", size: 58,
        grid: { show: a.side !== 1, stroke: "#2a313c", width: 1 }, ticks: { stroke: "#2a313c" },
        values: (u, vals) => vals.map((v) => fmt(v, 3)),
        label: a.unit, labelSize: 14, labelFont: "11px system-ui",
      });
    });
    const scales = { x: { time: false, auto: false } };
    this.axes.forEach((a) => { scales[a.scale] = { auto: false }; });
    this.empty = [new Float64Array(0), ...series.slice(1).map(() => new Float32Array(0))];
    const opts = {
      width: 400, height: 160,
      series, bands, axes, scales,
      legend: { show: false },
      cursor: {
        sync: { key: "sealab-live", setSeries: false },
        drag: { x: true, y: false, setScale: false },
        bind: { dblclick: () => null }, // our own double-click (back to live)
        points: { show: false },
      },
      hooks: {
        setSelect: [(u) => this.onSelect(u)],
        setCursor: [(u) => this.onCursor(u)],
      },
    };
    this.u = new uPlot(opts, this.empty, this.body);
    this.u.over.addEventListener("dblclick", () => owner.resetZoom());
    this.buildLegend();
    this.ro = new ResizeObserver(() => this.resize());
    this.ro.observe(this.body);
    this.data = this.empty;
    this.lastT = NaN;     // newest time drawn (tests read it to see the plots advance)
    this.points = 0;      // buckets drawn in the last redraw
  }

  buildLegend() {
    this.legendItems = this.groups.map((g) => {
      const item = h("button", {
        class: `legend-item${g.show ? "" : " off"}`, type: "button",
        title: `${g.sig.name}: ${g.sig.doc} [${g.sig.unit || "1"}] (click to show/hide)`,
        onclick: () => {
          g.show = !g.show;
          item.classList.toggle("off", !g.show);
          this.u.batch(() => {
            this.u.setSeries(g.iMin, { show: g.show });
            this.u.setSeries(g.iMax, { show: g.show });
          });
          this.owner.dirty = true;
        },
      }, h("i", { style: `background:${g.sig.color}` }), g.sig.label);
      this.legend.append(item);
      return item;
    });
  }

  resize() {
    const r = this.body.getBoundingClientRect();
    const w = Math.max(200, Math.floor(r.width));
    const hgt = Math.max(80, Math.floor(r.height));
    if (w !== this.u.width || hgt !== this.u.height) {
      this.u.setSize({ width: w, height: hgt });
      this.owner.dirty = true;
    }
  }

  onSelect(u) {
    const sel = u.select;
    if (sel.width > 4) {
      const x0 = u.posToVal(sel.left, "x");
      const x1 = u.posToVal(sel.left + sel.width, "x");
      this.owner.zoomTo(x0, x1);
    }
    u.setSelect({ left: 0, top: 0, width: 0, height: 0 }, false);
  }

  onCursor(u) {
    const i = u.cursor.idx;
    if (i == null || !this.data[0].length) { this.readout.textContent = ""; return; }
    const t = this.data[0][i];
    const parts = [`t ${t.toFixed(3)} s`];
    for (const g of this.groups) {
      if (!g.show) continue;
      const lo = this.data[g.iMin][i];
      const hi = this.data[g.iMax][i];
      parts.push(lo === hi ? `${g.sig.label} ${fmt(lo, 4)}` : `${g.sig.label} ${fmt(lo, 4)}…${fmt(hi, 4)}`);
    }
    this.readout.textContent = parts.join("  ");
  }

  /** Point the plot at arrays (views or snapshot copies) and set the scales for [x0, x1]. */
  draw(data, x0, x1) {
    this.data = data;
    const t = data[0];
    const i0 = Math.max(0, lowerBound(t, x0, 0, t.length) - 1);
    const i1 = Math.min(t.length, lowerBound(t, x1, i0, t.length) + 1);
    const ranges = {};
    for (const g of this.groups) {
      if (!g.show) continue;
      const sc = scaleOf(g.sig.unit);
      ranges[sc] = finiteRange(data[g.iMin], i0, i1, ranges[sc]);
      ranges[sc] = finiteRange(data[g.iMax], i0, i1, ranges[sc]);
    }
    const u = this.u;
    u.batch(() => {
      u.setData(data, false);
      u.setScale("x", { min: x0, max: x1 });
      for (const a of this.axes) {
        let [lo, hi] = ranges[a.scale] || [Infinity, -Infinity];
        if (!(lo <= hi)) { lo = -1; hi = 1; }
        if (a.min0) lo = Math.min(0, lo);
        let pad = (hi - lo) * 0.06;
        if (pad < 1e-9) pad = Math.max(Math.abs(hi) * 0.05, 1e-6);
        u.setScale(a.scale, { min: lo - pad, max: hi + pad });
      }
    });
    this.points = i1 - i0;
    this.lastT = t.length ? t[t.length - 1] : NaN;
  }
}

/** All live plots, their shared time window, pause/zoom state and the redraw loop. */
export class PlotPanel {
  /**
   * @param {HTMLElement} container
   * @param {import("../core/ring.js").BucketRing} ring
   * @param {object} opts
   * @param {Map<string, object>} opts.signals name -> {unit, doc} (plotSignals().info); plotted
   *   signals not in it are left out, and so are plots left with none
   * @param {string[] | null} opts.only plot ids to show (all if null)
   */
  constructor(container, ring, { signals, only = null } = {}) {
    this.ring = ring;
    this.windowS = 10;
    this.paused = false;   // user pause
    this.zoom = null;      // {x0, x1} while zoomed (implies a frozen snapshot)
    this.snapshot = null;  // frozen data per plot while paused or zoomed
    this.dirty = true;
    this.drawnVersion = -1;
    const defs = (only ? PLOTS.filter((d) => only.includes(d.id)) : PLOTS)
      .map((d) => ({ ...d, sigs: d.sigs.filter((s) => signals.has(s.name)) }))
      .filter((d) => d.sigs.length > 0);
    this.plots = defs.map((d) => new Plot(d, container, this, signals));
    this.byId = Object.fromEntries(this.plots.map((p) => [p.def.id, p]));
    // performance figures (read by the panel's status line, the tests and server/bench/panel.py)
    this.metrics = { fps: 0, drawMs: [], paintLatencyMs: [], redraws: 0, rafs: 0, redrawTimes: [], painted: [] };
    this.pendingArrival = null;   // arrival time (performance.now) of the oldest undrawn frame
    this.newestSeq = -1;          // seq of the last record of the newest frame received
    this.onStateChange = () => {};
    this._rafTimes = [];
    this.loop = this.loop.bind(this);
    requestAnimationFrame(this.loop);
  }

  noteFrame(arrival, seq) {
    if (this.pendingArrival === null) this.pendingArrival = arrival;
    this.newestSeq = seq;
    this.newestArrival = arrival;
  }

  setWindow(s) {
    this.windowS = s;
    this.dirty = true;
  }

  setPaused(p) {
    this.paused = p;
    if (p) this.freeze();
    else if (!this.zoom) this.snapshot = null;
    this.dirty = true;
    this.onStateChange();
  }

  zoomTo(x0, x1) {
    if (!(x1 > x0)) return;
    this.freeze();
    this.zoom = { x0, x1 };
    this.dirty = true;
    this.onStateChange();
  }

  resetZoom() {
    this.zoom = null;
    if (!this.paused) this.snapshot = null;
    this.dirty = true;
    this.onStateChange();
  }

  get live() {
    return !this.paused && !this.zoom;
  }

  /** Copy the current ring content so the ring may keep filling underneath. */
  freeze() {
    if (this.snapshot) return;
    this.snapshot = this.plots.map((p) => this.viewFor(p, true));
  }

  /** Arrays for one plot: the newest buckets covering the window (+1 to the left). */
  viewFor(plot, copy = false) {
    const ring = this.ring;
    const n = copy ? ring.length : Math.min(ring.length, ring.countSince(ring.lastTime() - this.windowS) + 1);
    const { from, to } = ring.span(n);
    const out = [copy ? ring.t.slice(from, to) : ring.t.subarray(from, to)];
    for (const g of plot.groups) {
      const lo = ring.min[g.sig.name];
      const hi = ring.max[g.sig.name];
      out.push(copy ? lo.slice(from, to) : lo.subarray(from, to));
      out.push(copy ? hi.slice(from, to) : hi.subarray(from, to));
    }
    return out;
  }

  redraw() {
    const t0 = performance.now();
    const ring = this.ring;
    if (this.snapshot) {
      this.plots.forEach((p, k) => {
        const d = this.snapshot[k];
        const tEnd = d[0].length ? d[0][d[0].length - 1] : 0;
        const [x0, x1] = this.zoom ? [this.zoom.x0, this.zoom.x1] : [tEnd - this.windowS, tEnd];
        p.draw(d, x0, x1);
      });
    } else {
      const tEnd = ring.length ? ring.lastTime() : this.windowS;
      for (const p of this.plots) p.draw(this.viewFor(p), tEnd - this.windowS, tEnd);
    }
    this.drawnVersion = ring.version;
    this.dirty = false;
    const seq = this.live ? this.newestSeq : -1;
    const seqArrival = this.newestArrival;
    // uPlot commits in a microtask queued by setData: ours, queued after, runs once all drew
    queueMicrotask(() => {
      const t1 = performance.now();
      const m = this.metrics;
      m.redraws++;
      push(m.drawMs, t1 - t0);
      push(m.redrawTimes, t1, 240);
      if (seq >= 0 && this.pendingArrival !== null) {
        push(m.paintLatencyMs, t1 - this.pendingArrival);
        // [record seq, epoch ms its frame arrived, epoch ms its plots were drawn] (bench)
        push(m.painted, [seq, performance.timeOrigin + seqArrival, performance.timeOrigin + t1], 4000);
      }
      this.pendingArrival = null;
    });
  }

  loop(ts) {
    const m = this.metrics;
    m.rafs++;
    const rt = this._rafTimes;
    rt.push(ts);
    while (rt.length && ts - rt[0] > 1000) rt.shift();
    m.fps = rt.length > 1 ? (1000 * (rt.length - 1)) / (rt[rt.length - 1] - rt[0]) : 0;
    if (this.dirty || (this.live && this.ring.version !== this.drawnVersion)) this.redraw();
    requestAnimationFrame(this.loop);
  }

  /** Summary for tests and the benchmark. */
  summary() {
    const q = (a, p) => {
      if (!a.length) return null;
      const s = a.slice().sort((x, y) => x - y);
      return s[Math.min(s.length - 1, Math.floor(p * s.length))];
    };
    const m = this.metrics;
    const rt = m.redrawTimes.filter((t) => t > performance.now() - 2000);
    const redrawFps = rt.length > 1 ? (1000 * (rt.length - 1)) / (rt[rt.length - 1] - rt[0]) : 0;
    return {
      fps: m.fps, redraw_fps: redrawFps, rafs: m.rafs, redraws: m.redraws, n_plots: this.plots.length,
      draw_ms_p50: q(m.drawMs, 0.5), draw_ms_p95: q(m.drawMs, 0.95),
      paint_latency_ms_p50: q(m.paintLatencyMs, 0.5), paint_latency_ms_p95: q(m.paintLatencyMs, 0.95),
      window_s: this.windowS, live: this.live,
      plots: Object.fromEntries(this.plots.map((p) => [p.def.id, { lastT: p.lastT, points: p.points }])),
    };
  }
}

function push(arr, v, n = 600) {
  arr.push(v);
  if (arr.length > n) arr.splice(0, arr.length - n);
}
