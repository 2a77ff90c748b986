#!/usr/bin/env python3
"""Each Stage 2 seed's CPT and CVaR_0.25 heads against the same seed's AVG head, on the head's own
measure, over the 5,000 test episodes: paired bootstrap intervals (1,000 resamples, seed 0).

The measures are `../lr/fresh_seeds.py`'s, written from the paper's formulas; each head's values
are first checked against `cptrl reproduce`'s own summary in results.json.

    python3 docs/results/lr-warm-1500/per_seed.py runs/lr-warm-1500
"""
import json
import os
import random
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "lr"))
from fresh_seeds import FULL_PROGRESS_M, cpt, cvar, mean  # noqa: E402

MEASURES = {"CPT": cpt, "CVaR_0.25": cvar}


def load(run, model):
    rows = map(json.loads, open(os.path.join(run, f"eval-{model}-10.jsonl")))
    return {r["seed"]: (r["reward"], r["progress_m"] / FULL_PROGRESS_M) for r in rows}


def check(run):
    for row in json.load(open(os.path.join(run, "results.json")))["rows"]:
        eps = list(load(run, row["model"]).values())
        s = row["summary"]
        for ours, theirs in ((cpt(eps), s["scores"]["cpt"]), (cvar(eps), s["scores"]["cvar_25"]),
                             (mean(eps), s["rewards"]["mean"]["mean"])):
            assert abs(ours - theirs) < 1e-9, f"{row['model']}: {ours} here, {theirs} in cptrl"


def paired(a, b, fn, rng, n=1000):
    seeds = sorted(a)
    assert sorted(b) == seeds, "the heads ran different seeds"
    xa, xb = [a[s] for s in seeds], [b[s] for s in seeds]
    diffs = []
    for _ in range(n):
        idx = [rng.randrange(len(seeds)) for _ in seeds]
        diffs.append(fn([xa[i] for i in idx]) - fn([xb[i] for i in idx]))
    diffs.sort()
    return fn(xa) - fn(xb), diffs[int(0.025 * n)], diffs[int(0.975 * n) - 1]


def main(run):
    check(run)
    rng = random.Random(0)
    for seed in (0, 1, 2):
        avg = load(run, f"AVG-warm-s{seed}")
        for model, fn in MEASURES.items():
            d, lo, hi = paired(load(run, f"{model}-warm-s{seed}"), avg, fn, rng)
            print(f"seed {seed}: {model} − AVG on {model}: {d:+.3f} ({lo:+.3f} … {hi:+.3f})")


if __name__ == "__main__":
    main(sys.argv[1])
