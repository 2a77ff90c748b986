"""cptrl: CrowdSim (ORCA pedestrians that cannot see the robot, pixel observations, 33 holonomic
actions, the reward of Deep CPT-RL's eq. 3) as gymnasium environments, stepped in Rust, and the
risk measures of full-episode reward (CPT, CVaR, Tables 1-2) on numpy arrays.

Importing the package registers ``cptrl/CrowdNav-v0``::

    import gymnasium, cptrl
    env = gymnasium.make("cptrl/CrowdNav-v0", peds=10, size=64)
    envs = gymnasium.make_vec("cptrl/CrowdNav-v0", num_envs=64, vectorization_mode="vector_entry_point")
"""

import gymnasium

from . import risk
from ._native import RENDERER_VERSION, __version__
from .env import CrowdNavEnv, scenario_config
from .vector import CrowdNavVectorEnv

__all__ = [
    "CrowdNavEnv",
    "CrowdNavVectorEnv",
    "RENDERER_VERSION",
    "__version__",
    "risk",
    "scenario_config",
]

ENV_ID = "cptrl/CrowdNav-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(
        id=ENV_ID,
        entry_point="cptrl.env:CrowdNavEnv",
        vector_entry_point="cptrl.vector:CrowdNavVectorEnv",
        # The simulator ends episodes at the scenario's time limit itself (``truncated``).
        max_episode_steps=None,
    )
