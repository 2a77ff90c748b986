#!/usr/bin/env python3
"""RVO2 (C++, via `pip install --no-deps pyrvo`) on the scenarios of benches/sim.rs: agent-steps/s
of `doStep` at 10, 100 and 1,000 agents, preferred velocities fixed (as in the Rust bench)."""
import math
import random
import time

import pyrvo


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


for n in (10, 100, 1000):
    sim = crowd(n, random.Random(1))
    steps = max(20, 200_000 // n)
    t = time.perf_counter()
    for _ in range(steps):
        sim.do_step()
    dt = time.perf_counter() - t
    print(f"rvo2 agent_steps_{n}: {n * steps / dt / 1e6:.3f} M agent-steps/s")
