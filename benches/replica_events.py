#!/usr/bin/env python3
"""How soon a replica hears of a change made through another one.

Two API-only replicas (`cptrl serve --workers 0`) on one database. A client follows replica
B's `/v1/events` stream; jobs are queued through replica A, one at a time, and the time from
A's answer to the job's first event on B's stream is recorded. On SQLite B's change feed polls
every 200 ms; on PostgreSQL it is woken by NOTIFY. Prints the median and the 90th percentile.

    python3 benches/replica_events.py --binary target/release/cptrl --jobs 40
    python3 benches/replica_events.py --db postgres://postgres@127.0.0.1:5432/events
"""

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request

# The same client as the scale-out bench beside this script.
from scale_out import TOKEN, call


def serve(binary, db, models):
    env = {**os.environ, "CPTRL_TOKEN": TOKEN, "RUST_LOG": "info"}
    p = subprocess.Popen([binary, "serve", "--addr", "127.0.0.1:0", "--workers", "0", "--db", db,
                          "--models", models], stderr=subprocess.PIPE, text=True, env=env)
    for line in p.stderr:
        if "http://" in line:
            addr = line.split("http://")[1].split()[0]
            threading.Thread(target=lambda: [None for _ in p.stderr], daemon=True).start()
            while True:
                try:
                    with urllib.request.urlopen(f"http://{addr}/readyz", timeout=5):
                        return p, addr
                except Exception:
                    time.sleep(0.1)
    sys.exit(f"serve exited: {p.wait()}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--binary", default="target/release/cptrl")
    ap.add_argument("--policy", default="models/stage1-cpu.onnx")
    ap.add_argument("--db", default=None, help="postgres:// URL or SQLite file (default: a fresh file)")
    ap.add_argument("--jobs", type=int, default=40)
    args = ap.parse_args()
    work = tempfile.mkdtemp(prefix="cptrl-events-")
    os.makedirs(f"{work}/models")
    shutil.copy(args.policy, f"{work}/models/")
    db = args.db or f"{work}/cptrl.db"
    (a, addr_a), (b, addr_b) = serve(args.binary, db, f"{work}/models"), serve(args.binary, db, f"{work}/models")
    seen, lock = {}, threading.Lock()

    def follow():
        with urllib.request.urlopen(f"http://{addr_b}/v1/events", timeout=600) as r:
            for raw in r:
                line = raw.decode().strip()
                if line.startswith("data:"):
                    event = json.loads(line[5:])
                    with lock:
                        seen.setdefault(event["id"], time.perf_counter())

    threading.Thread(target=follow, daemon=True).start()
    time.sleep(1.0)
    policy = call(addr_a, "GET", "/v1/policies")["items"][0]["id"]
    delays = []
    try:
        for k in range(args.jobs):
            spec = {"kind": "evaluate", "policy": policy,
                    "evaluation": {"episodes": 1, "seed_base": 90_000 + k}}
            job = call(addr_a, "POST", "/v1/jobs", spec)["id"]
            answered = time.perf_counter()
            while True:
                with lock:
                    if job in seen:
                        delays.append(seen[job] - answered)
                        break
                time.sleep(0.001)
            call(addr_a, "POST", f"/v1/jobs/{job}/cancel", {})
            time.sleep(0.05)
    finally:
        for p in (a, b):
            p.kill()
            p.wait()
        shutil.rmtree(work, ignore_errors=True)
    ms = sorted(1e3 * max(d, 0.0) for d in delays)
    print(f"{'postgres' if db.startswith('postgres') else 'sqlite'}: {len(ms)} jobs queued on A, "
          f"first event on B after median {statistics.median(ms):.1f} ms, "
          f"p90 {ms[int(0.9 * (len(ms) - 1))]:.1f} ms, max {ms[-1]:.1f} ms")


if __name__ == "__main__":
    main()
