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

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from deltasim.control.ctc import ComputedTorque
from deltasim.control.gains import make_controller
from deltasim.control.interface import PlannedController, Reference, Sensors
from deltasim.control.plugins import load_controller, parse_controller_args
from deltasim.errors import ConfigError, ControllerError, ControllerRaised, DeltaSimError, DivergenceError
from deltasim.foxglove import TF_RATE_HZ
from deltasim.interrupts import Terminated
from deltasim.metrics import performance_indexes
from deltasim.names import Controller, VelocitySource
from deltasim.plant import (
    DeltaPlant,
    loop_closure_from_violation,
    loop_force_from_efc,
    plant_for,
    platform_position_from_pose,
    platform_tilt_from_pose,
)
from deltasim.record import BodyPoses, StepRecord
from deltasim.runconfig import CONTROL_PERIOD_S, RunConfig
from deltasim.runfiles import RunFiles, record_failure, record_success
from deltasim.runfiles import write_metrics as write_metrics_document
from deltasim.runlog import ForkedRunLog, RunLog, can_fork, open_run_log
from deltasim.scenarios import Scenario
from deltasim.trajectory import JointReference, joint_reference

__all__ = [
    "BLOCK_STEPS",
    "CONTROL_PERIOD_S",
    "LOOP_CLOSURE_LIMIT_M",
    "TORQUE_LIMIT_NM",
    "ClosedLoop",
    "RunConfig",
    "RunResult",
    "StopRecord",
    "build_controller",
    "describe_stops",
    "first_failure",
    "plant_for",
    "simulate",
    "simulate_into",
    "write_metrics",
]

BLOCK_STEPS = 100
"""Steps converted, checked and logged together (0.1 s: a divergence is caught within it and the
log is cut at the first bad sample)."""
LOOP_CLOSURE_LIMIT_M = 1e-3
"""A loop open by more than 1 mm means the physics has failed."""
TORQUE_LIMIT_NM = 500.0
"""Runaway torque: 30x the largest torque of any of the paper's tests."""


_SCREEN_TORQUE_NM2 = (0.5 * TORQUE_LIMIT_NM) ** 2
_SCREEN_CLOSURE_M2 = (0.5 * LOOP_CLOSURE_LIMIT_M) ** 2  # the sum over loops bounds each loop's square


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
    series: StepRecord
    """Every recorded field, one row per control step (`deltasim.record.FIELDS`)."""
    body_poses: BodyPoses
    """MuJoCo's world-frame body poses at the /tf rate (the sampled steps only)."""
    stops: dict[str, float] = field(default_factory=dict)
    """Joints that reached a mechanical stop: name -> time (s) it first did."""
    stop_details: dict[str, StopRecord] = field(default_factory=dict)
    """The same joints: which stop, for how long and how deep (`StopRecord`)."""

    def results(self) -> dict:
        """What a metrics file records of the run's outcome (`deltasim.runfiles.write_metrics`)."""
        return {
            "complete": self.complete,
            "indexes": self.indexes,
            "max_loop_closure_error_mm": float(np.max(self.series["loop_closure_error_mm"])),
            "max_platform_tilt_deg": float(np.max(self.series["platform_tilt_deg"])),
            "mechanical_stops": {joint: record.to_dict(self.config.dt_s) for joint, record in self.stop_details.items()},
        }


@dataclass
class StopRecord:
    """A joint's time at its mechanical stop during a run: the shoulder's range or a rod ball joint's cone."""

    joint: str
    first_s: float
    last_s: float
    steps: int = 0
    """Control steps at the stop."""
    deepest_deg: float = 0.0
    """How far beyond the stop it went (MuJoCo's limit: the shoulder angle, the ball joint's rotation angle)."""
    deepest_s: float = 0.0

    @property
    def stop(self) -> str:
        return "shoulder range" if self.joint.startswith("shoulder") else "ball cone"

    def to_dict(self, dt_s: float) -> dict:
        return {"stop": self.stop, "first_s": self.first_s, "last_s": self.last_s, "time_at_stop_s": self.steps * dt_s,
                "deepest_deg": self.deepest_deg, "deepest_s": self.deepest_s}


def describe_stops(records: dict[str, StopRecord]) -> str:
    """The stops a run rode, per kind of stop, for a warning line: which joints, when, how deep at most."""
    parts = []
    for kind in ("shoulder range", "ball cone"):
        group = [r for r in records.values() if r.stop == kind]
        if group:
            deepest = max(group, key=lambda r: r.deepest_deg)
            parts.append(f"{kind} of {', '.join(r.joint for r in group)} from t = {min(r.first_s for r in group):.3f} to "
                         f"{max(r.last_s for r in group):.3f} s, at most {deepest.deepest_deg:.2f} deg beyond ({deepest.joint}, t = {deepest.deepest_s:.3f} s)")
    return "; ".join(parts)


def write_metrics(result: RunResult, path: str | Path, settings: Mapping[str, Any] | None = None) -> Path:
    """`<run>.metrics.json` of a run: its identity, its settings (`RunConfig.settings` if None) and its results."""
    config = result.config
    return write_metrics_document(path, config, config.settings() if settings is None else settings, result.results())


class _Sensors:
    """What the controller measures: the true joint state through the scenario's sensor effects.

    `sense(k)` records the true state of step k (and the platform pose) and returns the measured
    joint angles and velocities: the true ones (no copy) when the scenario leaves the sensors
    alone; else the angles plus noise, quantised by the encoder, and either the velocity sensor
    (plus its noise) or the backward difference of the measured angles (Section 5.3).
    """

    def __init__(self, plant: DeltaPlant, record: StepRecord, pose: np.ndarray, scenario: Scenario, seed: int, dt_s: float):
        n = len(record)
        self._alpha_v, self._alpha_dot_v, self._pose_v = plant.alpha_view, plant.alpha_dot_view, plant.platform_pose_view
        self._alpha, self._alpha_dot, self._pose = record.alpha_rad, record.alpha_dot_rad_s, pose
        self._noise, self._velocity_noise = scenario.sensor_noise(n, dt_s, seed)
        self._noisy = bool(np.any(self._noise))
        self._noisy_velocity = bool(np.any(self._velocity_noise))
        self._count_rad = scenario.quantisation.step_rad if scenario.quantisation is not None else None
        self._difference = scenario.velocity_source == VelocitySource.DIFFERENCE
        self.corrupted = self._noisy or self._noisy_velocity or self._count_rad is not None or self._difference
        """True when the measurement differs from the true state (then it is recorded per step)."""
        self._inv_dt = 1.0 / dt_s
        self._previous = self._measure_angle(0, self._alpha_v)

    def _measure_angle(self, k: int, alpha: np.ndarray) -> np.ndarray:
        measured = alpha + self._noise[k] if self._noisy else alpha.copy()
        if self._count_rad is not None:  # the encoder counts whole steps of 2π/counts
            measured = np.round(measured / self._count_rad) * self._count_rad
        return measured

    def sense(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        alpha_v, alpha_dot_v = self._alpha_v, self._alpha_dot_v
        self._alpha[k] = alpha_v
        self._alpha_dot[k] = alpha_dot_v
        self._pose[k] = self._pose_v
        if not self.corrupted:
            return alpha_v, alpha_dot_v
        measured = self._measure_angle(k, alpha_v)
        if self._difference:
            measured_dot = (measured - self._previous) * self._inv_dt if k else alpha_dot_v.copy()
            self._previous = measured
        else:
            measured_dot = alpha_dot_v + self._velocity_noise[k] if self._noisy_velocity else alpha_dot_v
        return measured, measured_dot


class _Actuators:
    """What the motors apply: the commanded torque through the scenario's actuator effects, plus the
    disturbance; `act(k, torque)` records both torques and steps the plant.

    Order: delay (the motor applies the command of ``delay`` steps earlier, the first command
    before that), rate limit (against the previous applied torque), saturation; the disturbance
    is added to the applied motor torque (it is not the motor's).
    """

    def __init__(self, plant: DeltaPlant, record: StepRecord, scenario: Scenario, dt_s: float):
        self._step = plant.step
        self._commanded, self._applied = record.torque_nm, record.applied_torque_nm
        self._disturbance = record.disturbance_nm
        self._disturbed = bool(np.any(self._disturbance))
        self._delay = scenario.delay.steps if scenario.delay is not None and scenario.delay.steps > 0 else 0
        if self._delay >= len(record):
            raise ConfigError(f"delay.steps {self._delay} is not shorter than the run ({len(record)} control steps)")
        limits = scenario.limits
        self._torque_max = limits.torque_max_nm if limits is not None and math.isfinite(limits.torque_max_nm) else None
        self._rate_max = limits.rate_max_nm_s * dt_s if limits is not None and math.isfinite(limits.rate_max_nm_s) else None
        self.shaped = bool(self._delay) or self._torque_max is not None or self._rate_max is not None
        """True when the applied torque differs from the commanded one (then it is recorded per step)."""

    def act(self, k: int, torque: np.ndarray) -> None:
        self._commanded[k] = torque
        applied = torque
        if self.shaped:
            if self._delay:
                applied = self._commanded[k - self._delay] if k >= self._delay else self._commanded[0]
            if self._rate_max is not None and k:
                previous = self._applied[k - 1]
                applied = np.clip(applied, previous - self._rate_max, previous + self._rate_max)
            if self._torque_max is not None:
                applied = np.clip(applied, -self._torque_max, self._torque_max)
            self._applied[k] = applied
        self._step(applied + self._disturbance[k] if self._disturbed else applied)


class _Recorder:
    """Keeps the rest of each step (measurement, diagnostics), and per block of `BLOCK_STEPS`
    converts, checks and logs it with vectorised numpy.

    The loop stores raw rows; `finish_block` turns platform poses, constraint violations and
    forces into positions, tilts, loop-closure errors and loop forces, computes the motor power,
    finds the first sample outside the envelope (the log is cut there and `DivergenceError`
    raised), and writes the block to the log. A joint reaching a mechanical stop is noted the
    step it happens (an event in the log).
    """

    def __init__(self, plant: DeltaPlant, record: StepRecord, pose: np.ndarray, body_poses: BodyPoses, sensors: _Sensors,
                 actuators: _Actuators, log: RunLog | ForkedRunLog | None, progress: Callable[[float], None] | None):
        n = len(record)
        self.plant, self.record, self.log, self.progress = plant, record, log, progress
        self._pose = pose
        self.loop_violation = np.empty((n, plant.loop_violation_view.size))
        """The loops' constraint violations (m) of every recorded step, as MuJoCo computed them."""
        self._force = np.empty((n, plant.loop_force_view.size))
        self._loop_rows = plant.loop_rows
        self._warned = plant.warning_counts_view.any  # MuJoCo changed the simulation by itself (`DeltaPlant.stopping_warning`)
        self._xpos_v, self._xquat_v = plant.body_xpos_view, plant.body_xquat_view
        self.body_poses = body_poses
        self._xpos_rows, self._xquat_rows, self.pose_every = body_poses.xpos_m, body_poses.xquat, body_poses.every_steps
        self._measured, self._measured_dot = record.alpha_measured_rad, record.alpha_dot_measured_rad_s
        self._keep_measurement = sensors.corrupted
        self._shaped = actuators.shaped
        self.stops: dict[str, float] = {}
        self.stop_details: dict[str, StopRecord] = {}
        self._at_stops: set[str] = set()
        self.block_start = 0
        self.steps = 0

    def record_step(self, k: int, measured: np.ndarray, measured_dot: np.ndarray) -> bool:
        """Step k's measurement and what MuJoCo computed for the state of step k while stepping
        (the loops' rows in ``loop_violation[k]``); True when a joint is at or has left a stop."""
        if self._keep_measurement:
            self._measured[k] = measured
            self._measured_dot[k] = measured_dot
        self.loop_violation[k], self._force[k], moved = self._loop_rows()
        if k % self.pose_every == 0:
            self._xpos_rows[k // self.pose_every] = self._xpos_v
            self._xquat_rows[k // self.pose_every] = self._xquat_v
        if moved or self._at_stops:
            self._note_stops(k)
        if k + 1 - self.block_start >= BLOCK_STEPS:
            self.finish_block(k + 1)
        return moved

    def step_failed(self, k: int) -> bool:
        """True when recorded step k is outside the envelope `finish_block` checks (its state, its
        torque, its loop closure, or a physics reset), for drivers that stop at once (the Gymnasium
        environment); `finish_block(k + 1)` then raises the `DivergenceError` that says why.

        One step's `first_failure`, behind a screen that settles the usual case with three dot
        products: each bound's square at half the limit, so a step the screen passes is inside.
        """
        r, v = self.record, self.loop_violation[k]
        torque, alpha = r.torque_nm[k], r.alpha_rad[k]
        if (torque @ torque <= _SCREEN_TORQUE_NM2 and v @ v <= _SCREEN_CLOSURE_M2 and math.isfinite(alpha @ alpha)
                and not self._warned()):
            return False
        row = slice(k, k + 1)
        return first_failure(r.time_s[row], r.alpha_rad[row], r.torque_nm[row], loop_closure_from_violation(self.loop_violation[row]) * 1e3,
                             self.plant.physics_was_reset(), self.plant.stopping_warning()) is not None

    def _note_stops(self, k: int) -> None:
        """A joint at its stop: the first time, remember when and log an event; every step, how long and how deep."""
        depths = self.plant.stop_depths_rad()
        now = set(depths)
        t = float(self.record.time_s[k])
        for joint in sorted(now - self._at_stops):
            self.stops.setdefault(joint, t)
            if self.log is not None:
                self.log.write_event(t, "mechanical_stop", f"{joint} reached its mechanical stop at t = {t:.3f} s", joint=joint)
        for joint, depth in depths.items():
            record = self.stop_details.setdefault(joint, StopRecord(joint, t, t))
            record.last_s, record.steps = t, record.steps + 1
            if math.degrees(depth) >= record.deepest_deg:
                record.deepest_deg, record.deepest_s = math.degrees(depth), t
        self._at_stops = now

    def finish_block(self, stop: int) -> None:
        """Convert, check and log steps [block_start, stop); raise DivergenceError at the first bad one."""
        start, r, geometry = self.block_start, self.record, self.plant.geometry
        if stop <= start:  # nothing since the last block (a run whose length is a whole number of blocks)
            return
        sl = slice(start, stop)
        if not self._keep_measurement:  # the controller saw the true state
            r.alpha_measured_rad[sl] = r.alpha_rad[sl]
            r.alpha_dot_measured_rad_s[sl] = r.alpha_dot_rad_s[sl]
        if not self._shaped:  # the motors applied what was commanded
            r.applied_torque_nm[sl] = r.torque_nm[sl]
        r.motor_power_w[sl] = r.applied_torque_nm[sl] * -r.alpha_dot_rad_s[sl]  # lifting torque, α positive down
        r.platform_position_mm[sl] = platform_position_from_pose(geometry, self._pose[sl]) * 1e3
        r.platform_tilt_deg[sl] = np.degrees(platform_tilt_from_pose(self._pose[sl]))
        r.loop_closure_error_mm[sl] = loop_closure_from_violation(self.loop_violation[sl]) * 1e3
        r.loop_force_n[sl] = loop_force_from_efc(self._force[sl])
        failure = first_failure(r.time_s[sl], r.alpha_rad[sl], r.torque_nm[sl], r.loop_closure_error_mm[sl],
                                self.plant.physics_was_reset(), self.plant.stopping_warning())
        last = stop if failure is None else start + failure[0]
        if self.log is not None and last > start:
            self.log.write_block(start, last)
        self.block_start, self.steps = stop, last
        if failure is not None:
            raise DivergenceError(failure[1], float(r.time_s[last]))
        if self.progress is not None:
            self.progress(stop / len(r))


class ClosedLoop:
    """One run's loop state, advanced one control step at a time: the record, the sensors, the
    actuators and the recorder of a run, set up for `config` on `plant` along `reference`.

    `simulate` drives it with a controller's torques; the Gymnasium environment
    (`deltasim.envs`) drives the same pieces with an agent's. Per control step k::

        measured, measured_dot = loop.sensors.sense(k)
        loop.actuators.act(k, torque)                      # the torque chosen from the measurement
        loop.recorder.record_step(k, measured, measured_dot)

    and ``loop.recorder.finish_block(len(reference))`` after the last step. The plant must be at
    the reference's start (``plant.reset(reference.position_m[0])``) when the loop is built.
    With `log_path`, the run is logged to MCAP with `metadata` as its /metadata (the caller
    closes ``loop.log``; `log_in_child` and `live` as in `deltasim.runlog.open_run_log`).

    Raises
    ------
    ConfigError
        If the scenario's delay is not shorter than the run.
    """

    def __init__(self, config: RunConfig, plant: DeltaPlant, reference: JointReference, log_path: str | Path | None = None,
                 metadata: dict | None = None, progress: Callable[[float], None] | None = None,
                 log_in_child: bool | None = None, live=None):
        n = len(reference)
        in_child = log_path is not None and (can_fork() if log_in_child is None else log_in_child)
        record = StepRecord.allocate(reference.t_s, shared=in_child)  # a forked log child reads it where the loop writes it
        record.reference_position_mm[:] = reference.position_m * 1e3
        record.reference_alpha_rad[:] = reference.alpha_rad
        record.reference_alpha_dot_rad_s[:] = reference.alpha_dot_rad_s
        record.reference_alpha_ddot_rad_s2[:] = reference.alpha_ddot_rad_s2
        record.disturbance_nm[:] = config.scenario.disturbance_nm(reference.t_s)
        pose = np.empty((n, plant.platform_pose_view.size))  # raw free-joint poses, converted per block
        # /tf is sampled on the first step of each 1/rate interval: every `every` steps.
        every = max(1, int(round(1.0 / (TF_RATE_HZ * config.dt_s)))) if log_path is not None else n + 1
        body_poses = BodyPoses.allocate(n, plant.model.nbody, every, shared=in_child)
        self.reference, self.record = reference, record
        self.sensors = _Sensors(plant, record, pose, config.scenario, config.seed, config.dt_s)
        self.actuators = _Actuators(plant, record, config.scenario, config.dt_s)
        self.log = (open_run_log(log_path, metadata or {}, record, body_poses, plant.model, config.geometry, in_child, live)
                    if log_path is not None else None)
        self.recorder = _Recorder(plant, record, pose, body_poses, self.sensors, self.actuators, self.log, progress)

    def indexes(self) -> dict:
        """The paper's indexes (eq. 43-46) of the steps recorded, on the true state and the applied torque."""
        r, steps = self.record, self.recorder.steps
        return performance_indexes(r.reference_position_mm[:steps], r.platform_position_mm[:steps], r.reference_alpha_rad[:steps],
                                   r.alpha_rad[:steps], r.reference_alpha_dot_rad_s[:steps], r.alpha_dot_rad_s[:steps],
                                   r.applied_torque_nm[:steps])


class _PlainController:
    """The planned form around a plain `Controller` (a plug-in): builds the `Sensors` and `Reference`
    records of each step, calls ``torque`` and checks what comes back.

    A controller that raises, or returns anything but three finite torques within the envelope,
    stops the run with `ControllerError` naming it, the step and the time.
    """

    def __init__(self, controller: Any, label: str, reference: JointReference):
        self.controller, self.label = controller, label
        self._t = reference.t_s
        r = reference
        self._reference = (r.position_m * 1e3, r.velocity_m_s * 1e3, r.acceleration_m_s2 * 1e3,
                           r.alpha_rad, r.alpha_dot_rad_s, r.alpha_ddot_rad_s2)
        for array in self._reference:
            array.setflags(write=False)

    def records(self, k: int, alpha_rad: np.ndarray, alpha_dot_rad_s: np.ndarray) -> tuple[Sensors, Reference]:
        t = float(self._t[k])
        alpha, alpha_dot = np.array(alpha_rad), np.array(alpha_dot_rad_s)  # the controller may keep them
        alpha.setflags(write=False)
        alpha_dot.setflags(write=False)
        p, v, a, q, qd, qdd = (x[k] for x in self._reference)
        return Sensors(t, alpha, alpha_dot), Reference(t, p, v, a, q, qd, qdd)

    def reset_at(self, alpha_rad: np.ndarray, alpha_dot_rad_s: np.ndarray) -> None:
        self._call("reset", 0, *self.records(0, alpha_rad, alpha_dot_rad_s))

    def torque_at(self, k: int, alpha_rad: np.ndarray, alpha_dot_rad_s: np.ndarray) -> np.ndarray:
        value = self._call("torque", k, *self.records(k, alpha_rad, alpha_dot_rad_s))
        if np.iscomplexobj(value) or any(isinstance(v, complex) for v in (value if isinstance(value, list | tuple) else ())):
            self._fail(k, f"returned complex torques {value!r}; a torque is a real number (N·m)")
        try:
            torque = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            torque = np.full(1, np.nan)
        if torque.shape != (3,):
            self._fail(k, f"returned {type(value).__name__} of shape {np.shape(value)}, not three torques")
        if not np.all(np.abs(torque) <= TORQUE_LIMIT_NM):  # NaN fails this too
            self._fail(k, f"returned {np.array2string(torque, precision=4)} N·m: "
                          + ("not finite" if not np.all(np.isfinite(torque)) else f"beyond ±{TORQUE_LIMIT_NM:g} N·m"))
        return torque

    def _call(self, method: str, k: int, sensors: Sensors, reference: Reference):
        try:
            return getattr(self.controller, method)(sensors, reference)
        except KeyboardInterrupt:  # Ctrl-C is the user's, not the controller's
            raise
        except SystemExit as exc:  # sys.exit() in the user's code ends the run, not the process
            self._fail(k, f"called sys.exit({exc.code!r}) in {method}()", raised=True)
        except BaseException as exc:  # the user's code: anything it raises stops the run with one line
            self._fail(k, f"raised {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}".rstrip(": ")
                       + f" in {method}()", raised=True)

    def _fail(self, k: int, what: str, raised: bool = False):
        t = float(self._t[k])
        raise (ControllerRaised if raised else ControllerError)(f"controller {self.label} {what} at step {k} (t = {t:.3f} s)", t)


def build_controller(config: RunConfig, plant: DeltaPlant, reference: JointReference,
                      controller: Any | None) -> tuple[Any, dict]:
    """The planned-form controller of a run and the metadata that identifies it.

    Built-ins are computed torque (with the scenario's model mismatch) around the IOPID or FOPID;
    a plug-in is loaded from its spec (or is the `controller` object passed in) and wrapped.
    """
    spec = config.controller_spec
    if controller is None and spec.is_builtin:
        gains, parameters = config.builtin_gains_and_parameters(plant)
        options = {"derivative_input": config.fopid_derivative} if config.controller == Controller.FOPID else {}
        ctc = ComputedTorque(make_controller(config.controller, gains, dt_s=config.dt_s, **options), parameters, plant.geometry)
        ctc.prepare(reference)
        ctc.reset()
        return ctc, config.builtin_identity(gains, parameters)
    if controller is None:
        loaded = load_controller(spec, config.dt_s, parse_controller_args(config.controller_args))
        controller, identity = loaded.controller, loaded.metadata
    else:
        identity = {"spec": spec.text, "name": spec.label, "object": type(controller).__qualname__,
                    "args": parse_controller_args(config.controller_args)}
    if isinstance(controller, PlannedController):
        controller.prepare(reference)
        controller.reset(*_PlainController(controller, spec.label, reference).records(0, plant.alpha_view, plant.alpha_dot_view))
        return controller, {"controller_spec": identity}
    wrapped = _PlainController(controller, spec.label, reference)
    wrapped.reset_at(plant.alpha_view, plant.alpha_dot_view)
    return wrapped, {"controller_spec": identity}


@np.errstate(over="ignore", invalid="ignore")  # a diverging run's inf/NaN are caught by the block checks
def simulate(
    config: RunConfig,
    log_path: str | Path | None = None,
    progress: Callable[[float], None] | None = None,
    plant: DeltaPlant | None = None,
    controller: Any | None = None,
    log_in_child: bool | None = None,
    live=None,
) -> RunResult:
    """Run the closed loop for `config`: sense → control → act → record, once per control step.

    Parameters
    ----------
    config
        The run. ``config.controller`` names a built-in or a plug-in spec; with `controller` given
        it is only the run's label.
    log_path
        Where to write the MCAP log (none if None).
    progress
        Called with the fraction done after every block of steps.
    plant
        The plant to use (default: `plant_for(config.scenario, config.geometry)`).
    controller
        A `deltasim.control.Controller` (or `PlannedController`) object to run instead of loading
        ``config.controller``.
    log_in_child
        Write the log from a forked child process (None: where one pays, `deltasim.runlog.can_fork`).
    live
        A `deltasim.live.LiveStream`: stream the log's channels to Foxglove while they are written
        (needs `log_path`).

    Raises
    ------
    DivergenceError
        If the loop leaves its envelope, or `ControllerError` if a plug-in controller fails; the
        log is closed as incomplete first, with every step before the failure.
    """
    started = time.perf_counter()
    config.controller_spec.check()
    plant = plant or plant_for(config.scenario, config.geometry, config.robot_dir)
    if abs(plant.control_period_s - config.dt_s) > 1e-12:
        raise ConfigError(f"plant control period {plant.control_period_s} s differs from the loop's {config.dt_s} s")
    reference = joint_reference(config.trajectory, plant.kinematics, dt_s=config.dt_s)
    n = len(reference)
    plant.reset(reference.position_m[0])
    running, identity = build_controller(config, plant, reference, controller)
    if live is not None and log_path is None:
        raise ConfigError("a live stream is the log's: give a log path")
    loop = ClosedLoop(config, plant, reference, log_path, config.metadata(identity) if log_path is not None else None, progress,
                      log_in_child, live)
    record, writer, recorder = loop.record, loop.log, loop.recorder
    sense, control, act, record_step = loop.sensors.sense, running.torque_at, loop.actuators.act, recorder.record_step

    loop_started = time.perf_counter()
    k = 0
    try:
        try:
            for k in range(n):
                measured, measured_dot = sense(k)
                act(k, control(k, measured, measured_dot))
                record_step(k, measured, measured_dot)
            recorder.finish_block(n)
        except ControllerError:
            recorder.finish_block(k)  # keep (and check) every step before the controller failed
            raise
    except DivergenceError as exc:
        if writer is not None:
            writer.close(complete=False, reason=str(exc))
        raise
    except BaseException as exc:  # KeyboardInterrupt, MemoryError...: keep the log readable
        if writer is not None:
            writer.close(complete=False, reason=f"interrupted at t = {reference.t_s[k]:.3f} s: {type(exc).__name__}")
        raise
    if writer is not None:
        writer.close(complete=True)
    loop_wall_s = time.perf_counter() - loop_started
    return RunResult(config, loop.indexes(), True, "", n, time.perf_counter() - started, loop_wall_s,
                     Path(log_path) if log_path else None, None, record, recorder.body_poses, dict(recorder.stops),
                     dict(sorted(recorder.stop_details.items())))


def simulate_into(files: RunFiles, config: RunConfig, settings: Mapping[str, Any] | None = None,
                  runner: Callable[..., RunResult] | None = None, **options: Any) -> RunResult:
    """Simulate `config` into `files` by the rules of `deltasim.runfiles`; the caller holds ``files.lock()``.

    Checks that the run may replace what is there (`deltasim.runfiles.check_replaceable`),
    simulates with the log at ``files.log`` (written as ``files.partial_log`` until complete),
    then publishes the metrics file (`record_success`). A run that diverges, is interrupted or
    fails on the way gets its partial metrics file (`record_failure`) and the exception goes on;
    a divergence's message then names the partial log. `options` go to `runner` (`simulate` if
    None); `settings` are ``config.settings()`` if None.
    """
    from deltasim.runfiles import check_replaceable

    simulate_run = simulate if runner is None else runner
    settings = config.settings(options.get("plant")) if settings is None else settings
    files.check_destinations()  # before the first byte: no link, FIFO or folder where a file goes
    check_replaceable(files, settings)
    try:
        result = simulate_run(config, log_path=files.log, **options)
    except DivergenceError as exc:  # a ControllerError too: the type is kept, the message names the partial log
        record_failure(files, config, "failed" if isinstance(exc, ControllerRaised) else "diverged", str(exc), settings)
        exc.args = (f"{exc}; partial log {files.partial_log}", *exc.args[1:])
        raise
    except KeyboardInterrupt as exc:
        if files.partial_log.exists():  # a metrics file describes a log: none without one
            how = "SIGTERM" if isinstance(exc, Terminated) else "Ctrl-C or SIGINT"
            record_failure(files, config, "interrupted", f"interrupted ({how})", settings)
        raise
    except DeltaSimError as exc:  # e.g. the disk filled up while the log was written
        if files.partial_log.exists():  # refused before the log's first byte: nothing to describe
            record_failure(files, config, "failed", f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}", settings)
        raise
    record_success(files, config, settings, result.results())
    return result


def first_failure(t_s, alpha, torque, closure_mm, physics_reset: bool, mujoco_warning: str | None = None):
    """(index, message) of the first sample outside the envelope in a block, or None.

    `mujoco_warning` is what MuJoCo did to the simulation by itself during the block
    (`DeltaPlant.stopping_warning`): the run stops at the block's start if nothing else went
    wrong first."""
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
    if mujoco_warning is not None and not candidates:
        candidates.append((0, f"{mujoco_warning} between t = {t_s[0]:.3f} and {t_s[-1]:.3f} s"))
    elif physics_reset and not candidates:
        candidates.append((0, f"MuJoCo reset the simulation (bad acceleration) near t = {t_s[0]:.3f} s"))
    return min(candidates) if candidates else None


