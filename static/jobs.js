// The Jobs page: the queue with live progress, and the form that estimates and submits a job.
import { $, el, fmt, short, pedsText, objectiveLabel, seconds, api, showError, defaults } from "/static/ui.js";
import { policies, loadPolicies } from "/static/policies.js";

const jobRows = new Map();

const policyName = (id) => {
  const p = policies.find((x) => x.id === id);
  return p ? p.name : short(id);
};

// What a job does, in words: its kind, policy, objective, pedestrians and episodes.
export function describe(j) {
  const p = j.params || {};
  const ev = p.evaluation || {};
  const episodes = `${ev.episodes ?? defaults.evaluation.episodes} episodes, ${pedsText(ev.peds)} pedestrians`;
  const low = j.priority < 0 ? " · low priority (shipped model)" : "";
  switch (j.kind) {
    case "evaluate": return `evaluate ${policyName(p.policy)} · ${episodes}${low}`;
    case "stage2": {
      const s2 = p.stage2 || {};
      return `Stage 2 ${objectiveLabel(s2.objective)} of ${policyName(p.policy)} · ${s2.updates ?? defaults.stage2.updates} ${s2.optimizer === "likelihood_ratio" ? "likelihood-ratio" : "SPSA"} updates${s2.init === "stage1" ? " from the Stage 1 head" : ""}, then ${episodes}${low}`;
    }
    case "sweep": {
      const axes = Object.entries(p.grid || {}).filter(([, v]) => v.length).map(([k, v]) => `${k} ${v.join("/")}`);
      return `sweep of ${policyName(p.stage1)} over ${axes.join(", ")} · ${episodes} each`;
    }
    case "train": return `Stage 1 (PPO, ${(p.ppo && p.ppo.preset) || defaults.ppo.preset} preset)`;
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

export async function loadJobs() {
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

// The form starts from the service's defaults: a job submitted untouched is the default job.
$("#job-episodes").value = defaults.evaluation.episodes;
$("#job-peds").value = pedsText(defaults.evaluation.peds);
$("#job-updates").value = defaults.stage2.updates;
$("#job-optimizer").value = defaults.stage2.optimizer;
$("#job-init").value = defaults.stage2.init;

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
