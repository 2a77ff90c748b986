#!/usr/bin/env python3
"""Evaluation throughput against the number of worker processes on one database.

An API-only `cptrl serve --workers 0` queues one evaluation of EPISODES seeded episodes; then
1, 2, ... `cptrl worker --workers 1` processes share it (its chunks are claimed under leases).
The same seeds every time, so every run must store the same episodes: the script checks that
too. Episodes/s is the job's stored `started_ms`..`finished_ms`.

    cargo build --release --no-default-features
    python3 benches/scale_out.py --policy models/stage1-cpu.onnx --episodes 2000 --workers 1,2
    python3 benches/scale_out.py --db postgres://postgres@127.0.0.1:5432/scale --threads 1
"""

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request

TOKEN = "bench"


def call(addr, method, path, body=None):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(f"http://{addr}{path}", data=data, method=method)
    req.add_header("Authorization", f"Bearer {TOKEN}")
    if data is not None:
        req.add_header("Content-Type", "application/json")
    with urllib.request.urlopen(req, timeout=60) as r:
        return json.loads(r.read() or b"null")


def start(binary, args, mark, threads=None):
    env = {**os.environ, "CPTRL_TOKEN": TOKEN, "RUST_LOG": "info"}
    if threads:
        env["RAYON_NUM_THREADS"] = str(threads)
    p = subprocess.Popen([binary, *args], stderr=subprocess.PIPE, text=True, env=env)
    for line in p.stderr:
        if mark in line:
            return p, line
    sys.exit(f"{args[0]} exited: {p.wait()}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--binary", default="target/release/cptrl")
    ap.add_argument("--policy", default="models/stage1-cpu.onnx")
    ap.add_argument("--episodes", type=int, default=2000)
    ap.add_argument("--workers", default="1,2", help="comma-separated worker-process counts")
    ap.add_argument("--chunk-episodes", type=int, default=64)
    ap.add_argument("--db", default=None,
                    help="the database: a postgres:// URL (an empty database) or a SQLite file; "
                         "default: a fresh SQLite file in a temporary folder")
    ap.add_argument("--threads", type=int, default=None,
                    help="stepping threads per worker process (RAYON_NUM_THREADS); default: all cores, "
                         "as in production. 1 shows how the work splits when each process has its own core, "
                         "as on separate machines")
    args = ap.parse_args()

    work = tempfile.mkdtemp(prefix="cptrl-scale-")
    os.makedirs(f"{work}/models")
    shutil.copy(args.policy, f"{work}/models/")
    db = args.db or f"{work}/cptrl.db"
    common = ["--db", db, "--chunk-episodes", str(args.chunk_episodes), "--poll-ms", "100"]
    api, line = start(args.binary, ["serve", "--addr", "127.0.0.1:0", "--workers", "0",
                                    "--models", f"{work}/models", *common], "http://")
    addr = line.split("http://")[1].split()[0]
    while True:
        try:
            with urllib.request.urlopen(f"http://{addr}/readyz", timeout=5):
                break
        except Exception:
            time.sleep(0.1)
    policy = call(addr, "GET", "/v1/policies")["items"][0]["id"]
    spec = {"kind": "evaluate", "policy": policy,
            "evaluation": {"episodes": args.episodes, "seed_base": 70_000}}
    rates, digests = {}, set()
    try:
        for n in [int(x) for x in args.workers.split(",")]:
            workers = [start(args.binary, ["worker", "--workers", "1", *common],
                             "job workers on database", args.threads)[0] for _ in range(n)]
            job = call(addr, "POST", "/v1/jobs", spec)["id"]
            while (j := call(addr, "GET", f"/v1/jobs/{job}"))["status"] not in (
                    "succeeded", "failed", "cancelled"):
                time.sleep(0.2)
            for w in workers:
                w.kill()
                w.wait()
            assert j["status"] == "succeeded", j
            seconds = (j["finished_ms"] - j["started_ms"]) / 1e3
            rates[n] = args.episodes / seconds
            e = j["result"]["evaluation"]
            episodes = call(addr, "GET", f"/v1/evaluations/{e}/episodes")
            digests.add(hashlib.sha256(json.dumps(episodes).encode()).hexdigest())
            used = len(call(addr, "GET", f"/v1/evaluations/{e}")["workers"])
            print(f"{n} worker process(es): {args.episodes} episodes in {seconds:.2f} s = "
                  f"{rates[n]:.1f} episodes/s ({used} committed chunks); "
                  f"{rates[n] / rates[min(rates)]:.2f}x one process", flush=True)
    finally:
        api.kill()
        api.wait()
        shutil.rmtree(work, ignore_errors=True)
    print("episodes identical across runs:", len(digests) == 1)
    sys.exit(0 if len(digests) == 1 else 1)


if __name__ == "__main__":
    main()
