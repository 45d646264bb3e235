"""Instruments for IDIM-IV: the identified model simulated in the log's closed loop (same controller,
same reference), whose noise-free state gives an observation matrix uncorrelated with the sensor
noise (Janot et al. 2014)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deltasim.errors import ConfigError, IdentificationError
from deltasim.identification.drive import DriveLog
from deltasim.identification.model import IdentificationData, Observation, joint_state, observe
from deltasim.kinematics import DeltaKinematics

SIMULATION_DIVERGENCE_RAD = 0.5
"""A simulated robot further than this from the reference has lost track: the model cannot be
simulated in closed loop (instruments from it would be meaningless)."""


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
