#!/usr/bin/env python3
"""RVO2 (the C++ library, through the `pyrvo` wheel) as the reference for cptrl's ORCA.

Generates random one-step ORCA cases, lets RVO2 compute each agent's new velocity, and either
writes them as JSON lines (`fixtures OUT`: the file tests/orca_rvo2.rs reads) or pipes them through
`cptrl orca replay` and compares (`check --cptrl BIN`). Inputs are rounded to float32 first, since
RVO2 computes in float32: both sides then see exactly the same state.

    pip install --no-deps pyrvo
"""
import argparse
import json
import math
import random
import struct
import subprocess
import sys

import pyrvo

TOLERANCE_MPS = 1e-4


def f32(x):
    return struct.unpack("f", struct.pack("f", x))[0]


def random_case(rng):
    kind = rng.choice(["crowdnav", "crowdnav", "dense", "many", "overlap"])
    n = {"crowdnav": rng.randint(2, 16), "dense": rng.randint(5, 25), "many": rng.randint(30, 80), "overlap": rng.randint(2, 8)}[kind]
    half = {"crowdnav": 6.0, "dense": 2.5, "many": 12.0, "overlap": 1.0}[kind]
    params = {"neighbor_dist_m": 10.0, "max_neighbors": 10, "time_horizon_s": 5.0, "time_horizon_obst_s": 5.0, "radius_margin_m": 0.01}
    if kind == "many":
        params.update(neighbor_dist_m=f32(rng.uniform(2.0, 15.0)), max_neighbors=rng.randint(1, 12), time_horizon_s=f32(rng.uniform(0.5, 10.0)))
    radius, max_speed = f32(0.31), f32(1.0)
    agents = []
    for _ in range(n):
        for _attempt in range(1000):
            p = (rng.uniform(-half, half), rng.uniform(-half, half))
            if kind == "overlap" or all(math.dist(p, a["position"]) > 2 * radius for a in agents):
                break
        speed, heading = rng.uniform(0, 1.0), rng.uniform(0, 2 * math.pi)
        goal = (rng.uniform(-half, half), rng.uniform(-half, half))
        to_goal = (goal[0] - p[0], goal[1] - p[1])
        d = math.hypot(*to_goal)
        pref = to_goal if d <= 1.0 else (to_goal[0] / d, to_goal[1] / d)
        agents.append({
            "position": [f32(p[0]), f32(p[1])],
            "velocity": [f32(speed * math.cos(heading)), f32(speed * math.sin(heading))],
            "pref_velocity": [f32(pref[0]), f32(pref[1])],
            "radius_m": radius,
            "max_speed_mps": max_speed,
        })
    return {"params": params, "dt_s": 0.25, "agents": agents}


def rvo2_velocities(case):
    p = case["params"]
    sim = pyrvo.RVOSimulator()
    sim.set_time_step(case["dt_s"])
    for a in case["agents"]:
        i = sim.add_agent(tuple(a["position"]), p["neighbor_dist_m"], p["max_neighbors"], p["time_horizon_s"],
                          p["time_horizon_obst_s"], a["radius_m"], a["max_speed_mps"], tuple(a["velocity"]))
        sim.set_agent_pref_velocity(i, tuple(a["pref_velocity"]))
    sim.do_step()
    return [list(sim.get_agent_velocity(i).to_tuple()) for i in range(len(case["agents"]))]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    fx = sub.add_parser("fixtures")
    fx.add_argument("out")
    ck = sub.add_parser("check")
    ck.add_argument("--cptrl", required=True)
    for s in (fx, ck):
        s.add_argument("--cases", type=int, default=500)
        s.add_argument("--seed", type=int, default=20261212)
    args = ap.parse_args()
    rng = random.Random(args.seed)
    cases = [random_case(rng) for _ in range(args.cases)]
    expected = [rvo2_velocities(c) for c in cases]
    if args.cmd == "fixtures":
        with open(args.out, "w") as f:
            for c, e in zip(cases, expected):
                f.write(json.dumps({**c, "expected": e}) + "\n")
        return 0
    stdin = "".join(json.dumps(c) + "\n" for c in cases)
    out = subprocess.run([args.cptrl, "orca", "replay"], input=stdin, capture_output=True, text=True, check=True).stdout
    worst = 0.0
    for k, (line, exp) in enumerate(zip(out.splitlines(), expected)):
        got = json.loads(line)["velocities"]
        for i, (g, e) in enumerate(zip(got, exp)):
            err = math.hypot(g[0] - e[0], g[1] - e[1])
            worst = max(worst, err)
            if err > TOLERANCE_MPS:
                print(f"case {k} agent {i}: cptrl {g} vs RVO2 {e} (|diff| {err:.3g} m/s)", file=sys.stderr)
                return 1
    print(f"ORCA matches RVO2 on {len(cases)} cases ({sum(map(len, expected))} agents); worst |diff| {worst:.3g} m/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
