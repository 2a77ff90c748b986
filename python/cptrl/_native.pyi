"""Type stubs of the Rust extension (``python/src``)."""

from typing import Optional

import numpy as np
import numpy.typing as npt

__version__: str
RENDERER_VERSION: str

def default_scenario_json() -> str:
    """The paper's scenario (every default of ``ScenarioConfig``) as JSON."""

class VecEnv:
    """``num_envs`` CrowdSim environments stepped together in Rust, the GIL released."""

    def __init__(self, config_json: str, num_envs: int, autoreset: bool = True) -> None: ...
    @property
    def num_envs(self) -> int: ...
    @property
    def obs_shape(self) -> tuple[int, int, int]:
        """``(frames, height, width)`` of one observation."""
    @property
    def num_actions(self) -> int: ...
    @property
    def config_json(self) -> str:
        """The validated scenario with every default filled in."""
    def reset(
        self,
        seeds: npt.NDArray[np.uint64],
        obs: npt.NDArray[np.float32] | npt.NDArray[np.uint8],
        mask: Optional[npt.NDArray[np.bool_]] = None,
    ) -> None: ...
    def observe(
        self,
        obs: npt.NDArray[np.float32] | npt.NDArray[np.uint8],
        mask: Optional[npt.NDArray[np.bool_]] = None,
    ) -> None: ...
    def reset_ended(self, obs: npt.NDArray[np.float32] | npt.NDArray[np.uint8]) -> list[int]: ...
    def step(
        self,
        actions: npt.ArrayLike,
        obs: npt.NDArray[np.float32] | npt.NDArray[np.uint8],
        rewards: npt.NDArray[np.float64],
        terminated: npt.NDArray[np.bool_],
        truncated: npt.NDArray[np.bool_],
    ) -> Optional[tuple[npt.NDArray[np.bool_], dict[str, np.ndarray]]]:
        """Steps every env; returns ``None`` when no episode ended, else ``(mask, columns)``: the
        ended envs and their outcome records, one array per field over the batch."""
    def state(self, i: int) -> dict: ...

def risk_report(request_json: str) -> str:
    """``cptrl risk``: a request as JSON in, the report as JSON out."""

def objective_value(
    measure_json: str,
    rewards: npt.NDArray[np.float64],
    progress_frac: Optional[npt.NDArray[np.float64]] = None,
    reference: Optional[npt.NDArray[np.float64]] = None,
) -> float: ...
def summarize(
    reward: npt.NDArray[np.float64],
    progress_m: npt.NDArray[np.float64],
    time_s: npt.NDArray[np.float64],
    velocity_mps: npt.NDArray[np.float64],
    success: npt.NDArray[np.bool_],
    full_progress_m: float = 10.0,
    bootstrap_json: Optional[str] = None,
) -> str: ...
