"""The native vector env: gymnasium's make_vec, next-step autoreset, seeds, and episodes equal
to the single env's."""

import threading
import time

import gymnasium
import numpy as np
import pytest

import cptrl

ENV_ID = "cptrl/CrowdNav-v0"


def test_make_vec_returns_the_native_vector_env():
    envs = gymnasium.make_vec(ENV_ID, num_envs=8, vectorization_mode="vector_entry_point", size=32)
    assert isinstance(envs, cptrl.CrowdNavVectorEnv)
    assert envs.num_envs == 8
    assert envs.single_observation_space == gymnasium.spaces.Box(0, 1, (4, 32, 32), np.float32)
    assert envs.observation_space.shape == (8, 4, 32, 32)
    assert envs.action_space == gymnasium.spaces.MultiDiscrete([33] * 8)
    obs, _ = envs.reset(seed=0)
    assert obs.shape == (8, 4, 32, 32) and obs.dtype == np.float32
    assert envs.observation_space.contains(obs)
    envs.close()


def single_episode(seed, actions_of_step, size=32, peds=10):
    env = cptrl.CrowdNavEnv(size=size, peds=peds)
    obs, _ = env.reset(seed=int(seed))
    frames, rewards = [obs], []
    t = 0
    while True:
        obs, r, terminated, truncated, info = env.step(actions_of_step(t))
        frames.append(obs)
        rewards.append(r)
        t += 1
        if terminated or truncated:
            return frames, rewards, terminated, truncated, info["outcome"]


def test_vector_episodes_equal_single_env_episodes_and_autoreset_next_step():
    n, base = 4, 100
    rng = np.random.default_rng(5)
    plan = rng.integers(0, 33, size=(400, n))  # the actions each env gets at each vector step
    envs = cptrl.CrowdNavVectorEnv(num_envs=n, size=32)
    obs, _ = envs.reset(seed=base)
    episodes = {i: [] for i in range(n)}  # per env: (start step, outcome)
    start = [0] * n
    ended_prev = np.zeros(n, dtype=bool)
    first_obs = {i: [obs[i].copy()] for i in range(n)}
    for t in range(400):
        obs, rew, term, trunc, info = envs.step(plan[t])
        for i in range(n):
            if ended_prev[i]:
                # Next-step autoreset: this step reset env i, ignoring its action.
                assert rew[i] == 0.0 and not term[i] and not trunc[i]
                start[i] = t + 1
                first_obs[i].append(obs[i].copy())
        done = term | trunc
        if done.any():
            assert info["_outcome"].tolist() == done.tolist()
        for i in np.flatnonzero(done):
            episodes[i].append((start[i], info["outcome"]["seed"][i], info["outcome"]["reward"][i]))
        ended_prev = done
    checked = 0
    for i in range(n):
        for k, (t0, seed, reward) in enumerate(episodes[i]):
            assert seed == base + i + k * n  # env i plays base+i, base+i+n, ...
            frames, rewards, _, _, outcome = single_episode(seed, lambda t: plan[t0 + t, i])
            assert outcome["reward"] == reward
            np.testing.assert_array_equal(frames[0], first_obs[i][k])
            checked += 1
    assert checked >= n  # every env finished at least one episode in 400 steps


def test_each_step_returns_a_fresh_array():
    envs = cptrl.CrowdNavVectorEnv(num_envs=2, size=32)
    a, _ = envs.reset(seed=1)
    b = envs.step(np.array([12, 12]))[0]
    c = envs.step(np.array([12, 12]))[0]
    assert a is not b and b is not c
    assert not np.shares_memory(b, c)
    assert not np.array_equal(b, c)


def test_bad_actions_are_refused_before_any_env_moves():
    envs = cptrl.CrowdNavVectorEnv(num_envs=3, size=32)
    envs.reset(seed=1)
    before = [envs.state(i) for i in range(3)]
    with pytest.raises(ValueError, match=r"actions\[2\] = 40"):
        envs.step(np.array([1, 2, 40]))
    with pytest.raises(ValueError, match="3 environments"):
        envs.step(np.array([1, 2]))
    assert [envs.state(i) for i in range(3)] == before


def test_uint8_vector_and_partial_reset():
    envs = cptrl.CrowdNavVectorEnv(num_envs=3, size=32, obs_dtype="uint8")
    obs, _ = envs.reset(seed=10)
    assert obs.dtype == np.uint8
    envs.step(np.array([12, 12, 12]))
    kept = envs.state(1)
    obs, _ = envs.reset(seed=[20, None, 22], options={"reset_mask": np.array([True, False, True])})
    assert envs.state(0)["seed"] == 20 and envs.state(2)["seed"] == 22
    assert envs.state(1) == kept
    single = cptrl.CrowdNavEnv(size=32, obs_dtype="uint8")
    np.testing.assert_array_equal(obs[0], single.reset(seed=20)[0])


def test_step_releases_the_gil():
    """Python keeps running in another thread for most of one long native step (2,048 envs)."""
    envs = cptrl.CrowdNavVectorEnv(num_envs=2048, size=64, obs_dtype="uint8")
    envs.reset(seed=0)
    actions = np.full(2048, 12)
    envs.step(actions)  # warm up
    span = {}

    def worker():
        span["start"] = time.perf_counter()
        envs.step(actions)
        span["end"] = time.perf_counter()

    seen = []
    th = threading.Thread(target=worker)
    th.start()
    while th.is_alive():
        if "start" in span:
            seen.append(time.perf_counter())
    th.join()
    step_s = span["end"] - span["start"]
    inside = [t for t in seen if span["start"] <= t <= span["end"]]
    # Holding the GIL, the step would let this thread run only at a switch interval (5 ms):
    # what it saw would span a sliver of the step, not most of it.
    assert step_s > 0.02, step_s
    assert inside and inside[-1] - inside[0] > 0.5 * step_s, (step_s, len(inside))


def test_infos_are_what_gymnasium_batches_from_the_single_env_infos():
    envs = cptrl.CrowdNavVectorEnv(num_envs=6, size=32, peds=0)
    envs.reset(seed=3)
    up = 12  # full speed toward the goal: every env ends within ~40 steps
    for _ in range(60):
        obs, rew, term, trunc, infos = envs.step(np.full(6, up))
        ended = np.flatnonzero(term | trunc)
        if len(ended) == 0:
            continue
        expected: dict = {}
        for i in ended:
            record = {k: v[i] for k, v in infos["outcome"].items() if not k.startswith("_")}
            expected = envs._add_info(expected, {"outcome": {k: (v.item() if hasattr(v, "item") else v) for k, v in record.items()}}, int(i))
        assert infos["_outcome"].tolist() == expected["_outcome"].tolist()
        for key, col in expected["outcome"].items():
            # Seeds are uint64 (their whole range); gymnasium would make Python ints int64.
            want = np.uint64 if key == "seed" else col.dtype
            assert infos["outcome"][key].dtype == want, key
            assert col.tolist() == infos["outcome"][key].tolist(), key
        return
    raise AssertionError("no episode ended")
