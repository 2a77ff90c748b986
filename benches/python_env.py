"""CrowdSim through Python, three ways, in one run on one machine (env-steps/s, 64 envs, 64x64
frames, 10 pedestrians, uniform random actions, rendering included):

1. `cptrl bench env` — the Rust lockstep batch on its own (the reference rate);
2. `cptrl.CrowdNavVectorEnv` — the same batch through the Python package;
3. `PyCrowdSim` below — a pure-Python CrowdSim in CrowdNav's style: RVO2 pedestrians (pyrvo,
   the C++ library), numpy rendering, gymnasium's SyncVectorEnv.

With `--sb3`, also the wall time of Stable-Baselines3 PPO ("CnnPolicy", 64 envs x 16 steps,
4 epochs) per env step on our SB3 vector env and on the Python CrowdSim (DummyVecEnv).

    pip install ./python pyrvo numpy gymnasium [stable-baselines3]
    python3 benches/python_env.py --cptrl target/release/cptrl [--sb3]
"""

import argparse
import json
import math
import subprocess
import time

import gymnasium
import numpy as np
from gymnasium import spaces

ENVS, SIZE, PEDS, SECONDS = 64, 64, 10, 5.0


class PyCrowdSim(gymnasium.Env):
    """The paper's arena in plain Python: a 6 m circle, start and goal 10 m apart, 10 ORCA
    pedestrians that ignore the robot, 33 actions, eq. 3's reward, 4 stacked robot-centred
    frames rasterised with numpy (anti-aliased discs)."""

    def __init__(self, size=SIZE, peds=PEDS, obs_dtype=np.float32):
        import pyrvo

        self._pyrvo = pyrvo
        self.size, self.peds, self.dtype = size, peds, obs_dtype
        self.dt, self.limit, self.r, self.arena = 0.25, 25.0, 0.3, 6.0
        self.speeds = [0.25, 0.5, 0.75, 1.0]
        self.observation_space = spaces.Box(0, 1 if obs_dtype == np.float32 else 255, (4, size, size), obs_dtype)
        self.action_space = spaces.Discrete(33)
        half = 6.0
        c = (np.arange(size) + 0.5) / size * 2 * half - half
        self.gx, self.gy = np.meshgrid(c, -c)
        self.px_m = 2 * half / size

    def _ped_goal(self):
        a, d = self.np_random.uniform(0, 2 * math.pi), self.arena * math.sqrt(self.np_random.uniform()) * 0.9
        return (d * math.cos(a), d * math.sin(a))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        a = self.np_random.uniform(0, 2 * math.pi)
        self.start = np.array([5 * math.cos(a), 5 * math.sin(a)])
        self.goal, self.robot, self.t = -self.start, self.start.copy(), 0.0
        self.sim = self._pyrvo.RVOSimulator()
        self.sim.set_time_step(self.dt)
        self.ped_goals = []
        placed = []
        while len(placed) < self.peds:
            p = self._ped_goal()
            if all(math.dist(p, q) > 2 * self.r + 0.1 for q in placed) and math.dist(p, self.start) > 2 * self.r + 1.0:
                placed.append(p)
        for p in placed:
            self.sim.add_agent(p, 3.0, 10, 5.0, 5.0, self.r, 1.0, (0.0, 0.0))
            self.ped_goals.append(self._ped_goal())
        self.frames = [self._render()] * 4
        return self._obs(), {}

    def _peds(self):
        return [self.sim.get_agent_position(i).to_tuple() for i in range(self.peds)]

    def _render(self):
        d = self.goal - self.robot
        up = d / (np.linalg.norm(d) + 1e-12)
        right = np.array([up[1], -up[0]])
        wx = self.robot[0] + self.gx * right[0] + self.gy * up[0]
        wy = self.robot[1] + self.gx * right[1] + self.gy * up[1]
        img = np.where(wx * wx + wy * wy > self.arena**2, 0.25, 0.0)

        def disc(c, value):
            cover = np.clip((self.r - np.hypot(wx - c[0], wy - c[1])) / self.px_m + 0.5, 0, 1)
            np.maximum(img, cover * value, out=img)

        disc(self.goal, 0.5)
        for p in self._peds():
            disc(p, 1.0)
        disc(self.robot, 0.75)
        return img.astype(np.float32)

    def _obs(self):
        o = np.stack(self.frames)
        return o if self.dtype == np.float32 else np.round(o * 255).astype(np.uint8)

    def step(self, action):
        for i, (p, g) in enumerate(zip(self._peds(), self.ped_goals)):
            v = np.subtract(g, p)
            n = np.linalg.norm(v)
            if n < self.r:
                self.ped_goals[i] = self._ped_goal()
            self.sim.set_agent_pref_velocity(i, tuple(v / n) if n > 1.0 else tuple(v))
        self.sim.do_step()
        d0 = np.linalg.norm(self.goal - self.robot)
        if action > 0:
            h, s = divmod(action - 1, 4)
            th = 2 * math.pi * h / 8
            d = self.goal - self.robot
            up = d / (np.linalg.norm(d) + 1e-12)
            right = np.array([up[1], -up[0]])
            self.robot = self.robot + self.speeds[s] * self.dt * (math.cos(th) * right + math.sin(th) * up)
        self.t += self.dt
        d1 = np.linalg.norm(self.goal - self.robot)
        reward = -0.02 * self.dt + 0.1 * (d0 - d1)
        hit = any(math.dist(self.robot, p) < 2 * self.r for p in self._peds())
        goal = d1 < self.r
        self.frames = self.frames[1:] + [self._render()]
        return self._obs(), reward, hit or goal, self.t >= self.limit, {}


def rust_reference(cptrl, uint8):
    args = [cptrl, "bench", "env", "--envs", str(ENVS), "--size", str(SIZE), "--seconds", str(SECONDS)]
    out = subprocess.run(args + (["--uint8"] if uint8 else []), capture_output=True, text=True, check=True)
    return json.loads(out.stdout)["env_steps_per_s"]


def vector_rate(envs, seconds=SECONDS):
    """env-steps/s of `envs` under uniform random actions (drawn before timing, as the Rust
    reference draws its own outside the environments)."""
    actions = np.random.default_rng(0).integers(0, 33, size=(1024, envs.num_envs))
    envs.reset(seed=0)
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        envs.step(actions[(steps // envs.num_envs) % len(actions)])
        steps += envs.num_envs
    return steps / (time.perf_counter() - t0)


def sb3_seconds_per_million(env, steps):
    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(2)
    model = PPO("CnnPolicy", env, n_steps=16, batch_size=256, n_epochs=4, seed=0, device="cpu", verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    return (time.perf_counter() - t0) / model.num_timesteps * 1e6


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cptrl", default="target/release/cptrl")
    ap.add_argument("--sb3", action="store_true")
    ap.add_argument("--sb3-steps", type=int, default=ENVS * 16 * 8)
    a = ap.parse_args()
    import cptrl

    rows = {}
    for dtype in ["float32", "uint8"]:
        rust = rust_reference(a.cptrl, dtype == "uint8")
        ours = vector_rate(cptrl.CrowdNavVectorEnv(num_envs=ENVS, size=SIZE, peds=PEDS, obs_dtype=dtype))
        rows[dtype] = {"rust_batch": rust, "python_vector_env": ours, "ratio": ours / rust}
    py = gymnasium.vector.SyncVectorEnv([lambda: PyCrowdSim() for _ in range(ENVS)])
    rows["pure_python_crowdsim"] = vector_rate(py, seconds=SECONDS * 2)
    rows["speedup_vs_pure_python"] = rows["float32"]["python_vector_env"] / rows["pure_python_crowdsim"]
    if a.sb3:
        from stable_baselines3.common.vec_env import DummyVecEnv

        from cptrl.sb3 import CrowdNavSB3VecEnv

        ours = CrowdNavSB3VecEnv(num_envs=ENVS, size=SIZE, peds=PEDS)
        theirs = DummyVecEnv([lambda: PyCrowdSim(obs_dtype=np.uint8) for _ in range(ENVS)])
        rows["sb3_s_per_million_steps"] = {
            "cptrl_vector_env": sb3_seconds_per_million(ours, a.sb3_steps),
            "pure_python_crowdsim": sb3_seconds_per_million(theirs, a.sb3_steps),
        }
    print(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
