#!/usr/bin/env python3
"""RVO2 (the C++ library, through the `pyrvo` wheel) as the reference for cptrl's ORCA.

Generates random one-step ORCA cases, lets RVO2 compute each agent's new velocity, and either
writes them as JSON lines (`fixtures OUT`: the file tests/it/orca_rvo2.rs reads) or pipes them
through `cptrl orca replay` and compares (`check --cptrl BIN`). Inputs are rounded to float32 first,
since RVO2 computes in float32: both sides then see exactly the same state.

Whole runs: RVO2's Circle example (examples/Circle.cc) with its float32 arithmetic, driven through
pyrvo step by step. `circle-fixture OUT` writes a hash of every step's positions (the file
tests/it/orca_rvo2.rs compares `cptrl`'s own run with); `check-circle --cptrl BIN` compares the
positions `cptrl orca circle` prints with RVO2's, bit for bit, at every step.

    pip install --no-deps pyrvo
"""
import argparse
import ctypes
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


CIRCLE_RUNS = [(100, 60.0), (250, 200.0)]
F32 = struct.Struct("<f")


def circle_run(n, radius_m, max_steps=20000):
    """RVO2's Circle example for `n` agents on a circle of `radius_m`: the positions after each
    step, as float32 pairs. numpy is not used: its float32 cos is not the C library's, so the
    start is computed with libm's cosf/sinf and every other float32 operation rounds through
    `f32` exactly as the example's C++ does (one rounding per operation, no fused multiply-add)."""
    libm = ctypes.CDLL("libm.so.6")
    for fn in (libm.cosf, libm.sinf):
        fn.restype, fn.argtypes = ctypes.c_float, [ctypes.c_float]
    sim = pyrvo.RVOSimulator()
    sim.set_time_step(0.25)
    sim.set_agent_defaults(15.0, 10, 10.0, 10.0, 1.5, 2.0)
    two_pi, step_angle, r = f32(6.28318530717958647692), f32(1.0 / n), f32(radius_m)
    goals = []
    for i in range(n):
        a = f32(f32(i * two_pi) * step_angle)
        sim.add_agent((f32(r * libm.cosf(a)), f32(r * libm.sinf(a))))
        x, y = sim.get_agent_position(i).to_tuple()
        goals.append((-x, -y))
    radius_sq = f32(1.5 * 1.5)
    steps = []
    while len(steps) < max_steps:
        for i, (gx, gy) in enumerate(goals):
            x, y = sim.get_agent_position(i).to_tuple()
            dx, dy = f32(gx - x), f32(gy - y)
            abs_sq = f32(f32(dx * dx) + f32(dy * dy))
            if abs_sq > 1.0:
                inv = f32(1.0 / f32(math.sqrt(abs_sq)))
                dx, dy = f32(dx * inv), f32(dy * inv)
            sim.set_agent_pref_velocity(i, (dx, dy))
        sim.do_step()
        positions = [sim.get_agent_position(i).to_tuple() for i in range(n)]
        steps.append(positions)
        if all(f32(f32(f32(x - gx) ** 2) + f32(f32(y - gy) ** 2)) <= radius_sq for (x, y), (gx, gy) in zip(positions, goals)):
            return steps
    raise SystemExit(f"RVO2's circle of {n} agents did not finish in {max_steps} steps")


def positions_hash(positions):
    """FNV-1a (64-bit) over the little-endian float32 bits of x, y of every agent, in order."""
    h = 0xCBF29CE484222325
    for x, y in positions:
        for byte in F32.pack(x) + F32.pack(y):
            h = ((h ^ byte) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return f"{h:016x}"


def circle_fixture(out):
    runs = []
    for n, radius_m in CIRCLE_RUNS:
        steps = circle_run(n, radius_m)
        runs.append({"agents": n, "radius_m": radius_m, "steps": len(steps), "step_hashes": [positions_hash(p) for p in steps]})
        print(f"RVO2 circle: {n} agents, {radius_m} m: {len(steps)} steps")
    with open(out, "w") as f:
        json.dump({"made_by": "tests/rvo2/reference.py circle-fixture (pyrvo 0.4.3, RVO2 2.0.3)", "runs": runs}, f, indent=0)
        f.write("\n")
    return 0


def check_circle(cptrl):
    for n, radius_m in CIRCLE_RUNS:
        want = circle_run(n, radius_m)
        proc = subprocess.run([cptrl, "orca", "circle", "-n", str(n), "--radius", str(radius_m), "--steps", str(len(want) + 1000)],
                              capture_output=True, text=True, check=True)
        got = [json.loads(line)["positions"] for line in proc.stdout.splitlines()]
        for k, (g, w) in enumerate(zip(got, want)):
            for i, (gp, wp) in enumerate(zip(g, w)):
                if F32.pack(gp[0]) + F32.pack(gp[1]) != F32.pack(wp[0]) + F32.pack(wp[1]) or f32(gp[0]) != gp[0] or f32(gp[1]) != gp[1]:
                    print(f"circle of {n}: step {k + 1} agent {i}: cptrl {gp} vs RVO2 {list(wp)}", file=sys.stderr)
                    return 1
        if len(got) != len(want):
            print(f"circle of {n}: cptrl finished after {len(got)} steps, RVO2 after {len(want)}", file=sys.stderr)
            return 1
        print(f"circle of {n} agents, {radius_m} m: cptrl equals RVO2 bit for bit at all {len(want)} steps")
    return 0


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
    sub.add_parser("circle-fixture").add_argument("out")
    sub.add_parser("check-circle").add_argument("--cptrl", required=True)
    args = ap.parse_args()
    if args.cmd == "circle-fixture":
        return circle_fixture(args.out)
    if args.cmd == "check-circle":
        return check_circle(args.cptrl)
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
