"""Gives a fresh service one finished evaluation (of its first policy) for schemathesis to reach.

Usage: seed_evaluation.py BASE_URL TOKEN. Exits non-zero if the job does not succeed in 120 s.
"""
import json
import sys
import time
import urllib.request

base, token = sys.argv[1], sys.argv[2]


def call(method, path, body=None):
    req = urllib.request.Request(base + path, method=method, data=None if body is None else json.dumps(body).encode())
    req.add_header("Authorization", f"Bearer {token}")
    if body is not None:
        req.add_header("Content-Type", "application/json")
    with urllib.request.urlopen(req) as r:
        return json.load(r)


policy = call("GET", "/v1/policies")["items"][0]["id"]
job = call("POST", "/v1/jobs", {"kind": "evaluate", "policy": policy,
                                "evaluation": {"episodes": 16, "max_envs": 16}})["id"]
deadline = time.time() + 120
while time.time() < deadline:
    status = call("GET", f"/v1/jobs/{job}")["status"]
    if status == "succeeded":
        print(f"evaluation job {job} succeeded")
        sys.exit(0)
    if status in ("failed", "cancelled"):
        sys.exit(f"evaluation job {job} {status}")
    time.sleep(0.5)
sys.exit(f"evaluation job {job} did not finish in 120 s")
