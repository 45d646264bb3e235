"""Fractional-order operators s^α for the FOPID controller, and the discrete LTI engine both
joint controllers run on.

Approximation
-------------
s^α with |α| < 1 is approximated by Oustaloup's recursive filter (Oustaloup et al. 2000): 2N+1
real pole/zero pairs spread geometrically over a band [ω_b, ω_h],

    s^α ≈ ω_h^α ∏_{k=-N}^{N} (s + ω'_k) / (s + ω_k),
    ω'_k = ω_b (ω_h/ω_b)^((k + N + (1 - α)/2) / (2N + 1)),
    ω_k  = ω_b (ω_h/ω_b)^((k + N + (1 + α)/2) / (2N + 1)).

The filter is accurate only well inside its band (about two decades from each edge), so the
default band [1e-4, 1e5] rad/s is much wider than the band the controller needs. It is
discretised by the bilinear (Tustin) map pole by pole and realised as a cascade of first-order
sections, which keeps the state matrix triangular and well conditioned. Integer parts of an order
are exact: α = -1.1 becomes a trapezoidal integrator times the filter for s^-0.1.

Why not Grünwald–Letnikov at run time: with the short memory that a 1 kHz loop can afford it is
badly wrong for fractional *integrals* (their kernel decays like t^(α-1), so truncating it drops
most of the integral). :func:`grunwald_letnikov` is kept here with full memory as an offline
reference.

Measured accuracy of the defaults (tests/test_fractional.py states the bounds it checks): at
dt = 1 ms the discrete response matches (jω)^α within 0.1 dB and 1° over [0.01, 300] rad/s for
|α| ≤ 0.9 (magnitude error grows to ~0.6 dB at 1000 rad/s through Tustin's frequency warping).

References
----------
Angel & Viola (2018), eq. (34)-(35) (the FOPID's D^-λ and D^μ).
A. Oustaloup, F. Levron, B. Mathieu, F. M. Nanot, "Frequency-band complex noninteger
differentiator: characterization and synthesis", IEEE Trans. Circuits Syst. I 47 (2000) 25-39.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from deltasim.errors import ConfigError

__all__ = [
    "DiscreteStateSpace",
    "OustaloupSpec",
    "StateSpaceBank",
    "fractional_operator_ss",
    "grunwald_letnikov",
    "integrator_ss",
    "oustaloup_frequency_response",
    "oustaloup_zpk",
    "power_derivative",
]


@dataclass(frozen=True)
class OustaloupSpec:
    """Band and order of the Oustaloup approximation of s^α.

    Attributes
    ----------
    band_lo_rad_s, band_hi_rad_s : float
        The filter's band [ω_b, ω_h]. The approximation is good about two decades inside it.
        ω_h may exceed the Nyquist frequency: Tustin maps it below Nyquist.
    order : int
        N; the filter has 2N + 1 pole/zero pairs (about two per decade by default).
    """

    band_lo_rad_s: float = 1e-4
    band_hi_rad_s: float = 1e5
    order: int = 9

    def __post_init__(self) -> None:
        if not (0.0 < self.band_lo_rad_s < self.band_hi_rad_s and math.isfinite(self.band_hi_rad_s)):
            raise ConfigError(
                f"Oustaloup band must satisfy 0 < lo < hi < inf, got "
                f"[{self.band_lo_rad_s}, {self.band_hi_rad_s}] rad/s"
            )
        if int(self.order) != self.order or self.order < 1:
            raise ConfigError(f"Oustaloup order must be a positive integer, got {self.order}")


def oustaloup_zpk(alpha: float, spec: OustaloupSpec = OustaloupSpec()) -> tuple[np.ndarray, np.ndarray, float]:
    """Continuous zeros, poles (rad/s, negative real) and gain of Oustaloup's filter for s^α.

    Parameters
    ----------
    alpha : float
        Order, |α| < 1 (split integer parts off first, see :func:`fractional_operator_ss`).
    spec : OustaloupSpec
        Band and order.
    """
    if not abs(alpha) < 1.0:
        raise ValueError(f"Oustaloup filter needs |alpha| < 1, got {alpha}")
    n = int(spec.order)
    k = np.arange(-n, n + 1, dtype=float)
    ratio = spec.band_hi_rad_s / spec.band_lo_rad_s
    zero_w = spec.band_lo_rad_s * ratio ** ((k + n + 0.5 * (1.0 - alpha)) / (2 * n + 1))
    pole_w = spec.band_lo_rad_s * ratio ** ((k + n + 0.5 * (1.0 + alpha)) / (2 * n + 1))
    return -zero_w, -pole_w, float(spec.band_hi_rad_s**alpha)


def oustaloup_frequency_response(
    alpha: float, omega_rad_s: np.ndarray, spec: OustaloupSpec = OustaloupSpec()
) -> np.ndarray:
    """Continuous frequency response of Oustaloup's filter for s^α at ``omega_rad_s``."""
    zeros, poles, gain = oustaloup_zpk(alpha, spec)
    s = 1j * np.asarray(omega_rad_s, dtype=float)[..., None]
    return gain * np.prod((s - zeros) / (s - poles), axis=-1)


@dataclass(frozen=True, eq=False)
class DiscreteStateSpace:
    """A SISO (or multi-input, single-output) discrete LTI system x⁺ = A x + B u, y = C x + D u.

    Attributes
    ----------
    a : (n, n) array; b : (n, m) array; c : (1, n) array; d : (1, m) array
    dt_s : float
        Sample period.
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray
    dt_s: float

    @property
    def n_states(self) -> int:
        return self.a.shape[0]

    @property
    def n_inputs(self) -> int:
        return self.d.shape[1]

    @staticmethod
    def gain(k: float, dt_s: float) -> DiscreteStateSpace:
        """A static gain y = k u (no states)."""
        return DiscreteStateSpace(
            np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), np.array([[float(k)]]), dt_s
        )

    def series(self, then: DiscreteStateSpace) -> DiscreteStateSpace:
        """This system followed by ``then`` (``then`` must be single-input)."""
        a1, b1, c1, d1 = self.a, self.b, self.c, self.d
        a2, b2, c2, d2 = then.a, then.b, then.c, then.d
        n1, n2 = a1.shape[0], a2.shape[0]
        a = np.zeros((n1 + n2, n1 + n2))
        a[:n1, :n1] = a1
        a[n1:, :n1] = b2 @ c1
        a[n1:, n1:] = a2
        b = np.vstack([b1, b2 @ d1])
        c = np.hstack([d2 @ c1, c2])
        return DiscreteStateSpace(a, b, c, d2 @ d1, self.dt_s)

    def scaled(self, k: float) -> DiscreteStateSpace:
        """k times this system's output."""
        return DiscreteStateSpace(self.a, self.b, k * self.c, k * self.d, self.dt_s)

    def with_input(self, index: int, n_inputs: int) -> DiscreteStateSpace:
        """This single-input system driven by input ``index`` of an ``n_inputs``-vector."""
        b = np.zeros((self.n_states, n_inputs))
        d = np.zeros((1, n_inputs))
        b[:, index] = self.b[:, 0]
        d[0, index] = self.d[0, 0]
        return DiscreteStateSpace(self.a, b, self.c, d, self.dt_s)

    def parallel(self, other: DiscreteStateSpace) -> DiscreteStateSpace:
        """Sum of the outputs of two systems sharing the same inputs."""
        n1, n2 = self.n_states, other.n_states
        a = np.zeros((n1 + n2, n1 + n2))
        a[:n1, :n1] = self.a
        a[n1:, n1:] = other.a
        return DiscreteStateSpace(
            a,
            np.vstack([self.b, other.b]),
            np.hstack([self.c, other.c]),
            self.d + other.d,
            self.dt_s,
        )

    def frequency_response(self, omega_rad_s: np.ndarray, input_index: int = 0) -> np.ndarray:
        """H(e^{jωT}) from input ``input_index`` to the output."""
        omega = np.atleast_1d(np.asarray(omega_rad_s, dtype=float))
        z = np.exp(1j * omega * self.dt_s)
        n = self.n_states
        out = np.empty(omega.shape, dtype=complex)
        b = self.b[:, input_index]
        for i, zi in enumerate(z):
            if n:
                x = np.linalg.solve(zi * np.eye(n) - self.a, b)
                out[i] = self.c[0] @ x + self.d[0, input_index]
            else:
                out[i] = self.d[0, input_index]
        return out

    def simulate(self, u: np.ndarray) -> np.ndarray:
        """Output for an input sequence ``u`` of shape (samples,) or (samples, m), zero state.

        An offline helper (tests, analysis); the control loop uses :class:`StateSpaceBank`.
        """
        u = np.asarray(u, dtype=float)
        if u.ndim == 1:
            u = u[:, None]
        x = np.zeros(self.n_states)
        y = np.empty(u.shape[0])
        a, b, c, d = self.a, self.b, self.c[0], self.d[0]
        for k in range(u.shape[0]):
            y[k] = c @ x + d @ u[k]
            x = a @ x + b @ u[k]
        return y


def bilinear_zpk(zeros: np.ndarray, poles: np.ndarray, gain: float, fs_hz: float):
    """Tustin map s = 2 fs (z − 1)/(z + 1) of a continuous zpk with as many zeros as poles.

    The textbook formula of `scipy.signal.bilinear_zpk` (tests check it against scipy), written
    out because importing `scipy.signal` costs about a second per process.
    """
    zeros, poles = np.asarray(zeros, complex), np.asarray(poles, complex)
    if zeros.size != poles.size:
        raise ValueError("bilinear_zpk needs a proper zpk with as many zeros as poles")
    fs2 = 2.0 * fs_hz
    zd = (fs2 + zeros) / (fs2 - zeros)
    pd = (fs2 + poles) / (fs2 - poles)
    kd = gain * np.real(np.prod(fs2 - zeros) / np.prod(fs2 - poles))
    return zd, pd, kd


def _tustin_sections(zeros: np.ndarray, poles: np.ndarray, gain: float, dt_s: float) -> DiscreteStateSpace:
    """Cascade of first-order discrete sections for a continuous zpk with real poles and zeros."""
    zd, pd, kd = bilinear_zpk(zeros, poles, gain, 1.0 / dt_s)
    system = DiscreteStateSpace.gain(float(np.real(kd)), dt_s)
    for zero, pole in zip(np.real(zd), np.real(pd)):
        # (z - zero)/(z - pole) = 1 + (pole - zero)/(z - pole)
        section = DiscreteStateSpace(
            np.array([[pole]]), np.array([[1.0]]), np.array([[pole - zero]]), np.array([[1.0]]), dt_s
        )
        system = system.series(section)
    return system


def integrator_ss(dt_s: float) -> DiscreteStateSpace:
    """Trapezoidal (Tustin) integrator, y[k] = y[k-1] + dt/2 (u[k] + u[k-1]).

    Realised as x⁺ = x + dt u, y = x + dt/2 u, so its output at step k already includes u[k].
    """
    return DiscreteStateSpace(
        np.array([[1.0]]), np.array([[dt_s]]), np.array([[1.0]]), np.array([[0.5 * dt_s]]), dt_s
    )


def fractional_operator_ss(
    alpha: float, dt_s: float, spec: OustaloupSpec = OustaloupSpec()
) -> DiscreteStateSpace:
    """Discrete approximation of the fractional operator s^α (D^α), α < 1.

    Integrals (α < 0) are split into round(-α) exact trapezoidal integrators and a fractional
    remainder in [-0.5, 0.5] approximated by Oustaloup's filter, so they keep true integral
    action below the filter band (α = -1.1 → integrator · s^-0.1). Fractional derivatives
    0 < α < 1 are the filter alone. Integer derivative parts are not provided: a controller takes
    them from the measured rate instead of differencing a sampled signal.

    Parameters
    ----------
    alpha : float
        Order; negative for integrals, α < 1.
    dt_s : float
        Sample period.
    spec : OustaloupSpec
        Band and order of the filter for the fractional remainder.
    """
    if not dt_s > 0.0:
        raise ValueError(f"dt_s must be positive, got {dt_s}")
    if not alpha < 1.0:
        raise ValueError(
            f"fractional_operator_ss needs alpha < 1, got {alpha}; take integer derivative "
            "parts from a measured rate"
        )
    n_int = int(round(-alpha)) if alpha < 0 else 0
    remainder = alpha + n_int
    system = DiscreteStateSpace.gain(1.0, dt_s)
    for _ in range(n_int):
        system = system.series(integrator_ss(dt_s))
    if abs(remainder) > 1e-12:
        zeros, poles, gain = oustaloup_zpk(remainder, spec)
        system = system.series(_tustin_sections(zeros, poles, gain, dt_s))
    return system


class StateSpaceBank:
    """Runs one multi-input discrete LTI system on several independent channels (the joints).

    All channels share (A, B, C, D). Per step this costs two row writes, one small matmul into a
    preallocated buffer and one subtraction: state and inputs are stacked as Z = [X; U] and
    [X⁺; y] = [[A, B], [C, D]] Z, ping-ponging between two buffers so nothing is allocated
    except the returned array.

    Parameters
    ----------
    system : DiscreteStateSpace
        The system (m inputs, one output).
    n_channels : int
        Number of independent channels.
    """

    def __init__(self, system: DiscreteStateSpace, n_channels: int = 3):
        n, m = system.n_states, system.n_inputs
        self.system = system
        self._n = n
        self._m = m
        self._matrix = np.ascontiguousarray(
            np.block([[system.a, system.b], [system.c, system.d]]) if n else system.d
        )
        self._buffers = (np.zeros((n + m, n_channels)), np.zeros((n + m, n_channels)))
        self._current = 0

    def reset(self) -> None:
        """Zero the state of every channel."""
        for buffer in self._buffers:
            buffer[:] = 0.0

    def reset_channels(self, channels: np.ndarray) -> None:
        """Zero the state of some channels (the others go on)."""
        for buffer in self._buffers:
            buffer[:, channels] = 0.0

    def step(self, *inputs: np.ndarray) -> np.ndarray:
        """Advance one sample with the m input vectors (each shape (n_channels,)) → output row.

        The returned array is a view into an internal buffer, valid until the next call.
        """
        z = self._buffers[self._current]
        nxt = self._buffers[1 - self._current]
        n = self._n
        for i, u in enumerate(inputs):
            z[n + i] = u
        out = nxt[: n + 1]
        np.matmul(self._matrix, z, out=out)
        self._current = 1 - self._current
        return nxt[n]


def grunwald_letnikov(samples: np.ndarray, alpha: float, dt_s: float) -> np.ndarray:
    """Full-memory Grünwald–Letnikov D^α of a uniformly sampled signal starting at t = 0.

    D^α f(t_k) ≈ dt^-α Σ_{j=0}^{k} w_j f(t_{k-j}), w_0 = 1, w_j = w_{j-1} (1 - (α + 1)/j).
    First-order accurate; O(n²) work, for offline reference only (a truncated memory is badly
    wrong for fractional integrals, whose weights decay slowly).
    """
    f = np.asarray(samples, dtype=float)
    j = np.arange(1, f.size)
    weights = np.concatenate([[1.0], np.cumprod(1.0 - (alpha + 1.0) / j)])
    return np.convolve(f, weights)[: f.size] * dt_s ** (-alpha)


def power_derivative(t_s: np.ndarray, k: float, alpha: float) -> np.ndarray:
    """Closed form D^α t^k = Γ(k+1)/Γ(k+1-α) t^(k-α) (Riemann–Liouville, from t = 0).

    Ground truth for the operator tests; valid for k > -1 and k + 1 - α not a non-positive
    integer (for those the result is zero).
    """
    t = np.asarray(t_s, dtype=float)
    if float(k + 1 - alpha).is_integer() and k + 1 - alpha <= 0:
        return np.zeros_like(t)
    from scipy.special import gamma  # offline reference only: scipy.special costs ~0.2 s to import

    coefficient = float(gamma(k + 1) / gamma(k + 1 - alpha))
    with np.errstate(divide="ignore"):
        return coefficient * np.power(t, k - alpha)
