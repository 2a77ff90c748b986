"""Many CrowdSim environments stepped in Rust, in parallel, as a ``gymnasium.vector.VectorEnv``."""

from __future__ import annotations

from typing import Any, Mapping, Optional, Sequence, Union

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector.utils import batch_space

from .env import PedsArg, native_batch, observation_space

try:  # gymnasium >= 1.1 names the autoreset modes
    from gymnasium.vector import AutoresetMode

    _NEXT_STEP: Any = AutoresetMode.NEXT_STEP
except ImportError:  # gymnasium 1.0: next-step autoreset is the only mode
    _NEXT_STEP = "NextStep"


class CrowdNavVectorEnv(gymnasium.vector.VectorEnv):
    """``num_envs`` CrowdSim environments stepped together in Rust, in parallel, with the GIL
    released, each rendering straight into its slice of one fresh observation array per call.

    Autoreset is gymnasium >= 1.0's default (next-step): the step after an episode ends resets
    that environment (its action ignored, reward 0, both flags false). ``infos["outcome"]``
    holds each ended episode's record with the mask ``infos["_outcome"]``, as gymnasium
    batches infos.

    Seeds: ``reset(seed=s)`` gives environment ``i`` the episode ``s + i``; its later episodes are
    ``s + i + num_envs``, ``s + i + 2*num_envs``, … so one vector plays seeds ``s, s+1, …`` with
    none repeated. Each equals the single environment's (and ``cptrl sim run``'s) episode of
    that seed, bit for bit.
    """

    metadata = {"autoreset_mode": _NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 1,
        peds: PedsArg = None,
        frame: Optional[str] = None,
        size: Optional[int] = None,
        frames: Optional[int] = None,
        obs_dtype: str = "float32",
        config: Optional[Mapping[str, Any]] = None,
        render_mode: Optional[str] = None,
    ):
        if render_mode is not None:
            raise ValueError("the vector env does not render; use the single env's 'rgb_array'")
        self.config, self._native = native_batch(
            config, num_envs, True, peds=peds, frame=frame, size=size, frames=frames
        )
        self.num_envs = self._native.num_envs
        shape = self._native.obs_shape
        self.single_observation_space = observation_space(shape, obs_dtype)
        self.single_action_space = spaces.Discrete(self._native.num_actions)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None
        self._obs_shape = (self.num_envs, *shape)
        self._obs_dtype = self.single_observation_space.dtype
        self._started = False

    def _fresh_obs(self) -> np.ndarray:
        # A new array each call, written once by Rust: callers may keep it (no copy is made and
        # none is needed), and after the first steps the allocator reuses freed blocks.
        return np.empty(self._obs_shape, dtype=self._obs_dtype)

    def reset(
        self,
        *,
        seed: Union[int, Sequence[Optional[int]], None] = None,
        options: Optional[dict] = None,
    ):
        # gymnasium seeds the vector's own generator from an int; a list seeds each env itself.
        super().reset(seed=int(seed) if isinstance(seed, (int, np.integer)) else None)
        seeds = self._seeds(seed)
        mask = None
        if options and "reset_mask" in options:
            mask = np.ascontiguousarray(options["reset_mask"], dtype=np.bool_)
            if not self._started and not mask.all():
                raise ValueError("the first reset must reset every environment")
        obs = self._fresh_obs()
        if mask is not None and self._started:
            # Environments left running keep their episode; their observation is rewritten.
            self._native.reset(seeds, obs, mask)
            self._native.observe(obs, ~mask)
        else:
            self._native.reset(seeds, obs)
        self._started = True
        return obs, {}

    def _seeds(self, seed) -> np.ndarray:
        n = self.num_envs
        if seed is None:
            base = int(self.np_random.integers(0, 2**63))
            return (np.arange(n, dtype=np.uint64) + np.uint64(base))
        if isinstance(seed, (int, np.integer)):
            if not 0 <= int(seed) <= 2**64 - n:
                raise ValueError(f"seed must be in [0, 2**64 - num_envs], got {seed}")
            return np.arange(n, dtype=np.uint64) + np.uint64(int(seed))
        seeds = list(seed)
        if len(seeds) != n:
            raise ValueError(f"seed has {len(seeds)} entries for {n} environments")
        drawn = [int(self.np_random.integers(0, 2**63)) if s is None else int(s) for s in seeds]
        return np.array(drawn, dtype=np.uint64)

    def step(self, actions):
        obs = self._fresh_obs()
        rewards = np.empty(self.num_envs, dtype=np.float64)
        terminated = np.empty(self.num_envs, dtype=np.bool_)
        truncated = np.empty(self.num_envs, dtype=np.bool_)
        ended = self._native.step(actions, obs, rewards, terminated, truncated)
        if ended is None:
            return obs, rewards, terminated, truncated, {}
        # gymnasium's batched infos (what VectorEnv._add_info builds from the single envs'
        # infos), made in Rust as whole columns: infos["outcome"][key] with its mask
        # infos["outcome"]["_" + key], and infos["_outcome"].
        mask, columns = ended
        outcome = {**columns, **{"_" + k: mask for k in columns}}
        return obs, rewards, terminated, truncated, {"outcome": outcome, "_outcome": mask}

    def state(self, i: int) -> dict:
        """Environment ``i``'s world in metres (robot, goal, start, pedestrians, time, seed)."""
        return self._native.state(i)

    def close_extras(self, **kwargs):
        self._native = None
