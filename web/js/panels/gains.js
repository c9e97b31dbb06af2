// Gains: one slider + typed entry per tunable parameter, limits from GET /api/params.
// Edits are staged (highlighted) until Apply (PATCH /api/params, Enter in a field);
// Revert returns to the values the loop runs with.  422 messages appear next to their field.

import { api, ApiError } from "../core/api.js";
import { h, fmt, toast } from "../core/ui.js";

const SLIDER_STEPS = 1000;   // resolution of a log-scale slider
const GROUP_ORDER = ["position", "force", "observer", "sensors", "safety"];

/** Slider position <-> value, linear or logarithmic (a log slider whose min is 0 maps its
 * first notch to 0 and the rest to [max(step, max/1e4), max] logarithmically). */
export function makeScale(lim) {
  if (!lim.log) {
    return {
      attrs: { min: lim.min, max: lim.max, step: lim.step || "any" },
      toSlider: (v) => v,
      fromSlider: (s) => +s,
    };
  }
  const lo = lim.min > 0 ? lim.min : Math.max(lim.step || 0, lim.max * 1e-4);
  const zeroNotch = !(lim.min > 0);
  const a = Math.log10(lo);
  const b = Math.log10(lim.max);
  const first = zeroNotch ? 1 : 0;
  return {
    attrs: { min: 0, max: SLIDER_STEPS, step: 1 },
    toSlider: (v) => {
      if (zeroNotch && v < lo) return 0;
      const x = (Math.log10(Math.max(v, lo)) - a) / (b - a);
      return first + Math.round(x * (SLIDER_STEPS - first));
    },
    fromSlider: (s) => {
      s = +s;
      if (zeroNotch && s === 0) return 0;
      const x = (s - first) / (SLIDER_STEPS - first);
      return snap(10 ** (a + x * (b - a)), lim.step);
    },
  };
}

function snap(v, step) {
  // 3 significant digits, on the step grid
  let r = +v.toPrecision(3);
  if (step) r = +(Math.round(r / step) * step).toPrecision(6);
  return r;
}

export class GainsPanel {
  constructor(root) {
    this.root = root;
    this.values = {};     // as the loop runs them
    this.staged = {};     // name -> edited value
    this.rows = {};
    this.body = h("div", { class: "gains-body" });
    this.applyBtn = h("button", { type: "button", class: "btn btn-primary", id: "gains-apply", disabled: true,
      title: "Apply the highlighted changes (Enter)", onclick: () => this.apply() }, "Apply");
    this.revertBtn = h("button", { type: "button", class: "btn", id: "gains-revert", disabled: true,
      title: "Back to the values in the loop (Esc in a field)", onclick: () => this.revert() }, "Revert");
    this.msg = h("div", { class: "field-error", id: "gains-error" });
    root.append(this.body, this.msg, h("div", { class: "row gains-foot" }, h("span", { class: "hint", id: "gains-dirty" }), h("span", { class: "grow" }), this.revertBtn, this.applyBtn));
  }

  async load() {
    const res = await api.params();
    this.limits = res.limits || {};
    this.choices = res.choices || {};   // {name: [allowed values]} (switching laws, variants, flags)
    this.values = res.values || {};
    this.render();
  }

  render() {
    this.body.replaceChildren();
    this.rows = {};
    const names = Object.keys(this.values);
    const groups = {};
    for (const n of names) {
      const g = this.limits[n]?.group || n.split(".")[0];
      (groups[g] ||= []).push(n);
    }
    const order = [...GROUP_ORDER.filter((g) => groups[g]), ...Object.keys(groups).filter((g) => !GROUP_ORDER.includes(g))];
    for (const g of order) {
      const fs = h("fieldset", { class: "gain-group" }, h("legend", {}, g));
      // numeric sliders first, then the choices
      const sorted = groups[g].slice().sort((x, y) => (this.limits[x] ? 0 : 1) - (this.limits[y] ? 0 : 1));
      for (const n of sorted) fs.append(this.row(n));
      this.body.append(fs);
    }
  }

  row(name) {
    const lim = this.limits[name];
    const v = this.values[name];
    const err = h("div", { class: "field-error", dataset: { field: name } });
    const id = `gain-${name.replace(/\W/g, "-")}`;
    let row;
    if (lim && typeof v === "number") {
      const sc = makeScale(lim);
      const slider = h("input", { type: "range", id: `${id}-slider`, "aria-label": `${lim.label} slider`, ...sc.attrs, dataset: { name } });
      const num = h("input", { type: "number", id, min: lim.min, max: lim.max, step: lim.step || "any", dataset: { name }, "aria-label": lim.label });
      slider.value = sc.toSlider(v);
      num.value = v;
      slider.addEventListener("input", () => { const x = sc.fromSlider(slider.value); num.value = x; this.stage(name, x); });
      num.addEventListener("input", () => {
        const x = parseFloat(num.value);
        if (Number.isFinite(x)) { slider.value = sc.toSlider(x); this.stage(name, x); }
      });
      this.fieldKeys(num, name);
      row = h("div", { class: "gain", dataset: { name } },
        h("label", { for: id, class: "gain-label", title: name }, lim.label),
        slider, num, h("span", { class: "unit" }, lim.unit || ""),
        h("span", { class: "gain-range" }, `${fmt(lim.min)}–${fmt(lim.max)}${lim.log ? " log" : ""}`), err);
      this.rows[name] = { row, set: (x) => { slider.value = sc.toSlider(x); num.value = x; }, err };
    } else {
      const choices = this.choices?.[name] ?? lim?.choices;
      let input;
      if (Array.isArray(choices)) {
        input = h("select", { id, dataset: { name } }, choices.map((c) => h("option", { value: JSON.stringify(c) }, String(c))));
        input.value = JSON.stringify(v);
        input.addEventListener("change", () => this.stage(name, JSON.parse(input.value)));
      } else if (typeof v === "boolean") {
        input = h("input", { type: "checkbox", id, dataset: { name } });
        input.checked = v;
        input.addEventListener("change", () => this.stage(name, input.checked));
      } else {
        input = h("input", { type: "text", id, dataset: { name }, value: v ?? "" });
        input.addEventListener("input", () => this.stage(name, isNaN(+input.value) || input.value === "" ? input.value : +input.value));
        this.fieldKeys(input, name);
      }
      row = h("div", { class: "gain gain-choice", dataset: { name } },
        h("label", { for: id, class: "gain-label", title: name }, lim?.label || name.split(".").pop()),
        input, h("span", { class: "unit" }, lim?.unit || ""), err);
      this.rows[name] = {
        row, err,
        set: (x) => {
          if (input.type === "checkbox") input.checked = !!x;
          else if (input.tagName === "SELECT") input.value = JSON.stringify(x);
          else input.value = x;
        },
      };
    }
    return row;
  }

  fieldKeys(input, name) {
    input.addEventListener("keydown", (e) => {
      if (e.key === "Enter") { e.preventDefault(); this.apply(); }
      if (e.key === "Escape") { e.preventDefault(); e.stopPropagation(); this.revertOne(name); }
    });
  }

  stage(name, value) {
    if (value === this.values[name]) delete this.staged[name];
    else this.staged[name] = value;
    this.rows[name].row.classList.toggle("dirty", name in this.staged);
    this.rows[name].err.textContent = "";
    this.updateButtons();
  }

  updateButtons() {
    const n = Object.keys(this.staged).length;
    this.applyBtn.disabled = n === 0;
    this.revertBtn.disabled = n === 0;
    this.root.querySelector("#gains-dirty").textContent = n ? `${n} change${n > 1 ? "s" : ""} not applied` : "";
  }

  revertOne(name) {
    delete this.staged[name];
    this.rows[name].set(this.values[name]);
    this.rows[name].row.classList.remove("dirty");
    this.rows[name].err.textContent = "";
    this.updateButtons();
  }

  revert() {
    for (const n of Object.keys(this.staged)) this.revertOne(n);
    this.msg.textContent = "";
  }

  async apply() {
    const set = { ...this.staged };
    if (!Object.keys(set).length) return;
    this.applyBtn.disabled = true;
    this.msg.textContent = "";
    for (const r of Object.values(this.rows)) r.err.textContent = "";
    try {
      const res = await api.patchParams(set);
      this.values = { ...this.values, ...(res.values || {}) };
      for (const n of Object.keys(set)) {
        delete this.staged[n];
        this.rows[n].set(this.values[n]);
        this.rows[n].row.classList.remove("dirty");
        this.rows[n].row.classList.add("applied");
        setTimeout(() => this.rows[n].row.classList.remove("applied"), 900);
      }
      toast(`applied ${Object.keys(set).join(", ")}`, "ok", 2500);
    } catch (err) {
      if (err instanceof ApiError && Object.keys(err.fields).length) {
        const other = [];
        for (const [f, m] of Object.entries(err.fields)) {
          if (this.rows[f]) this.rows[f].err.textContent = m;
          else other.push(`${f === "_" ? "" : `${f}: `}${m}`);
        }
        this.msg.textContent = other.join("; ");
      } else {
        this.msg.textContent = err.message;
      }
    } finally {
      this.updateButtons();
    }
  }

  /** Values changed elsewhere (a preset, another client): refresh the fields not being edited. */
  async refresh() {
    try {
      const res = await api.params();
      this.values = res.values || {};
      for (const [n, v] of Object.entries(this.values)) {
        if (!(n in this.staged) && this.rows[n]) this.rows[n].set(v);
      }
    } catch { /* shown by the health line */ }
  }
}
