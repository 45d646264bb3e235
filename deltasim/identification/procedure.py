"""The whole identification: logs -> filtered data -> estimate (ls, wls, iv, rls) -> fit and
validation (NRMSE, the garbled eq. 22 read as 1 − ‖x − x_ref‖/‖x_ref − mean(x_ref)‖) -> parameter file."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deltasim.differentiation import IdentificationFilter
from deltasim.dynamics import (
    ParameterSet,
)
from deltasim.errors import ConfigError, IdentificationError, user_file
from deltasim.geometry import PAPER_GEOMETRY, DeltaGeometry
from deltasim.identification.drive import DriveLog, check_same_robot, read_drive_log
from deltasim.identification.estimators import (
    LeastSquaresResult,
    batch_least_squares,
    group_weights,
    instrumental_variables,
    least_squares_rows,
    newey_west_covariance,
    poorly_excited,
    recursive_least_squares,
)
from deltasim.identification.instruments import instruments
from deltasim.identification.model import IdentificationData, Observation, check_excitation, condition_number, identification_data, make_model, observe, resolve_filter, stack
from deltasim.names import RENAMED_IDENTIFICATION_METHODS, DynamicModel, IdentificationMethod
from deltasim.outputs import write_json

_log = logging.getLogger(__name__)


IV_TOLERANCE = 1e-4
"""IV iterations stop when no parameter moves by more than this (relative) from one to the next."""


IV_MAX_ITERATIONS = 10


def nrmse(predicted: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Eq. (22) as the paper means it: 1 − ‖x − x_ref‖ / ‖x_ref − mean(x_ref)‖ per column."""
    x = np.asarray(predicted, float)
    ref = np.asarray(reference, float)
    spread = np.linalg.norm(ref - ref.mean(axis=0), axis=0)
    return 1.0 - np.linalg.norm(x - ref, axis=0) / np.where(spread > 0, spread, np.nan)


@dataclass(frozen=True, eq=False)
class LogFit:
    """One log's torque fit: the filtered measured and predicted torque at the kept samples, and NRMSE."""

    source: str
    trajectory: str
    velocity: str
    samples: int
    time_s: np.ndarray
    measured_nm: np.ndarray
    """Logged torque through the parallel filter, (n, 3)."""
    predicted_nm: np.ndarray
    """W θ through the parallel filter, (n, 3)."""
    raw_time_s: np.ndarray
    raw_torque_nm: np.ndarray
    """The logged torque as commanded, every sample (for the figure)."""

    @property
    def nrmse(self) -> np.ndarray:
        return nrmse(self.predicted_nm, self.measured_nm)


def _fit(model, theta: np.ndarray, data: IdentificationData, obs: Observation | None = None) -> LogFit:
    obs = observe(model, data) if obs is None else obs
    return LogFit(data.source, data.trajectory, data.velocity, len(data), obs.time_s, obs.torque_nm, obs.regressor @ theta,
                  data.time_s, data.torque_nm)


@dataclass(frozen=True)
class IVIteration:
    """One IV step: the estimate after it and its largest relative change."""

    theta: tuple[float, ...]
    change: float


@dataclass(frozen=True, eq=False)
class IdentificationResult:
    """Estimates, their quality and the validation of one identification run."""

    model: str
    method: str
    parameters: ParameterSet
    standard_deviation: np.ndarray
    """One-sigma uncertainty of each estimate: the larger of the white-noise formula's and the
    Newey-West one's, which allows for residuals correlated in time."""
    condition_number: float
    """Of the stacked observation matrix with columns scaled to unit norm."""
    condition_number_unscaled: float
    identification: tuple[LogFit, ...]
    validation: tuple[LogFit, ...]
    filter: IdentificationFilter
    equations: int
    """Rows of the stacked observation matrix (decimated samples × 3 joints)."""
    residual_std_nm: np.ndarray
    """Residual standard deviation of each joint over the identification logs (filtered torque), N·m."""
    geometry: DeltaGeometry = PAPER_GEOMETRY
    """The logs' robot."""
    robot_dir: str | None = None
    """The logs' robot folder, if they name one (the authors' delta otherwise)."""
    iv_iterations: tuple[IVIteration, ...] = ()
    iv_settled: bool | None = None
    forgetting: float = 1.0
    initial_covariance: float = 1e6

    @property
    def relative_standard_deviation_percent(self) -> np.ndarray:
        """100 σ_θ / |θ| per parameter."""
        values = np.abs(self.parameters.values)
        return 100.0 * self.standard_deviation / np.where(values > 0, values, np.nan)

    @property
    def poorly_excited(self) -> list[str]:
        """The parameters the data barely constrain (`estimators.poorly_excited`): every one when the
        logs give fewer than `MIN_EQUATIONS_PER_PARAMETER` equations per parameter."""
        return poorly_excited(self.parameters.names, self.relative_standard_deviation_percent, equations=self.equations)

    @property
    def samples(self) -> int:
        return sum(f.samples for f in self.identification)

    @property
    def nrmse_identification(self) -> np.ndarray:
        """(n_logs, 3)."""
        return np.array([f.nrmse for f in self.identification])

    @property
    def nrmse_validation(self) -> np.ndarray | None:
        """(n_logs, 3), or None without validation logs."""
        return np.array([f.nrmse for f in self.validation]) if self.validation else None

    def to_dict(self) -> dict:
        """The parameter file `deltasim.dynamics.load_parameters` reads, plus the provenance."""
        names = self.parameters.names
        doc = self.parameters.to_dict()
        rel = self.relative_standard_deviation_percent

        def fits(group: tuple[LogFit, ...]) -> list[dict]:
            return [{"log": f.source, "trajectory": f.trajectory, "velocity": f.velocity, "samples": f.samples,
                     "nrmse": [float(v) for v in f.nrmse]} for f in group]

        doc.update({
            "method": self.method,
            "standard_deviation": dict(zip(names, map(float, self.standard_deviation))),
            "relative_standard_deviation_percent": dict(zip(names, map(float, rel))),
            "poorly_excited": self.poorly_excited,
            "condition_number": self.condition_number,
            "condition_number_unscaled": self.condition_number_unscaled,
            "nrmse": {
                "identification": [[float(v) for v in row] for row in self.nrmse_identification],
                "validation": None if self.nrmse_validation is None else [[float(v) for v in row] for row in self.nrmse_validation],
            },
            "identification_logs": fits(self.identification),
            "validation_logs": fits(self.validation),
            "samples": self.samples,
            "equations": self.equations,
            "residual_std_nm": [float(v) for v in self.residual_std_nm],
            "filter": self.filter.to_dict(),
            "iv": None if self.method != IdentificationMethod.IV else {
                "iterations": len(self.iv_iterations), "settled": self.iv_settled, "tolerance": IV_TOLERANCE,
                "history": [{"theta": list(it.theta), "change": it.change} for it in self.iv_iterations]},
            "rls": {"forgetting": self.forgetting, "initial_covariance": self.initial_covariance} if self.method == IdentificationMethod.RLS else None,
        })
        return doc


def check_method(method: str) -> str:
    """The method's plain name; `ConfigError` for unknown or renamed names."""
    if method in RENAMED_IDENTIFICATION_METHODS:
        raise ConfigError(f"identification method {method!r} is now called {RENAMED_IDENTIFICATION_METHODS[method]!r} (ordinary least squares)")
    if not IdentificationMethod.has(method):
        raise ConfigError(f"unknown identification method {method!r}; valid: {IdentificationMethod.listing()}")
    return str(method)


def _as_list(logs) -> list:
    if logs is None:
        return []
    if isinstance(logs, (str, Path, IdentificationData, DriveLog)):
        return [logs]
    return list(logs)


def _drive(item) -> DriveLog:
    if isinstance(item, IdentificationData):
        return item.log
    if isinstance(item, DriveLog):
        return item
    return read_drive_log(item)


def _standard_deviation(estimate: LeastSquaresResult, obs, weights: np.ndarray | None, instruments: np.ndarray | None,
                        parameters: int) -> np.ndarray:
    """One σ per parameter: the larger of the white-noise formula's and the Newey-West one's
    (`newey_west_covariance`, over each joint's residuals in time order): never more optimistic
    than the residuals' correlation allows."""
    a, b = least_squares_rows(obs.regressor, obs.torque_nm, weights)
    residual = b - a @ estimate.theta
    if instruments is None:
        x = a
        bread = np.linalg.pinv(a.T @ a)
    else:
        x, _ = least_squares_rows(instruments, obs.torque_nm, weights)
        try:
            bread = np.linalg.inv(x.T @ a)
        except np.linalg.LinAlgError:
            bread = np.linalg.pinv(x.T @ a)
    hac = newey_west_covariance(x * residual[:, None], obs.groups, bread, parameters)
    white = np.diag(estimate.covariance)
    return np.sqrt(np.maximum(np.maximum(white, np.diag(hac)), 0.0))


def identify(
    logs,
    model: str = DynamicModel.PHYSICAL,
    method: str = IdentificationMethod.IV,
    validate=None,
    filter: IdentificationFilter = IdentificationFilter(),
    friction: bool = False,
    use_velocity_sensor: bool = True,
    forgetting: float = 1.0,
    initial_covariance: float = 1e6,
    iv_iterations: int = IV_MAX_ITERATIONS,
    iv_tolerance: float = IV_TOLERANCE,
    geometry: DeltaGeometry | None = None,
    robot_dir: str | Path | None = None,
) -> IdentificationResult:
    """Identify `model` on one or several logs, validate on others; eq. (16)-(22), IDIM-LS/WLS/IV.

    `logs` and `validate` are log paths, `DriveLog`s or prepared `IdentificationData` (one or a
    sequence). Every log must come from the same robot and control rate; the filter's defaults are
    chosen from the lowest closed-loop bandwidth of the identification logs' controllers and used
    for every log. The robot's geometry is the logs' (their metadata); `geometry`, if given, must
    be the same. `robot_dir`, if given, is the robot folder the logs were made on (checked against
    the hash they record, `robot.robot_of_run`): the truth column's folder when the logs' own
    record does not locate it.

    Raises
    ------
    LogError, IdentificationError, ConfigError
        Unreadable or incomplete logs, logs of different robots or rates, too few samples, a
        rank-deficient regressor, a model IV cannot simulate, bad options.
    """
    method = check_method(method)
    if method == IdentificationMethod.RLS and not (0.0 < forgetting <= 1.0):  # checked before the (slow) log read
        raise ConfigError(f"forgetting factor must be in (0, 1], got {forgetting!r}")
    if method == IdentificationMethod.RLS and not (initial_covariance > 0 and math.isfinite(initial_covariance)):
        raise ConfigError(f"initial covariance must be a positive number, got {initial_covariance!r}")
    if not (isinstance(iv_iterations, int) and iv_iterations >= 1):
        raise ConfigError(f"IV iterations must be an integer >= 1, got {iv_iterations!r}")
    items, checks = _as_list(logs), _as_list(validate)
    if not items:
        raise ConfigError("identify needs at least one log")
    drives = [_drive(i) for i in items]
    vdrives = [_drive(i) for i in checks]
    check_same_robot(drives + vdrives)
    if geometry is not None and geometry != drives[0].geometry:
        raise IdentificationError(f"{drives[0].source} was logged on another robot than the geometry given "
                                  f"(differs in {', '.join(k for k, v in geometry.to_dict().items() if drives[0].geometry.to_dict().get(k) != v)})")
    geometry = drives[0].geometry
    recorded_dir = drives[0].robot.get("path")
    if robot_dir is not None:
        from deltasim.robot.folder import robot_of_run

        for d in drives + vdrives:
            folder = robot_of_run({"robot": d.robot}, robot_dir, where=d.source)
            if folder.geometry != geometry:
                raise IdentificationError(f"{d.source} was logged on another geometry than the robot in {robot_dir}")
        recorded_dir = str(robot_dir)
    dyn = make_model(model, geometry, friction)
    p = len(dyn.parameter_names)
    resolved = resolve_filter(filter, drives)

    def prepare(item, drive: DriveLog) -> IdentificationData:
        if isinstance(item, IdentificationData) and item.filter == resolved:
            return item
        return identification_data(drive, resolved, p, use_velocity_sensor)

    data = [prepare(i, d) for i, d in zip(items, drives)]
    vdata = [prepare(i, d) for i, d in zip(checks, vdrives)]
    observations = [observe(dyn, d) for d in data]
    obs = stack(observations)
    sources = ", ".join(Path(d.source).name for d in data)
    check_excitation(dyn, obs.regressor, sources)
    cond = condition_number(obs.regressor, scaled=True)
    cond_raw = condition_number(obs.regressor, scaled=False)

    history: list[IVIteration] = []
    settled: bool | None = None
    weights: np.ndarray | None = None
    v = None
    if method == IdentificationMethod.LS:
        estimate = batch_least_squares(obs.regressor, obs.torque_nm)
    elif method == IdentificationMethod.RLS:
        rls = recursive_least_squares(obs.regressor, obs.torque_nm, forgetting=forgetting, initial_covariance=initial_covariance)
        a, b = least_squares_rows(obs.regressor, obs.torque_nm, None)
        sigma2 = float(np.sum((a @ rls.theta - b) ** 2) / max(a.shape[0] - p, 1))
        estimate = LeastSquaresResult(rls.theta, sigma2, sigma2 * np.linalg.pinv(a.T @ a))
    else:
        weights = group_weights(obs.regressor, obs.torque_nm, obs.groups)
        estimate = batch_least_squares(obs.regressor, obs.torque_nm, weights)
        if method == IdentificationMethod.IV:
            settled = False
            for _ in range(iv_iterations):
                v = stack([instruments(dyn, estimate.theta, d) for d in data])
                new = instrumental_variables(obs.regressor, v.regressor, obs.torque_nm, weights)
                change = float(np.max(np.abs(new.theta - estimate.theta) / np.maximum(np.abs(estimate.theta), 1e-300)))
                history.append(IVIteration(tuple(float(x) for x in new.theta), change))
                estimate = new
                if change < iv_tolerance:
                    settled = True
                    break
            if not settled:
                _log.warning("IV did not settle in %d iterations (last relative change %.2g > %.2g)", iv_iterations, history[-1].change, iv_tolerance)
    theta = estimate.theta
    std = _standard_deviation(estimate, obs, weights, None if v is None else v.regressor, p)
    if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(std))):
        peak = float(np.max(np.abs(obs.torque_nm)))
        raise IdentificationError(f"{sources}: the {dyn.name} model's estimates are not finite (the filtered torques reach "
                                  f"{peak:.3g} N·m: a diverged run?); nothing written")
    residual = obs.torque_nm - obs.regressor @ theta
    label = f"{method} on {sources}"
    return IdentificationResult(
        model=dyn.name, method=method, parameters=ParameterSet(dyn.name, tuple(dyn.parameter_names), np.asarray(theta, float), label),
        standard_deviation=std, condition_number=cond, condition_number_unscaled=cond_raw,
        identification=tuple(_fit(dyn, theta, d, o) for d, o in zip(data, observations)),
        validation=tuple(_fit(dyn, theta, d) for d in vdata),
        filter=resolved, equations=int(obs.regressor.shape[0] * 3),
        residual_std_nm=np.sqrt(np.mean(residual**2, axis=0)), geometry=geometry, robot_dir=recorded_dir,
        iv_iterations=tuple(history), iv_settled=settled, forgetting=float(forgetting), initial_covariance=float(initial_covariance),
    )


def write_parameter_file(result: IdentificationResult, path: str | Path, command: str | None = None) -> Path:
    """Write the parameter file (`IdentificationResult.to_dict`, plus the command) as indented JSON."""
    path = Path(path)
    doc = result.to_dict()
    if command is not None:
        doc["command"] = command
    with user_file(path.parent, "create the folder"):
        path.parent.mkdir(parents=True, exist_ok=True)
    return write_json(path, doc, "write the parameter file")  # whole, never NaN (deltasim.outputs)
