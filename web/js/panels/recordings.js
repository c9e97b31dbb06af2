// Recordings (start/stop with a name and notes, list, download as MCAP / CSV / Parquet, delete)
// and experiments (run a preset on the live loop, recorded; list the runs and their metrics).
// REST: /api/recordings*, /api/experiments* (docs/api.md); export: ?format=csv|parquet
// (docs/recordings.md).

import { api, newestAnswers, session } from "../core/api.js";
import { $, fmt, h, toast } from "../core/ui.js";

const MB = 1024 * 1024;

// what the download menu offers: [label, ?format=, file suffix, hint]
const DOWNLOADS = [
  ["MCAP", null, ".mcap", "the recording itself: Foxglove, PlotJuggler, any MCAP reader (docs/recordings.md)"],
  ["CSV", "csv", ".csv", "every sample, one column per signal, units in the header row"],
  ["Parquet", "parquet", ".parquet", "every sample, one column per signal, units and metadata in the file"],
];

function size(bytes) {
  if (bytes === null || bytes === undefined) return "–";
  return bytes >= MB ? `${fmt(bytes / MB, 3)} MB` : `${fmt(bytes / 1024, 3)} kB`;
}

export class RecordingsPanel {
  constructor(root) {
    this.root = root;
    root.classList.remove("stub");
    root.replaceChildren(
      h("h2", { id: "rec-title" }, "Recordings ", h("span", { class: "hint" }, "every 2 kHz sample: MCAP, CSV, Parquet")),
      h("form", { class: "rec-form", onsubmit: (e) => { e.preventDefault(); this.toggle(); } },
        this.name = h("input", { type: "text", placeholder: "name", "aria-label": "recording name", maxlength: 200,
          value: `run-${new Date().toISOString().slice(0, 16).replace(/[:T]/g, "")}` }),
        this.notes = h("input", { type: "text", placeholder: "notes", "aria-label": "notes", maxlength: 10000 }),
        this.button = h("button", { type: "submit", class: "btn btn-primary", id: "rec-toggle" }, "Record"),
        this.noteBtn = h("button", { type: "button", class: "btn", onclick: () => this.annotate(), disabled: true },
          "Note")),
      this.state = h("div", { class: "hint", id: "rec-state" }, "not recording"),
      h("table", { class: "mini" },
        h("thead", {}, h("tr", {}, ...["file", "duration s", "samples", "drops", "size", ""].map((t) => h("th", {}, t)))),
        this.body = h("tbody", { id: "rec-list" })),
    );
    this.active = null;
    this.openMenu = null; // the recording whose download menu is open (kept across refreshes)
    document.addEventListener("click", (e) => {
      if (this.openMenu && !e.target.closest?.(".dl-menu")) { this.openMenu = null; this.closeMenus(); }
    });
    document.addEventListener("scroll", () => {
      if (this.openMenu) { this.openMenu = null; this.closeMenus(); }
    }, true);
    this.list = newestAnswers((data) => this.show(data));  // an answer older than the one shown is dropped
    this.refresh();
    setInterval(() => this.refresh(), 2000);
  }

  async toggle() {
    try {
      if (this.active) {
        const r = await call("POST", "/api/recordings/stop");
        toast(`saved ${r.name}: ${r.samples} samples, ${r.drops} dropped`, r.drops ? "error" : "ok");
      } else {
        const r = await call("POST", "/api/recordings/start", { name: this.name.value, notes: this.notes.value });
        toast(`recording ${r.name}`, "ok");
      }
    } catch (err) {
      toast(err.message, "error");
    }
    this.refresh();
  }

  async annotate() {
    const text = this.notes.value.trim();
    if (!text) { toast("type the note into the notes field", "info"); return; }
    try {
      await call("POST", "/api/recordings/annotate", { text });
      toast("note added", "ok");
      this.notes.value = "";
    } catch (err) {
      toast(err.message, "error");
    }
  }

  async remove(name) {
    try {
      await call("DELETE", `/api/recordings/${encodeURIComponent(name)}`);
      toast(`deleted ${name}`, "info");
    } catch (err) {
      toast(err.message, "error");
    }
    this.refresh();
  }

  closeMenus(except = null) {
    for (const d of this.body.querySelectorAll("details.dl-menu")) if (d !== except) d.open = false;
  }

  downloadMenu(name) {
    const stem = name.replace(/\.mcap$/, "");
    const path = `/api/recordings/${encodeURIComponent(name)}`;
    const menu = h("details", { class: "dl-menu", open: this.openMenu === name },
      h("summary", { class: "btn btn-small", title: "download this recording", "aria-label": `download ${name}` },
        "download ▾"),
      h("div", { class: "dl-items", role: "menu" }, ...DOWNLOADS.map(([label, format, suffix, hint]) =>
        h("a", { role: "menuitem", href: session.withQuery(path, format ? { format } : {}), download: stem + suffix,
          title: hint, dataset: { format: format || "mcap" },
          onclick: () => { this.openMenu = null; setTimeout(() => { menu.open = false; }, 0); } },
          label, h("span", { class: "hint" }, format ? ` ${suffix}` : " .mcap")))));
    menu.addEventListener("toggle", () => {
      if (menu.open) {
        this.openMenu = name;
        this.closeMenus(menu);
        placeMenu(menu);
      } else if (this.openMenu === name) this.openMenu = null;
    });
    return menu;
  }

  async refresh() {
    try { await this.list("GET", "/api/recordings"); } catch { /* the server restarts: the next refresh */ }
  }

  show(data) {
    this.active = data.active;
    this.button.textContent = this.active ? "Stop" : "Record";
    this.button.classList.toggle("btn-danger", !!this.active);
    this.noteBtn.disabled = !this.active;
    const cur = data.recordings.find((r) => r.name === this.active);
    this.state.textContent = this.active
      ? `● recording ${this.active}: ${cur?.samples ?? 0} samples, ${cur?.drops ?? 0} dropped`
      : "not recording";
    this.state.classList.toggle("rec-on", !!this.active);
    this.body.replaceChildren(...data.recordings.map((r) => h("tr", { dataset: { name: r.name } },
      h("td", { title: r.notes || r.error || "" }, r.recording ? `● ${r.name}` : r.name),
      h("td", {}, fmt(r.duration_s, 3)), h("td", {}, r.samples ?? "–"),
      h("td", { class: r.drops ? "bad" : "" }, r.drops ?? "–"), h("td", {}, size(r.size_bytes)),
      h("td", {},
        r.recording || r.error ? "" : this.downloadMenu(r.name),
        r.recording ? "" : h("button", { type: "button", class: "btn btn-small", onclick: () => this.remove(r.name) },
          "delete")))));
    const open = this.body.querySelector("details.dl-menu[open]");
    if (open) placeMenu(open);
  }
}

export class ExperimentsPanel {
  constructor(root) {
    this.root = root;
    root.classList.remove("stub");
    root.replaceChildren(
      h("h2", { id: "exp-title" }, "Experiments ", h("span", { class: "hint" }, "a preset on the live loop, recorded")),
      h("form", { class: "rec-form", onsubmit: (e) => { e.preventDefault(); this.run(); } },
        this.preset = h("select", { "aria-label": "experiment preset" }),
        this.duration = h("input", { type: "number", min: 0.5, max: 3600, step: 0.5, value: 20,
          "aria-label": "duration s", title: "duration, s" }),
        h("label", { class: "hint" }, this.record = h("input", { type: "checkbox", checked: true }), " record"),
        this.button = h("button", { type: "submit", class: "btn btn-primary", id: "exp-run" }, "Run")),
      this.state = h("div", { class: "hint", id: "exp-state" }, ""),
      h("table", { class: "mini" },
        h("thead", {}, h("tr", {}, ...["run", "state", "rms error", "in window", "HF torque N·m", "peak N·m", "recording"]
          .map((t) => h("th", {}, t)))),
        this.body = h("tbody", { id: "exp-list" })),
    );
    api.presets().then((ps) => {
      this.preset.replaceChildren(...ps.map((p) => h("option", { value: p.name, title: p.description }, p.name)));
    }).catch(() => {});
    this.list = newestAnswers((runs) => this.show(runs));  // an answer older than the one shown is dropped
    this.refresh();
    this.timer = setInterval(() => this.refresh(), 3000);
  }

  async run() {
    try {
      const r = await call("POST", "/api/experiments", {
        preset: this.preset.value, duration_s: Number(this.duration.value), record: this.record.checked, wait: false,
      });
      toast(`running ${r.name} (${r.id})`, "ok");
    } catch (err) {
      toast(err.message, "error");
    }
    this.refresh();
  }

  async refresh() {
    try { await this.list("GET", "/api/experiments"); } catch { /* the server restarts: the next refresh */ }
  }

  show(runs) {
    const running = runs.find((r) => r.state === "running" || r.state === "starting");
    this.button.disabled = !!running;
    this.state.textContent = running ? `running ${running.name}: ${Math.round(running.progress * 100)} %` : "";
    const unit = (r) => (r.mode === "force" ? "N·m" : "rad");
    this.body.replaceChildren(...runs.map((r) => h("tr", { dataset: { id: r.id } },
      h("td", { title: r.id }, r.name), h("td", { class: r.state === "failed" ? "bad" : "", title: r.error || "" },
        r.state === "running" ? `${Math.round(r.progress * 100)} %` : r.state),
      h("td", {}, r.metrics ? `${fmt(r.metrics.rms_error, 3)} ${unit(r)}` : "–"),
      h("td", {}, r.metrics ? fmt(r.metrics.rms_error_window, 3) : "–"),
      h("td", {}, r.metrics ? fmt(r.metrics.hf_torque_rms, 3) : "–"),
      h("td", {}, r.metrics ? fmt(r.metrics.peak_torque, 3) : "–"),
      h("td", {}, r.recording && r.state === "done"
        ? h("a", { href: session.withQuery(`/api/recordings/${encodeURIComponent(r.recording)}`), download: r.recording },
          r.recording) : (r.recording || "–")))));
    clearInterval(this.timer);
    this.timer = setInterval(() => this.refresh(), running ? 500 : 3000);
  }
}

// The menu floats over the page (position: fixed), below its button or above it when the
// window ends first: the panel's card scrolls (overflow: auto) and would clip it.
function placeMenu(menu) {
  const items = menu.querySelector(".dl-items");
  const r = menu.querySelector("summary").getBoundingClientRect();
  items.style.right = `${Math.max(4, window.innerWidth - r.right)}px`;
  const below = r.bottom + 2 + items.offsetHeight <= window.innerHeight;
  items.style.top = below ? `${r.bottom + 2}px` : "";
  items.style.bottom = below ? "" : `${window.innerHeight - r.top + 2}px`;
}

// the REST helper of api.js, for these endpoints
async function call(method, path, body) {
  return api.raw(method, path, body);
}

export function mountRecordings() {
  const rec = $("#recordings");
  const exp = $("#experiments");
  return { recordings: rec && new RecordingsPanel(rec), experiments: exp && new ExperimentsPanel(exp) };
}
