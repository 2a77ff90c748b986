// cptrl's browser UI: plain JavaScript over the /v1 API, nothing fetched from elsewhere.
"use strict";

const $ = (sel) => document.querySelector(sel);
const el = (tag, attrs = {}, ...children) => {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v);
  }
  for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
};
const fmt = (x, d = 3) => (x === null || x === undefined ? "–" : Number(x).toFixed(d));
const pm = (m, d = 3) => `${fmt(m.mean, d)} ± ${fmt(m.se, d)}`;
const short = (id) => (id ? id.slice(0, 12) : "–");
const ci = (c, d = 3) => (c ? `[${fmt(c.lo, d)}, ${fmt(c.hi, d)}]` : "");
// A pedestrian count as people read it: 10, or 11–15 for a range.
const pedsText = (p) => (p && typeof p === "object" ? `${p.min}–${p.max}` : String(p ?? 10));
// An objective as its table label: AVG, CPT, CVaR_0.25, EXP_-1.
const objectiveLabel = (o) => {
  if (!o) return "CPT";
  if (o.measure === "mean") return "AVG";
  if (o.measure === "cvar") return `CVaR_${o.alpha}`;
  if (o.measure === "exp_utility") return `EXP_${o.beta}`;
  const u = o.params && o.params.utility;
  return u && u.lambda !== undefined && u.lambda !== 2.25 ? `CPT λ=${u.lambda}` : "CPT";
};
const seconds = (ms) => (ms < 60000 ? `${(ms / 1000).toFixed(1)} s` : `${Math.floor(ms / 60000)} min ${Math.round((ms % 60000) / 1000)} s`);
const COLOURS = ["#3b82f6", "#ef4444", "#10b981", "#f59e0b", "#8b5cf6", "#6b7280", "#ec4899", "#14b8a6"];

const tokenInput = $("#token");
tokenInput.value = localStorage.getItem("cptrl-token") || "";
tokenInput.addEventListener("change", () => localStorage.setItem("cptrl-token", tokenInput.value));

function showError(msg) {
  const e = $("#error");
  e.textContent = msg;
  e.hidden = !msg;
}

async function api(path, opts = {}) {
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

// ---- tabs ----
// Routes: #policies, #jobs, #evaluations, #evaluations/ID (opens one), #compare (the latest
// experiment), #compare/ID,ID,…, #frontier, #frontier/job/ID (a sweep), #frontier/ID,ID,…
async function showTab(route) {
  const [name, arg, more] = route.split("/");
  const tab = ["policies", "jobs", "evaluations", "compare", "frontier"].includes(name) ? name : "policies";
  document.querySelectorAll(".tab").forEach((t) => (t.hidden = t.id !== tab));
  document.querySelectorAll("nav a").forEach((a) => a.classList.toggle("active", a.dataset.tab === tab));
  try {
    await ({ policies: loadPolicies, jobs: loadJobs, evaluations: loadEvaluations, compare: loadCompare, frontier: loadFrontier })[tab]();
    if (arg && tab === "evaluations") await openEvaluation(Number(arg));
    if (tab === "compare") {
      const ids = arg ? arg.split(",") : latestExperiment();
      tick(ids);
      if (ids.length) await runCompare(ids, !arg);
    }
    if (tab === "frontier" && arg === "job") await showFrontier(`/v1/jobs/${Number(more)}/frontier`, `sweep job ${more}`);
    else if (tab === "frontier" && arg) await showFrontier(`/v1/frontier?evaluations=${arg}`, `evaluations ${arg}`);
  } catch (e) {
    showError(e.message);
  }
  document.body.dataset.ready = route;
}
window.addEventListener("hashchange", () => showTab(location.hash.slice(1)));

// ---- policies ----
let policies = [];

async function loadPolicies() {
  policies = (await api("/v1/policies?limit=200")).items;
  const byId = Object.fromEntries(policies.map((p) => [p.id, p]));
  // Lineage order: each Stage 1 parent followed by its children.
  const roots = policies.filter((p) => !p.parent_id || !byId[p.parent_id]);
  const ordered = [];
  const visit = (p, depth) => {
    ordered.push([p, depth]);
    policies.filter((c) => c.parent_id === p.id).forEach((c) => visit(c, depth + 1));
  };
  roots.forEach((r) => visit(r, 0));
  const body = $("#policy-table tbody");
  body.replaceChildren(
    ...ordered.map(([p, depth]) =>
      el("tr", { "data-policy": p.id },
        el("td", {}, `${"↳ ".repeat(depth)}${p.name}`),
        el("td", {}, p.stage),
        el("td", {}, p.objective || "–"),
        el("td", {}, p.parent_id ? (byId[p.parent_id] ? byId[p.parent_id].name : short(p.parent_id)) : "–"),
        el("td", {}, p.aliases.join(", ") || "–"),
        el("td", {}, p.observation.join("×")),
        el("td", {}, el("code", {}, short(p.id))),
        el("td", {}, el("a", { href: `/v1/policies/${p.id}/onnx` }, "download"))))
  );
  for (const sel of [$("#alias-policy"), $("#job-policy")]) {
    sel.replaceChildren(...policies.map((p) => el("option", { value: p.id }, `${p.name} (${short(p.id)})`)));
  }
}

$("#upload-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  try {
    const file = $("#upload-file").files[0];
    const name = encodeURIComponent($("#upload-name").value);
    await api(`/v1/policies?name=${name}`, { method: "POST", body: file, headers: { "Content-Type": "application/octet-stream" } });
    loadPolicies();
  } catch (e) {
    showError(e.message);
  }
});

$("#alias-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  try {
    await api(`/v1/aliases/${$("#alias-name").value}`, { method: "PUT", json: { policy: $("#alias-policy").value } });
    loadPolicies();
  } catch (e) {
    showError(e.message);
  }
});

// ---- jobs ----
const jobRows = new Map();

const policyName = (id) => {
  const p = policies.find((x) => x.id === id);
  return p ? p.name : short(id);
};

// What a job does, in words: its kind, policy, objective, pedestrians and episodes.
function describe(j) {
  const p = j.params || {};
  const ev = p.evaluation || {};
  const episodes = `${ev.episodes ?? 1000} episodes, ${pedsText(ev.peds)} pedestrians`;
  const low = j.priority < 0 ? " · low priority (shipped model)" : "";
  switch (j.kind) {
    case "evaluate": return `evaluate ${policyName(p.policy)} · ${episodes}${low}`;
    case "stage2": {
      const s2 = p.stage2 || {};
      return `Stage 2 ${objectiveLabel(s2.objective)} of ${policyName(p.policy)} · ${s2.updates ?? 1500} ${s2.optimizer === "likelihood_ratio" ? "likelihood-ratio" : "SPSA"} updates${s2.init === "stage1" ? " from the Stage 1 head" : ""}, then ${episodes}${low}`;
    }
    case "sweep": {
      const axes = Object.entries(p.grid || {}).filter(([, v]) => v.length).map(([k, v]) => `${k} ${v.join("/")}`);
      return `sweep of ${policyName(p.stage1)} over ${axes.join(", ")} · ${episodes} each`;
    }
    case "train": return `Stage 1 (PPO, ${(p.ppo && p.ppo.preset) || "cpu"} preset)`;
    default: return j.kind;
  }
}

// Links to what a job made: its policy, evaluation, or a sweep's frontier.
function made(j) {
  if (!j.result) return j.error || "";
  const links = [];
  if (j.result.policy) links.push(el("a", { href: "#policies", "data-made-policy": j.result.policy }, `policy ${policyName(j.result.policy)}`));
  if (j.result.evaluation != null) links.push(el("a", { href: `#evaluations/${j.result.evaluation}` }, `evaluation ${j.result.evaluation}`));
  if (j.kind === "sweep") links.push(el("a", { href: `#frontier/job/${j.id}` }, `frontier of ${j.result.children.length} models`));
  return el("span", {}, ...links.flatMap((l, i) => (i ? [" · ", l] : [l])));
}

function jobRow(j) {
  const pct = Math.round(100 * j.progress);
  const d = j.detail;
  const finished = ["succeeded", "failed", "cancelled"].includes(j.status);
  const took = finished && j.started_ms && j.finished_ms ? `took ${seconds(j.finished_ms - j.started_ms)}` : "";
  const detail = finished ? took : d ? `${d.phase} ${d.done}/${d.total}${d.eta_s != null ? ` · ETA ${Math.round(d.eta_s)} s` : ""}${d.metric != null ? ` · ${fmt(d.metric)}` : ""}` : "";
  const result = made(j);
  const live = j.status === "queued" || j.status === "running";
  return el("tr", { "data-job": j.id, "data-status": j.status },
    el("td", {}, j.id), el("td", { class: "what" }, describe(j)), el("td", { class: "status" }, j.status),
    el("td", {}, el("span", { class: "bar" }, el("span", { style: `width:${pct}%` })), ` ${pct}%`),
    el("td", {}, detail), el("td", {}, result),
    el("td", {}, live ? jobAction(j, "cancel") : j.status === "failed" || j.status === "cancelled" ? jobAction(j, "retry") : ""));
}

// Cancel a live job, or retry a failed or cancelled one from what it committed.
const jobAction = (j, what) => el("button", {
  class: `job-${what}`,
  onclick: () => api(`/v1/jobs/${j.id}/${what}`, { method: "POST" }).then((row) => {
    jobRows.set(row.id, row);
    renderJobs();
  }).catch((e) => showError(e.message)),
}, what);

async function loadJobs() {
  const jobs = (await api("/v1/jobs?limit=100")).items;
  if (!policies.length) await loadPolicies();
  jobRows.clear();
  jobs.forEach((j) => jobRows.set(j.id, j));
  renderJobs();
  subscribeJobs();
  estimateSoon();
}

function renderJobs() {
  const jobs = [...jobRows.values()].sort((a, b) => b.id - a.id);
  $("#job-table tbody").replaceChildren(...jobs.map(jobRow));
}

// Live progress: every job's changes as Server-Sent Events, subscribed once the Jobs tab opens.
let events = null;
// `?live=0` turns live updates off (pages that must finish loading: headless snapshots).
const live = new URLSearchParams(location.search).get("live") !== "0";
function subscribeJobs() {
  if (events || !live) return;
  events = new EventSource("/v1/events");
  events.addEventListener("job", onJobEvent);
}

async function onJobEvent(ev) {
  const e = JSON.parse(ev.data);
  const known = jobRows.get(e.id);
  if (!known || ["succeeded", "failed", "cancelled"].includes(e.status)) {
    jobRows.set(e.id, await api(`/v1/jobs/${e.id}`));
  } else {
    Object.assign(known, { status: e.status, progress: e.progress, detail: e.detail });
  }
  // A sweep's state is its jobs': read it again when one of them changes.
  const sweeps = [...jobRows.values()].filter((j) => j.kind === "sweep" && j.result &&
    (j.result.stage1_job === e.id || j.result.children.some((c) => c.job === e.id)));
  for (const sweep of sweeps) jobRows.set(sweep.id, await api(`/v1/jobs/${sweep.id}`));
  renderJobs();
}

function pedCount(text) {
  const m = text.trim().match(/^(\d+)(?:-(\d+))?$/);
  if (!m) throw new Error("pedestrians: N or A-B");
  return m[2] ? { min: Number(m[1]), max: Number(m[2]) } : Number(m[1]);
}

$("#job-kind").addEventListener("change", () => {
  const kind = $("#job-kind").value;
  document.querySelectorAll(".stage2-only").forEach((e) => (e.hidden = kind === "evaluate"));
  document.querySelectorAll(".sweep-only").forEach((e) => (e.hidden = kind !== "sweep"));
  document.querySelectorAll(".single-only").forEach((e) => (e.hidden = kind === "sweep"));
});
$("#job-kind").dispatchEvent(new Event("change"));

// A comma-separated list of numbers, or an error naming the field.
function numbers(field, text) {
  const parts = text.split(",").map((t) => t.trim()).filter((t) => t);
  if (parts.some((t) => !Number.isFinite(Number(t)))) throw new Error(`${field}: comma-separated numbers`);
  return parts.map(Number);
}

function jobSpec() {
  const evaluation = { episodes: Number($("#job-episodes").value), peds: pedCount($("#job-peds").value) };
  const kind = $("#job-kind").value;
  const o = $("#job-objective").value;
  const stage2 = {
    objective: o === "cvar" ? { measure: "cvar", alpha: 0.25 } : o === "mean" ? { measure: "mean" } : { measure: "cpt" },
    updates: Number($("#job-updates").value),
    init: $("#job-init").value,
    optimizer: $("#job-optimizer").value,
  };
  // Left empty, M and m are the service's defaults (the estimate shows them as placeholders).
  const [bigM, m] = [$("#job-spsa-m").value, $("#job-estimate-m").value];
  if (stage2.optimizer === "spsa" && (bigM || m)) {
    stage2.spsa = Object.assign(bigM ? { perturbations: Number(bigM) } : {}, m ? { episodes: Number(m) } : {});
  }
  if (stage2.optimizer === "likelihood_ratio" && m) stage2.likelihood_ratio = { episodes: Number(m) };
  if (kind === "evaluate") return { kind, policy: $("#job-policy").value, evaluation };
  if (kind === "stage2") return { kind, policy: $("#job-policy").value, stage2, evaluation };
  delete stage2.objective;
  const grid = { lambda: numbers("λ", $("#sweep-lambda").value), p_ref: numbers("p_ref", $("#sweep-pref").value),
    cvar_alpha: numbers("CVaR α", $("#sweep-alpha").value) };
  const w = $("#sweep-weighting").value;
  if (w) grid.weighting = w.split(",");
  return { kind, stage1: $("#job-policy").value, grid, stage2, evaluation };
}

// What the form's job would cost, asked of the service (its defaults, its measured pace) as the
// form changes: episodes, an ETA, and warnings before anything is queued.
let estimateTimer = null;
function estimateSoon() {
  clearTimeout(estimateTimer);
  estimateTimer = setTimeout(() => estimateJob().catch(() => {}), 300);
}

async function estimateJob() {
  let spec;
  try {
    spec = jobSpec();
  } catch (e) {
    $("#job-estimate").textContent = e.message;
    return;
  }
  const r = await fetch("/v1/jobs/estimate", { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(spec) });
  const est = await r.json();
  if (!r.ok) {
    $("#job-estimate").textContent = `${est.detail}${est.field ? ` (field ${est.field})` : ""}`;
    $("#job-warnings").replaceChildren();
    return;
  }
  const b = est.budget;
  const total = b.training_episodes + b.evaluation_episodes;
  const parts = b.ppo_steps ? [`${b.ppo_steps.toLocaleString("en-US")} PPO steps`]
    : [`${total.toLocaleString("en-US")} episodes${b.training_episodes ? ` (${b.training_episodes.toLocaleString("en-US")} training and validation, ${b.evaluation_episodes.toLocaleString("en-US")} test)` : ""}`];
  if (est.eta_s != null) parts.push(`about ${seconds(1000 * est.eta_s)} at the ${Math.round(est.rate_eps)} episodes/s recent evaluations ran`);
  else if (!b.ppo_steps) parts.push("no evaluation has finished yet to measure the pace");
  $("#job-estimate").textContent = `This job: ${parts.join(", ")}.`;
  $("#job-estimate").dataset.episodes = total;
  $("#job-warnings").replaceChildren(...est.warnings.map((w) => el("li", {}, w)));
  const s2 = est.spec.stage2;
  if (s2) {
    $("#job-spsa-m").placeholder = String(s2.spsa.perturbations);
    $("#job-estimate-m").placeholder = String(s2.optimizer === "spsa" ? s2.spsa.episodes : s2.likelihood_ratio.episodes);
  }
}

$("#job-form").addEventListener("input", estimateSoon);
$("#job-form").addEventListener("change", estimateSoon);

$("#job-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  try {
    const j = await api("/v1/jobs", { method: "POST", json: jobSpec() });
    jobRows.set(j.id, j);
    renderJobs();
  } catch (e) {
    showError(e.message);
  }
});

// ---- charts (SVG) ----
const SVG = "http://www.w3.org/2000/svg";
function svg(tag, attrs) {
  const e = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  return e;
}

// Axes with five ticks each and a label, for every chart: `x` and `y` map data to pixels.
function frame(title, w, h, [x0, x1], [y0, y1], xlabel, ylabel) {
  const pad = { l: 52, r: 14, t: 22, b: 38 };
  const root = svg("svg", { width: w, height: h, class: "chart", role: "img", "aria-label": title });
  const x = (v) => pad.l + ((v - x0) / (x1 - x0 || 1)) * (w - pad.l - pad.r);
  const y = (v) => h - pad.b - ((v - y0) / (y1 - y0 || 1)) * (h - pad.t - pad.b);
  const text = (attrs, content) => {
    const t = svg("text", Object.assign({ "font-size": 10 }, attrs));
    t.textContent = content;
    root.append(t);
  };
  // Enough decimals that neighbouring ticks differ.
  const places = (span) => Math.min(4, Math.max(2, Math.ceil(-Math.log10(Math.abs(span) / 4 || 1)) + 1));
  const [dx, dy] = [places(x1 - x0), places(y1 - y0)];
  root.append(svg("line", { x1: pad.l, y1: h - pad.b, x2: w - pad.r, y2: h - pad.b, stroke: "#555" }));
  root.append(svg("line", { x1: pad.l, y1: pad.t, x2: pad.l, y2: h - pad.b, stroke: "#555" }));
  for (let k = 0; k <= 4; k++) {
    const vx = x0 + ((x1 - x0) * k) / 4;
    const vy = y0 + ((y1 - y0) * k) / 4;
    root.append(svg("line", { x1: x(vx), y1: h - pad.b, x2: x(vx), y2: h - pad.b + 4, stroke: "#555" }));
    root.append(svg("line", { x1: pad.l - 4, y1: y(vy), x2: pad.l, y2: y(vy), stroke: "#555" }));
    text({ x: x(vx), y: h - pad.b + 15, "text-anchor": "middle", class: "tick" }, fmt(vx, dx));
    text({ x: pad.l - 6, y: y(vy) + 3, "text-anchor": "end", class: "tick" }, fmt(vy, dy));
  }
  text({ x: (pad.l + w - pad.r) / 2, y: h - 6, "text-anchor": "middle", class: "axis-label" }, xlabel);
  text({ x: 12, y: (pad.t + h - pad.b) / 2, "text-anchor": "middle", transform: `rotate(-90 12 ${(pad.t + h - pad.b) / 2})`, class: "axis-label" }, ylabel);
  text({ x: w / 2, y: 14, "font-size": 12, "text-anchor": "middle" }, title);
  return { root, x, y };
}

const extent = (vs) => {
  const lo = Math.min(...vs), hi = Math.max(...vs);
  return hi > lo ? [lo, hi] : [lo - 0.5, hi + 0.5];
};
// An extent with a margin, so points on its edge and their labels stay inside the plot.
const padded = (vs) => {
  const [lo, hi] = extent(vs);
  const m = 0.08 * (hi - lo);
  return [lo - m, hi + m];
};

// Step outlines of histograms sharing edges (one per series), like the paper's Figures 4–5.
function histogramChart(title, series, xlabel, w = 420, h = 240) {
  const edges = series[0].histogram.edges;
  const lo = edges[0], hi = edges[edges.length - 1];
  const total = (s) => s.histogram.counts.reduce((a, b) => a + b, 0) || 1;
  const ymax = Math.max(...series.flatMap((s) => s.histogram.counts.map((c) => c / total(s)))) || 1;
  const { root, x, y } = frame(title, w, h, [lo, hi], [0, ymax], xlabel, "fraction of episodes");
  series.forEach((s, i) => {
    const n = total(s);
    let d = `M ${x(lo)} ${y(0)}`;
    s.histogram.counts.forEach((c, k) => {
      d += ` L ${x(edges[k])} ${y(c / n)} L ${x(edges[k + 1])} ${y(c / n)}`;
    });
    d += ` L ${x(hi)} ${y(0)}`;
    root.append(svg("path", { d, fill: "none", stroke: COLOURS[i % COLOURS.length], "stroke-width": 1.5, "data-series": s.label }));
  });
  return root;
}

// Empirical CDFs from quantile curves (`q[k]` is the `top·k/(n−1)`-quantile): where two curves
// cross is where one model's advantage turns into the other's. `top` = 0.1 zooms on the tail.
function cdfChart(title, series, top, w = 420, h = 240) {
  const xs = extent(series.flatMap((s) => s.quantiles));
  const { root, x, y } = frame(title, w, h, xs, [0, top], "full-episode reward", "fraction of episodes at or below");
  series.forEach((s, i) => {
    const n = s.quantiles.length - 1;
    const d = s.quantiles.map((q, k) => `${k ? "L" : "M"} ${x(q)} ${y((top * k) / n)}`).join(" ");
    root.append(svg("path", { d, fill: "none", stroke: COLOURS[i % COLOURS.length], "stroke-width": 1.5, "data-cdf": s.label }));
  });
  return root;
}

// One line, and optionally a second series (`extra`: {xs, ys, label}) drawn with markers.
function lineChart(title, xs, ys, xlabel, ylabel, extra = null, w = 420, h = 240) {
  const all = extra ? ys.concat(extra.ys) : ys;
  const { root, x, y } = frame(title, w, h, extent(xs), extent(all), xlabel, ylabel);
  root.append(svg("path", { d: xs.map((v, i) => `${i ? "L" : "M"} ${x(v)} ${y(ys[i])}`).join(" "), fill: "none", stroke: COLOURS[0] }));
  if (extra) {
    root.append(svg("path", { d: extra.xs.map((v, i) => `${i ? "L" : "M"} ${x(v)} ${y(extra.ys[i])}`).join(" "), fill: "none", stroke: COLOURS[1], "data-series": extra.label }));
    extra.xs.forEach((v, i) => root.append(svg("circle", { cx: x(v), cy: y(extra.ys[i]), r: 3, fill: COLOURS[1] })));
    const key = svg("text", { x: w - 8, y: 14, "font-size": 10, "text-anchor": "end", fill: COLOURS[1] });
    key.textContent = `● ${extra.label}`;
    root.append(key);
  }
  return root;
}

// Each point at (fx(p), fy(p)); the non-dominated ones (`on(p)`) filled, joined and labelled.
function scatterChart(title, points, fx, fy, on, xlabel, ylabel, w = 460, h = 300) {
  const { root, x, y } = frame(title, w, h, padded(points.map(fx)), padded(points.map(fy)), xlabel, ylabel);
  const front = points.filter(on).sort((a, b) => fx(a) - fx(b));
  if (front.length > 1) {
    root.append(svg("path", { d: front.map((p, i) => `${i ? "L" : "M"} ${x(fx(p))} ${y(fy(p))}`).join(" "), fill: "none", stroke: COLOURS[1], "stroke-dasharray": "4 3" }));
  }
  points.forEach((p) => {
    const c = svg("circle", { cx: x(fx(p)), cy: y(fy(p)), r: 4.5, stroke: on(p) ? COLOURS[1] : "#6b7280", fill: on(p) ? COLOURS[1] : "#fff", "data-point": p.label, "data-frontier": on(p) });
    const t = svg("title", {});
    t.textContent = `${p.label}: ${xlabel} ${fmt(fx(p))}, ${ylabel} ${fmt(fy(p))}`;
    c.append(t);
    root.append(c);
    // Every point is labelled; the dominated ones (hollow) in grey, below their point.
    const right = x(fx(p)) > w / 2;
    const label = svg("text", { x: x(fx(p)) + (right ? -6 : 6), y: y(fy(p)) + (on(p) ? -6 : 12), "font-size": on(p) ? 9 : 8,
      "text-anchor": right ? "end" : "start", fill: on(p) ? "#000" : "#6b7280", "data-label": p.label });
    label.textContent = p.label;
    root.append(label);
  });
  const key = svg("text", { x: w - 8, y: 14, "font-size": 10, "text-anchor": "end", fill: "#6b7280" });
  key.textContent = "● on the frontier  ○ dominated";
  root.append(key);
  return root;
}

// Marks the best cell of each column whose header says which way is better (`data-better`):
// time and velocity are not marked — neither is better in itself.
function markBest(table) {
  const rows = [...table.querySelectorAll("tbody tr")];
  if (rows.length < 2) return table;
  [...table.querySelectorAll("thead th")].forEach((h, c) => {
    const better = h.dataset.better;
    if (!better) return;
    const vals = rows.map((r) => parseFloat(r.children[c].textContent));
    const best = better === "low" ? Math.min(...vals) : Math.max(...vals);
    rows.forEach((r, i) => { if (vals[i] === best) r.children[c].classList.add("best"); });
  });
  return table;
}

const head = (names) => el("thead", {}, el("tr", {}, ...names.map((n) => (Array.isArray(n) ? el("th", { "data-better": n[1] }, n[0]) : el("th", {}, n)))));

function tables(rows) {
  const t1 = el("table", { class: "table1" },
    head(["Model", ["Mean", "high"], ["Median [95 % CI]", "high"], ["0.01-quantile [95 % CI]", "high"], ["CPT", "high"], ["CVaR 0.25", "high"]]),
    el("tbody", {}, ...rows.map(([label, s]) => el("tr", {},
      el("td", {}, label), el("td", { class: "num" }, pm(s.rewards.mean)),
      el("td", { class: "num" }, `${fmt(s.rewards.median)} ${ci(s.rewards.median_ci)}`),
      el("td", { class: "num" }, `${fmt(s.rewards.q01)} ${ci(s.rewards.q01_ci)}`),
      el("td", { class: "num" }, fmt(s.scores.cpt)), el("td", { class: "num" }, fmt(s.scores.cvar_25))))));
  const t2 = el("table", { class: "table2" },
    head(["Model", ["Progress (m)", "high"], "Time (s)", "Velocity (m/s)", ["Success", "high"]]),
    el("tbody", {}, ...rows.map(([label, s]) => el("tr", {},
      el("td", {}, label), el("td", { class: "num" }, pm(s.behaviour.progress_m, 2)), el("td", { class: "num" }, pm(s.behaviour.time_s, 2)),
      el("td", { class: "num" }, pm(s.behaviour.velocity_mps)), el("td", { class: "num" }, fmt(s.behaviour.success))))));
  return [el("h3", {}, "Rewards (Table 1)"), markBest(t1), el("h3", {}, "Behaviour (Table 2)"), markBest(t2)];
}

// ---- evaluations ----
let evaluations = [];

// Every evaluation, newest first: the list's pages of 200 followed to the end (at most 5,000).
async function everyEvaluation() {
  let all = [], before = "";
  for (let page = 0; page < 25; page++) {
    const p = await api(`/v1/evaluations?limit=200${before}`);
    all = all.concat(p.items);
    if (p.next == null) break;
    before = `&before=${p.next}`;
  }
  return all;
}

async function loadEvaluations() {
  evaluations = await everyEvaluation();
  $("#evaluation-table tbody").replaceChildren(...evaluations.map((e) => el("tr", { "data-evaluation": e.id },
    el("td", {}, e.id), el("td", {}, e.policy_name || short(e.policy_id)), el("td", {}, e.objective || "–"),
    el("td", {}, pedsText(e.config.peds)), el("td", { class: "num" }, `${e.episodes_done}/${e.episodes_total}`),
    el("td", {}, e.complete ? "yes" : "no"), el("td", {}, el("button", { onclick: () => openEvaluation(e.id) }, "open")))));
}

async function openEvaluation(id) {
  const d = await api(`/v1/evaluations/${id}`);
  const out = $("#evaluation-detail");
  const label = d.policy_name || short(d.policy_id);
  const parts = [el("h3", {}, `Evaluation ${id}: ${label}`)];
  if (d.summary) parts.push(...tables([[label, d.summary]]));
  const charts = el("div", { class: "charts" });
  for (const [metric, title, xlabel] of [["reward", "Full-episode reward (Figure 4)", "full-episode reward"], ["velocity", "Average velocity (Figure 5)", "velocity toward the goal (m/s)"]]) {
    const h = await api(`/v1/evaluations/${id}/histogram?metric=${metric}&bins=30`);
    charts.append(histogramChart(title, [{ label, histogram: h }], xlabel));
  }
  if (d.job_id) {
    const job = await api(`/v1/jobs/${d.job_id}`);
    if (job.kind === "stage2" && job.result && job.result.curve) {
      const c = job.result.curve;
      // The validation score where it was taken (update 0: the starting head), beside the
      // estimate on each update's training episodes.
      const v = c.filter((p) => p.validation != null).map((p) => [p.iteration, p.validation]);
      if (job.result.start_validation != null) v.unshift([0, job.result.start_validation]);
      const validation = v.length ? { xs: v.map((p) => p[0]), ys: v.map((p) => p[1]), label: "validation seeds" } : null;
      charts.append(lineChart("Stage 2 objective per update (Figure 3)", c.map((p) => p.iteration), c.map((p) => p.objective), "update", "objective", validation));
    }
  }
  parts.push(charts);
  const idx = el("input", { type: "number", min: 0, value: 0, id: "replay-idx" });
  const canvas = el("canvas", { width: 360, height: 360, id: "replay" });
  const view = el("canvas", { width: 256, height: 256, id: "replay-observation", title: "the robot's newest observation frame" });
  const play = async () => {
    try {
      await replay(id, Number(idx.value), canvas, view);
    } catch (e) {
      showError(e.message);
    }
  };
  const key = (colour, what) => el("span", {}, el("span", { class: "swatch", style: `background:${colour}` }), what);
  const legend = el("div", { class: "legend", "data-legend": "replay" },
    ...Object.entries(REPLAY_COLOURS).map(([what, colour]) => key(colour, what)),
    el("span", {}, "right: the robot's newest observation frame"));
  parts.push(el("h3", {}, "Episode replay"), el("div", {}, "Episode ", idx, " ", el("button", { onclick: play }, "play")),
    legend, el("div", { class: "charts replay" }, canvas, view));
  out.replaceChildren(...parts);
  if (d.episodes_done > 0) await replay(id, 0, canvas, view);
}

// The robot's observation frame (grey bytes) scaled onto a canvas.
function drawFrame(canvas, shape, b64) {
  const [h, w] = shape;
  const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
  const img = new ImageData(w, h);
  bytes.forEach((v, i) => img.data.set([v, v, v, 255], 4 * i));
  const off = document.createElement("canvas");
  off.width = w;
  off.height = h;
  off.getContext("2d").putImageData(img, 0, 0);
  const ctx = canvas.getContext("2d");
  ctx.imageSmoothingEnabled = false;
  ctx.drawImage(off, 0, 0, canvas.width, canvas.height);
}

// What the replay draws, in its legend's words.
const REPLAY_COLOURS = { robot: "#3b82f6", "robot's path": "#3b82f6", pedestrians: "#6b7280", goal: "#10b981", start: "#1d2330", obstacles: "#9ca3af" };

async function replay(id, idx, canvas, view) {
  const r = await api(`/v1/evaluations/${id}/episodes/${idx}/trajectory?frames=true`);
  const t = r.trajectory;
  const ctx = canvas.getContext("2d");
  const obstacles = t.obstacles || [];
  const arena = r.arena || {};
  const wall = arena.radius_m || arena.half_side_m || 0;
  const all = t.steps.flatMap((s) => [s.robot, ...s.peds]).concat([t.start, t.goal], ...obstacles);
  const reach = Math.max(wall, ...all.map((p) => Math.max(Math.abs(p[0]), Math.abs(p[1])))) + 0.5;
  const scale = canvas.width / (2 * reach);
  const px = (p) => [canvas.width / 2 + p[0] * scale, canvas.height / 2 - p[1] * scale];
  const disc = (p, r, colour) => {
    const [x, y] = px(p);
    ctx.beginPath();
    ctx.arc(x, y, r * scale, 0, 2 * Math.PI);
    ctx.fillStyle = colour;
    ctx.fill();
  };
  // A newer replay on this canvas takes it over: the older animation stops at its next frame.
  const run = (canvas.replayRun = (canvas.replayRun || 0) + 1);
  let k = 0;
  const frame = () => {
    if (canvas.replayRun !== run) return;
    const s = t.steps[k];
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    // The arena's wall, the robot's path so far, its start and goal.
    ctx.strokeStyle = "#1d2330";
    ctx.lineWidth = 2;
    ctx.beginPath();
    if (arena.shape === "circle") ctx.arc(canvas.width / 2, canvas.height / 2, wall * scale, 0, 2 * Math.PI);
    else if (arena.shape === "square") ctx.rect(canvas.width / 2 - wall * scale, canvas.height / 2 - wall * scale, 2 * wall * scale, 2 * wall * scale);
    ctx.stroke();
    ctx.strokeStyle = REPLAY_COLOURS["robot's path"];
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    t.steps.slice(0, k + 1).forEach((st, i) => (i ? ctx.lineTo : ctx.moveTo).apply(ctx, px(st.robot)));
    ctx.stroke();
    ctx.fillStyle = REPLAY_COLOURS.obstacles;
    obstacles.forEach((ring) => {
      ctx.beginPath();
      ring.forEach((p, i) => (i ? ctx.lineTo : ctx.moveTo).apply(ctx, px(p)));
      ctx.closePath();
      ctx.fill();
    });
    disc(t.start, 0.08, REPLAY_COLOURS.start);
    disc(t.goal, t.robot_radius_m, REPLAY_COLOURS.goal);
    s.peds.forEach((p) => disc(p, t.ped_radius_m, REPLAY_COLOURS.pedestrians));
    disc(s.robot, t.robot_radius_m, REPLAY_COLOURS.robot);
    ctx.fillStyle = "#000";
    ctx.fillText(`t = ${fmt(s.time_s, 2)} s · ${r.outcome.outcome}`, 8, 14);
    if (r.frames_u8_base64) drawFrame(view, r.frame_shape, r.frames_u8_base64[k]);
    if (++k < t.steps.length) setTimeout(frame, 80);
  };
  frame();
}

// ---- compare ----
// The ticked evaluations in the order they were ticked: the first is the baseline.
let ticked = [];

async function loadCompare() {
  evaluations = await everyEvaluation();
  $("#compare-picks").replaceChildren(...evaluations.filter((e) => e.episodes_done > 0).map((e) =>
    el("label", { style: "display:block" }, el("input", { type: "checkbox", value: e.id }),
      ` ${e.id}: ${e.policy_name || short(e.policy_id)} ${e.objective ? `(${e.objective})` : ""} · ${pedsText(e.config.peds)} pedestrians · ${e.episodes_done} episodes`,
      el("span", { class: "baseline-mark note" }))));
  document.querySelectorAll("#compare-picks input").forEach((c) => c.addEventListener("change", () => {
    ticked = ticked.filter((id) => id !== c.value);
    if (c.checked) ticked.push(c.value);
    markBaseline();
  }));
}

// Ticks `ids` (in their order) and marks the first as the baseline.
function tick(ids) {
  ticked = ids.map(String);
  document.querySelectorAll("#compare-picks input").forEach((c) => (c.checked = ticked.includes(c.value)));
  markBaseline();
}

function markBaseline() {
  document.querySelectorAll("#compare-picks label").forEach((l) => {
    const first = l.querySelector("input").value === ticked[0];
    l.querySelector(".baseline-mark").textContent = first ? " · the baseline" : "";
  });
}

// The latest experiment: evaluations with one set of settings (so the same seeds). Of the
// settings shared by two or more complete evaluations, the newest that includes an AVG head,
// else the newest; AVG first as the baseline, then Stage 1, then the rest; at most 8.
function latestExperiment() {
  const groups = new Map();
  for (const e of evaluations.filter((e) => e.complete)) {
    const key = JSON.stringify(e.config);
    groups.set(key, [...(groups.get(key) || []), e]);
  }
  const newestId = (g) => Math.max(...g.map((e) => e.id));
  const all = [...groups.values()].sort((a, b) => newestId(b) - newestId(a));
  const several = all.filter((g) => g.length > 1);
  const pick = several.find((g) => g.some((e) => e.objective === "AVG")) || several[0] || all[0];
  if (!pick) return [];
  const rank = (e) => (e.objective === "AVG" ? 0 : e.objective ? 2 : 1);
  return pick.sort((a, b) => rank(a) - rank(b) || a.id - b.id).slice(0, 8).map((e) => String(e.id));
}

$("#compare-go").addEventListener("click", () => runCompare().catch((e) => showError(e.message)));

// Compares `order` (the route's order) or the ticked evaluations in the order they were ticked.
async function runCompare(order, latest = false) {
  const ids = order || ticked;
  if (!ids.length) return showError("pick at least one evaluation");
  const c = await api(`/v1/compare?evaluations=${ids.join(",")}&bins=30`);
  // By objective where that names one model, else by policy name (a sweep's children share one).
  const byObjective = {};
  c.items.forEach((it) => (byObjective[it.evaluation.objective] = (byObjective[it.evaluation.objective] || 0) + 1));
  const label = (it) => {
    const o = it.evaluation.objective;
    const name = o && byObjective[o] === 1 ? o : it.evaluation.policy_name || short(it.evaluation.policy_id);
    return `${name} #${it.evaluation.id}`;
  };
  const parts = [];
  if (latest) parts.push(el("p", { class: "note" }, `The latest experiment: ${c.items.length} evaluations on the same seeds, ${label(c.items[0])} as the baseline. Pick others above.`));
  parts.push(...tables(c.items.map((it) => [label(it), it.summary])));
  const paired = c.items.filter((it) => it.paired_vs_first);
  if (paired.length) {
    const cell = (v, range) => [el("td", { class: "num" }, fmt(v)), el("td", {}, ci(range))];
    parts.push(el("h3", {}, `Paired reward differences vs ${label(c.items[0])} (95 % bootstrap CI)`),
      el("table", { class: "paired" }, head(["Model", "Mean diff", "CI", "Median diff", "CI", "0.01-quantile diff", "CI", "CVaR 0.25 diff", "CI"]),
        el("tbody", {}, ...paired.map((it) => {
          const p = it.paired_vs_first;
          return el("tr", {}, el("td", {}, label(it)), el("td", { class: "num" }, pm(p.mean)), el("td", {}, ci(p.mean_ci)),
            ...cell(p.median, p.median_ci), ...cell(p.q01, p.q01_ci), ...cell(p.cvar_25, p.cvar_25_ci));
        }))));
  } else if (!c.same_seeds && !c.notes.length) {
    parts.push(el("p", {}, "These evaluations ran different seeds: no paired differences."));
  }
  if (c.notes.length) parts.push(el("ul", { class: "notes" }, ...c.notes.map((n) => el("li", { class: "note" }, n))));
  const legend = el("div", { class: "legend" }, ...c.items.map((it, i) =>
    el("span", {}, el("span", { class: "swatch", style: `background:${COLOURS[i % COLOURS.length]}` }), label(it))));
  const cdf = (key) => c.items.map((it) => ({ label: label(it), quantiles: it[key] }));
  parts.push(legend, el("div", { class: "charts" },
    cdfChart("Reward CDF", cdf("reward_quantiles"), 1),
    cdfChart("Reward CDF, the lowest 10 % (tail zoom)", cdf("tail_quantiles"), 0.1),
    histogramChart("Full-episode reward (Figure 4)", c.items.map((it) => ({ label: label(it), histogram: it.reward_histogram })), "full-episode reward"),
    histogramChart("Average velocity (Figure 5)", c.items.map((it) => ({ label: label(it), histogram: it.velocity_histogram })), "velocity toward the goal (m/s)")));
  if (c.same_seeds) parts.push(el("p", {}, el("a", { href: `#frontier/${ids.join(",")}` }, "The risk frontier of these evaluations")));
  $("#compare-result").replaceChildren(...parts);
}

// ---- frontier ----
async function loadFrontier() {
  const sweeps = (await api("/v1/jobs?limit=100")).items.filter((j) => j.kind === "sweep");
  if (!policies.length) await loadPolicies();
  $("#frontier-sweeps").replaceChildren(...(sweeps.length
    ? sweeps.map((j) => el("li", {}, el("a", { href: `#frontier/job/${j.id}` }, `sweep ${j.id}`), ` · ${describe(j)} · ${j.status}`))
    : [el("li", {}, "No sweeps yet: queue one on the Jobs page, or open the frontier of compared evaluations.")]));
  $("#frontier-result").replaceChildren();
}

async function showFrontier(path, what) {
  const f = await api(path);
  const pts = f.points;
  const parts = [el("h3", {}, `Risk frontier of ${what}`)];
  if (f.pending.length) {
    parts.push(el("p", {}, `${pts.length} of ${pts.length + f.pending.length} models evaluated (${Math.round(100 * f.progress)} %); waiting for ${f.pending.map((p) => `${p.label} (job ${p.job}, ${p.status} ${Math.round(100 * p.progress)} %)`).join(", ")}.`));
  }
  if (!pts.length) {
    parts.push(el("p", {}, "No model has finished yet."));
    $("#frontier-result").replaceChildren(...parts);
    return;
  }
  parts.push(el("p", {}, "Filled points are non-dominated: no other model has both a higher mean and a better tail (or a higher success rate and fewer collisions)."),
    el("div", { class: "charts" },
      scatterChart("Mean against the 0.01-quantile", pts, (p) => p.mean, (p) => p.q01, (p) => p.frontier.mean_q01, "mean reward", "0.01-quantile"),
      scatterChart("Mean against CVaR 0.25", pts, (p) => p.mean, (p) => p.cvar_25, (p) => p.frontier.mean_cvar_25, "mean reward", "CVaR 0.25"),
      scatterChart("Success against collisions", pts, (p) => p.collision_rate, (p) => p.success, (p) => p.frontier.success_collision, "collision rate", "success rate")));
  const mark = (b) => (b ? "✓" : "");
  parts.push(el("table", { class: "frontier" },
    head(["Model", ["Mean", "high"], ["0.01-quantile", "high"], ["CVaR 0.25", "high"], ["Success", "high"], ["Collisions", "low"], "Episodes", "Frontier: mean/q01", "mean/CVaR", "success/collisions"]),
    el("tbody", {}, ...pts.map((p) => el("tr", { "data-frontier-row": p.label },
      el("td", {}, el("a", { href: `#evaluations/${p.evaluation}` }, p.label)), el("td", { class: "num" }, fmt(p.mean)), el("td", { class: "num" }, fmt(p.q01)),
      el("td", { class: "num" }, fmt(p.cvar_25)), el("td", { class: "num" }, fmt(p.success)), el("td", { class: "num" }, fmt(p.collision_rate)),
      el("td", { class: "num" }, p.episodes), el("td", {}, mark(p.frontier.mean_q01)), el("td", {}, mark(p.frontier.mean_cvar_25)),
      el("td", {}, mark(p.frontier.success_collision)))))));
  markBest(parts[parts.length - 1]);
  $("#frontier-result").replaceChildren(...parts);
}

showTab(location.hash.slice(1));
