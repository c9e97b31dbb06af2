// Reference editor: sine / step / constant with parameters, or waypoints dragged on a chart.
// Every edit asks the server for a preview (POST /api/reference/preview); the curve, the
// peaks and the warnings are shown, and Apply (PUT /api/reference) is enabled only for the
// reference whose preview is on screen.

import uPlot from "../core/uplot.js";
import { api, ApiError } from "../core/api.js";
import { h, fmt, toast, debounce } from "../core/ui.js";

const TYPES = {
  sine: [
    ["amplitude", "amplitude", "U", 0.2],
    ["frequency_hz", "frequency", "Hz", 0.5],
    ["offset", "offset", "U", 0],
    ["phase_rad", "phase", "rad", 0],
  ],
  step: [
    ["amplitude", "amplitude", "U", 0.1592],
    ["t0_s", "step time", "s", 0.5],
    ["initial", "initial", "U", 0],
    ["rise_s", "rise time", "s", 0.2],
  ],
  constant: [["value", "value", "U", 0]],
  waypoints: [["period_s", "period (0: hold last)", "s", 4]],
};
const UNITS = { position: "rad", force: "N·m" };
const HIT_PX = 9;

export class ReferenceEditor {
  constructor(root) {
    this.root = root;
    this.kind = "position";
    this.type = "sine";
    this.values = {};
    for (const [t, fields] of Object.entries(TYPES)) {
      this.values[t] = Object.fromEntries(fields.map(([k, , , v]) => [k, v]));
    }
    this.points = [[0, 0], [1, 0.3], [2, -0.2], [3, 0]];
    this.selected = -1;
    this.durationS = 5;
    this.preview = null;        // last preview response
    this.previewKey = null;     // JSON of the request it answers
    this.seq = 0;
    this.requestPreview = debounce(() => this.doPreview(), 250);
    this.build();
    this.requestPreview.flush();
  }

  unit() { return UNITS[this.kind]; }

  /** The reference object R of docs/api.md for the current editor state. */
  reference() {
    const v = this.values[this.type];
    if (this.type === "waypoints") {
      return { type: "waypoints", points: this.points.map(([t, y]) => [round(t), round(y)]), period_s: v.period_s };
    }
    return { type: this.type, ...v };
  }

  build() {
    const r = this.root;
    this.kindSel = h("select", { id: "ref-kind", "aria-label": "reference kind", onchange: (e) => { this.kind = e.target.value; this.touchedKind = true; this.renderFields(); this.changed(); } },
      h("option", { value: "position" }, "position [rad]"), h("option", { value: "force" }, "force [N·m]"));
    this.typeBtns = h("div", { class: "seg", role: "radiogroup", "aria-label": "waveform" },
      Object.keys(TYPES).map((t) => h("button", {
        type: "button", class: "seg-btn", dataset: { type: t }, role: "radio",
        onclick: () => { this.type = t; this.renderFields(); this.changed(); },
      }, t)));
    this.fields = h("div", { class: "ref-fields" });
    this.durInput = h("input", { type: "number", id: "ref-duration", min: "0.5", max: "120", step: "0.5", value: this.durationS,
      oninput: (e) => { const d = +e.target.value; if (d > 0) { this.durationS = d; this.changed(); } } });
    this.chartBox = h("div", { class: "ref-chart", tabindex: "0", "aria-label": "reference preview chart" });
    this.hint = h("div", { class: "hint" });
    this.peaks = h("dl", { class: "ref-peaks" });
    this.warnings = h("ul", { class: "ref-warnings", "aria-live": "polite" });
    this.error = h("div", { class: "field-error", id: "ref-error" });
    this.applyBtn = h("button", { type: "button", id: "ref-apply", class: "btn btn-primary", disabled: true,
      title: "Apply this reference (Ctrl+Enter)", onclick: () => this.apply() }, "Apply reference");
    r.append(
      h("div", { class: "row" }, h("label", {}, "kind ", this.kindSel), this.typeBtns),
      this.fields,
      this.chartBox, this.hint,
      h("div", { class: "row ref-foot" }, this.peaks),
      this.warnings, this.error,
      h("div", { class: "row" }, h("label", { class: "inline" }, "preview ", this.durInput, h("span", { class: "unit" }, "s")),
        h("span", { class: "grow" }), this.applyBtn),
    );
    r.addEventListener("keydown", (e) => {
      if (e.key === "Enter" && (e.ctrlKey || e.metaKey)) { e.preventDefault(); this.apply(); }
    });
    this.buildChart();
    this.renderFields();
  }

  renderFields() {
    for (const b of this.typeBtns.children) b.setAttribute("aria-checked", String(b.dataset.type === this.type));
    this.fields.replaceChildren();
    for (const [key, label, unit] of TYPES[this.type]) {
      const u = unit === "U" ? this.unit() : unit;
      const input = h("input", {
        type: "number", step: "any", id: `ref-${key}`, name: key, value: this.values[this.type][key],
        oninput: (e) => {
          const v = parseFloat(e.target.value);
          if (Number.isFinite(v)) { this.values[this.type][key] = v; this.changed(); }
        },
      });
      this.fields.append(h("label", { class: "field" }, h("span", { class: "field-label" }, label),
        input, h("span", { class: "unit" }, u), h("span", { class: "field-error", dataset: { field: key } })));
    }
    this.hint.textContent = this.type === "waypoints"
      ? "click: add point · drag: move · double-click or Delete: remove · arrows nudge · periodic: last value = first"
      : "";
    this.chartBox.classList.toggle("editable", this.type === "waypoints");
  }

  changed() {
    this.seq++;                      // an answer to an older edit's preview must not enable Apply
    this.applyBtn.disabled = true;
    this.fitPeriod();
    this.requestPreview();
    this.u.redraw(false);
  }

  /** A periodic waypoint reference must span its points: grow the period with them. */
  fitPeriod() {
    const v = this.values.waypoints;
    if (this.type !== "waypoints" || !(v.period_s > 0) || this.points.length < 2) return;
    // ... and end where it starts: the last value follows the first (or the first the last
    // while the last one is dragged)
    const pts = this.points;
    const last = pts.length - 1;
    if (this.drag && this.drag.i === last) pts[0][1] = pts[last][1];
    else pts[last][1] = pts[0][1];
    const span = this.points[this.points.length - 1][0] - this.points[0][0];
    if (span > v.period_s) {
      v.period_s = Math.ceil(span * 2 + 1) / 2;   // next half second beyond the last point
      const input = this.fields.querySelector("#ref-period_s");
      if (input) input.value = v.period_s;
      this.hint.textContent = `period grown to ${v.period_s} s to span the waypoints`;
    }
  }

  async doPreview() {
    const body = { kind: this.kind, reference: this.reference(), duration_s: this.previewDuration() };
    const key = JSON.stringify(body);
    const my = ++this.seq;
    this.clearErrors();
    try {
      const res = await api.previewReference(body.kind, body.reference, body.duration_s);
      if (my !== this.seq) return;      // a newer edit is on its way
      this.preview = res;
      this.previewKey = key;
      this.showPreview(res);
      this.applyBtn.disabled = false;
    } catch (err) {
      if (my !== this.seq) return;
      this.preview = null;
      this.previewKey = null;
      this.showErrors(err);
      this.applyBtn.disabled = true;
    }
  }

  previewDuration() {
    if (this.type === "waypoints") {
      const tMax = this.points.length ? this.points[this.points.length - 1][0] : 0;
      return Math.max(this.durationS, tMax * 1.1);
    }
    return this.durationS;
  }

  showPreview(res) {
    const u = this.unit();
    const vu = this.kind === "force" ? "N·m/s" : "rad/s";
    const au = this.kind === "force" ? "N·m/s²" : "rad/s²";
    this.peaks.replaceChildren(
      h("dt", {}, "peak velocity"), h("dd", { id: "ref-peak-velocity" }, `${fmt(res.peak_velocity)} ${vu}`),
      h("dt", {}, "peak acceleration"), h("dd", { id: "ref-peak-acceleration" }, `${fmt(res.peak_acceleration)} ${au}`),
      h("dt", {}, "peak torque"), h("dd", { id: "ref-peak-torque" }, `${fmt(res.peak_torque_Nm)} N·m`),
    );
    this.warnings.replaceChildren(...(res.warnings || []).map((w) => h("li", {}, w)));
    const t = Float64Array.from(res.t_s || []);
    const val = Float64Array.from((res.value || []).map((x) => (x == null ? NaN : x)));
    const vel = Float64Array.from((res.velocity || []).map((x) => (x == null ? NaN : x)));
    this.u.series[1].label = `value [${u}]`;
    this.u.setData([t, val, vel], false);
    this.fitScales();
  }

  fitScales() {
    const d = this.u.data;
    const t = d[0];
    let lo = Infinity, hi = -Infinity;
    for (const v of d[1]) { if (v < lo) lo = v; if (v > hi) hi = v; }
    if (this.type === "waypoints") for (const [, y] of this.points) { lo = Math.min(lo, y); hi = Math.max(hi, y); }
    if (!(lo <= hi)) { lo = -1; hi = 1; }
    const pad = Math.max((hi - lo) * 0.12, 0.05);
    let vlo = Infinity, vhi = -Infinity;
    for (const v of d[2]) { if (v < vlo) vlo = v; if (v > vhi) vhi = v; }
    if (!(vlo <= vhi)) { vlo = -1; vhi = 1; }
    const vpad = Math.max((vhi - vlo) * 0.1, 1e-3);
    const x1 = t.length ? t[t.length - 1] : this.durationS;
    this.u.batch(() => {
      this.u.setScale("x", { min: 0, max: x1 });
      // while a point is dragged the value axis stays put (the point would run away otherwise)
      if (this.drag == null) this.u.setScale("y", { min: lo - pad, max: hi + pad });
      this.u.setScale("v", { min: vlo - vpad, max: vhi + vpad });
    });
  }

  showErrors(err) {
    if (err instanceof ApiError) {
      let shown = false;
      for (const [field, msg] of Object.entries(err.fields)) {
        const el = this.fields.querySelector(`[data-field="${CSS.escape(field)}"]`);
        if (el) { el.textContent = msg; shown = true; }
      }
      this.error.textContent = shown ? "" : err.message;
    } else {
      this.error.textContent = String(err);
    }
  }

  clearErrors() {
    this.error.textContent = "";
    for (const el of this.fields.querySelectorAll(".field-error")) el.textContent = "";
  }

  async apply() {
    if (this.applyBtn.disabled) return;
    const body = { kind: this.kind, reference: this.reference(), duration_s: this.previewDuration() };
    if (JSON.stringify(body) !== this.previewKey) { this.requestPreview.flush(); return; }
    this.applyBtn.disabled = true;
    try {
      await api.putReference(this.kind, body.reference);
      toast(`${this.kind} reference applied (${this.type})`, "ok");
      this.root.dispatchEvent(new CustomEvent("applied", { detail: body }));
    } catch (err) {
      this.showErrors(err);
      toast(err.message, "error");
    } finally {
      this.applyBtn.disabled = false;
    }
  }

  // -- chart and waypoint editing ----------------------------------------------------------
  buildChart() {
    const opts = {
      width: 360, height: 170,
      legend: { show: false },
      cursor: { drag: { x: false, y: false }, points: { show: false }, x: false, y: false },
      scales: { x: { time: false, auto: false }, y: { auto: false }, v: { auto: false } },
      series: [
        {},
        { label: "value", stroke: "#ffb74d", width: 1.5 },
        { label: "velocity", stroke: "#607d8b", width: 1, dash: [4, 3], scale: "v" },
      ],
      axes: [
        { stroke: "#9aa4b2", grid: { stroke: "#2a313c" }, ticks: { stroke: "#2a313c" }, size: 24, font: "11px system-ui",
          values: (u, vals) => vals.map((v) => `${+v.toFixed(2)} s`) },
        { stroke: "#9aa4b2", grid: { stroke: "#2a313c" }, ticks: { stroke: "#2a313c" }, size: 52, font: "11px system-ui",
          values: (u, vals) => vals.map((v) => fmt(v, 3)) },
        { scale: "v", side: 1, stroke: "#607d8b", grid: { show: false }, size: 46, font: "11px system-ui",
          values: (u, vals) => vals.map((v) => fmt(v, 2)) },
      ],
      hooks: { draw: [(u) => this.drawPoints(u)] },
    };
    this.u = new uPlot(opts, [[], [], []], this.chartBox);
    new ResizeObserver(() => {
      const w = Math.floor(this.chartBox.getBoundingClientRect().width);
      if (w > 100 && w !== this.u.width) this.u.setSize({ width: w, height: 170 });
    }).observe(this.chartBox);
    const over = this.u.over;
    over.addEventListener("mousedown", (e) => this.onDown(e));
    window.addEventListener("mousemove", (e) => this.onMove(e));
    window.addEventListener("mouseup", (e) => this.onUp(e));
    over.addEventListener("dblclick", (e) => this.onDbl(e));
    over.addEventListener("contextmenu", (e) => {
      if (this.type !== "waypoints") return;
      const i = this.hit(e);
      if (i >= 0) { e.preventDefault(); this.remove(i); }
    });
    this.chartBox.addEventListener("keydown", (e) => this.onKey(e));
  }

  drawPoints(u) {
    if (this.type !== "waypoints") return;
    const ctx = u.ctx;
    const dpr = devicePixelRatio || 1;
    ctx.save();
    this.points.forEach(([t, y], i) => {
      const x = u.valToPos(t, "x", true);
      const yy = u.valToPos(y, "y", true);
      ctx.beginPath();
      ctx.arc(x, yy, (i === this.selected ? 6 : 4.5) * dpr, 0, 2 * Math.PI);
      ctx.fillStyle = i === this.selected ? "#ffffff" : "#ffb74d";
      ctx.strokeStyle = "#111";
      ctx.lineWidth = 1.5 * dpr;
      ctx.fill();
      ctx.stroke();
    });
    ctx.restore();
  }

  pos(e) {
    const r = this.u.over.getBoundingClientRect();
    return [e.clientX - r.left, e.clientY - r.top];
  }

  hit(e) {
    const [px, py] = this.pos(e);
    let best = -1, bestD = HIT_PX;
    this.points.forEach(([t, y], i) => {
      const d = Math.hypot(this.u.valToPos(t, "x") - px, this.u.valToPos(y, "y") - py);
      if (d < bestD) { bestD = d; best = i; }
    });
    return best;
  }

  onDown(e) {
    if (this.type !== "waypoints" || e.button !== 0) return;
    this.chartBox.focus();
    const i = this.hit(e);
    if (i >= 0) {
      this.selected = i;
      this.drag = { i, moved: false };
    } else {
      this.drag = null;
      this.pendingAdd = this.pos(e);
    }
    e.preventDefault();
    this.u.redraw(false);
  }

  onMove(e) {
    if (!this.drag) return;
    const [px, py] = this.pos(e);
    const i = this.drag.i;
    let t = Math.max(0, this.u.posToVal(px, "x"));
    const y = this.u.posToVal(py, "y");
    // keep times strictly increasing: clamp between the neighbours
    const prev = this.points[i - 1];
    const next = this.points[i + 1];
    const gap = 0.01;
    if (prev) t = Math.max(t, prev[0] + gap);
    if (next) t = Math.min(t, next[0] - gap);
    if (i === 0) t = 0 > t ? 0 : t;
    this.points[i] = [round(t), round(y)];
    this.drag.moved = true;
    this.u.redraw(false);
    this.changed();
  }

  onUp(e) {
    if (this.drag) {
      this.drag = null;
      this.fitScales();
      return;
    }
    if (this.pendingAdd && this.type === "waypoints") {
      const [px, py] = this.pendingAdd;
      this.pendingAdd = null;
      const [qx, qy] = this.pos(e);
      if (Math.hypot(qx - px, qy - py) > 4) return;
      this.add(this.u.posToVal(px, "x"), this.u.posToVal(py, "y"));
    }
  }

  onDbl(e) {
    if (this.type !== "waypoints") return;
    const i = this.hit(e);
    if (i >= 0) this.remove(i);
  }

  onKey(e) {
    if (this.type !== "waypoints" || this.selected < 0) return;
    const i = this.selected;
    const p = this.points[i];
    const [t0, t1] = this.u.scales.x.min != null ? [this.u.scales.x.min, this.u.scales.x.max] : [0, 1];
    const [y0, y1] = [this.u.scales.y.min, this.u.scales.y.max];
    const dt = (t1 - t0) / 100, dy = (y1 - y0) / 100;
    let handled = true;
    if (e.key === "Delete" || e.key === "Backspace") this.remove(i);
    else if (e.key === "ArrowUp") p[1] = round(p[1] + dy);
    else if (e.key === "ArrowDown") p[1] = round(p[1] - dy);
    else if (e.key === "ArrowLeft") p[0] = round(Math.max(this.points[i - 1] ? this.points[i - 1][0] + 0.01 : 0, p[0] - dt));
    else if (e.key === "ArrowRight") p[0] = round(this.points[i + 1] ? Math.min(this.points[i + 1][0] - 0.01, p[0] + dt) : p[0] + dt);
    else if (e.key === "Tab" && !e.shiftKey && i < this.points.length - 1) this.selected++;
    else if (e.key === "Tab" && e.shiftKey && i > 0) this.selected--;
    else handled = false;
    if (handled) { e.preventDefault(); this.changed(); }
  }

  add(t, y) {
    t = Math.max(0, t);
    if (this.points.some(([pt]) => Math.abs(pt - t) < 0.01)) return;
    this.points.push([round(t), round(y)]);
    this.points.sort((a, b) => a[0] - b[0]);
    this.selected = this.points.findIndex(([pt]) => pt === round(t));
    this.changed();
  }

  remove(i) {
    if (this.points.length <= 2) { toast("a waypoint reference needs at least two points", "info"); return; }
    this.points.splice(i, 1);
    this.selected = Math.min(i, this.points.length - 1);
    this.changed();
  }

  /** Set the editor from outside (tests, presets): kind, type and parameter values. */
  set(kind, ref) {
    this.kind = kind;
    this.kindSel.value = kind;
    this.type = ref.type;
    if (ref.type === "waypoints") {
      this.points = ref.points.map((p) => [p[0], p[1]]);
      this.values.waypoints.period_s = ref.period_s ?? 0;
    } else {
      Object.assign(this.values[ref.type], Object.fromEntries(Object.entries(ref).filter(([k]) => k !== "type")));
    }
    this.renderFields();
    this.changed();
  }

  setKindFromMode(mode) {
    if ((mode === "position" || mode === "force") && mode !== this.kind && !this.touchedKind) {
      this.kind = mode;
      this.kindSel.value = mode;
      this.renderFields();
      this.changed();
    }
  }
}

function round(x) {
  return Math.round(x * 1e4) / 1e4;
}
