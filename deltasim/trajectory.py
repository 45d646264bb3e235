"""The paper's 6-1-6 Cartesian trajectory planner, the named trajectories T1-T3, user trajectory
files, and the joint-space reference the 1 kHz loop tracks.

The planner (Section 2.6.2) joins the waypoints by straight segments and stops at every waypoint.
On each segment of length L the platform accelerates for the blend time T_b, cruises at speed V
and decelerates for T_b, with the speed in the blends following the quintic smoothstep

    v(τ)/V = g(x) = 10x³ − 15x⁴ + 6x⁵,   x = τ / T_b,

so that position is a sixth-order polynomial ("6"), the cruise is first order ("1") and
acceleration and jerk vanish at both ends of every blend (the eight border conditions of the
paper). With F(x) = ∫₀ˣ g = 5x⁴/2 − 3x⁵ + x⁶ (F(1) = 1/2), a segment lasts T = L/V + T_b and the
arc length travelled after τ is

    s(τ) = V T_b F(x_a) + V·clip(τ − T_b, 0, T − 2T_b) + V T_b (1/2 − F(x_d)),
    x_a = clip(τ/T_b, 0, 1),   x_d = clip((T − τ)/T_b, 0, 1),

whose derivatives are closed-form too (`sample`). A segment shorter than V·T_b cannot reach V
before it must brake; its speed is lowered to L/T_b so that the two blends meet (T = 2T_b, same
6-1-6 shape, no cruise).

Everything here is in the paper's base frame Σ (z along gravity) and SI units; millimetres appear
only in the named-trajectory tables and in trajectory files, as in the paper's Table 1.
``docs/trajectories.md`` records how the garbled Table 1 was read and how the authors' time
origin maps onto ours.

References
----------
Angel & Viola (2018), Section 2.6.2 (planner), Section 2.6.3 and Table 1 (T1, T2), Fig. 9.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, cast, runtime_checkable

import numpy as np

from deltasim.config import read_json_file
from deltasim.errors import TrajectoryError, WorkspaceError
from deltasim.kinematics import DeltaKinematics, format_mm
from deltasim.names import TrajectoryName
from deltasim.outputs import check_name

# The names `named_trajectory` and `resolve_trajectory` accept are `TrajectoryName` (any case).

DEFAULT_SPEED_M_S = 0.100
"""Cruise speed V of the authors' planner (100 mm/s)."""
DEFAULT_BLEND_S = 0.200
"""Blend (acceleration and deceleration) time T_b of the authors' planner."""
DEFAULT_DWELL_S = 0.005
"""Hold at a waypoint: the authors' planner repeats one 5 ms sample where segments join."""
DEFAULT_START_TIME_S = 0.005
"""Time at which the first segment starts. The authors' file starts at t = 0.005 s with the
platform at rest; starting the first segment there makes our planner equal their file sample for
sample while our clock (and the simulation) starts at t = 0 with the platform at rest."""

MAX_SPEED_M_S = 10.0
"""Fastest cruise speed (10 m/s: the fastest industrial deltas; the authors' trajectories run at
0.1-0.5 m/s). A faster one is a wrong unit: the planner would slow every segment to L/T_b anyway."""
MIN_BLEND_S = 0.001
"""Shortest blend: one control step (a shorter one is an acceleration the 1 kHz loop cannot follow)."""
MIN_SEGMENT_LENGTH_M = 1e-6
"""Consecutive waypoints closer than this are a zero-length segment (an error)."""
MAX_DURATION_S = 3600.0
"""Longest trajectory simulated (1 h: 3.6 million control steps, about 1 GB of reference arrays)."""
MAX_WAYPOINTS = 10_000
"""Most waypoints a trajectory may have (the planner stops at each: an hour holds at most ~10⁴ of
the authors' 0.4 s segments). Checked, with the duration and the path length, before anything
is computed per waypoint."""
MAX_PATH_LENGTH_M = 1000.0
"""Longest path checked against the workspace (10⁶ check points at `WORKSPACE_CHECK_SPACING_M`)."""
WORKSPACE_CHECK_SPACING_M = 0.001
"""Spacing of the points at which every segment is checked against the workspace."""

_FILE_KEYS = ("name", "waypoints_mm", "speed_mm_s", "blend_s", "dwell_s", "start_time_s")


@dataclass(frozen=True)
class TrajectorySpec:
    """A 6-1-6 trajectory: straight segments through waypoints, stopping at each (SI units).

    Parameters
    ----------
    name
        What the trajectory is called in logs and reports.
    waypoints_m
        Platform positions in Σ (m), shape (N, 3), N >= 2; the first is the start point (where
        the platform rests until `start_time_s`), the last the final point (held to the end).
    speed_m_s
        Cruise speed V along each segment.
    blend_s
        Blend time T_b of each acceleration and deceleration phase.
    dwell_s
        Hold at each intermediate waypoint before the next segment starts: one number for all of
        them, or one per intermediate waypoint (N − 2 values).
    start_time_s
        Time at which the first segment starts.
    """

    name: str
    waypoints_m: tuple[tuple[float, ...], ...]  # (N, 3) once __post_init__ has run
    speed_m_s: float = DEFAULT_SPEED_M_S
    blend_s: float = DEFAULT_BLEND_S
    dwell_s: float | tuple[float, ...] = DEFAULT_DWELL_S
    start_time_s: float = DEFAULT_START_TIME_S
    # Derived timing, filled in by __post_init__ (not part of the specification).
    _lengths_m: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _speeds_m_s: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _durations_s: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _starts_s: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        where = f"trajectory {self.name!r}"
        try:
            w = np.asarray(self.waypoints_m, dtype=float)
        except (TypeError, ValueError):
            raise TrajectoryError(f"{where}: waypoints must be a list of [x, y, z] triples") from None
        if w.ndim != 2 or w.shape[1] != 3 or w.shape[0] < 2:
            raise TrajectoryError(f"{where}: need at least 2 waypoints of 3 coordinates each, got shape {w.shape}")
        if w.shape[0] > MAX_WAYPOINTS:
            raise TrajectoryError(f"{where}: {w.shape[0]} waypoints; deltasim takes at most {MAX_WAYPOINTS}")
        if not np.all(np.isfinite(w)):
            bad = int(np.argwhere(~np.isfinite(w))[0, 0])
            raise TrajectoryError(f"{where}: waypoint {bad} {format_mm(w[bad])} is not finite")
        for key in ("speed_m_s", "blend_s"):
            value = getattr(self, key)
            if not (_is_number(value) and value > 0):
                raise TrajectoryError(f"{where}: {key} must be a positive number, got {value!r}")
        if not self.speed_m_s <= MAX_SPEED_M_S:
            raise TrajectoryError(f"{where}: speed {self.speed_m_s * 1e3:g} mm/s is outside (0, {MAX_SPEED_M_S * 1e3:g}] mm/s "
                                  "(10 m/s, the fastest industrial deltas): is the unit right?")
        if not MIN_BLEND_S <= self.blend_s <= MAX_DURATION_S:
            raise TrajectoryError(f"{where}: blend_s {self.blend_s:g} s is outside [{MIN_BLEND_S:g}, {MAX_DURATION_S:g}] s "
                                  "(at least one control step)")
        if not (_is_number(self.start_time_s) and self.start_time_s >= 0):
            raise TrajectoryError(f"{where}: start_time_s must be a number >= 0, got {self.start_time_s!r}")
        n_via = w.shape[0] - 2
        if _is_number(self.dwell_s):
            dwells = (float(cast(float, self.dwell_s)),) * n_via
        else:
            try:
                dwells = tuple(float(d) for d in cast(tuple, self.dwell_s))
            except (TypeError, ValueError):
                raise TrajectoryError(f"{where}: dwell_s must be a number or a list of numbers, got {self.dwell_s!r}") from None
            if len(dwells) != n_via:
                raise TrajectoryError(f"{where}: dwell_s lists {len(dwells)} holds but there are {n_via} intermediate waypoints")
        if not all(math.isfinite(d) and d >= 0 for d in dwells):
            raise TrajectoryError(f"{where}: every dwell must be a number >= 0, got {self.dwell_s!r}")

        lengths = np.linalg.norm(np.diff(w, axis=0), axis=1)
        if np.any(lengths < MIN_SEGMENT_LENGTH_M):
            i = int(np.argmax(lengths < MIN_SEGMENT_LENGTH_M))
            raise TrajectoryError(
                f"{where}: waypoint {i + 1} {format_mm(w[i + 1])} repeats waypoint {i}: zero-length segment "
                f"(consecutive waypoints must be at least {MIN_SEGMENT_LENGTH_M * 1e3:g} mm apart)"
            )
        # A segment too short to reach V before braking runs slower, so that its blends meet.
        speeds = np.minimum(self.speed_m_s, lengths / self.blend_s)
        durations = lengths / speeds + self.blend_s
        starts = self.start_time_s + np.concatenate([[0.0], np.cumsum(durations[:-1] + np.asarray(dwells))])
        # Cheap limits, before any per-point work (the workspace check, the reference).
        end_s = float(starts[-1] + durations[-1])
        if not end_s <= MAX_DURATION_S:
            raise TrajectoryError(f"{where} lasts {end_s:.4g} s; deltasim simulates at most {MAX_DURATION_S:g} s "
                                  "(check its speed_mm_s, dwell_s and start_time_s)")
        if not float(np.sum(lengths)) <= MAX_PATH_LENGTH_M:
            raise TrajectoryError(f"{where}: the path is {float(np.sum(lengths)):.4g} m long; deltasim takes paths of at most {MAX_PATH_LENGTH_M:g} m")
        object.__setattr__(self, "waypoints_m", tuple(tuple(float(c) for c in row) for row in w))
        object.__setattr__(self, "dwell_s", dwells)
        for key in ("speed_m_s", "blend_s", "start_time_s"):
            object.__setattr__(self, key, float(getattr(self, key)))
        object.__setattr__(self, "_lengths_m", tuple(lengths.tolist()))
        object.__setattr__(self, "_speeds_m_s", tuple(speeds.tolist()))
        object.__setattr__(self, "_durations_s", tuple(durations.tolist()))
        object.__setattr__(self, "_starts_s", tuple(starts.tolist()))

    # -- timing -------------------------------------------------------------------------------
    @property
    def waypoints_array_m(self) -> np.ndarray:
        """The waypoints as a fresh (N, 3) array (m)."""
        return np.array(self.waypoints_m, dtype=float)

    @property
    def segment_start_times_s(self) -> np.ndarray:
        """Time at which each segment leaves its first waypoint, shape (N − 1,)."""
        return np.array(self._starts_s)

    @property
    def segment_durations_s(self) -> np.ndarray:
        """Duration L/V_k + T_b of each segment's motion (without the dwell), shape (N − 1,)."""
        return np.array(self._durations_s)

    @property
    def segment_lengths_m(self) -> np.ndarray:
        """Length of each straight segment, shape (N − 1,)."""
        return np.array(self._lengths_m)

    @property
    def segment_speeds_m_s(self) -> np.ndarray:
        """Cruise speed of each segment: `speed_m_s`, or L/T_b on a segment too short to reach it."""
        return np.array(self._speeds_m_s)

    @property
    def duration_s(self) -> float:
        """Time at which the platform arrives at the final waypoint (and stops for good)."""
        return self._starts_s[-1] + self._durations_s[-1]

    # -- configuration as data ----------------------------------------------------------------
    def to_dict(self) -> dict:
        """The trajectory-file form (mm at the edge), readable by `trajectory_from_dict`."""
        return {
            "name": self.name,
            "waypoints_mm": [[round(c * 1e3, 9) for c in p] for p in self.waypoints_m],
            "speed_mm_s": round(self.speed_m_s * 1e3, 9),
            "blend_s": self.blend_s,
            "dwell_s": list(cast(tuple, self.dwell_s)),  # a tuple once __post_init__ has run
            "start_time_s": self.start_time_s,
        }

    def joint_reference(self, kinematics: DeltaKinematics, dt_s: float = 0.001, duration_s: float | None = None) -> JointReference:
        """The loop's reference along this plan (`joint_reference`): the `Motion` interface."""
        return joint_reference(self, kinematics, dt_s, duration_s)


# -- the 6-1-6 profile ----------------------------------------------------------------------------
def blend_speed_ratio(x: np.ndarray) -> np.ndarray:
    """v/V in a blend, g(x) = 10x³ − 15x⁴ + 6x⁵ for x = τ/T_b in [0, 1] (Section 2.6.2)."""
    x = np.asarray(x, dtype=float)
    return x**3 * (10.0 + x * (-15.0 + 6.0 * x))


def _blend_distance(x):  # F(x) = ∫ g: distance / (V T_b)
    return x**4 * (2.5 + x * (-3.0 + x))


def _blend_acceleration(x):  # g'(x): acceleration / (V / T_b)
    return 30.0 * x**2 * (1.0 - x) ** 2


def _blend_jerk(x):  # g''(x): jerk / (V / T_b²)
    return 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x)


def _evaluate(spec: TrajectorySpec, t_s, order: int):
    """Derivatives 0..order of the platform position at times t (analytic, vectorised)."""
    t = np.asarray(t_s, dtype=float)
    shape = t.shape
    t = t.reshape(-1)
    w = spec.waypoints_array_m
    starts = spec.segment_start_times_s
    k = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(starts) - 1)
    length = spec.segment_lengths_m[k]
    speed = spec.segment_speeds_m_s[k]
    duration = spec.segment_durations_s[k]
    tb = spec.blend_s
    # Clipping τ to [0, T] holds the platform at rest before the start, in the dwells and after
    # the end: every derivative of the profile vanishes at τ = 0 and τ = T.
    tau = np.clip(t - starts[k], 0.0, duration)
    xa = np.clip(tau / tb, 0.0, 1.0)
    xd = np.clip((duration - tau) / tb, 0.0, 1.0)
    unit = (w[k + 1] - w[k]) / length[:, None]
    s = speed * tb * _blend_distance(xa) + speed * np.clip(tau - tb, 0.0, duration - 2 * tb) + speed * tb * (0.5 - _blend_distance(xd))
    # Land exactly on the waypoint at the end of a segment (no rounding drift in the holds).
    s = np.where(tau >= duration, length, s)
    out = [(w[k] + s[:, None] * unit).reshape(shape + (3,))]
    if order >= 1:
        v = speed * blend_speed_ratio(np.minimum(xa, xd))
        out.append((v[:, None] * unit).reshape(shape + (3,)))
    if order >= 2:
        a = speed / tb * (_blend_acceleration(xa) - _blend_acceleration(xd))
        out.append((a[:, None] * unit).reshape(shape + (3,)))
    if order >= 3:
        j = speed / tb**2 * (_blend_jerk(xa) + _blend_jerk(xd))
        out.append((j[:, None] * unit).reshape(shape + (3,)))
    return out


def sample(spec: TrajectorySpec, t_s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Platform position (m), velocity (m/s) and acceleration (m/s²) at times t_s, each (..., 3).

    Closed-form per segment (see the module docstring); vectorised over any shape of t_s. Before
    `start_time_s` the platform rests at the first waypoint, after `duration_s` at the last.
    """
    p, v, a = _evaluate(spec, t_s, order=2)
    return p, v, a


def sample_jerk(spec: TrajectorySpec, t_s) -> np.ndarray:
    """Platform jerk (m/s³) at times t_s, shape (..., 3); zero at both ends of every blend."""
    return _evaluate(spec, t_s, order=3)[3]


# -- named trajectories ---------------------------------------------------------------------------
_NAMED_WAYPOINTS_MM = {
    # Table 1, identification trajectory (see docs/trajectories.md for the reading of the table).
    TrajectoryName.T1.value: ((0, 0, 360), (0, 0, 500), (200, 0, 500), (0, 200, 400), (0, -200, 400), (200, 0, 500), (0, 0, 500), (0, 0, 360)),
    # Table 1, validation trajectory.
    TrajectoryName.T2.value: ((0, 0, 360), (0, 0, 500), (0, 200, 500), (0, 0, 500), (200, 0, 500), (0, 0, 500), (0, 0, 360)),
    # The authors' planner files (tartanus/Parallel-Delta-Robot), deltasim/data/reference/authors_planner_*.
    TrajectoryName.T3.value: ((0, 0, 360), (0, 0, 500), (200, 0, 500), (0, 0, 500), (0, 200, 500), (0, 0, 500), (0, 0, 400), (0, 0, 500)),
}


def _authors_dwells(n_waypoints: int) -> tuple[float, ...]:
    # The authors' file goes straight from its first segment into the second (it starts at
    # 1.605 s = 0.005 + 1.6 s) and holds one 5 ms sample at every later waypoint.
    return (0.0,) + (DEFAULT_DWELL_S,) * (n_waypoints - 3)


def named_trajectory(name: str) -> TrajectorySpec:
    """T1 or T2 of the paper's Table 1, or T3 (the authors' planner file), with the authors' timing.

    Raises
    ------
    TrajectoryError
        If `name` is not one of `TrajectoryName`; the message lists them.
    """
    key = name.upper() if isinstance(name, str) else name
    if key not in _NAMED_WAYPOINTS_MM:
        raise TrajectoryError(f"unknown trajectory {name!r}: valid names are {TrajectoryName.listing()} "
                              "(or a path to a trajectory file: .json waypoints or samples, .csv, .npz or another table of samples)")
    waypoints_mm = _NAMED_WAYPOINTS_MM[key]
    return TrajectorySpec(
        name=key,
        waypoints_m=tuple(tuple(c * 1e-3 for c in p) for p in waypoints_mm),
        dwell_s=_authors_dwells(len(waypoints_mm)),
    )


# -- trajectory files -----------------------------------------------------------------------------
def trajectory_from_dict(data: dict, default_name: str = "trajectory") -> TrajectorySpec:
    """Build a spec from the trajectory-file form (mm, mm/s, s); see `load_trajectory`."""
    if not isinstance(data, dict):
        raise TrajectoryError(f"trajectory {default_name!r}: expected a JSON object with key 'waypoints_mm', got {type(data).__name__}")
    name = data.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise TrajectoryError(f"trajectory {default_name!r}: 'name' must be a non-empty string, got {name!r}")
    # The name becomes part of the run's file names.
    check_name(name, "trajectory name" if "name" in data else "trajectory name (taken from the file name; set \"name\")", TrajectoryError)
    unknown = sorted(set(data) - set(_FILE_KEYS))
    if unknown:
        raise TrajectoryError(f"trajectory {name!r}: unknown key(s) {unknown}; valid keys: {list(_FILE_KEYS)}")
    if "waypoints_mm" not in data:
        raise TrajectoryError(f"trajectory {name!r}: missing 'waypoints_mm' (a list of [x, y, z] in mm, the first being the start)")
    raw = data["waypoints_mm"]
    if not isinstance(raw, list) or len(raw) < 2:
        raise TrajectoryError(f"trajectory {name!r}: 'waypoints_mm' must be a list of at least 2 [x, y, z] points")
    if len(raw) > MAX_WAYPOINTS:
        raise TrajectoryError(f"trajectory {name!r}: 'waypoints_mm' lists {len(raw)} waypoints; deltasim takes at most {MAX_WAYPOINTS}")
    for i, p in enumerate(raw):
        if not (isinstance(p, list) and len(p) == 3 and all(_is_number(c) for c in p)):
            raise TrajectoryError(f"trajectory {name!r}: waypoint {i} must be [x, y, z] in mm, got {p!r}")

    def number(key, default, scale=1.0, positive=False):
        # Checked here, in the file's key and unit: the spec's checks would name speed_m_s in m/s.
        value = data.get(key, default)
        if not _is_number(value):
            raise TrajectoryError(f"trajectory {name!r}: {key!r} must be a number, got {value!r}")
        if positive and not value > 0:
            raise TrajectoryError(f"trajectory {name!r}: {key} must be a positive number, got {value!r}")
        if not positive and not value >= 0:
            raise TrajectoryError(f"trajectory {name!r}: {key} must be a number >= 0, got {value!r}")
        return float(value) * scale

    dwell = data.get("dwell_s", DEFAULT_DWELL_S)
    if isinstance(dwell, list):
        if not all(_is_number(d) for d in dwell):
            raise TrajectoryError(f"trajectory {name!r}: 'dwell_s' must be a number or a list of numbers, got {dwell!r}")
        dwell = tuple(float(d) for d in dwell)
    elif _is_number(dwell):
        dwell = float(dwell)
    else:
        raise TrajectoryError(f"trajectory {name!r}: 'dwell_s' must be a number or a list of numbers, got {dwell!r}")
    return TrajectorySpec(
        name=name,
        waypoints_m=tuple(tuple(float(c) * 1e-3 for c in p) for p in raw),
        speed_m_s=number("speed_mm_s", DEFAULT_SPEED_M_S * 1e3, 1e-3, positive=True),
        blend_s=number("blend_s", DEFAULT_BLEND_S, positive=True),
        dwell_s=dwell,
        start_time_s=number("start_time_s", DEFAULT_START_TIME_S),
    )


def load_trajectory(path: str | Path, kinematics: DeltaKinematics | None = None) -> TrajectorySpec:
    """Read a user trajectory from a JSON file, and check it against the workspace if given.

    The file holds ``{"name": ..., "waypoints_mm": [[x, y, z], ...], "speed_mm_s": 100,
    "blend_s": 0.2, "dwell_s": 0.005, "start_time_s": 0.005}`` in the base frame Σ (z along
    gravity); only ``waypoints_mm`` (first = start point) is required, the rest default to the
    authors' planner. ``dwell_s`` may also list one hold per intermediate waypoint.

    Raises
    ------
    TrajectoryError
        If the file cannot be read, is not valid JSON, is malformed, or (with `kinematics`) leaves
        the workspace; the message is one line naming the file and what is wrong.
    """
    path = Path(path)
    data = read_json_file(path, "trajectory file", TrajectoryError)
    try:
        spec = trajectory_from_dict(data, default_name=path.stem)
    except TrajectoryError as exc:
        raise TrajectoryError(f"{path}: {exc}") from None
    if TrajectoryName.has(spec.name.upper()):
        # Logs, metrics and the paper comparison are keyed by the name: a file must not pose as T1-T3.
        raise TrajectoryError(f"{path}: the name {spec.name!r} is reserved for the paper's trajectory; rename it")
    if kinematics is not None:
        validate(spec, kinematics)
    return spec


def resolve_trajectory(name_or_path: str | Path, kinematics: DeltaKinematics | None = None) -> TrajectorySpec:
    """A named trajectory (T1, T2, T3, any case) or a JSON trajectory file, as the CLI takes it.

    A string that is neither a known name nor looks like a path (an existing file, a ``.json``
    suffix or a directory separator) is an unknown name: the error lists the valid names.
    """
    text = str(name_or_path)
    if TrajectoryName.has(text.upper()):
        spec = named_trajectory(text)
        if kinematics is not None:
            validate(spec, kinematics)
        return spec
    path = Path(text)
    if isinstance(name_or_path, Path) or path.suffix.lower() == ".json" or "/" in text or "\\" in text or path.exists():
        return load_trajectory(path, kinematics)
    return named_trajectory(text)  # raises, listing the valid names


# -- workspace check ------------------------------------------------------------------------------
def validate(spec: TrajectorySpec, kinematics: DeltaKinematics, spacing_m: float = WORKSPACE_CHECK_SPACING_M) -> None:
    """Check every waypoint and every segment (points `spacing_m` apart) against the workspace.

    Uses ``kinematics.inverse(check=True)``: reachable by every chain, below the base plane and
    away from singularities. The path is straight between waypoints whatever the timing, so the
    dense line check covers every pose the planner can command.

    Raises
    ------
    TrajectoryError
        Naming the offending waypoint (index and coordinates in mm), or the segment between
        waypoints i and i+1 and its first bad point, with the kinematics' reason.
    """
    w = spec.waypoints_array_m
    where = f"trajectory {spec.name!r}"
    try:
        kinematics.inverse(w, check=True)  # every waypoint at once; one by one only to name the bad one
    except WorkspaceError:
        for i, p in enumerate(w):
            try:
                kinematics.inverse(p, check=True)
            except WorkspaceError as exc:
                raise TrajectoryError(f"{where}: waypoint {i} {format_mm(p)} is not reachable: {exc}") from None
        raise  # pragma: no cover - the batch failed, so some single point must
    counts = np.maximum(2, np.ceil(np.linalg.norm(np.diff(w, axis=0), axis=1) / spacing_m).astype(int) + 1)
    first = 0
    while first < len(counts):  # segments in groups of about `_CHECK_BATCH_POINTS` points: bounded memory
        last = first + max(1, int(np.searchsorted(np.cumsum(counts[first:]), _CHECK_BATCH_POINTS, side="right")))
        points = np.concatenate([w[i] + np.linspace(0.0, 1.0, counts[i])[:, None] * (w[i + 1] - w[i]) for i in range(first, last)])
        try:
            kinematics.inverse(points, check=True)
        except WorkspaceError:
            _raise_first_bad_segment_point(where, w, counts, first, last, kinematics)
        first = last


_CHECK_BATCH_POINTS = 100_000


def _raise_first_bad_segment_point(where: str, w: np.ndarray, counts: np.ndarray, first: int, last: int,
                                   kinematics: DeltaKinematics) -> None:
    """Error path only: the first bad point, in path order, of segments [first, last)."""
    for i in range(first, last):
        for q in w[i] + np.linspace(0.0, 1.0, counts[i])[:, None] * (w[i + 1] - w[i]):
            try:
                kinematics.inverse(q, check=True)
            except WorkspaceError as exc:
                raise TrajectoryError(
                    f"{where}: segment from waypoint {i} {format_mm(w[i])} to waypoint {i + 1} {format_mm(w[i + 1])} "
                    f"leaves the workspace at {format_mm(q)}: {exc}"
                ) from None
    raise AssertionError("the batch check failed, so some single point must")  # pragma: no cover


# -- joint-space reference ------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class JointReference:
    """The reference the 1 kHz loop tracks, precomputed on a fixed time grid (read-only arrays).

    Cartesian quantities come from the analytic planner; joint quantities from the inverse
    kinematics, α̇ = J ṗ and α̈ = J p̈ + J̇ ṗ (no numerical differentiation).
    """

    name: str
    dt_s: float
    t_s: np.ndarray
    """(N,) sample times k·dt_s, from 0."""
    position_m: np.ndarray
    """(N, 3) platform position in Σ."""
    velocity_m_s: np.ndarray
    acceleration_m_s2: np.ndarray
    alpha_rad: np.ndarray
    """(N, 3) joint angles, positive downward."""
    alpha_dot_rad_s: np.ndarray
    alpha_ddot_rad_s2: np.ndarray

    def __len__(self) -> int:
        return len(self.t_s)


@runtime_checkable
class Motion(Protocol):
    """What the loop and a run's identity need of a motion, planned (`TrajectorySpec`) or sampled
    (`deltasim.sampled.SampledTrajectory`): a name, an end, its identity as data, and the joint
    reference at the loop's rate."""

    @property
    def name(self) -> str: ...

    @property
    def duration_s(self) -> float: ...

    def to_dict(self) -> dict: ...

    def joint_reference(self, kinematics: DeltaKinematics, dt_s: float = 0.001, duration_s: float | None = None) -> JointReference: ...


def joint_reference(
    spec: Motion,
    kinematics: DeltaKinematics,
    dt_s: float = 0.001,
    duration_s: float | None = None,
) -> JointReference:
    """Sample `spec` every `dt_s` from t = 0 to `duration_s` (default: the trajectory's end) in
    Cartesian and joint space, after checking it against the workspace (`validate`).

    Any other `Motion` (a sampled trajectory) samples itself (its ``joint_reference``).

    The grid is t_k = k·dt_s, k = 0..ceil(duration_s/dt_s); past the trajectory's end the final
    pose is held at rest.

    Raises
    ------
    TrajectoryError
        If the trajectory leaves the workspace, or dt_s / duration_s are not positive.
    """
    if not isinstance(spec, TrajectorySpec):
        return spec.joint_reference(kinematics, dt_s, duration_s)
    if not (_is_number(dt_s) and dt_s > 0):
        raise TrajectoryError(f"dt_s must be a positive number, got {dt_s!r}")
    if duration_s is None:
        duration_s = spec.duration_s
    if not (_is_number(duration_s) and duration_s >= 0):
        raise TrajectoryError(f"duration_s must be a number >= 0, got {duration_s!r}")
    if duration_s > MAX_DURATION_S:
        raise TrajectoryError(
            f"trajectory {spec.name!r} lasts {duration_s:.4g} s; deltasim simulates at most {MAX_DURATION_S:g} s "
            "(check its speed_mm_s, dwell_s and start_time_s)"
        )
    validate(spec, kinematics)
    # Tolerance so that a duration that is a whole number of steps does not gain an extra sample.
    n = int(math.ceil(duration_s / dt_s - 1e-9))
    t = np.arange(n + 1) * dt_s
    p, v, a = sample(spec, t)
    # validate() covered the path; check=False skips recomputing cond(J) for every sample.
    alpha = kinematics.inverse(p, check=False)
    alpha_dot = kinematics.joint_velocity(p, alpha, v)
    alpha_ddot = kinematics.joint_acceleration(p, alpha, v, alpha_dot, a)
    arrays = dict(
        t_s=t, position_m=p, velocity_m_s=v, acceleration_m_s2=a,
        alpha_rad=alpha, alpha_dot_rad_s=alpha_dot, alpha_ddot_rad_s2=alpha_ddot,
    )
    for value in arrays.values():
        value.setflags(write=False)
    return JointReference(name=spec.name, dt_s=float(dt_s), **arrays)


# -- formatting -----------------------------------------------------------------------------------
def _is_number(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
