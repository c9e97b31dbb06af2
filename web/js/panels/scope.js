// The oscilloscope (docs/scope.md): a view of the server's whole ring (32 s) at full 2 kHz
// resolution, fetched on demand (GET /api/scope/range: min/max per pixel bucket, every sample
// once zoomed in); pause freezes the view only.  Triggered captures (armed on the server,
// exact to the tick), two cursors with the server's statistics between them, the spectrum,
// XY views and ghost traces.  Keys (outside text fields): see KEYS.

import uPlot from "../core/uplot.js";
import { $, fmt, h, toast } from "../core/ui.js";

// scope-data.js (REST calls, pure helpers) and scope-views.js (spectrum, XY) are given by
// main.js (panels import core only): deps.data, deps.views.
let nearest, rmsDifference, cursorStep, rangeFromJson, XY_PRESETS;

/** The keyboard shortcuts, listed in the panel (outside text fields and lists). */
export const KEYS = [
  ["S", "pause / resume the view (the ring keeps filling)"],
  ["L", "back to live (or double-click the plot)"],
  ["A / B", "place cursor A / B at the mouse (else in the view) and make it the active one; drag them too"],
  ["N", "switch the active cursor (A ↔ B; places it if it is not yet)"],
  ["← →", "move the active cursor by one sample (Shift: 10 samples, or 10 pixels' worth when zoomed out); without cursors: scroll a quarter window (Shift: a whole one)"],
  [", .", "scroll back / forward a quarter window (< >: a whole window)"],
  ["+ −", "zoom in / out in time"],
  ["C", "clear the cursors"],
  ["T", "arm the trigger"],
  ["F", "spectrum of the cursor window (or the view)"],
  ["G", "ghost: freeze the view as reference (Shift+G clears)"],
  ["X", "next XY view"],
  ["Tab", "every control, the plot and the cursors in turn; Enter / Space press the focused button"],
];

const DEFAULT_SIGNALS = ["q_true_rad", "q_des_rad", "tau_m_applied_Nm"];
const COLORS = ["#4fc3f7", "#ffb74d", "#ba68c8", "#81c784", "#e57373", "#4db6ac", "#f06292", "#dce775"];
const WINDOWS_S = [0.05, 0.2, 1, 2, 5, 10, 30];
const LIVE_PERIOD_MS = 125;
const LONG_POLL_S = 1;       // the trigger's status: one long poll always outstanding, answered at once when
                             // anything changes (a capture taken: with its view), else after this
const POLL_RETRY_MS = 200;   // after an error, or a status answered at once without a change
const XY_SETTLE_MS = 150;
const RING_S = 32;
const HIDDEN_KEY = "sealab.scope.hidden";   // "Hide" remembered (?scope=0 / ?scope=1 decide for one page)

/** A y range around [lo, hi] with 6 % margins (a flat signal gets ±5 % of its value, or ±1). */
function padRange(u, lo, hi) {
  if (!(hi > lo)) {
    const a = Number.isFinite(lo) && lo !== 0 ? Math.abs(lo) * 0.05 : 1;
    return Number.isFinite(lo) ? [lo - a, lo + a] : [-1, 1];
  }
  const p = (hi - lo) * 0.06;
  return [lo - p, hi + p];
}

function typing(el) {
  return el && (el.isContentEditable || ["INPUT", "TEXTAREA", "SELECT"].includes(el.tagName)) && el.type !== "checkbox";
}

export class ScopePanel {
  /**
   * @param {HTMLElement} root the card to fill
   * @param {object} deps {request: api.raw, headers: session.headers, withQuery: session.withQuery,
   *   data: the module scope-data.js, views: the module scope-views.js}
   */
  constructor(root, deps) {
    this.root = root;
    ({ nearest, rmsDifference, cursorStep, rangeFromJson } = deps.data);
    ({ XY_PRESETS } = deps.views);
    this.views = deps.views;
    this.api = new deps.data.ScopeApi(deps.request, deps.headers);
    this.withQuery = deps.withQuery;
    this.rate = 2000;
    this.signals = [];           // shown signal names
    this.catalogue = new Map();  // name -> {unit, doc}
    this.source = "ring";
    this.live = true;
    this.windowS = 2;
    this.view = null;            // {x0, x1} in t_s while not live
    this.data = null;            // the last decoded range
    this.meta = null;
    this.cursors = { a: null, b: null };   // t_s of each, snapped to samples
    this.activeCursor = "a";     // the one the arrow keys move
    this.cursorValues = {};      // "source|signals|seq" -> {name: value}: the last sample read at a cursor
    this.stats = null;
    this.ghost = null;           // {t, values: {name: Float64Array}, anchor, label}
    this.alignAt = "trigger";
    this.xyMode = "window";
    this.hoverT = null;
    this.inflight = null;
    this.fetches = 0;            // range answers drawn (tests)
    // for sealab bench scope: redraws, and when a new capture was seen in the status, its
    // first view answered and drawn (wall-clock ms, performance.timeOrigin + performance.now();
    // drawn: in the frame after its redraw; answered: the status's own answer when the view
    // came with it)
    this.metrics = { redraws: 0, shown: [] };
    this.lastCaptureName = null; // the newest capture the status named (shown when it was new)
    this.lastSavedName = null;   // the newest capture seen saved (its ↓ link in the list)
    this.statusRevision = null;  // the status's revision the long poll has (null: none asked yet)
    this.build();
    this.init();
  }

  // -- layout ---------------------------------------------------------------------------------
  build() {
    const r = this.root;
    const opt = (v, label) => h("option", { value: v }, label);
    this.sigBox = h("div", { class: "scope-sigs", id: "scope-signals" });
    this.addSel = h("select", { "aria-label": "add a signal", id: "scope-add" }, opt("", "+ signal…"));
    this.addSel.addEventListener("change", () => { if (this.addSel.value) this.toggleSignal(this.addSel.value, true); this.addSel.value = ""; });
    this.winSel = h("select", { "aria-label": "scope window", id: "scope-window" },
      ...WINDOWS_S.map((s) => opt(String(s), s < 1 ? `${s * 1000} ms` : `${s} s`)));
    this.winSel.value = String(this.windowS);
    this.winSel.addEventListener("change", () => this.setWindow(+this.winSel.value));
    this.pauseBtn = h("button", { type: "button", class: "btn", id: "scope-pause", "aria-pressed": "false", title: "S", onclick: () => this.togglePause() }, "❚❚ Pause");
    this.liveBtn = h("button", { type: "button", class: "btn", id: "scope-live", title: "L", onclick: () => this.goLive() }, "Live");
    const pan = (f, label, title) => h("button", { type: "button", class: "btn btn-small", title, onclick: () => this.pan(f) }, label);
    this.badge = h("span", { class: "badge", id: "scope-state" }, "live");
    this.readout = h("div", { class: "scope-readout", id: "scope-readout" }, "hover the plot for exact values");

    // trigger
    this.trigSrc = h("select", { "aria-label": "trigger signal", id: "scope-trig-source" });
    this.trigCond = h("select", { "aria-label": "trigger condition", id: "scope-trig-cond" },
      ...["rising", "falling", "either", "setpoint", "mode", "fault"].map((c) => opt(c, c)));
    this.trigCond.value = "setpoint";
    const num = (id, label, value, attrs = {}) => h("label", { class: "inline" }, label,
      h("input", { type: "number", id, value, step: "any", "aria-label": label, ...attrs }));
    this.trigMode = h("select", { "aria-label": "trigger mode", id: "scope-trig-mode" }, opt("single", "single"), opt("normal", "normal"), opt("auto", "auto"));
    this.armBtn = h("button", { type: "button", class: "btn btn-primary", id: "scope-arm", title: "T", onclick: () => this.arm() }, "Arm");
    this.disarmBtn = h("button", { type: "button", class: "btn", id: "scope-disarm", onclick: () => this.disarm() }, "Disarm");
    this.trigState = h("span", { class: "badge", id: "scope-trig-state" }, "idle");

    this.plotBody = h("div", { class: "scope-plot-body", id: "scope-plot", tabindex: "0", role: "group",
      "aria-label": "scope plot: A / B place cursors, arrows move the active one, + − zoom, , . scroll (Keys)" });
    this.statsBox = h("div", { class: "scope-stats", id: "scope-stats" }, h("p", { class: "hint" }, "A / B: place two cursors (keys A and B at the mouse, or the buttons) for Δt and the statistics between them."));
    this.cursorReadout = h("div", { class: "scope-readout scope-cursor-readout", id: "scope-cursor-readout", "aria-live": "polite" },
      "no cursors: A / B place them, ← → move the active one, N switches");
    this.capBody = h("tbody", { id: "scope-captures" });
    this.recSel = h("select", { "aria-label": "a recording", id: "scope-recording" }, opt("", "recording…"));
    this.ghostInfo = h("div", { class: "scope-readout", id: "scope-ghost" }, "no ghost");
    this.alignSel = h("select", { "aria-label": "ghost alignment", id: "scope-align" }, opt("trigger", "align at trigger"), opt("start", "align at start"));
    this.alignSel.addEventListener("change", () => { this.alignAt = this.alignSel.value; this.redraw(); });
    this.specSel = h("select", { "aria-label": "spectrum signal", id: "scope-spec-signal" });
    this.xySel = h("select", { "aria-label": "XY view", id: "scope-xy-preset" },
      ...Object.entries(XY_PRESETS).map(([k, p]) => opt(k, p.label)));
    this.xyModeSel = h("select", { "aria-label": "XY data", id: "scope-xy-mode" }, opt("window", "current window"), opt("accumulate", "accumulated"));
    this.xySel.addEventListener("change", () => { this.xy.preset = this.xySel.value; this.xy.set(new Float64Array(0), new Float64Array(0)); this.updateXY(true); });
    this.xyModeSel.addEventListener("change", () => { this.xyMode = this.xyModeSel.value; this.xy.set(new Float64Array(0), new Float64Array(0)); this.xySeq = null; this.updateXY(true); });

    const cursorBtn = (k) => h("button", { type: "button", class: "btn btn-small", id: `scope-cursor-${k}`, title: `${k.toUpperCase()}: place; N: switch`,
      "aria-pressed": String(k === this.activeCursor), onclick: () => this.placeCursor(k) }, k.toUpperCase());
    this.cursorBtns = { a: cursorBtn("a"), b: cursorBtn("b") };
    const keys = h("details", { class: "shortcuts scope-keys", id: "scope-keys" }, h("summary", {}, "Keys"),
      h("dl", {}, ...KEYS.flatMap(([k, d]) => [h("dt", {}, k), h("dd", {}, d)])));
    this.toggleBtn = h("button", { type: "button", class: "btn btn-small", id: "scope-toggle", "aria-pressed": "true",
      "aria-controls": "scope-body", onclick: () => this.setHidden(!this.hidden) }, "Hide");
    this.hiddenMsg = h("p", { class: "hint", id: "scope-hidden-msg", hidden: true },
      "Scope hidden: it asks the server nothing and draws nothing (live, it fetches the ring 8 times a second). "
      + "Show brings it back, live.");
    this.body = h("div", { id: "scope-body" });
    r.replaceChildren(
      h("h2", { id: "scope-title" }, "Scope ", h("span", { class: "hint" }, "the server's ring at 2 kHz, triggers, cursors · GET /api/scope"),
        h("span", { class: "spacer" }), this.toggleBtn),
      this.hiddenMsg, this.body);
    this.body.append(
      h("div", { class: "toolbar scope-bar", role: "toolbar", "aria-label": "scope view" },
        this.sigBox, this.addSel, h("span", { class: "spacer" }),
        h("label", {}, "window", this.winSel), this.pauseBtn, this.liveBtn,
        h("span", { class: "scope-nav" }, pan(-0.5, "◀", "scroll back (, or <)"), pan(0.5, "▶", "scroll forward (. or >)"),
          h("button", { type: "button", class: "btn btn-small", title: "zoom in (+)", onclick: () => this.zoom(0.5) }, "+"),
          h("button", { type: "button", class: "btn btn-small", title: "zoom out (−)", onclick: () => this.zoom(2) }, "−")),
        this.badge, keys),
      h("form", { class: "toolbar scope-bar scope-trigger", "aria-label": "trigger", onsubmit: (e) => { e.preventDefault(); this.arm(); } },
        h("strong", {}, "Trigger"), this.trigSrc, this.trigCond,
        num("scope-trig-level", "level", "0"), num("scope-trig-hyst", "hyst.", "0", { min: 0 }),
        num("scope-trig-pre", "pre %", "20", { min: 0, max: 100 }), num("scope-trig-len", "length s", "1", { min: 0.001, max: 30 }),
        this.trigMode, this.armBtn, this.disarmBtn, this.trigState),
      this.plotBody, this.readout,
      h("div", { class: "scope-grid" },
        h("section", { class: "scope-sub scope-sub-wide", "aria-label": "cursors" },
          h("h3", {}, "Cursors ",
            this.cursorBtns.a, this.cursorBtns.b,
            h("button", { type: "button", class: "btn btn-small", id: "scope-cursor-clear", title: "C", onclick: () => this.clearCursors() }, "clear")),
          this.cursorReadout, this.statsBox),
        h("section", { class: "scope-sub", "aria-label": "spectrum" },
          h("h3", {}, "Spectrum ", this.specSel,
            h("button", { type: "button", class: "btn btn-small", id: "scope-spectrum-go", title: "F", onclick: () => this.spectrum() }, "PSD")),
          this.specHost = h("div", { class: "scope-spec" })),
        h("section", { class: "scope-sub", "aria-label": "XY" },
          h("h3", {}, "XY ", this.xySel, this.xyModeSel), this.xyHost = h("div", { class: "scope-xy" })),
        h("section", { class: "scope-sub scope-sub-wide", "aria-label": "captures and ghosts" },
          h("h3", {}, "Captures ",
            h("button", { type: "button", class: "btn btn-small", onclick: () => this.refreshCaptures() }, "↻"),
            this.recSel),
          h("div", { class: "scope-caps" }, h("table", { class: "mini" },
            h("thead", {}, h("tr", {}, ...["capture", "trigger", "samples", ""].map((t) => h("th", {}, t)))), this.capBody)),
          h("div", { class: "row" }, h("strong", {}, "Ghost"),
            h("button", { type: "button", class: "btn btn-small", id: "scope-ghost-freeze", title: "G", onclick: () => this.freezeGhost() }, "freeze view"),
            h("button", { type: "button", class: "btn btn-small", onclick: () => this.clearGhost() }, "clear"), this.alignSel),
          this.ghostInfo),
      ),
    );
    this.recSel.addEventListener("change", () => { if (this.recSel.value) this.showSource(`recording:${this.recSel.value}`); });
    // Enter / Space on a focused control of the card press it (the panel's global Space, pause
    // the plots, must not take it)
    r.addEventListener("keydown", (e) => {
      if ((e.key === " " || e.key === "Enter") && e.target.closest && e.target.closest("button, a[href], summary, [role=slider]")) e.stopPropagation();
    });
    this.spec = new this.views.SpectrumView(this.specHost);
    this.xy = new this.views.XYView(this.xyHost);
    this.makePlot();
  }

  makePlot() {
    if (this.u) { this.u.destroy(); this.u = null; }
    const units = [...new Set(this.signals.map((s) => this.unitOf(s)))];
    const series = [{ label: "t" }];
    const bands = [];
    this.groups = [];
    this.signals.forEach((name, i) => {
      const color = COLORS[i % COLORS.length];
      const scale = `u:${this.unitOf(name)}`;
      const iMin = series.length;
      const dense = (u, sidx, i0, i1) => (i1 - i0) <= u.bbox.width / (6 * devicePixelRatio) && !this.meta?.decimated;
      series.push({ label: `${name} min`, scale, stroke: color, width: 1, points: { show: false } });
      series.push({ label: `${name} max`, scale, stroke: color, width: 1, points: { show: dense, size: 5, fill: color } });
      bands.push({ series: [iMin + 1, iMin], fill: `${color}44` });
      this.groups.push({ name, color, iMin, iMax: iMin + 1 });
    });
    const axes = [{ stroke: "#9aa4b2", grid: { stroke: "#2a313c", width: 1 }, ticks: { stroke: "#2a313c" }, size: 26, font: "11px system-ui",
      values: (u, vals) => vals.map((v) => `${+v.toFixed(4)}`) }];
    const scales = { x: { time: false, auto: false } };
    units.forEach((unit, i) => {
      scales[`u:${unit}`] = { auto: true, range: padRange };
      if (i < 2) {
        axes.push({ scale: `u:${unit}`, side: i === 0 ? 3 : 1, stroke: "#9aa4b2", font: "11px system-ui", size: 58, label: unit || "1",
          labelSize: 14, labelFont: "11px system-ui", grid: { show: i === 0, stroke: "#2a313c", width: 1 }, ticks: { stroke: "#2a313c" } });
      }
    });
    const opts = {
      width: Math.max(300, Math.floor(this.plotBody.getBoundingClientRect().width) || 600), height: 260,
      series, bands, axes, scales, legend: { show: false },
      cursor: { drag: { x: true, y: false, setScale: false }, points: { show: false }, bind: { dblclick: () => null } },
      hooks: {
        setSelect: [(u) => this.onSelect(u)],
        setCursor: [(u) => this.onHover(u)],
        draw: [(u) => this.drawOverlay(u)],
      },
    };
    this.u = new uPlot(opts, [new Float64Array(0), ...series.slice(1).map(() => new Float64Array(0))], this.plotBody);
    const over = this.u.over;
    over.addEventListener("dblclick", () => (this.source === "ring" ? this.goLive() : this.showSource(this.source)));
    over.addEventListener("wheel", (e) => { e.preventDefault(); this.zoom(e.deltaY > 0 ? 1.25 : 0.8, this.u.posToVal(e.offsetX, "x")); }, { passive: false });
    over.addEventListener("mouseleave", () => { this.hoverT = null; });
    this.cursorEls = {};
    for (const k of ["a", "b"]) {
      const el = h("div", { class: `scope-cursor scope-cursor-${k}`, title: `cursor ${k.toUpperCase()} (drag, or focus it and use ← →)`,
        tabindex: "0", role: "slider", "aria-label": `cursor ${k.toUpperCase()}`, "aria-orientation": "horizontal" }, h("span", {}, k.toUpperCase()));
      el.hidden = true;
      el.addEventListener("focus", () => this.setActiveCursor(k));
      el.addEventListener("pointerdown", (e) => { e.stopPropagation(); e.preventDefault(); el.setPointerCapture(e.pointerId); this.dragging = k; this.setActiveCursor(k); });
      el.addEventListener("pointermove", (e) => {
        if (this.dragging !== k) return;
        const rect = over.getBoundingClientRect();
        this.setCursor(k, this.u.posToVal(e.clientX - rect.left, "x"), false);
      });
      el.addEventListener("pointerup", () => { this.dragging = null; this.updateStats(); });
      el.classList.toggle("active", k === this.activeCursor);
      over.append(el);
      this.cursorEls[k] = el;
    }
    if (!this.ro) {
      this.ro = new ResizeObserver(() => {
        const w = Math.floor(this.plotBody.getBoundingClientRect().width);
        if (this.u && w > 100 && w !== this.u.width) { this.u.setSize({ width: w, height: 260 }); this.redraw(); }
      });
      this.ro.observe(this.plotBody);
    }
    this.redraw();
  }

  unitOf(name) { return this.catalogue.get(name)?.unit ?? ""; }

  // -- start ------------------------------------------------------------------------------------
  async init() {
    try {
      const list = await this.api.signals();
      for (const s of list) this.catalogue.set(s.name, s);
    } catch (err) {
      toast(`scope: ${err.message}`, "error");
      return;
    }
    const names = [...this.catalogue.keys()].filter((n) => !["seq", "t_ns", "t_s"].includes(n));
    const opts = (sel, pick) => { sel.replaceChildren(...names.map((n) => h("option", { value: n }, n))); sel.value = pick; };
    opts(this.trigSrc, "q_des_rad");
    opts(this.specSel, "tau_m_applied_Nm");
    this.addSel.append(...names.map((n) => h("option", { value: n }, `${n} [${this.unitOf(n) || "1"}]`)));
    this.signals = DEFAULT_SIGNALS.filter((n) => this.catalogue.has(n));
    this.renderChips();
    this.makePlot();
    this.ready = true;
    document.addEventListener("keydown", (e) => this.onKey(e));
    // live views are fetched while the card is on screen: a card scrolled out of sight (or a
    // hidden tab) costs neither the server its min/max passes nor the page its redraws
    this.onScreen = true;
    new IntersectionObserver((entries) => {
      const was = this.onScreen;
      this.onScreen = entries[entries.length - 1].isIntersecting;
      if (this.onScreen && !was) this.tick();
    }).observe(this.body);
    const q = new URLSearchParams(location.search).get("scope");
    let hidden = false;
    try { hidden = localStorage.getItem(HIDDEN_KEY) === "1"; } catch { /* private mode */ }
    if (q !== null) hidden = q === "0";
    this.showHidden(hidden);
    this.tick();
    setInterval(() => this.tick(), LIVE_PERIOD_MS);
    this.pollTrigger();   // then again and again: one long poll outstanding (see pollTrigger)
    setInterval(() => this.updateXY(false), 500);
    this.refreshCaptures();
    this.refreshRecordings();
  }

  renderChips() {
    this.sigBox.replaceChildren(...this.signals.map((n, i) => h("button", {
      type: "button", class: "legend-item", title: `${n}: ${this.catalogue.get(n)?.doc ?? ""} (click to remove)`,
      onclick: () => this.toggleSignal(n, false),
    }, h("i", { style: `background:${COLORS[i % COLORS.length]}` }), n)));
  }

  toggleSignal(name, on) {
    if (on && !this.signals.includes(name)) this.signals.push(name);
    if (!on) this.signals = this.signals.filter((n) => n !== name);
    this.renderChips();
    this.makePlot();
    this.fetchView(true);
    if (this.cursors.a !== null && this.cursors.b !== null) this.updateStats();
  }

  // -- view state ----------------------------------------------------------------------------------
  get paused() { return !this.live; }

  setState() {
    const what = this.source === "ring" ? (this.live ? "live" : "paused · the ring keeps filling") : `${this.source.replace(":", " ")} (frozen)`;
    this.badge.textContent = what;
    this.root.dataset.live = String(this.live);
    this.pauseBtn.setAttribute("aria-pressed", String(!this.live));
    this.pauseBtn.textContent = this.live ? "❚❚ Pause" : "▶ Resume";
  }

  togglePause() {
    if (this.source !== "ring") { this.goLive(); return; }
    if (this.live) this.pause(); else this.goLive();
  }

  pause() {
    if (!this.live) return;
    const [x0, x1] = this.currentRange();
    this.live = false;
    this.view = { x0, x1 };
    this.setState();
    this.fetchView(true);   // the frozen view's own samples (after a live answer on its way)
  }

  goLive() {
    this.source = "ring";
    this.shownSource = null;
    this.live = true;
    this.view = null;
    this.recSel.value = "";
    this.setState();
    this.fetchView(true);
  }

  setWindow(s) {
    this.windowS = s;
    this.winSel.value = String(s);
    if (!this.live && this.view) {
      const c = (this.view.x0 + this.view.x1) / 2;
      this.setView(c - s / 2, c + s / 2);
    } else this.fetchView(true);
  }

  currentRange() {
    if (this.view) return [this.view.x0, this.view.x1];
    const newest = this.meta?.newest_seq ?? 0;
    const t1 = (newest + 1) / this.rate;
    return [t1 - this.windowS, t1];
  }

  /** What the ring holds now, from a range answer or the trigger's status (whichever is newer):
   * a paused view can still scroll into what was written since. */
  noteRing(m) {
    if (!m || m.newest_seq === null || m.newest_seq === undefined) return;
    if (!this.ringNow || m.newest_seq >= this.ringNow.newest_seq) this.ringNow = { oldest_seq: m.oldest_seq, newest_seq: m.newest_seq };
  }

  /** The time span the source holds: ring (oldest..newest) or the file's. */
  bounds() {
    const m = this.ringNow;
    if (this.source === "ring" && m) return [m.oldest_seq / this.rate, (m.newest_seq + 1) / this.rate];
    if (this.fileBounds) return this.fileBounds;
    return [-Infinity, Infinity];
  }

  setView(x0, x1) {
    if (!(x1 > x0)) return;
    const [b0, b1] = this.bounds();
    const w = Math.min(x1 - x0, b1 - b0);
    if (x0 < b0) { x0 = b0; x1 = x0 + w; }
    if (x1 > b1) { x1 = b1; x0 = x1 - w; }
    if (this.live) { this.live = false; this.setState(); }
    this.view = { x0, x1 };
    this.redraw();
    this.fetchView(true);
  }

  pan(fraction) {
    const [x0, x1] = this.currentRange();
    const d = (x1 - x0) * fraction;
    this.setView(x0 + d, x1 + d);
  }

  zoom(factor, at = null) {
    const [x0, x1] = this.currentRange();
    const c = at ?? (x0 + x1) / 2;
    const w = Math.max(5 / this.rate, Math.min(RING_S, (x1 - x0) * factor));
    const f = (c - x0) / (x1 - x0);
    this.setView(c - f * w, c - f * w + w);
  }

  onSelect(u) {
    const sel = u.select;
    if (sel.width > 4) this.setView(u.posToVal(sel.left, "x"), u.posToVal(sel.left + sel.width, "x"));
    u.setSelect({ left: 0, top: 0, width: 0, height: 0 }, false);
  }

  /** Hide the card's body (nothing fetched or drawn, its keys off; the trigger's long poll goes
   * on) or show it again, live; the choice is remembered (a page's ?scope=0 / 1 overrides it). */
  setHidden(hidden) {
    try { localStorage.setItem(HIDDEN_KEY, hidden ? "1" : "0"); } catch { /* ignore */ }
    this.showHidden(hidden);
    if (!hidden) this.goLive();
  }

  showHidden(hidden) {
    this.hidden = hidden;
    this.body.hidden = hidden;
    this.hiddenMsg.hidden = !hidden;
    this.root.dataset.hidden = String(hidden);
    this.toggleBtn.textContent = hidden ? "Show" : "Hide";
    this.toggleBtn.setAttribute("aria-pressed", String(!hidden));
  }

  /** The card's views are worth fetching: shown, on screen, in a visible tab. */
  visible() {
    return !this.hidden && this.onScreen && !document.hidden;
  }

  // -- fetching -----------------------------------------------------------------------------------
  tick() {
    if (!this.ready) return;
    if (this.live && this.source === "ring" && this.visible()) this.fetchView(false);
  }

  /** Fetch the current view (min/max per pixel, or every sample when few). */
  /** One request at a time: asked again while one is on its way, the newest view is fetched
   * when it is answered (so a view that keeps moving — wheel, drag, keys — is refreshed at the
   * server's pace instead of never); a change of source or signals drops the one on its way. */
  async fetchView(force) {
    const key = `${this.source}|${this.signals.join(",")}`;
    if (this.inflight) {
      if (!(force && this.inflightKey !== key)) { this.pendingFetch = true; return; }
      this.inflight.abort();
    }
    this.pendingFetch = false;
    const ctl = new AbortController();
    this.inflight = ctl;
    this.inflightKey = key;
    const params = { signals: this.signals.join(","), source: this.source, max_points: this.maxPoints() };
    if (this.view) {
      params.seq0 = Math.max(0, Math.floor(this.view.x0 * this.rate));
      params.seq1 = Math.max(params.seq0 + 2, Math.ceil(this.view.x1 * this.rate) + 1);
    } else if (this.source === "ring") params.last_s = this.windowS;
    if (!this.signals.length) { this.inflight = null; return; }
    try {
      const d = await this.api.range(params, ctl.signal);
      if (ctl !== this.inflight) return;
      this.drawAnswer(d, performance.timeOrigin + performance.now());
    } catch (err) {
      if (err.name !== "AbortError" && ctl === this.inflight) {
        this.readout.textContent = `scope: ${err.message}`;
        if (err.status && err.status !== 503) toast(`scope: ${err.message}`, "error");
      }
    } finally {
      if (ctl === this.inflight) {
        this.inflight = null;
        if (this.pendingFetch) this.fetchView(false);
      }
    }
  }

  /** Points per signal a view asks: two per CSS pixel of the plot (min and max), at least 200. */
  maxPoints() {
    const width = this.u ? this.u.bbox.width / devicePixelRatio : 800;
    return Math.max(200, Math.round(width * 2));
  }

  /** Draw a range answer `d` (decoded) of the current view; `answeredMs` (wall clock) when it came. */
  drawAnswer(d, answeredMs) {
    this.data = d;
    this.meta = d.meta;
    this.noteRing(d.meta);
    this.rate = d.meta.tick_rate_hz;
    this.fetches++;
    this.redraw();
    if (this.source !== "ring" && this.shownSource !== this.source) {
      this.shownSource = this.source;
      const src = this.source;
      const seen = this.metrics.seen && `capture:${this.metrics.seen.name}` === src ? this.metrics.seen.wall_ms : null;
      requestAnimationFrame(() => this.metrics.shown.push({ source: src, seen_ms: seen, answered_ms: answeredMs,
        wall_ms: performance.timeOrigin + performance.now() }));
    }
    if (this.xyMode === "accumulate" && this.live) this.updateXY(false);
    else if (!this.live && this.xyMode === "window") this.scheduleXY();
  }

  redraw() {
    if (!this.u) return;
    const d = this.data;
    const u = this.u;
    const [x0, x1] = this.currentRange();
    this.metrics.redraws++;
    if (!d || !d.t.length) { u.setScale("x", { min: x0, max: x1 }); return; }
    const cols = [d.t];
    for (const g of this.groups) {
      cols.push(d.min[g.name] || new Float64Array(d.t.length).fill(NaN));
      cols.push(d.max[g.name] || new Float64Array(d.t.length).fill(NaN));
    }
    u.batch(() => {
      u.setData(cols, true);
      u.setScale("x", { min: x0, max: x1 });
    });
    this.root.dataset.samples = String(d.meta.samples);
    this.root.dataset.decimated = String(d.meta.decimated);
    this.root.dataset.seq1 = String(d.meta.seq1 ?? "");
    this.root.dataset.viewT0 = String(x0);
    this.root.dataset.viewT1 = String(x1);
    this.updateGhostRms();
    if (this.cursors.a !== null || this.cursors.b !== null) this.renderCursorReadout();
  }

  /** Cursors, trigger mark and ghost traces on top of the plot. */
  drawOverlay(u) {
    const ctx = u.ctx;
    const top = u.bbox.top, bottom = u.bbox.top + u.bbox.height;
    const trig = this.meta?.trigger;
    if (trig && trig.t_s !== null) {
      const x = u.valToPos(trig.t_s, "x", true);
      ctx.save();
      ctx.strokeStyle = "#ff5252";
      ctx.lineWidth = 1.5 * devicePixelRatio;
      ctx.setLineDash([6, 4]);
      ctx.beginPath(); ctx.moveTo(x, top); ctx.lineTo(x, bottom); ctx.stroke();
      ctx.fillStyle = "#ff5252";
      ctx.beginPath(); ctx.moveTo(x - 6, top); ctx.lineTo(x + 6, top); ctx.lineTo(x, top + 9); ctx.fill();
      ctx.font = `${11 * devicePixelRatio}px system-ui`;
      ctx.fillText(trig.forced ? "T (auto)" : "T", x + 8, top + 12 * devicePixelRatio);
      ctx.restore();
    }
    const g = this.ghost;
    if (g) {
      const shift = this.ghostShift();
      ctx.save();
      ctx.setLineDash([5, 4]);
      ctx.lineWidth = 1.2 * devicePixelRatio;
      for (const grp of this.groups) {
        const v = g.values[grp.name];
        if (!v) continue;
        const scale = `u:${this.unitOf(grp.name)}`;
        ctx.strokeStyle = "#ffffffdd";
        ctx.beginPath();
        const step = Math.max(1, Math.floor(g.t.length / (u.bbox.width * 2)));
        let pen = false;
        for (let i = 0; i < g.t.length; i += step) {
          if (!Number.isFinite(v[i])) { pen = false; continue; }
          const x = u.valToPos(g.t[i] + shift, "x", true);
          const y = u.valToPos(v[i], scale, true);
          if (pen) ctx.lineTo(x, y); else ctx.moveTo(x, y);
          pen = true;
        }
        ctx.stroke();
      }
      ctx.restore();
    }
    for (const k of ["a", "b"]) {
      const el = this.cursorEls?.[k];
      if (!el) continue;
      const t = this.cursors[k];
      if (t === null) { el.hidden = true; continue; }
      const x = u.valToPos(t, "x");
      el.hidden = !(x >= 0 && x <= u.bbox.width / devicePixelRatio);
      el.style.left = `${x}px`;
    }
  }

  // -- hover: the nearest sample's exact values -------------------------------------------------
  onHover(u) {
    const left = u.cursor.left;
    if (left === undefined || left < 0 || !this.data || !this.data.t.length) return;
    const t = u.posToVal(left, "x");
    this.hoverT = t;
    const d = this.data;
    const i = nearest(d.t, t);
    if (!d.meta.decimated) {
      this.showExact(d.t[i], d.seq[i], Object.fromEntries(this.signals.map((n) => [n, d.min[n][i]])));
      return;
    }
    clearTimeout(this.hoverTimer);
    this.hoverTimer = setTimeout(() => this.fetchExact(t), 40);
  }

  async fetchExact(t) {
    const seq = Math.max(0, Math.round(t * this.rate));
    try {
      const d = await this.api.range({ signals: this.signals.join(","), source: this.source, seq0: seq, seq1: seq + 1, max_points: 2 });
      if (!d.t.length) return;
      this.showExact(d.t[0], d.seq[0], Object.fromEntries(this.signals.map((n) => [n, d.min[n][0]])));
    } catch { /* leaves the last readout */ }
  }

  showExact(t, seq, values) {
    const trig = this.meta?.trigger;
    const rel = trig && trig.t_s !== null ? `  (T${t - trig.t_s >= 0 ? "+" : ""}${fmt((t - trig.t_s) * 1000, 4)} ms)` : "";
    this.readout.textContent = `t ${t.toFixed(4)} s · seq ${seq}${rel} · ` +
      this.signals.map((n) => `${n} ${Number.isFinite(values[n]) ? values[n].toPrecision(7) : "–"} ${this.unitOf(n)}`).join(" · ");
    this.readout.dataset.seq = String(seq);
  }

  // -- cursors and statistics ---------------------------------------------------------------------
  placeCursor(k, t = null) {
    let at = t ?? this.hoverT;
    if (at === null) {
      const [x0, x1] = this.currentRange();
      at = x0 + (x1 - x0) * (k === "a" ? 1 / 3 : 2 / 3);
    }
    if (this.live && this.source === "ring") this.pause();   // measurements are made on a frozen view
    this.setActiveCursor(k);
    this.setCursor(k, at, true);
  }

  setCursor(k, t, update) {
    this.cursors[k] = Math.round(t * this.rate) / this.rate;   // on a sample
    this.u && this.u.redraw(false, false);
    this.drawOverlay(this.u);
    this.renderCursorReadout();
    if (update) this.updateStats();
  }

  /** The cursor the arrow keys move (A or B). */
  setActiveCursor(k) {
    this.activeCursor = k;
    for (const c of ["a", "b"]) {
      this.cursorBtns[c].setAttribute("aria-pressed", String(c === k));
      this.cursorEls?.[c]?.classList.toggle("active", c === k);
    }
    this.renderCursorReadout();
  }

  /** N: the other cursor becomes the active one (placed if it is not yet). */
  switchCursor() {
    const k = this.activeCursor === "a" ? "b" : "a";
    if (this.cursors[k] === null) this.placeCursor(k);
    else this.setActiveCursor(k);
  }

  /** Arrow keys: move the active cursor by `dir` (±1) steps of cursorStep samples, keeping it
   * inside what the source holds and the view following it. */
  nudgeCursor(dir, big) {
    const k = this.activeCursor;
    if (this.cursors[k] === null) { this.placeCursor(k); return; }
    const [x0, x1] = this.currentRange();
    const width = this.u ? this.u.bbox.width / devicePixelRatio : 800;
    const n = cursorStep(big, ((x1 - x0) * this.rate) / Math.max(1, width));
    const [b0, b1] = this.bounds();
    let seq = Math.round(this.cursors[k] * this.rate) + dir * n;
    seq = Math.min(Math.max(seq, Math.ceil(b0 * this.rate)), Math.floor(b1 * this.rate) - 1);
    const t = seq / this.rate;
    if (t < x0 || t > x1) {   // the view follows the cursor, which lands a tenth of the view inside it
      const w = x1 - x0;
      const s0 = t < x0 ? t - 0.1 * w : t - 0.9 * w;
      this.setView(s0, s0 + w);
    }
    this.setCursor(k, t, false);
    clearTimeout(this.statsTimer);
    this.statsTimer = setTimeout(() => this.updateStats(), 80);
  }

  /** The cursors' times, seqs and (for the active one) the signals' values at it. */
  renderCursorReadout() {
    const el = this.cursorReadout;
    if (!el) return;
    const parts = [];
    for (const k of ["a", "b"]) {
      const t = this.cursors[k];
      const K = k.toUpperCase();
      if (t === null) { delete el.dataset[`t${K}`]; delete el.dataset[`seq${K}`]; continue; }
      const seq = Math.round(t * this.rate);
      el.dataset[`t${K}`] = String(t);
      el.dataset[`seq${K}`] = String(seq);
      this.cursorEls?.[k]?.setAttribute("aria-valuenow", String(seq));
      this.cursorEls?.[k]?.setAttribute("aria-valuetext", `t ${t.toFixed(4)} s, seq ${seq}`);
      let text = `${k === this.activeCursor ? "▸" : " "}${K} t ${t.toFixed(4)} s · seq ${seq}`;
      if (k === this.activeCursor) {
        const v = this.valuesAt(seq);
        if (v) text += " · " + this.signals.map((n) => `${n} ${Number.isFinite(v[n]) ? v[n].toPrecision(7) : "–"} ${this.unitOf(n)}`).join(" · ");
      }
      parts.push(text);
    }
    el.dataset.active = this.activeCursor;
    el.textContent = parts.length ? parts.join("   ") : "no cursors: A / B place them, ← → move the active one, N switches";
  }

  /** The signals' values of sample `seq` when the shown data has it at full rate (else they
   * are fetched and the readout drawn again). */
  valuesAt(seq) {
    const d = this.data;
    if (d && !d.meta.decimated && d.t.length && seq >= d.seq[0] && seq <= d.seq[d.seq.length - 1]) {
      const i = seq - d.seq[0];
      if (d.seq[i] === seq && this.signals.every((n) => d.min[n])) return Object.fromEntries(this.signals.map((n) => [n, d.min[n][i]]));
    }
    const key = `${this.source}|${this.signals.join(",")}|${seq}`;
    if (this.cursorValues[key]) return this.cursorValues[key];
    clearTimeout(this.valueTimer);
    this.valueTimer = setTimeout(async () => {
      try {
        const r = await this.api.range({ signals: this.signals.join(","), source: this.source, seq0: seq, seq1: seq + 1, max_points: 2 });
        if (!r.t.length) return;
        this.cursorValues = { [key]: Object.fromEntries(this.signals.map((n) => [n, r.min[n][0]])) };
        this.renderCursorReadout();
      } catch { /* the readout keeps the times */ }
    }, 40);
    return null;
  }

  clearCursors() {
    this.cursors = { a: null, b: null };
    this.stats = null;
    this.statsBox.replaceChildren(h("p", { class: "hint" }, "no cursors"));
    this.setActiveCursor("a");
    this.u && this.u.redraw(false, false);
  }

  cursorWindow() {
    const { a, b } = this.cursors;
    if (a === null || b === null) return null;
    const s0 = Math.round(Math.min(a, b) * this.rate);
    const s1 = Math.round(Math.max(a, b) * this.rate);
    return s1 > s0 ? { seq0: s0, seq1: s1 + 1 } : null;
  }

  async updateStats() {
    const w = this.cursorWindow();
    if (!w || !this.signals.length) return;
    try {
      const s = await this.api.stats({ signals: this.signals.join(","), source: this.source, ...w });
      const now = this.cursorWindow();
      if (!now || now.seq0 !== w.seq0 || now.seq1 !== w.seq1) return;   // the cursors moved meanwhile
      this.stats = s;
      this.renderStats(s);
      this.spectrum();
    } catch (err) {
      this.statsBox.replaceChildren(h("p", { class: "field-error" }, err.message));
    }
  }

  renderStats(s) {
    const cols = ["A", "B", "mean", "RMS", "min", "max", "p-p", "std"];
    const keys = ["at_a", "at_b", "mean", "rms", "min", "max", "p2p", "std"];
    const rows = Object.entries(s.signals).map(([n, st]) => h("tr", { dataset: { signal: n } },
      h("th", {}, n, h("span", { class: "unit" }, ` ${st.unit}`)), ...keys.map((k) => h("td", { dataset: { stat: k } }, fmt(st[k], 5)))));
    const steps = s.steps.map((st) => h("p", { class: "scope-step" },
      `step of ${st.reference} at ${fmt(st.t_step_s, 6)} s (${fmt(st.y0, 4)} → ${fmt(st.y1, 4)}), ${st.response}: ` +
      `rise ${st.rise_time === null ? "–" : `${fmt(st.rise_time * 1000, 4)} ms`}, overshoot ${st.overshoot === null ? "–" : `${fmt(st.overshoot * 100, 3)} %`}, ` +
      `settling ${st.settling_time === null ? "– (not settled)" : `${fmt(st.settling_time * 1000, 4)} ms`}`));
    this.statsBox.replaceChildren(
      h("div", { class: "scope-dt", id: "scope-dt" }, `Δt ${fmt(s.dt_s * 1000, 6)} ms · 1/Δt ${fmt(s.inv_dt_hz, 5)} Hz · ${s.samples} samples`),
      h("table", { class: "mini scope-stat-table" }, h("thead", {}, h("tr", {}, h("th", {}, "signal"), ...cols.map((c) => h("th", {}, c)))), h("tbody", {}, ...rows)),
      ...steps);
  }

  // -- spectrum --------------------------------------------------------------------------------------
  async spectrum() {
    const w = this.cursorWindow();
    const params = { signal: this.specSel.value, source: this.source };
    if (w) Object.assign(params, w);
    else if (this.data && this.meta && this.meta.seq0 !== null) Object.assign(params, { seq0: this.meta.seq0, seq1: this.meta.seq1 });
    try {
      this.spec.show(await this.api.spectrum(params));
    } catch (err) {
      this.spec.info.textContent = `spectrum: ${err.message}`;
    }
  }

  // -- XY ------------------------------------------------------------------------------------------------
  /** The XY view of a frozen view, once the view has stood still for XY_SETTLE_MS (every
   * sample of it: too much to fetch and draw on each frame of a wheel or a drag). */
  scheduleXY() {
    clearTimeout(this.xyTimer);
    this.xyTimer = setTimeout(() => this.updateXY(true), XY_SETTLE_MS);
  }

  async updateXY(force) {
    if (!this.ready || !this.meta) return;
    if (!force && (!(this.live || this.xyMode === "accumulate") || !this.visible())) return;
    const p = XY_PRESETS[this.xy.preset];
    const params = { signals: `${p.x},${p.y}`, source: this.source, max_points: 65536 };
    if (this.xyMode === "accumulate" && this.source === "ring") {
      const newest = this.meta.newest_seq;
      const from = this.xySeq ?? newest - Math.round(this.rate * 0.5);
      if (newest <= from) return;
      Object.assign(params, { seq0: Math.max(from + 1, this.meta.oldest_seq), seq1: newest + 1 });
      this.xySeq = newest;
    } else if (this.meta.seq0 !== null) Object.assign(params, { seq0: this.meta.seq0, seq1: this.meta.seq1 });
    try {
      const d = await this.api.range(params);
      if (this.xyMode === "accumulate") this.xy.append(d.min[p.x], d.min[p.y]);
      else this.xy.set(d.min[p.x], d.min[p.y]);
    } catch (err) {
      this.xy.info.textContent = `XY: ${err.message}`;
    }
  }

  // -- ghosts ---------------------------------------------------------------------------------------------
  /** Freeze the current view (every sample, all shown signals) as the reference. */
  async freezeGhost(source = null, name = null) {
    const params = { signals: this.signals.join(","), source: source ?? this.source, max_points: 200000 };
    if (!source && this.meta && this.meta.seq0 !== null) Object.assign(params, { seq0: this.meta.seq0, seq1: this.meta.seq1 });
    try {
      const d = await this.api.range(params);
      if (!d.t.length) return;
      const trig = d.meta.trigger;
      this.ghost = { t: d.t, values: { ...d.min }, start: d.t[0], trigger: trig && trig.t_s !== null ? trig.t_s : null,
        label: name ?? (this.source === "ring" ? `ring ${fmt(d.t[0], 5)}–${fmt(d.t[d.t.length - 1], 5)} s` : this.source) };
      this.u.redraw(false, false);
      this.updateGhostRms();
    } catch (err) {
      toast(`ghost: ${err.message}`, "error");
    }
  }

  clearGhost() {
    this.ghost = null;
    this.ghostInfo.textContent = "no ghost";
    this.u && this.u.redraw(false, false);
  }

  /** Seconds to add to the ghost's times: trigger on trigger (when both have one) or start on start. */
  ghostShift() {
    const g = this.ghost;
    const trig = this.meta?.trigger;
    if (this.alignAt === "trigger" && g.trigger !== null && trig && trig.t_s !== null) return trig.t_s - g.trigger;
    const start = this.data && this.data.t.length ? this.data.t[0] : (this.currentRange()[0]);
    return start - g.start;
  }

  updateGhostRms() {
    const g = this.ghost;
    const d = this.data;
    if (!g || !d) return;
    const shift = this.ghostShift();
    const parts = [];
    for (const n of this.signals) {
      if (!g.values[n] || !d.min[n]) continue;
      const mid = d.meta.decimated ? d.min[n].map((v, i) => (v + d.max[n][i]) / 2) : d.min[n];
      const r = rmsDifference(d.t, mid, g.t, g.values[n], shift);
      parts.push(`${n} ${d.meta.decimated ? "≈" : ""}${fmt(r.rms, 4)} ${this.unitOf(n)}`);
      this.ghostInfo.dataset[`rms_${n}`] = String(r.rms);
    }
    this.ghostInfo.title = this.ghostInfo.textContent = `ghost: ${g.label} (${this.alignAt === "trigger" && g.trigger !== null ? "aligned at trigger" : "aligned at start"}) · RMS of the difference: ${parts.join(" · ") || "–"}`;
  }

  // -- trigger and captures ----------------------------------------------------------------------------
  async arm() {
    const val = (id) => +$(`#${id}`, this.root).value;
    const cond = this.trigCond.value;
    const spec = { condition: cond, level: val("scope-trig-level"), hysteresis: val("scope-trig-hyst"),
      pre_fraction: Math.min(1, Math.max(0, val("scope-trig-pre") / 100)), length_s: val("scope-trig-len"), mode: this.trigMode.value };
    if (!["mode", "fault"].includes(cond)) spec.source = this.trigSrc.value;
    try {
      const st = await this.api.arm(spec);
      this.showTrigger(st);
      toast(`trigger armed: ${cond} on ${st.spec.source}`, "ok", 2000);
    } catch (err) {
      toast(`arm: ${err.message}`, "error");
    }
  }

  async disarm() {
    try { this.showTrigger(await this.api.disarm()); } catch (err) { toast(`disarm: ${err.message}`, "error"); }
  }

  /** Keep one long poll of the trigger's status outstanding: GET /api/scope/status?wait_s=…
   * &revision=… is answered as soon as anything changes (armed, triggered, a capture taken or
   * saved, done), else after LONG_POLL_S (the progress and the ring's newest sample then).  It
   * asks for the shown signals of a new capture (signals=…, capture=the newest one known): a
   * new capture comes with its whole view and is drawn at once, without a second request. */
  async pollTrigger() {
    const t0 = performance.now();
    const params = {};
    if (this.statusRevision !== null) {
      Object.assign(params, { wait_s: LONG_POLL_S, revision: this.statusRevision });
      if (this.signals.length) Object.assign(params, { signals: this.signals.join(","), max_points: this.maxPoints(),
        capture: this.lastCaptureName });
    }
    let st = null;
    try { if (this.ready) st = await this.api.status(params); } catch { /* tried again below */ }
    const answeredMs = performance.timeOrigin + performance.now();
    const changed = st !== null && st.revision !== this.statusRevision;
    // at once again after a change or a long poll's time-out; a quick answer without one (a
    // server that does not wait) or an error: a little later
    const waited = performance.now() - t0 >= 0.5 * LONG_POLL_S * 1000;
    setTimeout(() => this.pollTrigger(), st !== null && (changed || waited) ? 0 : POLL_RETRY_MS);
    if (!st) return;
    const first = this.statusRevision === null;
    this.statusRevision = st.revision ?? null;
    this.noteRing(st);
    this.showTrigger(st);
    const cap = st.last_capture;
    if (cap && cap.name !== this.lastCaptureName) {
      this.lastCaptureName = cap.name;
      if (!first) {   // (the one there when the page opened is listed, not shown)
        this.metrics.seen = { name: cap.name, wall_ms: answeredMs };
        const bounds = cap.first_seq !== undefined && cap.last_seq !== undefined ? [cap.first_seq, cap.last_seq + 1] : null;
        const v = st.view;
        const view = v && v.meta.source === `capture:${cap.name}` ? rangeFromJson(v) : null;
        this.showSource(`capture:${cap.name}`, bounds, view, answeredMs);
        this.refreshCaptures();
      }
    }
    if (cap && cap.saved && cap.name !== this.lastSavedName) {
      if (!first) this.refreshCaptures();   // its ↓ link
      this.lastSavedName = cap.name;
    }
  }

  showTrigger(st) {
    const prog = st.state === "triggered" ? ` ${Math.round(st.progress * 100)} %` : "";
    this.trigState.textContent = `${st.state}${prog}${st.captures ? ` · ${st.captures} taken` : ""}${st.message ? ` · ${st.message}` : ""}`;
    this.trigState.dataset.state = st.state;
  }

  /** Show a capture or recording, frozen, whole; `seqBounds` [first, last + 1] when known
   * (else asked first); `view` its whole view when it came with the status (decoded; drawn at
   * once instead of fetched, if of the shown signals), `answeredMs` when it came. */
  async showSource(source, seqBounds = null, view = null, answeredMs = null) {
    this.source = source;
    this.live = false;
    this.view = null;
    this.fileBounds = null;
    this.setState();
    if (seqBounds && view && view.meta.signals.join(",") === this.signals.join(",")) {
      const t0 = seqBounds[0] / this.rate, t1 = seqBounds[1] / this.rate;
      this.fileBounds = [t0, t1];
      this.view = { x0: t0, x1: t1 };
      if (this.inflight) { this.inflight.abort(); this.inflight = null; }   // (a live view on its way)
      this.pendingFetch = false;
      this.drawAnswer(view, answeredMs ?? performance.timeOrigin + performance.now());
      return;
    }
    try {
      let b = seqBounds;
      if (!b) {
        const d = await this.api.range({ signals: this.signals.join(","), source, max_points: 2 });
        b = [d.meta.seq0, d.meta.seq1];
      }
      const t0 = b[0] / this.rate, t1 = b[1] / this.rate;
      this.fileBounds = [t0, t1];
      this.view = { x0: t0, x1: t1 };
      this.fetchView(true);   // (the XY view follows with the view's answer)
    } catch (err) {
      toast(`scope: ${err.message}`, "error");
    }
  }

  async refreshCaptures() {
    let list;
    try { list = (await this.api.captures()).captures; } catch { return; }
    this.capBody.replaceChildren(...list.slice(0, 50).map((c) => h("tr", { dataset: { name: c.name } },
      h("td", { title: c.name }, c.name.replace(/^capture-/, "").replace(/\.mcap$/, "")),
      h("td", {}, `${c.trigger?.condition ?? ""} ${c.forced ? "(auto)" : ""} @${c.trigger_seq ?? "–"}`),
      h("td", {}, String(c.samples ?? "–")),
      h("td", {},
        h("button", { type: "button", class: "btn btn-small", onclick: () => this.showSource(`capture:${c.name}`) }, "show"),
        h("button", { type: "button", class: "btn btn-small", onclick: () => this.freezeGhost(`capture:${c.name}`, c.name) }, "ghost"),
        c.saved ? h("a", { class: "btn btn-small", href: this.withQuery(`/api/scope/captures/${encodeURIComponent(c.name)}`), download: c.name }, "↓") : "…",
        h("button", { type: "button", class: "btn btn-small btn-danger", onclick: () => this.removeCapture(c.name) }, "✕")))));
  }

  async removeCapture(name) {
    try { await this.api.remove(name); } catch (err) { toast(`delete: ${err.message}`, "error"); }
    if (this.source === `capture:${name}`) this.goLive();
    this.refreshCaptures();
  }

  async refreshRecordings() {
    try {
      const r = await this.api.recordings();
      this.recSel.replaceChildren(h("option", { value: "" }, "recording…"),
        ...r.recordings.filter((x) => !x.recording && !x.error).map((x) => h("option", { value: x.name }, x.name)));
    } catch { /* the recordings card shows the error */ }
  }

  // -- keyboard --------------------------------------------------------------------------------------------
  onKey(e) {
    if (this.hidden || typing(document.activeElement) || e.ctrlKey || e.metaKey || e.altKey) return;
    const k = e.key;
    const anyCursor = this.cursors.a !== null || this.cursors.b !== null;
    const arrow = (dir) => (anyCursor ? this.nudgeCursor(dir, e.shiftKey) : this.pan(dir * (e.shiftKey ? 1 : 0.25)));
    const act = {
      s: () => this.togglePause(), l: () => this.goLive(), t: () => this.arm(),
      a: () => this.placeCursor("a"), b: () => this.placeCursor("b"), c: () => this.clearCursors(), n: () => this.switchCursor(),
      f: () => this.spectrum(), g: () => this.freezeGhost(), G: () => this.clearGhost(),
      x: () => { const ks = Object.keys(XY_PRESETS); this.xySel.value = ks[(ks.indexOf(this.xySel.value) + 1) % ks.length]; this.xySel.dispatchEvent(new Event("change")); },
      ArrowLeft: () => arrow(-1), ArrowRight: () => arrow(1),
      ",": () => this.pan(-0.25), ".": () => this.pan(0.25), "<": () => this.pan(-1), ">": () => this.pan(1),
      "+": () => this.zoom(0.5), "=": () => this.zoom(0.5), "-": () => this.zoom(2),
    }[k];
    if (act) { e.preventDefault(); act(); }
  }

  summary() {
    return { live: this.live, source: this.source, fetches: this.fetches, busy: this.inflight !== null, meta: this.meta, view: this.view,
      cursors: { ...this.cursors }, activeCursor: this.activeCursor, stats: this.stats, ghost: this.ghost ? this.ghost.label : null };
  }
}
