"""Parameter identification from run logs the way a real robot is identified.

Only what a real drive provides is used: the measured joint angles (``/state.alpha_measured_rad``),
the measured joint velocity when the log's metadata says the robot has a velocity sensor
(``/state.alpha_dot_measured_rad_s``), and the commanded torque (``/control.torque_nm``). The
simulator's true state (``alpha_rad``, MuJoCo's platform position) and the scenario's external
disturbance are never read; the platform's position, velocity and acceleration come from the
forward kinematics of the filtered angles.

The inverse dynamic identification model (IDIM): a dynamic model of `deltasim.dynamics`
(`PaperModel`, eq. 20, or `PhysicalModel`, eq. 14-15) gives τ = W(q, q̇, q̈) θ; W is evaluated on
the angles after the position filter, then W and τ go through the same parallel filter and
decimation (`deltasim.differentiation.IdentificationFilter`, cut-offs from the closed-loop
bandwidth), and the rows of every log are stacked (several logs of the same robot and control
rate may be stacked). θ is estimated by

* ``ls``: ordinary least squares; ``wls``: weighted least squares, each joint of each log weighted
  by the inverse of its residual standard deviation (Gautier's WLS);
* ``iv``: instrumental variables (IDIM-IV, Janot et al. 2014): the instruments are the observation
  matrix of a *simulated* robot that obeys the model identified so far, driven by the same
  controller (gains, CTC parameters, velocity signal, from the log's metadata) along the logged
  reference in closed loop; its state is noise-free, so the instruments are uncorrelated with the
  sensor noise that biases least squares. Started from WLS and iterated until the estimate
  settles (Gautier, Janot, Vandanjon 2013);
* ``rls``: recursive least squares, eq. (16)-(19), with a forgetting factor and P(0) = δ I.

The standard deviations are σ̂² (WᵀW)⁻¹ of the weighted rows (for IV the sandwich
σ̂² (VᵀW)⁻¹VᵀV(WᵀV)⁻¹, which is the same when V = W), σ̂² the residual variance; relative
deviations above `POORLY_EXCITED_PERCENT` (and ten times the best one) name the poorly excited
parameters.

How eq. (17)-(19) are read
--------------------------
The printed equations are garbled (a ψ(k−1) in the denominators, a ``+`` and a stray e(k) in
the covariance update). They are read as the standard RLS of Ljung (1999), eq. (11.47), which
is what the symbols name: with the sample's regressor Ψ(k) (p × m, y(k) = Ψ(k)ᵀ θ, m = 3
joint rows at once),

    e(k) = y(k) − Ψ(k)ᵀ θ̂(k−1)                                  (19)
    K(k) = P(k−1) Ψ(k) [λ I + Ψ(k)ᵀ P(k−1) Ψ(k)]⁻¹
    θ̂(k) = θ̂(k−1) + K(k) e(k)                                   (17)
    P(k) = [P(k−1) − K(k) Ψ(k)ᵀ P(k−1)] / λ                      (18)

With λ = 1 and P(0) → ∞ this equals batch least squares exactly; with finite δ the estimate is
that of a ridge prior ‖θ − θ̂(0)‖²/δ, negligible for δ ≫ 1/σ_min(Y)².

Validation measure (eq. 22, garbled in print): NRMSE = 1 − ‖x − x_ref‖ / ‖x_ref − mean(x_ref)‖
per joint (1 is a perfect fit, 0 is no better than the mean), x the model's torque W θ, x_ref
the logged torque, both through the parallel filter (the torque above the band is sensor noise
that the closed loop turned into torque, which no model of the robot predicts).

References
----------
Angel & Viola (2018), eq. (16)-(22), Tables 2-3. L. Ljung, System Identification (1999),
Section 11.2. M. Gautier, "Dynamic identification of robots with power model", ICRA 1997.
M. Gautier, A. Janot, P.-O. Vandanjon, "A new closed-loop output error method for parameter
identification of robot dynamics", IEEE TCST 21 (2013) 428-444. A. Janot, P.-O. Vandanjon,
M. Gautier, "A generic instrumental variable approach for industrial robot identification",
IEEE TCST 22 (2014) 132-145.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deltasim.control.gains import Gains
from deltasim.differentiation import IdentificationFilter, closed_loop_bandwidth_hz
from deltasim.dynamics import (
    FRICTION_PARAMETER_NAME,
    PAPER_JOINT_COLUMNS,
    DynamicState,
    PaperModel,
    ParameterSet,
    PhysicalModel,
    load_authors_theta,
    parameters_from_dict,
)
from deltasim.errors import ConfigError, DeltaSimError, IdentificationError, LogError, user_file
from deltasim.geometry import PAPER_GEOMETRY, DeltaGeometry
from deltasim.kinematics import DeltaKinematics
from deltasim.names import RENAMED_IDENTIFICATION_METHODS, Controller, DerivativeInput, DynamicModel, IdentificationMethod, VelocitySource
from deltasim.outputs import save_figure, write_json
from deltasim.trajectory import JointReference

__all__ = [
    "PAPER_TABLE2",
    "PAPER_TABLE3",
    "POORLY_EXCITED_PERCENT",
    "SCALED_CONDITION_WARNING",
    "ClosedLoop",
    "DriveLog",
    "IdentificationData",
    "IdentificationFilter",
    "IdentificationResult",
    "LeastSquaresResult",
    "Observation",
    "RLSResult",
    "SimulatedRun",
    "batch_least_squares",
    "check_excitation",
    "condition_number",
    "drive_log",
    "format_estimates",
    "format_nrmse",
    "group_weights",
    "identification_data",
    "identify",
    "instrumental_variables",
    "instruments",
    "load_identification_data",
    "make_model",
    "nrmse",
    "observe",
    "plot_predictions",
    "poorly_excited",
    "read_drive_log",
    "recursive_least_squares",
    "simulate_model",
    "stack",
    "write_parameter_file",
]

PAPER_TABLE2 = (0.070, 0.023, 1e-5, 0.006, 0.253, 1.12, 8e-3, 6e-3, 0.006, 1.0, 8e-3, 6e-3, 0.006, 1.0)
"""Table 2 of the paper, θ1..θ14 as printed (magnitudes; signs and θ2 differ from the authors'
own vector, see ``deltasim/data/reference/README.md``)."""
PAPER_TABLE3 = {"T1": (0.879, 0.884, 0.883), "T2": (0.800, 0.881, 0.866)}
"""Table 3: NRMSE of the torque per joint, identification (T1) and validation (T2)."""

_log = logging.getLogger(__name__)

_RANK_TOLERANCE = 1e-7
"""Relative singular value (columns scaled to unit norm) below which a direction of θ counts as
not excited; about 1/σ of a torque measured to 0.1 % over 10⁴ samples."""
SCALED_CONDITION_WARNING = 1e4
"""Condition number (columns scaled) above which the estimates are called sensitive to noise."""
POORLY_EXCITED_PERCENT = 10.0
"""A parameter whose relative standard deviation exceeds 10 % (and ten times the best-determined
parameter's) is reported as poorly excited: the data barely constrain it."""
IV_TOLERANCE = 1e-4
"""IV iterations stop when no parameter moves by more than this (relative) from one to the next."""
IV_MAX_ITERATIONS = 10
SIMULATION_DIVERGENCE_RAD = 0.5
"""A simulated robot further than this from the reference has lost track: the model cannot be
simulated in closed loop (instruments from it would be meaningless)."""


# -- what a drive provides -------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class ClosedLoop:
    """The controller that ran in a log (from its metadata): what IV needs to re-run the loop."""

    controller: str
    gains: Gains
    options: dict
    """Keyword options of the outer loop (the FOPID's ``derivative_input``)."""
    parameters: ParameterSet
    """The CTC law's model parameters (the authors' θ, or an identified set)."""
    velocity_from_difference: bool
    """The controller's velocity signal was the backward difference of the measured angles."""

    @property
    def bandwidth_hz(self) -> float:
        """Closed-loop −3 dB bandwidth of computed torque with these gains (`closed_loop_bandwidth_hz`)."""
        return closed_loop_bandwidth_hz(self.gains)

    def computed_torque(self, geometry: DeltaGeometry, dt_s: float):
        """A fresh `deltasim.control.ctc.ComputedTorque` with this loop's outer loop and parameters."""
        from deltasim.control.ctc import ComputedTorque
        from deltasim.control.gains import make_controller

        return ComputedTorque(make_controller(self.controller, self.gains, dt_s=dt_s, **self.options), self.parameters, geometry)


@dataclass(frozen=True, eq=False)
class DriveLog:
    """One run log reduced to what a real robot's drive provides, plus the run's description (SI)."""

    source: str
    trajectory: str
    time_s: np.ndarray
    sample_rate_hz: float
    alpha_measured_rad: np.ndarray
    """(N, 3) the encoder angles (noise, quantisation: whatever the scenario did to them)."""
    alpha_dot_measured_rad_s: np.ndarray | None
    """(N, 3) the velocity sensor's signal, or None when the robot has no velocity sensor."""
    torque_nm: np.ndarray
    """(N, 3) commanded motor torque, lifting-positive (no disturbance: a drive does not measure it)."""
    reference: JointReference
    """The logged reference as a `deltasim.trajectory.JointReference` (platform ṗ, p̈ by kinematics)."""
    geometry: DeltaGeometry
    """The robot the log was recorded on (its metadata; the authors' if the log does not say)."""
    robot: dict
    """The metadata's robot record (name, hash, folder path; empty for older logs)."""
    closed_loop: ClosedLoop | None
    """The controller that ran, or None if the metadata does not say (then IV cannot be used)."""

    def __len__(self) -> int:
        return int(self.time_s.shape[0])


def _velocity_source(metadata: dict) -> str | None:
    scenario = metadata.get("scenario") if isinstance(metadata, dict) else None
    source = scenario.get("velocity_source") if isinstance(scenario, dict) else None
    return str(source) if VelocitySource.has(source) else None


def _closed_loop_of(metadata: dict, where: str) -> ClosedLoop | None:
    """The log's controller, or None if the metadata does not describe one deltasim can rebuild."""
    from deltasim.config import dataclass_kwargs
    from deltasim.control.gains import FOPIDGains, IOPIDGains

    if not isinstance(metadata, dict) or not Controller.has(metadata.get("controller")):
        return None
    controller = str(metadata["controller"])
    try:
        cls = FOPIDGains if controller == Controller.FOPID else IOPIDGains
        gains = cls(**dataclass_kwargs(cls, metadata.get("gains") or {}, f"{where}: gains", ConfigError))
        parameters = parameters_from_dict(metadata.get("parameters") or {}, f"{where}: CTC parameters")
    except (ConfigError, TypeError):
        return None
    options = {"derivative_input": metadata.get("fopid_derivative", DerivativeInput.RATE.value)} if controller == Controller.FOPID else {}
    return ClosedLoop(controller, gains, options, parameters, _velocity_source(metadata) == VelocitySource.DIFFERENCE)


def _log_reference(run, kinematics: DeltaKinematics, dt_s: float) -> JointReference:
    """The logged /reference as a `JointReference`; the platform's ṗ and p̈ from the joint reference."""
    alpha = np.asarray(run.reference_alpha_rad, float)
    alpha_dot = np.asarray(run.reference_alpha_dot_rad_s, float)
    alpha_ddot = np.asarray(run.reference_alpha_ddot_rad_s2, float)
    position = np.asarray(run.reference_position_mm, float) * 1e-3
    velocity, acceleration = _platform_rates(kinematics, position, alpha, alpha_dot, alpha_ddot)
    return JointReference(name=str(run.metadata.get("run", "log")) if isinstance(run.metadata, dict) else "log", dt_s=dt_s,
                          t_s=np.asarray(run.time_s, float), position_m=position, velocity_m_s=velocity, acceleration_m_s2=acceleration,
                          alpha_rad=alpha, alpha_dot_rad_s=alpha_dot, alpha_ddot_rad_s2=alpha_ddot)


def _platform_rates(kinematics: DeltaKinematics, position, alpha, alpha_dot, alpha_ddot) -> tuple[np.ndarray, np.ndarray]:
    """ṗ = J⁻¹ α̇ and p̈ = J⁻¹ (α̈ − J̇ ṗ) (the joint-space relations of `deltasim.kinematics` inverted)."""
    jac = kinematics.jacobian(position, alpha)
    velocity = np.linalg.solve(jac, alpha_dot[..., None])[..., 0]
    jdot = kinematics.jacobian_dot(position, alpha, velocity, alpha_dot)
    acceleration = np.linalg.solve(jac, (alpha_ddot - np.einsum("...ij,...j->...i", jdot, velocity))[..., None])[..., 0]
    return velocity, acceleration


def drive_log(run) -> DriveLog:
    """What a drive provides from a `deltasim.logs.RunLog`, checked: uniform rate, finite channels.

    Raises
    ------
    IdentificationError
        If the samples are not uniformly spaced or a needed channel has non-finite values.
    """
    metadata = run.metadata if isinstance(run.metadata, dict) else {}
    source = str(run.path)
    t = np.asarray(run.time_s, float)
    if len(t) < 3:
        raise IdentificationError(f"{source}: log too short for identification: {len(t)} samples")
    steps = np.diff(t)
    dt = float(np.median(steps))
    if not dt > 0 or np.max(np.abs(steps - dt)) > 1e-3 * dt + 1e-9:
        raise IdentificationError(f"{source}: samples are not uniformly spaced in time (steps {steps.min():.6g}..{steps.max():.6g} s); the filters need a uniform rate")
    sensor = _velocity_source(metadata) == VelocitySource.SENSOR
    channels = {
        "/state.alpha_measured_rad": run.alpha_measured_rad,
        "/control.torque_nm": run.torque_nm,
        "/reference.alpha_rad": run.reference_alpha_rad,
    }
    if sensor:
        channels["/state.alpha_dot_measured_rad_s"] = run.alpha_dot_measured_rad_s
    for name, values in channels.items():
        bad = ~np.all(np.isfinite(values), axis=-1)
        if bad.any():
            raise IdentificationError(f"{source}: channel {name} has non-finite values from t = {t[int(np.argmax(bad))]:.3f} s")
    disturbance = np.nan_to_num(np.asarray(run.disturbance_nm, float))
    if np.any(disturbance):
        _log.warning("%s: the run had an external disturbance torque; a drive does not measure it, so it enters the fit as error", source)
    record = metadata.get("geometry")
    try:
        geometry = DeltaGeometry.from_dict(record) if isinstance(record, dict) else PAPER_GEOMETRY
    except DeltaSimError as exc:
        raise IdentificationError(f"{source}: the log's geometry is not usable: {exc}") from None
    trajectory = metadata.get("trajectory")
    name = str(trajectory.get("name", "")) if isinstance(trajectory, dict) else ""
    return DriveLog(
        source=source, trajectory=name, time_s=t, sample_rate_hz=1.0 / dt,
        alpha_measured_rad=np.asarray(run.alpha_measured_rad, float),
        alpha_dot_measured_rad_s=np.asarray(run.alpha_dot_measured_rad_s, float) if sensor else None,
        torque_nm=np.asarray(run.torque_nm, float),
        reference=_log_reference(run, DeltaKinematics(geometry), dt),
        geometry=geometry, robot=dict(metadata["robot"]) if isinstance(metadata.get("robot"), dict) else {},
        closed_loop=_closed_loop_of(metadata, source),
    )


def read_drive_log(path: str | Path) -> DriveLog:
    """Read a run log (`deltasim.logs.read_run`) and keep what a drive provides (`drive_log`).

    Raises
    ------
    LogError
        If the file is missing, is not an MCAP run log, or lacks a channel (the message names it).
    IdentificationError
        See `drive_log`.
    """
    from deltasim.logs import read_run

    path = Path(path)
    if path.is_dir():
        raise LogError(f"{path} is a folder, not a log file")
    if not path.is_file():
        raise LogError(f"{path}: no such log file")
    try:
        run = read_run(path)
    except LogError as exc:
        raise LogError(f"{exc} (identification needs /state joint positions, /reference and /control torques)") from None
    if not run.complete:
        _log.warning("%s is incomplete (%s); identifying from the %d steps it holds", path, run.reason, len(run))
    stop = _first_stop(path)
    if stop is not None:
        keep = int(np.searchsorted(np.asarray(run.time_s), stop[0]))
        _log.warning("%s: %s; the dynamic models have no stop forces, so only the %d samples before it are used", path, stop[1], keep)
        run = dataclasses.replace(run, record=run.record.head(keep))
    return drive_log(run)


def _first_stop(path: Path) -> tuple[float, str] | None:
    """(time, message) of the log's first mechanical-stop event, or None (also for logs without events)."""
    from deltasim.logs import EVENTS_TOPIC, read_channel

    try:
        times, events = read_channel(path, EVENTS_TOPIC)
    except LogError:
        return None
    stops = [(float(t), str(e.get("message", "a mechanical stop"))) for t, e in zip(times, events)
             if isinstance(e, dict) and e.get("kind") == "mechanical_stop"]
    return min(stops) if stops else None


def check_same_robot(logs: Sequence[DriveLog]) -> None:
    """Raise `IdentificationError` if the logs come from different robots or control rates.

    Logs of different robots (geometry in the metadata) describe different parameter vectors;
    logs at different rates would need different filters.
    """
    first = logs[0]
    for other in logs[1:]:
        if abs(other.sample_rate_hz - first.sample_rate_hz) > 1e-6 * first.sample_rate_hz:
            raise IdentificationError(
                f"cannot stack logs at different control rates: {first.source} at {first.sample_rate_hz:g} Hz, "
                f"{other.source} at {other.sample_rate_hz:g} Hz")
        hashes = (first.robot.get("hash"), other.robot.get("hash"))
        if None not in hashes and hashes[0] != hashes[1]:
            raise IdentificationError(f"cannot stack logs of different robots: {first.source} is robot {first.robot.get('name')!r}, "
                                      f"{other.source} is robot {other.robot.get('name')!r} (their robot folders' hashes differ)")
        if other.geometry != first.geometry:
            a, b = first.geometry.to_dict(), other.geometry.to_dict()
            differ = [k for k in a if a[k] != b.get(k)]
            raise IdentificationError(
                f"cannot stack logs of different robots: {first.source} and {other.source} differ in geometry "
                f"({', '.join(f'{k} {a[k]} vs {b[k]}' for k in differ[:3])})")


# -- the identification model: filtered state, observation matrix ---------------------------------------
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
    ṗ and p̈ by the Jacobian (`_platform_rates`)."""
    position = kinematics.forward(alpha)
    _, acceleration = _platform_rates(kinematics, position, alpha, alpha_dot, alpha_ddot)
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


# -- instruments: the identified model simulated in the log's closed loop ------------------------------
@dataclass(frozen=True, eq=False)
class SimulatedRun:
    """A simulated robot that obeys a dynamic model, in closed loop along a logged reference."""

    alpha_rad: np.ndarray
    alpha_dot_rad_s: np.ndarray
    alpha_ddot_rad_s2: np.ndarray
    torque_nm: np.ndarray
    """The controller's torques (N·m, lifting-positive), all (N, 3)."""


def simulate_model(model, theta: np.ndarray, log: DriveLog) -> SimulatedRun:
    """Run the log's controller on a robot that obeys `model` with `theta`, along the log's reference.

    The same computed-torque law (gains, CTC parameters) and velocity signal as the log (the
    velocity sensor, or the backward difference of the angles), noise-free sensors, the model's
    forward dynamics (`PhysicalModel.forward_dynamics`: eq. 14-15 solved together for α̈)
    integrated by semi-implicit Euler at the log's rate (MuJoCo's integrator), starting at rest
    on the reference like the logged run.

    Raises
    ------
    IdentificationError
        If the log does not say which controller ran, `theta` is not a simulable robot (a negative
        inertia or mass), or the simulated robot loses the reference.
    """
    loop = log.closed_loop
    if loop is None:
        raise IdentificationError(f"{log.source}: the log's metadata does not describe its controller (controller, gains, "
                                  "CTC parameters), so its closed loop cannot be simulated for IV; use --method wls")
    dt = 1.0 / log.sample_rate_hz
    try:
        forward = model.forward_dynamics(np.asarray(theta, float), log.geometry)
    except ConfigError as exc:
        raise IdentificationError(f"{log.source}: cannot simulate the model identified so far: {exc}") from None
    ctc = loop.computed_torque(log.geometry, dt)
    reference = log.reference
    ctc.prepare(reference)
    ctc.reset()
    n = len(reference)
    alpha_log, alpha_dot_log, alpha_ddot_log, torque_log = (np.empty((n, 3)) for _ in range(4))
    alpha = np.array(reference.alpha_rad[0], float)
    alpha_dot = np.zeros(3)
    previous = alpha
    difference = loop.velocity_from_difference
    torque_at, acceleration = ctc.torque_at, forward.acceleration
    for k in range(n):
        measured_dot = (alpha - previous) / dt if (difference and k) else alpha_dot
        previous = alpha
        torque = torque_at(k, alpha, measured_dot)
        try:
            alpha_ddot = acceleration(alpha, alpha_dot, torque)
        except ConfigError as exc:
            raise IdentificationError(f"{log.source}: the simulated robot reached a singular pose at t = {reference.t_s[k]:.3f} s: {exc}") from None
        alpha_log[k], alpha_dot_log[k], alpha_ddot_log[k], torque_log[k] = alpha, alpha_dot, alpha_ddot, torque
        alpha_dot = alpha_dot + dt * alpha_ddot
        alpha = alpha + dt * alpha_dot
        if k % 100 == 0 and not np.max(np.abs(alpha - reference.alpha_rad[k])) < SIMULATION_DIVERGENCE_RAD:
            raise IdentificationError(f"{log.source}: the simulated robot with θ = {np.round(theta, 6).tolist()} loses the reference at "
                                      f"t = {reference.t_s[k]:.3f} s; the estimate is too far from a working model for IV")
    return SimulatedRun(alpha_log, alpha_dot_log, alpha_ddot_log, torque_log)


def instruments(model, theta: np.ndarray, data: IdentificationData) -> Observation:
    """IV instruments of one log: the observation matrix of `simulate_model`'s noise-free run,
    through the same position filter, differentiation and parallel filter as the log's own."""
    sim = simulate_model(model, theta, data.log)
    velocity = sim.alpha_dot_rad_s if data.velocity == "sensor" else None
    alpha, alpha_dot, alpha_ddot = data.filter.positions(sim.alpha_rad, velocity)
    state = joint_state(DeltaKinematics(data.log.geometry), alpha, alpha_dot, alpha_ddot)
    return observe(model, data, state)


# -- models, conditioning, excitation -----------------------------------------------------------------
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
    below `_RANK_TOLERANCE` relative): the parameters with a share above 10 % in a null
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
    null = vt[s < _RANK_TOLERANCE * s[0]]
    if len(null):
        share = np.sqrt(np.sum(null**2, axis=0))
        involved = [n for n, w in zip(names, share) if w > 0.1]
        raise IdentificationError(
            f"{source}: rank-deficient regressor for the {model.name} model ({len(null)} of {len(names)} directions not excited): "
            f"{', '.join(involved)} cannot be separated on this log; use a trajectory that moves every joint and the platform in x, y and z")


# -- estimators --------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class RLSResult:
    """Recursive least squares output: final estimate, covariance P and (optionally) the history."""

    theta: np.ndarray
    covariance: np.ndarray
    """P(N): the estimate's covariance is σ² P for measurement noise of variance σ² (λ = 1)."""
    history: np.ndarray | None
    forgetting: float
    initial_covariance: float


def recursive_least_squares(
    regressor: np.ndarray,
    measurement: np.ndarray,
    forgetting: float = 1.0,
    initial_covariance: float = 1e6,
    initial_estimate: np.ndarray | None = None,
    keep_history: bool = False,
) -> RLSResult:
    """RLS, eq. (17)-(19) read as in the module docstring: one update per sample (m rows at once).

    Parameters
    ----------
    regressor : (N, m, p) or (N, p)
        Per-sample regressor rows (Ψ(k)ᵀ); (N, p) is a single-output regression.
    measurement : (N, m) or (N,)
        y(k).
    forgetting : float in (0, 1], default 1.0
        λ: 1 weights all samples equally; λ < 1 forgets with time constant ≈ 1/(1 − λ) samples.
    initial_covariance : float > 0, default 1e6
        δ of P(0) = δ I (a diffuse prior: large against 1/σ_min(Y)²).
    initial_estimate : (p,), default zeros
    keep_history : bool
        Keep θ̂(k) for every k (N, p).
    """
    y_rows = np.asarray(regressor, float)
    z = np.asarray(measurement, float)
    if y_rows.ndim == 2:
        y_rows = y_rows[:, None, :]
        z = z[:, None]
    if y_rows.ndim != 3 or z.shape != y_rows.shape[:2]:
        raise ValueError(f"regressor (N, m, p) and measurement (N, m) do not match: {y_rows.shape} vs {z.shape}")
    if not (0.0 < forgetting <= 1.0):
        raise ConfigError(f"forgetting factor must be in (0, 1], got {forgetting!r}")
    if not (initial_covariance > 0 and math.isfinite(initial_covariance)):
        raise ConfigError(f"initial covariance must be a positive number, got {initial_covariance!r}")
    n, m, p = y_rows.shape
    theta = np.zeros(p) if initial_estimate is None else np.array(initial_estimate, float).reshape(p)
    cov = np.eye(p) * float(initial_covariance)
    eye_m = np.eye(m) * forgetting
    history = np.empty((n, p)) if keep_history else None
    inv_lambda = 1.0 / forgetting
    solve = np.linalg.solve
    for k in range(n):
        psi_t = y_rows[k]                      # m × p (Ψ(k)ᵀ)
        p_psi = cov @ psi_t.T                  # p × m
        gain = solve(eye_m + psi_t @ p_psi, p_psi.T).T   # K = PΨ (λI + ΨᵀPΨ)⁻¹ (S symmetric)
        theta = theta + gain @ (z[k] - psi_t @ theta)
        cov = (cov - gain @ p_psi.T) * inv_lambda
        cov = 0.5 * (cov + cov.T)              # keep P symmetric against round-off
        if history is not None:
            history[k] = theta
    return RLSResult(theta, cov, history, float(forgetting), float(initial_covariance))


@dataclass(frozen=True, eq=False)
class LeastSquaresResult:
    """A batch estimate: θ, the residual variance of the (weighted) rows and the estimate's covariance."""

    theta: np.ndarray
    residual_variance: float
    """σ̂² = ‖ρ‖² / (rows − p) of the weighted rows (≈ 1 when the weights are the residual deviations)."""
    covariance: np.ndarray
    """σ̂² (WᵀW)⁻¹ (IV: σ̂² (VᵀW)⁻¹ VᵀV (WᵀV)⁻¹), in the units of θ."""


def _rows(regressor: np.ndarray, measurement: np.ndarray, weights: np.ndarray | None):
    a = np.asarray(regressor, float).reshape(-1, np.shape(regressor)[-1])
    b = np.asarray(measurement, float).reshape(-1)
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"regressor rows {a.shape[0]} and measurements {b.shape[0]} do not match")
    if weights is None:
        return a, b
    w = np.asarray(weights, float).reshape(-1)
    return a * w[:, None], b * w


def batch_least_squares(regressor: np.ndarray, measurement: np.ndarray, weights: np.ndarray | None = None) -> LeastSquaresResult:
    """(Weighted) least squares over the stacked rows (numpy ``lstsq``, SVD-based).

    ``weights`` multiply each row (regressor and measurement): 1/σ_g for WLS (`group_weights`).
    """
    a, b = _rows(regressor, measurement, weights)
    theta, *_ = np.linalg.lstsq(a, b, rcond=None)
    dof = max(a.shape[0] - a.shape[1], 1)
    sigma2 = float(np.sum((a @ theta - b) ** 2) / dof)
    return LeastSquaresResult(theta, sigma2, sigma2 * np.linalg.pinv(a.T @ a))


def group_weights(regressor: np.ndarray, measurement: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """WLS weights: each row's 1/σ̂_g, σ̂_g² the residual variance of its group (a joint of a log).

    Gautier's weighting: σ̂_g² = ‖y_g − W_g θ̂_g‖² / (n_g − rank W_g) with θ̂_g the least-squares
    solution of the group's own equations (minimum norm where they do not fix every parameter),
    so that a quiet joint is not charged with the others' noise; every group's equations then
    have unit residual variance and a noisier joint or log counts for less.
    """
    a = np.asarray(regressor, float).reshape(-1, np.shape(regressor)[-1])
    b = np.asarray(measurement, float).reshape(-1)
    labels = np.asarray(groups).reshape(-1)
    weights = np.ones_like(b)
    for g in np.unique(labels):
        rows = labels == g
        theta, _, rank, _ = np.linalg.lstsq(a[rows], b[rows], rcond=None)
        dof = max(int(rows.sum()) - int(rank), 1)
        sigma = math.sqrt(float(np.sum((a[rows] @ theta - b[rows]) ** 2)) / dof)
        if sigma > 0:
            weights[rows] = 1.0 / sigma
    return weights


def instrumental_variables(regressor: np.ndarray, instruments: np.ndarray, measurement: np.ndarray,
                           weights: np.ndarray | None = None) -> LeastSquaresResult:
    """θ = (VᵀW)⁻¹ Vᵀ y over the (weighted) rows, V the instruments (same shape as W).

    Covariance σ̂² (VᵀW)⁻¹ VᵀV (WᵀV)⁻¹ with σ̂² the residual variance of y − Wθ.

    Raises
    ------
    IdentificationError
        If VᵀW is singular (instruments that do not excite the parameters).
    """
    a, b = _rows(regressor, measurement, weights)
    v, _ = _rows(instruments, measurement, weights)
    cross = v.T @ a
    try:
        theta = np.linalg.solve(cross, v.T @ b)
    except np.linalg.LinAlgError:
        raise IdentificationError("the IV instruments do not excite every parameter (VᵀW is singular)") from None
    dof = max(a.shape[0] - a.shape[1], 1)
    sigma2 = float(np.sum((a @ theta - b) ** 2) / dof)
    inv = np.linalg.inv(cross)
    return LeastSquaresResult(theta, sigma2, sigma2 * inv @ (v.T @ v) @ inv.T)


def poorly_excited(names: Sequence[str], relative_std_percent: np.ndarray, threshold_percent: float = POORLY_EXCITED_PERCENT) -> list[str]:
    """Names whose relative standard deviation exceeds `threshold_percent` and ten times the smallest one."""
    rel = np.asarray(relative_std_percent, float)
    best = float(np.min(rel)) if len(rel) else 0.0
    return [n for n, r in zip(names, rel) if r > threshold_percent and r > 10.0 * best]


# -- validation ----------------------------------------------------------------------------------------
def nrmse(predicted: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Eq. (22) as the paper means it: 1 − ‖x − x_ref‖ / ‖x_ref − mean(x_ref)‖ per column."""
    x = np.asarray(predicted, float)
    ref = np.asarray(reference, float)
    spread = np.linalg.norm(ref - ref.mean(axis=0), axis=0)
    return 1.0 - np.linalg.norm(x - ref, axis=0) / np.where(spread > 0, spread, np.nan)


# -- the whole procedure ----------------------------------------------------------------------------------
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
    """One-sigma uncertainty of each estimate from the residual variance (as if the residuals were white)."""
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
        return poorly_excited(self.parameters.names, self.relative_standard_deviation_percent)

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
    if method == IdentificationMethod.LS:
        estimate = batch_least_squares(obs.regressor, obs.torque_nm)
    elif method == IdentificationMethod.RLS:
        rls = recursive_least_squares(obs.regressor, obs.torque_nm, forgetting=forgetting, initial_covariance=initial_covariance)
        a, b = _rows(obs.regressor, obs.torque_nm, None)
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
    std = np.sqrt(np.maximum(np.diag(estimate.covariance), 0.0))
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


# -- report ----------------------------------------------------------------------------------------------
def format_estimates(result: IdentificationResult) -> str:
    """The estimates with their relative deviations beside their reference: the model's truth
    (physical, on the shipped robot: its mass properties) or the authors' θ and Table 2 (paper)."""
    names, values, std = result.parameters.names, result.parameters.values, result.standard_deviation
    rel = result.relative_standard_deviation_percent
    lines = []
    if result.model == DynamicModel.PHYSICAL:
        truth = _true_parameters(result)
        lines.append(f"{'parameter':<28} {'estimate':>12} {'± 1σ':>10} {'σ/|θ|':>8} {'true (meshes)':>14} {'error':>8}")
        for n, v, s, r in zip(names, values, std, rel):
            t = truth.get(n)
            if t is None:
                lines.append(f"{n:<28} {v:12.6g} {s:10.2g} {r:7.3g}% {'—':>14} {'—':>8}")
                continue
            err = f"{(v / t - 1) * 100:+7.2f}%" if t else f"{v - t:+.2e}"
            lines.append(f"{n:<28} {v:12.6g} {s:10.2g} {r:7.3g}% {t:14.6g} {err:>8}")
    else:
        authors = load_authors_theta().values
        lines.append(f"{'parameter':<10} {'estimate':>12} {'± 1σ':>10} {'σ/|θ|':>8} {'authors θ':>12} {'Table 2':>10}")
        for n, v, s, r, a, t2 in zip(names, values, std, rel, authors, PAPER_TABLE2):
            lines.append(f"{n:<10} {v:12.5g} {s:10.2g} {r:7.3g}% {a:12.5g} {t2:10.3g}")
    weak = result.poorly_excited
    if weak:
        lines.append(f"poorly excited (σ/|θ| > {POORLY_EXCITED_PERCENT:g} % and 10x the best): " + ", ".join(
            f"{n} ({r:.3g} %)" for n, r in zip(names, rel) if n in weak))
    else:
        lines.append(f"poorly excited: none (every σ/|θ| within {POORLY_EXCITED_PERCENT:g} % or 10x the best, {np.nanmin(rel):.2g} %)")
    return "\n".join(lines)


def _true_parameters(result: IdentificationResult) -> dict[str, float]:
    """The physical parameters of the logs' robot from its MJCF's mass properties (the shipped
    delta, or the robot folder the logs name); empty if that folder cannot be read."""
    from deltasim.plant import DeltaPlant
    from deltasim.robot.folder import robot_folder

    if result.robot_dir is None and result.geometry != PAPER_GEOMETRY:
        return {}
    try:
        folder = robot_folder(result.robot_dir)
        truth_set = DeltaPlant(folder.geometry, model_dir=folder.path).physical_parameters()
    except DeltaSimError:
        return {}
    truth = dict(zip(truth_set.names, map(float, truth_set.values)))
    truth[FRICTION_PARAMETER_NAME] = folder.geometry.joint_damping_nms
    return truth


def format_nrmse(result: IdentificationResult) -> str:
    """NRMSE per joint and log (filtered torque), beside the paper's Table 3 for T1 and T2."""
    lines = [f"{'NRMSE (eq. 22)':<16} {'traj':<14} {'alpha1':>8} {'alpha2':>8} {'alpha3':>8}   paper Table 3 (same trajectory)"]
    for label, fits in (("identification", result.identification), ("validation", result.validation)):
        for f in fits:
            # Table 3 has T1 and T2 only; other trajectories have no paper value to set beside.
            paper = PAPER_TABLE3.get(f.trajectory or "")
            beside = f"{paper[0]:.3f} {paper[1]:.3f} {paper[2]:.3f}" if paper else "—"
            vals = f.nrmse
            lines.append(f"{label:<16} {f.trajectory or '?':<14} {vals[0]:8.4f} {vals[1]:8.4f} {vals[2]:8.4f}   {beside}")
    return "\n".join(lines)


def plot_predictions(result: IdentificationResult, path: str | Path) -> Path:
    """Logged (raw and filtered) against predicted torque per joint (PNG), one column per log."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fits = [("identification", f) for f in result.identification] + [("validation", f) for f in result.validation]
    fig, axes = plt.subplots(3, len(fits), figsize=(6.5 * len(fits), 7.5), sharex="col", squeeze=False)
    for c, (key, f) in enumerate(fits):
        score = f.nrmse
        for j in range(3):
            ax = axes[j, c]
            ax.plot(f.raw_time_s, f.raw_torque_nm[:, j], lw=0.4, color="0.75", label="logged (raw)")
            ax.plot(f.time_s, f.measured_nm[:, j], lw=1.2, label=f"logged, filtered ({result.filter.cutoff_hz:.3g} Hz)")
            ax.plot(f.time_s, f.predicted_nm[:, j], lw=0.9, ls="--", label=f"{result.model} model")
            ax.set_ylabel(f"τ{j + 1} [N·m]")
            ax.set_title(f"{key} {f.trajectory or Path(f.source).name}: joint {j + 1}, NRMSE {score[j]:.3f}", fontsize=9)
            ax.grid(alpha=0.3)
            low, high = np.min(f.measured_nm[:, j]), np.max(f.measured_nm[:, j])
            pad = 0.5 * (high - low) + 0.1
            ax.set_ylim(low - pad, high + pad)  # the raw torque of a noisy log would swamp the scale
        axes[-1, c].set_xlabel("t [s]")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    try:
        save_figure(fig, path, dpi=110)
    finally:
        plt.close(fig)
    return path
