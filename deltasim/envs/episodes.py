"""What an episode of ``deltasim/DeltaTracking-v0`` is: its trajectory, its scenario and its noise seed.

Episode i of an environment seeded with s owns ``numpy.random.SeedSequence(s, spawn_key=(i,))``,
the sequence of sample i of a campaign with seed s (`deltasim.campaign.sampling`), and draws from
its keyed streams: each randomised effect parameter (``randomize``) by inverse CDF from the stream
of its key, exactly as that campaign sample would; the sensor-noise seed from the ``"seed"``
stream (`Sample.seed`); the start waypoint of a segment from ``"start"``; a random trajectory
from a generator of ``"trajectory"``. An episode is so a function of (s, i) alone: the same in a
single environment and in env j of a vector environment seeded s − j, whatever ran before it.

References
----------
Angel & Viola (2018), Section 2.6.2 (the 6-1-6 planner the trajectories use), Section 5 (scenarios).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from deltasim.campaign.sampling import (
    Distribution,
    sample_scenario,
    sample_seed_sequence,
    stream_generator,
    stream_run_seed,
    stream_uniform,
)
from deltasim.errors import ConfigError, DeltaSimError
from deltasim.geometry import DeltaGeometry
from deltasim.kinematics import DeltaKinematics, arm_rotation, home_position_m
from deltasim.names import NameEnum
from deltasim.scenarios import Scenario
from deltasim.trajectory import Motion, TrajectorySpec, validate

__all__ = ["Episode", "EpisodeSampler", "EpisodeStart", "parse_randomize", "random_trajectory", "segment"]

ENV_ID = "deltasim/DeltaTracking-v0"
RANDOM_TRAJECTORY = "random"
"""The ``trajectory`` option that draws new waypoints at every reset."""
DEFAULT_RANDOM_WAYPOINTS = 3
DEFAULT_RANDOM_RADIUS_MM = 200.0
DEFAULT_RANDOM_Z_MM = (380.0, 500.0)
"""Where random waypoints are drawn: a vertical cylinder about the base axis (the region T1-T3 span)."""
RANDOM_MIN_SEGMENT_MM = 20.0
RANDOM_DRAWS = 200
"""Draws per waypoint before the region is declared unreachable."""
STOP_MARGIN_DEG = 5.0
"""A random trajectory keeps every shoulder and ball joint this far inside its mechanical stop."""
STOP_CHECK_SPACING_M = 0.005
START_STREAM, TRAJECTORY_STREAM = "start", "trajectory"
"""Stream keys of an episode's start waypoint and random waypoints (no effect parameter has these
names: their keys hold a dot)."""


class EpisodeStart(NameEnum):
    """Where an episode of a fixed trajectory starts."""

    WAYPOINT = "waypoint"
    """At rest at a waypoint drawn uniformly among those the trajectory leaves from (the planner
    stops at every waypoint): a segment of the trajectory from there on."""
    START = "start"
    """At the trajectory's start, as ``deltasim run`` runs it."""


# -- random trajectories --------------------------------------------------------------------------
def random_trajectory(rng: np.random.Generator, plant: Any, waypoints: int = DEFAULT_RANDOM_WAYPOINTS,
                      radius_mm: float = DEFAULT_RANDOM_RADIUS_MM, z_mm: tuple[float, float] = DEFAULT_RANDOM_Z_MM,
                      name: str = RANDOM_TRAJECTORY) -> TrajectorySpec:
    """A 6-1-6 trajectory from home through `waypoints` points drawn uniformly in a vertical cylinder.

    Each segment is checked with `deltasim.trajectory.validate` (reachable, away from
    singularities) and kept `STOP_MARGIN_DEG` inside the shoulders' and ball joints' stops
    (`DeltaGeometry.shoulder_range_deg`, ``ball_cone_deg``); a drawn point that fails is drawn
    again. The planner's default speed and blend apply. `plant` is anything with the robot's
    ``geometry`` and ``kinematics`` (a `DeltaPlant`).

    Raises
    ------
    ConfigError
        If `RANDOM_DRAWS` draws in a row give no acceptable next waypoint (the region is outside
        the workspace).
    """
    geometry, kinematics = plant.geometry, plant.kinematics
    low_z, high_z = z_mm
    points = [home_position_m(geometry)]
    for i in range(waypoints):
        for _ in range(RANDOM_DRAWS):
            radius = radius_mm * math.sqrt(rng.uniform())
            angle = rng.uniform(0.0, 2.0 * math.pi)
            candidate = np.array([radius * math.cos(angle), radius * math.sin(angle), rng.uniform(low_z, high_z)]) * 1e-3
            if np.linalg.norm(candidate - points[-1]) < RANDOM_MIN_SEGMENT_MM * 1e-3:
                continue
            try:
                validate(TrajectorySpec(name, (tuple(points[-1]), tuple(candidate))), kinematics)
            except DeltaSimError:
                continue
            if clear_of_stops(geometry, kinematics, points[-1], candidate):
                points.append(candidate)
                break
        else:
            raise ConfigError(f"{ENV_ID}: no reachable waypoint {i + 1} in {RANDOM_DRAWS} draws within radius {radius_mm:g} mm, "
                              f"z {low_z:g}-{high_z:g} mm; choose a region inside the workspace")
    return TrajectorySpec(name, tuple(tuple(float(c) for c in p) for p in points))


def clear_of_stops(geometry: DeltaGeometry, kinematics: DeltaKinematics, start_m: np.ndarray, end_m: np.ndarray) -> bool:
    """True when every pose on the segment (every `STOP_CHECK_SPACING_M`) keeps `STOP_MARGIN_DEG`
    from the shoulders' and ball joints' stops.

    A rod's ball joint turns the rod from the arm's z axis onto the rod's direction d: its angle
    is acos(ẑ_arm · d̂) (the rotation `deltasim.kinematics.closed_chain_qpos` poses it with).
    """
    g = geometry
    n = max(2, int(math.ceil(np.linalg.norm(end_m - start_m) / STOP_CHECK_SPACING_M)) + 1)
    p = start_m + np.linspace(0.0, 1.0, n)[:, None] * (end_m - start_m)
    alpha = kinematics.inverse(p, check=False)
    low, high = (math.radians(a) for a in g.shoulder_range_deg)
    margin, cone = math.radians(STOP_MARGIN_DEG), math.radians(g.ball_cone_deg)
    if np.any(alpha < low + margin) or np.any(alpha > high - margin):
        return False
    for i in range(3):
        u = g.radial_unit(i)
        z_at_zero = arm_rotation(g, i, 0.0)[:, 2]  # the arm's z axis at α = 0; it turns with α about the hinge
        x_at_zero = arm_rotation(g, i, 0.0)[:, 0]
        c, s = np.cos(alpha[:, i])[:, None], np.sin(alpha[:, i])[:, None]
        x_arm = c * x_at_zero + s * z_at_zero
        z_arm = -s * x_at_zero + c * z_at_zero
        rod = p + g.platform_radius_m * u - (g.base_radius_m * u + g.arm_length_m * x_arm)
        cosine = np.einsum("ij,ij->i", z_arm, rod) / np.linalg.norm(rod, axis=1)
        if np.any(np.arccos(np.clip(cosine, -1.0, 1.0)) > cone - margin):
            return False
    return True


def segment(spec: TrajectorySpec, waypoint: int) -> TrajectorySpec:
    """The part of `spec` from its waypoint `waypoint` on, as a trajectory of its own: the robot at
    rest there (the planner stops at every waypoint), then the same segments, holds and timing."""
    if waypoint == 0:
        return spec
    dwells = spec.dwell_s if isinstance(spec.dwell_s, tuple) else ()
    return TrajectorySpec(f"{spec.name}_from{waypoint}", spec.waypoints_m[waypoint:], spec.speed_m_s, spec.blend_s,
                          tuple(dwells[waypoint:]), spec.start_time_s)


# -- randomised scenarios -------------------------------------------------------------------------
def parse_randomize(value: Any, base: Scenario) -> tuple[dict[str, Any], dict[str, Distribution]]:
    """The ``randomize`` option, ``{"payload.mass_kg": {"uniform": [0, 5]}, "delay.steps": 1, ...}``
    (a campaign spec's ``[parameters]``, keys ``effect.parameter``), as (fixed values, distributions),
    checked by the campaign spec's own parser against `base` (every bound and a draw)."""
    if value is None:
        return {}, {}
    if not isinstance(value, Mapping) or not all(isinstance(k, str) for k in value):
        raise ConfigError(f"{ENV_ID}: option randomize: must be a table of effect parameters, e.g. "
                          "{'payload.mass_kg': {'uniform': [0, 5]}}, got " + repr(value))
    nested: dict[str, dict[str, Any]] = {}
    for key, item in value.items():
        effect, dot, name = key.partition(".")
        if not dot or not name:
            raise ConfigError(f"{ENV_ID}: option randomize: key {key!r} must be effect.parameter (e.g. payload.mass_kg)")
        nested.setdefault(effect, {})[name] = dict(item) if isinstance(item, Mapping) else list(item) if isinstance(item, tuple) else item
    from deltasim.campaign.spec import parse_spec

    table = {k: v for k, v in base.to_dict().items() if k not in ("name", "condition")}
    data = {"campaign": {"samples": 1, "trajectories": ["T1"], "controllers": ["fopid"]}, "scenario": table, "parameters": nested}
    spec = parse_spec(data, where=f"{ENV_ID}: option randomize")
    varied = {p.key: p.distribution for p in spec.varied if p.distribution is not None}
    return spec.fixed_values, varied


@dataclass(frozen=True)
class Episode:
    """One episode: its index, trajectory, scenario, sensor-noise seed, and the values it drew."""

    index: int
    trajectory: Motion
    scenario: Scenario
    noise_seed: int
    start_waypoint: int
    randomized: dict[str, Any]
    """The drawn value of every randomised parameter (``"payload.mass_kg"``: 3.2, ...)."""


class EpisodeSampler:
    """Draws episode i of root seed s (see the module docstring).

    Parameters
    ----------
    trajectory
        The fixed trajectory, or None for random ones.
    start
        Where episodes of a fixed trajectory start (`EpisodeStart`); a sampled motion has no
        waypoints to start from, so its episodes start at its start.
    scenario
        The base scenario.
    fixed, varied
        `parse_randomize`'s result.
    plant
        The robot (geometry and kinematics) random trajectories are drawn for.
    random_waypoints, random_radius_mm, random_z_mm
        How random trajectories are drawn (`random_trajectory`).
    """

    def __init__(self, trajectory: Motion | None, start: str, scenario: Scenario, fixed: dict[str, Any],
                 varied: dict[str, Distribution], plant: Any, random_waypoints: int, random_radius_mm: float,
                 random_z_mm: tuple[float, float]):
        self.trajectory, self.start, self.scenario = trajectory, str(start), scenario
        self.fixed, self.varied, self.plant = dict(fixed), dict(varied), plant
        self.random = (random_waypoints, random_radius_mm, (float(random_z_mm[0]), float(random_z_mm[1])))
        self._base = sample_scenario(scenario, self.fixed) if self.fixed else scenario

    def with_trajectory(self, trajectory: Motion | None) -> EpisodeSampler:
        """The same draws on another trajectory (None: random ones)."""
        out = EpisodeSampler.__new__(EpisodeSampler)
        out.__dict__.update(self.__dict__)
        out.trajectory = trajectory
        return out

    def draw(self, root: int, index: int) -> Episode:
        sequence = sample_seed_sequence(root, index)
        values = {key: d.draw(stream_uniform(sequence, key)) for key, d in self.varied.items()}
        try:
            scenario = sample_scenario(self._base, values) if values else self._base
        except ConfigError as exc:  # a distribution with an unbounded tail drew a value its effect refuses
            raise ConfigError(f"{ENV_ID}: option randomize: episode {index} drew {values}, which the scenario refuses: {exc}") from None
        start = 0
        spec: Motion
        if self.trajectory is None:
            waypoints, radius, z = self.random
            spec = random_trajectory(stream_generator(sequence, TRAJECTORY_STREAM), self.plant, waypoints, radius, z)
        elif self.start == EpisodeStart.WAYPOINT and isinstance(self.trajectory, TrajectorySpec) and len(self.trajectory.waypoints_m) > 2:
            starts = len(self.trajectory.waypoints_m) - 1  # every waypoint but the last starts a segment
            start = min(int(stream_uniform(sequence, START_STREAM) * starts), starts - 1)
            spec = segment(self.trajectory, start)
        else:
            spec = self.trajectory
        return Episode(index, spec, scenario, stream_run_seed(sequence), start, values)

    def max_delay_steps(self) -> int:
        """The longest actuator delay any episode can have (steps)."""
        delays = [self._base.delay.steps if self._base.delay is not None else 0]
        if "delay.steps" in self.varied:
            delays += [int(v) for v in self.varied["delay.steps"].bounds]
        return max(delays)

    def varies_plant(self) -> bool:
        """True when episodes can have different plants (payload or friction drawn)."""
        return any(key.partition(".")[0] in ("payload", "friction") for key in self.varied)

