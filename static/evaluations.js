// The Evaluations page: one evaluation's tables, histograms, learning curve and episode replay.
import { $, el, fmt, short, pedsText, api, showError } from "/static/ui.js";
import { histogramChart, lineChart, tables } from "/static/charts.js";

let evaluations = [];

// Every evaluation, newest first: the list's pages of 200 followed to the end (at most 5,000).
export async function everyEvaluation() {
  let all = [], before = "";
  for (let page = 0; page < 25; page++) {
    const p = await api(`/v1/evaluations?limit=200${before}`);
    all = all.concat(p.items);
    if (p.next == null) break;
    before = `&before=${p.next}`;
  }
  return all;
}

export async function loadEvaluations() {
  evaluations = await everyEvaluation();
  $("#evaluation-table tbody").replaceChildren(...evaluations.map((e) => el("tr", { "data-evaluation": e.id },
    el("td", {}, e.id), el("td", {}, e.policy_name || short(e.policy_id)), el("td", {}, e.objective || "–"),
    el("td", {}, pedsText(e.config.peds)), el("td", { class: "num" }, `${e.episodes_done}/${e.episodes_total}`),
    el("td", {}, e.complete ? "yes" : "no"), el("td", {}, el("button", { onclick: () => openEvaluation(e.id) }, "open")))));
}

export async function openEvaluation(id) {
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
