// Charts drawn as SVG, and the paper's Tables 1–2.
import { el, fmt, pm, ci, COLOURS } from "/static/ui.js";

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
export function histogramChart(title, series, xlabel, w = 420, h = 240) {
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
export function cdfChart(title, series, top, w = 420, h = 240) {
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
export function lineChart(title, xs, ys, xlabel, ylabel, extra = null, w = 420, h = 240) {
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
export function scatterChart(title, points, fx, fy, on, xlabel, ylabel, w = 460, h = 300) {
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
export function markBest(table) {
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

export const head = (names) => el("thead", {}, el("tr", {}, ...names.map((n) => (Array.isArray(n) ? el("th", { "data-better": n[1] }, n[0]) : el("th", {}, n)))));

export function tables(rows) {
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
