"""Integer-order PID outer loop for computed-torque control (IOPID, Section 3.2).

With CTC (eq. 25-27) each joint behaves as q̈ = a; the IOPID sets (eq. 28)

    a = q̈_d - k_p q̃ - k_i ∫ q̃ dt - k_d q̃̇,       q̃ = q - q_d,

with the derivative taken from the measured velocity error (no differentiation of a sampled
signal) and the integral discretised by the trapezoidal rule,
I[k] = I[k-1] + dt/2 (q̃[k] + q̃[k-1]), I[0] = dt/2 q̃[0] (the Tustin integrator; the same
integrator the FOPID uses for the integer part of its λ).

References
----------
Angel & Viola (2018), eq. (27)-(33).
"""

from __future__ import annotations

import numpy as np

from deltasim.control.fractional import DiscreteStateSpace, StateSpaceBank, integrator_ss
from deltasim.control.gain_sets import IOPIDGains
from deltasim.errors import ConfigError

__all__ = ["IOPIDController", "LinearOuterLoop"]


class LinearOuterLoop:
    """Common part of the IOPID and the FOPID: a discrete LTI system (q̃, q̃̇) → feedback, run for
    every joint by a :class:`~deltasim.control.fractional.StateSpaceBank` (`self._bank`)."""

    dt_s: float
    _bank: StateSpaceBank

    def reset(self) -> None:
        """Clear all filter and integrator states (start of a run)."""
        self._bank.reset()

    def reset_channels(self, channels: np.ndarray) -> None:
        """Clear the filter and integrator states of some channels (one run of many restarting)."""
        self._bank.reset_channels(channels)

    def acceleration(
        self, error_rad: np.ndarray, error_rate_rad_s: np.ndarray, alpha_ddot_ref_rad_s2: np.ndarray
    ) -> np.ndarray:
        """Outer-loop acceleration a = q̈_d − feedback (rad/s², eq. 28 / 35) for one control period.

        Parameters
        ----------
        error_rad : (n_joints,) array
            q̃ = q - q_d.
        error_rate_rad_s : (n_joints,) array
            q̃̇ = q̇ - q̇_d (measured).
        alpha_ddot_ref_rad_s2 : (n_joints,) array
            q̈_d.
        """
        return alpha_ddot_ref_rad_s2 - self._bank.step(error_rad, error_rate_rad_s)


class IOPIDController(LinearOuterLoop):
    """IOPID outer loop (eq. 28) for three CTC-linearised joints at a fixed control period.

    Parameters
    ----------
    gains : IOPIDGains
        k_p (1/s²), k_i (1/s³), k_d (1/s), shared by the three joints.
    dt_s : float
        Control period.
    n_joints : int
        Number of joints (3 for the delta).

    Notes
    -----
    The controller is a two-input LTI system (q̃, q̃̇) → k_p q̃ + k_i I(q̃) + k_d q̃̇ run by
    :class:`~deltasim.control.fractional.StateSpaceBank`, so per-step work is one 2×3 matmul.
    """

    def __init__(self, gains: IOPIDGains, dt_s: float = 0.001, n_joints: int = 3):
        if not dt_s > 0.0:
            raise ConfigError(f"dt_s must be positive, got {dt_s}")
        self.gains = gains
        self.dt_s = float(dt_s)
        proportional = DiscreteStateSpace.gain(gains.kp, dt_s).with_input(0, 2)
        integral = integrator_ss(dt_s).scaled(gains.ki).with_input(0, 2)
        derivative = DiscreteStateSpace.gain(gains.kd, dt_s).with_input(1, 2)
        self.system = proportional.parallel(integral).parallel(derivative)
        self._bank = StateSpaceBank(self.system, n_joints)
