"""The native vector env as a Stable-Baselines3 ``VecEnv`` (SB3's same-step autoreset: a done
environment is reset at once, its last observation in ``infos[i]["terminal_observation"]``).

Needs ``stable-baselines3``; not imported by ``import cptrl``."""

from __future__ import annotations

import json
from typing import Any, List, Optional

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from .env import PedsArg, native_batch, observation_space, record


class CrowdNavSB3VecEnv(VecEnv):
    """``num_envs`` CrowdSim environments stepped in Rust, for SB3's ``PPO("CnnPolicy", env)``.

    Observations are ``uint8`` by default (SB3's CNN policies scale images by 1/255). Seeds as in
    :class:`cptrl.CrowdNavVectorEnv`: ``seed(s)`` before ``reset()`` gives env ``i`` the
    episodes ``s + i``, ``s + i + num_envs``, …"""

    def __init__(
        self,
        num_envs: int = 8,
        peds: PedsArg = None,
        frame: Optional[str] = None,
        size: Optional[int] = None,
        frames: Optional[int] = None,
        obs_dtype: str = "uint8",
        config: Optional[dict] = None,
        seed: int = 0,
    ):
        self.config, self._native = native_batch(
            config, num_envs, True, peds=peds, frame=frame, size=size, frames=frames
        )
        shape = self._native.obs_shape
        self.render_mode = None  # read by SB3's VecEnv.__init__
        super().__init__(
            self._native.num_envs,
            observation_space(shape, obs_dtype),
            spaces.Discrete(self._native.num_actions),
        )
        self._base_seed = int(seed)
        self._obs_shape = (self.num_envs, *shape)
        self._obs_dtype = self.observation_space.dtype
        self._actions: Optional[np.ndarray] = None

    def seed(self, seed: Optional[int] = None) -> List[Optional[int]]:
        if seed is not None:
            self._base_seed = int(seed)
        return [self._base_seed + i for i in range(self.num_envs)]

    def reset(self) -> np.ndarray:
        obs = np.empty(self._obs_shape, dtype=self._obs_dtype)
        seeds = np.arange(self.num_envs, dtype=np.uint64) + np.uint64(self._base_seed)
        self._native.reset(seeds, obs)
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.int64).reshape(self.num_envs)

    def step_wait(self):
        obs = np.empty(self._obs_shape, dtype=self._obs_dtype)
        rewards = np.empty(self.num_envs, dtype=np.float64)
        terminated = np.empty(self.num_envs, dtype=np.bool_)
        truncated = np.empty(self.num_envs, dtype=np.bool_)
        ended = self._native.step(self._actions, obs, rewards, terminated, truncated)
        infos: List[dict] = [{} for _ in range(self.num_envs)]
        mask, columns = ended if ended is not None else (np.zeros(self.num_envs, bool), {})
        for i in np.flatnonzero(mask):
            outcome = record(columns, i)
            infos[i] = {
                "outcome": outcome,
                "terminal_observation": obs[i].copy(),
                "TimeLimit.truncated": bool(truncated[i] and not terminated[i]),
                # What SB3's Monitor reports, so ep_rew_mean and ep_len_mean are logged.
                "episode": {"r": outcome["reward"], "l": outcome["steps"], "t": outcome["time_s"]},
            }
        if ended:
            self._native.reset_ended(obs)
        dones = terminated | truncated
        return obs, rewards.astype(np.float32), dones, infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices=None) -> List[Any]:
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> List[Any]:
        raise NotImplementedError("the native environments have no per-env methods")

    def env_is_wrapped(self, wrapper_class, indices=None) -> List[bool]:
        return [False for _ in self._get_indices(indices)]


def export_onnx(model, path: str, config: dict, stage: str = "stage1") -> None:
    """Writes an SB3 ``ActorCriticCnnPolicy`` (PPO/A2C ``"CnnPolicy"``) as a cptrl policy: input
    ``obs`` float32 ``[N, C, H, W]`` in [0, 1], outputs ``logits``, ``value`` and ``features``
    (the action head's input), the scenario in ``cptrl.scenario`` (docs/MODEL_CONTRACT.md).

    The input is already in [0, 1], which is what SB3's ``uint8 / 255`` preprocessing gives, so
    the exported graph skips it. Needs ``torch`` and ``onnx``."""
    import onnx
    import torch

    from . import _native

    policy = model.policy

    class Contract(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.extractor = policy.pi_features_extractor
            self.value_extractor = policy.vf_features_extractor
            self.mlp = policy.mlp_extractor
            self.action_net = policy.action_net
            self.value_net = policy.value_net

        def forward(self, obs):
            features = self.mlp.forward_actor(self.extractor(obs))
            value = self.value_net(self.mlp.forward_critic(self.value_extractor(obs)))
            return self.action_net(features), value, features

    net = Contract().eval()
    c, h, w = model.observation_space.shape
    with torch.no_grad():
        torch.onnx.export(
            net,
            (torch.zeros(1, c, h, w),),
            path,
            input_names=["obs"],
            output_names=["logits", "value", "features"],
            dynamic_axes={k: {0: "N"} for k in ["obs", "logits", "value", "features"]},
            dynamo=False,
        )
    proto = onnx.load(path)
    onnx.helper.set_model_props(
        proto,
        {
            "cptrl.contract": "1",
            "cptrl.scenario": json.dumps(config),
            "cptrl.renderer_version": _native.RENDERER_VERSION,
            "cptrl.lineage": json.dumps({"stage": stage, "settings": {"trainer": "stable-baselines3 PPO"}}),
        },
    )
    onnx.save(proto, path)
