"""Many runs at once, for campaigns: what each run gives back, and B runs advanced in lockstep.

A campaign needs only a summary of each run (the paper's indexes and the envelope's extremes),
not its log, so runs are summarised as `RunSummary`. `run_summaries(configs)` simulates a list of
runs that share their trajectory and controller (they differ in scenario and seed) and returns
their summaries in order; it advances them in lockstep when it can (one control step at a time
for all B runs, the controller vectorised over runs and MuJoCo stepped for all of them by one
threaded rollout call) and falls back to one `simulate` per run otherwise (plug-in controllers).
Both give the same numbers (`tests/test_lockstep.py`).

A run that diverges is a result (`status` ``diverged``, with the reason), not an error.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from deltasim.control.ctc import planned_state
from deltasim.control.gains import load_gains, make_controller
from deltasim.control.pid import LinearOuterLoop
from deltasim.effects import ModelMismatch
from deltasim.errors import ConfigError, ControllerRaised, DeltaSimError, DivergenceError
from deltasim.geometry import DeltaGeometry
from deltasim.metrics import performance_indexes_from_sums, square_sums
from deltasim.names import Controller, VelocitySource
from deltasim.plant import PlantBatch, plant_variant, platform_largest_tilt_deg, platform_position_from_pose
from deltasim.runconfig import RunConfig
from deltasim.scenarios import Scenario
from deltasim.simulate import BLOCK_STEPS, LOOP_CLOSURE_LIMIT_M, TORQUE_LIMIT_NM, RunResult, first_failure, simulate
from deltasim.trajectory import joint_reference

__all__ = ["BatchActuators", "BatchComputedTorque", "BatchSensors", "RunSummary", "run_single", "run_summaries", "summarize"]


class RunStatus:
    """How a run ended (plain strings in tables)."""

    OK = "ok"
    DIVERGED = "diverged"
    FAILED = "failed"


@dataclass(frozen=True)
class RunSummary:
    """One run, as a campaign table row needs it (SI and the paper's units, as in `indexes`)."""

    status: str
    """``ok``, ``diverged`` (left the envelope: a result) or ``failed`` (could not run)."""
    reason: str
    """Why a run did not complete ("" when it did)."""
    indexes: dict = field(default_factory=dict)
    """eq. (43)-(46), ``{index: {signal: value}}`` (`deltasim.metrics.performance_indexes`); empty unless ok."""
    peak_torque_nm: float = math.nan
    """Largest |applied motor torque| of any joint over the run."""
    max_loop_closure_error_mm: float = math.nan
    max_platform_tilt_deg: float = math.nan
    stops: dict = field(default_factory=dict)
    """Joints that reached a mechanical stop: name -> first time (s)."""
    steps: int = 0
    """Control steps simulated (up to the divergence)."""


def summarize(result: RunResult) -> RunSummary:
    """The summary of a completed run."""
    s = result.series
    return RunSummary(
        status=RunStatus.OK, reason="", indexes=result.indexes,
        peak_torque_nm=float(np.max(np.abs(s.applied_torque_nm))),
        max_loop_closure_error_mm=float(np.max(s.loop_closure_error_mm)),
        max_platform_tilt_deg=float(np.max(s.platform_tilt_deg)),
        stops=dict(result.stops), steps=result.steps,
    )


def run_single(config: RunConfig) -> RunSummary:
    """Simulate one run without a log and summarise it; a divergence or bad input is a status."""
    try:
        return summarize(simulate(config))
    except ControllerRaised as exc:  # the controller's code failed: the run could not run, it did not diverge
        return RunSummary(status=RunStatus.FAILED, reason=str(exc).splitlines()[0], steps=int(round(exc.time_s / config.dt_s)))
    except DivergenceError as exc:
        return RunSummary(status=RunStatus.DIVERGED, reason=str(exc).splitlines()[0], steps=int(round(exc.time_s / config.dt_s)))
    except DeltaSimError as exc:
        return RunSummary(status=RunStatus.FAILED, reason=f"{type(exc).__name__}: {str(exc).splitlines()[0]}")


def run_summaries(configs: Sequence[RunConfig], threads: int = 1) -> list[RunSummary]:
    """Summaries of `configs` (in order), which must share trajectory, controller, gains, CTC
    parameters, FOPID derivative input, control period and geometry; they differ in scenario and
    seed. Built-in controllers run in lockstep on `threads` MuJoCo threads; plug-ins one by one."""
    configs = list(configs)
    if not configs:
        return []
    first = configs[0]
    shared = ("trajectory", "controller", "gains_source", "parameters_source", "fopid_derivative", "dt_s",
              "geometry", "controller_args", "robot_dir")
    for c in configs[1:]:
        different = [name for name in shared if getattr(c, name) != getattr(first, name)]
        if different:
            raise ValueError(f"run_summaries: the runs must share {', '.join(different)}")
    if not first.controller_spec.is_builtin:
        return [run_single(c) for c in configs]
    try:
        return _Lockstep(configs, threads).run()
    except DeltaSimError as exc:  # bad input found while setting the batch up: every run failed
        reason = f"{type(exc).__name__}: {str(exc).splitlines()[0]}"
        return [RunSummary(status=RunStatus.FAILED, reason=reason) for _ in configs]


class BatchSensors:
    """The sensor effects of B runs, each with its own scenario, as `deltasim.simulate` applies
    them to one: noise (its rows given per step), then the encoder's quantisation, and the
    velocity either sensed (plus its noise) or the backward difference of the measured angles.
    `set_run` gives a run its scenario (at a new episode)."""

    def __init__(self, runs: int, dt_s: float):
        self.runs, self.dt_s = runs, dt_s
        self._count_rad = np.zeros(runs)
        self._difference = np.zeros(runs, dtype=bool)
        self._refresh()

    def set_run(self, r: int, scenario: Scenario) -> None:
        self._count_rad[r] = scenario.quantisation.step_rad if scenario.quantisation is not None else 0.0
        self._difference[r] = scenario.velocity_source == VelocitySource.DIFFERENCE
        self._refresh()

    def _refresh(self) -> None:
        self.quantised = np.flatnonzero(self._count_rad > 0)
        self.count_rad = self._count_rad[self.quantised][:, None]
        self.any_difference = bool(np.any(self._difference))

    def measure(self, alpha: np.ndarray, alpha_dot: np.ndarray, noise: np.ndarray | None, velocity_noise: np.ndarray | None,
                previous: np.ndarray, first: bool | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(measured angles, measured velocities), (B, 3) each, of the true ones; `previous`: the
        last step's measured angles; `first`: True (or per run) at a run's first sample, which
        has no previous measurement (its velocity is the sensor's)."""
        measured = alpha + noise if noise is not None else alpha.copy()
        if self.quantised.size:
            q = self.quantised
            measured[q] = np.round(measured[q] / self.count_rad) * self.count_rad
        measured_dot = alpha_dot + velocity_noise if velocity_noise is not None else alpha_dot.copy()
        if self.any_difference and first is not True:
            d = self._difference if first is False else self._difference & ~first
            measured_dot[d] = (measured[d] - previous[d]) * (1.0 / self.dt_s)
        return measured, measured_dot


class BatchActuators:
    """The actuator effects of B runs, as `deltasim.simulate` applies them to one: delay (a ring
    of the last `max_delay` + 1 commands), rate limit against the previous applied torque, then
    saturation. `set_run` gives a run its scenario (at a new episode)."""

    def __init__(self, runs: int, dt_s: float, max_delay: int):
        self.runs, self.dt_s = runs, dt_s
        self.delay = np.zeros(runs, dtype=int)
        self.torque_max = np.full((runs, 1), math.inf)
        self.rate_max = np.full((runs, 1), math.inf)
        self.ring = np.zeros((max_delay + 1, runs, 3))
        self._runs = np.arange(runs)
        self._refresh()

    def set_run(self, r: int, scenario: Scenario) -> None:
        delay = scenario.delay.steps if scenario.delay is not None else 0
        if delay >= len(self.ring):
            raise ConfigError(f"delay.steps {delay} is beyond the {len(self.ring) - 1} steps this batch was made for")
        self.delay[r] = delay
        limits = scenario.limits
        self.torque_max[r] = limits.torque_max_nm if limits is not None else math.inf
        self.rate_max[r] = limits.rate_max_nm_s * self.dt_s if limits is not None else math.inf
        self._refresh()

    def _refresh(self) -> None:
        self.rate_limited, self.saturated = bool(np.any(np.isfinite(self.rate_max))), bool(np.any(np.isfinite(self.torque_max)))
        self.shaped = bool(np.any(self.delay)) or self.rate_limited or self.saturated  # (clipping at ±inf is the identity)

    def apply(self, k: int | np.ndarray, commanded: np.ndarray, previous: np.ndarray) -> np.ndarray:
        """The torques the motors apply, (B, 3), at step `k` (one for all runs, or each run's) from
        this step's commands and the previous applied torques."""
        if not self.shaped:
            return commanded
        ring, runs = self.ring, self._runs
        ring[k % len(ring), runs] = commanded
        applied = ring[np.maximum(k - self.delay, 0) % len(ring), runs]
        if self.rate_limited:
            if isinstance(k, np.ndarray):
                limited = np.clip(applied, previous - self.rate_max, previous + self.rate_max)
                applied = np.where((k > 0)[:, None], limited, applied)
            elif k:
                applied = np.clip(applied, previous - self.rate_max, previous + self.rate_max)
        return np.clip(applied, -self.torque_max, self.torque_max) if self.saturated else applied


class BatchComputedTorque:
    """Computed torque (eq. 25) for B runs: one outer loop over 3·B channels and the model's
    terms along each run's plan, τ = s_I·I·a + s_g·(R_k sin(α + φ_k) + offset_k), with each run's
    model-mismatch scales s_I, s_g (`ModelMismatch`; the terms are linear in the parameters
    other than the inertia, so scaling them is scaling the parameters, to round-off)."""

    def __init__(self, outer_loop: LinearOuterLoop, inertia: float | np.ndarray, runs: int):
        self.outer_loop, self.runs = outer_loop, runs
        self.inertia = inertia
        self.inertia_b = np.ones((runs, 1)) * self.inertia
        self.gravity_b = np.ones((runs, 1))
        self._feedforward = np.empty((runs, 3))  # this step's q̈_d for every run (rad/s²), filled per step

    def set_mismatch(self, r: int, mismatch: ModelMismatch | None) -> None:
        inertia_scale, gravity_scale = (mismatch.inertia_scale, mismatch.gravity_scale) if mismatch is not None else (1.0, 1.0)
        self.inertia_b[r] = inertia_scale * self.inertia
        self.gravity_b[r] = gravity_scale

    def reset_runs(self, runs: np.ndarray) -> None:
        """Clear the outer loop's filters and integrators of `runs` (a new episode)."""
        self.outer_loop.reset_channels((3 * np.asarray(runs)[:, None] + np.arange(3)).ravel())

    def torque(self, measured: np.ndarray, measured_dot: np.ndarray, alpha_ref: np.ndarray, alpha_dot_ref: np.ndarray,
               alpha_ddot_ref: np.ndarray, amplitude: np.ndarray, phase: np.ndarray, offset: np.ndarray | None) -> np.ndarray:
        """Torques (B, 3) from the measurements and this step's reference and terms ((3,) shared or (B, 3))."""
        b = self.runs
        self._feedforward[:] = alpha_ddot_ref
        accel = self.outer_loop.acceleration((measured - alpha_ref).ravel(), (measured_dot - alpha_dot_ref).ravel(),
                                             self._feedforward.ravel()).reshape(b, 3)
        torque = self.inertia_b * accel + self.gravity_b * (amplitude * np.sin(measured + phase))
        if offset is not None:
            torque += self.gravity_b * offset
        return torque


class _Lockstep:
    """B runs of one trajectory and built-in controller advanced together, one control step at a
    time: sensors, computed torque (the outer loop as one bank of 3·B channels), actuators and
    the plants (`plant.PlantBatch`: one threaded rollout call per model layout) vectorised
    over runs; the record is reduced per block of steps to the running sums of eq. (43)-(46) and
    the envelope's extremes, so memory does not grow with B × duration.

    Every step does what `deltasim.simulate` does for one run, in the same order with the same
    float operations; what differs is the outer loop's matrix product over 3·B channels and the
    summation order of the indexes, both at round-off level (`tests/test_lockstep.py`).
    """

    def __init__(self, configs: list[RunConfig], threads: int):
        first = configs[0]
        self.configs, self.b = configs, len(configs)
        self.dt = first.dt_s
        self.geometry = first.geometry
        self.plants = PlantBatch(first.geometry, first.robot_dir, [plant_variant(c.scenario) for c in configs], threads)
        self._base = self.plants.base
        if abs(self.plants.dt_s - self.dt) > 1e-12:
            raise ConfigError(f"plant control period {self.plants.dt_s} s differs from the loop's {self.dt} s")
        self.reference = joint_reference(first.trajectory, self._base.kinematics, dt_s=self.dt)
        self.n = len(self.reference)
        self._setup_controller(first)
        self._setup_effects(configs)

    # -- set-up ----------------------------------------------------------------------------------
    def _setup_controller(self, first: RunConfig) -> None:
        gains = load_gains(first.controller, first.gains_source)
        parameters = first.ctc_parameters(self._base)
        options = {"derivative_input": first.fopid_derivative} if first.controller == Controller.FOPID else {}
        outer_loop = make_controller(first.controller, gains, dt_s=self.dt, n_joints=3 * self.b, **options)
        model = parameters.dynamic_model(self.geometry)
        terms = model.ctc_terms(parameters.values, planned_state(self.reference))
        self.ctc = BatchComputedTorque(outer_loop, terms.inertia, self.b)
        for r, c in enumerate(self.configs):
            self.ctc.set_mismatch(r, c.scenario.mismatch)
        self.amplitude, self.phase = np.hypot(terms.sin_coef, terms.cos_coef), np.arctan2(terms.cos_coef, terms.sin_coef)
        self.offset = terms.offset if np.any(terms.offset) else None

    def _setup_effects(self, configs: list[RunConfig]) -> None:
        n, b = self.n, self.b
        scenarios = [c.scenario for c in configs]
        self.noise = self.velocity_noise = None  # (steps, B, 3) when any run has some, written run by run
        for r, (s, c) in enumerate(zip(scenarios, configs)):
            if s.noise is None:
                continue
            position, velocity = s.sensor_noise(n, self.dt, c.seed)
            if np.any(position):
                self.noise = np.zeros((n, b, 3)) if self.noise is None else self.noise
                self.noise[:, r] = position
            if np.any(velocity):
                self.velocity_noise = np.zeros((n, b, 3)) if self.velocity_noise is None else self.velocity_noise
                self.velocity_noise[:, r] = velocity
        self.sensors = BatchSensors(b, self.dt)
        self.disturbance = None  # (steps, B, 1): the same torque on every joint of a run
        for r, s in enumerate(scenarios):
            self.sensors.set_run(r, s)
            if s.disturbance is not None and np.any(torque := s.disturbance_nm(self.reference.t_s)[:, 0]):
                self.disturbance = np.zeros((n, b, 1)) if self.disturbance is None else self.disturbance
                self.disturbance[:, r, 0] = torque
        delays = [s.delay.steps if s.delay is not None else 0 for s in scenarios]
        if max(delays) >= n:
            raise ConfigError(f"delay.steps {max(delays)} is not shorter than the run ({n} control steps)")
        self.actuators = BatchActuators(b, self.dt, max(delays))
        for r, s in enumerate(scenarios):
            self.actuators.set_run(r, s)

    # -- one step of every run ---------------------------------------------------------------------
    def _measure(self, k: int, alpha: np.ndarray, alpha_dot: np.ndarray, previous: np.ndarray):
        return self.sensors.measure(alpha, alpha_dot, self.noise[k] if self.noise is not None else None,
                                    self.velocity_noise[k] if self.velocity_noise is not None else None, previous, k == 0)

    def _torque(self, k: int, measured: np.ndarray, measured_dot: np.ndarray) -> np.ndarray:
        r = self.reference
        return self.ctc.torque(measured, measured_dot, r.alpha_rad[k], r.alpha_dot_rad_s[k], r.alpha_ddot_rad_s2[k], self.amplitude[k],
                               self.phase[k], self.offset[k] if self.offset is not None else None)

    def _apply(self, k: int, commanded: np.ndarray, previous: np.ndarray) -> np.ndarray:
        return self.actuators.apply(k, commanded, previous)

    # -- the run ---------------------------------------------------------------------------------
    def run(self) -> list[RunSummary]:
        n, b = self.n, self.b
        plants, base = self.plants, self._base
        plants.reset(self.reference.position_m[0])
        self.ctc.outer_loop.reset()
        acc = _Accumulator(b, base.model.jnt_range, base.model, self.geometry)
        block = _Block(BLOCK_STEPS, b, plants.nq, plants.n_loop_sensors)
        previous_measured = self._measure(0, plants.alpha, plants.alpha_dot, plants.alpha)[0]
        applied = np.zeros((b, 3))
        active = np.ones(b, dtype=bool)
        reference_mm = self.reference.position_m * 1e3
        for k in range(n):
            alpha, alpha_dot = plants.alpha, plants.alpha_dot
            measured, measured_dot = self._measure(k, alpha, alpha_dot, previous_measured)
            previous_measured = measured
            commanded = self._torque(k, measured, measured_dot)
            applied = self._apply(k, commanded, applied)
            block.keep(k, plants.qpos, alpha, alpha_dot, commanded, applied)
            plants.step(applied + self.disturbance[k] if self.disturbance is not None else applied)
            block.time_ok[block.size - 1] = plants.time_ok  # MuJoCo reset a run
            block.loop_ends[block.size - 1] = plants.loop_ends  # of state k, as the constraint rows
            if block.size == BLOCK_STEPS or k == n - 1:
                acc.add(block, self.reference, reference_mm, active)
                block.clear()
        return acc.summaries()


def _largest_of_three(x: np.ndarray) -> np.ndarray:
    """max over the last axis of (..., 3), as three elementwise maxima (numpy's reduction over a
    short axis is 20x slower)."""
    return np.maximum(np.maximum(x[..., 0], x[..., 1]), x[..., 2])


def _largest_loop_opening_mm(loop_ends: np.ndarray) -> np.ndarray:
    """Largest distance (mm) between the two ends of any loop, from framepos rows (..., n_loops·2·3)."""
    ends = loop_ends.reshape(loop_ends.shape[:-1] + (-1, 6))  # per loop: one end (x, y, z), the other
    d = ends[..., :3] - ends[..., 3:]
    d *= d
    square = d[..., 0] + d[..., 1]
    square += d[..., 2]
    return np.sqrt(np.max(square, axis=-1)) * 1e3


class _Block:
    """The raw rows of the last `capacity` steps of every run: (steps, runs, ...)."""

    def __init__(self, capacity: int, runs: int, nq: int, n_loop_sensors: int):
        self.qpos = np.empty((capacity, runs, nq))
        self.loop_ends = np.empty((capacity, runs, n_loop_sensors))
        self.alpha = np.empty((capacity, runs, 3))
        self.alpha_dot = np.empty((capacity, runs, 3))
        self.commanded = np.empty((capacity, runs, 3))
        self.applied = np.empty((capacity, runs, 3))
        self.time_ok = np.ones((capacity, runs), dtype=bool)
        self.start = 0
        self.size = 0

    def keep(self, k: int, qpos, alpha, alpha_dot, commanded, applied) -> None:
        i = self.size
        if i == 0:
            self.start = k
        self.qpos[i], self.alpha[i], self.alpha_dot[i] = qpos, alpha, alpha_dot
        self.commanded[i], self.applied[i] = commanded, applied
        self.size = i + 1

    def clear(self) -> None:
        self.size = 0


class _Accumulator:
    """Per run: the running sums of eq. (43)-(46), the envelope's extremes, stops, and how it ended."""

    def __init__(self, runs: int, joint_range: np.ndarray, model: mujoco.MjModel, geometry: DeltaGeometry):
        self.runs, self.geometry = runs, geometry
        self.sums = {key: np.zeros((runs, 3)) for key in ("position", "joint", "torque", "tracking")}
        self.steps = np.zeros(runs, dtype=int)
        self.peak_torque = np.zeros(runs)
        self.max_closure = np.zeros(runs)
        self.max_tilt = np.zeros(runs)
        self.failure: list[str | None] = [None] * runs
        self.stops: list[dict[str, float]] = [{} for _ in range(runs)]
        shoulders = [model.joint(f"shoulder{i}").id for i in (1, 2, 3)]
        balls = [model.joint(f"rod{i}{s}_ball").id for i in (1, 2, 3) for s in "ab"]
        self._shoulder_low, self._shoulder_high = joint_range[shoulders, 0], joint_range[shoulders, 1]  # rad
        self._shoulder_names = [f"shoulder{i}" for i in (1, 2, 3)]
        self._ball_cos2 = np.square(np.cos(joint_range[balls, 1] / 2.0))
        self._ball_quat = np.array([int(model.jnt_qposadr[j]) for j in balls])[:, None] + np.arange(4)  # (6, 4) qpos indices
        self._ball_names = [model.joint(j).name for j in balls]
        self._platform_qpos = int(model.jnt_qposadr[model.joint("platform").id])

    def add(self, block: _Block, reference, reference_mm: np.ndarray, active: np.ndarray) -> None:
        """Fold a block of steps in, every run at once, each up to its first sample outside the envelope."""
        m, k0 = block.size, block.start
        rows = slice(k0, k0 + m)
        qpos = block.qpos[:m]
        pose = qpos[..., self._platform_qpos: self._platform_qpos + 7]
        position_mm = platform_position_from_pose(self.geometry, pose) * 1e3
        closure_mm = _largest_loop_opening_mm(block.loop_ends[:m])
        t = reference.t_s[rows]
        # Runs whose block holds a sample outside the envelope are cut there (as `simulate` cuts its log).
        peak = _largest_of_three(np.abs(block.commanded[:m]))
        outside = (~np.all(np.isfinite(block.alpha[:m]), axis=2) | ~(peak <= TORQUE_LIMIT_NM)
                   | ~(closure_mm <= LOOP_CLOSURE_LIMIT_M * 1e3) | ~block.time_ok[:m])
        last = np.full(self.runs, m)
        for r in np.flatnonzero(active & outside.any(axis=0)):
            failure = first_failure(t, block.alpha[:m, r], block.commanded[:m, r], closure_mm[:, r], not block.time_ok[:m, r].all())
            if failure is not None:
                last[r] = failure[0]
                self.failure[r] = failure[1]
                active[r] = False
        was_active = active | (last < m)  # runs cut in this block keep their steps before the cut
        kept = (np.arange(m)[:, None] < last[None, :]) & was_active[None, :]  # (m, runs)
        w = kept[..., None]
        every = bool(kept.all())  # the usual block: nothing to mask

        def z(x):  # steps after a run's failure (or of a run already stopped) count for nothing
            return x if every else np.where(w, x, 0.0)

        sums = square_sums(z(reference_mm[rows, None, :]), z(position_mm), z(reference.alpha_rad[rows, None, :]), z(block.alpha[:m]),
                           z(reference.alpha_dot_rad_s[rows, None, :]), z(block.alpha_dot[:m]), z(block.applied[:m]))
        for key, value in sums.items():
            self.sums[key] += value
        self.steps += kept.sum(axis=0)
        self.peak_torque = np.maximum(self.peak_torque, np.max(_largest_of_three(np.abs(z(block.applied[:m]))), axis=0))
        self.max_closure = np.maximum(self.max_closure, np.max(closure_mm if every else np.where(kept, closure_mm, 0.0), axis=0))
        self.max_tilt = np.maximum(self.max_tilt, platform_largest_tilt_deg(pose, None if every else kept))
        self._note_stops(t, block.alpha[:m], qpos, kept)

    def _note_stops(self, t: np.ndarray, alpha: np.ndarray, qpos: np.ndarray, kept: np.ndarray) -> None:
        at_shoulder_stop = ((alpha < self._shoulder_low) | (alpha > self._shoulder_high)) & kept[..., None]  # (m, runs, 3)
        q = qpos[..., self._ball_quat]  # (m, runs, 6, 4)
        # rotation angle 2·acos(|w|/|q|) beyond the cone, i.e. w² < cos²(cone/2)·|q|² (a ball's cone is at most π)
        at_ball_stop = (np.square(q[..., 0]) < self._ball_cos2 * np.einsum("...i,...i", q, q)) & kept[..., None]
        for hits, names in ((at_shoulder_stop, self._shoulder_names), (at_ball_stop, self._ball_names)):
            if not hits.any():
                continue
            for r, j in zip(*np.nonzero(hits.any(axis=0))):
                self.stops[int(r)].setdefault(names[int(j)], float(t[np.argmax(hits[:, r, j])]))

    def summaries(self) -> list[RunSummary]:
        out = []
        for r in range(self.runs):
            stops = dict(sorted(self.stops[r].items()))
            if self.failure[r] is not None:
                out.append(RunSummary(status=RunStatus.DIVERGED, reason=str(self.failure[r]), stops=stops, steps=int(self.steps[r])))
                continue
            sums = {key: value[r] for key, value in self.sums.items()}
            out.append(RunSummary(
                status=RunStatus.OK, reason="", indexes=performance_indexes_from_sums(sums, int(self.steps[r])),
                peak_torque_nm=float(self.peak_torque[r]), max_loop_closure_error_mm=float(self.max_closure[r]),
                max_platform_tilt_deg=float(self.max_tilt[r]), stops=stops, steps=int(self.steps[r]),
            ))
        return out

