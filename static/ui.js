// What every page of the UI shares: DOM and number helpers, the token, the API client, and the
// service's defaults for a job's settings (read once, so no default is copied here).

export const $ = (sel) => document.querySelector(sel);
export const el = (tag, attrs = {}, ...children) => {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v);
  }
  for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
};
export const fmt = (x, d = 3) => (x === null || x === undefined ? "–" : Number(x).toFixed(d));
export const pm = (m, d = 3) => `${fmt(m.mean, d)} ± ${fmt(m.se, d)}`;
export const short = (id) => (id ? id.slice(0, 12) : "–");
export const ci = (c, d = 3) => (c ? `[${fmt(c.lo, d)}, ${fmt(c.hi, d)}]` : "");
// A pedestrian count as people read it: 10, or 11–15 for a range.
export const pedsText = (p) => (p && typeof p === "object" ? `${p.min}–${p.max}` : String(p ?? defaults.evaluation.peds));
// An objective as its table label: AVG, CPT, CVaR_0.25, EXP_-1.
export const objectiveLabel = (o) => {
  if (!o) return objectiveLabel(defaults.stage2.objective);
  if (o.measure === "mean") return "AVG";
  if (o.measure === "cvar") return `CVaR_${o.alpha}`;
  if (o.measure === "exp_utility") return `EXP_${o.beta}`;
  const u = o.params && o.params.utility;
  const paper = defaults.stage2.objective.params.utility.lambda;
  return u && u.lambda !== undefined && u.lambda !== paper ? `CPT λ=${u.lambda}` : "CPT";
};
export const seconds = (ms) => (ms < 60000 ? `${(ms / 1000).toFixed(1)} s` : `${Math.floor(ms / 60000)} min ${Math.round((ms % 60000) / 1000)} s`);
export const COLOURS = ["#3b82f6", "#ef4444", "#10b981", "#f59e0b", "#8b5cf6", "#6b7280", "#ec4899", "#14b8a6"];

const tokenInput = $("#token");
tokenInput.value = localStorage.getItem("cptrl-token") || "";
tokenInput.addEventListener("change", () => localStorage.setItem("cptrl-token", tokenInput.value));

export function showError(msg) {
  const e = $("#error");
  e.textContent = msg;
  e.hidden = !msg;
}

export async function api(path, opts = {}) {
  const headers = Object.assign({}, opts.headers || {});
  if (tokenInput.value) headers.Authorization = `Bearer ${tokenInput.value}`;
  if (opts.json !== undefined) {
    headers["Content-Type"] = "application/json";
    opts.body = JSON.stringify(opts.json);
  }
  const r = await fetch(path, Object.assign({}, opts, { headers }));
  const text = await r.text();
  const body = text && (r.headers.get("content-type") || "").includes("json") ? JSON.parse(text) : text;
  if (!r.ok) {
    const detail = body && body.detail ? `${body.title}: ${body.detail}${body.field ? ` (field ${body.field})` : ""}` : `${r.status}`;
    showError(detail);
    throw new Error(detail);
  }
  showError("");
  return body;
}

// The configs' defaults as the service has them (`GET /v1/jobs/defaults`).
export const defaults = await api("/v1/jobs/defaults");
