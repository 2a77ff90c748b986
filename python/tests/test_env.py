"""The single environment: gymnasium's checker, the spaces, validation, and episodes equal to
`cptrl sim run`'s (another process, another language) bit for bit."""

import json

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import cptrl
from conftest import run_json

ENV_ID = "cptrl/CrowdNav-v0"


@pytest.mark.parametrize("obs_dtype", ["float32", "uint8"])
def test_gymnasium_env_checker_passes(obs_dtype):
    env = gymnasium.make(ENV_ID, peds=10, size=64, obs_dtype=obs_dtype)
    check_env(env.unwrapped, skip_render_check=False)


def test_spaces_are_four_stacked_frames_and_33_actions():
    env = gymnasium.make(ENV_ID, peds=10, frame="robot_centred", size=64)
    assert env.observation_space == gymnasium.spaces.Box(0, 1, (4, 64, 64), np.float32)
    assert env.action_space == gymnasium.spaces.Discrete(33)
    u8 = gymnasium.make(ENV_ID, size=48, obs_dtype="uint8")
    assert u8.observation_space == gymnasium.spaces.Box(0, 255, (4, 48, 48), np.uint8)


def test_paper_defaults_without_arguments():
    env = cptrl.CrowdNavEnv()
    assert env.observation_space.shape == (4, 126, 126)
    assert env.config["peds"] == 10 and env.config["dt_s"] == 0.25


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"config": {"bogus_key": 1}}, "bogus_key"),
        ({"config": {"observation": {"widht_px": 64}}}, "widht_px"),
        ({"peds": "15-11"}, "peds"),
        ({"size": 0}, "width_px"),
        ({"frame": "sideways"}, "sideways"),
        ({"obs_dtype": "float64"}, "obs_dtype"),
        ({"config": {"dt_s": -1.0}}, "dt_s"),
    ],
)
def test_bad_config_is_refused_naming_the_key(kwargs, message):
    with pytest.raises(ValueError, match=message):
        cptrl.CrowdNavEnv(**kwargs)


def test_out_of_range_action_is_refused():
    env = cptrl.CrowdNavEnv(size=32)
    env.reset(seed=1)
    with pytest.raises(ValueError, match="out of range"):
        env.step(33)
    with pytest.raises(ValueError, match="out of range"):
        env.step(-1)


def test_stepping_a_finished_episode_is_refused():
    env = cptrl.CrowdNavEnv(peds=0, size=32)
    env.reset(seed=3)
    done = False
    while not done:
        _, _, terminated, truncated, _ = env.step(0)
        done = terminated or truncated
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)


def play(env, seed, actions):
    """Plays `actions` from the reset of `seed`; returns per-step states, rewards and the end."""
    env.reset(seed=seed)
    states, rewards = [env.state()], []
    for a in actions:
        _, r, terminated, truncated, info = env.step(a)
        states.append(env.state())
        rewards.append(r)
        if terminated or truncated:
            return states, rewards, terminated, truncated, info
    raise AssertionError("the episode did not end with the CLI's actions")


@pytest.mark.parametrize("seed, policy, peds", [(7, "random", "10"), (11, "greedy", "11-15"), (5, "stop", "10")])
def test_episode_equals_cptrl_sim_run_bit_for_bit(tmp_path, cptrl_bin, seed, policy, peds):
    traj_path = tmp_path / "t.json"
    outcome = run_json(
        cptrl_bin, "sim", "run", "--seed", str(seed), "--policy", policy, "--peds", peds,
        "--trajectory", str(traj_path),
    )
    traj = json.loads(traj_path.read_text())
    actions = [s["action"] for s in traj["steps"][1:]]
    env = cptrl.CrowdNavEnv(peds=peds)
    states, rewards, terminated, truncated, info = play(env, seed, actions)
    # Every float compared with ==: the same arithmetic, not a tolerance.
    assert info["outcome"] == outcome
    assert len(states) == len(traj["steps"])
    for st, ref in zip(states, traj["steps"]):
        assert list(st["robot"]) == ref["robot"]
        assert [list(p) for p in st["peds"]] == ref["peds"]
        assert st["time_s"] == ref["time_s"]
    assert sum(rewards) == pytest.approx(outcome["reward"], abs=1e-12)
    assert terminated == (outcome["outcome"] in ("goal", "collision"))
    assert truncated == (outcome["outcome"] == "timeout")


def test_timeout_is_truncated_and_the_goal_terminates():
    env = cptrl.CrowdNavEnv(peds=0, size=32)
    env.reset(seed=2)
    steps = 0
    while True:
        _, _, terminated, truncated, info = env.step(0)  # stand still
        steps += 1
        if terminated or truncated:
            break
    assert truncated and not terminated
    assert info["outcome"]["outcome"] == "timeout"
    assert steps == round(env.config["time_limit_s"] / env.config["dt_s"])
    # Full speed along heading headings/4 points up the robot-centred frame: at the goal.
    a = env.config["actions"]
    up = 1 + (a["headings"] // 4) * len(a["speeds_mps"]) + int(np.argmax(a["speeds_mps"]))
    env.reset(seed=2)
    while True:
        _, _, terminated, truncated, info = env.step(up)
        if terminated or truncated:
            break
    assert terminated and not truncated
    assert info["outcome"]["outcome"] == "goal" and info["outcome"]["success"]
    assert info["outcome"]["progress_m"] == pytest.approx(10.0)


def test_uint8_observation_is_the_float_one_scaled():
    f = cptrl.CrowdNavEnv(size=40)
    u = cptrl.CrowdNavEnv(size=40, obs_dtype="uint8")
    of, _ = f.reset(seed=9)
    ou, _ = u.reset(seed=9)
    for a in [5, 12, 20, 0, 31]:
        np.testing.assert_array_equal(ou, np.round(of * 255).astype(np.uint8))
        of = f.step(a)[0]
        ou = u.step(a)[0]


def test_resets_without_a_seed_continue_the_sequence():
    env = cptrl.CrowdNavEnv(size=32)
    _, info = env.reset(seed=41)
    assert info["seed"] == 41
    assert env.reset()[1]["seed"] == 42
    fresh = cptrl.CrowdNavEnv(size=32)
    a, _ = fresh.reset(seed=42)
    b, _ = cptrl.CrowdNavEnv(size=32).reset(seed=42)
    np.testing.assert_array_equal(a, b)


def test_render_rgb_array_is_the_newest_frame():
    env = gymnasium.make(ENV_ID, size=32, render_mode="rgb_array")
    obs, _ = env.reset(seed=4)
    img = env.render()
    assert img.shape == (32, 32, 3) and img.dtype == np.uint8
    np.testing.assert_array_equal(img[:, :, 0], np.round(obs[-1] * 255).astype(np.uint8))
