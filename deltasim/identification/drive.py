"""What a drive provides, read from a run log: measured joint angles, the velocity sensor when the
robot has one, the commanded torque, and the closed loop that produced them (`DriveLog`).

The simulator's true state and the scenario's external disturbance are never read.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deltasim.control.gain_sets import Gains
from deltasim.differentiation import closed_loop_bandwidth_hz
from deltasim.dynamics import (
    ParameterSet,
    parameters_from_dict,
)
from deltasim.errors import ConfigError, DeltaSimError, IdentificationError, LogError
from deltasim.geometry import PAPER_GEOMETRY, DeltaGeometry
from deltasim.kinematics import DeltaKinematics
from deltasim.names import Controller, DerivativeInput, VelocitySource
from deltasim.trajectory import JointReference

_log = logging.getLogger(__name__)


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
    from deltasim.control.gain_sets import FOPIDGains, IOPIDGains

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
    velocity, acceleration = platform_rates(kinematics, position, alpha, alpha_dot, alpha_ddot)
    return JointReference(name=str(run.metadata.get("run", "log")) if isinstance(run.metadata, dict) else "log", dt_s=dt_s,
                          t_s=np.asarray(run.time_s, float), position_m=position, velocity_m_s=velocity, acceleration_m_s2=acceleration,
                          alpha_rad=alpha, alpha_dot_rad_s=alpha_dot, alpha_ddot_rad_s2=alpha_ddot)


def platform_rates(kinematics: DeltaKinematics, position, alpha, alpha_dot, alpha_ddot) -> tuple[np.ndarray, np.ndarray]:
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
    from deltasim.logs.reader import read_run

    path = Path(path)
    if path.is_dir():
        raise LogError(f"{path} is a folder, not a log file")
    if not path.exists():
        raise LogError(f"{path}: no such log file")
    if not path.is_file():
        raise LogError(f"{path}: not a regular file (a FIFO or a device); a run log is a file of known size")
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
    from deltasim.logs.format import EVENTS_TOPIC
    from deltasim.logs.reader import read_channel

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
