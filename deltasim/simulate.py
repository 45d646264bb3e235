"""The 1 kHz closed loop: trajectory reference + scenario + CTC controller + MuJoCo plant → logged run.

Per control step k (period dt = 1 ms, one physics step):

1. the sensors: true α, α̇ from the plant; the controller sees α_meas = α + noise_k and a velocity
   signal (the velocity sensor, or the backward difference of α_meas);
2. the outer loop (IOPID eq. 28 or FOPID eq. 35) gives a from q̃ = α_meas − α_ref;
3. computed torque (eq. 25): τ = M a + C + g, with the parameter set's model evaluated at the
   measured joint angles and the planner's platform position and acceleration (the authors'
   Simulink wiring: x, y, z come from the planner);
4. the scenario's disturbance is added, the plant steps, everything is logged.

The controller never reads MuJoCo internals. A run that leaves its envelope (NaN, loop-closure
error above 1 mm, |τ| above `TORQUE_LIMIT_NM`) stops with `DivergenceError`; the log written so
far is closed, marked incomplete, and stays readable.

References
----------
Angel & Viola (2018), eq. (23)-(28), (35), Section 5.
"""

from __future__ import annotations

import dataclasses
import json
import math
import platform as _platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import mujoco
import numpy as np

from deltasim import __version__
from deltasim.control.gains import load_gains, make_controller
from deltasim.dynamics import PAPER_JOINT_COLUMNS, ParameterSet, PhysicalModel, load_parameters
from deltasim.errors import ConfigError, DivergenceError
from deltasim.foxglove import SceneLogger
from deltasim.geometry import PAPER_GEOMETRY, DeltaGeometry
from deltasim.logs import RunLogWriter
from deltasim.metrics import performance_indexes
from deltasim.plant import DeltaPlant, loop_closure_from_violation, platform_position_from_pose, platform_tilt_from_pose
from deltasim.scenarios import Scenario
from deltasim.trajectory import JointReference, TrajectorySpec, joint_reference

CONTROL_PERIOD_S = 0.001
"""1 kHz, the paper's control rate."""
BLOCK_STEPS = 100
"""Steps converted, checked and logged together (0.1 s: a divergence is caught within it and the
log is cut at the first bad sample)."""
LOOP_CLOSURE_LIMIT_M = 1e-3
"""A loop open by more than 1 mm means the physics has failed."""
TORQUE_LIMIT_NM = 500.0
"""Runaway torque: 30x the largest torque of any of the paper's tests."""


@dataclass(frozen=True)
class RunConfig:
    """Everything that defines one closed-loop run (all of it goes into the log's metadata)."""

    trajectory: TrajectorySpec
    controller: str = "fopid"
    gains_source: str = "paper"
    parameters_source: str = "authors"
    scenario: Scenario = field(default_factory=Scenario)
    seed: int = 0
    fopid_derivative: str = "rate"
    """Signal of the FOPID's D^μ term: ``error`` (eq. 35: D^μ of q̃) or ``rate`` (D^(μ−1) of q̃̇)."""
    dt_s: float = CONTROL_PERIOD_S
    geometry: DeltaGeometry = PAPER_GEOMETRY

    @property
    def run_name(self) -> str:
        """`<traj>_<ctrl>` (with the condition when not nominal): the log and metrics file stem."""
        stem = f"{self.trajectory.name}_{self.controller}"
        return stem if self.scenario.condition == "nominal" else f"{stem}_{self.scenario.condition}"


@dataclass(frozen=True, eq=False)
class RunResult:
    """What a run produced: the paper's indexes, the time series, and where they were written."""

    config: RunConfig
    indexes: dict
    complete: bool
    reason: str
    steps: int
    wall_time_s: float
    """Whole call, set-up (model, reference, controller, log header) included."""
    loop_wall_time_s: float
    """The 1 kHz loop alone (stepping, control, logging)."""
    log_path: Path | None
    metrics_path: Path | None
    series: dict


@dataclass(frozen=True)
class CTCTerms:
    """τ_k = inertia·a + sin_coef_k·sin α + cos_coef_k·cos α + offset_k (per joint, N·m).

    Both dynamic models have this form along a planned trajectory: eq. (20)/(24) directly; the
    physical model with its Lagrange-multiplier term evaluated on the planner's state.
    """

    inertia: float
    sin_coef: np.ndarray
    cos_coef: np.ndarray
    offset: np.ndarray


def ctc_terms(parameters: ParameterSet, reference: JointReference, geometry: DeltaGeometry) -> CTCTerms:
    """Precompute the computed-torque law (eq. 25) for a parameter set along a reference."""
    theta = parameters.values
    n = len(reference)
    if parameters.model == "paper":
        # eq. (20) regrouped: τ_j = θ1 a + (−θa x − θb y + θd) sin α_j + (θc z + θ5) cos α_j
        cos_coef = np.zeros((n, 3))
        sin_coef = np.zeros((n, 3))
        p_mm = reference.position_m * 1e3
        for j, (ia, ib, ic, idd) in enumerate(PAPER_JOINT_COLUMNS):
            sin_coef[:, j] = -theta[ia] * p_mm[:, 0] - theta[ib] * p_mm[:, 1] + theta[idd]
            cos_coef[:, j] = theta[ic] * p_mm[:, 2] + theta[4]
        return CTCTerms(float(theta[0]), sin_coef, cos_coef, np.zeros((n, 3)))
    model = PhysicalModel(geometry)
    load = model.platform_load_arm(reference.position_m, reference.alpha_rad, reference.acceleration_m_s2)
    offset = float(theta[2]) * load
    if len(theta) > 3:  # viscous joint friction (regressor column −α̇), fed forward on the planned α̇
        offset = offset - float(theta[3]) * reference.alpha_dot_rad_s
    return CTCTerms(-float(theta[0]), np.zeros((n, 3)), np.full((n, 3), float(theta[1])), offset)


def run_metadata(config: RunConfig, gains, parameters: ParameterSet) -> dict:
    """The log's /metadata: geometry, trajectory, controller, gains, parameters, scenario, seed, versions."""
    return {
        "run": config.run_name,
        "trajectory": config.trajectory.to_dict(),
        "controller": config.controller,
        "gains_source": config.gains_source,
        "gains": dataclasses.asdict(gains),
        "fopid_derivative": config.fopid_derivative,
        "parameters": parameters.to_dict(),
        "scenario": config.scenario.to_dict(),
        "seed": config.seed,
        "control_period_s": config.dt_s,
        "geometry": config.geometry.to_dict(),
        "versions": {
            "deltasim": __version__,
            "mujoco": mujoco.__version__,
            "numpy": np.__version__,
            "python": _platform.python_version(),
        },
    }


@np.errstate(over="ignore", invalid="ignore")  # a diverging run's inf/NaN are caught by the block checks
def simulate(
    config: RunConfig,
    log_path: str | Path | None = None,
    progress: Callable[[float], None] | None = None,
    plant: DeltaPlant | None = None,
) -> RunResult:
    """Run the closed loop for `config`; write the MCAP log to `log_path` if given.

    Raises
    ------
    DivergenceError
        If the loop leaves its envelope; the log is closed as incomplete first.
    """
    if config.controller not in ("fopid", "iopid"):
        raise ConfigError(f"unknown controller {config.controller!r}; valid: fopid, iopid")
    started = time.perf_counter()
    gains = load_gains(config.controller, config.gains_source)
    parameters = load_parameters(config.parameters_source)
    options = {"derivative_input": config.fopid_derivative} if config.controller == "fopid" else {}
    controller = make_controller(config.controller, gains, dt_s=config.dt_s, **options)
    plant = plant or DeltaPlant(config.geometry, payload_kg=config.scenario.plant_payload_kg)
    if abs(plant.control_period_s - config.dt_s) > 1e-12:
        raise ConfigError(f"plant control period {plant.control_period_s} s differs from the loop's {config.dt_s} s")
    reference = joint_reference(config.trajectory, plant.kinematics, dt_s=config.dt_s)
    n = len(reference)
    terms = ctc_terms(parameters, reference, config.geometry)
    disturbance = config.scenario.disturbance_nm(reference.t_s)
    noise = config.scenario.position_noise_rad(n, config.dt_s, config.seed)
    use_difference = config.scenario.velocity_source == "difference"

    # Preallocated series: the loop stores raw rows; each block of `BLOCK_STEPS` is then converted,
    # checked and logged with vectorised numpy, which keeps the per-step Python work small.
    s_alpha = np.empty((n, 3))
    s_alpha_dot = np.empty((n, 3))
    s_meas = np.empty((n, 3))
    s_meas_dot = np.empty((n, 3))
    s_torque = np.empty((n, 3))
    s_pose = np.empty((n, 7))
    s_violation = np.empty((n, plant.loop_violation_view.size))
    # World-frame body poses for the 3D view, kept only at the /tf rate (NaN elsewhere).
    s_body_xpos = np.full((n,) + plant.data.xpos.shape, np.nan)
    s_body_xquat = np.full((n,) + plant.data.xquat.shape, np.nan)
    s_platform = np.empty((n, 3))
    s_closure = np.empty(n)
    s_tilt = np.empty(n)

    writer = RunLogWriter(log_path, run_metadata(config, gains, parameters)) if log_path is not None else None
    ref_alpha, ref_alpha_dot, ref_alpha_ddot = reference.alpha_rad, reference.alpha_dot_rad_s, reference.alpha_ddot_rad_s2
    ref_position_mm = reference.position_m * 1e3
    scene = SceneLogger(writer, plant.model, config.geometry, ref_position_mm) if writer is not None else None
    # /tf is sampled on the first step of each 1/rate interval: every `pose_every` steps.
    pose_every = max(1, int(round(1.0 / (scene.rate_hz * config.dt_s)))) if scene is not None else n + 1
    # A sin α + B cos α = R sin(α + φ): one ufunc call per step instead of four.
    inertia, offset = terms.inertia, terms.offset
    amplitude, phase = np.hypot(terms.sin_coef, terms.cos_coef), np.arctan2(terms.cos_coef, terms.sin_coef)
    has_offset = bool(np.any(offset))
    acceleration, sin = controller.acceleration, np.sin
    # The plant's step, inlined: writing the motor torques and stepping MuJoCo is half of the
    # per-step cost that is not physics.
    model, data, mj_step = plant.model, plant.data, mujoco.mj_step
    ctrl_v, substeps = plant.ctrl_view, range(plant.substeps)
    disturbed = bool(np.any(disturbance))
    corrupted_sensors = bool(np.any(noise)) or use_difference
    inv_dt = 1.0 / config.dt_s
    t_s = reference.t_s
    plant.reset(reference.position_m[0])
    controller.reset()
    alpha_v, alpha_dot_v = plant.alpha_view, plant.alpha_dot_view
    pose_v, violation_v = plant.platform_pose_view, plant.loop_violation_view
    body_xpos_v, body_xquat_v = plant.data.xpos, plant.data.xquat
    bad_qacc = int(mujoco.mjtWarning.mjWARN_BADQACC)
    previous_measured = alpha_v + noise[0]
    geometry = config.geometry
    block_start = 0
    k = 0

    def finish_block(stop: int) -> None:
        """Convert, check and log steps [block_start, stop); raise DivergenceError at the first bad one."""
        nonlocal block_start
        sl = slice(block_start, stop)
        if not corrupted_sensors:  # the controller saw the true state
            s_meas[sl] = s_alpha[sl]
            s_meas_dot[sl] = s_alpha_dot[sl]
        s_platform[sl] = platform_position_from_pose(geometry, s_pose[sl]) * 1e3
        s_tilt[sl] = np.degrees(platform_tilt_from_pose(s_pose[sl]))
        s_closure[sl] = loop_closure_from_violation(s_violation[sl]) * 1e3
        failure = _first_failure(t_s[sl], s_alpha[sl], s_torque[sl], s_closure[sl], plant.data.warning[bad_qacc].number > 0)
        last = stop if failure is None else block_start + failure[0]
        if writer is not None and last > block_start:
            lg = slice(block_start, last)
            writer.write_steps(
                t_s[lg], ref_position_mm[lg], ref_alpha[lg], ref_alpha_dot[lg], ref_alpha_ddot[lg],
                s_alpha[lg], s_alpha_dot[lg], s_meas[lg], s_meas_dot[lg], s_platform[lg],
                s_closure[lg], s_tilt[lg], s_torque[lg], disturbance[lg],
            )
            sampled = np.arange(-(-block_start // pose_every) * pose_every, last, pose_every)
            scene.write_block(t_s[sampled], s_body_xpos[sampled], s_body_xquat[sampled])
        block_start = stop
        if failure is not None:
            raise DivergenceError(failure[1], float(t_s[last]))
        if progress is not None:
            progress(stop / n)

    loop_started = time.perf_counter()
    try:
        for k in range(n):
            measured = alpha_v + noise[k]
            if use_difference:
                measured_dot = (measured - previous_measured) * inv_dt if k else alpha_dot_v.copy()
                previous_measured = measured
            else:
                measured_dot = alpha_dot_v
            accel = acceleration(measured - ref_alpha[k], measured_dot - ref_alpha_dot[k], ref_alpha_ddot[k])
            torque = inertia * accel + amplitude[k] * sin(measured + phase[k])
            if has_offset:
                torque += offset[k]
            s_alpha[k] = alpha_v
            s_alpha_dot[k] = alpha_dot_v
            if corrupted_sensors:
                s_meas[k] = measured
                s_meas_dot[k] = measured_dot
            s_torque[k] = torque
            s_pose[k] = pose_v
            if disturbed:
                ctrl_v[:] = torque + disturbance[k]
            else:
                ctrl_v[:] = torque
            for _ in substeps:
                mj_step(model, data)
            s_violation[k] = violation_v
            if k % pose_every == 0:
                s_body_xpos[k] = body_xpos_v
                s_body_xquat[k] = body_xquat_v
            if k + 1 - block_start >= BLOCK_STEPS:
                finish_block(k + 1)
        finish_block(n)
    except DivergenceError as exc:
        if writer is not None:
            writer.close(complete=False, reason=str(exc))
        raise
    except BaseException as exc:  # KeyboardInterrupt, MemoryError...: keep the log readable
        if writer is not None:
            writer.close(complete=False, reason=f"interrupted at t = {t_s[k]:.3f} s: {type(exc).__name__}")
        raise
    if writer is not None:
        writer.close(complete=True)
    loop_wall_s = time.perf_counter() - loop_started
    indexes = performance_indexes(ref_position_mm, s_platform, ref_alpha, s_alpha, ref_alpha_dot, s_alpha_dot, s_torque)
    series = dict(
        t_s=t_s, reference_position_mm=ref_position_mm, platform_position_mm=s_platform,
        reference_alpha_rad=ref_alpha, alpha_rad=s_alpha, reference_alpha_dot_rad_s=ref_alpha_dot,
        alpha_dot_rad_s=s_alpha_dot, alpha_measured_rad=s_meas, alpha_dot_measured_rad_s=s_meas_dot,
        torque_nm=s_torque, disturbance_nm=disturbance, loop_closure_error_mm=s_closure, platform_tilt_deg=s_tilt,
        body_xpos_m=s_body_xpos, body_xquat=s_body_xquat,
    )
    return RunResult(config, indexes, True, "", n, time.perf_counter() - started, loop_wall_s, Path(log_path) if log_path else None, None, series)


def _first_failure(t_s, alpha, torque, closure_mm, physics_reset: bool):
    """(index, message) of the first sample outside the envelope in a block, or None."""
    bad_state = ~np.all(np.isfinite(alpha), axis=1)
    peak = np.max(np.abs(torque), axis=1)
    bad_torque = ~(peak <= TORQUE_LIMIT_NM)
    bad_closure = ~(closure_mm <= LOOP_CLOSURE_LIMIT_M * 1e3)
    candidates = []
    if bad_state.any():
        i = int(np.argmax(bad_state))
        candidates.append((i, f"state became NaN at t = {t_s[i]:.3f} s"))
    if bad_torque.any():
        i = int(np.argmax(bad_torque))
        candidates.append((i, f"runaway torque at t = {t_s[i]:.3f} s: |tau| = {peak[i]:.4g} N·m exceeds {TORQUE_LIMIT_NM:g} N·m"))
    if bad_closure.any():
        i = int(np.argmax(bad_closure))
        candidates.append((i, f"physics diverged at t = {t_s[i]:.3f} s: loop-closure error {closure_mm[i]:.3g} mm exceeds {LOOP_CLOSURE_LIMIT_M * 1e3:g} mm"))
    if physics_reset and not candidates:
        candidates.append((0, f"MuJoCo reset the simulation (bad acceleration) near t = {t_s[0]:.3f} s"))
    return min(candidates) if candidates else None


def write_failed_metrics(config: RunConfig, path: str | Path, status: str, reason: str) -> Path:
    """`<run>.metrics.json` of a run that did not complete: no indexes, ``"complete": false``, why.

    Written in place of `write_metrics` so that no stale file of an earlier run stays beside the log.
    """
    path = Path(path)
    document = {
        "run": config.run_name, "trajectory": config.trajectory.name, "controller": config.controller,
        "condition": config.scenario.condition, "seed": config.seed, "complete": False,
        "status": status, "reason": reason, "indexes": {},
    }
    path.write_text(json.dumps(document, indent=2, sort_keys=True) + "\n")
    return path


def route_mujoco_warnings_to_logging() -> None:
    """Send MuJoCo's warning text to the `deltasim.mujoco` logger (debug level) instead of stdout
    and ``MUJOCO_LOG.TXT``: the loop detects instabilities itself and reports them as
    `DivergenceError`. Process-wide; the CLI and the batch workers call it."""
    import logging

    logger = logging.getLogger("deltasim.mujoco")
    mujoco.set_mju_user_warning(lambda message: logger.debug("MuJoCo: %s", message))


def write_metrics(result: RunResult, path: str | Path) -> Path:
    """`<run>.metrics.json`: the indexes (keys of paper_results.csv) plus the run's identity."""
    path = Path(path)
    document = {
        "run": result.config.run_name,
        "trajectory": result.config.trajectory.name,
        "controller": result.config.controller,
        "condition": result.config.scenario.condition,
        "seed": result.config.seed,
        "complete": result.complete,
        "indexes": result.indexes,
        "max_loop_closure_error_mm": float(np.max(result.series["loop_closure_error_mm"])),
        "max_platform_tilt_deg": float(np.max(result.series["platform_tilt_deg"])),
    }
    path.write_text(json.dumps(document, indent=2, sort_keys=True) + "\n")
    return path

