"""Risk measures of full-episode reward on numpy arrays: the Rust code ``cptrl risk``, Stage 2
and the service run (``cptrl_risk``), not a re-implementation.

- :func:`cpt` — the CPT value (the paper's Algorithm 1), Tversky-Kahneman (1992) parameters by
  default, against a fixed, per-sample or the paper's progress-dependent reference point;
- :func:`cvar`, :func:`mean`, :func:`exp_utility`, :func:`paper_cpt`;
- :func:`summarize` — Tables 1-2 (mean ± s.e., median, 0.01-quantile with bootstrap CIs;
  progress, time, velocity, success) and the scores under every objective;
- :func:`report` — exactly ``cptrl risk``: the same request in, the same report out.
"""

from __future__ import annotations

import json
from typing import Any, Mapping, Optional, Sequence, Union

import numpy as np

from . import _native

ArrayLike = Union[Sequence[float], np.ndarray]

#: The paper's CPT reference rule (eq. 4): x_ref = p_ref + progress_frac * t_ref_max.
PAPER_REFERENCE = {"rule": "progress", "p_ref": 0.5, "t_ref_max": -0.3}


def _f64(a: ArrayLike, name: str) -> np.ndarray:
    arr = np.ascontiguousarray(a, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {arr.shape}")
    return arr


def _value(measure: Mapping[str, Any], samples, progress_frac=None, reference=None) -> float:
    rewards = _f64(samples, "samples")
    pf = None if progress_frac is None else _f64(progress_frac, "progress_frac")
    refs = None if reference is None else _f64(reference, "reference")
    return _native.objective_value(json.dumps(dict(measure)), rewards, pf, refs)


def cpt(
    samples: ArrayLike,
    reference: Union[float, ArrayLike] = 0.0,
    params: Optional[Mapping[str, Any]] = None,
) -> float:
    """The CPT value of ``samples`` measured from ``reference`` (a number, or one per sample).

    ``params`` is ``{"utility": …, "gains": …, "losses": …}`` as in a Stage 2 job's objective;
    by default Tversky & Kahneman's (1992): u(x) = x^0.88 for gains, 2.25 (-x)^0.88 for losses,
    w(p) = p^γ / (p^γ + (1-p)^γ)^(1/γ) with γ = 0.61 (gains) and 0.69 (losses).
    """
    measure: dict = {"measure": "cpt"}
    if params is not None:
        measure["params"] = dict(params)
    if np.ndim(reference) == 0:
        measure["reference"] = {"rule": "fixed", "value": float(reference)}
        return _value(measure, samples)
    measure["reference"] = {"rule": "per_sample"}
    return _value(measure, samples, reference=reference)


def paper_cpt(samples: ArrayLike, progress_frac: ArrayLike) -> float:
    """The paper's CPT objective: TK92 parameters, reference ``0.5 - 0.3 * progress_frac``."""
    return _value({"measure": "cpt", "reference": PAPER_REFERENCE}, samples, progress_frac)


def cvar(samples: ArrayLike, alpha: float) -> float:
    """Mean of the lowest ``alpha`` fraction of the samples (alpha in (0, 1])."""
    return _value({"measure": "cvar", "alpha": float(alpha)}, samples)


def mean(samples: ArrayLike) -> float:
    """The sample mean (the paper's AVG objective)."""
    return _value({"measure": "mean"}, samples)


def exp_utility(samples: ArrayLike, beta: float) -> float:
    """``(1/beta) * log E[exp(beta * samples)]``."""
    return _value({"measure": "exp_utility", "beta": float(beta)}, samples)


def summarize(
    reward: ArrayLike,
    progress_m: ArrayLike,
    time_s: ArrayLike,
    velocity_mps: ArrayLike,
    success: Union[Sequence[bool], np.ndarray],
    full_progress_m: float = 10.0,
    bootstrap: Optional[Mapping[str, Any]] = None,
) -> dict:
    """Tables 1-2 and the scores of a set of episodes, as the service's evaluations report them.

    ``bootstrap`` is ``{"resamples": 2000, "level": 0.95, "seed": 0}`` (the defaults)."""
    out = _native.summarize(
        _f64(reward, "reward"),
        _f64(progress_m, "progress_m"),
        _f64(time_s, "time_s"),
        _f64(velocity_mps, "velocity_mps"),
        np.ascontiguousarray(success, dtype=np.bool_),
        float(full_progress_m),
        None if bootstrap is None else json.dumps(dict(bootstrap)),
    )
    return json.loads(out)


def report(
    samples: Union[ArrayLike, Sequence[Mapping[str, Any]]],
    reference: Any = None,
    measure: Optional[Mapping[str, Any]] = None,
    bootstrap: Optional[Mapping[str, Any]] = None,
) -> dict:
    """``cptrl risk`` on ``{"samples", "reference", "measure", "bootstrap"}``: the mean, median,
    0.01-quantile (with CIs), CVaR 0.05/0.25, the paper's CPT and a histogram, plus ``measure``'s
    value when one is given."""
    if isinstance(samples, np.ndarray):
        samples = samples.astype(np.float64).tolist()
    request: dict = {"samples": list(samples)}
    if reference is not None:
        request["reference"] = reference.tolist() if isinstance(reference, np.ndarray) else reference
    if measure is not None:
        request["measure"] = dict(measure)
    if bootstrap is not None:
        request["bootstrap"] = dict(bootstrap)
    return json.loads(_native.risk_report(json.dumps(request)))
