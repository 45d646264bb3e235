"""Fractional-order PID outer loop for computed-torque control (FOPID, Section 3.3).

With CTC each joint behaves as q̈ = a; the FOPID sets (eq. 34-35)

    a = q̈_d - k_p q̃ - k_i D^-λ q̃ - k_d D^μ q̃,       q̃ = q - q_d.

Discrete realisation (see :mod:`deltasim.control.fractional`):

* D^-λ q̃: round(λ) exact trapezoidal integrators times Oustaloup's filter for the remainder
  (λ = 1.1 → ∫ · s^-0.1), Tustin-discretised.
* D^μ q̃, selected by ``derivative_input``:

  - ``"rate"`` (default): D^(μ-1) acts on the measured velocity error q̃̇ (μ = 0.88 →
    s^-0.12 of q̃̇). The derivative's integer part is exact, the signal path is the IOPID's
    (both controllers see the same sensors), and the term's gain stays bounded at high
    frequency (k_d ω_h^(μ-1) → small), so the loop is stable at 1 kHz for every gain set tested.
  - ``"error"`` (eq. 35 and Fig. 7 read literally: the FOPID block sees only e = q̃):
    Oustaloup's filter for s^μ acts on q̃ itself. Tustin maps the filter's whole upper band to
    just below Nyquist, where its gain is ω_h^μ; with the operators' default ω_h = 1e5 rad/s
    that is 25 000 (μ = 0.88), and Table 4's gains then *destabilise* the sampled double
    integrator at 1 ms. The derivative filter's upper edge is therefore capped at
    ``derivative_band_hi_rad_s`` (default 10/dt = 1e4 rad/s at 1 ms: gain 3300 at Nyquist,
    accuracy 0.1 dB / 2° over [0.01, 300] rad/s for μ ≤ 0.96). Position noise reaches a via this
    term amplified by up to k_d ω_h^μ. For μ ≥ 1 the integer part is taken from the measured
    rate (D^μ q̃ = D^(μ-1) q̃̇), as in ``"rate"``.

References
----------
Angel & Viola (2018), eq. (34)-(37), Fig. 7.
"""

from __future__ import annotations

import dataclasses

from deltasim.control.fractional import (
    DiscreteStateSpace,
    OustaloupSpec,
    StateSpaceBank,
    fractional_operator_ss,
)
from deltasim.control.gain_sets import FOPIDGains
from deltasim.control.pid import LinearOuterLoop
from deltasim.errors import ConfigError
from deltasim.names import DerivativeInput

__all__ = ["FOPIDController"]


class FOPIDController(LinearOuterLoop):
    """FOPID outer loop (eq. 35) for three CTC-linearised joints at a fixed control period.

    Parameters
    ----------
    gains : FOPIDGains
        k_p, k_i, k_d, λ (integral order, > 0), μ (derivative order, > 0).
    dt_s : float
        Control period.
    derivative_input : DerivativeInput or its string, {"rate", "error"}
        Signal the D^μ term acts on; see the module docstring. Default ``"rate"``.
    operator_spec : OustaloupSpec
        Band and order of the fractional filters.
    derivative_band_hi_rad_s : float, optional
        With ``derivative_input="error"`` only: upper band edge of the s^μ filter, capped to
        keep its gain at Nyquist bounded. Default 10/dt_s.
    n_joints : int
        Number of joints.

    Notes
    -----
    The whole controller (q̃, q̃̇) → k_p q̃ + k_i D^-λ q̃ + k_d D^μ q̃ is one two-input discrete
    LTI system (about 40 states with the defaults) run by
    :class:`~deltasim.control.fractional.StateSpaceBank`: one small matmul per step.
    """

    def __init__(
        self,
        gains: FOPIDGains,
        dt_s: float = 0.001,
        derivative_input: str = DerivativeInput.RATE,
        operator_spec: OustaloupSpec = OustaloupSpec(),
        derivative_band_hi_rad_s: float | None = None,
        n_joints: int = 3,
    ):
        if not dt_s > 0.0:
            raise ConfigError(f"dt_s must be positive, got {dt_s}")
        if not DerivativeInput.has(derivative_input):
            raise ConfigError(
                f"derivative_input must be one of {DerivativeInput.listing()}, got {derivative_input!r}"
            )
        if not gains.lam > 0.0 or not gains.mu > 0.0:
            raise ConfigError(f"FOPID orders must be positive, got lam={gains.lam}, mu={gains.mu}")
        if gains.mu >= 2.0:
            raise ConfigError(f"FOPID derivative order must be below 2, got mu={gains.mu}")
        self.gains = gains
        self.dt_s = float(dt_s)
        self.derivative_input = str(derivative_input)
        self.operator_spec = operator_spec
        proportional = DiscreteStateSpace.gain(gains.kp, dt_s).with_input(0, 2)
        integral = (
            fractional_operator_ss(-gains.lam, dt_s, operator_spec).scaled(gains.ki).with_input(0, 2)
        )
        if derivative_input == DerivativeInput.ERROR and gains.mu < 1.0:
            band_hi = 10.0 / dt_s if derivative_band_hi_rad_s is None else float(derivative_band_hi_rad_s)
            spec = dataclasses.replace(
                operator_spec, band_hi_rad_s=min(operator_spec.band_hi_rad_s, band_hi)
            )
            derivative = fractional_operator_ss(gains.mu, dt_s, spec).with_input(0, 2)
        else:
            derivative = fractional_operator_ss(gains.mu - 1.0, dt_s, operator_spec).with_input(1, 2)
        self.system = proportional.parallel(integral).parallel(derivative.scaled(gains.kd))
        self._bank = StateSpaceBank(self.system, n_joints)
