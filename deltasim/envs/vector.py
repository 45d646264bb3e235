"""``gymnasium.make_vec("deltasim/DeltaTracking-v0", num_envs=N)``: N robots, one batched physics call per step.

`DeltaTrackingVectorEnv` is N copies of `deltasim.envs.tracking.DeltaTrackingEnv` advanced
together: the plants are one `deltasim.plant.PlantBatch` (one `mujoco.rollout` call per step
for all N, or two when some carry a payload body and some do not), and the sensors, actuators and the residual's computed torque are the lockstep
loop's vectorised banks (`deltasim.lockstep.BatchSensors`, `BatchActuators`,
`BatchComputedTorque`: one outer loop of 3N channels). Each env has its own episode: its own
trajectory (a segment, or a random one), scenario (``randomize``), noise seed and step, drawn
as the single env draws it (`deltasim.envs.episodes`), so env i of ``reset(seed=s)`` runs the
episodes of a single env reset with seed s + i (Gymnasium's convention), to round-off
(`tests/test_envs_vector.py`). Observation, action, reward, termination and the end-of-episode
info are the single env's (``frame_skip`` included); the episode's step limit is
``max_episode_steps`` (make_vec passes the registered 3000), counted in steps as Gymnasium's
``TimeLimit`` counts them.

Autoreset: Gymnasium's modes (`gymnasium.vector.AutoresetMode`), ``NEXT_STEP`` by default as
for Gymnasium's own vector envs: the step after an env's last one resets it (its action is
ignored; reward 0, neither terminated nor truncated, the reset's info). ``SAME_STEP`` resets it
in the step that ends it and gives the last observation and info in ``info["final_obs"]``,
``info["final_info"]``; ``DISABLED`` leaves it to ``reset(options={"reset_mask": mask})``.
Infos are merged the Gymnasium way: ``info[key][i]`` with the mask ``info["_" + key]``.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import Any

import gymnasium
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from deltasim.control.ctc import planned_state
from deltasim.control.gains import load_gains, make_controller
from deltasim.envs.episodes import Episode, EpisodeSampler
from deltasim.envs.tracking import (
    ENV_ID,
    OBSERVATION_SIZE,
    SCREEN_CLOSURE_M2,
    SCREEN_TORQUE_NM2,
    ActionMode,
    _brief,
    _fail,
    check_render,
    check_trajectory,
    observation_bounds,
    parse_options,
    reference_rows,
)
from deltasim.errors import ConfigError, DeltaSimError
from deltasim.geometry import PAPER_GEOMETRY
from deltasim.lockstep import BatchActuators, BatchComputedTorque, BatchSensors
from deltasim.metrics import performance_indexes_from_sums
from deltasim.names import Controller
from deltasim.plant import PlantBatch, PlantVariant, plant_variant
from deltasim.runconfig import CONTROL_PERIOD_S, RunConfig
from deltasim.simulate import first_failure
from deltasim.trajectory import Motion, TrajectorySpec, joint_reference

__all__ = ["DeltaTrackingVectorEnv"]

PLAN_CACHE = 32
"""Plans (reference and computed-torque terms along it) kept: one per segment start of a fixed trajectory."""
_REFERENCE, _AMPLITUDE, _PHASE, _OFFSET = slice(0, 19), slice(19, 22), slice(22, 25), slice(25, 28)
_NOISE, _VELOCITY_NOISE, _DISTURBANCE = slice(28, 31), slice(31, 34), slice(34, 35)
_COLUMNS = 35
"""Per env and step, one row of its episode table: the observation's reference part (t, α, α̇,
α̈, p, ṗ, p̈), the computed-torque terms R, φ, offset, the position and velocity noise, the
disturbance. One gather per step reads every env's row."""
MAX_PLAN_TABLE_BYTES = 4 * 2**30
"""The most memory the episodes' tables may take (num_envs x steps x 35 float64)."""


def _plan_table(num_envs: int, rows: int) -> np.ndarray:
    """The zeroed (num_envs, rows, 35) episode table, or a `ConfigError` saying how much it would need."""
    need = num_envs * rows * _COLUMNS * 8
    if need > MAX_PLAN_TABLE_BYTES:
        raise _fail("num_envs", f"{num_envs} envs of {rows - 1} steps need {need / 2**30:.1f} GiB of episode tables; at most "
                                f"{MAX_PLAN_TABLE_BYTES / 2**30:.0f} GiB: fewer envs or shorter episodes (max_episode_steps)")
    return np.zeros((num_envs, rows, _COLUMNS))


class DeltaTrackingVectorEnv(gymnasium.vector.VectorEnv):
    """N delta robots tracking trajectories, one control step (1 ms) of all of them per `step`.

    Parameters
    ----------
    num_envs
        N.
    max_episode_steps
        Steps after which an episode is truncated (None or -1: the trajectory's end only).
    autoreset_mode
        `gymnasium.vector.AutoresetMode` or its value (default ``NEXT_STEP``).
    threads
        MuJoCo rollout threads (1: the calling thread; 2 on two cores).
    **options
        The single env's options (`deltasim.envs.tracking.DeltaTrackingEnv`); ``render_mode``
        None only.
    """

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}  # noqa: RUF012 - Gymnasium's VectorEnv declares it so

    def __init__(self, num_envs: int = 1, *, max_episode_steps: int | None = None, autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
                 threads: int = 1, render_mode: str | None = None, **options: Any):
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or not 1 <= num_envs <= 100_000:
            raise _fail("num_envs", f"must be a whole number >= 1, got {num_envs!r}")
        if max_episode_steps is not None and max_episode_steps != -1 and (
                isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, (int, np.integer)) or max_episode_steps < 1):
            raise _fail("max_episode_steps", f"must be a whole number >= 1, None or -1, got {max_episode_steps!r}")
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            raise _fail("autoreset_mode", f"unknown mode {autoreset_mode!r}; valid: {', '.join(m.value for m in AutoresetMode)}") from None
        if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or not 1 <= threads <= 256:
            raise _fail("threads", f"must be a whole number in [1, 256], got {threads!r}")
        check_render(render_mode, 480, 480, [])
        self.num_envs = n = int(num_envs)
        self.limit = None if max_episode_steps is None or max_episode_steps == -1 else int(max_episode_steps)
        self.autoreset_mode = mode
        self.metadata = {**self.metadata, "autoreset_mode": mode}
        self.render_mode = None
        self._args = dict(num_envs=n, max_episode_steps=max_episode_steps, autoreset_mode=mode.value, threads=int(threads))
        self.plants = PlantBatch(PAPER_GEOMETRY, None, [PlantVariant()] * n, int(threads))
        base = self.plants.base
        self.options = o = parse_options(base.kinematics, **options)
        self.sampler = EpisodeSampler(o.trajectory, o.episode_start, o.scenario, o.fixed, o.varied, base, *o.random)
        self._obs_low, self._obs_high = observation_bounds(base.geometry)
        box = 1.0 if o.normalize_action else o.action_limit_nm
        self.single_action_space = gymnasium.spaces.Box(-box, box, shape=(3,), dtype=o.dtype)
        self.single_observation_space = gymnasium.spaces.Box(self._obs_low.astype(o.dtype), self._obs_high.astype(o.dtype), dtype=o.dtype)
        self.action_space = batch_space(self.single_action_space, n)
        self.observation_space = batch_space(self.single_observation_space, n)
        self._box, self._dtype = box, o.dtype
        self.frame_skip = o.frame_skip
        self._scale = o.action_limit_nm if o.normalize_action else None
        self._runs = np.arange(n)
        self.dt = CONTROL_PERIOD_S

        # Computed torque for the residual: the single env's controller, as one bank of 3N channels.
        self.ctc: BatchComputedTorque | None = None
        if o.action_mode == ActionMode.RESIDUAL:
            config = RunConfig(trajectory=TrajectorySpec("start", ((0.0, 0.0, 0.36), (0.0, 0.0, 0.37))), controller=o.controller,
                               gains_source=o.gains, parameters_source=o.parameters, fopid_derivative=o.fopid_derivative)
            parameters = config.ctc_parameters(base)
            gains = load_gains(o.controller, o.gains)
            extra = {"derivative_input": o.fopid_derivative} if o.controller == Controller.FOPID else {}
            outer_loop = make_controller(o.controller, gains, dt_s=self.dt, n_joints=3 * n, **extra)
            self._model, self._parameters = parameters.dynamic_model(base.geometry), parameters
            self.ctc = BatchComputedTorque(outer_loop, self._model.ctc_terms(parameters.values, planned_state(
                joint_reference(config.trajectory, base.kinematics, dt_s=self.dt))).inertia, n)
        self.sensors = BatchSensors(n, self.dt)
        self.actuators = BatchActuators(n, self.dt, self.sampler.max_delay_steps())

        # Per env: its episode table (rows 0..its last step), step, measurement, sums of eq. (43)-(46).
        self._table = _plan_table(n, (self.limit or 1) + 1)
        self._plans: OrderedDict[Motion, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._starts: dict[tuple[float, ...], np.ndarray] = {}
        self._k = np.zeros(n, dtype=int)
        self._calls = np.zeros(n, dtype=int)  # step calls of each env's episode (what the step limit counts)
        self._n = np.ones(n, dtype=int)
        self._last = np.ones(n, dtype=int)
        self._rows = np.zeros((n, _COLUMNS))
        self._measured, self._measured_dot = np.zeros((n, 3)), np.zeros((n, 3))
        self._applied = np.zeros((n, 3))
        self._obs: np.ndarray = np.zeros((n, OBSERVATION_SIZE), dtype=o.dtype)
        self._sums = {key: np.zeros((n, 3)) for key in ("position", "joint", "torque", "tracking")}
        self._steps = np.zeros(n, dtype=int)
        self._stops: list[dict[str, float]] = [{} for _ in range(n)]
        self._roots: list[int | None] = [None] * n
        self._indexes = [-1] * n
        self.episodes: list[Episode | None] = [None] * n
        """Each env's episode (trajectory, scenario, noise seed, drawn values)."""
        self._autoreset = np.zeros(n, dtype=bool)
        self._done = np.ones(n, dtype=bool)
        self._none = np.zeros(n, dtype=bool)  # (never written)
        self._any = {"noise": False, "velocity_noise": False, "disturbance": False, "offset": False}
        m = base.model
        shoulders = [m.joint(f"shoulder{i}").id for i in (1, 2, 3)]
        balls = [m.joint(f"rod{i}{s}_ball").id for i in (1, 2, 3) for s in "ab"]
        self._shoulder_low, self._shoulder_high = m.jnt_range[shoulders, 0], m.jnt_range[shoulders, 1]
        self._ball_cos2 = np.square(np.cos(m.jnt_range[balls, 1] / 2.0))
        self._ball_quat = (np.array([int(m.jnt_qposadr[j]) for j in balls])[:, None] + np.arange(4)).ravel()
        self._joint_names = [f"shoulder{i}" for i in (1, 2, 3)] + [m.joint(j).name for j in balls]
        platform = int(m.jnt_qposadr[m.joint("platform").id])
        self._platform = slice(platform, platform + 3)
        # Σ from MuJoCo's world (`deltasim.geometry.world_to_base`): (x, −y, h − z), as a multiply-add.
        self._base_sign, self._base_offset = np.array([1.0, -1.0, -1.0]), np.array([0.0, 0.0, base.geometry.base_height_m])

    # -- copies: the options and the seeding, not the models ----------------------------------------
    def __getstate__(self) -> dict[str, Any]:
        """What a copy or pickle keeps: the options and where each env's episodes stand (the models
        are rebuilt; episodes in progress are not carried: reset the copy)."""
        return {"args": self._args, "options": self.options.kwargs, "roots": list(self._roots), "indexes": list(self._indexes),
                "np_random": self.np_random.bit_generator.state if self._np_random is not None else None}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(**state["args"], **state["options"])  # type: ignore[misc]
        self._roots, self._indexes = list(state["roots"]), list(state["indexes"])
        if state["np_random"] is not None:
            self.np_random.bit_generator.state = state["np_random"]

    # -- episodes -----------------------------------------------------------------------------------
    def _plan(self, spec: Motion) -> tuple[np.ndarray, np.ndarray]:
        """(plan rows (n + 1, 28): the reference part of the observation and the computed-torque
        terms along it; t_s (n,)) of `spec`."""
        cached = self._plans.get(spec)
        if cached is not None:
            self._plans.move_to_end(spec)
            return cached
        base = self.plants.base
        reference = joint_reference(spec, base.kinematics, dt_s=self.dt)
        n = len(reference)
        plan = np.zeros((n + 1, 28))
        plan[:, _REFERENCE] = reference_rows(reference, self._obs_low, self._obs_high)
        if self.ctc is not None:
            terms = self._model.ctc_terms(self._parameters.values, planned_state(reference))
            plan[:n, _AMPLITUDE] = np.hypot(terms.sin_coef, terms.cos_coef)
            plan[:n, _PHASE] = np.arctan2(terms.cos_coef, terms.sin_coef)
            plan[:n, _OFFSET] = terms.offset
            plan[n, 19:28] = plan[n - 1, 19:28]
        plan.setflags(write=False)
        self._plans[spec] = cached = (plan, reference.t_s)
        if len(self._plans) > PLAN_CACHE:
            self._plans.popitem(last=False)
        return cached

    def _next(self, i: int, seed: int | None) -> tuple[int, int]:
        if seed is not None:
            self._roots[i], self._indexes[i] = int(seed), 0
        elif self._roots[i] is None:
            self._roots[i], self._indexes[i] = int(self.np_random.integers(2**63)), 0
        else:
            self._indexes[i] += 1
        return self._roots[i], self._indexes[i]  # type: ignore[return-value]

    def _reset_env(self, i: int, seed: int | None) -> dict[str, Any]:
        """Start env i's next episode (of `seed`, if given); its observation goes in `_obs[i]`; returns its info."""
        root, index = self._next(i, seed)
        self.episodes[i] = episode = self.sampler.draw(root, index)
        scenario = episode.scenario
        plan, t_s = self._plan(episode.trajectory)
        n = len(t_s)
        delay = scenario.delay.steps if scenario.delay is not None else 0
        if delay >= n:
            raise _fail("scenario", f"delay.steps {delay} is not shorter than the run ({n} control steps)")
        last = n if self.limit is None else min(n, self.limit * self.frame_skip)
        rows = last + 1
        if rows > self._table.shape[1]:  # a longer episode than any before (no step limit)
            grown = _plan_table(self.num_envs, rows)
            grown[:, : self._table.shape[1]] = self._table
            self._table = grown
        table = self._table[i]
        table[:rows, :28] = plan[:rows]
        table[:rows, 28:] = 0.0
        measured_rows = min(rows, n)
        if scenario.noise is not None:
            position, velocity = scenario.sensor_noise(n, self.dt, episode.noise_seed)
            table[:measured_rows, _NOISE], table[:measured_rows, _VELOCITY_NOISE] = position[:measured_rows], velocity[:measured_rows]
            self._any["noise"] |= bool(np.any(position))
            self._any["velocity_noise"] |= bool(np.any(velocity))
        if scenario.disturbance is not None:
            table[:measured_rows, 34] = scenario.disturbance_nm(t_s[:measured_rows])[:, 0]
            self._any["disturbance"] |= bool(np.any(table[:measured_rows, 34]))
        if self.ctc is not None:
            self._any["offset"] |= bool(np.any(plan[:, _OFFSET]))
            self.ctc.set_mismatch(i, scenario.mismatch)
            self.ctc.reset_runs(np.array([i]))
        try:
            self.plants.set_variants([i], [plant_variant(scenario)])
        except DeltaSimError as exc:
            raise _fail("randomize", str(exc)) from None
        start = tuple(plan[0, 10:13])  # the reference position at t = 0 (columns of p within the plan)
        if start not in self._starts:
            self._starts[start] = self.plants.start_state(np.array(start))
        self.plants.reset_runs(np.array([i]), self._starts[start])
        self.sensors.set_run(i, scenario)
        self.actuators.set_run(i, scenario)
        self._k[i], self._n[i], self._last[i], self._calls[i] = 0, n, last, 0
        self._rows[i] = table[0]
        self._applied[i] = 0.0
        for sums in self._sums.values():
            sums[i] = 0.0
        self._steps[i] = 0
        self._stops[i] = {}
        measured, measured_dot = self.sensors.measure(self.plants.alpha, self.plants.alpha_dot, self._column(_NOISE, "noise"),
                                                      self._column(_VELOCITY_NOISE, "velocity_noise"), self._measured, True)
        self._measured[i], self._measured_dot[i] = measured[i], measured_dot[i]
        self._obs[i] = self._observe(np.concatenate((measured[i], measured_dot[i], table[0, _REFERENCE]))[None])[0]
        self._done[i] = False
        info: dict[str, Any] = {"step": 0, "episode": index, "trajectory": episode.trajectory.name, "steps": n,
                                "noise_seed": episode.noise_seed}
        if episode.randomized:
            info["randomized"] = dict(episode.randomized)
        return info

    def _column(self, columns: slice, flag: str) -> np.ndarray | None:
        return self._rows[:, columns] if self._any[flag] else None

    def _observe(self, observation: np.ndarray) -> np.ndarray:
        np.minimum(np.maximum(observation, self._obs_low, out=observation), self._obs_high, out=observation)  # np.clip, without its wrappers
        if not np.isfinite(observation).all():
            np.nan_to_num(observation, copy=False, nan=0.0)
        return observation.astype(self._dtype)

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode in every env (or those of ``options["reset_mask"]``): env i with seed
        ``seed + i`` (or ``seed[i]``), without a seed its next episode."""
        if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            super().reset(seed=int(seed))
            seeds: list[int | None] = [int(seed) + i for i in range(self.num_envs)]
        elif seed is None:
            seeds = [None] * self.num_envs
        else:
            seeds = list(seed)  # type: ignore[arg-type]
            if len(seeds) != self.num_envs:
                raise ConfigError(f"{ENV_ID}: reset(seed=...) takes one seed or {self.num_envs}, got {len(seeds)}")
        options = dict(options or {})
        unknown = sorted(set(options) - {"trajectory", "reset_mask"})
        if unknown:
            raise ConfigError(f"{ENV_ID}: unknown reset option(s) {', '.join(map(str, unknown))}; valid: trajectory, reset_mask")
        if "trajectory" in options:
            self.sampler = self.sampler.with_trajectory(check_trajectory(options["trajectory"], self.plants.base.kinematics))
        mask = np.ones(self.num_envs, dtype=bool) if options.get("reset_mask") is None else np.asarray(options["reset_mask"], dtype=bool)
        if mask.shape != (self.num_envs,):
            raise ConfigError(f"{ENV_ID}: reset_mask must be {self.num_envs} booleans, got shape {mask.shape}")
        infos: dict[str, Any] = {}
        for i in np.flatnonzero(mask):
            infos = self._add_info(infos, self._reset_env(int(i), seeds[i]), int(i))
        self._autoreset[mask] = False
        return self._obs.copy(), infos

    # -- the step of every env ----------------------------------------------------------------------
    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Apply each env's action for `frame_skip` control periods (see the module docstring for autoreset)."""
        n_envs = self.num_envs
        try:
            a = np.array(actions, dtype=float)  # a copy: the caller's array is left alone
        except (TypeError, ValueError):  # text, None, ragged lists ...
            raise ConfigError(f"{ENV_ID}: actions are numbers, shape ({n_envs}, 3), got {_brief(actions)}") from None
        if a.shape != (n_envs, 3):
            raise ConfigError(f"{ENV_ID}: actions are three torques per env, shape ({n_envs}, 3), got {a.shape}")
        resetting = self._autoreset.copy() if self.autoreset_mode == AutoresetMode.NEXT_STEP else np.zeros(n_envs, dtype=bool)
        if np.any(self._done & ~resetting):
            raise gymnasium.error.ResetNeeded(f"{ENV_ID}: env(s) {np.flatnonzero(self._done & ~resetting).tolist()} ended: reset them")
        bad = None if math.isfinite(float(a.sum())) else ~np.isfinite(a).all(axis=1)
        if bad is not None:  # an infinite action ends its episode as NaN does (below), not clipped to the limit
            kept = a[bad]
        np.clip(a, -self._box, self._box, out=a)
        if bad is not None:
            a[bad] = kept
        rewards, terminated, truncated, reasons = self._control_step(a, resetting)
        frozen = resetting | terminated | truncated
        for _ in range(self.frame_skip - 1):  # the same action held; an env that ended within the step waits
            if frozen.all():
                break
            more, te, tr, why = self._control_step(a, frozen)
            rewards += more
            terminated |= te
            truncated |= tr
            reasons.update(why)
            frozen |= te | tr
        self._calls += ~resetting
        if self.limit is not None:  # the step limit counts step calls, as Gymnasium's TimeLimit does
            truncated |= ~resetting & (self._calls >= self.limit)
        return self._finish_step(rewards, terminated, truncated, reasons, resetting)

    @np.errstate(over="ignore", invalid="ignore")  # a diverging state's inf/NaN are why its episode ends
    def _control_step(self, a: np.ndarray, resetting: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[int, str]]:
        """One control period of every env not in `resetting` (those keep their state and observation,
        reward 0) under the clipped actions `a`: (rewards, terminated, truncated at the trajectory's
        end, {env: reason})."""
        n_envs, o = self.num_envs, self.options
        if self.frame_skip > 1:  # the step's action is used again
            a = a.copy()
        if math.isfinite(float(a.sum())):  # the usual step: every action finite
            bad_action = self._none
        else:
            bad_action = ~np.isfinite(a).all(axis=1) & ~resetting
        reasons: dict[int, str] = {}
        for r, action in zip(np.flatnonzero(bad_action).tolist(), a[bad_action]):
            reasons[r] = self._bad_action_reason(r, action)
        skipped = bad_action | resetting
        any_skipped = bool(skipped.any())
        if any_skipped:
            a[skipped] = 0.0
        if self._scale is not None:
            a *= self._scale
        k, rows = self._k, self._rows
        measured, measured_dot = self._measured, self._measured_dot
        if self.ctc is not None:
            torque = self.ctc.torque(measured, measured_dot, rows[:, 1:4], rows[:, 4:7], rows[:, 7:10], rows[:, _AMPLITUDE], rows[:, _PHASE],
                                     rows[:, _OFFSET] if self._any["offset"] else None)
            torque += a
        else:
            torque = a
        applied = self.actuators.apply(k, torque, self._applied)
        ctrl = applied + rows[:, _DISTURBANCE] if self._any["disturbance"] else applied
        if any_skipped:
            ctrl = np.where(skipped[:, None], 0.0, ctrl)
        plants = self.plants
        qpos = plants.qpos  # state k (a view, valid until the next step)
        alpha, alpha_dot = plants.alpha, plants.alpha_dot
        stepped = ~skipped
        at_stop = self._at_stops(alpha, qpos)
        plants.step(ctrl)

        # The envelope of step k, screened for all envs at once; the loop's own check where the screen fails.
        ends = plants.loop_ends.reshape(n_envs, -1, 6)
        gap = ends[..., :3] - ends[..., 3:]
        closure_m2 = np.einsum("ijk,ijk->i", gap, gap)
        torque_nm2 = np.einsum("ij,ij->i", torque, torque)
        suspect = stepped & ~((torque_nm2 <= SCREEN_TORQUE_NM2) & (closure_m2 <= SCREEN_CLOSURE_M2) & np.isfinite(alpha).all(axis=1)
                              & plants.time_ok)
        for i in np.flatnonzero(suspect):
            closure_mm = np.sqrt(np.max(np.einsum("jk,jk->j", gap[i], gap[i]))) * 1e3
            failure = first_failure(rows[i:i + 1, 0], alpha[i:i + 1], torque[i:i + 1], np.array([closure_mm]), not plants.time_ok[i])
            if failure is not None:
                reasons[int(i)] = failure[1]
        diverged = np.zeros(n_envs, dtype=bool)
        diverged[list(reasons)] = True
        diverged &= ~bad_action
        if at_stop is not None:
            for i, j in zip(*np.nonzero(at_stop & stepped[:, None])):
                self._stops[int(i)].setdefault(self._joint_names[int(j)], float(rows[i, 0]))
            if o.terminate_at_stop:
                for i in np.flatnonzero(at_stop.any(axis=1) & stepped & ~diverged):
                    if self._stops[int(i)]:
                        joint, t = next(iter(sorted(self._stops[int(i)].items(), key=lambda item: (item[1], item[0]))))
                        reasons[int(i)] = f"{joint} reached its mechanical stop at t = {t:.3f} s"
        counted = stepped & ~diverged  # the sums of eq. (43)-(46) take step k unless it left the envelope
        self._add_sums(counted, rows, alpha, alpha_dot, applied, qpos)
        self._applied = np.where(stepped[:, None], applied, self._applied) if any_skipped else applied.copy()

        # State k + 1: the reward, the next rows, the measurement.
        k = self._k = k + stepped
        alpha1, alpha_dot1 = plants.alpha, plants.alpha_dot
        rows = self._rows = self._table[self._runs, np.minimum(k, self._last)]
        e, e_dot = alpha1 - rows[:, 1:4], alpha_dot1 - rows[:, 4:7]
        wq, wv, wt = o.weights_rad
        cost = wq * np.einsum("ij,ij->i", e, e) + wv * np.einsum("ij,ij->i", e_dot, e_dot) + wt * torque_nm2
        rewards = np.where(cost <= o.max_step_cost, -cost, -o.max_step_cost)
        terminated = np.zeros(n_envs, dtype=bool)
        terminated[list(reasons)] = True
        terminated |= bad_action
        truncated = stepped & ~terminated & (k >= self._n)  # the trajectory's end
        rewards[terminated] -= o.termination_penalty
        rewards[bad_action] = -o.max_step_cost - o.termination_penalty
        rewards[resetting] = 0.0
        new_measured, new_measured_dot = self.sensors.measure(alpha1, alpha_dot1, self._column(_NOISE, "noise"),
                                                              self._column(_VELOCITY_NOISE, "velocity_noise"), measured, False)
        past_grid = stepped & (k >= self._n)  # no measurement exists past the run's grid: the true state
        if past_grid.any():
            new_measured[past_grid], new_measured_dot[past_grid] = alpha1[past_grid], alpha_dot1[past_grid]
        keep = skipped
        if any_skipped:  # envs that did not step keep their measurement (and observation)
            new_measured[keep], new_measured_dot[keep] = measured[keep], measured_dot[keep]
        self._measured, self._measured_dot = new_measured, new_measured_dot
        observation = np.empty((n_envs, OBSERVATION_SIZE))
        observation[:, :3], observation[:, 3:6], observation[:, 6:] = new_measured, new_measured_dot, rows[:, _REFERENCE]
        observation = self._observe(observation)
        if any_skipped:
            observation[keep] = self._obs[keep]
        self._obs = observation
        return rewards, terminated, truncated, reasons

    def _finish_step(self, rewards: np.ndarray, terminated: np.ndarray, truncated: np.ndarray, reasons: dict[int, str],
                     resetting: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """The infos of a step and the autoresets."""
        n_envs, k, observation = self.num_envs, self._k, self._obs
        infos: dict[str, Any] = {"step": k.copy(), "_step": np.ones(n_envs, dtype=bool)}
        ended = terminated | truncated
        final: dict[str, Any] = {}
        for i in np.flatnonzero(ended):
            final = self._add_info(final, self._final_info(int(i), reasons.get(int(i)) if terminated[i] else None), int(i))
        if self.autoreset_mode == AutoresetMode.SAME_STEP:
            if ended.any():
                final["step"], final["_step"] = k.copy(), ended.copy()
                final_obs = np.full(n_envs, None, dtype=object)
                for i in np.flatnonzero(ended):
                    final_obs[i] = observation[i].copy()
                infos["final_obs"], infos["_final_obs"] = final_obs, ended.copy()
                infos["final_info"], infos["_final_info"] = final, ended.copy()
                for i in np.flatnonzero(ended):
                    infos = self._add_info(infos, self._reset_env(int(i), None), int(i))
                observation = self._obs
        else:
            infos.update(final)
            for i in np.flatnonzero(resetting):
                infos = self._add_info(infos, self._reset_env(int(i), None), int(i))
            if resetting.any():
                observation = self._obs
                terminated[resetting] = truncated[resetting] = False
            if self.autoreset_mode == AutoresetMode.NEXT_STEP:
                self._autoreset = ended
            self._done |= ended
        return observation.copy(), rewards, terminated, truncated, infos

    def _bad_action_reason(self, i: int, action: np.ndarray) -> str:
        k = int(self._k[i])
        return f"action {np.array2string(action, precision=4)} is not finite at step {k} (t = {k * self.dt:.3f} s)"

    def _at_stops(self, alpha: np.ndarray, qpos: np.ndarray) -> np.ndarray | None:
        """(N, 9) True where a shoulder (α outside its range) or a ball joint (beyond its cone) is at
        its stop in state k; None when none is."""
        shoulders = (alpha < self._shoulder_low) | (alpha > self._shoulder_high)
        w = qpos.take(self._ball_quat[::4], axis=1)  # the balls' quaternions' scalar parts (N, 6)
        w *= w
        # MuJoCo keeps the quaternions unit (to rounding), so a ball whose w² clears cos²(cone/2) by
        # 1e-9 is inside its cone: the exact test (with |q|²) runs only when one comes near.
        if not (shoulders.any() or (w < self._ball_cos2 * (1.0 + 1e-9)).any()):
            return None
        q = qpos.take(self._ball_quat, axis=1).reshape(len(qpos), -1, 4)  # (N, 6, 4)
        balls = np.square(q[..., 0]) < self._ball_cos2 * np.einsum("...i,...i", q, q)
        return np.concatenate((shoulders, balls), axis=1)

    def _add_sums(self, counted: np.ndarray, rows: np.ndarray, alpha: np.ndarray, alpha_dot: np.ndarray, applied: np.ndarray,
                  qpos: np.ndarray) -> None:
        w = counted[:, None]
        position_mm = (qpos[:, self._platform] * self._base_sign + self._base_offset) * 1e3
        error = rows[:, 1:7] - np.concatenate((alpha, alpha_dot), axis=1)  # joint and rate errors (rad, rad/s)
        np.degrees(error, out=error)
        error *= error
        joint = error[:, :3]
        position = rows[:, 10:13] * 1e3 - position_mm
        position *= position
        every = bool(counted.all())
        s = self._sums
        s["position"] += position if every else np.where(w, position, 0.0)
        s["joint"] += joint if every else np.where(w, joint, 0.0)
        s["torque"] += applied * applied if every else np.where(w, applied * applied, 0.0)
        s["tracking"] += joint + error[:, 3:] if every else np.where(w, joint + error[:, 3:], 0.0)
        self._steps += counted

    def _final_info(self, i: int, reason: str | None) -> dict[str, Any]:
        info: dict[str, Any] = {}
        if reason is not None:
            info["termination"] = reason
        steps = int(self._steps[i])
        info["indexes"] = performance_indexes_from_sums({key: value[i] for key, value in self._sums.items()}, steps) if steps else {}
        info["mechanical_stops"] = dict(sorted(self._stops[i].items()))
        return info

    def close_extras(self, **kwargs: Any) -> None:
        self._plans.clear()

