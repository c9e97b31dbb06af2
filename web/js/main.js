// SEA Lab panel: wires the stream, the plots, the editors and the header controls.

import { BucketRing } from "./ring.js";
import { StreamClient } from "./stream.js";
import { PlotPanel, STREAM_SIGNALS, RING_SIGNALS, deriveSignals } from "./plots.js";
import { ReferenceEditor } from "./reference.js";
import { GainsPanel } from "./gains.js";
import { Controls } from "./controls.js";
import { ViserPane } from "./viser.js";
import { $, fmt, toast } from "./ui.js";
import { mountRecordings } from "./recordings.js";

const params = new URLSearchParams(location.search);
/** Window length (s) -> buckets per second of loop time: ~2000 buckets per window, each a
 * whole number of 2 kHz ticks (the min/max per bucket keeps chattering visible). */
const BUCKETS_PER_S = { 2: 1000, 5: 400, 10: 200, 20: 100 };
const RATE_HZ = +(params.get("rate") || 60);      // frames per second asked from the server
const RING_CAPACITY = 32768;                       // buckets per signal kept in the browser

const ring = new BucketRing(RING_SIGNALS, RING_CAPACITY);
const only = params.get("plots") ? params.get("plots").split(",") : null;   // e.g. ?plots=position,error
const plots = new PlotPanel($("#plots"), ring, { only });
const controls = new Controls();
const gains = new GainsPanel($("#gains"));
const reference = new ReferenceEditor($("#reference"));
const viser = new ViserPane($("#viser"));

let lastWsStatus = 0;
let lastCmdVersion = null;
controls.onStatus = (st) => {
  reference.setKindFromMode(st.mode);
  if (lastCmdVersion !== null && st.cmd_version !== lastCmdVersion) gains.refresh();
  lastCmdVersion = st.cmd_version;
};
controls.onPreset = () => gains.refresh();

const stream = new StreamClient({
  signals: STREAM_SIGNALS,
  rateHz: RATE_HZ,
  bucketsPerS: BUCKETS_PER_S[plots.windowS],
  onFrame: (frame) => {
    ring.pushFrame(deriveSignals(frame));
    plots.noteFrame(frame.arrival, frame.seq);
  },
  onStatus: (st) => {
    lastWsStatus = performance.now();
    controls.update(st);
  },
  onState: (state, detail) => {
    const el = $("#h-stream");
    el.dataset.state = state;
    el.textContent = { connecting: "stream connecting…", open: "stream live", closed: "stream closed", error: "stream error" }[state];
    if (detail) toast(`stream: ${detail}`, "error");
  },
});
stream.start();

// GET /api/status whenever the stream's status frames are not arriving
setInterval(() => {
  if (performance.now() - lastWsStatus > 1500) controls.poll();
}, 1000);
controls.poll();
controls.loadPresets();
gains.load().catch((err) => { $("#gains-error").textContent = `parameters: ${err.message}`; });

// -- plot toolbar ------------------------------------------------------------------------
const winSel = $("#window-select");
winSel.value = String(plots.windowS);
function setWindow(s) {
  plots.setWindow(s);
  winSel.value = String(s);
  stream.resubscribe({ bucketsPerS: BUCKETS_PER_S[s] });
}
winSel.addEventListener("change", () => setWindow(+winSel.value));
const pauseBtn = $("#pause");
pauseBtn.addEventListener("click", () => plots.setPaused(!plots.paused));
$("#reset-zoom").addEventListener("click", () => plots.resetZoom());
plots.onStateChange = () => {
  pauseBtn.setAttribute("aria-pressed", String(plots.paused));
  pauseBtn.textContent = plots.paused ? "▶ Resume" : "❚❚ Pause";
  $("#reset-zoom").disabled = !plots.zoom;
  $("#plots").dataset.live = String(plots.live);
  $("#plot-state").textContent = plots.zoom ? "zoomed (double-click: back to live)" : plots.paused ? "paused" : "live";
};
plots.onStateChange();

// stream/draw figures, twice a second
setInterval(() => {
  const s = plots.summary();
  const st = stream.stats;
  $("#plot-stats").textContent =
    `${fmt(s.redraw_fps, 3)} fps · draw ${fmt(s.draw_ms_p50, 2)} ms · frame→paint p95 ${fmt(s.paint_latency_ms_p95, 2)} ms · ` +
    `${st.ticksPerBucket || "–"} ticks/bucket · lost ${st.lost}`;
}, 500);

// -- keyboard ------------------------------------------------------------------------------
function typing(el) {
  return el && (el.isContentEditable || ["INPUT", "TEXTAREA", "SELECT"].includes(el.tagName)) && el.type !== "range" && el.type !== "checkbox";
}
document.addEventListener("keydown", (e) => {
  if (e.key === "Escape" && !typing(document.activeElement)) { e.preventDefault(); controls.estop(); return; }
  if (typing(document.activeElement) || e.ctrlKey || e.metaKey || e.altKey) return;
  const winKeys = { 1: 2, 2: 5, 3: 10, 4: 20 };
  if (e.key === " " || e.key === "p") { e.preventDefault(); plots.setPaused(!plots.paused); }
  else if (e.key === "r") plots.resetZoom();
  else if (winKeys[e.key]) setWindow(winKeys[e.key]);
  else if (e.key === "?") $("#shortcuts").toggleAttribute("open");
});

const lower = mountRecordings();

// for the browser tests and server/bench_panel.py
window.__sealab = { ring, plots, stream, controls, gains, reference, viser, lower, summary: () => ({ ...plots.summary(), stream: { ...stream.stats } }) };
