"""The plant inside the FMU: `DeltaPlant` advanced over communication steps, checked, saved, logged.

`FmuPlant` is everything the FMU does, without FMI: the slave (`deltasim.fmu.slave`) only maps
FMI calls onto it, so it is tested directly and through an importer. Per communication step
``[t, t + h)``:

1. the step is checked: ``h`` a whole number ≥ 1 of MuJoCo's 1 ms steps (within 10⁻⁶ of one), ``t``
   the FMU's own time, the torque inputs finite and within ±`TORQUE_LIMIT_NM`; otherwise the step
   is *refused* (a message, the state untouched);
2. the plant steps ``h / 1 ms`` times with the input torque held (zero-order hold), plus the
   scenario's disturbance at each 1 ms step's absolute time, exactly as ``deltasim run`` applies it;
3. every physics step is checked against ``deltasim run``'s envelope (loop-closure error above
   `LOOP_CLOSURE_LIMIT_M`, a non-finite state, MuJoCo resetting an unstable simulation): a
   *failure* stops the FMU (every later step is refused with the same message) until a saved
   state is restored.

The outputs at a communication point are the state there: joint angles and velocities from
MuJoCo's state, the platform position from the free joint's pose, and the loop-closure error from
MuJoCo's position stage (`mj_fwdPosition`, evaluated only when the importer reads it; it changes
nothing the next step computes: checked bit for bit in the tests).

State save and restore copy MuJoCo's full integration state (`mj_getState` with
``mjSTATE_INTEGRATION``: time, positions, velocities, controls, solver warm start...) and the
FMU's own (step count, inputs, failure, joints at their stops, MuJoCo's warning counters), so a
rollback repeats the same steps bit for bit.

The optional MCAP log (`RunLogWriter`, the format of ``deltasim run``) has one row per 1 ms physics
step: the state at the start of the step and the torques applied during it. The reference and the
measurement belong to the importing controller: those fields are NaN. Rows are written in blocks
as the run goes, except the rows after the oldest saved state that is still alive (at most
`MAX_HELD_STEPS`): a rollback drops them from the log, so the log stays one consistent run. A
rollback to before rows already written closes the log, marked incomplete, saying so.
"""

from __future__ import annotations

import dataclasses
import json
import math
import platform as _platform
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from deltasim import __version__
from deltasim.effects import Payload
from deltasim.errors import ConfigError, user_file
from deltasim.fmu.manifest import MODEL_FOLDER, FmuManifest
from deltasim.fmu.variables import MODEL_IDENTIFIER
from deltasim.geometry import DeltaGeometry
from deltasim.logs import RunLogWriter
from deltasim.plant import (
    DeltaPlant,
    loop_closure_from_violation,
    loop_force_from_efc,
    plant_for,
    platform_position_from_pose,
    platform_tilt_from_pose,
)
from deltasim.record import FIELDS, TIME_FIELD
from deltasim.scenarios import Scenario
from deltasim.simulate import LOOP_CLOSURE_LIMIT_M, TORQUE_LIMIT_NM, first_failure

__all__ = [
    "LOG_BLOCK_STEPS",
    "MAX_HELD_STEPS",
    "PHYSICS_STEP_S",
    "STEP_TOLERANCE",
    "FmuPlant",
    "PlantParameters",
    "SavedState",
]

PHYSICS_STEP_S = 0.001
"""MuJoCo's step in the model (checked against the compiled model): the FMU's time quantum."""
STEP_TOLERANCE = 1e-6
"""How far (in physics steps) a communication step or point may be from a whole number of them."""
LOG_BLOCK_STEPS = 100
"""Rows converted and written together (as ``deltasim run`` does)."""
MAX_HELD_STEPS = 60_000
"""Rows held back from the log for a possible rollback, at most (60 s: about 30 MB)."""
STATE_FORMAT = "deltasim-fmu-state/1"

_LIMIT_M2 = LOOP_CLOSURE_LIMIT_M**2
_ZERO3 = np.zeros(3)
_ZERO3.setflags(write=False)
LOGGED_FIELDS = ("alpha_rad", "alpha_dot_rad_s", "platform_position_mm", "loop_closure_error_mm", "platform_tilt_deg",
                 "loop_force_n", "motor_power_w", "torque_nm", "applied_torque_nm", "disturbance_nm")
"""Fields of `deltasim.record.FIELDS` an FMU log fills; every other one (the reference, the
controller's measurement) is NaN: only the importing controller knows them."""


@dataclass(frozen=True)
class PlantParameters:
    """The FMU's parameters, as the importer set them before initialisation."""

    start_position_mm: tuple[float, float, float]
    payload_kg: float
    log_path: str = ""
    start_time_s: float = 0.0
    """The experiment's start time (``fmi2SetupExperiment``): time is absolute, as the disturbance's."""


class SavedState:
    """One FMU state (``fmi2GetFMUstate``): MuJoCo's integration state and the FMU's own."""

    __slots__ = ("__weakref__", "at_stops", "bad_qacc", "failure", "model_sha256", "mujoco", "step", "torque", "warnings")

    def __init__(self, mujoco_state: np.ndarray, warnings: np.ndarray, step: int, torque: np.ndarray, failure: str | None,
                 at_stops: frozenset[str], model_sha256: str, bad_qacc: int = 0):
        self.mujoco, self.warnings, self.step, self.torque = mujoco_state, warnings, step, torque
        self.failure, self.at_stops, self.model_sha256, self.bad_qacc = failure, at_stops, model_sha256, bad_qacc

    def to_bytes(self) -> bytes:
        """A self-describing serialisation (``fmi2SerializeFMUstate``); floats round-trip exactly."""
        return json.dumps({
            "format": STATE_FORMAT, "model_sha256": self.model_sha256, "step": self.step, "failure": self.failure,
            "at_stops": sorted(self.at_stops), "torque": self.torque.tolist(), "mujoco": self.mujoco.tolist(),
            "warnings": self.warnings.tolist(), "bad_qacc": self.bad_qacc,
        }).encode()

    @classmethod
    def from_bytes(cls, data: bytes) -> SavedState:
        """Read `to_bytes` output back; ValueError if it is not one."""
        try:
            d = json.loads(bytes(data).decode())
            if not isinstance(d, dict) or d.get("format") != STATE_FORMAT:
                raise ValueError("not a serialised deltasim FMU state")
            return cls(np.asarray(d["mujoco"], float), np.asarray(d["warnings"], np.int64), int(d["step"]),
                       np.asarray(d["torque"], float), d["failure"], frozenset(d["at_stops"]), str(d["model_sha256"]),
                       int(d.get("bad_qacc", 0)))
        except (KeyError, TypeError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"not a serialised deltasim FMU state: {exc}") from None


class FmuPlant:
    """The robot an FMU instance simulates, from its manifest and parameters.

    Parameters
    ----------
    resources
        The FMU's resources folder (the model is its `MODEL_FOLDER`).
    manifest
        Read and checked by `deltasim.fmu.manifest.read_manifest`.
    parameters
        Start position, payload, log path and start time.
    instance_name
        The importer's name for the instance (recorded in the log).

    Raises
    ------
    DeltaSimError
        If the start position cannot be reached, the payload is negative, the model's time step
        is not `PHYSICS_STEP_S`, or the log cannot be created.
    """

    def __init__(self, resources: str | Path, manifest: FmuManifest, parameters: PlantParameters,
                 instance_name: str = MODEL_IDENTIFIER):
        self.manifest, self.parameters = manifest, parameters
        geometry = DeltaGeometry.from_dict(manifest.geometry)
        scenario = Scenario.from_dict(manifest.scenario, where="the FMU's scenario")
        payload_kg = float(parameters.payload_kg)
        if not (math.isfinite(payload_kg) and payload_kg >= 0):
            raise ConfigError(f"payload_mass must be >= 0 kg, got {payload_kg!r}")
        offset = scenario.payload.com_offset_mm if scenario.payload is not None else (0.0, 0.0, 0.0)
        self.scenario = dataclasses.replace(scenario, payload=Payload(payload_kg, offset) if payload_kg > 0 else None)
        self.plant: DeltaPlant = plant_for(self.scenario, geometry, model_dir=Path(resources) / MODEL_FOLDER)
        model = self.plant.model
        if abs(model.opt.timestep - PHYSICS_STEP_S) > 1e-12:
            raise ConfigError(f"the model's time step is {model.opt.timestep} s; the FMU steps MuJoCo at {PHYSICS_STEP_S} s")
        start = np.asarray(parameters.start_position_mm, float)
        if start.shape != (3,) or not np.all(np.isfinite(start)):
            raise ConfigError(f"start_position must be three finite numbers (mm), got {parameters.start_position_mm!r}")
        self.plant.reset(start / 1e3)  # WorkspaceError when the robot cannot be there
        self.start_time_s = float(parameters.start_time_s)
        self.step = 0
        """Physics steps taken since the start (the FMU's time is start_time_s + step · 1 ms)."""
        self.torque_nm = np.zeros(3)
        """The inputs, held over the next communication step."""
        self.failure: str | None = None
        self._at_stops: frozenset[str] = frozenset()
        self._bad_qacc = 0
        self._generation = 0  # changes with every state change: keys the lazily computed outputs
        self._position_cache: tuple[int, np.ndarray] = (-1, np.zeros(3))
        self._closure_cache: tuple[int, float] = (-1, math.nan)
        self._state_size = self.plant.state_size()
        self.model_sha256 = manifest.model_sha256
        self._log: _FmuLog | None = None
        if parameters.log_path:
            path = Path(parameters.log_path).expanduser()
            with user_file(path, "create the FMU's log"):
                self._log = _FmuLog(path, self._metadata(instance_name), self.plant)

    # -- time ----------------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        """The FMU's time: start time + steps · 1 ms (absolute, as the disturbance's)."""
        return self.start_time_s + self.step * PHYSICS_STEP_S

    def _time_of(self, step: int) -> float:
        return self.start_time_s + step * PHYSICS_STEP_S

    # -- outputs -------------------------------------------------------------------------------
    @property
    def alpha_rad(self) -> np.ndarray:
        """Joint angles at the current communication point (a live view)."""
        return self.plant.alpha_view

    @property
    def alpha_dot_rad_s(self) -> np.ndarray:
        return self.plant.alpha_dot_view

    def position_mm(self) -> np.ndarray:
        """Platform centre in Σ (mm) at the current communication point."""
        key, value = self._position_cache
        if key != self._generation:
            value = self.plant.platform_position_m() * 1e3
            self._position_cache = (self._generation, value)
        return value

    def loop_closure_error_mm(self) -> float:
        """Largest loop opening (mm) of the current state (MuJoCo's position stage, computed on demand)."""
        key, value = self._closure_cache
        if key != self._generation:
            value = self.plant.loop_closure_now_m() * 1e3
            self._closure_cache = (self._generation, value)
        return value

    # -- stepping ------------------------------------------------------------------------------
    def refusal(self, t_s: float, h_s: float) -> str | None:
        """Why a communication step [t_s, t_s + h_s) cannot be taken now (None if it can)."""
        if self.failure is not None:
            return f"the FMU stopped at an earlier error and takes no more steps until a saved state is restored: {self.failure}"
        if not (math.isfinite(h_s) and h_s > 0):
            return f"communication step size {h_s!r} s: it must be a positive whole multiple of the {PHYSICS_STEP_S * 1e3:g} ms physics step"
        n = round(h_s / PHYSICS_STEP_S)
        if n < 1 or abs(h_s / PHYSICS_STEP_S - n) > STEP_TOLERANCE * max(1, n):
            return (f"communication step size {h_s * 1e3:.9g} ms is not a whole multiple of the {PHYSICS_STEP_S * 1e3:g} ms physics step "
                    "MuJoCo runs at inside the FMU (use 1 ms, 2 ms, 5 ms...)")
        if not (math.isfinite(t_s) and abs(t_s - self.time_s) <= STEP_TOLERANCE * PHYSICS_STEP_S * max(1.0, abs(t_s))):
            return (f"communication point t = {t_s!r} s differs from the FMU's time {self.time_s!r} s "
                    "(a master steps an FMU from where it is, or restores a saved state first)")
        torque = self.torque_nm.tolist()
        if not all(abs(tau) <= TORQUE_LIMIT_NM for tau in torque):  # NaN fails the comparison too
            if not all(math.isfinite(tau) for tau in torque):
                return f"torque inputs {torque} N·m are not finite at t = {t_s:.3f} s"
            return (f"torque inputs {torque} N·m exceed ±{TORQUE_LIMIT_NM:g} N·m at t = {t_s:.3f} s "
                    "(deltasim's runaway-torque limit)")
        return None

    def advance(self, t_s: float, h_s: float) -> str | None:
        """Take the communication step [t_s, t_s + h_s) with the held torque inputs.

        Returns None when done, else why not: a refusal (the state untouched, `refusal`) or a
        failure of the physics (then `failure` is set and the log, if any, is closed incomplete).
        """
        refused = self.refusal(t_s, h_s)
        if refused is not None:
            return refused
        n = round(h_s / PHYSICS_STEP_S)
        plant, log = self.plant, self._log
        step, loop_rows, torque, alpha_view = plant.step, plant.loop_rows, self.torque_nm.copy(), plant.alpha_view
        disturbance = self._disturbance(self.step, n)
        zero = _ZERO3
        self._generation += 1
        for i in range(n):
            k = self.step
            alpha_before = alpha_view.copy()
            if log is not None:
                log.record_start(k, self._time_of(k), plant)
            applied = torque if disturbance is None else torque + disturbance[i]
            step(applied)
            violation, force, moved = loop_rows()
            if log is not None:
                log.record_step(violation, force, torque, zero if disturbance is None else disturbance[i])
            if moved or self._at_stops:
                self._note_stops(k)
            self.step = k + 1
            squared = float(violation @ violation)
            reset = plant.bad_acceleration_resets() > self._bad_qacc
            if not squared <= _LIMIT_M2 or reset:  # NaN fails the comparison too
                closure_mm = float(loop_closure_from_violation(violation)) * 1e3
                found = first_failure(np.array([self._time_of(k)]), alpha_before[None], torque[None], np.array([closure_mm]), reset)
                if found is not None:
                    return self._fail(k, found[1])
        alpha_dot_view = plant.alpha_dot_view
        if not math.isfinite(float(alpha_view @ alpha_view) + float(alpha_dot_view @ alpha_dot_view)):  # inf too: diverged
            return self._fail(self.step, f"state became NaN at t = {self.time_s:.3f} s")
        if log is not None:
            log.flush(self.step)
        return None

    def _disturbance(self, first: int, n: int) -> np.ndarray | None:
        """The scenario's disturbance at steps first..first+n-1 (N·m, (n, 3)), None while it is zero."""
        d = self.scenario.disturbance
        if d is None:
            return None
        t0, t1 = self._time_of(first), self._time_of(first + n - 1)
        if t1 < d.start_s - 1e-9 or t0 >= d.start_s + d.duration_s:
            return None
        times = self.start_time_s + (first + np.arange(n)) * PHYSICS_STEP_S
        return self.scenario.disturbance_nm(times)

    def _note_stops(self, k: int) -> None:
        now = frozenset(self.plant.at_stops())
        if self._log is not None:
            for joint in sorted(now - self._at_stops):
                self._log.event(k, self._time_of(k), joint)
        self._at_stops = now

    def _fail(self, k: int, message: str) -> str:
        """Stop at step k (its row and later ones are not logged): the FMU takes no more steps."""
        self.failure = message
        if self._log is not None:
            self._log.close(complete=False, reason=message, upto=k)
        return message

    # -- state -----------------------------------------------------------------------------------
    def save_state(self) -> SavedState:
        """A copy of the whole state (MuJoCo's integration state and the FMU's own)."""
        buffer, warnings = self.plant.get_state()
        state = SavedState(buffer, warnings, self.step, self.torque_nm.copy(), self.failure, self._at_stops,
                           self.model_sha256, self._bad_qacc)
        if self._log is not None:
            self._log.hold(state)
        return state

    def restore_state(self, state: Any) -> str | None:
        """Go back (or forward) to a saved state; None when done, else why not (the state unchanged)."""
        if not isinstance(state, SavedState):
            return f"fmi2SetFMUstate was given {type(state).__name__}, not a state of this FMU"
        if state.model_sha256 != self.model_sha256 or state.mujoco.shape != (self._state_size,):
            return "fmi2SetFMUstate was given the state of another FMU (another robot model)"
        self.plant.set_state(state.mujoco, state.warnings)
        self.step, self.failure, self._at_stops, self._bad_qacc = state.step, state.failure, state.at_stops, state.bad_qacc
        self.torque_nm[:] = state.torque
        self._generation += 1
        if self._log is not None:
            self._log.rewind(state.step, self._time_of(state.step))
        return None

    # -- the end -----------------------------------------------------------------------------------
    def terminate(self) -> None:
        """fmi2Terminate: write what is held and close the log (complete unless the FMU failed)."""
        if self._log is not None:
            self._log.close(complete=self.failure is None, reason=self.failure or "", upto=self.step)

    def abandon(self, reason: str) -> None:
        """The instance goes away without fmi2Terminate (freed, reset): close the log incomplete.

        Called by a finalizer, so it never raises: a log it cannot close stays readable, marked
        as never closed."""
        if self._log is not None:
            try:
                self._log.close(complete=False, reason=reason, upto=self.step)
            except Exception:  # nowhere to report it from a finalizer
                pass

    @property
    def log_note(self) -> str | None:
        """A note for the importer about the log (e.g. it was closed by a rollback), once."""
        return self._log.take_note() if self._log is not None else None

    def _metadata(self, instance_name: str) -> dict:
        m = self.manifest
        return {
            "run": Path(self.parameters.log_path).stem,
            "controller": "fmu-importer",
            "scenario": self.scenario.to_dict(),
            "geometry": self.plant.geometry.to_dict(),
            "control_period_s": PHYSICS_STEP_S,
            "fmu": {
                "model_identifier": MODEL_IDENTIFIER, "instance": instance_name, "model_sha256": m.model_sha256, "robot": m.robot,
                "exported_scenario": m.exported_scenario, "left_to_controller": list(m.left_to_controller),
                "start_position_mm": list(self.parameters.start_position_mm), "payload_kg": float(self.parameters.payload_kg),
                "start_time_s": self.start_time_s, "not_logged": [f.name for f in FIELDS if f.name not in LOGGED_FIELDS],
                "note": "one row per 1 ms physics step; the reference and the controller's measurement are the importer's (NaN here)",
            },
            "versions": {"deltasim": __version__, "mujoco": mujoco.__version__, "numpy": np.__version__,
                         "python": _platform.python_version()},
        }


class _FmuLog:
    """The FMU's run log: raw rows per physics step, converted and written per block; rows after the
    oldest live saved state are held back so that a rollback can drop them."""

    def __init__(self, path: Path, metadata: dict, plant: DeltaPlant, capacity: int = 4 * LOG_BLOCK_STEPS):
        self.writer = RunLogWriter(path, metadata)
        self.plant = plant
        self._n_loop = plant.loop_violation_view.size
        self._allocate(capacity)
        self.first = 0
        """Global step index of buffer row 0 (every step before it is written)."""
        self.count = 0
        self._events: list[tuple[int, float, str]] = []
        self._holds: weakref.WeakSet[SavedState] = weakref.WeakSet()
        self.closed = False
        self._note: str | None = None

    def _allocate(self, capacity: int, keep: int = 0) -> None:
        n_loop = self._n_loop
        shapes = {"time": (), "alpha": (3,), "alpha_dot": (3,), "pose": (7,), "torque": (3,), "disturbance": (3,),
                  "violation": (n_loop,), "force": (n_loop,)}
        old = getattr(self, "_rows", None)
        self._rows = {name: np.empty((capacity, *shape)) for name, shape in shapes.items()}
        if old is not None and keep:
            for name, array in self._rows.items():
                array[:keep] = old[name][:keep]
        self._capacity = capacity

    def record_start(self, k: int, t_s: float, plant: DeltaPlant) -> None:
        """Row k's state (at the start of step k)."""
        if self.closed:
            return
        i = self.count
        if i == self._capacity:
            self._allocate(2 * self._capacity, keep=i)
        rows = self._rows
        rows["time"][i] = t_s
        rows["alpha"][i] = plant.alpha_view
        rows["alpha_dot"][i] = plant.alpha_dot_view
        rows["pose"][i] = plant.platform_pose_view

    def record_step(self, violation: np.ndarray, force: np.ndarray, torque: np.ndarray, disturbance: np.ndarray) -> None:
        """The rest of row k, as MuJoCo computed it while stepping."""
        if self.closed:
            return
        i, rows = self.count, self._rows
        rows["violation"][i] = violation
        rows["force"][i] = force
        rows["torque"][i] = torque
        rows["disturbance"][i] = disturbance
        self.count = i + 1

    def event(self, k: int, t_s: float, joint: str) -> None:
        if not self.closed:
            self._events.append((k, t_s, joint))

    def hold(self, state: SavedState) -> None:
        """Keep the rows after `state` unwritten while it is alive (a rollback may return to it)."""
        if not self.closed:
            self._holds.add(state)

    def flush(self, end: int) -> None:
        """Write the rows before the oldest live saved state (at most `MAX_HELD_STEPS` held), in blocks."""
        if self.closed or self.count == 0:
            return
        boundary = max(min([end, *(s.step for s in self._holds)]), end - MAX_HELD_STEPS, self.first)
        if boundary - self.first >= LOG_BLOCK_STEPS:
            self._write(boundary - self.first)

    def _write(self, m: int) -> None:
        if m <= 0:
            return
        r, geometry = self._rows, self.plant.geometry
        last = self.first + m
        for _k, t, joint in [e for e in self._events if e[0] < last]:
            self.writer.write_event(t, "mechanical_stop", f"{joint} reached its mechanical stop at t = {t:.3f} s", joint=joint)
        self._events = [e for e in self._events if e[0] >= last]
        pose, alpha_dot, torque = r["pose"][:m], r["alpha_dot"][:m], r["torque"][:m]
        rows: dict[str, np.ndarray] = {f.name: np.full((m, *f.shape), np.nan) for f in FIELDS}
        rows[TIME_FIELD] = r["time"][:m]
        rows["alpha_rad"], rows["alpha_dot_rad_s"] = r["alpha"][:m], alpha_dot
        rows["platform_position_mm"] = platform_position_from_pose(geometry, pose) * 1e3
        rows["platform_tilt_deg"] = np.degrees(platform_tilt_from_pose(pose))
        rows["loop_closure_error_mm"] = loop_closure_from_violation(r["violation"][:m]) * 1e3
        rows["loop_force_n"] = loop_force_from_efc(r["force"][:m])
        rows["motor_power_w"] = torque * -alpha_dot
        rows["torque_nm"] = rows["applied_torque_nm"] = torque
        rows["disturbance_nm"] = r["disturbance"][:m]
        self.writer.write_steps(rows)
        rest = self.count - m
        for array in r.values():
            array[:rest] = array[m : self.count]
        self.first, self.count = last, rest

    def rewind(self, k: int, t_s: float) -> None:
        """A restored state at step k: drop the rows from k on; close the log if some of them are
        written already, or if k is past the last row (a state saved on a branch rolled back)."""
        if self.closed:
            return
        if self.first <= k <= self.first + self.count:
            self.count = k - self.first
            self._events = [e for e in self._events if e[0] < k]
            return
        if k < self.first:
            reason = (f"the importer restored the FMU's state at t = {t_s:.3f} s, before steps already written to the log; "
                      "the log holds the run up to the rollback")
        else:
            reason = (f"the importer restored the FMU's state at t = {t_s:.3f} s, after the last step logged; "
                      "the log holds the run up to that jump")
        self._note = f"{self.writer.path}: {reason}; later steps are not logged"
        self._write(self.count)  # the held rows continue the written ones: one consistent run
        self.writer.close(complete=False, reason=reason)
        self.closed = True

    def close(self, complete: bool, reason: str, upto: int) -> None:
        """Write the rows before step `upto` and close the log."""
        if self.closed:
            return
        self.closed = True
        self._write(min(self.count, max(0, upto - self.first)))
        self.writer.close(complete=complete, reason=reason)

    def take_note(self) -> str | None:
        note, self._note = self._note, None
        return note
