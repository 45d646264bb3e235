"""``deltasim/DeltaTracking-v0``: track one trajectory with the delta robot at 1 kHz, under any scenario.

One episode is one run of `deltasim.simulate`'s loop with the agent in the controller's place:
the same plant (`plant_for`: payload, friction), the same reference, sensor effects (noise,
quantisation, velocity source), actuator effects (delay, rate limit, saturation, disturbance),
record and envelope checks, stepped one control step at a time through
`deltasim.simulate.ClosedLoop`. One `step` is one control period (1 ms, one physics step).

Spaces (``docs/gym.md`` has the tables):

* action — three motor torques (N·m, positive lifting the arm), or with ``action="residual"`` a
  torque added to the built-in computed-torque controller's (FOPID or IOPID, eq. 25); a `Box`
  of ±``action_limit_nm`` (50 N·m, twice the largest torque of the paper's tests, or 10 N·m for
  a residual); actions outside it are clipped to it.
* observation — a flat float64 `Box` of `OBSERVATION_SIZE` values laid out as
  `OBSERVATION_LAYOUT`: the measured joint angles and velocities (what the controller of
  ``deltasim run`` sees, after the scenario's sensor effects), the time, and the reference of
  that step (joint angles, velocities and accelerations; platform position, velocity and
  acceleration, SI units). `observation_records` turns one into the controller interface's
  `Sensors` and `Reference`, so any `deltasim.control.Controller` can drive the environment.

Reward of the step from state k to k+1 with torque τ_k: the cost

    c_k = w_q ‖α_{k+1} − α_ref,{k+1}‖² + w_v ‖α̇_{k+1} − α̇_ref,{k+1}‖² + w_τ ‖τ_k‖²

(errors of the true state in degrees and degrees per second, τ in N·m; with w_q = w_v = 1 the
first two terms are eq. (45)'s summand, so that −(mean reward) of a whole episode with w_τ = 0
is eq. (46)'s N_total² to within one sample), capped at ``max_step_cost``; r_k = −c_k.

Termination: the loop's envelope (NaN state, |τ| above `TORQUE_LIMIT_NM`, a loop opened by more
than 1 mm, MuJoCo resetting the physics: the `DivergenceError` of ``deltasim run``, same words),
a non-finite action, and (``terminate_at_stop``) a joint reaching its mechanical stop. The
terminating step's reward also carries ``termination_penalty``, by default ``max_step_cost`` for
every step left, so that failing never scores above finishing. Truncated after the trajectory's
last sample; that step's info carries the paper's indexes of the episode.

References
----------
Angel & Viola (2018), eq. (25) (computed torque), (45)-(46) (tracking norms), Section 5 (scenarios).
"""

from __future__ import annotations

import inspect
import math
import os
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium
import mujoco
import numpy as np
from gymnasium import spaces

from deltasim.control.gains import load_gains
from deltasim.control.interface import Reference, Sensors
from deltasim.dynamics import load_parameters
from deltasim.errors import ConfigError, DeltaSimError, DivergenceError
from deltasim.kinematics import closed_chain_qpos, home_position_m
from deltasim.motion import check_motion, resolve_motion
from deltasim.names import Condition, Controller, DerivativeInput, GainsPreset, NameEnum, ParametersPreset, TrajectoryName
from deltasim.plant import DeltaPlant, plant_for
from deltasim.runconfig import CONTROL_PERIOD_S, RunConfig
from deltasim.scenarios import Scenario, compose, load_scenario
from deltasim.simulate import TORQUE_LIMIT_NM, ClosedLoop, build_controller
from deltasim.trajectory import JointReference, Motion, TrajectorySpec, joint_reference, validate

__all__ = ["ENV_ID", "OBSERVATION_LAYOUT", "OBSERVATION_SIZE", "ActionMode", "DeltaTrackingEnv", "observation_records",
           "random_trajectory"]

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

DEFAULT_TORQUE_LIMIT_NM = 50.0
"""Action bound in ``torque`` mode: twice the largest commanded torque of the paper's 24 runs (23.6 N·m, payload)."""
DEFAULT_RESIDUAL_LIMIT_NM = 10.0
"""Action bound in ``residual`` mode: a correction on top of computed torque."""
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
MAX_RENDER_SIDE_PX = 4096

_DEG2_PER_RAD2 = (180.0 / math.pi) ** 2
_RESET_OPTIONS = ("trajectory",)


class ActionMode(NameEnum):
    """What an action is."""

    TORQUE = "torque"
    """The motor torques themselves."""
    RESIDUAL = "residual"
    """A torque added to the built-in computed-torque controller's."""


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


# -- random trajectories --------------------------------------------------------------------------
def random_trajectory(rng: np.random.Generator, plant: DeltaPlant, waypoints: int = DEFAULT_RANDOM_WAYPOINTS,
                      radius_mm: float = DEFAULT_RANDOM_RADIUS_MM, z_mm: tuple[float, float] = DEFAULT_RANDOM_Z_MM,
                      name: str = RANDOM_TRAJECTORY) -> TrajectorySpec:
    """A 6-1-6 trajectory from home through `waypoints` points drawn uniformly in a vertical cylinder.

    Each segment is checked with `deltasim.trajectory.validate` (reachable, away from
    singularities) and kept `STOP_MARGIN_DEG` inside the shoulders' and ball joints' stops
    (`DeltaGeometry.shoulder_range_deg`, ``ball_cone_deg``, as the plant's model has them); a
    drawn point that fails is drawn again. The planner's default speed and blend apply.

    Raises
    ------
    ConfigError
        If `RANDOM_DRAWS` draws in a row give no acceptable next waypoint (the region is outside
        the workspace).
    """
    low_z, high_z = z_mm
    points = [home_position_m(plant.geometry)]
    for i in range(waypoints):
        for _ in range(RANDOM_DRAWS):
            radius = radius_mm * math.sqrt(rng.uniform())
            angle = rng.uniform(0.0, 2.0 * math.pi)
            candidate = np.array([radius * math.cos(angle), radius * math.sin(angle), rng.uniform(low_z, high_z)]) * 1e-3
            if np.linalg.norm(candidate - points[-1]) < RANDOM_MIN_SEGMENT_MM * 1e-3:
                continue
            segment = TrajectorySpec(name, (tuple(points[-1]), tuple(candidate)))
            try:
                validate(segment, plant.kinematics)
            except DeltaSimError:
                continue
            if _clear_of_stops(plant, points[-1], candidate):
                points.append(candidate)
                break
        else:
            raise ConfigError(f"{ENV_ID}: no reachable waypoint {i + 1} in {RANDOM_DRAWS} draws within radius {radius_mm:g} mm, "
                              f"z {low_z:g}-{high_z:g} mm; choose a region inside the workspace")
    return TrajectorySpec(name, tuple(tuple(float(c) for c in p) for p in points))


def _clear_of_stops(plant: DeltaPlant, start_m: np.ndarray, end_m: np.ndarray) -> bool:
    """True when every pose on the segment keeps `STOP_MARGIN_DEG` from the shoulders' and ball joints' stops."""
    m, g = plant.model, plant.geometry
    shoulders = [int(m.jnt_qposadr[m.joint(f"shoulder{i}").id]) for i in (1, 2, 3)]
    balls = [int(m.jnt_qposadr[m.joint(f"rod{i}{side}_ball").id]) for i in (1, 2, 3) for side in "ab"]
    low, high = (math.radians(a) for a in g.shoulder_range_deg)
    margin, cone = math.radians(STOP_MARGIN_DEG), math.radians(g.ball_cone_deg)
    n = max(2, int(math.ceil(np.linalg.norm(end_m - start_m) / STOP_CHECK_SPACING_M)) + 1)
    for s in np.linspace(0.0, 1.0, n):
        qpos = closed_chain_qpos(g, start_m + s * (end_m - start_m), plant.kinematics)
        alpha = qpos[shoulders]
        if np.any(alpha < low + margin) or np.any(alpha > high - margin):
            return False
        w = np.abs(qpos[np.array(balls)])  # a ball joint's rotation angle from its quaternion's scalar part
        if np.any(2.0 * np.arccos(np.minimum(1.0, w)) > cone - margin):
            return False
    return True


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


class DeltaTrackingEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """The delta robot tracking a trajectory, one control step (1 ms) per `step`.

    Parameters (all keyword; ``gymnasium.make(ENV_ID, **options)``)
    ----------
    trajectory
        ``"T1"``, ``"T2"``, ``"T3"``, a trajectory file (waypoint JSON, or a sampled CSV, JSON or
        NPZ: `deltasim.motion.resolve_motion`), a `TrajectorySpec` or `deltasim.sampled.SampledTrajectory`, or ``"random"``: new waypoints at every reset from the environment's
        seeded generator (`random_trajectory`). ``reset(options={"trajectory": ...})`` changes it
        from that episode on.
    scenario
        Presets joined with ``+`` (``"payload+noise"``), a `Scenario`, or a scenario file: every
        effect of ``docs/scenarios.md`` applies, exactly as in ``deltasim run``.
    action
        ``"torque"`` (the motor torques) or ``"residual"`` (added to the built-in computed torque
        with `controller`, `gains`, `parameters`, `fopid_derivative`, as ``deltasim run --ctrl``
        would run it, model mismatch included).
    action_limit_nm
        Bound of the action box, ±N·m on each motor (default 50 for torques, 10 for a residual).
    joint_weight, velocity_weight, torque_weight
        Weights of the step cost (per deg², per (deg/s)², per (N·m)²; defaults 1, 1, 1e-3).
    max_step_cost
        Cap of one step's cost (default 100).
    termination_penalty
        Subtracted from the reward of a terminating step; None (default): `max_step_cost` times
        the steps left in the episode.
    terminate_at_stop
        End the episode when a joint reaches its mechanical stop (default True).
    random_waypoints, random_radius_mm, random_z_mm
        How ``"random"`` trajectories are drawn (3 waypoints after home, within 200 mm of the
        axis, z from 380 to 500 mm).
    render_mode
        None or ``"rgb_array"`` (MuJoCo's offscreen renderer; ``MUJOCO_GL=egl`` without a display).
    render_width, render_height
        Frame size in pixels (even, 16 to 4096; default 480 × 480).

    Raises
    ------
    ConfigError
        For any option that is unknown or out of range, in one line naming it.
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": int(round(1.0 / CONTROL_PERIOD_S))}  # noqa: RUF012 - Gymnasium's Env declares it so
    """One frame per control step is real time: 1000 frames per second."""

    def __init__(self, *, trajectory: str | Path | Motion = TrajectoryName.T1.value,
                 scenario: str | Path | Scenario = Condition.NOMINAL.value,
                 action: str = ActionMode.TORQUE.value, action_limit_nm: float | None = None,
                 controller: str = Controller.FOPID.value, gains: str = GainsPreset.PAPER.value,
                 parameters: str = ParametersPreset.AUTHORS.value, fopid_derivative: str = DerivativeInput.RATE.value,
                 joint_weight: float = 1.0, velocity_weight: float = 1.0, torque_weight: float = 1e-3,
                 max_step_cost: float = 100.0, termination_penalty: float | None = None, terminate_at_stop: bool = True,
                 random_waypoints: int = DEFAULT_RANDOM_WAYPOINTS, random_radius_mm: float = DEFAULT_RANDOM_RADIUS_MM,
                 random_z_mm: tuple[float, float] = DEFAULT_RANDOM_Z_MM,
                 render_mode: str | None = None, render_width: int = 480, render_height: int = 480, **unknown: Any):
        if unknown:
            valid = [name for name, p in inspect.signature(DeltaTrackingEnv.__init__).parameters.items() if p.kind == p.KEYWORD_ONLY]
            raise ConfigError(f"{ENV_ID}: unknown option(s) {', '.join(sorted(unknown))}; valid: {', '.join(valid)}")
        if not ActionMode.has(action):
            raise _fail("action", f"unknown mode {action!r}; valid: {ActionMode.listing()}")
        self.action_mode = ActionMode(action)
        if not Controller.has(controller):
            raise _fail("controller", f"unknown controller {controller!r}; valid: {Controller.listing()} (the residual's computed torque)")
        if not DerivativeInput.has(fopid_derivative):
            raise _fail("fopid_derivative", f"unknown input {fopid_derivative!r}; valid: {DerivativeInput.listing()}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise _fail("render_mode", f"unknown mode {render_mode!r}; valid: None, {', '.join(self.metadata['render_modes'])}")
        for option, side in (("render_width", render_width), ("render_height", render_height)):
            if _integer(option, side, 16, MAX_RENDER_SIDE_PX) % 2:
                raise _fail(option, f"must be even (a video's frame), got {side}")
        if not isinstance(terminate_at_stop, bool):
            raise _fail("terminate_at_stop", f"must be True or False, got {terminate_at_stop!r}")
        default_limit = DEFAULT_RESIDUAL_LIMIT_NM if self.action_mode == ActionMode.RESIDUAL else DEFAULT_TORQUE_LIMIT_NM
        limit = default_limit if action_limit_nm is None else _number("action_limit_nm", action_limit_nm, positive=True)
        if limit > TORQUE_LIMIT_NM:
            raise _fail("action_limit_nm", f"{limit:g} N·m is above the runaway-torque limit of {TORQUE_LIMIT_NM:g} N·m")
        self._weights_rad = (_number("joint_weight", joint_weight) * _DEG2_PER_RAD2,
                             _number("velocity_weight", velocity_weight) * _DEG2_PER_RAD2,
                             _number("torque_weight", torque_weight))
        self.max_step_cost = _number("max_step_cost", max_step_cost, positive=True)
        self.termination_penalty = None if termination_penalty is None else _number("termination_penalty", termination_penalty)
        self.terminate_at_stop = terminate_at_stop
        self._random = (_integer("random_waypoints", random_waypoints, 1, 100), _number("random_radius_mm", random_radius_mm, positive=True))
        try:
            low_z, high_z = (_number("random_z_mm", z, positive=True) for z in random_z_mm)
        except TypeError:
            raise _fail("random_z_mm", f"must be two heights (low, high) in mm, got {random_z_mm!r}") from None
        if not low_z < high_z:
            raise _fail("random_z_mm", f"must be (low, high) with low < high, got {random_z_mm!r}")
        self._random_z_mm = (low_z, high_z)

        self.scenario = _resolve_scenario(scenario)
        self.controller, self.gains, self.parameters, self.fopid_derivative = str(controller), gains, parameters, str(fopid_derivative)
        if self.action_mode == ActionMode.RESIDUAL:  # fail now, not at the first reset
            try:
                load_gains(self.controller, gains)
                load_parameters(parameters)
            except DeltaSimError as exc:
                raise _fail("gains" if "gain" in str(exc) else "parameters", str(exc)) from None
        try:
            self.plant = plant_for(self.scenario)
        except DeltaSimError as exc:
            raise _fail("scenario", str(exc)) from None
        self._trajectory = self._check_trajectory(trajectory)

        self.render_mode = render_mode
        self._render_size = (int(render_width), int(render_height))
        self.action_space = spaces.Box(-limit, limit, shape=(3,), dtype=np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(OBSERVATION_SIZE,), dtype=np.float64)
        self._low, self._high = self.action_space.low.copy(), self.action_space.high.copy()
        self._limit_squared = limit * limit
        self._cached: tuple[Motion, JointReference, np.ndarray] | None = None
        self._renderer: Any = None
        self._reference_world: np.ndarray | None = None
        self._done = True
        self.config: RunConfig | None = None
        """The episode as a `RunConfig`: ``simulate(env.config)`` runs its built-in controller on the same episode."""
        self.loop: ClosedLoop | None = None
        """The episode's loop: its record (``loop.record``) and indexes (``loop.indexes()``)."""

    # -- episodes ---------------------------------------------------------------------------------
    def _check_trajectory(self, value: Any) -> Motion | None:
        """The trajectory option as a motion (None for random ones), checked against the robot (`deltasim.motion.check_motion`)."""
        if isinstance(value, str) and value.lower() == RANDOM_TRAJECTORY:
            return None
        try:
            if isinstance(value, Motion) and not isinstance(value, str | Path):
                check_motion(value, self.plant.kinematics)
                return value
            if isinstance(value, (str, Path)) and str(value):
                return resolve_motion(value, self.plant.kinematics)
        except DeltaSimError as exc:
            raise _fail("trajectory", str(exc)) from None
        raise _fail("trajectory", f"must be T1, T2, T3, a trajectory file, a TrajectorySpec, a SampledTrajectory or {RANDOM_TRAJECTORY!r}, got {value!r}")

    def _reference(self, spec: Motion) -> tuple[JointReference, np.ndarray]:
        """The joint reference of `spec` and the reference part of every observation, (n + 1, 19)
        (the last row: the final pose held, one period after the last sample)."""
        if self._cached is not None and self._cached[0] == spec:
            return self._cached[1], self._cached[2]
        reference = joint_reference(spec, self.plant.kinematics, dt_s=CONTROL_PERIOD_S)
        r, n = reference, len(reference)
        rows = np.column_stack((r.t_s, r.alpha_rad, r.alpha_dot_rad_s, r.alpha_ddot_rad_s2, r.position_m, r.velocity_m_s,
                                r.acceleration_m_s2))
        rows = np.vstack((rows, rows[-1]))
        rows[n, 0] = n * r.dt_s
        rows.setflags(write=False)
        self._cached = (spec, reference, rows)
        return reference, rows

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode: the robot at rest at the trajectory's start, the controller's filters cleared.

        ``seed`` seeds the environment's generator (random waypoints) and is the episode's
        sensor-noise seed, so ``reset(seed=s)`` runs what ``deltasim run --seed s`` runs; without
        it the noise seed is drawn from the generator. ``options``: ``{"trajectory": ...}``.
        """
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - set(_RESET_OPTIONS))
        if unknown:
            raise ConfigError(f"{ENV_ID}: unknown reset option(s) {', '.join(map(str, unknown))}; valid: {', '.join(_RESET_OPTIONS)}")
        if "trajectory" in options:
            self._trajectory = self._check_trajectory(options["trajectory"])
        spec = self._trajectory
        if spec is None:
            spec = random_trajectory(self.np_random, self.plant, self._random[0], self._random[1], self._random_z_mm)
        noise_seed = int(seed) if seed is not None else int(self.np_random.integers(2**31))
        self.config = RunConfig(trajectory=spec, controller=self.controller, gains_source=self.gains, parameters_source=self.parameters,
                                scenario=self.scenario, seed=noise_seed, fopid_derivative=self.fopid_derivative)
        reference, self._obs_reference = self._reference(spec)
        plant = self.plant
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
        self._n, self._k, self._done = len(reference), 0, False
        self._reference_world = None
        self._measured, self._measured_dot = self._sense(0)
        self._observation = np.concatenate((self._measured, self._measured_dot, self._obs_reference[0]))
        return self._observation.copy(), {"step": 0, "trajectory": spec.name, "steps": self._n, "noise_seed": noise_seed}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Apply `action` for one control period; returns (observation, reward, terminated, truncated, info)."""
        if self._done:
            raise gymnasium.error.ResetNeeded(f"{ENV_ID}: the episode has ended (or not begun): call reset()")
        k = self._k
        a = np.asarray(action, dtype=float)
        if a.shape != (3,):
            raise ConfigError(f"{ENV_ID}: an action is three torques (N·m), got shape {a.shape}")
        if not a @ a <= self._limit_squared:  # perhaps outside the box (no component can be inside this), or not finite
            a = np.minimum(np.maximum(a, self._low), self._high)
            if not math.isfinite(a @ a):
                return self._end_without_step(k, f"action {np.array2string(a, precision=4)} is not finite at step {k} "
                                                 f"(t = {k * CONTROL_PERIOD_S:.3f} s)")
        measured, measured_dot = self._measured, self._measured_dot
        if self._ctc is None:
            torque = a
        else:
            torque = self._ctc(k, measured, measured_dot)
            torque += a
        self._act(k, torque)
        reason = None
        try:
            self._record_step(k, measured, measured_dot)
            if self._step_failed(k):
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
        measured, measured_dot = self._measured, self._measured_dot = self._sense(k)
        observation = np.empty(OBSERVATION_SIZE)
        observation[:3] = measured
        observation[3:6] = measured_dot
        observation[6:] = self._obs_reference[k]
        self._observation = observation
        e, e_dot = self._alpha_v - self._ref_alpha[k], self._alpha_dot_v - self._ref_alpha_dot[k]  # of the true state k
        wq, wv, wt = self._weights_rad
        cost = wq * (e @ e) + wv * (e_dot @ e_dot) + wt * (torque @ torque)
        return observation, -float(cost) if cost <= self.max_step_cost else -self.max_step_cost, False, False, {"step": k}

    @np.errstate(over="ignore", invalid="ignore")  # a diverging state's inf/NaN are why the episode ends
    def _last_step(self, k: int, torque: np.ndarray, reason: str | None) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """The step that ends the episode (`reason` None: the trajectory's end), as `step` returns it."""
        n = self._n
        alpha, alpha_dot = self._alpha_v, self._alpha_dot_v
        j = min(k, n - 1)  # past the last sample the reference holds its final pose
        e, e_dot = alpha - self._ref_alpha[j], alpha_dot - self._ref_alpha_dot[j]
        wq, wv, wt = self._weights_rad
        cost = wq * (e @ e) + wv * (e_dot @ e_dot) + wt * (torque @ torque)
        reward = -float(cost) if cost <= self.max_step_cost else -self.max_step_cost
        if k < n:
            self._measured, self._measured_dot = self._sense(k)
            observation = np.concatenate((self._measured, self._measured_dot, self._obs_reference[k]))
        else:  # no measurement exists past the run's grid: the last observation holds the true state
            observation = np.concatenate((alpha, alpha_dot, self._obs_reference[n]))
        if not np.all(np.isfinite(observation)):
            observation = np.nan_to_num(observation, nan=0.0, posinf=0.0, neginf=0.0)
        info: dict[str, Any] = {"step": k}
        if reason is not None:
            reward -= self._penalty(k)
        self._end(k, info, reason)
        self._observation = observation
        return observation, reward, reason is not None, reason is None, info

    def _penalty(self, k: int) -> float:
        return self.termination_penalty if self.termination_penalty is not None else self.max_step_cost * (self._n - k)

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
        return self._observation.copy(), -self.max_step_cost - self._penalty(k + 1), True, False, info

    # -- rendering --------------------------------------------------------------------------------
    def render(self) -> np.ndarray | None:
        """The robot now, (height, width, 3) uint8, with the episode's reference path in green."""
        if self.render_mode is None:
            gymnasium.logger.warn(f"{ENV_ID}: render() without a render_mode; make the environment with render_mode='rgb_array'")
            return None
        from deltasim import replay

        model = self.plant.model
        if self._renderer is None:
            width, height = self._render_size
            self._renderer = replay.offscreen_renderer(model, width, height)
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

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close()
