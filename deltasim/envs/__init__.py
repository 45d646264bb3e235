"""Gymnasium environments of deltasim (the optional extra ``pip install 'deltasim[rl]'``).

Importing this package registers ``deltasim/DeltaTracking-v0`` with Gymnasium (its documented
way for a third-party package: `gymnasium.register` on import; Gymnasium 1.x has no
entry-point plug-ins)::

    import gymnasium as gym
    import deltasim.envs

    gym.register_envs(deltasim.envs)          # tells linters the import is used
    env = gym.make("deltasim/DeltaTracking-v0", trajectory="T2", scenario="payload+noise")
    # or, without the import: gym.make("deltasim.envs:deltasim/DeltaTracking-v0")

``gymnasium.make_vec(ENV_ID, num_envs=64)`` gives `deltasim.envs.vector.DeltaTrackingVectorEnv`:
64 robots stepped by one batched physics call per step. The environment, its spaces, reward,
termination and episodes: `deltasim.envs.tracking`, `deltasim.envs.episodes` and ``docs/gym.md``. deltasim itself never imports this package, so it works without Gymnasium.
"""

from __future__ import annotations

try:
    import gymnasium
except ImportError as exc:  # the extra is not installed
    raise ImportError("deltasim.envs needs Gymnasium: pip install 'deltasim[rl]'") from exc

from deltasim.envs.episodes import random_trajectory
from deltasim.envs.tracking import (
    DEFAULT_MAX_EPISODE_STEPS,
    ENV_ID,
    OBSERVATION_LAYOUT,
    DeltaTrackingEnv,
    observation_bounds,
    observation_records,
)
from deltasim.envs.vector import DeltaTrackingVectorEnv

__all__ = ["DEFAULT_MAX_EPISODE_STEPS", "ENV_ID", "OBSERVATION_LAYOUT", "DeltaTrackingEnv", "DeltaTrackingVectorEnv", "observation_bounds",
           "observation_records", "random_trajectory"]

if ENV_ID not in gymnasium.registry:  # importing twice (or reloading) must not re-register
    # The env checker and order enforcing stay (they cost about 1 us a step after the first);
    # max_episode_steps makes learning episodes of 3 s (TimeLimit, and the vector env's own limit).
    gymnasium.register(id=ENV_ID, entry_point="deltasim.envs.tracking:DeltaTrackingEnv", nondeterministic=False,
                       max_episode_steps=DEFAULT_MAX_EPISODE_STEPS, vector_entry_point="deltasim.envs.vector:DeltaTrackingVectorEnv")
