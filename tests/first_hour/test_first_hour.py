"""A new user's first hour, scripted: what README.md and docs/API.md tell them to do, against a live
`cptrl serve` with the shipped models, and the usual mistakes on the way.

Every refusal met on the way must be a problem+json (or, under /v2, the protocol's `{"error"}`)
that names its field and says in words what went wrong: no Rust type name in any of them.

    CPTRL_BIN=target/debug/cptrl python3 -m pytest tests/first_hour -q
"""
import base64
import json
import pathlib
import re
import struct
import sys
import time
import urllib.error
import urllib.request

import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests" / "pylib"))  # not tests/: tests/kserve would shadow kserve
from live_server import serve  # noqa: E402
TOKEN = "first-hour"
SHIPPED = ["stage1-cpu.onnx", "stage2-cpu-AVG.onnx", "stage2-cpu-CPT.onnx"]
# What a Rust error leaks when it reaches a user unworded.
RUST = re.compile(r"\b(usize|isize|[iu](8|16|32|64|128)|f32|f64)\b|Some\(|None\b|\benum\b|\bvariant\b|\bstruct\b")


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    models = [REPO / "models" / m for m in SHIPPED]  # no evaluations.json: the worker is ours
    try:
        with serve(tmp_path_factory.mktemp("first-hour"), models, TOKEN, workers=1) as (url, _):
            yield url
    except RuntimeError as e:
        pytest.fail(str(e))


class Reply:
    def __init__(self, status, headers, raw):
        self.status, self.headers, self.raw = status, headers, raw

    def json(self):
        return json.loads(self.raw)


def call(base, method, path, body=None, raw=None, content_type="application/json"):
    data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
    req = urllib.request.Request(base + path, method=method, data=data)
    req.add_header("Content-Type", content_type)
    req.add_header("Authorization", f"Bearer {TOKEN}")
    try:
        with urllib.request.urlopen(req, timeout=300) as r:
            return Reply(r.status, r.headers, r.read())
    except urllib.error.HTTPError as e:
        return Reply(e.code, e.headers, e.read())


def ok(base, method, path, body=None, **kw):
    r = call(base, method, path, body, **kw)
    assert 200 <= r.status < 300, f"{method} {path}: {r.status} {r.raw[:500]!r}"
    return r.json() if r.raw else None


def refused(base, method, path, body=None, status=422, field=None, words=None, **kw):
    """A refusal as the docs promise it: the status, the field, our words and no Rust names."""
    r = call(base, method, path, body, **kw)
    assert r.status == status, f"{method} {path}: {r.status} {r.raw[:500]!r}"
    problem = r.json()
    detail = problem.get("detail") if "detail" in problem else problem.get("error")
    assert isinstance(detail, str) and detail, problem
    assert not RUST.search(detail), f"{method} {path}: Rust in {detail!r}"
    if path.startswith("/v2"):
        assert set(problem) == {"error"}, problem
    else:
        assert r.headers["Content-Type"].startswith("application/problem+json"), r.headers
    if field is not None:
        assert problem.get("field") == field, problem
    if words is not None:
        assert words in detail, f"{words!r} not in {detail!r}"
    return problem


def wait(base, job, limit_s=300):
    deadline = time.time() + limit_s
    while True:
        j = ok(base, "GET", f"/v1/jobs/{job}")
        if j["status"] in ("succeeded", "failed", "cancelled"):
            return j
        assert time.time() < deadline, j
        time.sleep(0.2)


def observation(base, policy):
    c, h, w = ok(base, "GET", f"/v1/policies/{policy}")["observation"]
    return c, h, w


def test_the_first_hour(base):
    # The shipped models, named as the UI shows them: by name and by the 12-digit id prefix.
    names = {p["name"]: p["id"] for p in ok(base, "GET", "/v1/policies")["items"]}
    assert {"stage1-cpu", "stage2-cpu-AVG", "stage2-cpu-CPT"} <= set(names), names
    avg, cpt = names["stage2-cpu-AVG"], names["stage2-cpu-CPT"]
    assert ok(base, "GET", "/v1/policies/stage2-cpu-AVG")["id"] == avg
    assert ok(base, "GET", f"/v1/policies/{avg[:12]}")["id"] == avg
    c, h, w = observation(base, "stage1-cpu")

    # Act in every encoding: the same observation gives the same greedy action.
    grey = [[[0.5] * w for _ in range(h)] for _ in range(c)]
    nested = ok(base, "POST", "/v1/policies/stage2-cpu-AVG/act", {"observations": grey, "mode": "greedy"})
    f32 = base64.b64encode(struct.pack(f"<{c * h * w}f", *([0.5] * (c * h * w)))).decode()
    packed = ok(base, "POST", "/v1/policies/stage2-cpu-AVG/act", {
        "observations": {"encoding": "f32_base64", "shape": [1, c, h, w], "data": f32}, "mode": "greedy"})
    assert nested["policy"] == packed["policy"] == avg
    assert nested["actions"][0]["action"] == packed["actions"][0]["action"]
    u8 = base64.b64encode(bytes([128]) * (c * h * w)).decode()
    pixels = ok(base, "POST", f"/v1/policies/{avg[:8]}/act", {
        "observations": {"encoding": "u8_base64", "shape": [1, c, h, w], "data": u8}, "mode": "greedy"})
    assert len(pixels["actions"][0]["probabilities"]) == 33

    # An alias, moved and rolled back by name; read back on its own.
    assert ok(base, "PUT", "/v1/aliases/production", {"policy": "stage2-cpu-CPT"})["policy_id"] == cpt
    assert ok(base, "POST", "/v1/policies/production/act", {"observations": grey})["policy"] == cpt
    assert ok(base, "PUT", "/v1/aliases/production", {"policy": "stage2-cpu-AVG"})["policy_id"] == avg
    assert ok(base, "GET", "/v1/aliases/production")["policy_id"] == avg

    # Before submitting: what a short Stage 2 would cost, and that a re-initialised head at 2
    # updates is a trap.
    small = {"episodes": 8, "seed_base": 9000, "max_envs": 8}
    cost = ok(base, "POST", "/v1/jobs/estimate", {"kind": "stage2", "policy": "stage1-cpu", "stage2": {
        "updates": 2, "spsa": {"perturbations": 1, "episodes": 4}}, "evaluation": small})
    validations = 2 * cost["spec"]["stage2"]["validation"]["episodes"]  # at the start and after the last
    assert cost["budget"] == {"training_episodes": 2 * 2 * 4 + validations, "evaluation_episodes": 8, "ppo_steps": 0}
    assert "re-initialised" in cost["warnings"][0], cost

    # A small Stage 2 from the Stage 1 head, then AVG on the same seeds: a paired comparison.
    job = ok(base, "POST", "/v1/jobs", {"kind": "stage2", "policy": "stage1-cpu", "stage2": {
        "updates": 2, "init": "stage1", "spsa": {"perturbations": 1, "episodes": 4}, "max_envs": 8},
        "evaluation": small})["id"]
    stage2 = wait(base, job)
    assert stage2["status"] == "succeeded", stage2
    evals = [stage2["result"]["evaluation"]]
    job = ok(base, "POST", "/v1/jobs", {"kind": "evaluate", "policy": "production", "evaluation": small})["id"]
    evals.append(wait(base, job)["result"]["evaluation"])
    cmp = ok(base, "GET", f"/v1/compare?evaluations={evals[1]},{evals[0]}")
    assert cmp["same_seeds"] and cmp["notes"] == [] and cmp["items"][1]["paired_vs_first"], cmp
    # Fewer episodes on part of those seeds: paired on the shared ones, and said.
    job = ok(base, "POST", "/v1/jobs", {"kind": "evaluate", "policy": "production",
                                        "evaluation": {**small, "episodes": 4}})["id"]
    evals.append(wait(base, job)["result"]["evaluation"])
    cmp = ok(base, "GET", f"/v1/compare?evaluations={evals[0]},{evals[2]}")
    assert cmp["items"][1]["shared_seeds"] == 4 and "paired on those 4 alone" in cmp["notes"][0], cmp
    page = ok(base, "GET", "/v1/evaluations?limit=2")
    assert [e["id"] for e in page["items"]] == [evals[2], evals[1]] and page["next"] == evals[1]

    # /v2 by name, as tritonclient would call it.
    meta = ok(base, "GET", "/v2/models/stage2-cpu-CPT")
    assert meta["versions"][0] == cpt
    inferred = ok(base, "POST", "/v2/models/stage2-cpu-CPT/infer", {"inputs": [
        {"name": "obs", "shape": [1, c, h, w], "datatype": "FP32", "data": [0.5] * (c * h * w)}]})
    assert inferred["model_version"] == cpt

    # A home-made file that is no model, then the usual mistakes: each refused in our words.
    refused(base, "POST", "/v1/policies?name=mine", raw=b"not an onnx file",
            content_type="application/octet-stream", field="onnx")
    job = lambda evaluation: {"kind": "evaluate", "policy": "production", "evaluation": evaluation}
    refused(base, "POST", "/v1/jobs", job({"episodes": -5}), field="evaluation.episodes",
            words="episodes must be a whole number ≥ 0, got -5")
    refused(base, "POST", "/v1/jobs", job({"episodes": "abc"}), field="evaluation.episodes")
    refused(base, "POST", "/v1/jobs", job({"episodes": 0}), field="evaluation.episodes")
    refused(base, "POST", "/v1/jobs", job({"peds": "many"}), field="evaluation.peds")
    refused(base, "POST", "/v1/jobs", job({"mode": "fast"}), field="evaluation.mode")
    refused(base, "POST", "/v1/jobs", job({"episode": 5}), field="evaluation.episode")
    refused(base, "POST", "/v1/jobs", {"kind": "stage2", "policy": "stage1-cpu",
                                       "stage2": {"spsa": {"episodes": 0}}}, field="stage2.spsa.episodes")
    refused(base, "POST", "/v1/jobs", {"kind": "stage2", "policy": "stage1-cpu",
                                       "stage2": {"objective": "cpt"}}, field="stage2.objective")
    refused(base, "POST", "/v1/jobs", {"kind": "stage2", "policy": "stage1-cpu",
                                       "stage2": {"objective": {"measure": "worst"}}},
            field="stage2.objective.measure")
    refused(base, "POST", "/v1/jobs", {"kind": "evaluate", "policy": "stage2-cpu"}, field="policy")
    refused(base, "POST", "/v1/jobs", {"kind": "train2"}, field="kind")
    refused(base, "PUT", "/v1/aliases/production", {"policy": "nobody"}, field="policy")
    refused(base, "GET", "/v1/evaluations/abc", status=422, field="id",
            words='id must be a whole number, got "abc"')
    refused(base, "GET", "/v1/policies?limit=abc", field="limit")
    refused(base, "GET", "/v1/jobs?limit=0", field="limit")
    refused(base, "GET", f"/v1/evaluations/{evals[0]}/histogram?bins=-1", field="bins")
    refused(base, "GET", "/v1/compare?evaluations=1,x", field="evaluations")
    refused(base, "GET", "/v1/policies/stage9", status=404)
    refused(base, "POST", "/v1/policies/production/act", {"observations": [[[0.5]]]}, field="observations")
    refused(base, "POST", "/v1/policies/production/act-scene",
            {"scenes": [{"robot": [0, -50], "goal": [0, 4]}]}, field="scenes[0].robot")
    refused(base, "POST", "/v2/models/stage2-cpu-CPT/infer", {"inputs": [
        {"name": "obs", "shape": [1, c, h, w], "datatype": "INT32", "data": [0] * (c * h * w)}]},
            status=400, words="INT32")
    refused(base, "POST", "/v2/models/stage2-cpu-CPT/infer", {"inputs": [{"name": "obs"}]}, status=400)
    refused(base, "GET", "/v2/models/nobody/config", status=404)
    # Deleting a policy with evaluations says what would go with it, and takes it when asked.
    evaluated = ok(base, "GET", f"/v1/evaluations/{evals[0]}")["policy_id"]
    refused(base, "DELETE", f"/v1/policies/{evaluated}", status=409, words="?cascade=evaluations")
    assert call(base, "DELETE", f"/v1/policies/{evaluated}?cascade=evaluations").status == 204
    refused(base, "GET", f"/v1/evaluations/{evals[0]}", status=404)
