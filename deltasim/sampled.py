"""Sampled trajectories: a motion given as a time series (a CAM system, a ROS planner, an ADAMS
MOTION spline), read from CSV, JSON or NPZ, interpolated and sampled at the loop's rate.

A file holds a time column and either the three joint angles or the three platform coordinates
(in the base frame Σ, z along gravity), optionally with their velocities and accelerations; the
units are in the column names (``docs/trajectories.md``, "Sampled trajectories"):

=============  =================================  ===========================================
quantity       columns                            units
=============  =================================  ===========================================
time           ``t_s`` or ``t_ms``                s, ms
joint angles   ``alpha1_rad`` … ``alpha3_rad``    ``_rad`` or ``_deg``
joint speeds   ``alpha1_dot_rad_s`` …             ``_rad_s`` or ``_deg_s``
joint accel.   ``alpha1_ddot_rad_s2`` …           ``_rad_s2`` or ``_deg_s2``
platform       ``x_mm``, ``y_mm``, ``z_mm``       ``_mm`` or ``_m``
velocity       ``vx_mm_s``, ``vy_mm_s``, …        ``_mm_s`` or ``_m_s``
acceleration   ``ax_mm_s2``, ``ay_mm_s2``, …      ``_mm_s2`` or ``_m_s2``
=============  =================================  ===========================================

Samples may be unevenly spaced (strictly increasing times from t ≥ 0). Between samples the motion
is a cubic spline (default, SciPy's not-a-knot `CubicSpline`), an Akima spline or linear; given
velocity columns make it a cubic Hermite (positions and velocities matched at every sample),
given velocity and acceleration columns a quintic Hermite; velocities and accelerations not
given come from the spline. Before the first sample the robot rests at it, after the last at the
last (as the planner holds its end points). Joint quantities of a platform file come from the
inverse kinematics and J, J̇ (`deltasim.kinematics`); platform quantities of a joint file from
the forward kinematics and J⁻¹.

`SampledTrajectory.joint_reference` samples the motion every control period and checks every
sample against the workspace and the singularities before anything runs; the first bad one is
named with its time. The motion's name, which becomes the run's, is the file's stem (or its
``name``) and the first 8 hex digits of the file's sha256; the whole hash is in `to_dict`.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deltasim.config import read_json_file
from deltasim.errors import TrajectoryError, WorkspaceError
from deltasim.kinematics import DeltaKinematics, format_mm
from deltasim.names import Interpolation, NameEnum, TrajectoryName
from deltasim.outputs import check_name, safe_label
from deltasim.tables import MAX_TABLE_BYTES, read_table
from deltasim.trajectory import MAX_DURATION_S, JointReference

MAX_SAMPLES = 4_000_000
"""Most samples a trajectory file may hold (an hour at 1.1 kHz; about 200 MB of arrays)."""
MAX_NPZ_BYTES = MAX_TABLE_BYTES
"""Largest uncompressed content of an NPZ trajectory, checked from its directory before reading."""
HASH_DIGITS = 8
"""Hex digits of the file's sha256 in the motion's name."""
SAMPLED_JSON_KEYS = ("name", "interpolation", "columns", "samples")
_CHUNK = 4096


class MotionSpace(NameEnum):
    """What a sampled trajectory's columns give: the joint angles or the platform position."""

    JOINT = "joint"
    PLATFORM = "platform"


_ANGLE = {"rad": 1.0, "deg": math.pi / 180.0}
_LENGTH = {"m": 1.0, "mm": 1e-3}
_PATTERNS: tuple[tuple[re.Pattern, str, dict[str, float]], ...] = (
    (re.compile(r"t_(s|ms)"), "time", {"s": 1.0, "ms": 1e-3}),
    (re.compile(r"alpha([123])_(rad|deg)"), "joint:0", _ANGLE),
    (re.compile(r"alpha([123])_dot_(rad|deg)_s"), "joint:1", _ANGLE),
    (re.compile(r"alpha([123])_ddot_(rad|deg)_s2"), "joint:2", _ANGLE),
    (re.compile(r"([xyz])_(m|mm)"), "platform:0", _LENGTH),
    (re.compile(r"v([xyz])_(m|mm)_s"), "platform:1", _LENGTH),
    (re.compile(r"a([xyz])_(m|mm)_s2"), "platform:2", _LENGTH),
)
COLUMN_FORMS = ("t_s | t_ms", "alpha{1,2,3}_{rad|deg}", "alpha{1,2,3}_dot_{rad|deg}_s", "alpha{1,2,3}_ddot_{rad|deg}_s2",
                "{x,y,z}_{mm|m}", "v{x,y,z}_{mm|m}_s", "a{x,y,z}_{mm|m}_s2")
"""The column names a sampled trajectory may have (docs/trajectories.md)."""


def _parse_column(name: str) -> tuple[str, int, float] | None:
    """(role, axis 0-2 or -1 for time, factor to SI) of a column name, or None if it is none of `COLUMN_FORMS`."""
    for pattern, role, units in _PATTERNS:
        match = pattern.fullmatch(name)
        if match is None:
            continue
        if role == "time":
            return role, -1, units[match.group(1)]
        axis = "123".index(match.group(1)) if match.group(1) in "123" else "xyz".index(match.group(1))
        return role, axis, units[match.group(2)]
    return None


# -- the motion ------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class SampledTrajectory:
    """A motion given by samples (SI units, Σ frame), interpolated between them.

    Parameters
    ----------
    name
        What the motion is called in run names and logs (the file's label and hash, `HASH_DIGITS`).
    space
        ``joint`` (the samples are α, rad) or ``platform`` (p, m).
    time_s
        (N,) strictly increasing sample times, the first >= 0.
    position
        (N, 3) α (rad) or p (m).
    velocity, acceleration
        (N, 3) their first and second time derivatives (rad/s, m/s; rad/s², m/s²), or None:
        from the spline. An acceleration needs the velocity too.
    interpolation
        `Interpolation` of the positions when no velocity is given.
    file, sha256, columns
        Where the samples came from: the file's name (no folder), its sha256 and its columns.
    """

    name: str
    space: str
    time_s: np.ndarray
    position: np.ndarray
    velocity: np.ndarray | None = None
    acceleration: np.ndarray | None = None
    interpolation: str = Interpolation.CUBIC.value
    file: str = ""
    sha256: str = ""
    columns: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        where = f"trajectory {self.name!r}"
        if not MotionSpace.has(self.space):
            raise TrajectoryError(f"{where}: space must be {MotionSpace.listing(' or ')}, got {self.space!r}")
        if not Interpolation.has(self.interpolation):
            raise TrajectoryError(f"{where}: interpolation must be {Interpolation.listing(' or ')}, got {self.interpolation!r}")
        t = np.array(self.time_s, dtype=float).reshape(-1)
        arrays = {"position": self.position, "velocity": self.velocity, "acceleration": self.acceleration}
        if self.acceleration is not None and self.velocity is None:
            raise TrajectoryError(f"{where}: acceleration columns need the velocity columns too")
        minimum = 2 if self.interpolation == Interpolation.LINEAR and self.velocity is None else 3
        if len(t) < minimum:
            raise TrajectoryError(f"{where}: {len(t)} sample(s); {self.interpolation} interpolation needs at least {minimum}")
        if len(t) > MAX_SAMPLES:
            raise TrajectoryError(f"{where}: {len(t)} samples; deltasim takes at most {MAX_SAMPLES}")
        bad = np.flatnonzero(~np.isfinite(t))
        if bad.size:
            raise TrajectoryError(f"{where}: sample {bad[0]}'s time is not finite")
        if t[0] < 0:
            raise TrajectoryError(f"{where}: the first sample is at t = {t[0]:g} s; times start at 0 or later (the run's clock starts at 0)")
        steps = np.diff(t)
        if np.any(steps <= 0):
            k = int(np.argmax(steps <= 0)) + 1
            raise TrajectoryError(f"{where}: times must increase strictly; sample {k} (t = {t[k]:.6g} s) does not come after sample {k - 1} (t = {t[k - 1]:.6g} s)")
        if t[-1] > MAX_DURATION_S:
            raise TrajectoryError(f"{where} lasts {t[-1]:.4g} s; deltasim simulates at most {MAX_DURATION_S:g} s")
        for key, value in arrays.items():
            if value is None:
                continue
            a = np.array(value, dtype=float)
            if a.shape != (len(t), 3):
                raise TrajectoryError(f"{where}: {key} must have shape ({len(t)}, 3), got {a.shape}")
            rows = np.flatnonzero(~np.all(np.isfinite(a), axis=1))
            if rows.size:
                raise TrajectoryError(f"{where}: sample {rows[0]} (t = {t[rows[0]]:.6g} s) has a non-finite {key}")
            a.setflags(write=False)
            object.__setattr__(self, key, a)
        t.setflags(write=False)
        object.__setattr__(self, "time_s", t)
        object.__setattr__(self, "columns", tuple(self.columns))

    @property
    def duration_s(self) -> float:
        """Time of the last sample (the motion ends there and the final pose is held)."""
        return float(self.time_s[-1])

    def to_dict(self) -> dict:
        """What identifies the motion in a log's metadata and a run's settings (not the samples themselves: their hash)."""
        return {
            "name": self.name, "kind": "sampled", "space": self.space, "file": self.file, "sha256": self.sha256,
            "columns": list(self.columns), "samples": int(len(self.time_s)), "interpolation": self.interpolation,
            "start_s": float(self.time_s[0]), "duration_s": self.duration_s,
        }

    # -- evaluation ------------------------------------------------------------------------------
    def _pieces(self):
        """The piecewise polynomial of the positions (a SciPy `PPoly`), built once."""
        cached = self.__dict__.get("_ppoly")
        if cached is None:
            cached = _ppoly(self.time_s, self.position, self.velocity, self.acceleration, self.interpolation)
            object.__setattr__(self, "_ppoly", cached)
        return cached

    def sample(self, t_s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The samples' quantity (α in rad or p in m), its velocity and acceleration at times `t_s`, each (..., 3).

        Before the first sample the first is held at rest, after the last the last.
        """
        t = np.asarray(t_s, dtype=float)
        shape = t.shape
        t = t.reshape(-1)
        inside = (t >= self.time_s[0]) & (t <= self.time_s[-1])
        clipped = np.clip(t, self.time_s[0], self.time_s[-1])
        pieces = self._pieces()
        q = pieces(clipped)
        qd = np.where(inside[:, None], pieces(clipped, 1), 0.0)
        qdd = np.where(inside[:, None], pieces(clipped, 2), 0.0)
        return q.reshape(shape + (3,)), qd.reshape(shape + (3,)), qdd.reshape(shape + (3,))

    def joint_reference(self, kinematics: DeltaKinematics, dt_s: float = 0.001, duration_s: float | None = None) -> JointReference:
        """The motion sampled every `dt_s` from t = 0 to `duration_s` (default: the last sample),
        in joint and platform space, every sample checked against the workspace and singularities.

        Raises
        ------
        TrajectoryError
            Naming the first sample (its time and pose) the robot cannot reach or reaches only near
            a singularity, and why.
        """
        if not (isinstance(dt_s, int | float) and math.isfinite(dt_s) and dt_s > 0):
            raise TrajectoryError(f"dt_s must be a positive number, got {dt_s!r}")
        duration = self.duration_s if duration_s is None else float(duration_s)
        if not (math.isfinite(duration) and 0 <= duration <= MAX_DURATION_S):
            raise TrajectoryError(f"duration_s must be a number in [0, {MAX_DURATION_S:g}] s, got {duration_s!r}")
        n = int(math.ceil(duration / dt_s - 1e-9))
        t = np.arange(n + 1) * dt_s
        q, qd, qdd = self.sample(t)
        where = f"trajectory {self.name!r}"
        if self.space == MotionSpace.PLATFORM:
            p, v, a = q, qd, qdd
            _check_workspace(where, kinematics, t, p)
            alpha = kinematics.inverse(p, check=False)
            alpha_dot = kinematics.joint_velocity(p, alpha, v)
            alpha_ddot = kinematics.joint_acceleration(p, alpha, v, alpha_dot, a)
        else:
            alpha, alpha_dot, alpha_ddot = q, qd, qdd
            p = _forward(where, kinematics, t, alpha)
            _check_workspace(where, kinematics, t, p)
            j = kinematics.jacobian(p, alpha)
            v = np.linalg.solve(j, alpha_dot[..., None])[..., 0]
            jdot = kinematics.jacobian_dot(p, alpha, v, alpha_dot)
            a = np.linalg.solve(j, (alpha_ddot - np.einsum("...ij,...j->...i", jdot, v))[..., None])[..., 0]
        arrays = dict(t_s=t, position_m=p, velocity_m_s=v, acceleration_m_s2=a,
                      alpha_rad=alpha, alpha_dot_rad_s=alpha_dot, alpha_ddot_rad_s2=alpha_ddot)
        for value in arrays.values():
            value.setflags(write=False)
        return JointReference(name=self.name, dt_s=float(dt_s), **arrays)


def _forward(where: str, kinematics: DeltaKinematics, t: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Platform positions of joint angles (N, 3); a sample without an assembly is named."""
    try:
        return kinematics.forward(alpha)
    except WorkspaceError:
        pass
    for start in range(0, len(alpha), _CHUNK):  # error path: the first chunk that fails, then its first sample
        try:
            kinematics.forward(alpha[start:start + _CHUNK])
            continue
        except WorkspaceError:
            for k in range(start, min(start + _CHUNK, len(alpha))):
                try:
                    kinematics.forward(alpha[k])
                except WorkspaceError:
                    raise TrajectoryError(f"{where}: at t = {t[k]:.4f} s the joint angles {_deg(alpha[k])} have no assembly: "
                                          "the forearms' spheres do not meet (no platform position has these angles)") from None
    raise AssertionError("the batch failed, so some sample must")  # pragma: no cover


def _check_workspace(where: str, kinematics: DeltaKinematics, t: np.ndarray, p: np.ndarray) -> None:
    """Every sample reachable, below the base and away from singularities (`DeltaKinematics.regular`)."""
    ok = kinematics.regular(p)
    if ok.all():
        return
    k = int(np.argmax(~ok))
    try:
        kinematics.inverse(p[k], check=True)
    except WorkspaceError as exc:
        raise TrajectoryError(f"{where}: at t = {t[k]:.4f} s (the first bad sample at the loop's rate) {_lower_first(str(exc))}") from None
    raise TrajectoryError(f"{where}: at t = {t[k]:.4f} s the platform at {format_mm(p[k])} is outside the workspace")  # pragma: no cover


def _lower_first(text: str) -> str:
    return text[:1].lower() + text[1:]


def _deg(alpha: np.ndarray) -> str:
    return "(" + ", ".join(f"{math.degrees(float(v)):.2f}" for v in alpha) + ") deg"


def _ppoly(t: np.ndarray, y: np.ndarray, dy: np.ndarray | None, ddy: np.ndarray | None, interpolation: str):
    """The positions as a SciPy `PPoly` (vector-valued, (N, 3)) by the rule of the module docstring."""
    from scipy import interpolate  # at first use: run time that never samples a file does not pay for it

    if dy is not None and ddy is not None:
        return _quintic_hermite(t, y, dy, ddy)
    if dy is not None:
        return interpolate.CubicHermiteSpline(t, y, dy, axis=0)
    if interpolation == Interpolation.LINEAR:
        h = np.diff(t)[:, None]
        return interpolate.PPoly(np.stack([np.diff(y, axis=0) / h, y[:-1]]), t)
    if interpolation == Interpolation.AKIMA:
        return interpolate.Akima1DInterpolator(t, y, axis=0)
    return interpolate.CubicSpline(t, y, axis=0)


def _quintic_hermite(t: np.ndarray, y: np.ndarray, dy: np.ndarray, ddy: np.ndarray):
    """The quintic Hermite `PPoly` matching value, first and second derivative at every sample.

    On [t_k, t_k + h] with s = t − t_k: p = y₀ + v₀ s + a₀ s²/2 + c₃ s³ + c₄ s⁴ + c₅ s⁵, with
    Δ = y₁ − y₀ − v₀h − a₀h²/2, Δv = v₁ − v₀ − a₀h, Δa = a₁ − a₀:
    c₃ = (20Δ − 8Δv h + Δa h²)/(2h³), c₄ = (−30Δ + 14Δv h − 2Δa h²)/(2h⁴), c₅ = (12Δ − 6Δv h + Δa h²)/(2h⁵).
    (SciPy's `BPoly.from_derivatives` builds the same polynomials, interval by interval in Python.)
    """
    from scipy import interpolate

    h = np.diff(t)[:, None]
    y0, y1, v0, v1, a0, a1 = y[:-1], y[1:], dy[:-1], dy[1:], ddy[:-1], ddy[1:]
    d = y1 - y0 - v0 * h - 0.5 * a0 * h**2
    dv = v1 - v0 - a0 * h
    da = a1 - a0
    c3 = (20 * d - 8 * dv * h + da * h**2) / (2 * h**3)
    c4 = (-30 * d + 14 * dv * h - 2 * da * h**2) / (2 * h**4)
    c5 = (12 * d - 6 * dv * h + da * h**2) / (2 * h**5)
    return interpolate.PPoly(np.stack([c5, c4, c3, 0.5 * a0, v0, y0]), t)


# -- from columns ------------------------------------------------------------------------------
def sampled_from_columns(columns: list[str] | tuple[str, ...], values: np.ndarray, label: str, file: str = "", sha256: str = "",
                         interpolation: str | None = None) -> SampledTrajectory:
    """A sampled trajectory from named columns (`COLUMN_FORMS`) of a table (N, C).

    Raises
    ------
    TrajectoryError
        An unknown column, a missing or repeated one, or both joint and platform columns.
    """
    where = f"trajectory {label!r}"
    parsed: dict[str, dict[int, tuple[int, float]]] = {}
    time: tuple[int, float] | None = None
    for index, name in enumerate(columns):
        role = _parse_column(str(name))
        if role is None:
            raise TrajectoryError(f"{where}: unknown column {name!r}; a sampled trajectory has {', '.join(COLUMN_FORMS)} (docs/trajectories.md)")
        kind, axis, factor = role
        if kind == "time":
            if time is not None:
                raise TrajectoryError(f"{where}: two time columns ({columns[time[0]]!r} and {name!r})")
            time = (index, factor)
            continue
        slot = parsed.setdefault(kind, {})
        if axis in slot:
            raise TrajectoryError(f"{where}: column {name!r} repeats {columns[slot[axis][0]]!r}")
        slot[axis] = (index, factor)
    if time is None:
        raise TrajectoryError(f"{where}: no time column (t_s or t_ms)")
    spaces = sorted({kind.split(":")[0] for kind in parsed})
    if len(spaces) != 1:
        raise TrajectoryError(f"{where}: " + ("give either joint angles (alpha1_rad ...) or platform positions (x_mm ...), not both" if spaces
                                              else "no position columns: alpha1..3 (joint angles) or x, y, z (platform)"))
    space = spaces[0]
    if f"{space}:0" not in parsed:
        raise TrajectoryError(f"{where}: derivative columns without the {space} positions themselves")

    def quantity(order: int) -> np.ndarray | None:
        slot = parsed.get(f"{space}:{order}")
        if slot is None:
            return None
        if len(slot) != 3:
            missing = [("123" if space == MotionSpace.JOINT else "xyz")[i] for i in range(3) if i not in slot]
            raise TrajectoryError(f"{where}: {['positions', 'velocities', 'accelerations'][order]} of axis {', '.join(missing)} missing "
                                  "(all three or none)")
        return np.column_stack([values[:, slot[i][0]] * slot[i][1] for i in range(3)])

    position, velocity, acceleration = quantity(0), quantity(1), quantity(2)
    assert position is not None
    label_ok = check_name(label, "trajectory name", TrajectoryError)
    if TrajectoryName.has(label_ok.upper()):
        raise TrajectoryError(f"trajectory {label!r}: the name is reserved for the paper's trajectory; rename it")
    name = f"{label_ok}-{sha256[:HASH_DIGITS]}" if sha256 else label_ok
    return SampledTrajectory(name, space, values[:, time[0]] * time[1], position, velocity, acceleration,
                             interpolation or Interpolation.CUBIC.value, file, sha256, tuple(str(c) for c in columns))


# -- files ---------------------------------------------------------------------------------------
def file_sha256(path: str | os.PathLike) -> str:
    """The sha256 (hex) of a file, read in chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


_DIRECTIVE = re.compile(r"(name|interpolation)\s*[:=]\s*(\S+)\s*")


def is_sampled_document(document: object) -> bool:
    """True for a JSON document of a sampled trajectory (it has ``samples`` or ``columns``), not a waypoint file."""
    return isinstance(document, dict) and ("samples" in document or "columns" in document)


def load_sampled_trajectory(path: str | os.PathLike, interpolation: str | None = None, document: object = None) -> SampledTrajectory:
    """Read a sampled trajectory from a ``.csv`` (or whitespace-column) table, a ``.json`` or an ``.npz`` file.

    The interpolation is `interpolation` if given, else the file's (a JSON ``interpolation``
    key, an NPZ ``interpolation`` array, a CSV comment line ``# interpolation = akima``), else
    cubic; the name likewise (``name``), else the file's stem. `document`: the parsed JSON, if the
    caller has read it already.

    Raises
    ------
    TrajectoryError
        One line naming the file and what is wrong with it.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    meta: dict[str, str] = {}
    try:
        if suffix == ".npz":
            columns, values, meta = _read_npz(path)
        elif suffix == ".json":
            data = read_json_file(path, "trajectory file", TrajectoryError) if document is None else document
            columns, values, meta = _from_json(data)
        else:
            table = read_table(path, "trajectory file", TrajectoryError, max_rows=MAX_SAMPLES)
            columns, values = list(table.columns), table.values
            for line in table.comments:
                match = _DIRECTIVE.fullmatch(line)
                if match:
                    meta[match.group(1)] = match.group(2)
        chosen = interpolation or meta.get("interpolation")
        if chosen is not None and not Interpolation.has(chosen):
            raise TrajectoryError(f"interpolation must be {Interpolation.listing(' or ')}, got {chosen!r}")
        label = meta.get("name") or safe_label(path.stem)
        return sampled_from_columns(columns, values, label, path.name, file_sha256(path), chosen)
    except TrajectoryError as exc:
        text = str(exc)
        raise TrajectoryError(text if text.startswith(("trajectory file", "cannot read")) or str(path) in text else f"{path}: {text}") from None


def _from_json(data: object) -> tuple[list[str], np.ndarray, dict[str, str]]:
    if not isinstance(data, dict):
        raise TrajectoryError(f"expected a JSON object with 'columns' and 'samples', got {type(data).__name__}")
    unknown = sorted(set(data) - set(SAMPLED_JSON_KEYS))
    if unknown:
        raise TrajectoryError(f"unknown key(s) {unknown}; a sampled trajectory has {list(SAMPLED_JSON_KEYS)}")
    columns, samples = data.get("columns"), data.get("samples")
    if not (isinstance(columns, list) and columns and all(isinstance(c, str) for c in columns)):
        raise TrajectoryError("'columns' must be a list of column names (t_s, alpha1_rad ... or x_mm ...)")
    if not isinstance(samples, list) or not samples:
        raise TrajectoryError("'samples' must be a list of rows, one number per column")
    if len(samples) > MAX_SAMPLES:
        raise TrajectoryError(f"{len(samples)} samples; deltasim takes at most {MAX_SAMPLES}")
    for i, row in enumerate(samples):
        if not (isinstance(row, list) and len(row) == len(columns) and all(isinstance(v, int | float) and not isinstance(v, bool) for v in row)):
            raise TrajectoryError(f"sample {i} must be a list of {len(columns)} numbers (one per column), got {str(row)[:60]}")
    meta = {}
    for key in ("name", "interpolation"):
        if key in data:
            if not isinstance(data[key], str):
                raise TrajectoryError(f"{key!r} must be a string, got {data[key]!r}")
            meta[key] = data[key]
    return columns, np.array(samples, dtype=float), meta


def _read_npz(path: Path) -> tuple[list[str], np.ndarray, dict[str, str]]:
    import zipfile

    try:
        size = path.stat().st_size
        if size > MAX_NPZ_BYTES:
            raise TrajectoryError(f"trajectory file {path}: {size} bytes is larger than the {MAX_NPZ_BYTES} bytes a trajectory file may be")
        with zipfile.ZipFile(path) as archive:
            content = sum(info.file_size for info in archive.infolist())
        if content > MAX_NPZ_BYTES:
            raise TrajectoryError(f"trajectory file {path}: its arrays are {content} bytes uncompressed; at most {MAX_NPZ_BYTES}")
        with np.load(path, allow_pickle=False) as npz:
            arrays = {key: npz[key] for key in npz.files}
    except TrajectoryError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise TrajectoryError(f"cannot read trajectory file {path}: {exc}") from None
    meta = {}
    for key in ("name", "interpolation"):
        if key in arrays:
            value = arrays.pop(key)
            if value.ndim != 0 or value.dtype.kind != "U":
                raise TrajectoryError(f"array {key!r} must be a single string")
            meta[key] = str(value)
    if not arrays:
        raise TrajectoryError("no arrays (one 1-D array per column: t_s, alpha1_rad ... or x_mm ...)")
    lengths = {key: a.shape for key, a in arrays.items()}
    first = next(iter(arrays.values()))
    if any(a.ndim != 1 or a.shape != first.shape for a in arrays.values()):
        raise TrajectoryError(f"every array must be 1-D and of the same length, got {lengths}")
    if any(a.dtype.kind not in "iuf" for a in arrays.values()):  # complex numbers would lose their imaginary part, text be parsed
        kinds = {key: str(a.dtype) for key, a in arrays.items() if a.dtype.kind not in "iuf"}
        raise TrajectoryError(f"every array (but name and interpolation) must hold real numbers (integer or float), got {kinds}")
    values = np.column_stack([a.astype(float) for a in arrays.values()])
    return list(arrays), values, meta
