#!/usr/bin/env python3
"""Each shipped Stage 2 head against the shipped AVG head, on its own objective, on seeds no run
used: paired bootstrap intervals of the difference in the mean, CVaR_0.25 and the paper's CPT
value (TK92 utility and weights, the dynamic reference of eq. 4).

The measures are written here again, in Python, from the paper's formulas — Algorithm 1 for CPT,
the fractional-atom tail mean for CVaR — and checked against `cptrl evaluate`'s own summary of
each model before any interval is printed, so the two implementations vouch for each other.

    for m in AVG CPT CVaR_0.25; do
      target/release/cptrl evaluate --policy models/stage2-cpu-$m.onnx --episodes 2000 \
        --seed-base 5497558138880 --episodes-out /tmp/fresh-$m.jsonl > /tmp/fresh-$m.json
    done
    python3 docs/results/lr/fresh_seeds.py /tmp/fresh
"""
import json
import math
import random
import sys

FULL_PROGRESS_M = 10.0  # the cpu preset's route: 10 m from start to goal


def tk(p, eta):
    if p <= 0.0 or p >= 1.0:
        return min(max(p, 0.0), 1.0)
    a = p**eta
    return a / (a + (1.0 - p) ** eta) ** (1.0 / eta)


def cpt(episodes):
    """Algorithm 1 with u⁺(x) = x^0.88, u⁻(x) = 2.25·(−x)^0.88, w⁺ = TK(0.61), w⁻ = TK(0.69), on
    reward − (0.5 − 0.3·progress fraction)."""
    xs = sorted(r - (0.5 - 0.3 * f) for r, f in episodes)
    m = len(xs)
    gains = sum(
        xs[i] ** 0.88 * (tk((m - i) / m, 0.61) - tk((m - i - 1) / m, 0.61))
        for i in range(m)
        if xs[i] > 0
    )
    losses = sum(
        2.25 * (-xs[i]) ** 0.88 * (tk((i + 1) / m, 0.69) - tk(i / m, 0.69))
        for i in range(m)
        if xs[i] < 0
    )
    return gains - losses


def cvar(episodes, alpha=0.25):
    xs = sorted(r for r, _ in episodes)
    k = alpha * len(xs)
    whole = min(int(math.floor(k)), len(xs))
    total = sum(xs[:whole])
    if k > whole and whole < len(xs):
        total += (k - whole) * xs[whole]
    return total / k


def mean(episodes):
    return sum(r for r, _ in episodes) / len(episodes)


MEASURES = {"AVG": mean, "CVaR_0.25": cvar, "CPT": cpt}


def load(prefix, model):
    rows = [json.loads(line) for line in open(f"{prefix}-{model}.jsonl")]
    summary = json.load(open(f"{prefix}-{model}.json"))["summary"]
    return {r["seed"]: (r["reward"], r["progress_m"] / FULL_PROGRESS_M) for r in rows}, summary


def main(prefix, boot=2000):
    data = {m: load(prefix, m) for m in ("AVG", "CPT", "CVaR_0.25")}
    for model, (eps, summary) in data.items():
        values = list(eps.values())
        for name, key in (("AVG", "mean"), ("CVaR_0.25", "cvar_25"), ("CPT", "cpt")):
            ours, theirs = MEASURES[name](values), summary["scores"][key]
            assert abs(ours - theirs) < 1e-9, f"{model} {name}: {ours} here, {theirs} in cptrl"
    seeds = sorted(data["AVG"][0])
    assert all(sorted(d[0]) == seeds for d in data.values()), "the models ran different seeds"
    rng = random.Random(0)
    draws = [[rng.choice(seeds) for _ in seeds] for _ in range(boot)]
    print(f"{len(seeds)} paired seeds from {seeds[0]}; {boot} bootstrap resamples of the seeds")
    print("| head − AVG head | measure | difference | 95 % paired bootstrap interval |")
    print("| --- | --- | --- | --- |")
    for model, measure in (("CPT", "CPT"), ("CVaR_0.25", "CVaR_0.25"), ("CPT", "AVG"), ("CVaR_0.25", "AVG")):
        f, a, b = MEASURES[measure], data[model][0], data["AVG"][0]
        point = f([a[s] for s in seeds]) - f([b[s] for s in seeds])
        diffs = sorted(f([a[s] for s in d]) - f([b[s] for s in d]) for d in draws)
        lo, hi = diffs[int(0.025 * boot)], diffs[int(0.975 * boot) - 1]
        print(f"| {model} | {measure} | {point:+.4f} | {lo:+.4f} … {hi:+.4f} |")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "/tmp/fresh")
