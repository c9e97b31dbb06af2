// Tuning (docs/tuning.md): a multi-objective study of a preset on the simulator, run by the
// server in the background (local processes or a Dask cluster): start, progress with ETA,
// stop, resume; the Pareto front drawn (first objective against the last, log-log, the preset's
// own gains starred) and listed; a point previewed beside the live gains, applied to the live
// loop (confirmed first, limits enforced by the server) or saved as a gain profile; gain
// profiles saved from the live loop, diffed and loaded (confirmed).
// REST: /api/tune/*, /api/gains/*, /api/profiles?kind=gains (docs/tuning.md).

import { api, newestAnswers } from "../core/api.js";
import { fmt, h, toast } from "../core/ui.js";

const POLL_MS = 500;        // GET /api/tune/status while a study runs or stops here
const IDLE_POLL_MS = 3000;  // ... otherwise (a study started elsewhere shows within this)
const COLORS = { trial: "#4fc3f7", front: "#e57373", base: "#ffd54f", infeasible: "#5c6470", current: "#9aa4b2", point: "#81c784" };
const FIELDS = [
  { name: "name", label: "study", value: "fig4b-quiet", title: "the study's name (a new one, or an existing one to resume)" },
  { name: "preset", label: "preset", choices: ["fig4a", "fig4b", "fig4c", "fig5a", "fig5b", "fig5c", "fig6a", "fig6b", "fig6c"], value: "fig4b" },
  { name: "space", label: "space", area: true, value: "g_dob=50:1000:log\nrho=0.005:0.1:log", title: "one per line: name=lo:hi[:log][:int] or name=a|b" },
  { name: "minimize", label: "minimize", value: "rms_error_quiet, hf_torque_rms" },
  { name: "maximize", label: "maximize", value: "" },
  { name: "constraints", label: "constraints", value: "saturated_fraction<=0" },
  { name: "robust", label: "robust", value: "", title: 'plant uncertainty, e.g. "plant.k=±5%,plant.J_l=±10%"' },
  { name: "samples", label: "samples", value: "", number: true, title: "plants per point with robust (default 8)" },
  { name: "plant", label: "plant profile", value: "", title: "a model profile (Identification: Save as profile) as the simulated plant" },
  { name: "trials", label: "trials", value: "50", number: true },
  { name: "duration_s", label: "run length s", value: "", number: true, title: "simulated seconds per run (default: the preset's)" },
  { name: "cluster", label: "cluster", value: "", title: "tcp://HOST:8786 of a Dask scheduler (empty: this machine)" },
];
const list = (s) => s.split(/[\n,]/).map((x) => x.trim()).filter(Boolean);

/** Log-log scatter on a canvas: trials, the front, the baseline; a click picks a point. */
class FrontPlot {
  constructor(canvas, onPick) {
    this.canvas = canvas;
    this.onPick = onPick;
    this.data = null;
    this.selected = null;
    canvas.addEventListener("click", (e) => this.click(e));
    new ResizeObserver(() => this.draw()).observe(canvas);
  }

  set(data) { this.data = data; this.draw(); }

  scales() {
    const r = this.canvas.getBoundingClientRect();
    const pad = { l: 58, r: 10, t: 8, b: 34 };
    const pts = [...this.data.trials, ...(this.data.base ? [this.data.base] : [])].filter((p) => p.x > 0 && p.y > 0);
    const lx = pts.map((p) => Math.log10(p.x)), ly = pts.map((p) => Math.log10(p.y));
    const span = (a) => { let lo = Math.min(...a), hi = Math.max(...a); if (!(hi > lo)) { lo -= 0.5; hi += 0.5; } const m = (hi - lo) * 0.06; return [lo - m, hi + m]; };
    const [x0, x1] = span(lx), [y0, y1] = span(ly);
    return {
      w: r.width, h: r.height, pad, x0, x1, y0, y1,
      X: (v) => pad.l + (Math.log10(v) - x0) / (x1 - x0) * (r.width - pad.l - pad.r),
      Y: (v) => r.height - pad.b - (Math.log10(v) - y0) / (y1 - y0) * (r.height - pad.t - pad.b),
    };
  }

  draw() {
    const c = this.canvas, d = this.data, dpr = devicePixelRatio;
    const r = c.getBoundingClientRect();
    c.width = Math.max(1, Math.floor(r.width * dpr)); c.height = Math.max(1, Math.floor(r.height * dpr));
    const g = c.getContext("2d");
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    g.clearRect(0, 0, r.width, r.height);
    g.font = "11px system-ui";
    if (!d || !d.trials.length) { g.fillStyle = "#9aa4b2"; g.fillText("no trials yet", 12, 20); return; }
    const s = this.scales();
    g.strokeStyle = "#2a313c"; g.fillStyle = "#9aa4b2"; g.lineWidth = 1;
    // grid at 1, 2, 5 × 10^e (the decades stronger), labelled where there is room
    const ticks = (lo, hi) => {
      const out = [];
      for (let e = Math.floor(lo); e <= Math.ceil(hi); e++) for (const m of [1, 2, 5]) {
        const v = m * 10 ** e;
        if (Math.log10(v) >= lo && Math.log10(v) <= hi) out.push([v, m === 1]);
      }
      return out;
    };
    const xt = ticks(s.x0, s.x1), yt = ticks(s.y0, s.y1);
    for (const [v, major] of xt) {
      const x = s.X(v); g.strokeStyle = major ? "#39414d" : "#262c36";
      g.beginPath(); g.moveTo(x, s.pad.t); g.lineTo(x, s.h - s.pad.b); g.stroke();
      if (major || xt.length < 8) g.fillText(fmt(v, 2), x - 12, s.h - s.pad.b + 13);
    }
    for (const [v, major] of yt) {
      const y = s.Y(v); g.strokeStyle = major ? "#39414d" : "#262c36";
      g.beginPath(); g.moveTo(s.pad.l, y); g.lineTo(s.w - s.pad.r, y); g.stroke();
      if (major || yt.length < 8) g.fillText(fmt(v, 2), 4, y + 4);
    }
    g.fillText(d.xLabel, s.w - s.pad.r - g.measureText(d.xLabel).width, s.h - 4);
    g.fillText(d.yLabel, s.pad.l + 4, s.pad.t + 10);
    const dot = (p, colour, rad) => { g.fillStyle = colour; g.beginPath(); g.arc(s.X(p.x), s.Y(p.y), rad, 0, 2 * Math.PI); g.fill(); };
    for (const p of d.trials) if (p.x > 0 && p.y > 0) dot(p, p.feasible ? COLORS.trial : COLORS.infeasible, 2.5);
    const front = d.front.filter((p) => p.x > 0 && p.y > 0).sort((a, b) => a.x - b.x);
    if (d.line && front.length > 1) {
      g.strokeStyle = COLORS.front; g.lineWidth = 1.2; g.beginPath();
      front.forEach((p, i) => (i ? g.lineTo(s.X(p.x), s.Y(p.y)) : g.moveTo(s.X(p.x), s.Y(p.y)))); g.stroke();
    }
    for (const p of front) dot(p, COLORS.front, p.number === this.selected ? 6 : 4);
    if (this.selected !== null) {
      const p = front.find((q) => q.number === this.selected);
      if (p) { g.strokeStyle = "#fff"; g.lineWidth = 1.5; g.beginPath(); g.arc(s.X(p.x), s.Y(p.y), 7, 0, 2 * Math.PI); g.stroke(); }
    }
    if (d.base && d.base.x > 0 && d.base.y > 0) {
      g.fillStyle = COLORS.base; g.font = "16px system-ui"; g.fillText("★", s.X(d.base.x) - 6, s.Y(d.base.y) + 5);
    }
  }

  click(e) {
    if (!this.data || !this.data.front.length) return;
    const s = this.scales(), r = this.canvas.getBoundingClientRect();
    const mx = e.clientX - r.left, my = e.clientY - r.top;
    let best = null, bd = 15 ** 2;
    for (const p of this.data.front) {
      const dd = (s.X(p.x) - mx) ** 2 + (s.Y(p.y) - my) ** 2;
      if (dd < bd) { bd = dd; best = p; }
    }
    if (best) this.onPick(best.number);
  }
}

/** Two runs' tracking error over time (the preview). */
function drawPreview(canvas, prev) {
  const r = canvas.getBoundingClientRect(), dpr = devicePixelRatio;
  canvas.width = Math.max(1, Math.floor(r.width * dpr)); canvas.height = Math.max(1, Math.floor(r.height * dpr));
  const g = canvas.getContext("2d");
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.clearRect(0, 0, r.width, r.height);
  if (!prev) return;
  const pad = { l: 50, r: 8, t: 6, b: 18 };
  const runs = [["current", COLORS.current], ["point", COLORS.point]];
  const t = prev.point.error[0];
  const t1 = t[t.length - 1] || 1;
  let m = 1e-9;
  for (const [k] of runs) for (const v of prev[k].error[1]) if (Math.abs(v) > m) m = Math.abs(v);
  const X = (v) => pad.l + v / t1 * (r.width - pad.l - pad.r);
  const Y = (v) => pad.t + (1 - (v / m + 1) / 2) * (r.height - pad.t - pad.b);
  g.strokeStyle = "#2a313c"; g.beginPath(); g.moveTo(pad.l, Y(0)); g.lineTo(r.width - pad.r, Y(0)); g.stroke();
  g.fillStyle = "#9aa4b2"; g.font = "11px system-ui";
  g.fillText(`±${fmt(m * 1e3, 3)} mrad`, 2, pad.t + 10); g.fillText(`${fmt(t1, 3)} s`, r.width - 40, r.height - 4);
  for (const [k, colour] of runs) {
    const [tt, e] = prev[k].error;
    g.strokeStyle = colour; g.lineWidth = k === "point" ? 1.2 : 1; g.beginPath();
    tt.forEach((x, i) => (i ? g.lineTo(X(x), Y(e[i])) : g.moveTo(X(x), Y(e[i])))); g.stroke();
  }
}

export class TunePanel {
  /** @param {HTMLElement} root the card to fill */
  constructor(root) {
    this.root = root;
    this.inputs = {};
    this.errors = {};
    this.study = null;        // GET /api/tune/studies/{name}
    this.trials = [];
    this.selected = null;     // trial number picked
    this.pending = null;      // what the dialog's OK does
    this.status = { state: "idle" };
    this.pollTimer = null;    // the next GET /api/tune/status
    // requests answered with the status: an answer older than the one shown is dropped
    this.askStatus = newestAnswers((s) => { this.status = s; this.renderStatus(); });
    this.build();
    this.refreshStudies();
    this.loadProfiles();
    this.poll();
  }

  build() {
    const form = h("form", { class: "tune-form", id: "tune-form", onsubmit: (e) => { e.preventDefault(); this.start(); } });
    for (const f of FIELDS) {
      const id = `tune-${f.name}`;
      const input = f.choices
        ? h("select", { id }, ...f.choices.map((v) => h("option", { value: v, selected: v === f.value }, v)))
        : f.area ? h("textarea", { id, rows: 3, spellcheck: "false" }, f.value)
          : h("input", { id, type: f.number ? "number" : "text", value: f.value, step: "any", spellcheck: "false" });
      input.addEventListener("input", () => { this.errors[f.name].textContent = ""; });
      this.inputs[f.name] = input;
      this.errors[f.name] = h("span", { class: "field-error", id: `${id}-error`, role: "alert" });
      form.append(h("label", { class: "tune-field", for: id, title: f.title || "" }, h("span", { class: "field-label" }, f.label), input, this.errors[f.name]));
    }
    form.append(h("button", { type: "submit", hidden: true }));
    this.formError = h("div", { class: "field-error", id: "tune-error", role: "alert" });
    this.progress = h("progress", { id: "tune-progress", max: 1, value: 0 });
    this.progressText = h("span", { class: "tune-progress-text", id: "tune-progress-text" }, "idle");
    this.progressBox = h("div", { class: "tune-progress", id: "tune-progress-box" }, this.progress, this.progressText);
    const buttons = h("div", { class: "row" },
      h("button", { type: "button", class: "btn btn-primary", id: "tune-start", onclick: () => this.start() }, "Start"),
      h("button", { type: "button", class: "btn", id: "tune-resume", onclick: () => this.resume() }, "Resume"),
      h("button", { type: "button", class: "btn", id: "tune-stop", onclick: () => this.stop() }, "Stop"));
    const settings = h("div", { class: "tune-settings" }, form, buttons, this.formError, this.progressBox,
      h("div", { class: "hint" }, "simulations only: nothing reaches the actuator until a point is applied"));

    this.studySel = h("select", { id: "tune-studies", "aria-label": "study shown" });
    this.studySel.addEventListener("change", () => this.showStudy(this.studySel.value));
    this.canvas = h("canvas", { class: "tune-front", id: "tune-front" });
    this.plot = new FrontPlot(this.canvas, (n) => this.pick(n));
    this.info = h("div", { class: "hint", id: "tune-info" }, "no study yet");
    const legend = h("span", { class: "tune-legend" },
      ...[["trials", COLORS.trial], ["front", COLORS.front], ["infeasible", COLORS.infeasible], ["preset's gains ★", COLORS.base]]
        .map(([t, c]) => h("span", {}, h("i", { style: `background:${c}` }), t)));
    const front = h("div", { class: "tune-front-col" },
      h("div", { class: "row" }, h("h3", {}, "Pareto front"), this.studySel, legend), this.canvas, this.info);

    this.table = h("table", { class: "mini tune-table" }, this.thead = h("thead"), this.tbody = h("tbody", { id: "tune-points" }));
    this.previewCanvas = h("canvas", { class: "tune-preview", id: "tune-preview" });
    this.previewInfo = h("div", { class: "hint", id: "tune-preview-info" }, "pick a point: its run beside the live gains");
    this.profileName = h("input", { type: "text", id: "tune-profile-name", placeholder: "gain profile name", maxlength: 64, "aria-label": "gain profile name" });
    this.applyBtn = h("button", { type: "button", class: "btn btn-primary", id: "tune-apply", disabled: true, onclick: () => this.askApply() }, "Apply to live loop");
    this.saveBtn = h("button", { type: "button", class: "btn", id: "tune-save", disabled: true, onclick: () => this.savePoint() }, "Save as profile");
    this.result = h("div", { class: "hint", id: "tune-result", "aria-live": "polite" });
    const points = h("div", { class: "tune-points-col" },
      h("div", { class: "tune-table-wrap" }, this.table),
      h("div", { class: "tune-preview-box" },
        h("div", { class: "row" }, h("h3", {}, "Preview "), h("span", { class: "tune-legend" },
          h("span", {}, h("i", { style: `background:${COLORS.current}` }), "live gains"),
          h("span", {}, h("i", { style: `background:${COLORS.point}` }), "point"))),
        this.previewCanvas, this.previewInfo,
        h("div", { class: "row" }, this.applyBtn, this.profileName, this.saveBtn), this.result));

    // gain profiles: save the live gains, load, diff
    this.liveName = h("input", { type: "text", id: "tune-live-name", placeholder: "name", maxlength: 64, "aria-label": "name for the live gains" });
    this.diffA = h("select", { id: "tune-diff-a", "aria-label": "first profile" });
    this.diffB = h("select", { id: "tune-diff-b", "aria-label": "second profile" });
    this.diffBody = h("tbody", { id: "tune-diff" });
    this.profBody = h("tbody", { id: "tune-profiles" });
    const profiles = h("div", { class: "tune-profiles" },
      h("h3", {}, "Gain profiles ", h("span", { class: "hint" }, "/api/gains, the profiles folder shared with models")),
      h("div", { class: "row" }, this.liveName,
        h("button", { type: "button", class: "btn", id: "tune-save-live", onclick: () => this.saveLive() }, "Save live gains"),
        h("span", { class: "hint" }, "diff"), this.diffA, this.diffB,
        h("button", { type: "button", class: "btn", id: "tune-diff-run", onclick: () => this.diff() }, "Diff")),
      h("div", { class: "tune-prof-grid" },
        h("table", { class: "mini" }, h("thead", {}, h("tr", {}, ...["name", "fields", "saved", "notes", ""].map((t) => h("th", {}, t)))), this.profBody),
        h("table", { class: "mini" }, h("thead", {}, h("tr", {}, ...["field", "a", "b"].map((t) => h("th", {}, t)))), this.diffBody)));

    this.dialogText = h("div", { id: "tune-confirm-text" });
    this.dialog = h("dialog", { class: "tune-dialog", id: "tune-confirm" },
      h("form", { method: "dialog" }, this.dialogTitle = h("h3", {}, ""), this.dialogText,
        h("div", { class: "row" },
          h("button", { type: "submit", value: "cancel", class: "btn", id: "tune-confirm-cancel" }, "Cancel"),
          h("button", { type: "submit", value: "ok", class: "btn btn-primary", id: "tune-confirm-ok" }, "Apply"))));
    this.dialog.addEventListener("close", () => {
      const todo = this.pending;
      this.pending = null;
      if (this.dialog.returnValue === "ok" && todo) todo();
    });

    this.root.replaceChildren(
      h("h2", { id: "tune-title" }, "Tuning ", h("span", { class: "hint" }, "multi-objective studies on the simulator (POST /api/tune/studies)")),
      h("div", { class: "tune-grid" }, settings, front, points, profiles), this.dialog);
  }

  // -- studies ------------------------------------------------------------------------------
  body() {
    const v = (k) => this.inputs[k].value.trim();
    const num = (k) => (v(k) === "" ? undefined : Number(v(k)));
    const b = { name: v("name"), preset: v("preset"), space: list(this.inputs.space.value), minimize: list(v("minimize")),
      maximize: list(v("maximize")), constraints: list(v("constraints")), trials: num("trials") };
    if (v("robust")) b.robust = v("robust");
    if (v("plant")) b.plant = v("plant");
    if (num("samples") !== undefined) b.samples = num("samples");
    if (num("duration_s") !== undefined) b.duration_s = num("duration_s");
    if (v("cluster")) b.cluster = v("cluster");
    return b;
  }

  showErrors(err) {
    this.formError.textContent = err.message;
    for (const [k, m] of Object.entries(err.fields || {})) if (this.errors[k]) this.errors[k].textContent = m;
  }

  clearErrors() {
    this.formError.textContent = "";
    for (const e of Object.values(this.errors)) e.textContent = "";
  }

  async start() {
    this.clearErrors();
    try {
      const s = await this.askStatus("POST", "/api/tune/studies", this.body());
      this.studyName = s.study;
      this.pollSoon();
      await this.refreshStudies(this.studyName);
    } catch (err) { this.showErrors(err); }
  }

  async resume() {
    this.clearErrors();
    const name = this.studySel.value || this.inputs.name.value.trim();
    const trials = Number(this.inputs.trials.value) || 50;
    const b = { trials, ...(this.inputs.cluster.value.trim() ? { cluster: this.inputs.cluster.value.trim() } : {}) };
    try {
      await this.askStatus("POST", `/api/tune/studies/${encodeURIComponent(name)}/resume`, b);
      this.studyName = name;
      this.pollSoon();
    } catch (err) { this.showErrors(err); }
  }

  async stop() {
    try { await this.askStatus("POST", "/api/tune/stop"); this.pollSoon(); } catch (err) { toast(err.message, "error"); }
  }

  /** Poll the status: every POLL_MS while a study runs or stops, IDLE_POLL_MS otherwise (a
   * panel left open asks every 3 s, not twice a second); start, resume and stop poll again at
   * once (pollSoon), so the faster pace begins with them. */
  async poll() {
    clearTimeout(this.pollTimer);
    this.pollTimer = null;
    try {
      const prev = this.status;
      await this.askStatus("GET", "/api/tune/status");
      const s = this.status;
      if (s.study && (s.done !== prev.done || s.state !== prev.state)) await this.refreshStudies(s.study);
    } catch { /* the server restarts: try again */ }
    if (this.pollTimer === null) this.schedulePoll();
  }

  schedulePoll(ms = ["running", "stopping"].includes(this.status.state) ? POLL_MS : IDLE_POLL_MS) {
    clearTimeout(this.pollTimer);
    this.pollTimer = setTimeout(() => this.poll(), ms);
  }

  pollSoon() {
    this.schedulePoll(0);
  }

  renderStatus() {
    const s = this.status;
    this.progressBox.dataset.state = s.state;
    this.progress.value = s.total ? s.done / s.total : 0;
    if (s.state === "idle") { this.progressText.textContent = "idle"; return; }
    const eta = s.eta_s != null && s.state === "running" ? ` · ~${Math.round(s.eta_s)} s left` : "";
    this.progressText.textContent = `${s.study}: ${s.state} ${s.done}/${s.total}${eta} · ${s.where || ""}${s.error ? ` · ${s.error}` : ""}`;
  }

  async refreshStudies(select) {
    try {
      const studies = await api.raw("GET", "/api/tune/studies");
      const keep = select || this.studySel.value;
      this.studySel.replaceChildren(...studies.map((s) => h("option", { value: s.name, selected: s.name === keep }, `${s.name} (${s.complete})`)));
      if (studies.length) await this.showStudy(this.studySel.value);
    } catch (err) { toast(`studies: ${err.message}`, "error"); }
  }

  async showStudy(name) {
    if (!name) return;
    try {
      const [study, trials] = await Promise.all([api.raw("GET", `/api/tune/studies/${encodeURIComponent(name)}`),
        api.raw("GET", `/api/tune/studies/${encodeURIComponent(name)}/trials`)]);
      this.study = study;
      this.trials = trials;
      this.render();
    } catch (err) { toast(`study ${name}: ${err.message}`, "error"); }
  }

  render() {
    const st = this.study;
    const objs = st.spec.objectives.map((o) => o.metric);
    const xo = objs[0], yo = objs[objs.length - 1];
    const one = objs.length === 1;
    const xy = (p) => ({ number: p.number, x: one ? p.number + 1 : p.values?.[xo], y: p.values?.[one ? xo : yo], feasible: p.feasible });
    const bv = st.baseline?.values;
    this.plot.selected = this.selected;
    this.plot.set({ trials: this.trials.filter((p) => p.values).map(xy), front: st.front.map(xy), line: objs.length === 2,
      base: bv && !one ? { x: bv[0], y: bv[bv.length - 1] } : null, xLabel: one ? "trial" : xo, yLabel: one ? xo : yo });
    this.info.textContent = `${st.summary} · ${st.complete} trials, ${st.front.length} on the front` +
      (st.spec.robust.length ? " · worst case over the plants (mean in the table)" : "");
    const dims = st.spec.space.map((d) => d.name);
    this.thead.replaceChildren(h("tr", {}, ...["#", ...dims, ...objs].map((t) => h("th", {}, t))));
    const rows = st.front.map((p) => h("tr", { class: p.number === this.selected ? "selected" : "", "data-trial": p.number, onclick: () => this.pick(p.number) },
      h("td", {}, String(p.number)), ...dims.map((d) => h("td", { class: "num" }, fmt(p.params[d], 4))),
      ...objs.map((m) => h("td", { class: "num", title: st.spec.robust.length ? `mean ${fmt(p.mean?.[m], 4)}` : "" }, fmt(p.values[m], 3)))));
    if (st.baseline) {
      rows.push(h("tr", { class: "baseline" }, h("td", {}, "preset"), ...dims.map(() => h("td", {}, "")),
        ...objs.map((m) => h("td", { class: "num" }, fmt(st.baseline.worst[m], 3)))));
    }
    this.tbody.replaceChildren(...rows);
  }

  // -- a point ------------------------------------------------------------------------------
  async pick(number) {
    this.selected = number;
    this.render();
    this.applyBtn.disabled = this.saveBtn.disabled = false;
    this.previewInfo.textContent = `trial ${number}: simulating…`;
    try {
      const prev = await api.raw("GET", `/api/tune/studies/${encodeURIComponent(this.study.name)}/points/${number}/preview`);
      if (this.selected !== number) return;
      this.preview = prev;
      drawPreview(this.previewCanvas, prev);
      const m = (k) => `${fmt(prev.current.metrics[k], 3)} → ${fmt(prev.point.metrics[k], 3)}`;
      this.previewInfo.textContent = `trial ${number}, live gains → point: RMS error ${m("rms_error")} rad · HF torque ${m("hf_torque_rms")} N·m`;
    } catch (err) { this.previewInfo.textContent = err.message; this.applyBtn.disabled = err.status === 422; }
  }

  askApply() {
    const number = this.selected;
    const prev = this.preview && this.preview.trial === number ? this.preview : null;
    this.dialogTitle.textContent = `Apply trial ${number} to the live loop?`;
    const gains = prev ? prev.gains : {};
    this.dialogText.replaceChildren(
      h("table", { class: "mini" }, h("thead", {}, h("tr", {}, h("th", {}, "gain"), h("th", {}, "now"), h("th", {}, "new"))),
        h("tbody", {}, ...Object.entries(gains).map(([k, v]) => h("tr", {}, h("td", {}, k), h("td", { class: "num" }, fmt(prev.current_gains[k], 4)), h("td", { class: "num" }, fmt(v, 4)))))),
      h("div", { class: "hint" }, "within the limits, as PATCH /api/params; logged as a parameter change"));
    this.pending = () => this.apply(number);
    this.dialog.showModal();
  }

  async apply(number) {
    try {
      const r = await api.raw("POST", `/api/tune/studies/${encodeURIComponent(this.study.name)}/points/${number}/apply`);
      this.result.textContent = `applied trial ${number}: ${Object.entries(r.applied).map(([k, v]) => `${k} = ${fmt(v, 4)}`).join(", ")}`;
      toast(`trial ${number} applied`, "ok");
    } catch (err) { this.result.textContent = err.message; toast(err.message, "error"); }
  }

  async savePoint() {
    const name = this.profileName.value.trim();
    try {
      const r = await api.raw("POST", `/api/tune/studies/${encodeURIComponent(this.study.name)}/points/${this.selected}/save`, { name });
      this.result.textContent = `saved gain profile ${r.profile}`;
      await this.loadProfiles();
    } catch (err) { this.result.textContent = err.message; }
  }

  // -- gain profiles --------------------------------------------------------------------------
  async loadProfiles() {
    try {
      const profs = await api.raw("GET", "/api/profiles?kind=gains");
      this.profBody.replaceChildren(...profs.map((p) => h("tr", { "data-profile": p.name },
        h("td", {}, p.name), h("td", { class: "num" }, String(Object.keys(p.gains || {}).length)),
        h("td", {}, new Date(p.created * 1000).toLocaleString()), h("td", {}, p.notes || ""),
        h("td", {}, h("button", { type: "button", class: "btn btn-small", onclick: () => this.askLoad(p) }, "Load")))));
      for (const sel of [this.diffA, this.diffB]) {
        const keep = sel.value;
        sel.replaceChildren(...profs.map((p) => h("option", { value: p.name, selected: p.name === keep }, p.name)));
      }
      if (profs.length > 1 && this.diffA.value === this.diffB.value) this.diffB.selectedIndex = 1;
    } catch (err) { toast(`profiles: ${err.message}`, "error"); }
  }

  async saveLive() {
    try {
      const r = await api.raw("POST", "/api/gains/save", { name: this.liveName.value.trim() });
      toast(`saved the live gains as ${r.profile}`, "ok");
      await this.loadProfiles();
    } catch (err) { toast(err.message, "error"); }
  }

  askLoad(p) {
    this.dialogTitle.textContent = `Load gain profile ${p.name} onto the live loop?`;
    this.dialogText.replaceChildren(h("table", { class: "mini" },
      h("tbody", {}, ...Object.entries(p.gains || {}).map(([k, v]) => h("tr", {}, h("td", {}, k), h("td", { class: "num" }, fmt(v, 4)))))));
    this.pending = async () => {
      try {
        await api.raw("POST", `/api/gains/${encodeURIComponent(p.name)}/load`);
        toast(`loaded ${p.name}`, "ok");
      } catch (err) { toast(err.message, "error"); }
    };
    this.dialog.showModal();
  }

  async diff() {
    try {
      const rows = await api.raw("GET", `/api/gains/diff/${encodeURIComponent(this.diffA.value)}/${encodeURIComponent(this.diffB.value)}`);
      this.diffBody.replaceChildren(...(rows.length ? rows.map((r) => h("tr", {}, h("td", {}, r.field), h("td", { class: "num" }, fmt(r.a, 4)), h("td", { class: "num" }, fmt(r.b, 4))))
        : [h("tr", {}, h("td", { colspan: 3 }, "the same gains"))]));
    } catch (err) { toast(err.message, "error"); }
  }
}
