// Header controls: loop health, mode switch, enable/disable, presets, emergency stop, faults.

import { api } from "../core/api.js";
import { h, fmt, toast, $ } from "../core/ui.js";

export class Controls {
  constructor() {
    this.status = null;
    this.statusAt = 0;
    this.onPreset = () => {};
    this.estopBtn = $("#estop");
    this.estopBtn.addEventListener("click", () => this.estop());
    $("#fault-clear").addEventListener("click", () => this.clearFault());
    for (const b of document.querySelectorAll("#mode-switch [data-mode]")) {
      b.addEventListener("click", () => this.setMode(b.dataset.mode));
    }
    $("#btn-enable").addEventListener("click", () => this.run(api.enable(), "torque enabled"));
    $("#btn-disable").addEventListener("click", () => this.run(api.disable(), "torque disabled"));
    this.presetSel = $("#preset-select");
    this.presetSel.addEventListener("change", () => this.describePreset());
    $("#preset-run").addEventListener("click", () => this.runPreset());
    $("#take-control").addEventListener("click", () => this.takeControl());
    window.addEventListener("sealab:lease-refused", () => {
      this.pollControl();
      toast("another panel holds control: use “Take control” in the status bar to act from here", "error", 6000);
    });
    this.pollControl();
    this.controlTimer = setInterval(() => this.pollControl(), 2000);
  }

  /** The control lease (GET /api/control): who may act. Hidden if the server has none. */
  async pollControl() {
    let c;
    try {
      c = await api.control();
    } catch (err) {
      if (err.status === 404) { clearInterval(this.controlTimer); $("#h-control").hidden = true; }
      return;
    }
    const el = $("#h-control");
    el.hidden = false;
    const other = c.holder && !c.you_hold;
    el.dataset.state = c.you_hold ? "you" : other ? "other" : "free";
    const since = c.since ? new Date(c.since * 1000).toLocaleTimeString() : "";
    $("#h-control-who").textContent = c.you_hold ? "this panel" : other ? `another panel (since ${since})` : "free";
    $("#take-control").hidden = !other;
  }

  async takeControl() {
    await this.run(api.takeControl(), "this panel now holds control");
    this.pollControl();
  }

  async run(promise, okMsg) {
    try {
      const res = await promise;
      if (okMsg) toast(okMsg, "ok", 2000);
      this.poll();
      return res;
    } catch (err) {
      toast(err.message, "error", 6000);
      return null;
    }
  }

  async estop() {
    // no confirmation: stopping must be one action; the loop latches ESTOP and zeroes torque
    this.estopBtn.classList.add("pressed");
    try {
      await api.estop();
      toast("EMERGENCY STOP latched: torque zero", "error", 5000);
    } catch (err) {
      toast(`E-stop request failed: ${err.message}`, "error", 10000);
    } finally {
      setTimeout(() => this.estopBtn.classList.remove("pressed"), 300);
      this.poll();
    }
  }

  clearFault() { return this.run(api.clearFault(), "fault cleared (mode idle)"); }

  setMode(mode) { return this.run(api.setMode(mode), `mode ${mode}`); }

  async loadPresets() {
    try {
      this.presets = await api.presets();
    } catch (err) {
      this.presets = [];
      toast(`presets: ${err.message}`, "error");
    }
    this.presetSel.replaceChildren(h("option", { value: "" }, "preset…"),
      ...this.presets.map((p) => h("option", { value: p.name }, `${p.name} (${p.mode})`)));
    this.describePreset();
  }

  describePreset() {
    const p = (this.presets || []).find((x) => x.name === this.presetSel.value);
    $("#preset-run").disabled = !p;
    $("#preset-desc").textContent = p
      ? `${p.description}${p.claim ? ` — paper: ${p.claim}` : ""}${p.duration_s ? ` (${p.duration_s} s)` : ""}`
      : "";
  }

  async runPreset() {
    const name = this.presetSel.value;
    if (!name) return;
    const keep = !$("#preset-keep-label").hidden && $("#preset-keep").checked;
    const res = await this.run(api.runPreset(name, undefined, keep ? false : null),
      keep ? `preset ${name}: approaching its start` : `preset ${name} started`);
    if (res !== null) this.onPreset(name);
  }

  async poll() {
    try {
      this.update(await api.status());
    } catch (err) {
      this.update(null, err.message);
    }
  }

  /** Show a status object (from the WS status frames or GET /api/status). */
  update(st, error) {
    const health = $("#health");
    if (!st) {
      health.dataset.state = "down";
      $("#h-alive").textContent = error ? `server: ${error}` : "no status";
      return;
    }
    this.status = st;
    this.statusAt = performance.now();
    const fault = st.fault || { bits: 0, names: [], reason: "" };
    const faulted = !!fault.bits;
    health.dataset.state = !st.alive ? "down" : faulted ? "fault" : "ok";
    $("#h-alive").textContent = st.alive ? `loop alive · ${st.backend ?? "?"} @ ${fmt(st.tick_rate_hz, 4)} Hz` : "loop NOT alive";
    const tm = st.timing || {};
    $("#h-late").textContent = `${fmt(tm.lateness_p50_us)} / ${fmt(tm.lateness_p99_us)} / ${fmt(tm.lateness_max_us)} µs`;
    $("#h-compute").textContent = `${fmt(tm.compute_p50_us)} / ${fmt(tm.compute_p99_us)} µs`;
    $("#h-miss").textContent = `${tm.overruns ?? "–"}${tm.missed_window != null ? ` (${tm.missed_window} in 2 s)` : ""}`;
    $("#h-miss").classList.toggle("warn", (tm.missed_window || 0) > 0);
    $("#h-time").textContent = st.t_s != null ? `${st.t_s.toFixed(1)} s` : "–";
    $("#h-preset").textContent = st.preset ? (typeof st.preset === "string" ? st.preset : st.preset.name) : "–";
    $("#h-fault").textContent = faulted ? fault.names.join(", ") : "none";
    this.showPhase(st.approach);
    $("#preset-keep-label").hidden = !st.simulator;
    // fault banner
    const banner = $("#fault-banner");
    banner.hidden = !faulted;
    if (faulted) {
      $("#fault-names").textContent = fault.names.join(", ") || `bits 0x${fault.bits.toString(16)}`;
      $("#fault-reason").textContent = fault.reason || "";
    }
    document.body.classList.toggle("faulted", faulted);
    // mode
    for (const b of document.querySelectorAll("#mode-switch [data-mode]")) {
      b.setAttribute("aria-pressed", String(b.dataset.mode === st.mode));
      b.disabled = faulted;
    }
    $("#btn-enable").hidden = st.enabled !== false;
    $("#btn-disable").hidden = st.enabled === false;
    this.onStatus?.(st);
  }

  /** The start phase (status.approach): shown while an experiment approaches its start, and
   * when the approach failed (with its reason); hidden while idle or running. */
  showPhase(ap) {
    const el = $("#h-phase");
    const phase = ap?.phase ?? "idle";
    const active = !["idle", "run"].includes(phase);
    el.hidden = !active;
    el.dataset.phase = phase;
    if (!active) return;
    const label = { move: "moving to start", settle: "settling", contact: "seeking contact", force: "force ramp",
      failed: "FAILED" }[phase] ?? phase;
    $("#h-phase-name").textContent = ap.error ? `${label}: ${ap.error}` : label;
    $("#h-phase-progress").value = ap.progress ?? 0;
  }
}
