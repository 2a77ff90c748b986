// The Compare page: evaluations side by side, paired on shared seeds, the first ticked the baseline.
import { $, el, fmt, pm, short, ci, pedsText, COLOURS, api, showError } from "/static/ui.js";
import { histogramChart, cdfChart, head, tables } from "/static/charts.js";
import { everyEvaluation } from "/static/evaluations.js";

// Every evaluation, newest first, as the page last read them.
let evaluations = [];

// The ticked evaluations in the order they were ticked: the first is the baseline.
let ticked = [];

export async function loadCompare() {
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
export function tick(ids) {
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
export function latestExperiment() {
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
export async function runCompare(order, latest = false) {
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
