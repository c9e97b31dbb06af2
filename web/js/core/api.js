// REST client for docs/api.md. Every call resolves to the parsed JSON body or throws ApiError.
//
// Every request carries this tab's panel id (X-SEALab-Client; the server's control lease:
// one panel acts at a time) and, when the page was opened with ?token=..., the API token.

function makeClientId() {
  const key = "sealab.client";
  try {
    let id = sessionStorage.getItem(key);
    if (!id) {
      id = `panel-${Math.random().toString(36).slice(2, 10)}${Date.now().toString(36).slice(-4)}`;
      sessionStorage.setItem(key, id);
    }
    return id;
  } catch {
    return `panel-${Math.random().toString(36).slice(2, 12)}`;
  }
}

/** This tab's identity and the token (from the page URL), shared by REST, stream and viser. */
export const session = {
  client: makeClientId(),
  token: new URLSearchParams(location.search).get("token") || "",
  /** `path` with ?token= (and extra query params) for URLs the browser opens itself. */
  withQuery(path, extra = {}) {
    const q = new URLSearchParams(extra);
    if (this.token) q.set("token", this.token);
    const qs = q.toString();
    return qs ? `${path}${path.includes("?") ? "&" : "?"}${qs}` : path;
  },
  headers() {
    const h = { "X-SEALab-Client": this.client };
    if (this.token) h.Authorization = `Bearer ${this.token}`;
    return h;
  },
};

export class ApiError extends Error {
  /**
   * @param {number} status HTTP status (0: network error)
   * @param {string} message human-readable summary
   * @param {Object<string,string>} fields field name -> message (from FastAPI 422 `detail[].loc`)
   */
  constructor(status, message, fields = {}) {
    super(message);
    this.status = status;
    this.fields = fields;
  }
}

/** Turn FastAPI's `{"detail": ...}` into a message and a {field: msg} map. */
export function parseDetail(detail) {
  if (typeof detail === "string") return { message: detail, fields: {} };
  if (!Array.isArray(detail)) return { message: JSON.stringify(detail), fields: {} };
  const fields = {};
  const parts = [];
  for (const d of detail) {
    const loc = (d.loc || []).filter((x) => x !== "body");
    // PATCH /api/params: loc ["body", "set", "position.rho_Nm"] -> "position.rho_Nm"
    const key = loc.length ? String(loc[loc.length - 1]) : "_";
    const msg = d.msg || JSON.stringify(d);
    fields[key] = fields[key] ? `${fields[key]}; ${msg}` : msg;
    parts.push(loc.length ? `${loc.join(".")}: ${msg}` : msg);
  }
  return { message: parts.join("; "), fields };
}

async function call(method, path, body) {
  let res;
  try {
    res = await fetch(path, {
      method,
      headers: { ...session.headers(), ...(body === undefined ? {} : { "Content-Type": "application/json" }) },
      body: body === undefined ? undefined : JSON.stringify(body),
    });
  } catch (err) {
    throw new ApiError(0, `network error: ${err.message || err}`);
  }
  const text = await res.text();
  let data = null;
  if (text) {
    try { data = JSON.parse(text); } catch { data = text; }
  }
  if (!res.ok) {
    const { message, fields } = parseDetail(data && typeof data === "object" ? data.detail : data);
    const label = { 401: "not authorised", 403: "forbidden", 409: "refused", 422: "invalid",
      503: "control process not running" }[res.status] || `HTTP ${res.status}`;
    const err = new ApiError(res.status, `${label}: ${message || res.statusText}`, fields);
    // the control lease: another panel acts; the header offers "take control"
    if (res.status === 409 && /another panel holds control/.test(message)) {
      err.lease = true;
      window.dispatchEvent(new CustomEvent("sealab:lease-refused", { detail: message }));
    }
    throw err;
  }
  return data;
}

export const api = {
  status: () => call("GET", "/api/status"),
  state: () => call("GET", "/api/state"),
  signals: () => call("GET", "/api/signals"),
  params: () => call("GET", "/api/params"),
  patchParams: (set) => call("PATCH", "/api/params", { set }),
  setMode: (mode) => call("PUT", "/api/mode", { mode }),
  enable: () => call("POST", "/api/enable"),
  disable: () => call("POST", "/api/disable"),
  estop: () => call("POST", "/api/estop"),
  clearFault: () => call("POST", "/api/fault/clear"),
  putReference: (kind, reference) => call("PUT", "/api/reference", { kind, reference }),
  previewReference: (kind, reference, duration_s) =>
    call("POST", "/api/reference/preview", { kind, reference, ...(duration_s ? { duration_s } : {}) }),
  presets: () => call("GET", "/api/presets"),
  control: () => call("GET", "/api/control"),
  takeControl: () => call("POST", "/api/control/take"),
  releaseControl: () => call("POST", "/api/control/release"),
  // reset: true / false, or null for the backend's default (the simulator resets, an emulated device does not)
  runPreset: (name, settings, reset = null) =>
    call("POST", `/api/presets/${encodeURIComponent(name)}`, { ...(settings ? { settings } : {}), ...(reset === null ? {} : { reset }) }),
  /** Any endpoint (recordings, experiments): same headers and error handling. */
  raw: (method, path, body) => call(method, path, body),
};

/** Requests whose answers replace one another (a status, a list shown whole): the returned
 * function sends one (the arguments of ``api.raw``) and resolves with its answer, and gives
 * the answer to ``apply`` unless the answer of a request sent after it was applied already.
 * A poll under way when the user acts would otherwise, on return, show the state from before
 * the action over the action's own answer. */
export function newestAnswers(apply) {
  let sent = 0;
  let applied = 0;
  return async (method, path, body) => {
    const n = ++sent;
    const answer = await call(method, path, body);
    if (n > applied) {
      applied = n;
      apply(answer);
    }
    return answer;
  };
}
