"""The vector environment as a Stable-Baselines3 `VecEnv` (the ``learn`` extra: SB3 and PyTorch).

SB3 trains on its own `VecEnv` interface, not on Gymnasium's vector envs: `SB3VecEnv` adapts
`deltasim.envs.vector.DeltaTrackingVectorEnv` (made in ``SAME_STEP`` autoreset mode, which is
SB3's: the step that ends an episode returns the next episode's first observation, and the last
one in ``infos[i]["terminal_observation"]``; ``"TimeLimit.truncated"`` marks a truncation)::

    from stable_baselines3 import PPO
    from deltasim.envs.sb3 import SB3VecEnv

    venv = SB3VecEnv(num_envs=16, action="residual", scenario="payload")
    PPO("MlpPolicy", venv).learn(100_000)

The N robots are stepped by one batched physics call, where `DummyVecEnv` would step N
environments one after the other.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

try:
    from stable_baselines3.common.vec_env import VecEnv
except ImportError as exc:  # the extra is not installed
    raise ImportError("deltasim.envs.sb3 needs Stable-Baselines3: pip install torch==2.13.0 'deltasim[learn]'") from exc

from gymnasium.vector import AutoresetMode

from deltasim.envs.tracking import DEFAULT_MAX_EPISODE_STEPS
from deltasim.envs.vector import DeltaTrackingVectorEnv

__all__ = ["SB3VecEnv"]


class SB3VecEnv(VecEnv):
    """`DeltaTrackingVectorEnv` behind SB3's `VecEnv` interface.

    Parameters
    ----------
    num_envs
        N.
    max_episode_steps
        As for the vector env (default the registered 3000 steps).
    seed
        The seed of the first reset (env i: seed + i); later ones continue each env's episodes.
    **options
        The environment's options (``threads`` too).
    """

    def __init__(self, num_envs: int = 1, *, max_episode_steps: int | None = DEFAULT_MAX_EPISODE_STEPS, seed: int | None = None,
                 **options: Any):
        self.venv = DeltaTrackingVectorEnv(num_envs, max_episode_steps=max_episode_steps, autoreset_mode=AutoresetMode.SAME_STEP, **options)
        super().__init__(num_envs, self.venv.single_observation_space, self.venv.single_action_space)
        self._seed = seed
        self._actions: np.ndarray | None = None

    def reset(self) -> np.ndarray:
        obs, _ = self.venv.reset(seed=self._seed)
        self._seed = None
        return obs

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """The seed of the next reset (SB3 calls it before `reset`)."""
        self._seed = seed
        return [None if seed is None else seed + i for i in range(self.num_envs)]

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        assert self._actions is not None, "step_async first"
        obs, rewards, terminated, truncated, info = self.venv.step(self._actions)
        dones = terminated | truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for i in np.flatnonzero(dones):
            infos[i]["terminal_observation"] = info["final_obs"][i]
            infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
            final = info["final_info"]
            for key in ("termination", "indexes"):
                if key in final and final["_" + key][i]:
                    infos[i][key] = _entry(final[key], int(i))
        return obs, rewards.astype(np.float32), dones, infos

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [getattr(self.venv, attr_name) for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any) -> list[Any]:
        return [getattr(self.venv, method_name)(*method_args, **method_kwargs) for _ in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False for _ in self._indices(indices)]

    def _indices(self, indices: Any) -> Iterable[int]:
        if indices is None:
            return range(self.num_envs)
        return [indices] if isinstance(indices, int) else indices


def _entry(merged: Any, i: int) -> Any:
    """Env i's value of a merged Gymnasium info (a nested dict of arrays)."""
    if isinstance(merged, dict):
        return {k: _entry(v, i) for k, v in merged.items() if not k.startswith("_") and merged.get("_" + k, np.ones(i + 1, bool))[i]}
    value = merged[i]
    return value.item() if isinstance(value, np.generic) else value
