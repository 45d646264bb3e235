"""The identification model: the filtered joint state, the observation matrix W of a dynamic model
(τ = W θ, eq. 14-15 or 20), its conditioning and whether the data excite every parameter."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deltasim.differentiation import IdentificationFilter
from deltasim.dynamics import (
    PAPER_JOINT_COLUMNS,
    DynamicState,
    PaperModel,
    PhysicalModel,
)
from deltasim.errors import ConfigError, IdentificationError
from deltasim.geometry import PAPER_GEOMETRY, DeltaGeometry
from deltasim.identification.drive import DriveLog, drive_log, platform_rates, read_drive_log
from deltasim.kinematics import DeltaKinematics
from deltasim.names import DynamicModel

RANK_TOLERANCE = 1e-7
"""Relative singular value (columns scaled to unit norm) below which a direction of θ counts as
not excited; about 1/σ of a torque measured to 0.1 % over 10⁴ samples."""


SCALED_CONDITION_WARNING = 1e4
"""Condition number (columns scaled) above which the estimates are called sensitive to noise."""


@dataclass(frozen=True, eq=False)
class IdentificationData:
    """One log prepared for identification: the filtered joint state at the log's rate, SI units.

    `state` is what the dynamic models take (angles, rates, accelerations from the position filter;
    the platform's p and p̈ from the kinematics of those angles); `torque_nm` is the raw commanded
    torque. `observe` turns both into the filtered, decimated rows of the IDIM.
    """

    source: str
    trajectory: str
    time_s: np.ndarray
    state: DynamicState
    torque_nm: np.ndarray
    """Commanded torque, raw, (N, 3), N·m, lifting-positive."""
    filter: IdentificationFilter
    """The resolved filter (every number filled in)."""
    velocity: str
    """Where α̇ came from: ``"sensor"`` (the log's velocity sensor) or ``"angles"`` (differentiated)."""
    log: DriveLog

    def __len__(self) -> int:
        return int(self.time_s.shape[0])


def joint_state(kinematics: DeltaKinematics, alpha, alpha_dot, alpha_ddot) -> DynamicState:
    """The models' state from joint angles, rates and accelerations: p by forward kinematics,
    ṗ and p̈ by the Jacobian (`platform_rates`)."""
    position = kinematics.forward(alpha)
    _, acceleration = platform_rates(kinematics, position, alpha, alpha_dot, alpha_ddot)
    return DynamicState(position, acceleration, alpha, alpha_dot, alpha_ddot)


def resolve_filter(filter: IdentificationFilter, logs: Sequence[DriveLog]) -> IdentificationFilter:
    """`filter` with its defaults chosen from the lowest closed-loop bandwidth among `logs`."""
    if filter.is_resolved:
        return filter
    loops = [log.closed_loop for log in logs]
    bandwidth = min(loop.bandwidth_hz for loop in loops if loop is not None) if all(loops) else None
    return filter.resolved(bandwidth, logs[0].sample_rate_hz)


def identification_data(log, filter: IdentificationFilter = IdentificationFilter(), n_parameters: int = 14,
                        use_velocity_sensor: bool = True) -> IdentificationData:
    """Filter and differentiate one log (a `RunLog` or `DriveLog`); check it is long enough.

    Raises
    ------
    IdentificationError
        If the log is shorter than the filter needs (`IdentificationFilter.minimum_samples`), not
        uniformly sampled, or has non-finite values in a channel the identification needs.
    """
    drive = log if isinstance(log, DriveLog) else drive_log(log)
    resolved = resolve_filter(filter, [drive])
    if abs(resolved.sample_rate_hz - drive.sample_rate_hz) > 1e-6 * drive.sample_rate_hz:  # type: ignore[operator]
        raise IdentificationError(f"{drive.source}: sampled at {drive.sample_rate_hz:g} Hz, the filter was set for {resolved.sample_rate_hz:g} Hz")
    need = resolved.minimum_samples(n_parameters)
    if len(drive) < need:
        raise IdentificationError(
            f"{drive.source}: log too short for the identification filter: {len(drive)} samples, need at least {need} "
            f"(2 × {resolved.edge_samples} settling samples of the {resolved.cutoff_hz:.3g} Hz filter + {n_parameters} samples "
            f"decimated by {resolved.decimation})")
    velocity = drive.alpha_dot_measured_rad_s if use_velocity_sensor else None
    alpha, alpha_dot, alpha_ddot = resolved.positions(drive.alpha_measured_rad, velocity)
    state = joint_state(DeltaKinematics(drive.geometry), alpha, alpha_dot, alpha_ddot)
    return IdentificationData(drive.source, drive.trajectory, drive.time_s, state, drive.torque_nm, resolved,
                              "angles" if velocity is None else "sensor", drive)


def load_identification_data(path: str | Path, filter: IdentificationFilter = IdentificationFilter(), n_parameters: int = 14,
                             use_velocity_sensor: bool = True) -> IdentificationData:
    """Read a run log and prepare it (`read_drive_log`, `identification_data`); one-line errors for bad logs."""
    return identification_data(read_drive_log(path), filter, n_parameters, use_velocity_sensor)


@dataclass(frozen=True, eq=False)
class Observation:
    """Rows of the IDIM for one log or a stack of logs: W (n, 3, p) and τ (n, 3), filtered and decimated."""

    regressor: np.ndarray
    torque_nm: np.ndarray
    time_s: np.ndarray
    """(n,) times of the kept samples."""
    groups: np.ndarray
    """(n, 3) integer label of each row's (log, joint) pair: the WLS weighting groups."""

    def __len__(self) -> int:
        return int(self.regressor.shape[0])


def observe(model, data: IdentificationData, state: DynamicState | None = None) -> Observation:
    """The parallel-filtered, decimated observation matrix and torque of one log.

    ``state`` replaces the log's filtered state (the instruments' simulated state); the torque is
    always the log's.

    Raises
    ------
    IdentificationError
        If the regressor is not finite (a singular configuration).
    """
    state = data.state if state is None else state
    full = model.regressor(state)
    if not np.all(np.isfinite(full)):
        bad = int(np.argmax(~np.all(np.isfinite(full), axis=(1, 2))))
        raise IdentificationError(f"{data.source}: the {model.name} regressor is not finite at t = {data.time_s[bad]:.3f} s (singular configuration?)")
    kept = data.filter.kept(len(data))
    regressor = data.filter.parallel(full)
    torque = data.filter.parallel(data.torque_nm)
    return Observation(regressor, torque, data.time_s[kept], np.tile(np.arange(3), (len(regressor), 1)))


def stack(observations: Sequence[Observation]) -> Observation:
    """Rows of several logs one after the other; each log's joints get their own weighting groups."""
    groups = [obs.groups % 3 + 3 * i for i, obs in enumerate(observations)]
    return Observation(np.concatenate([o.regressor for o in observations]), np.concatenate([o.torque_nm for o in observations]),
                       np.concatenate([o.time_s for o in observations]), np.concatenate(groups))


def make_model(name: str, geometry: DeltaGeometry = PAPER_GEOMETRY, friction: bool = False):
    """The dynamic model `paper` (eq. 20) or `physical` (eq. 14-15, optionally with viscous friction)."""
    if name == DynamicModel.PAPER:
        if friction:
            raise ConfigError("--friction applies to the physical model only (eq. 20 has no friction term)")
        return PaperModel()
    if name == DynamicModel.PHYSICAL:
        return PhysicalModel(geometry, friction=friction)
    raise ConfigError(f"unknown dynamic model {name!r}; valid: {DynamicModel.listing()}")


def condition_number(regressor: np.ndarray, scaled: bool = True) -> float:
    """2-norm condition number of the stacked regressor (rows = samples × joints).

    ``scaled=True`` divides every column by its 2-norm first, which removes the arbitrary effect
    of units (e.g. the paper model's positions in mm) and is the number that says how well the
    data separate the parameters; ``scaled=False`` is the raw matrix as the estimator sees it.
    """
    a = np.asarray(regressor, float).reshape(-1, regressor.shape[-1])
    if scaled:
        norms = np.linalg.norm(a, axis=0)
        a = a / np.where(norms > 0, norms, 1.0)
    s = np.linalg.svd(a, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0 else math.inf


EXCITATION_FLOORS = {"alpha_ddot": 1e-2, "alpha_dot": 1e-3, "position_mm": 0.1}
"""RMS below which a column counts as not excited: α̈ (rad/s²), α̇ (rad/s), and the paper
model's platform-position columns x sin α, y sin α (mm). About 1/100 of what T1 produces. A
robot standing still under feedback still jitters (~1e-4 rad/s², ~1e-6 mm), enough to make such
a column numerically independent once scaled, not enough to measure its parameter."""


def _column_kinds(model) -> list[str]:
    if model.name == DynamicModel.PAPER:
        kinds = ["alpha_ddot"] + ["geometric"] * 13
        for ia, ib, _, _ in PAPER_JOINT_COLUMNS:
            kinds[ia] = kinds[ib] = "position_mm"
        return kinds
    kinds = ["alpha_ddot", "geometric", "geometric"]
    if getattr(model, "friction", False):
        kinds.append("alpha_dot")
    return kinds


def check_excitation(model, regressor: np.ndarray, source: str = "log") -> None:
    """Raise `IdentificationError` naming the parameters the data do not excite.

    Two tests: a column driven by α̈ (or α̇) whose RMS is below `EXCITATION_FLOORS` (a robot
    that stands still), then the null space of the column-scaled regressor (singular values
    below `RANK_TOLERANCE` relative): the parameters with a share above 10 % in a null
    direction are named (they can only be identified in combination).
    """
    a = np.asarray(regressor, float).reshape(-1, regressor.shape[-1])
    names = list(model.parameter_names)
    rms = np.sqrt(np.mean(a**2, axis=0))
    weak = [n for n, kind, r in zip(names, _column_kinds(model), rms) if kind in EXCITATION_FLOORS and r < EXCITATION_FLOORS[kind]]
    weak += [n for n, r in zip(names, rms) if r == 0 and n not in weak]
    if weak:
        raise IdentificationError(
            f"{source}: not enough excitation for the {model.name} model: {', '.join(weak)} not excited "
            f"(RMS of what drives them below its floor: α̈ 0.01 rad/s², α̇ 0.001 rad/s, x sin α / y sin α 0.1 mm); "
            f"log a run that moves every joint and the platform in x and y, such as T1 or a `deltasim excite` trajectory")
    scaled = a / np.linalg.norm(a, axis=0)
    _, s, vt = np.linalg.svd(scaled, full_matrices=False)
    null = vt[s < RANK_TOLERANCE * s[0]]
    if len(null):
        share = np.sqrt(np.sum(null**2, axis=0))
        involved = [n for n, w in zip(names, share) if w > 0.1]
        raise IdentificationError(
            f"{source}: rank-deficient regressor for the {model.name} model ({len(null)} of {len(names)} directions not excited): "
            f"{', '.join(involved)} cannot be separated on this log; use a trajectory that moves every joint and the platform in x, y and z")
