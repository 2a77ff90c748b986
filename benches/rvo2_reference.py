#!/usr/bin/env python3
"""RVO2 (C++, via `pip install --no-deps pyrvo`) on the scenarios of benches/sim.rs: agent-steps/s
of `doStep` at 10, 100 and 1,000 agents, preferred velocities fixed (as in the Rust bench); and
10 agents crossing a ring, in the open and among the hall's pillars
(`configs/scenarios/pillars.json`), RVO2's own cost of obstacles beside `agent_steps_ring_10` and
`agent_steps_pillars_10`."""
import json
import math
import os
import random
import time

import pyrvo

PILLARS = os.path.join(os.path.dirname(__file__), "..", "configs", "scenarios", "pillars.json")


def crowd(n, rng):
    half = 6.0 * math.sqrt(n / 10.0)
    sim = pyrvo.RVOSimulator()
    sim.set_time_step(0.25)
    for _ in range(n):
        p = (rng.uniform(-half, half), rng.uniform(-half, half))
        g = (rng.uniform(-half, half), rng.uniform(-half, half))
        d = math.dist(p, g)
        i = sim.add_agent(p, 10.0, 10, 5.0, 5.0, 0.31, 1.0, (0.0, 0.0))
        sim.set_agent_pref_velocity(i, ((g[0] - p[0]) / d, (g[1] - p[1]) / d))
    return sim


def ring(obstacles, steps=2000):
    """10 agents on a 4.5 m ring, each walking to the opposite point and back, CrowdNav's ORCA
    parameters; the obstacles counterclockwise. Times `doStep` alone."""
    sim = pyrvo.RVOSimulator()
    sim.set_time_step(0.25)
    for polygon in obstacles:
        area = sum(a[0] * b[1] - b[0] * a[1] for a, b in zip(polygon, polygon[1:] + polygon[:1]))
        sim.add_obstacle([tuple(v) for v in (polygon if area > 0 else polygon[::-1])])
    sim.process_obstacles()
    goals = []
    for i in range(10):
        a = 2 * math.pi * (i + 0.5) / 10
        start = (4.5 * math.cos(a), 4.5 * math.sin(a))
        sim.add_agent(start, 10.0, 10, 5.0, 5.0, 0.31, 1.0, (0.0, 0.0))
        goals.append((-start[0], -start[1]))
    spent = 0.0
    for _ in range(steps):
        for i in range(10):
            x, y = sim.get_agent_position(i).to_tuple()
            if math.dist((x, y), goals[i]) < 0.3:
                goals[i] = (-goals[i][0], -goals[i][1])
            gx, gy = goals[i]
            d = math.dist((x, y), goals[i])
            s = 1.0 / d if d > 1.0 else 1.0
            sim.set_agent_pref_velocity(i, ((gx - x) * s, (gy - y) * s))
        t = time.perf_counter()
        sim.do_step()
        spent += time.perf_counter() - t
    return 10 * steps / spent


for n in (10, 100, 1000):
    sim = crowd(n, random.Random(1))
    steps = max(20, 200_000 // n)
    t = time.perf_counter()
    for _ in range(steps):
        sim.do_step()
    dt = time.perf_counter() - t
    print(f"rvo2 agent_steps_{n}: {n * steps / dt / 1e6:.3f} M agent-steps/s")
with open(PILLARS) as f:
    pillars = json.load(f)["obstacles"]
for name, obstacles in (("ring_10", []), ("pillars_10", pillars)):
    print(f"rvo2 agent_steps_{name}: {ring(obstacles) / 1e6:.3f} M agent-steps/s")
