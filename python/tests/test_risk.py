"""cptrl.risk against closed forms worked by hand and against the `cptrl risk` CLI."""

import json

import numpy as np
import pytest

from cptrl import risk
from conftest import run_json


def tk92_value(xs, ref=0.0):
    """Algorithm 1 written out from the paper's formulas, independently of the Rust code."""
    x = np.sort(np.asarray(xs, dtype=float) - ref)
    m = len(x)

    def w(p, g):
        return p**g / (p**g + (1 - p) ** g) ** (1 / g)

    total = 0.0
    for i in range(1, m + 1):
        xi = x[i - 1]
        if xi >= 0:
            total += xi**0.88 * (w((m + 1 - i) / m, 0.61) - w((m - i) / m, 0.61))
        else:
            total -= 2.25 * (-xi) ** 0.88 * (w(i / m, 0.69) - w((i - 1) / m, 0.69))
    return total


def test_cpt_matches_the_formula_worked_independently():
    rng = np.random.default_rng(3)
    for _ in range(20):
        xs = rng.normal(0.2, 0.5, size=rng.integers(1, 200))
        ref = float(rng.normal(0, 0.3))
        assert risk.cpt(xs, reference=ref) == pytest.approx(tk92_value(xs, ref), rel=1e-12, abs=1e-12)


def test_cpt_two_point_case_by_hand():
    # One gain of 1 and one loss of 1 from 0: C+ = w+(1/2), C- = 2.25 w-(1/2).
    w = lambda p, g: p**g / (p**g + (1 - p) ** g) ** (1 / g)
    assert risk.cpt([1.0, -1.0]) == pytest.approx(w(0.5, 0.61) - 2.25 * w(0.5, 0.69), rel=1e-14)


def test_identity_cpt_is_the_mean_and_per_sample_reference():
    xs = np.array([0.3, -0.2, 0.9, 0.1])
    identity = {"utility": {"kind": "identity"}, "gains": {"kind": "identity"}, "losses": {"kind": "identity"}}
    assert risk.cpt(xs, params=identity) == pytest.approx(xs.mean(), rel=1e-14)
    refs = np.array([0.1, 0.1, 0.5, 0.0])
    assert risk.cpt(xs, reference=refs) == pytest.approx(tk92_value(xs - refs))


def test_cvar_mean_and_exp_utility_closed_forms():
    xs = np.arange(1.0, 101.0)  # 1..100
    assert risk.cvar(xs, 0.1) == pytest.approx(5.5)  # mean of 1..10
    assert risk.cvar(xs, 1.0) == pytest.approx(50.5)
    assert risk.mean(xs) == pytest.approx(50.5)
    assert risk.exp_utility([0.0, 0.0], 2.0) == pytest.approx(0.0)
    ys = np.array([0.0, 1.0])
    assert risk.exp_utility(ys, 1.0) == pytest.approx(np.log((1 + np.e) / 2))
    with pytest.raises(ValueError, match="alpha"):
        risk.cvar(xs, 0.0)
    with pytest.raises(ValueError):
        risk.mean([])
    with pytest.raises(ValueError, match="finite|NaN|nan"):
        risk.mean([1.0, float("nan")])


def test_report_equals_the_cli_on_the_same_request(cptrl_bin):
    rng = np.random.default_rng(11)
    samples = [{"reward": float(r), "progress_frac": float(p)} for r, p in zip(rng.normal(0.4, 0.3, 500), rng.uniform(0, 1, 500))]
    for request in [
        {"samples": samples},
        {"samples": samples, "measure": {"measure": "cvar", "alpha": 0.25}},
        {"samples": [s["reward"] for s in samples], "reference": 0.1},
        {"samples": samples, "reference": {"rule": "progress", "p_ref": 0.5, "t_ref_max": -0.3}},
    ]:
        cli = run_json(cptrl_bin, "risk", stdin=json.dumps(request))
        py = risk.report(**request)
        assert py == cli


def test_paper_cpt_and_summarize_agree_with_the_cli(cptrl_bin):
    rng = np.random.default_rng(12)
    n = 300
    reward = rng.normal(0.4, 0.3, n)
    progress_m = rng.uniform(0, 10, n)
    time_s = rng.uniform(5, 25, n)
    velocity = progress_m / time_s
    success = rng.uniform(size=n) < 0.6
    s = risk.summarize(reward, progress_m, time_s, velocity, success, bootstrap={"resamples": 200, "seed": 3})
    assert s["rewards"]["episodes"] == n
    assert s["rewards"]["mean"]["mean"] == pytest.approx(reward.mean())
    assert s["rewards"]["median"] == pytest.approx(np.quantile(reward, 0.5), abs=0.02)
    assert s["behaviour"]["success"] == pytest.approx(success.mean())
    assert s["scores"]["cvar_25"] == pytest.approx(risk.cvar(reward, 0.25))
    frac = progress_m / 10.0
    assert s["scores"]["cpt"] == risk.paper_cpt(reward, frac)
    cli = run_json(cptrl_bin, "risk", stdin=json.dumps({"samples": [{"reward": r, "progress_frac": p} for r, p in zip(reward.tolist(), frac.tolist())]}))
    assert cli["cpt_paper"] == pytest.approx(s["scores"]["cpt"], rel=1e-12)
    assert cli["cvar_25"] == s["scores"]["cvar_25"]
