// The viser 3D view, embedded from /viser/ on the same server; a placeholder (with retry)
// while it does not answer.  "Hide" unloads it (software WebGL costs a whole core); the
// choice is remembered, and ?viser=0 starts with it hidden.

import { $ } from "../core/ui.js";
import { session } from "../core/api.js";

const KEY = "sealab.viser.hidden";

export class ViserPane {
  constructor(root, url = "/viser/") {
    this.root = root;
    this.url = session.withQuery(url);
    this.frame = $("#viser-frame", root);
    this.placeholder = $("#viser-placeholder", root);
    this.toggleBtn = $("#viser-toggle", root);
    $("#viser-retry", root).addEventListener("click", () => this.check());
    $("#viser-open", root).href = this.url;
    this.toggleBtn.addEventListener("click", () => this.setHidden(!this.hidden));
    const q = new URLSearchParams(location.search).get("viser");
    let hidden = false;
    try { hidden = localStorage.getItem(KEY) === "1"; } catch { /* private mode */ }
    if (q !== null) hidden = q === "0";
    this.setHidden(hidden);
  }

  setHidden(hidden) {
    this.hidden = hidden;
    try { localStorage.setItem(KEY, hidden ? "1" : "0"); } catch { /* ignore */ }
    this.toggleBtn.textContent = hidden ? "Show" : "Hide";
    this.toggleBtn.setAttribute("aria-pressed", String(!hidden));
    clearTimeout(this.timer);
    if (hidden) {
      this.frame.removeAttribute("src");
      this.setState("hidden", "3D view hidden (it renders in software here and costs CPU).");
    } else {
      this.check();
    }
  }

  async check() {
    if (this.hidden) return;
    this.setState("loading", "connecting to the 3D view…");
    let ok = false;
    let why = "";
    try {
      const res = await fetch(this.url, { method: "GET", cache: "no-store", headers: session.headers() });
      ok = res.ok && (res.headers.get("content-type") || "").includes("html");
      why = ok ? "" : `${this.url} answered HTTP ${res.status}`;
    } catch (err) {
      why = `${this.url} unreachable (${err.message || err})`;
    }
    if (this.hidden) return;
    if (!ok) {
      this.setState("missing", `3D view not available: ${why}. Retrying every 5 s.`);
      clearTimeout(this.timer);
      this.timer = setTimeout(() => this.check(), 5000);
      return;
    }
    this.frame.addEventListener("load", () => { if (!this.hidden) this.setState("loaded"); }, { once: true });
    this.frame.src = this.url;
  }

  setState(state, text = "") {
    this.root.dataset.state = state;
    this.placeholder.hidden = state === "loaded";
    this.frame.hidden = state !== "loaded";
    $("#viser-msg", this.root).textContent = text;
    $("#viser-retry", this.root).hidden = state === "hidden" || state === "loaded";
  }
}
