"""One CrowdSim environment as a ``gymnasium.Env``."""

from __future__ import annotations

import json
from typing import Any, Mapping, Optional, Sequence, Tuple, Union

import gymnasium
import numpy as np
from gymnasium import spaces

from . import _native

PedsArg = Union[int, str, Sequence[int], Mapping[str, int], None]

_DTYPES = {"float32": np.float32, "uint8": np.uint8}


def _peds_json(peds: PedsArg) -> Any:
    if isinstance(peds, (tuple, list)):
        if len(peds) != 2:
            raise ValueError(f"peds: a range is (min, max), got {peds!r}")
        return {"min": int(peds[0]), "max": int(peds[1])}
    return peds


def scenario_config(
    config: Optional[Mapping[str, Any]] = None,
    *,
    peds: PedsArg = None,
    frame: Optional[str] = None,
    size: Optional[int] = None,
    frames: Optional[int] = None,
) -> dict:
    """The full, validated scenario: ``config`` (the keys of the Rust ``ScenarioConfig``, the
    paper's defaults for those left out; an unknown key is refused with its name) with the
    shortcuts applied on top: ``peds`` (10, "11-15" or (11, 15)), ``frame`` ("robot_centred" or
    "arena_centred"), ``size`` (observation side in pixels) and ``frames`` (stacked frames)."""
    cfg = json.loads(json.dumps(dict(config or {})))
    obs = cfg.setdefault("observation", {})
    if not isinstance(obs, dict):
        raise ValueError("config['observation'] must be a dict")
    if peds is not None:
        cfg["peds"] = _peds_json(peds)
    if frame is not None:
        obs["frame"] = frame
    if size is not None:
        obs["width_px"] = obs["height_px"] = int(size)
    if frames is not None:
        obs["frames"] = int(frames)
    # The native side checks every key and value and fills in the defaults.
    return json.loads(_native.VecEnv(json.dumps(cfg), 1, False).config_json)


def record(columns: dict, i: int) -> dict:
    """Environment ``i``'s outcome record (plain Python values) from the native step's columns."""
    return {k: v[i].item() if hasattr(v[i], "item") else v[i] for k, v in columns.items()}


def native_batch(config, num_envs: int, autoreset: bool, **shortcuts):
    """The validated scenario (see :func:`scenario_config`) and a native batch of it."""
    cfg = scenario_config(config, **shortcuts)
    return cfg, _native.VecEnv(json.dumps(cfg), int(num_envs), autoreset)


def observation_space(shape: Tuple[int, int, int], dtype: str) -> spaces.Box:
    if dtype not in _DTYPES:
        raise ValueError(f"obs_dtype must be 'float32' or 'uint8', got {dtype!r}")
    high = 1.0 if dtype == "float32" else 255
    return spaces.Box(0, high, shape, dtype=_DTYPES[dtype])


class CrowdNavEnv(gymnasium.Env):
    """The robot crosses the arena among ORCA pedestrians who cannot see it.

    Observation ``(frames, H, W)`` grayscale frames, oldest first (``float32`` in [0, 1], or
    ``uint8``); action ``Discrete(33)`` (stand still, or 4 speeds along 8 headings in the
    observation's frame); reward ``-C_time*dt + C_progress*(d_{t-1} - d_t)``. ``terminated`` at
    the goal or a collision, ``truncated`` at the time limit; at the episode's end ``info``
    holds ``"outcome"``, the record ``cptrl sim run`` prints (seed, steps, time_s, reward,
    progress_m, velocity_mps, outcome, success).

    Seeds: ``reset(seed=s)`` plays the episode of seed ``s`` (the same as ``cptrl sim run --seed
    s``, bit for bit); later resets without a seed play ``s+1``, ``s+2``, … A first reset without
    a seed draws one from ``self.np_random``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        peds: PedsArg = None,
        frame: Optional[str] = None,
        size: Optional[int] = None,
        frames: Optional[int] = None,
        obs_dtype: str = "float32",
        config: Optional[Mapping[str, Any]] = None,
        render_mode: Optional[str] = None,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.config, self._native = native_batch(
            config, 1, False, peds=peds, frame=frame, size=size, frames=frames
        )
        shape = self._native.obs_shape
        self.observation_space = observation_space(shape, obs_dtype)
        self.action_space = spaces.Discrete(self._native.num_actions)
        self.render_mode = render_mode
        self._obs = np.zeros((1, *shape), dtype=self.observation_space.dtype)
        self._reward = np.zeros(1, dtype=np.float64)
        self._terminated = np.zeros(1, dtype=np.bool_)
        self._truncated = np.zeros(1, dtype=np.bool_)
        self._next_seed: Optional[int] = None
        self.dt_s = float(self.config["dt_s"])
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.dt_s)}

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        if seed is None and self._next_seed is None:
            seed = int(self.np_random.integers(0, 2**63))
        episode = seed if seed is not None else self._next_seed
        if not 0 <= episode < 2**64:
            raise ValueError(f"seed must be in [0, 2**64), got {episode}")
        self._native.reset(np.array([episode], dtype=np.uint64), self._obs)
        self._next_seed = (episode + 1) % 2**64
        return self._obs[0].copy(), {"seed": episode}

    def step(self, action):
        ended = self._native.step(
            np.array([int(action)], dtype=np.int64),
            self._obs,
            self._reward,
            self._terminated,
            self._truncated,
        )
        info = {"outcome": record(ended[1], 0)} if ended else {}
        return (
            self._obs[0].copy(),
            float(self._reward[0]),
            bool(self._terminated[0]),
            bool(self._truncated[0]),
            info,
        )

    def state(self) -> dict:
        """The world in metres: robot, goal, start, pedestrians' positions, time, seed."""
        return self._native.state(0)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        frame = self._obs[0, -1]
        if frame.dtype != np.uint8:
            frame = np.round(np.clip(frame, 0.0, 1.0) * 255).astype(np.uint8)
        return np.repeat(frame[:, :, None], 3, axis=2)
