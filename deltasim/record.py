"""The per-step record of a run: one field table for the loop, the log writer, the reader and plots.

Every control step produces one row of each field below. The table is the single definition of
what a run records: `deltasim.logs` builds the MCAP channels' JSON schemas and encodes and decodes
the messages from it, the closed loop (`deltasim.simulate`) fills a `StepRecord` allocated from
it, `deltasim.logs.RunLog` carries a `StepRecord` read back from a log, and metrics, plots and
identification read fields by name. Adding a field here adds it everywhere.

Units are in the names (`_mm`, `_rad`, `_nm`, ...); positions are in the paper's base frame Σ
(z along gravity), joint order α1, α2, α3 (arms at 0°, 120°, 240°).
"""

from __future__ import annotations

import mmap
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import numpy as np

REFERENCE_TOPIC = "/reference"
STATE_TOPIC = "/state"
CONTROL_TOPIC = "/control"

TIME_FIELD = "time_s"
"""Name of the time column (the messages' log time, s); not a message field."""


@dataclass(frozen=True)
class Field:
    """One recorded quantity: its name in a `StepRecord`, where it is logged and its per-step shape."""

    name: str
    """Name in `StepRecord`, `RunLog` and everything downstream (unit in the name)."""
    topic: str
    """MCAP channel the field is logged on."""
    key: str
    """JSON key of the field in that channel's messages."""
    shape: tuple[int, ...]
    """Shape of one step's value: (3,) for a joint or Σ vector, () for a scalar."""
    description: str
    required: bool = True
    """False for fields added after the first logs were written: a log without them reads as NaN."""


TOPIC_DESCRIPTIONS: dict[str, tuple[str, str]] = {
    REFERENCE_TOPIC: ("deltasim.Reference", "Desired motion at this control step (the trajectory planner's output)."),
    STATE_TOPIC: ("deltasim.State", "Plant state at this control step, true and as measured by the controller."),
    CONTROL_TOPIC: ("deltasim.Control", "Joint torques at this control step."),
}
"""topic -> (schema name, description) of the per-step channels, in logging order."""

FIELDS: tuple[Field, ...] = (
    Field("reference_position_mm", REFERENCE_TOPIC, "position_mm", (3,), "desired platform position in the base frame, mm"),
    Field("reference_alpha_rad", REFERENCE_TOPIC, "alpha_rad", (3,), "desired joint angles alpha1..3, rad"),
    Field("reference_alpha_dot_rad_s", REFERENCE_TOPIC, "alpha_dot_rad_s", (3,), "desired joint velocities, rad/s"),
    Field("reference_alpha_ddot_rad_s2", REFERENCE_TOPIC, "alpha_ddot_rad_s2", (3,), "desired joint accelerations, rad/s^2"),
    Field("alpha_rad", STATE_TOPIC, "alpha_rad", (3,), "true joint angles, rad"),
    Field("alpha_dot_rad_s", STATE_TOPIC, "alpha_dot_rad_s", (3,), "true joint velocities, rad/s"),
    Field("alpha_measured_rad", STATE_TOPIC, "alpha_measured_rad", (3,), "joint angles the controller saw (with sensor noise), rad"),
    Field("alpha_dot_measured_rad_s", STATE_TOPIC, "alpha_dot_measured_rad_s", (3,), "joint velocities the controller saw, rad/s"),
    Field("platform_position_mm", STATE_TOPIC, "platform_position_mm", (3,), "platform centre from the MuJoCo model, base frame, mm"),
    Field("loop_closure_error_mm", STATE_TOPIC, "loop_closure_error_mm", (), "largest violation of the kinematic loop constraints, mm"),
    Field("platform_tilt_deg", STATE_TOPIC, "platform_tilt_deg", (), "rotation of the platform away from the base orientation, deg"),
    Field("loop_force_n", STATE_TOPIC, "loop_force_n", (6,),
          "magnitude of the force each connect constraint applies to close its loop (rod ends 1a, 1b, 2a, 2b, 3a, 3b), N",
          required=False),
    Field("motor_power_w", STATE_TOPIC, "motor_power_w", (3,), "mechanical power of each motor (applied torque times joint speed), W",
          required=False),
    Field("torque_nm", CONTROL_TOPIC, "torque_nm", (3,), "commanded joint torques (the controller's output), N m"),
    Field("applied_torque_nm", CONTROL_TOPIC, "applied_torque_nm", (3,),
          "torques the motors applied (the command after the drive's delay, rate limit and saturation), N m", required=False),
    Field("disturbance_nm", CONTROL_TOPIC, "disturbance_nm", (3,), "external disturbance torque added at the joints, N m"),
)

FIELD_NAMES: tuple[str, ...] = tuple(f.name for f in FIELDS)
FIELDS_BY_TOPIC: dict[str, tuple[Field, ...]] = {
    topic: tuple(f for f in FIELDS if f.topic == topic) for topic in TOPIC_DESCRIPTIONS
}


def shared_empty(shape: tuple[int, ...]) -> np.ndarray:
    """An uninitialised float array in anonymous shared memory: a process forked after this call
    reads what this one writes into it (the log child of `deltasim.runlog`)."""
    size = int(np.prod(shape, dtype=np.int64)) * np.dtype(float).itemsize
    return np.ndarray(shape, dtype=float, buffer=mmap.mmap(-1, max(size, 1)))


def is_shared(array: np.ndarray) -> bool:
    """True for an array from `shared_empty` (or a view of one)."""
    base: object = array
    while isinstance(base, np.ndarray):
        base = base.base
    return isinstance(base, mmap.mmap)


class StepRecord:
    """Per-step arrays of one run: `time_s` (N,) and every field of `FIELDS`, (N,) + field shape.

    Indexed by field name (``record["alpha_rad"]``) or by attribute (``record.alpha_rad``); rows
    are aligned on `time_s` and ``len(record)`` is the number of steps. The set of fields is fixed;
    the arrays themselves are filled in place by the loop.
    """

    __slots__ = ("_arrays",)
    _arrays: dict[str, np.ndarray]

    def __init__(self, arrays: Mapping[str, np.ndarray]):
        missing = [name for name in (TIME_FIELD, *FIELD_NAMES) if name not in arrays]
        if missing:
            raise KeyError(f"StepRecord: missing field(s) {missing}")
        object.__setattr__(self, "_arrays", {name: arrays[name] for name in (TIME_FIELD, *FIELD_NAMES)})

    @classmethod
    def allocate(cls, time_s: np.ndarray, shared: bool = False) -> StepRecord:
        """Uninitialised arrays for every field, one row per time in `time_s` (the loop fills them);
        with `shared`, in shared memory (`shared_empty`), times included."""
        n = len(time_s)
        empty = shared_empty if shared else np.empty
        arrays = {f.name: empty((n, *f.shape)) for f in FIELDS}
        if shared:
            arrays[TIME_FIELD] = shared_empty((n,))
            arrays[TIME_FIELD][:] = time_s
        else:
            arrays[TIME_FIELD] = np.asarray(time_s, float)
        return cls(arrays)

    @property
    def shared(self) -> bool:
        """True when every array is in shared memory (`allocate(..., shared=True)`)."""
        return all(is_shared(a) for a in self._arrays.values())

    def head(self, n: int) -> StepRecord:
        """The first `n` rows (views, no copy)."""
        return StepRecord({name: a[:n] for name, a in self._arrays.items()})

    def rows(self, start: int, stop: int) -> dict[str, np.ndarray]:
        """Rows [start, stop) of every array, by name (views)."""
        return {name: a[start:stop] for name, a in self._arrays.items()}

    def __getitem__(self, name: str) -> np.ndarray:
        return self._arrays[name]

    def __getattr__(self, name: str) -> np.ndarray:
        if name.startswith("_"):  # not a field: copy and pickle look for hooks before `_arrays` exists
            raise AttributeError(name)
        try:
            return self._arrays[name]
        except KeyError:
            raise AttributeError(f"StepRecord has no field {name!r}") from None

    def __reduce__(self) -> tuple:
        """Pickled and copied as its arrays (a shared-memory record comes back in ordinary memory)."""
        return (StepRecord, ({name: np.asarray(a) for name, a in self._arrays.items()},))

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError("StepRecord fields are arrays: assign into them, not to them")

    def __iter__(self) -> Iterator[str]:
        """Field names, `time_s` first."""
        return iter(self._arrays)

    def items(self) -> Iterator[tuple[str, np.ndarray]]:
        return iter(self._arrays.items())

    def __len__(self) -> int:
        """Number of steps (rows)."""
        return int(self._arrays[TIME_FIELD].shape[0])


@dataclass(frozen=True, eq=False)
class BodyPoses:
    """World-frame poses of every MuJoCo body at every `every_steps`-th control step (the steps the
    /tf channel samples): row j holds step ``j * every_steps``; rows not reached yet are NaN."""

    xpos_m: np.ndarray
    """(S, nbody, 3)"""
    xquat: np.ndarray
    """(S, nbody, 4), (w, x, y, z)"""
    every_steps: int
    """Sampling period in control steps."""

    @classmethod
    def allocate(cls, steps: int, nbody: int, every_steps: int, shared: bool = False) -> BodyPoses:
        """NaN rows for the sampled steps of a run of `steps` control steps (in shared memory if `shared`)."""
        rows = -(-steps // every_steps)
        empty = shared_empty if shared else np.empty
        xpos, xquat = empty((rows, nbody, 3)), empty((rows, nbody, 4))
        xpos.fill(np.nan)
        xquat.fill(np.nan)
        return cls(xpos, xquat, every_steps)

    def steps(self) -> np.ndarray:
        """The control step of each row, (S,)."""
        return np.arange(len(self.xpos_m)) * self.every_steps

    def between(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(steps, xpos_m, xquat) of the sampled steps in [start, stop)."""
        every = self.every_steps
        rows = slice(-(-start // every), -(-stop // every))
        return self.steps()[rows], self.xpos_m[rows], self.xquat[rows]
