"""The gain sets of the paper's two outer loops, as data: `IOPIDGains` (eq. 28, placed by eq. 33)
and `FOPIDGains` (eq. 34-35). Their files and presets are `deltasim.control.gains`.

References
----------
Angel & Viola (2018), eq. (28), (33)-(35), Table 4.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from deltasim.errors import ConfigError

__all__ = ["FOPIDGains", "Gains", "IOPIDGains", "check_gains_non_negative"]


def check_gains_non_negative(name: str, **values: float) -> None:
    """Refuse (`ConfigError`) gains that are not finite non-negative numbers."""
    for key, value in values.items():
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
            raise ConfigError(f"{name} gain {key} must be a finite non-negative number, got {value!r}")


@dataclass(frozen=True)
class IOPIDGains:
    """Gains of the integer-order PID of eq. (28): k_p (1/s²), k_i (1/s³), k_d (1/s)."""

    kp: float
    ki: float
    kd: float

    def __post_init__(self) -> None:
        check_gains_non_negative("IOPID", kp=self.kp, ki=self.ki, kd=self.kd)

    @classmethod
    def from_pole_placement(cls, zeta: float, omega_n_rad_s: float, beta_rad_s: float) -> IOPIDGains:
        """Gains placing the closed-loop poles of eq. (30) at (s + β)(s² + 2ζω_n s + ω_n²) (eq. 33).

        k_p = ω_n² + 2βζω_n, k_i = βω_n², k_d = 2ζω_n + β.
        """
        if not (zeta > 0 and omega_n_rad_s > 0 and beta_rad_s > 0):
            raise ConfigError(
                f"pole placement needs zeta, omega_n, beta > 0, got {zeta}, {omega_n_rad_s}, {beta_rad_s}"
            )
        w, b = float(omega_n_rad_s), float(beta_rad_s)
        return cls(kp=w * w + 2.0 * b * zeta * w, ki=b * w * w, kd=2.0 * zeta * w + b)


@dataclass(frozen=True)
class FOPIDGains:
    """Gains of the FOPID of eq. (34)-(35): C(s) = k_p + k_i s^-λ + k_d s^μ."""

    kp: float
    ki: float
    kd: float
    lam: float
    mu: float

    def __post_init__(self) -> None:
        check_gains_non_negative("FOPID", kp=self.kp, ki=self.ki, kd=self.kd, lam=self.lam, mu=self.mu)
        if not (0.0 < self.lam < 2.0 and 0.0 < self.mu < 2.0):
            raise ConfigError(f"FOPID orders must lie in (0, 2), got lam={self.lam}, mu={self.mu}")


Gains = IOPIDGains | FOPIDGains
