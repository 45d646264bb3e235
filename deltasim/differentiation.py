"""Filtering and differentiation of logged drive signals for identification, as data.

What a drive logs — joint angles from the encoders, a velocity when it has a sensor for it, the
commanded torque — goes through the two filters of the inverse dynamic identification model
(IDIM) practice (Gautier 1997; Janot, Vandanjon, Gautier 2014):

1. the **position filter**: a Butterworth low-pass run forwards and backwards (zero phase, no lag;
   ``scipy.signal.sosfiltfilt``) on the angles (and on the measured velocity), at
   ``position_cutoff_hz``; the velocity and acceleration are the central differences of the
   filtered signal (of the filtered velocity sensor, when there is one);
2. the **parallel filter**: the same zero-phase low-pass, at ``cutoff_hz``, applied to every
   column of the observation matrix *and* to the torque, followed by decimation (every
   ``decimation``-th sample). The dynamic model is linear in its parameters, so filtering both
   sides with one linear filter keeps τ = W θ exact; what it removes is the part of the torque
   above the band (sensor noise that the closed loop turned into torque), and decimation leaves
   nearly independent samples, so that the residual variance gives meaningful standard
   deviations.

The cut-offs follow from the **closed-loop bandwidth** f_cl of the log's controller (the −3 dB
frequency of T = L/(1 + L), L = C(s)/s² for computed torque, `closed_loop_bandwidth_hz`): inside
that band the loop makes the *measured* angle follow the reference and turns the sensor noise into
real motion and torque, which the measured angles do not show; the torque that motion needs grows
as f², so only a band well below f_cl is free of it. The defaults are cutoff_hz = f_cl/8 (4.7 Hz
for Table 4's FOPID, 3.95 Hz for its IOPID), position_cutoff_hz = 2·cutoff_hz (the position filter
then changes the fitted band by < 0.5 %), decimation = ⌊0.4 f_s / cutoff_hz⌋ (the new Nyquist
frequency is cutoff_hz / 0.8, MATLAB's ``decimate`` convention). ``docs/identification.md`` has
the measurements behind the factor 8.

The module is light (numpy and scipy are imported when a signal is filtered) so that the command
line can show the defaults.

References
----------
M. Gautier, "Dynamic identification of robots with power model", IEEE ICRA 1997. A. Janot,
P.-O. Vandanjon, M. Gautier, "A generic instrumental variable approach for industrial robot
identification", IEEE TCST 22 (2014) 132-145. Angel & Viola (2018), Section 2.6.5.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from deltasim.errors import ConfigError

if TYPE_CHECKING:
    import numpy as np

__all__ = ["BANDWIDTH_TO_CUTOFF", "IdentificationFilter", "closed_loop_bandwidth_hz"]

BANDWIDTH_TO_CUTOFF = 8.0
"""Default parallel-filter cut-off = closed-loop bandwidth / 8 (docs/identification.md)."""
POSITION_TO_PARALLEL = 2.0
"""Default position-filter cut-off = 2 × the parallel filter's."""
DECIMATION_BAND = 0.4
"""decimation = ⌊0.4 f_s / cutoff⌋: the decimated Nyquist frequency is cutoff / 0.8."""


def closed_loop_bandwidth_hz(gains) -> float:
    """−3 dB bandwidth (Hz) of T = L/(1 + L), L = C(jω)/(jω)², for computed torque with `gains`.

    `gains` is an `IOPIDGains` or `FOPIDGains`; C is the ideal (continuous) outer loop of eq. (28)
    or (34). Table 4's FOPID: 37.5 Hz; its IOPID: 31.6 Hz (python-control's `bandwidth` of
    the rational IOPID loop agrees to 1e-7).
    """
    import numpy as np

    from deltasim.control.loopshape import loop_response

    omega = np.logspace(-1, 5, 6001)
    loop = loop_response(gains, omega)
    closed = np.abs(loop / (1.0 + loop))
    level = 10.0 ** (-3.0 / 20.0)  # −3 dB of the DC gain, which is 1 (integral action), as python-control takes it
    below = np.flatnonzero(closed < level)
    if not len(below) or below[0] == 0:
        raise ConfigError(f"cannot find the closed-loop bandwidth of gains {gains}")
    k = int(below[0])
    # Between the grid's last point above −3 dB and its first below, interpolate in log ω.
    a, b = float(closed[k - 1]), float(closed[k])
    log_omega = math.log(omega[k - 1]) + (a - level) / (a - b) * math.log(omega[k] / omega[k - 1])
    return math.exp(log_omega) / (2.0 * math.pi)


@dataclass(frozen=True)
class IdentificationFilter:
    """The position and parallel filters and the decimation (zero-phase Butterworth, order `order`).

    A field left None is chosen from the closed-loop bandwidth by `resolved` (module docstring).
    """

    cutoff_hz: float | None = None
    """Parallel filter (torque and observation matrix) cut-off; None: bandwidth / 8."""
    position_cutoff_hz: float | None = None
    """Position (and velocity-sensor) filter cut-off; None: 2 × cutoff_hz."""
    decimation: int | None = None
    """Keep every n-th sample after the parallel filter; None: ⌊0.4 f_s / cutoff_hz⌋."""
    order: int = 4
    """Butterworth order of both filters (run forwards and backwards: twice the attenuation)."""
    bandwidth_hz: float | None = None
    """The closed-loop bandwidth the defaults came from (set by `resolved`)."""
    sample_rate_hz: float | None = None
    """The logs' sample rate (set by `resolved`)."""

    def __post_init__(self) -> None:
        for name in ("cutoff_hz", "position_cutoff_hz", "bandwidth_hz", "sample_rate_hz"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"identification filter: {name.replace('_hz', '')} must be a positive frequency in Hz, got {value!r}")
        if self.decimation is not None and not (isinstance(self.decimation, int) and self.decimation >= 1):
            raise ConfigError(f"identification filter: decimation must be an integer >= 1, got {self.decimation!r}")
        if not (isinstance(self.order, int) and 1 <= self.order <= 8):
            raise ConfigError(f"identification filter: order must be an integer in 1..8, got {self.order!r}")

    # -- choosing the numbers ------------------------------------------------------------------------
    @property
    def is_resolved(self) -> bool:
        return None not in (self.cutoff_hz, self.position_cutoff_hz, self.decimation, self.sample_rate_hz)

    def resolved(self, bandwidth_hz: float | None, sample_rate_hz: float) -> IdentificationFilter:
        """The filter with every default filled in from the closed-loop bandwidth and sample rate.

        Raises
        ------
        ConfigError
            If a default is needed but the bandwidth is unknown, or a cut-off is not below the
            Nyquist frequency.
        """
        cutoff = self.cutoff_hz
        if cutoff is None:
            if bandwidth_hz is None:
                raise ConfigError("identification filter: the log does not say which controller ran, so the cut-off "
                                  "cannot be chosen from the closed-loop bandwidth; give --cutoff-hz")
            cutoff = bandwidth_hz / BANDWIDTH_TO_CUTOFF
        position = self.position_cutoff_hz if self.position_cutoff_hz is not None else POSITION_TO_PARALLEL * cutoff
        nyquist = sample_rate_hz / 2.0
        for name, value in (("cut-off", cutoff), ("position cut-off", position)):
            if not value < nyquist:
                raise ConfigError(f"identification filter: {name} {value:g} Hz is not below the Nyquist frequency {nyquist:g} Hz")
        decimation = self.decimation if self.decimation is not None else max(1, int(DECIMATION_BAND * sample_rate_hz / cutoff))
        return replace(self, cutoff_hz=float(cutoff), position_cutoff_hz=float(position), decimation=int(decimation),
                       bandwidth_hz=None if bandwidth_hz is None else float(bandwidth_hz), sample_rate_hz=float(sample_rate_hz))

    def _require(self) -> None:
        if not self.is_resolved:
            raise ValueError("IdentificationFilter used before resolved(bandwidth, sample rate)")

    @property
    def edge_samples(self) -> int:
        """Samples dropped at each end after filtering: one period of the cut-off (the filters' settling)."""
        self._require()
        assert self.sample_rate_hz is not None and self.cutoff_hz is not None
        return int(math.ceil(self.sample_rate_hz / self.cutoff_hz))

    def minimum_samples(self, n_parameters: int) -> int:
        """Fewest log samples accepted: both settling edges plus `n_parameters` decimated samples."""
        self._require()
        assert self.decimation is not None
        return 2 * self.edge_samples + self.decimation * max(int(n_parameters), 1)

    # -- the filters -----------------------------------------------------------------------------------
    def _lowpass(self, signal: np.ndarray, cutoff_hz: float) -> np.ndarray:
        import numpy as np
        from scipy.signal import butter, sosfiltfilt

        assert self.sample_rate_hz is not None
        sos = butter(self.order, cutoff_hz, fs=self.sample_rate_hz, output="sos")
        x = np.asarray(signal, float)
        n = len(x)
        period = int(math.ceil(self.sample_rate_hz / cutoff_hz))
        pad = min(2 * period, n - 1)
        # Odd extension over two periods of the cut-off, so that the filter starts settled on a
        # smooth continuation of the signal (scipy's default pad of a few samples leaves a 1 %
        # transient a period long). The centre of the reflection is each end of a parabola
        # fitted to the period next to it, not the end sample: on a noisy torque the end sample
        # is one noise draw, and reflecting about it would start the filter off by that draw.
        fit = min(period, n)
        u = np.linspace(-1.0, 1.0, fit)
        solve = np.linalg.pinv(np.column_stack([np.ones(fit), u, u * u]))
        flat = x.reshape(n, -1)
        start = np.array([1.0, -1.0, 1.0]) @ (solve @ flat[:fit])  # the fitted value at the first sample
        end = np.array([1.0, 1.0, 1.0]) @ (solve @ flat[n - fit:])
        before = 2.0 * start - flat[pad:0:-1]
        after = 2.0 * end - flat[-2:-pad - 2:-1]
        padded = np.concatenate([before, flat, after])
        out = sosfiltfilt(sos, padded, axis=0, padtype=None)[pad:pad + n]
        return out.reshape(x.shape)

    def positions(self, angles: np.ndarray, velocity: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(α, α̇, α̈) from logged angles (N, ...) and, if given, a velocity sensor's signal.

        Both go through the position filter; α̇ is the filtered velocity sensor when there is one,
        else the central difference of the filtered angles; α̈ is the central difference of α̇.
        """
        import numpy as np

        self._require()
        assert self.position_cutoff_hz is not None and self.sample_rate_hz is not None
        dt = 1.0 / self.sample_rate_hz
        alpha = self._lowpass(np.asarray(angles, float), self.position_cutoff_hz)
        if velocity is None:
            alpha_dot = np.gradient(alpha, dt, axis=0)
        else:
            alpha_dot = self._lowpass(np.asarray(velocity, float), self.position_cutoff_hz)
        return alpha, alpha_dot, np.gradient(alpha_dot, dt, axis=0)

    def parallel(self, signal: np.ndarray) -> np.ndarray:
        """The parallel filter and decimation of `signal` (N, ...): the kept samples (edges dropped)."""
        self._require()
        assert self.cutoff_hz is not None
        filtered = self._lowpass(signal, self.cutoff_hz)
        return filtered[self.kept(len(filtered))]

    def kept(self, n_samples: int) -> slice:
        """The samples the parallel filter keeps of a log of `n_samples`."""
        self._require()
        edge = self.edge_samples
        return slice(edge, max(n_samples - edge, edge), self.decimation)

    def to_dict(self) -> dict:
        return {
            "kind": "butterworth-zero-phase", "order": self.order,
            "cutoff_hz": self.cutoff_hz, "position_cutoff_hz": self.position_cutoff_hz, "decimation": self.decimation,
            "closed_loop_bandwidth_hz": self.bandwidth_hz, "sample_rate_hz": self.sample_rate_hz,
            "edge_samples": self.edge_samples if self.is_resolved else None,
        }
