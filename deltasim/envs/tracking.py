"""``deltasim/DeltaTracking-v0``: track a trajectory with the delta robot at 1 kHz, under any scenario.

One episode is a run of `deltasim.simulate`'s loop with the agent in the controller's place:
the same plant (`plant_for`: payload, friction), the same reference, sensor effects (noise,
quantisation, velocity source), actuator effects (delay, rate limit, saturation, disturbance),
record and envelope checks, stepped one control step at a time through
`deltasim.simulate.ClosedLoop`. One `step` is one control period (1 ms, one physics step).
`deltasim.envs.vector` steps many of them with one batched physics call.

Episodes are made for learning (``docs/gym.md``): by default a segment of the trajectory from a
waypoint drawn at random (the planner stops at every one), or a random trajectory, cut by the
registered ``max_episode_steps`` (3000 steps, 3 s); each episode drawn from its own
`SeedSequence` (`deltasim.envs.episodes`), its scenario optionally randomised (``randomize``:
the distributions of campaign specs).

Spaces:

* action — three motor torques (N·m, positive lifting the arm), or with ``action="residual"`` a
  torque added to the built-in computed-torque controller's (FOPID or IOPID, eq. 25); by
  default normalised, [-1, 1] scaled to ±``action_limit_nm`` (50 N·m, twice the largest torque
  of the paper's tests, or 10 N·m for a residual); actions outside the box are clipped to it.
* observation — a flat `Box` of `OBSERVATION_SIZE` values (float32 by default) laid out as
  `OBSERVATION_LAYOUT`: the measured joint angles and velocities (what the controller of
  ``deltasim run`` sees, after the scenario's sensor effects), the time, and the reference of
  that step, SI units, within finite bounds (`observation_bounds`). `observation_records` turns
  one into the controller interface's `Sensors` and `Reference`.

Reward of the step from state k to k+1 with torque τ_k: the cost

    c_k = w_q ‖α_{k+1} − α_ref,{k+1}‖² + w_v ‖α̇_{k+1} − α̇_ref,{k+1}‖² + w_τ ‖τ_k‖²

(errors of the true state in degrees and degrees per second, τ in N·m; with w_q = w_v = 1 the
first two terms are eq. (45)'s summand, so that −(mean reward) of a whole episode with w_τ = 0
is eq. (46)'s N_total² to within one sample), capped at ``max_step_cost``; r_k = −c_k.

Termination: the loop's envelope (NaN state, |τ| above `TORQUE_LIMIT_NM`, a loop opened by more
than 1 mm, MuJoCo resetting the physics: the `DivergenceError` of ``deltasim run``, same words),
a non-finite action, and (``terminate_at_stop``) a joint reaching its mechanical stop. The
terminating step's reward also loses ``termination_penalty``, by default ``max_step_cost`` ×
`PENALTY_HORIZON_STEPS`: bounded, and above what any discounted future (γ ≤ 0.99) of capped
costs can add up to, so that failing never pays. Truncated after the trajectory's last sample
(and by ``max_episode_steps``); the env's own end carries the paper's indexes of the episode.

References
----------
Angel & Viola (2018), eq. (25) (computed torque), (45)-(46) (tracking norms), Section 5 (scenarios).
"""

from __future__ import annotations

import math
import os
from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium
import mujoco
import numpy as np
from gymnasium import spaces

from deltasim.control.gains import load_gains
from deltasim.control.interface import Reference, Sensors
from deltasim.dynamics import load_parameters
from deltasim.envs.episodes import (
    DEFAULT_RANDOM_RADIUS_MM,
    DEFAULT_RANDOM_WAYPOINTS,
    DEFAULT_RANDOM_Z_MM,
    RANDOM_TRAJECTORY,
    STOP_MARGIN_DEG,
    Episode,
    EpisodeSampler,
    EpisodeStart,
    parse_randomize,
    random_trajectory,
)
from deltasim.errors import ConfigError, DeltaSimError, DivergenceError
from deltasim.geometry import PAPER_GEOMETRY, DeltaGeometry
from deltasim.motion import check_motion, resolve_motion
from deltasim.names import Condition, Controller, DerivativeInput, GainsPreset, NameEnum, ParametersPreset, TrajectoryName
from deltasim.plant import DeltaPlant, PlantVariant, plant_variant, variant_model
from deltasim.runconfig import CONTROL_PERIOD_S, RunConfig
from deltasim.scenarios import Scenario, compose, load_scenario
from deltasim.simulate import LOOP_CLOSURE_LIMIT_M, TORQUE_LIMIT_NM, ClosedLoop, build_controller
from deltasim.trajectory import MAX_DURATION_S, JointReference, Motion, joint_reference

__all__ = ["DEFAULT_MAX_EPISODE_STEPS", "ENV_ID", "OBSERVATION_LAYOUT", "OBSERVATION_SIZE", "STOP_MARGIN_DEG", "ActionMode",
           "DeltaTrackingEnv", "TrackingOptions", "observation_bounds", "observation_records", "parse_options", "random_trajectory"]

ENV_ID = "deltasim/DeltaTracking-v0"

OBSERVATION_LAYOUT: dict[str, slice] = {
    "alpha_measured_rad": slice(0, 3),
    "alpha_dot_measured_rad_s": slice(3, 6),
    "t_s": slice(6, 7),
    "reference_alpha_rad": slice(7, 10),
    "reference_alpha_dot_rad_s": slice(10, 13),
    "reference_alpha_ddot_rad_s2": slice(13, 16),
    "reference_position_m": slice(16, 19),
    "reference_velocity_m_s": slice(19, 22),
    "reference_acceleration_m_s2": slice(22, 25),
}
"""Where each quantity sits in an observation (joint order α1, α2, α3; positions in the base frame Σ)."""
OBSERVATION_SIZE = 25

DEFAULT_MAX_EPISODE_STEPS = 3000
"""The registered ``max_episode_steps``: 3 s episodes (T1's segments last 1.6-4.2 s, a random
trajectory of 3 waypoints 3.5-9 s)."""
DEFAULT_TORQUE_LIMIT_NM = 50.0
"""Action bound in ``torque`` mode: twice the largest commanded torque of the paper's 24 runs (23.6 N·m, payload)."""
DEFAULT_RESIDUAL_LIMIT_NM = 10.0
"""Action bound in ``residual`` mode: a correction on top of computed torque."""
PENALTY_HORIZON_STEPS = 100
"""The default termination penalty is `max_step_cost` times this: more than the discounted sum
γ/(1 − γ)·max_step_cost of every capped cost an agent could still incur, for any γ ≤ 0.99."""
ANGLE_MARGIN_DEG = 10.0
"""Observed joint angles are bounded by the shoulders' stops widened by this (the joint limit is
soft, and noise adds to the measurement)."""
MAX_JOINT_SPEED_RAD_S = 100.0
"""Bound of the observed joint speeds (the measurement saturates there): 100x the fastest of T1-T3, and 20
 standard deviations of a velocity differentiated from angles with 0.2° Gaussian noise (`worn_drive.json`)."""
MAX_JOINT_ACCELERATION_RAD_S2 = 1000.0
MAX_PLATFORM_SPEED_M_S = 10.0
MAX_PLATFORM_ACCELERATION_M_S2 = 1000.0
"""Bounds of the reference's derivatives (a trajectory beyond them is refused at reset)."""
MAX_RENDER_SIDE_PX = 4096
REFERENCE_CACHE = 32
"""Joint references kept per environment (one per segment start of a fixed trajectory)."""

SCREEN_TORQUE_NM2 = (0.5 * TORQUE_LIMIT_NM) ** 2
SCREEN_CLOSURE_M2 = (0.5 * LOOP_CLOSURE_LIMIT_M) ** 2
"""A step's torque and loop rows below these (half their limits; the sum over loops bounds each
loop's square) are inside the envelope: the loop's own check runs only past them."""
_DEG2_PER_RAD2 = (180.0 / math.pi) ** 2
_RESET_OPTIONS = ("trajectory",)



def _brief(value: Any) -> str:
    """`value` for a one-line message: its repr cut to 60 characters."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."

class ActionMode(NameEnum):
    """What an action is."""

    TORQUE = "torque"
    """The motor torques themselves."""
    RESIDUAL = "residual"
    """A torque added to the built-in computed-torque controller's."""


class ObservationType(NameEnum):
    """The dtype of observations and actions."""

    FLOAT32 = "float32"
    """What RL libraries take (the measurement rounded by about 1e-8 rad)."""
    FLOAT64 = "float64"
    """The exact floats the loop's controller sees (a controller through the actions gives ``deltasim run``'s run to the bit)."""


def observation_records(observation: np.ndarray) -> tuple[Sensors, Reference]:
    """The controller interface's `Sensors` and `Reference` records of one observation.

    With them any `deltasim.control.Controller` computes an action: ``controller.torque(
    *observation_records(obs))`` (the reference positions become mm, as `Reference` has them).
    """
    o = np.asarray(observation, dtype=float)
    if o.shape != (OBSERVATION_SIZE,):
        raise ConfigError(f"an observation of {ENV_ID} has {OBSERVATION_SIZE} values, got shape {o.shape}")
    L = OBSERVATION_LAYOUT

    def part(name: str, scale: float | None = None) -> np.ndarray:
        value = o[L[name]] * scale if scale is not None else o[L[name]].copy()
        value.setflags(write=False)
        return value

    t = float(o[L["t_s"]][0])
    sensors = Sensors(t, part("alpha_measured_rad"), part("alpha_dot_measured_rad_s"))
    reference = Reference(t, part("reference_position_m", 1e3), part("reference_velocity_m_s", 1e3),
                          part("reference_acceleration_m_s2", 1e3), part("reference_alpha_rad"),
                          part("reference_alpha_dot_rad_s"), part("reference_alpha_ddot_rad_s2"))
    return sensors, reference


def observation_bounds(geometry: DeltaGeometry = PAPER_GEOMETRY) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) of an observation, (25,) each, in `OBSERVATION_LAYOUT`'s order and units.

    Angles (measured and reference): the shoulders' stops ± `ANGLE_MARGIN_DEG`; time: up to the
    longest trajectory deltasim simulates; positions: the robot's reach (arm + forearm + base
    radius) about the base's centre; joint speeds, accelerations and the platform's: the
    ``MAX_*`` constants. An observation outside is clipped to them (a sensor's range).
    """
    low_deg, high_deg = geometry.shoulder_range_deg
    angle = (math.radians(low_deg - ANGLE_MARGIN_DEG), math.radians(high_deg + ANGLE_MARGIN_DEG))
    reach = geometry.arm_length_m + geometry.forearm_length_m + geometry.base_radius_m
    rows = {
        "alpha_measured_rad": angle, "alpha_dot_measured_rad_s": (-MAX_JOINT_SPEED_RAD_S, MAX_JOINT_SPEED_RAD_S),
        "t_s": (0.0, MAX_DURATION_S), "reference_alpha_rad": angle,
        "reference_alpha_dot_rad_s": (-MAX_JOINT_SPEED_RAD_S, MAX_JOINT_SPEED_RAD_S),
        "reference_alpha_ddot_rad_s2": (-MAX_JOINT_ACCELERATION_RAD_S2, MAX_JOINT_ACCELERATION_RAD_S2),
        "reference_position_m": (-reach, reach), "reference_velocity_m_s": (-MAX_PLATFORM_SPEED_M_S, MAX_PLATFORM_SPEED_M_S),
        "reference_acceleration_m_s2": (-MAX_PLATFORM_ACCELERATION_M_S2, MAX_PLATFORM_ACCELERATION_M_S2),
    }
    low, high = np.empty(OBSERVATION_SIZE), np.empty(OBSERVATION_SIZE)
    for name, where in OBSERVATION_LAYOUT.items():
        low[where], high[where] = rows[name]
    return low, high


# -- option checks --------------------------------------------------------------------------------
def _fail(option: str, what: str) -> ConfigError:
    return ConfigError(f"{ENV_ID}: option {option}: {what}")


def _number(option: str, value: Any, *, positive: bool = False, minimum: float = 0.0) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not math.isfinite(value):
        raise _fail(option, f"must be a finite number, got {value!r}")
    if positive and not value > 0:
        raise _fail(option, f"must be > 0, got {value!r}")
    if value < minimum:
        raise _fail(option, f"must be >= {minimum:g}, got {value!r}")
    return float(value)


def _integer(option: str, value: Any, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not low <= value <= high:
        raise _fail(option, f"must be a whole number in [{low}, {high}], got {value!r}")
    return int(value)


def _resolve_scenario(value: Any) -> Scenario:
    if isinstance(value, Scenario):
        return value
    if not isinstance(value, (str, Path)) or not str(value):
        raise _fail("scenario", f"must be presets joined with '+' (e.g. 'payload+noise'), a Scenario or a scenario file, got {value!r}")
    text = str(value)
    try:
        if isinstance(value, Path) or text.lower().endswith(".json") or os.sep in text or Path(text).is_file():
            return load_scenario(text)
        return compose(text)
    except DeltaSimError as exc:
        raise _fail("scenario", str(exc)) from None


@dataclass(frozen=True)
class TrackingOptions:
    """The checked options of a `DeltaTrackingEnv` (and of every env of a vector one)."""

    trajectory: Motion | None
    """None: random trajectories."""
    scenario: Scenario
    action_mode: ActionMode
    action_limit_nm: float
    normalize_action: bool
    dtype: type
    controller: str
    gains: str
    parameters: str
    fopid_derivative: str
    weights_rad: tuple[float, float, float]
    """(w_q, w_v) per rad², per (rad/s)², and w_τ per (N·m)²."""
    max_step_cost: float
    termination_penalty: float
    terminate_at_stop: bool
    episode_start: str
    frame_skip: int
    """Control periods per `step`, the action held (Gymnasium's MuJoCo environments' frame_skip)."""
    random: tuple[int, float, tuple[float, float]]
    fixed: dict[str, Any] = field(default_factory=dict)
    varied: dict[str, Any] = field(default_factory=dict)
    kwargs: dict[str, Any] = field(default_factory=dict)
    """The options as given (what rebuilds an environment when it is unpickled)."""


_OPTION_DEFAULTS: dict[str, Any] = dict(
    trajectory=TrajectoryName.T1.value, scenario=Condition.NOMINAL.value, action=ActionMode.TORQUE.value, action_limit_nm=None,
    normalize_action=True, dtype=ObservationType.FLOAT32.value, controller=Controller.FOPID.value, gains=GainsPreset.PAPER.value,
    parameters=ParametersPreset.AUTHORS.value, fopid_derivative=DerivativeInput.RATE.value, joint_weight=1.0, velocity_weight=1.0,
    torque_weight=1e-3, max_step_cost=100.0, termination_penalty=None, terminate_at_stop=True, episode_start=EpisodeStart.WAYPOINT.value,
    frame_skip=1,
    randomize=None, random_waypoints=DEFAULT_RANDOM_WAYPOINTS, random_radius_mm=DEFAULT_RANDOM_RADIUS_MM, random_z_mm=DEFAULT_RANDOM_Z_MM,
)
"""Every option of the environment but rendering, with its default (``docs/gym.md`` has the table)."""


def parse_options(kinematics: Any, **options: Any) -> TrackingOptions:
    """Check the environment's options (`_OPTION_DEFAULTS` for the rest); a one-line `ConfigError` naming the bad one."""
    unknown = sorted(set(options) - set(_OPTION_DEFAULTS))
    if unknown:
        valid = [*_OPTION_DEFAULTS, "render_mode", "render_width", "render_height"]
        raise ConfigError(f"{ENV_ID}: unknown option(s) {', '.join(unknown)}; valid: {', '.join(valid)}")
    o = {**_OPTION_DEFAULTS, **options}
    if not ActionMode.has(o["action"]):
        raise _fail("action", f"unknown mode {o['action']!r}; valid: {ActionMode.listing()}")
    action_mode = ActionMode(o["action"])
    if not Controller.has(o["controller"]):
        raise _fail("controller", f"unknown controller {o['controller']!r}; valid: {Controller.listing()} (the residual's computed torque)")
    if not DerivativeInput.has(o["fopid_derivative"]):
        raise _fail("fopid_derivative", f"unknown input {o['fopid_derivative']!r}; valid: {DerivativeInput.listing()}")
    if not ObservationType.has(o["dtype"]):
        raise _fail("dtype", f"unknown dtype {o['dtype']!r}; valid: {ObservationType.listing()}")
    if not EpisodeStart.has(o["episode_start"]):
        raise _fail("episode_start", f"unknown start {o['episode_start']!r}; valid: {EpisodeStart.listing()}")
    for flag in ("terminate_at_stop", "normalize_action"):
        if not isinstance(o[flag], bool):
            raise _fail(flag, f"must be True or False, got {o[flag]!r}")
    default_limit = DEFAULT_RESIDUAL_LIMIT_NM if action_mode == ActionMode.RESIDUAL else DEFAULT_TORQUE_LIMIT_NM
    limit = default_limit if o["action_limit_nm"] is None else _number("action_limit_nm", o["action_limit_nm"], positive=True)
    if limit > TORQUE_LIMIT_NM:
        raise _fail("action_limit_nm", f"{limit:g} N·m is above the runaway-torque limit of {TORQUE_LIMIT_NM:g} N·m")
    weights = (_number("joint_weight", o["joint_weight"]) * _DEG2_PER_RAD2, _number("velocity_weight", o["velocity_weight"]) * _DEG2_PER_RAD2,
               _number("torque_weight", o["torque_weight"]))
    max_step_cost = _number("max_step_cost", o["max_step_cost"], positive=True)
    penalty = max_step_cost * PENALTY_HORIZON_STEPS if o["termination_penalty"] is None else _number("termination_penalty", o["termination_penalty"])
    waypoints = _integer("random_waypoints", o["random_waypoints"], 1, 100)
    radius = _number("random_radius_mm", o["random_radius_mm"], positive=True)
    try:
        low_z, high_z = (_number("random_z_mm", z, positive=True) for z in o["random_z_mm"])
    except (TypeError, ValueError):
        raise _fail("random_z_mm", f"must be two heights (low, high) in mm, got {o['random_z_mm']!r}") from None
    if not low_z < high_z:
        raise _fail("random_z_mm", f"must be (low, high) with low < high, got {o['random_z_mm']!r}")
    scenario = _resolve_scenario(o["scenario"])
    if action_mode == ActionMode.RESIDUAL:  # fail now, not at the first reset
        try:
            load_gains(o["controller"], o["gains"])
            load_parameters(o["parameters"])
        except DeltaSimError as exc:
            raise _fail("gains" if "gain" in str(exc) else "parameters", str(exc)) from None
    fixed, varied = parse_randomize(o["randomize"], scenario)
    return TrackingOptions(
        trajectory=check_trajectory(o["trajectory"], kinematics), scenario=scenario, action_mode=action_mode, action_limit_nm=limit,
        normalize_action=o["normalize_action"], dtype=np.dtype(o["dtype"]).type, controller=str(o["controller"]), gains=o["gains"],
        parameters=o["parameters"], fopid_derivative=str(o["fopid_derivative"]), weights_rad=weights, max_step_cost=max_step_cost,
        termination_penalty=penalty, terminate_at_stop=o["terminate_at_stop"], episode_start=str(o["episode_start"]),
        frame_skip=_integer("frame_skip", o["frame_skip"], 1, 1000),
        random=(waypoints, radius, (low_z, high_z)), fixed=fixed, varied=varied, kwargs=dict(options),
    )


def check_trajectory(value: Any, kinematics: Any) -> Motion | None:
    """The trajectory option as a motion (None for random ones), checked against the robot (`deltasim.motion.check_motion`)."""
    if isinstance(value, str) and value.lower() == RANDOM_TRAJECTORY:
        return None
    try:
        if isinstance(value, Motion) and not isinstance(value, str | Path):
            check_motion(value, kinematics)
            return value
        if isinstance(value, (str, Path)) and str(value):
            return resolve_motion(value, kinematics)
    except DeltaSimError as exc:
        raise _fail("trajectory", str(exc)) from None
    raise _fail("trajectory", f"must be T1, T2, T3, a trajectory file, a TrajectorySpec, a SampledTrajectory or {RANDOM_TRAJECTORY!r}, got {value!r}")


def _has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def check_render(render_mode: Any, width: Any, height: Any, modes: list[str]) -> None:
    """The rendering options, and a display for ``human`` (the MuJoCo viewer's window)."""
    if render_mode is not None and render_mode not in modes:
        raise _fail("render_mode", f"unknown mode {render_mode!r}; valid: None, {', '.join(modes)}")
    for option, side in (("render_width", width), ("render_height", height)):
        if _integer(option, side, 16, MAX_RENDER_SIDE_PX) % 2:
            raise _fail(option, f"must be even (a video's frame), got {side}")
    if render_mode == "human" and not _has_display():
        raise _fail("render_mode", "'human' opens the MuJoCo viewer's window, and there is no display (DISPLAY and WAYLAND_DISPLAY "
                                   "are unset); use render_mode='rgb_array' (offscreen, MUJOCO_GL=egl or osmesa)")


def reference_rows(reference: JointReference, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """The reference part of every observation, (n + 1, 19) in `OBSERVATION_LAYOUT`'s order from
    ``t_s`` on (the last row: the final pose held, one period after the last sample).

    Raises
    ------
    ConfigError
        If the reference leaves the observation's bounds (a trajectory faster than they allow).
    """
    r, n = reference, len(reference)
    rows = np.column_stack((r.t_s, r.alpha_rad, r.alpha_dot_rad_s, r.alpha_ddot_rad_s2, r.position_m, r.velocity_m_s, r.acceleration_m_s2))
    rows = np.vstack((rows, rows[-1]))
    rows[n, 0] = n * r.dt_s
    outside = (rows < low[6:]) | (rows > high[6:])
    if outside.any():
        column = int(np.argmax(outside.any(axis=0))) + 6
        name = next(k for k, where in OBSERVATION_LAYOUT.items() if where.start <= column < where.stop)
        raise _fail("trajectory", f"{reference.name}: {name} leaves the observation's bounds "
                                  f"[{low[column]:g}, {high[column]:g}] (docs/gym.md); slow the trajectory down")
    rows.setflags(write=False)
    return rows


class PlantCache:
    """The plant of each episode's scenario: the robot's own (compiled once), or a variant of it
    (payload, friction) made from the compiled models without compiling (`variant_model`)."""

    def __init__(self, geometry: DeltaGeometry = PAPER_GEOMETRY, textures: bool = True):
        self.geometry, self.textures = geometry, textures
        self.base = DeltaPlant(geometry, textures=textures)
        self._template: DeltaPlant | None = None
        self._last: tuple[PlantVariant, DeltaPlant] = (PlantVariant(), self.base)

    def plant(self, variant: PlantVariant) -> DeltaPlant:
        if variant == self._last[0]:
            return self._last[1]
        if variant == PlantVariant():
            plant = self.base
        else:
            if variant.payload_kg > 0 and self._template is None:
                self._template = DeltaPlant(self.geometry, payload_kg=1.0, textures=self.textures)
            plant = DeltaPlant(self.geometry, textures=self.textures, model=variant_model(self.base, variant, self._template),
                               **asdict(variant))
        self._last = (variant, plant)
        return plant


class DeltaTrackingEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """The delta robot tracking a trajectory, one control step (1 ms) per `step`.

    Parameters (all keyword; ``gymnasium.make(ENV_ID, **options)``; ``docs/gym.md`` has the table)
    ----------
    trajectory
        ``"T1"``, ``"T2"``, ``"T3"``, a trajectory file (waypoint JSON, or a sampled CSV, JSON or
        NPZ: `deltasim.motion.resolve_motion`), a `TrajectorySpec` or `deltasim.sampled.SampledTrajectory`,
        or ``"random"``: new waypoints at every reset (`random_trajectory`).
        ``reset(options={"trajectory": ...})`` changes it from that episode on.
    episode_start
        ``"waypoint"`` (default): an episode of a fixed trajectory starts at rest at a waypoint
        drawn at random and runs the trajectory from there; ``"start"``: at its start, as
        ``deltasim run`` runs it (a sampled motion always starts at its start). The length is the spec's ``max_episode_steps`` (3000, 3 s) or
        the trajectory's end, whichever comes first.
    scenario
        Presets joined with ``+`` (``"payload+noise"``), a `Scenario`, or a scenario file: every
        effect of ``docs/scenarios.md`` applies, exactly as in ``deltasim run``.
    randomize
        Effect parameters drawn per episode, as a campaign spec's ``[parameters]`` with keys
        ``effect.parameter``: ``{"payload.mass_kg": {"uniform": [0, 5]}, "delay.steps": {"choice": [0, 1]}}``.
    action
        ``"torque"`` (the motor torques) or ``"residual"`` (added to the built-in computed torque
        with `controller`, `gains`, `parameters`, `fopid_derivative`, as ``deltasim run --ctrl``
        would run it, model mismatch included).
    action_limit_nm, normalize_action
        Bound of the action, ±N·m on each motor (default 50 for torques, 10 for a residual); with
        `normalize_action` (default) the action box is [-1, 1], scaled to it.
    dtype
        ``"float32"`` (default) or ``"float64"`` spaces.
    joint_weight, velocity_weight, torque_weight
        Weights of the step cost (per deg², per (deg/s)², per (N·m)²; defaults 1, 1, 1e-3).
    max_step_cost
        Cap of one step's cost (default 100).
    termination_penalty
        Subtracted from the reward of a terminating step (default `max_step_cost` × `PENALTY_HORIZON_STEPS`).
    terminate_at_stop
        End the episode when a joint reaches its mechanical stop (default True).
    frame_skip
        Control periods per `step` (default 1): the action held, the rewards summed.
    random_waypoints, random_radius_mm, random_z_mm
        How ``"random"`` trajectories are drawn (3 waypoints after home, within 200 mm of the
        axis, z from 380 to 500 mm).
    render_mode
        None, ``"rgb_array"`` (MuJoCo's offscreen renderer, with the OpenGL of ``MUJOCO_GL``: egl
        or osmesa) or ``"human"`` (the MuJoCo viewer; needs a display).
    render_width, render_height
        Frame size in pixels (even, 16 to 4096; default 480 × 480).

    Raises
    ------
    ConfigError
        For any option that is unknown or out of range, in one line naming it.
    """

    @property
    def metadata(self) -> dict[str, Any]:  # type: ignore[override]
        """Render modes: ``rgb_array``, and ``human`` where there is a display (so that Gymnasium's
        checker, which tries every mode, passes headless); one frame per step is real time (1000 fps).

        A property, so that ``gym.make(render_mode="human")`` reaches the environment, which says
        in one line why it cannot open a window, instead of Gymnasium wrapping it in pygame's."""
        return {"render_modes": ["rgb_array", "human"] if _has_display() else ["rgb_array"], "render_fps": int(round(1.0 / CONTROL_PERIOD_S))}

    def __init__(self, *, render_mode: str | None = None, render_width: int = 480, render_height: int = 480, **options: Any):
        check_render(render_mode, render_width, render_height, ["rgb_array", "human"])
        self._plants = PlantCache(PAPER_GEOMETRY)
        self.plant = self._plants.base
        self.options = o = parse_options(self.plant.kinematics, **options)
        self._render_args = dict(render_mode=render_mode, render_width=render_width, render_height=render_height)
        try:
            self.plant = self._plants.plant(plant_variant(o.scenario))
        except DeltaSimError as exc:
            raise _fail("scenario", str(exc)) from None
        self.action_mode, self.scenario, self.max_step_cost = o.action_mode, o.scenario, o.max_step_cost
        self.termination_penalty, self.terminate_at_stop = o.termination_penalty, o.terminate_at_stop
        self.controller, self.gains, self.parameters, self.fopid_derivative = o.controller, o.gains, o.parameters, o.fopid_derivative
        self.sampler = EpisodeSampler(o.trajectory, o.episode_start, o.scenario, o.fixed, o.varied, self.plant, *o.random)

        self.render_mode = render_mode
        self._render_size = (int(render_width), int(render_height))
        box = 1.0 if o.normalize_action else o.action_limit_nm
        self.action_space = spaces.Box(-box, box, shape=(3,), dtype=o.dtype)
        self._obs_low, self._obs_high = observation_bounds(self.plant.geometry)
        # Step observations are assembled in one buffer of the space's dtype and copied out; the
        # measured part is clipped there, after conversion, against the converted bounds (the same
        # numbers: rounding to float32 keeps the order).
        self._obs_low_measured: np.ndarray = self._obs_low[:6].astype(o.dtype)
        self._obs_high_measured: np.ndarray = self._obs_high[:6].astype(o.dtype)
        self._observation_buffer: np.ndarray = np.empty(self._obs_low.size, dtype=o.dtype)
        self._measurement = self._observation_buffer[:6]
        self.observation_space = spaces.Box(self._obs_low.astype(o.dtype), self._obs_high.astype(o.dtype), dtype=o.dtype)
        self._dtype = o.dtype
        self._frame_skip = o.frame_skip
        if self._frame_skip == 1:  # one control period per step: no frame loop between the caller and it
            self.step = self._control_step  # type: ignore[method-assign]
        self._weights = tuple(map(float, o.weights_rad))
        self._finite = True
        self._low, self._high = -np.full(3, box), np.full(3, box)
        self._limit_nm_squared = o.action_limit_nm**2
        self._scale = o.action_limit_nm if o.normalize_action else None
        self._references: OrderedDict[Motion, tuple[JointReference, np.ndarray]] = OrderedDict()
        self._renderer: Any = None
        self._viewer: Any = None
        self._renderer_model: mujoco.MjModel | None = None
        self._reference_world: np.ndarray | None = None
        self._done = True
        self._root: int | None = None
        self._episode_index = -1
        self.episode: Episode | None = None
        """The episode: its trajectory, scenario, noise seed and drawn values."""
        self.config: RunConfig | None = None
        """The episode as a `RunConfig`: ``simulate(env.config)`` runs its built-in controller on the same episode."""
        self.loop: ClosedLoop | None = None
        """The episode's loop: its record (``loop.record``) and indexes (``loop.indexes()``)."""

    # -- copies: the options and the seeding, not the models ----------------------------------------
    def __getstate__(self) -> dict[str, Any]:
        """What a copy or pickle keeps: the options and where the episodes' seeding stands (the
        models are rebuilt; an episode in progress is not carried: reset the copy)."""
        return {"options": self.options.kwargs, "render": self._render_args, "root": self._root, "episode": self._episode_index,
                "np_random": self.np_random.bit_generator.state if self._np_random is not None else None}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(**state["render"], **state["options"])  # type: ignore[misc]
        self._root, self._episode_index = state["root"], state["episode"]
        if state["np_random"] is not None:
            self.np_random.bit_generator.state = state["np_random"]

    # -- episodes ---------------------------------------------------------------------------------
    def _reference(self, spec: Motion) -> tuple[JointReference, np.ndarray]:
        """The joint reference of `spec` and the reference part of every observation (`reference_rows`)."""
        cached = self._references.get(spec)
        if cached is not None:
            self._references.move_to_end(spec)
            return cached
        reference = joint_reference(spec, self.plant.kinematics, dt_s=CONTROL_PERIOD_S)
        cached = (reference, reference_rows(reference, self._obs_low, self._obs_high))
        self._references[spec] = cached
        if len(self._references) > REFERENCE_CACHE:
            self._references.popitem(last=False)
        return cached

    def next_episode(self, seed: int | None) -> tuple[int, int]:
        """(root seed, index) of the episode a reset starts: episode 0 of `seed`, else the next one
        (of a root drawn from `np_random` the first time)."""
        if seed is not None:
            self._root, self._episode_index = int(seed), 0
        elif self._root is None:
            self._root, self._episode_index = int(self.np_random.integers(2**63)), 0
        else:
            self._episode_index += 1
        return self._root, self._episode_index

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode: the robot at rest at its start, the controller's filters cleared.

        ``reset(seed=s)`` starts episode 0 of seed s; later resets without a seed the next
        episodes (`deltasim.envs.episodes`). ``options``: ``{"trajectory": ...}``.
        """
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - set(_RESET_OPTIONS))
        if unknown:
            raise ConfigError(f"{ENV_ID}: unknown reset option(s) {', '.join(map(str, unknown))}; valid: {', '.join(_RESET_OPTIONS)}")
        if "trajectory" in options:
            self.sampler = self.sampler.with_trajectory(check_trajectory(options["trajectory"], self.plant.kinematics))
        root, index = self.next_episode(seed)
        self.episode = episode = self.sampler.draw(root, index)
        spec = episode.trajectory
        try:
            self.plant = plant = self._plants.plant(plant_variant(episode.scenario))
        except DeltaSimError as exc:
            raise _fail("randomize", str(exc)) from None
        self.config = RunConfig(trajectory=spec, controller=self.controller, gains_source=self.gains, parameters_source=self.parameters,
                                scenario=episode.scenario, seed=episode.noise_seed, fopid_derivative=self.fopid_derivative)
        reference, self._obs_reference = self._reference(spec)
        self._obs_reference_typed: np.ndarray = self._obs_reference.astype(self._dtype)
        plant.reset(reference.position_m[0])
        self._ctc = None
        if self.action_mode == ActionMode.RESIDUAL:
            self._ctc = build_controller(self.config, plant, reference, None)[0].torque_at
        try:
            self.loop = loop = ClosedLoop(self.config, plant, reference)
        except DeltaSimError as exc:  # a delay longer than this trajectory
            raise _fail("scenario", str(exc)) from None
        self._sense, self._act = loop.sensors.sense, loop.actuators.act
        self._recorder = loop.recorder
        self._record_step, self._step_failed = loop.recorder.record_step, loop.recorder.step_failed
        self._ref_alpha, self._ref_alpha_dot = reference.alpha_rad, reference.alpha_dot_rad_s
        self._alpha_v, self._alpha_dot_v = plant.alpha_view, plant.alpha_dot_view
        self._loop_violation = loop.recorder.loop_violation
        self._n, self._k, self._done = len(reference), 0, False
        self._reference_world = None
        self._measured, self._measured_dot = self._sense(0)
        self._observation = self._observe(np.concatenate((self._measured, self._measured_dot, self._obs_reference[0])))
        info = {"step": 0, "episode": index, "trajectory": spec.name, "steps": self._n, "noise_seed": episode.noise_seed}
        if episode.randomized:
            info["randomized"] = dict(episode.randomized)
        return self._observation.copy(), info

    def _observe_step(self, measured: np.ndarray, measured_dot: np.ndarray, k: int, finite: bool) -> np.ndarray:
        """`_observe` of step k's observation: the reference part is within the bounds and in the
        observation's dtype already (`reference_rows`, `_obs_reference_typed`), so only the
        measurement is converted and clipped."""
        buffer, head = self._observation_buffer, self._measurement
        buffer[:3] = measured
        buffer[3:6] = measured_dot
        np.minimum(np.maximum(head, self._obs_low_measured, out=head), self._obs_high_measured, out=head)
        buffer[6:] = self._obs_reference_typed[k]
        observation = buffer.copy()
        self._finite = finite
        if not finite:
            np.nan_to_num(observation, copy=False, nan=0.0)
        return observation

    def _observe(self, observation: np.ndarray, finite: bool | None = None) -> np.ndarray:
        """The observation as the space has it: within its bounds, finite, in its dtype. Notes
        whether it was finite (`finite`, if known; a state that is not is the next step's end)."""
        self._finite = math.isfinite(observation @ observation) if finite is None else finite
        np.minimum(np.maximum(observation, self._obs_low, out=observation), self._obs_high, out=observation)  # np.clip, without its wrappers
        if not self._finite:  # a diverging state (the step that says so follows)
            np.nan_to_num(observation, copy=False, nan=0.0)
        return observation.astype(self._dtype)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Apply `action` for `frame_skip` control periods (1 ms each); returns (observation, reward
        summed over them, terminated, truncated, info)."""
        if self._frame_skip == 1:
            return self._control_step(action)
        total = 0.0
        for _ in range(self._frame_skip):
            observation, reward, terminated, truncated, info = self._control_step(action)
            total += float(reward)
            if terminated or truncated:
                break
        return observation, total, terminated, truncated, info

    def _control_step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """One control period under `action`."""
        if self._done:
            raise gymnasium.error.ResetNeeded(f"{ENV_ID}: the episode has ended (or not begun): call reset()")
        k = self._k
        try:
            a = np.asarray(action, dtype=float) if self._scale is None else np.multiply(action, self._scale, dtype=float)  # N·m
        except (TypeError, ValueError):  # text, None, a dict ... (numpy's casting errors are TypeErrors)
            raise ConfigError(f"{ENV_ID}: an action is three numbers, got {_brief(action)}") from None
        if a.shape != (3,):
            raise ConfigError(f"{ENV_ID}: an action is three torques (N·m), got shape {a.shape}")
        if not a.dot(a) <= self._limit_nm_squared:  # perhaps outside the box (no component can be inside this), or not finite
            u = np.asarray(action, dtype=float)  # in the action's units
            if not np.isfinite(u).all():  # before clipping, which would make an infinite torque the limit
                return self._end_without_step(k, f"action {np.array2string(u, precision=4)} is not finite at step {k} "
                                                 f"(t = {k * CONTROL_PERIOD_S:.3f} s)")
            u = np.minimum(np.maximum(u, self._low), self._high)
            a = u if self._scale is None else u * self._scale
        measured, measured_dot = self._measured, self._measured_dot
        if self._ctc is None:
            torque = a
        else:
            torque = self._ctc(k, measured, measured_dot)
            torque += a
        self._act(k, torque)
        torque2 = float(torque.dot(torque))  # ndarray.dot: half the cost of @ on 3 numbers; floats: faster arithmetic than numpy scalars
        reason = None
        try:
            moved = self._record_step(k, measured, measured_dot)
            # The loop's check of this step (`step_failed`) behind a screen of what is at hand: the
            # torque, whether the state k seen was finite, MuJoCo's clock (a reset restarts it) and
            # the loops' rows (while no joint is at a stop), each against half its limit.
            violation = self._loop_violation[k]
            if not (torque2 <= SCREEN_TORQUE_NM2 and self._finite and not moved and violation.dot(violation) <= SCREEN_CLOSURE_M2
                    and abs(self.plant.time_s - (k + 1) * CONTROL_PERIOD_S) < 0.5 * CONTROL_PERIOD_S) and self._step_failed(k):
                self._recorder.finish_block(k + 1)  # raises the DivergenceError that says why
        except DivergenceError as exc:
            reason = str(exc)
        if self.terminate_at_stop and self._recorder.stops and reason is None:
            joint, t = next(iter(self._recorder.stops.items()))
            reason = f"{joint} reached its mechanical stop at t = {t:.3f} s"
        k += 1
        self._k = k
        if reason is not None or k == self._n:
            return self._last_step(k, torque, reason)
        e, e_dot = self._alpha_v - self._ref_alpha[k], self._alpha_dot_v - self._ref_alpha_dot[k]  # of the true state k
        ee, ed = float(e.dot(e)), float(e_dot.dot(e_dot))
        measured, measured_dot = self._measured, self._measured_dot = self._sense(k)
        # A finite true state measures finite (noise, encoder, differences of finite numbers).
        self._observation = observation = self._observe_step(measured, measured_dot, k, math.isfinite(ee + ed))
        wq, wv, wt = self._weights
        cost = wq * ee + wv * ed + wt * torque2
        return observation, -cost if cost <= self.max_step_cost else -self.max_step_cost, False, False, {"step": k}

    @np.errstate(over="ignore", invalid="ignore")  # a diverging state's inf/NaN are why the episode ends
    def _last_step(self, k: int, torque: np.ndarray, reason: str | None) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """The step that ends the episode (`reason` None: the trajectory's end), as `step` returns it."""
        n = self._n
        alpha, alpha_dot = self._alpha_v, self._alpha_dot_v
        j = min(k, n - 1)  # past the last sample the reference holds its final pose
        e, e_dot = alpha - self._ref_alpha[j], alpha_dot - self._ref_alpha_dot[j]
        wq, wv, wt = self.options.weights_rad
        cost = wq * (e @ e) + wv * (e_dot @ e_dot) + wt * (torque @ torque)
        reward = -float(cost) if cost <= self.max_step_cost else -self.max_step_cost
        if k < n:
            self._measured, self._measured_dot = self._sense(k)
            observation = np.concatenate((self._measured, self._measured_dot, self._obs_reference[k]))
        else:  # no measurement exists past the run's grid: the last observation holds the true state
            observation = np.concatenate((alpha, alpha_dot, self._obs_reference[n]))
        info: dict[str, Any] = {"step": k}
        if reason is not None:
            reward -= self.termination_penalty
        self._end(k, info, reason)
        self._observation = observation = self._observe(observation)
        return observation, reward, reason is not None, reason is None, info

    def _end(self, steps: int, info: dict[str, Any], reason: str | None) -> None:
        """Close the episode after `steps` steps: the record converted, the indexes and the reason in `info`."""
        self._done = True
        try:
            self._recorder.finish_block(steps)
        except DivergenceError:  # already reported; the record stops at the failure
            pass
        if reason is not None:
            info["termination"] = reason
        info["indexes"] = self.loop.indexes() if self.loop is not None and self._recorder.steps else {}
        info["mechanical_stops"] = dict(self._recorder.stops)

    def _end_without_step(self, k: int, reason: str) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        info: dict[str, Any] = {"step": k}
        self._end(k, info, reason)
        return self._observation.copy(), -self.max_step_cost - self.termination_penalty, True, False, info

    # -- rendering --------------------------------------------------------------------------------
    def render(self) -> np.ndarray | None:
        """The robot now: with ``rgb_array``, a (height, width, 3) uint8 image with the episode's
        reference path in green; with ``human``, the MuJoCo viewer's window brought up to date."""
        if self.render_mode is None:
            gymnasium.logger.warn(f"{ENV_ID}: render() without a render_mode; make the environment with render_mode='rgb_array'")
            return None
        from deltasim import replay

        model = self.plant.model
        if self.render_mode == "human":
            self._render_human(model)
            return None
        if self._renderer is None or self._renderer_model is not model:
            self.close_renderer()
            width, height = self._render_size
            self._renderer = replay.offscreen_renderer(model, width, height)
            self._renderer_model = model
            self._render_data = mujoco.MjData(model)  # posed from the plant's state, so rendering never touches the simulation
            self._camera = replay.default_camera(self.plant)
        if self._reference_world is None and self.loop is not None:
            self._reference_world = replay.path_points_world(self.plant, self.loop.record.reference_position_mm)[1]
        data = self._render_data
        data.qpos[:] = self.plant.data.qpos
        mujoco.mj_forward(model, data)
        self._renderer.update_scene(data, camera=self._camera)
        if self._reference_world is not None:
            replay.add_path(self._renderer.scene, self._reference_world, replay.REFERENCE_RGBA)
        return self._renderer.render()

    def _render_human(self, model: mujoco.MjModel) -> None:
        import mujoco.viewer

        if self._viewer is None or self._renderer_model is not model:
            self.close_renderer()
            self._render_data = mujoco.MjData(model)
            self._viewer = mujoco.viewer.launch_passive(model, self._render_data)
            self._renderer_model = model
        data = self._render_data
        data.qpos[:] = self.plant.data.qpos
        mujoco.mj_forward(model, data)
        self._viewer.sync()

    def close_renderer(self) -> None:
        for name in ("_renderer", "_viewer"):
            if getattr(self, name, None) is not None:
                getattr(self, name).close()
                setattr(self, name, None)

    def close(self) -> None:
        self.close_renderer()
        super().close()
