// The Frontier page: sweeps' and compared evaluations' risk frontiers.
import { $, el, fmt, api } from "/static/ui.js";
import { head, markBest, scatterChart } from "/static/charts.js";
import { loadPolicies, policies } from "/static/policies.js";
import { describe } from "/static/jobs.js";

export async function loadFrontier() {
  const sweeps = (await api("/v1/jobs?limit=100")).items.filter((j) => j.kind === "sweep");
  if (!policies.length) await loadPolicies();
  $("#frontier-sweeps").replaceChildren(...(sweeps.length
    ? sweeps.map((j) => el("li", {}, el("a", { href: `#frontier/job/${j.id}` }, `sweep ${j.id}`), ` · ${describe(j)} · ${j.status}`))
    : [el("li", {}, "No sweeps yet: queue one on the Jobs page, or open the frontier of compared evaluations.")]));
  $("#frontier-result").replaceChildren();
}

export async function showFrontier(path, what) {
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
