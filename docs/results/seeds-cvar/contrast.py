"""CVaR_0.25 − AVG across Stage 2 seeds, from two `cptrl reproduce` runs on the same test seeds.

`docs/results/seeds/` holds the AVG and CPT arms, `docs/results/seeds-cvar/` the CVaR arm of the
same experiment (same Stage 1 model, Stage 2 seeds, budget and 1,000 test seeds), run apart for
time. A paired contrast's per-seed value is the difference of the two models' statistics on the same
test seeds — what `cptrl reproduce` reports for pairs inside one run — so the across-seed summary
(mean, sd, Student's t 95 % interval over the seed pairs) is computed here the same way. This
script first checks that on the contrasts the Rust run did report (CPT − AVG), then prints the
CVaR ones as Markdown rows.

    python3 docs/results/seeds-cvar/contrast.py
"""
import json
import math
import pathlib
import statistics

HERE = pathlib.Path(__file__).parent
# Student's t 0.975-quantile by n (df = n − 1), the 4-decimal table crates/risk/src/spread.rs uses.
T975 = {2: 12.7062, 3: 4.3027, 4: 3.1824, 5: 2.7764, 6: 2.5706}
STATS = {
    "mean": lambda s: s["rewards"]["mean"]["mean"],
    "median": lambda s: s["rewards"]["median"],
    "q01": lambda s: s["rewards"]["q01"],
    "cvar_25": lambda s: s["scores"]["cvar_25"],
    "success": lambda s: s["behaviour"]["success"],
}


def summaries(results):
    return {(r["model"], r["condition"]): r["summary"] for r in results["rows"]}


def across(values):
    m, sd = statistics.mean(values), statistics.stdev(values)
    h = T975[len(values)] * sd / math.sqrt(len(values))
    return m, m - h, m + h


def contrast(rows_a, a, rows_b, b, cond, seeds, stat):
    def model(arm, s):
        return arm if arm == "Stage1" else f"{arm}-s{s}"

    return [
        STATS[stat](rows_a[(model(a, s), cond)]) - STATS[stat](rows_b[(model(b, s), cond)])
        for s in seeds
    ]


def check_against_rust(seeds_run):
    rows = summaries(seeds_run)
    for c in seeds_run["contrasts"]:
        for stat in ("mean", "median", "q01", "cvar_25"):
            ours = contrast(rows, c["a"], rows, c["b"], c["condition"], c["seeds"], stat)
            theirs = c[stat]["values"]
            assert all(abs(x - y) < 1e-12 for x, y in zip(ours, theirs)), (c["a"], c["b"], stat)
            lo, hi = c[stat]["ci"]["lo"], c[stat]["ci"]["hi"]
            _, olo, ohi = across(ours)
            assert abs(lo - olo) < 1e-9 and abs(hi - ohi) < 1e-9, (c["a"], c["b"], stat)


def non_dominated(points):
    """Pareto front, as crates/risk/src/frontier.rs: dominated = another point at least as good
    on both and strictly better on one."""
    return [
        not any(q[0] >= p[0] and q[1] >= p[1] and (q[0] > p[0] or q[1] > p[1]) for q in points)
        for p in points
    ]


def frontier(rows, cond):
    models = sorted(m for (m, c) in rows if c == cond)
    st = {m: {k: f(rows[(m, cond)]) for k, f in STATS.items()} for m in models}
    for tail in ("q01", "cvar_25"):
        marks = non_dominated([(st[m]["mean"], st[m][tail]) for m in models])
        on = [m for m, ok in zip(models, marks) if ok]
        print(f"frontier mean/{tail}, {cond}: " + "; ".join(
            f"{m} (mean {st[m]['mean']:.3f}, q01 {st[m]['q01']:.3f}, CVaR {st[m]['cvar_25']:.3f},"
            f" success {st[m]['success']:.3f})" for m in on))


def fmt(x):
    return f"{x:+.3f}".replace("-", "−")


def main():
    avg_cpt = json.loads((HERE.parent / "seeds" / "results.json").read_text())
    cvar = json.loads((HERE / "results.json").read_text())
    check_against_rust(avg_cpt)
    check_against_rust(cvar)
    rows_avg, rows_cvar = summaries(avg_cpt), summaries(cvar)
    seeds = cvar["config"]["seeds"]
    assert seeds == avg_cpt["config"]["seeds"]
    for key in ("test_episodes", "test_seed_base", "conditions", "stage1"):
        assert cvar["config"][key] == avg_cpt["config"][key], key
    # The Stage 1 model, evaluated in both runs on the same seeds, must give the same numbers.
    for cond in ("10", "11-15"):
        assert rows_avg[("Stage1", cond)] == rows_cvar[("Stage1", cond)], cond
    for cond in ("10", "11-15"):
        for a in cvar["across_seeds"]:
            if a["condition"] != cond:
                continue
            cells = [
                f"{a[k]['mean']:.3f} ({a[k]['ci']['lo']:.3f} … {a[k]['ci']['hi']:.3f})".replace("-", "−")
                for k in ("mean", "median", "q01", "cvar_25", "success")
            ]
            print(f"| {a['arm']}, {cond.replace('-', '–')} | " + " | ".join(cells) + " |")
    for c in cvar["contrasts"]:
        cells = [f"{fmt(c[k]['mean'])} ({fmt(c[k]['ci']['lo'])} … {fmt(c[k]['ci']['hi'])})"
                 for k in ("mean", "median", "q01", "cvar_25")]
        print(f"| {c['a']} − {c['b']}, {c['condition']} | " + " | ".join(cells) + " |")
    print("| Paired contrast | Mean | Median | 0.01-quantile | CVaR_0.25 | Success |")
    print("| --- | --- | --- | --- | --- | --- |")
    for cond in ("10", "11-15"):
        for a, b, label in (
            ("CVaR_0.25", "AVG", "CVaR − AVG, re-initialised"),
            ("CVaR_0.25-warm", "AVG-warm", "CVaR − AVG, warm start"),
            ("CVaR_0.25", "CPT", "CVaR − CPT, re-initialised"),
            ("CVaR_0.25-warm", "CPT-warm", "CVaR − CPT, warm start"),
        ):
            cells = []
            for stat in ("mean", "median", "q01", "cvar_25", "success"):
                m, lo, hi = across(contrast(rows_cvar, a, rows_avg, b, cond, seeds, stat))
                cells.append(f"{fmt(m)} ({fmt(lo)} … {fmt(hi)})")
            print(f"| {label}, {cond.replace('-', '–')} | " + " | ".join(cells) + " |")
    both = {**rows_avg, **rows_cvar}
    print(f"\n{len({m for m, _ in both})} models")
    for cond in ("10", "11-15"):
        frontier(both, cond)


if __name__ == "__main__":
    main()
