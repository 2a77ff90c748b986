// cptrl's browser UI: plain JavaScript modules over the /v1 API, nothing fetched from elsewhere.
// This one routes between the pages; each page is a module of its own.
import { showError } from "/static/ui.js";
import { loadPolicies } from "/static/policies.js";
import { loadJobs } from "/static/jobs.js";
import { loadEvaluations, openEvaluation } from "/static/evaluations.js";
import { loadCompare, tick, latestExperiment, runCompare } from "/static/compare.js";
import { loadFrontier, showFrontier } from "/static/frontier.js";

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

showTab(location.hash.slice(1));
