#!/usr/bin/env python3
"""RVO2 (the C++ library, through the `pyrvo` wheel) as the reference for cptrl's ORCA.

Generates random one-step ORCA cases, lets RVO2 compute each agent's new velocity, and either
writes them as JSON lines (`fixtures OUT`: the file tests/it/orca_rvo2.rs reads) or pipes them
through `cptrl orca replay` and compares (`check --cptrl BIN`). Inputs are rounded to float32 first,
since RVO2 computes in float32: both sides then see exactly the same state.

`visibility-fixture OUT` records RVO2's queryVisibility on random obstacle scenes.
`--obstacles` makes the cases with static obstacles instead (random convex and star-shaped
polygons, segments, sometimes a clockwise room around the agents).

Whole runs: RVO2's Circle and Blocks examples (examples/*.cc) with their float32 arithmetic, driven
through pyrvo step by step (Blocks' clock-seeded std::rand perturbation drawn from SplitMix64
instead). `examples-fixture OUT` writes a hash of every step's positions (the file
tests/it/orca_rvo2.rs compares `cptrl`'s own runs with); `check-examples --cptrl BIN` compares the
positions `cptrl orca circle|blocks` prints with RVO2's, bit for bit, at every step.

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


def random_polygon(rng, half):
    """A polygon in RVO2's counterclockwise order: convex, star-shaped (not convex) or a segment."""
    kind = rng.choice(["convex", "convex", "star", "segment"])
    cx, cy = rng.uniform(-half, half), rng.uniform(-half, half)
    if kind == "segment":
        a, length = rng.uniform(0, 2 * math.pi), rng.uniform(0.3, 4.0)
        return [[f32(cx), f32(cy)], [f32(cx + length * math.cos(a)), f32(cy + length * math.sin(a))]]
    k = rng.randint(3, 7) if kind == "convex" else 2 * rng.randint(3, 5)
    angles = sorted(rng.uniform(0, 2 * math.pi) for _ in range(k)) if kind == "convex" else [2 * math.pi * (i + rng.uniform(0.1, 0.9)) / k for i in range(k)]
    radius = rng.uniform(0.3, 3.0)
    radii = [radius] * k if kind == "convex" else [radius * (1.0 if i % 2 == 0 else rng.uniform(0.2, 0.7)) for i in range(k)]
    return [[f32(cx + r * math.cos(a)), f32(cy + r * math.sin(a))] for a, r in zip(angles, radii)]


def random_obstacle_case(rng):
    """Agents among random polygons, segments and (sometimes) a clockwise room around them."""
    half = 8.0
    obstacles = [random_polygon(rng, half) for _ in range(rng.randint(1, 5))]
    if rng.random() < 0.25:
        w = f32(half + 1.0)
        obstacles.append([[-w, -w], [-w, w], [w, w], [w, -w]])  # clockwise: keeps agents inside
    params = {"neighbor_dist_m": f32(rng.uniform(2.0, 15.0)), "max_neighbors": rng.randint(0, 12), "time_horizon_s": f32(rng.uniform(0.5, 10.0)),
              "time_horizon_obst_s": f32(rng.uniform(0.5, 10.0)), "radius_margin_m": 0.0}
    radius, max_speed = f32(rng.uniform(0.2, 0.6)), f32(rng.uniform(0.5, 2.0))
    agents = []
    for _ in range(rng.randint(1, 30)):
        p = (rng.uniform(-half, half), rng.uniform(-half, half))
        speed, heading = rng.uniform(0, max_speed), rng.uniform(0, 2 * math.pi)
        pref_speed, pref_heading = rng.uniform(0, 1.2 * max_speed), rng.uniform(0, 2 * math.pi)
        agents.append({
            "position": [f32(p[0]), f32(p[1])],
            "velocity": [f32(speed * math.cos(heading)), f32(speed * math.sin(heading))],
            "pref_velocity": [f32(pref_speed * math.cos(pref_heading)), f32(pref_speed * math.sin(pref_heading))],
            "radius_m": radius,
            "max_speed_mps": max_speed,
        })
    return {"params": params, "dt_s": 0.25, "agents": agents, "obstacles": obstacles}


def visibility_fixture(out, scenes=200, queries=20, seed=20261219):
    """RVO2's queryVisibility on random obstacle scenes: each line holds the polygons, segments
    q1-q2 with a radius, and whether RVO2 finds each clear (the file tests/it/orca_rvo2.rs reads)."""
    rng = random.Random(seed)
    with open(out, "w") as f:
        for _ in range(scenes):
            obstacles = [random_polygon(rng, 8.0) for _ in range(rng.randint(1, 6))]
            sim = pyrvo.RVOSimulator()
            for polygon in obstacles:
                sim.add_obstacle([tuple(v) for v in polygon])
            sim.process_obstacles()
            qs = []
            for _ in range(queries):
                q1 = [f32(rng.uniform(-9, 9)), f32(rng.uniform(-9, 9))]
                q2 = [f32(rng.uniform(-9, 9)), f32(rng.uniform(-9, 9))]
                radius = f32(rng.choice([0.0, rng.uniform(0.0, 1.0)]))
                qs.append({"from": q1, "to": q2, "radius_m": radius, "visible": bool(sim.query_visibility(tuple(q1), tuple(q2), radius))})
            f.write(json.dumps({"obstacles": obstacles, "queries": qs}) + "\n")
    return 0


def rvo2_velocities(case):
    p = case["params"]
    sim = pyrvo.RVOSimulator()
    sim.set_time_step(case["dt_s"])
    for polygon in case.get("obstacles", []):
        sim.add_obstacle([tuple(v) for v in polygon])
    sim.process_obstacles()
    for a in case["agents"]:
        i = sim.add_agent(tuple(a["position"]), p["neighbor_dist_m"], p["max_neighbors"], p["time_horizon_s"],
                          p["time_horizon_obst_s"], a["radius_m"], a["max_speed_mps"], tuple(a["velocity"]))
        sim.set_agent_pref_velocity(i, tuple(a["pref_velocity"]))
    sim.do_step()
    return [list(sim.get_agent_velocity(i).to_tuple()) for i in range(len(case["agents"]))]


F32 = struct.Struct("<f")


def libm_trig():
    libm = ctypes.CDLL("libm.so.6")
    for fn in (libm.cosf, libm.sinf):
        fn.restype, fn.argtypes = ctypes.c_float, [ctypes.c_float]
    return libm


def splitmix64(state):
    """SplitMix64 (Steele, Lea and Flood 2014): (next state, output)."""
    state = (state + 0x9E3779B97F4A7C15) & MASK64
    z = ((state ^ (state >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
    return state, z ^ (z >> 31)


MASK64 = 0xFFFFFFFFFFFFFFFF
BLOCKS = [[(-10.0, 40.0), (-40.0, 40.0), (-40.0, 10.0), (-10.0, 10.0)],
          [(10.0, 40.0), (10.0, 10.0), (40.0, 10.0), (40.0, 40.0)],
          [(10.0, -40.0), (40.0, -40.0), (40.0, -10.0), (10.0, -10.0)],
          [(-10.0, -40.0), (-10.0, -10.0), (-40.0, -10.0), (-40.0, -40.0)]]


def preferred(sim, goals, perturb=None):
    """Every agent's preferred velocity as the examples set it: toward the goal, normalised
    beyond 1 m, plus (Blocks) a perturbation of up to 1e-4 m/s drawn by `perturb()`."""
    for i, (gx, gy) in enumerate(goals):
        x, y = sim.get_agent_position(i).to_tuple()
        dx, dy = f32(gx - x), f32(gy - y)
        abs_sq = f32(f32(dx * dx) + f32(dy * dy))
        if abs_sq > 1.0:
            inv = f32(1.0 / f32(math.sqrt(abs_sq)))
            dx, dy = f32(dx * inv), f32(dy * inv)
        if perturb is not None:
            angle, dist, libm = perturb()
            dx, dy = f32(dx + f32(dist * libm.cosf(angle))), f32(dy + f32(dist * libm.sinf(angle)))
        sim.set_agent_pref_velocity(i, (dx, dy))


def arrived(positions, goals, within_m):
    limit = f32(within_m * within_m)
    return all(f32(f32(f32(x - gx) ** 2) + f32(f32(y - gy) ** 2)) <= limit for (x, y), (gx, gy) in zip(positions, goals))


def blocks_sim():
    """RVO2 set up as examples/Blocks.cc does: (simulator, goals)."""
    sim = pyrvo.RVOSimulator()
    sim.set_time_step(0.25)
    sim.set_agent_defaults(15.0, 10, 5.0, 5.0, 2.0, 2.0)
    goals = []
    for i in range(5):
        for j in range(5):
            a, b = 55.0 + i * 10.0, 55.0 + j * 10.0
            for p, g in (((a, b), (-75.0, -75.0)), ((-a, b), (75.0, -75.0)), ((a, -b), (-75.0, 75.0)), ((-a, -b), (75.0, 75.0))):
                sim.add_agent(p)
                goals.append(g)
    for block in BLOCKS:
        sim.add_obstacle(block)
    sim.process_obstacles()
    return sim, goals


def blocks_run(seed, max_steps=20000):
    """RVO2's Blocks example (examples/Blocks.cc), its std::rand perturbation replaced by
    SplitMix64 from `seed` (24-bit uniforms in [0, 1), as cptrl draws them)."""
    libm = libm_trig()
    sim, goals = blocks_sim()
    state = [seed & MASK64]

    def unit():
        state[0], z = splitmix64(state[0])
        return f32((z >> 40) * (1.0 / 16777216.0))

    def perturb():
        angle = f32(unit() * f32(2 * math.pi))
        dist = f32(unit() * f32(0.0001))
        return angle, dist, libm

    steps = []
    while len(steps) < max_steps:
        preferred(sim, goals, perturb)
        sim.do_step()
        positions = [sim.get_agent_position(i).to_tuple() for i in range(len(goals))]
        steps.append(positions)
        if arrived(positions, goals, 20.0):
            return steps
    raise SystemExit(f"RVO2's Blocks did not finish in {max_steps} steps")


def circle_sim(n, radius_m):
    """RVO2 set up as examples/Circle.cc does for `n` agents on `radius_m`: (simulator, goals)."""
    libm = libm_trig()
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
    return sim, goals


def circle_run(n, radius_m, max_steps=20000):
    """RVO2's Circle example for `n` agents on a circle of `radius_m`: the positions after each
    step, as float32 pairs. numpy is not used: its float32 cos is not the C library's, so the
    start is computed with libm's cosf/sinf and every other float32 operation rounds through
    `f32` exactly as the example's C++ does (one rounding per operation, no fused multiply-add)."""
    sim, goals = circle_sim(n, radius_m)
    steps = []
    while len(steps) < max_steps:
        preferred(sim, goals)
        sim.do_step()
        positions = [sim.get_agent_position(i).to_tuple() for i in range(n)]
        steps.append(positions)
        if arrived(positions, goals, 1.5):
            return steps
    raise SystemExit(f"RVO2's circle of {n} agents did not finish in {max_steps} steps")


def positions_hash(positions):
    """FNV-1a (64-bit) over the little-endian float32 bits of x, y of every agent, in order."""
    h = 0xCBF29CE484222325
    for x, y in positions:
        for byte in F32.pack(x) + F32.pack(y):
            h = ((h ^ byte) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return f"{h:016x}"


# The whole runs compared: RVO2's examples, each with what `cptrl orca` needs to run it.
EXAMPLE_RUNS = [
    ({"example": "circle", "agents": 100, "radius_m": 60.0}, lambda: circle_run(100, 60.0), ["circle", "-n", "100", "--radius", "60"]),
    ({"example": "circle", "agents": 250, "radius_m": 200.0}, lambda: circle_run(250, 200.0), ["circle", "-n", "250", "--radius", "200"]),
    ({"example": "blocks", "seed": 0}, lambda: blocks_run(0), ["blocks", "--seed", "0"]),
]


def examples_fixture(out):
    runs = []
    for run, rvo2, _ in EXAMPLE_RUNS:
        steps = rvo2()
        runs.append({**run, "steps": len(steps), "step_hashes": [positions_hash(p) for p in steps]})
        print(f"RVO2 {run}: {len(steps)} steps")
    with open(out, "w") as f:
        json.dump({"made_by": "tests/rvo2/reference.py examples-fixture (pyrvo 0.4.3, RVO2 2.0.3)", "runs": runs}, f, indent=0)
        f.write("\n")
    return 0


def check_examples(cptrl):
    for run, rvo2, args in EXAMPLE_RUNS:
        want = rvo2()
        proc = subprocess.run([cptrl, "orca", *args, "--steps", str(len(want) + 1000)], capture_output=True, text=True, check=True)
        got = [json.loads(line)["positions"] for line in proc.stdout.splitlines()]
        for k, (g, w) in enumerate(zip(got, want)):
            for i, (gp, wp) in enumerate(zip(g, w)):
                if [f32(gp[0]), f32(gp[1])] != gp or F32.pack(gp[0]) + F32.pack(gp[1]) != F32.pack(wp[0]) + F32.pack(wp[1]):
                    print(f"{run}: step {k + 1} agent {i}: cptrl {gp} vs RVO2 {list(wp)}", file=sys.stderr)
                    return 1
        if len(got) != len(want):
            print(f"{run}: cptrl finished after {len(got)} steps, RVO2 after {len(want)}", file=sys.stderr)
            return 1
        print(f"{run}: cptrl equals RVO2 bit for bit at all {len(want)} steps")
    return 0


def bench():
    """RVO2's doStep over whole runs of the Circle (100 agents on 60 m) and Blocks examples:
    agent-steps/s of doStep alone (setting preferred velocities from Python is not timed), to
    set beside `cargo bench --bench sim -- orca/agent_steps_` (circle_100, blocks_100), which
    also steps whole runs, on the same machine."""
    import time
    for name, setup, within_m in (("circle_100", lambda: circle_sim(100, 60.0), 1.5), ("blocks_100", blocks_sim, 20.0)):
        sim, goals = setup()
        n, steps, spent = len(goals), 0, 0.0
        while True:
            preferred(sim, goals)
            t0 = time.perf_counter()
            sim.do_step()
            spent += time.perf_counter() - t0
            steps += 1
            if arrived([sim.get_agent_position(i).to_tuple() for i in range(n)], goals, within_m):
                break
        print(f"RVO2 {name}: {n * steps / spent / 1e6:.2f} M agent-steps/s (doStep over a whole run, {steps} steps)")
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
        s.add_argument("--obstacles", action="store_true", help="cases with static obstacles")
    sub.add_parser("bench")
    sub.add_parser("visibility-fixture").add_argument("out")
    sub.add_parser("examples-fixture").add_argument("out")
    sub.add_parser("check-examples").add_argument("--cptrl", required=True)
    args = ap.parse_args()
    if args.cmd == "bench":
        return bench()
    if args.cmd == "visibility-fixture":
        return visibility_fixture(args.out)
    if args.cmd == "examples-fixture":
        return examples_fixture(args.out)
    if args.cmd == "check-examples":
        return check_examples(args.cptrl)
    rng = random.Random(args.seed)
    make = random_obstacle_case if args.obstacles else random_case
    cases = [make(rng) for _ in range(args.cases)]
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
