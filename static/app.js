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
// Routes: #policies, #jobs, #evaluations, #evaluations/ID (opens one), #compare, #compare/ID,ID,…
async function showTab(route) {
  const [name, arg] = route.split("/");
  const tab = ["policies", "jobs", "evaluations", "compare"].includes(name) ? name : "policies";
  document.querySelectorAll(".tab").forEach((t) => (t.hidden = t.id !== tab));
  document.querySelectorAll("nav a").forEach((a) => a.classList.toggle("active", a.dataset.tab === tab));
  await ({ policies: loadPolicies, jobs: loadJobs, evaluations: loadEvaluations, compare: loadCompare })[tab]();
  if (arg && tab === "evaluations") await openEvaluation(Number(arg));
  if (arg && tab === "compare") {
    const ids = arg.split(",");
    document.querySelectorAll("#compare-picks input").forEach((c) => (c.checked = ids.includes(c.value)));
    await runCompare(ids);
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
  const file = $("#upload-file").files[0];
  const name = encodeURIComponent($("#upload-name").value);
  await api(`/v1/policies?name=${name}`, { method: "POST", body: file, headers: { "Content-Type": "application/octet-stream" } });
  loadPolicies();
});

$("#alias-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  await api(`/v1/aliases/${$("#alias-name").value}`, { method: "PUT", json: { policy: $("#alias-policy").value } });
  loadPolicies();
});

// ---- jobs ----
const jobRows = new Map();

function jobRow(j) {
  const pct = Math.round(100 * j.progress);
  const d = j.detail;
  const detail = d ? `${d.phase} ${d.done}/${d.total}${d.eta_s != null ? ` · ETA ${Math.round(d.eta_s)} s` : ""}${d.metric != null ? ` · ${fmt(d.metric)}` : ""}` : "";
  const result = j.result ? (j.result.evaluation != null ? el("a", { href: "#evaluations", onclick: () => setTimeout(() => openEvaluation(j.result.evaluation), 0) }, `evaluation ${j.result.evaluation}`) : "") : (j.error || "");
  const live = j.status === "queued" || j.status === "running";
  return el("tr", { "data-job": j.id, "data-status": j.status },
    el("td", {}, j.id), el("td", {}, j.kind), el("td", { class: "status" }, j.status),
    el("td", {}, el("span", { class: "bar" }, el("span", { style: `width:${pct}%` })), ` ${pct}%`),
    el("td", {}, detail), el("td", {}, result),
    el("td", {}, live ? el("button", { onclick: () => api(`/v1/jobs/${j.id}/cancel`, { method: "POST" }) }, "cancel") : ""));
}

async function loadJobs() {
  const jobs = (await api("/v1/jobs?limit=100")).items;
  jobRows.clear();
  jobs.forEach((j) => jobRows.set(j.id, j));
  renderJobs();
  subscribeJobs();
  if (!policies.length) await loadPolicies();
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
  renderJobs();
}

function pedCount(text) {
  const m = text.trim().match(/^(\d+)(?:-(\d+))?$/);
  if (!m) throw new Error("pedestrians: N or A-B");
  return m[2] ? { min: Number(m[1]), max: Number(m[2]) } : Number(m[1]);
}

$("#job-kind").addEventListener("change", () => {
  document.querySelectorAll(".stage2-only").forEach((e) => (e.hidden = $("#job-kind").value !== "stage2"));
});
$("#job-kind").dispatchEvent(new Event("change"));

$("#job-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const evaluation = { episodes: Number($("#job-episodes").value), peds: pedCount($("#job-peds").value) };
  const spec = { kind: $("#job-kind").value, policy: $("#job-policy").value, evaluation };
  if (spec.kind === "stage2") {
    const o = $("#job-objective").value;
    spec.stage2 = { objective: o === "cvar" ? { measure: "cvar", alpha: 0.25 } : o === "mean" ? { measure: "mean" } : { measure: "cpt" }, updates: Number($("#job-updates").value) };
  }
  const j = await api("/v1/jobs", { method: "POST", json: spec });
  jobRows.set(j.id, j);
  renderJobs();
});

// ---- charts (SVG) ----
const SVG = "http://www.w3.org/2000/svg";
function svg(tag, attrs) {
  const e = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  return e;
}

// Step outlines of histograms sharing edges (one per series), like the paper's Figures 4–5.
function histogramChart(title, series, w = 420, h = 220) {
  const pad = 36;
  const root = svg("svg", { width: w, height: h, class: "chart", role: "img", "aria-label": title });
  const edges = series[0].histogram.edges;
  const lo = edges[0], hi = edges[edges.length - 1];
  const total = (s) => s.histogram.counts.reduce((a, b) => a + b, 0) || 1;
  const ymax = Math.max(...series.flatMap((s) => s.histogram.counts.map((c) => c / total(s)))) || 1;
  const x = (v) => pad + ((v - lo) / (hi - lo || 1)) * (w - 2 * pad);
  const y = (f) => h - pad - (f / ymax) * (h - 2 * pad);
  root.append(svg("line", { x1: pad, y1: h - pad, x2: w - pad, y2: h - pad, stroke: "#555" }));
  root.append(svg("line", { x1: pad, y1: pad, x2: pad, y2: h - pad, stroke: "#555" }));
  for (let k = 0; k <= 4; k++) {
    const v = lo + ((hi - lo) * k) / 4;
    const t = svg("text", { x: x(v), y: h - pad + 14, "font-size": 10, "text-anchor": "middle" });
    t.textContent = fmt(v, 2);
    root.append(t);
  }
  const t = svg("text", { x: w / 2, y: 14, "font-size": 12, "text-anchor": "middle" });
  t.textContent = title;
  root.append(t);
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

function lineChart(title, xs, ys, w = 420, h = 220) {
  const pad = 36;
  const root = svg("svg", { width: w, height: h, class: "chart", role: "img", "aria-label": title });
  const [x0, x1] = [Math.min(...xs), Math.max(...xs)];
  const [y0, y1] = [Math.min(...ys), Math.max(...ys)];
  const x = (v) => pad + ((v - x0) / (x1 - x0 || 1)) * (w - 2 * pad);
  const y = (v) => h - pad - ((v - y0) / (y1 - y0 || 1)) * (h - 2 * pad);
  root.append(svg("path", { d: xs.map((v, i) => `${i ? "L" : "M"} ${x(v)} ${y(ys[i])}`).join(" "), fill: "none", stroke: COLOURS[0] }));
  const t = svg("text", { x: w / 2, y: 14, "font-size": 12, "text-anchor": "middle" });
  t.textContent = `${title} (${fmt(y0)} … ${fmt(y1)})`;
  root.append(t);
  return root;
}

// Marks the best (highest) cell of each numeric column; time is not marked — a short episode is
// as often a collision as a quick arrival.
function markBest(table) {
  const rows = [...table.querySelectorAll("tbody tr")];
  if (rows.length < 2) return table;
  const heads = [...table.querySelectorAll("thead th")].map((h) => h.textContent);
  heads.forEach((h, c) => {
    if (c === 0 || h.startsWith("Time")) return;
    const vals = rows.map((r) => parseFloat(r.children[c].textContent));
    const best = Math.max(...vals);
    rows.forEach((r, i) => { if (vals[i] === best) r.children[c].classList.add("best"); });
  });
  return table;
}

function tables(rows) {
  const t1 = el("table", { class: "table1" },
    el("thead", {}, el("tr", {}, ...["Model", "Mean", "Median", "0.01-quantile", "CPT", "CVaR 0.25"].map((h) => el("th", {}, h)))),
    el("tbody", {}, ...rows.map(([label, s]) => el("tr", {},
      el("td", {}, label), el("td", { class: "num" }, pm(s.rewards.mean)), el("td", { class: "num" }, fmt(s.rewards.median)),
      el("td", { class: "num" }, fmt(s.rewards.q01)), el("td", { class: "num" }, fmt(s.scores.cpt)), el("td", { class: "num" }, fmt(s.scores.cvar_25))))));
  const t2 = el("table", { class: "table2" },
    el("thead", {}, el("tr", {}, ...["Model", "Progress (m)", "Time (s)", "Velocity (m/s)", "Success"].map((h) => el("th", {}, h)))),
    el("tbody", {}, ...rows.map(([label, s]) => el("tr", {},
      el("td", {}, label), el("td", { class: "num" }, pm(s.behaviour.progress_m, 2)), el("td", { class: "num" }, pm(s.behaviour.time_s, 2)),
      el("td", { class: "num" }, pm(s.behaviour.velocity_mps)), el("td", { class: "num" }, fmt(s.behaviour.success))))));
  return [el("h3", {}, "Rewards (Table 1)"), markBest(t1), el("h3", {}, "Behaviour (Table 2)"), markBest(t2)];
}

// ---- evaluations ----
let evaluations = [];

async function loadEvaluations() {
  evaluations = await api("/v1/evaluations");
  $("#evaluation-table tbody").replaceChildren(...evaluations.map((e) => el("tr", { "data-evaluation": e.id },
    el("td", {}, e.id), el("td", {}, e.policy_name || short(e.policy_id)), el("td", {}, e.objective || "–"),
    el("td", {}, JSON.stringify(e.config.peds)), el("td", { class: "num" }, `${e.episodes_done}/${e.episodes_total}`),
    el("td", {}, e.complete ? "yes" : "no"), el("td", {}, el("button", { onclick: () => openEvaluation(e.id) }, "open")))));
}

async function openEvaluation(id) {
  const d = await api(`/v1/evaluations/${id}`);
  const out = $("#evaluation-detail");
  const label = d.policy_name || short(d.policy_id);
  const parts = [el("h3", {}, `Evaluation ${id}: ${label}`)];
  if (d.summary) parts.push(...tables([[label, d.summary]]));
  const charts = el("div", { class: "charts" });
  for (const [metric, title] of [["reward", "Full-episode reward (Figure 4)"], ["velocity", "Average velocity, m/s (Figure 5)"]]) {
    const h = await api(`/v1/evaluations/${id}/histogram?metric=${metric}&bins=30`);
    charts.append(histogramChart(title, [{ label, histogram: h }]));
  }
  if (d.job_id) {
    const job = await api(`/v1/jobs/${d.job_id}`);
    if (job.kind === "stage2" && job.result && job.result.curve) {
      const c = job.result.curve;
      charts.append(lineChart("Stage 2 objective per update (Figure 3)", c.map((p) => p.iteration), c.map((p) => p.objective)));
    }
  }
  parts.push(charts);
  const idx = el("input", { type: "number", min: 0, value: 0, id: "replay-idx" });
  const canvas = el("canvas", { width: 360, height: 360, id: "replay" });
  const view = el("canvas", { width: 256, height: 256, id: "replay-observation", title: "the robot's newest observation frame" });
  parts.push(el("h3", {}, "Episode replay"), el("div", {}, "Episode ", idx, " ", el("button", { onclick: () => replay(id, Number(idx.value), canvas, view) }, "play")),
    el("div", { class: "charts" }, canvas, view));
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

async function replay(id, idx, canvas, view) {
  const r = await api(`/v1/evaluations/${id}/episodes/${idx}/trajectory?frames=true`);
  const t = r.trajectory;
  const ctx = canvas.getContext("2d");
  const obstacles = t.obstacles || [];
  const all = t.steps.flatMap((s) => [s.robot, ...s.peds]).concat([t.start, t.goal], ...obstacles);
  const extent = Math.max(...all.map((p) => Math.max(Math.abs(p[0]), Math.abs(p[1])))) + 1;
  const scale = canvas.width / (2 * extent);
  const px = (p) => [canvas.width / 2 + p[0] * scale, canvas.height / 2 - p[1] * scale];
  const disc = (p, r, colour) => {
    const [x, y] = px(p);
    ctx.beginPath();
    ctx.arc(x, y, r * scale, 0, 2 * Math.PI);
    ctx.fillStyle = colour;
    ctx.fill();
  };
  let k = 0;
  const frame = () => {
    const s = t.steps[k];
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    ctx.fillStyle = "#9ca3af";
    obstacles.forEach((ring) => {
      ctx.beginPath();
      ring.forEach((p, i) => (i ? ctx.lineTo : ctx.moveTo).apply(ctx, px(p)));
      ctx.closePath();
      ctx.fill();
    });
    disc(t.goal, t.robot_radius_m, "#10b981");
    s.peds.forEach((p) => disc(p, t.ped_radius_m, "#6b7280"));
    disc(s.robot, t.robot_radius_m, "#3b82f6");
    ctx.fillStyle = "#000";
    ctx.fillText(`t = ${fmt(s.time_s, 2)} s · ${r.outcome.outcome}`, 8, 14);
    if (r.frames_u8_base64) drawFrame(view, r.frame_shape, r.frames_u8_base64[k]);
    if (++k < t.steps.length) setTimeout(frame, 80);
  };
  frame();
}

// ---- compare ----
async function loadCompare() {
  evaluations = await api("/v1/evaluations");
  $("#compare-picks").replaceChildren(...evaluations.filter((e) => e.episodes_done > 0).map((e) =>
    el("label", { style: "display:block" }, el("input", { type: "checkbox", value: e.id }),
      ` ${e.id}: ${e.policy_name || short(e.policy_id)} ${e.objective ? `(${e.objective})` : ""} · peds ${JSON.stringify(e.config.peds)} · ${e.episodes_done} episodes`)));
}

$("#compare-go").addEventListener("click", () => runCompare());

// Compares `order` (the route's order) or the checked evaluations in list order.
async function runCompare(order) {
  const ids = order || [...document.querySelectorAll("#compare-picks input:checked")].map((c) => c.value);
  if (!ids.length) return showError("pick at least one evaluation");
  const c = await api(`/v1/compare?evaluations=${ids.join(",")}&bins=30`);
  const label = (it) => `${it.evaluation.objective || it.evaluation.policy_name || short(it.evaluation.policy_id)} #${it.evaluation.id}`;
  const parts = tables(c.items.map((it) => [label(it), it.summary]));
  const paired = c.items.filter((it) => it.paired_vs_first);
  if (paired.length) {
    parts.push(el("h3", {}, `Paired reward differences vs ${label(c.items[0])} (95 % bootstrap CI)`),
      el("table", {}, el("thead", {}, el("tr", {}, ...["Model", "Mean diff", "CI", "Median diff", "CI"].map((h) => el("th", {}, h)))),
        el("tbody", {}, ...paired.map((it) => {
          const p = it.paired_vs_first;
          return el("tr", {}, el("td", {}, label(it)), el("td", { class: "num" }, pm(p.mean)), el("td", {}, `[${fmt(p.mean_ci.lo)}, ${fmt(p.mean_ci.hi)}]`),
            el("td", { class: "num" }, fmt(p.median)), el("td", {}, `[${fmt(p.median_ci.lo)}, ${fmt(p.median_ci.hi)}]`));
        }))));
  } else if (!c.same_seeds) {
    parts.push(el("p", {}, "These evaluations ran different seeds: no paired differences."));
  }
  const legend = el("div", { class: "legend" }, ...c.items.map((it, i) =>
    el("span", {}, el("span", { class: "swatch", style: `background:${COLOURS[i % COLOURS.length]}` }), label(it))));
  parts.push(legend, el("div", { class: "charts" },
    histogramChart("Full-episode reward (Figure 4)", c.items.map((it) => ({ label: label(it), histogram: it.reward_histogram }))),
    histogramChart("Average velocity, m/s (Figure 5)", c.items.map((it) => ({ label: label(it), histogram: it.velocity_histogram })))));
  $("#compare-result").replaceChildren(...parts);
}

showTab(location.hash.slice(1));
