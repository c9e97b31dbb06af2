// REST client for docs/api.md. Every call resolves to the parsed JSON body or throws ApiError.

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
      headers: body === undefined ? {} : { "Content-Type": "application/json" },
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
    const label = { 409: "refused", 422: "invalid", 503: "control process not running" }[res.status] || `HTTP ${res.status}`;
    throw new ApiError(res.status, `${label}: ${message || res.statusText}`, fields);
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
  runPreset: (name, settings) => call("POST", `/api/presets/${encodeURIComponent(name)}`, settings ? { settings } : {}),
};
