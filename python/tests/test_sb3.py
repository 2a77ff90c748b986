"""Stable-Baselines3 PPO trains on the native vector env; its policy, exported to ONNX with the
contract's names, loads in `cptrl policy inspect`, evaluates in `cptrl evaluate`, and gives the
logits PyTorch gives."""

import json
import subprocess

import numpy as np

import onnxruntime as ort
import torch
from stable_baselines3 import PPO

from cptrl.sb3 import CrowdNavSB3VecEnv, export_onnx
from conftest import run_json


def test_sb3_ppo_trains_exports_and_evaluates(tmp_path, cptrl_bin):
    torch.manual_seed(0)
    env = CrowdNavSB3VecEnv(num_envs=8, size=64, seed=0)
    model = PPO("CnnPolicy", env, n_steps=32, batch_size=64, n_epochs=1, seed=0, device="cpu", verbose=0)
    model.learn(total_timesteps=512)
    assert model.num_timesteps >= 512

    path = tmp_path / "sb3.onnx"
    export_onnx(model, str(path), env.config)
    desc = run_json(cptrl_bin, "policy", "inspect", str(path))
    assert desc["observation"] == [4, 64, 64]
    assert desc["actions"] == 33

    # The ONNX logits equal PyTorch's on real observations (what SB3's policy computes from the
    # uint8 frames, /255 included).
    obs = env.reset()
    with torch.no_grad():
        dist = model.policy.get_distribution(model.policy.obs_to_tensor(obs)[0])
        torch_logits = dist.distribution.logits.numpy()
    sess = ort.InferenceSession(str(path))
    logits = sess.run(["logits"], {"obs": obs.astype(np.float32) / 255})[0]
    # SB3 stores normalised logits (log-probabilities): compare after log-softmax.
    log_softmax = logits - np.log(np.exp(logits - logits.max(1, keepdims=True)).sum(1, keepdims=True)) - logits.max(1, keepdims=True)
    np.testing.assert_allclose(log_softmax, torch_logits, atol=1e-4)

    out = tmp_path / "episodes.jsonl"
    proc = subprocess.run(
        [cptrl_bin, "evaluate", "--policy", str(path), "--episodes", "16", "--peds", "10", "--episodes-out", str(out)],
        capture_output=True, text=True, check=False,
    )
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(l) for l in out.read_text().splitlines()]
    assert len(lines) == 16
    assert all(l["outcome"] in ("goal", "collision", "timeout") for l in lines)
