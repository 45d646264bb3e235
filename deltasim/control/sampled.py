"""The outer loop as the simulation runs it: the controller's own discrete realisation at 1 ms
around the sampled double integrator (zero-order hold), its stability, decay and ISE after a unit
initial error (the paper's ISE target)."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from scipy import linalg

from deltasim.control.gain_sets import FOPIDGains, Gains
from deltasim.names import Controller


def sampled_closed_loop(gains: Gains, dt_s: float = 0.001) -> tuple[np.ndarray, int]:
    """State matrix of the discrete controller on the zero-order-hold double integrator.

    The controller is exactly the one the simulation runs (``make_controller`` with default
    options, e.g. the FOPID's Oustaloup realisation with D^(μ-1) on the rate error); the plant is
    q̈ = a held over each period: q⁺ = q + dt v + dt²/2 a, v⁺ = v + dt a, a = -C(q̃, q̃̇). State
    (controller states, q̃, q̃̇); returns the matrix and the index of q̃.
    """
    from deltasim.control.gains import make_controller

    name = Controller.FOPID if isinstance(gains, FOPIDGains) else Controller.IOPID
    system = make_controller(name, gains, dt_s=dt_s, n_joints=1).system
    n = system.n_states
    h = 0.5 * dt_s * dt_s
    c = system.c[0]
    dq, dv = system.d[0]
    a = np.zeros((n + 2, n + 2))
    a[:n, :n] = system.a
    a[:n, n] = system.b[:, 0]
    a[:n, n + 1] = system.b[:, 1]
    a[n, :n] = -h * c
    a[n, n] = 1.0 - h * dq
    a[n, n + 1] = dt_s - h * dv
    a[n + 1, :n] = -dt_s * c
    a[n + 1, n] = -dt_s * dq
    a[n + 1, n + 1] = 1.0 - dt_s * dv
    return a, n


@dataclass(frozen=True)
class SampledLoopEvaluation:
    """Time-domain figures of the sampled loop (controller at dt on the ZOH double integrator).

    Attributes
    ----------
    spectral_radius : float
        max |z| of the closed-loop eigenvalues; < 1 is stable. The Oustaloup filters' slowest
        pole/zero pairs (near 1e-4 rad/s) leave near-cancelled modes just inside the unit circle
        (1 - max|z| ~ 1e-7), so this says stable or not, not how robustly.
    ise_s : float
        Σ q̃[k]² dt over infinite time after a unit initial error (q̃(0) = 1, q̃̇(0) = 0), from the
        discrete Lyapunov equation; ``inf`` if unstable.
    decay_ratio : float
        :func:`sampled_loop_decay`: max |q̃| over 4-5 s / q̃(0).
    """

    spectral_radius: float
    ise_s: float
    decay_ratio: float


def ise_and_spectral_radius(gains: Gains, dt_s: float) -> tuple[float, float]:
    a, iq = sampled_closed_loop(gains, dt_s)
    radius = float(np.abs(np.linalg.eigvals(a)).max())
    if not radius < 1.0:
        return math.inf, radius
    q = np.zeros_like(a)
    q[iq, iq] = 1.0
    with np.errstate(all="ignore"), warnings.catch_warnings():
        # Near-cancelled Oustaloup modes make the Lyapunov solver warn about close eigenvalues.
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            p = linalg.solve_discrete_lyapunov(a.T, q)
        except (linalg.LinAlgError, ValueError):
            return math.inf, radius
    ise = float(dt_s * p[iq, iq])
    return (ise if math.isfinite(ise) and ise > 0.0 else math.inf), radius


def evaluate_sampled_loop(gains: Gains, dt_s: float = 0.001) -> SampledLoopEvaluation:
    """Stability, ISE and error decay of the gains' sampled closed loop (see the attributes)."""
    ise, radius = ise_and_spectral_radius(gains, dt_s)
    return SampledLoopEvaluation(radius, ise, sampled_loop_decay(gains, dt_s))


def sampled_loop_decay(gains: Gains, dt_s: float = 0.001, duration_s: float = 5.0, error0_rad: float = 1e-3) -> float:
    """max |q̃| over the last second / q̃(0) for the discrete controller on the sampled q̈ = a.

    A time-domain check of closed-loop regulation that the frequency-domain margins cannot give
    (when the phase of C winds, λ + μ > 2, or when k_p is so small that the loop is a pure
    derivative): < 1 means the error decays. Simulates :func:`sampled_closed_loop` from
    q̃(0) = ``error0_rad``.
    """
    a, iq = sampled_closed_loop(gains, dt_s)
    x = np.zeros(a.shape[0])
    x[iq] = error0_rad
    n = int(round(duration_s / dt_s))
    tail = int(round(1.0 / dt_s))
    worst = 0.0
    with np.errstate(all="ignore"):
        for k in range(n):
            x = a @ x
            if not np.isfinite(x[iq]) or abs(x[iq]) > 1e3 * error0_rad:
                return math.inf
            if k >= n - tail - 1:
                worst = max(worst, abs(x[iq]))
    return worst / error0_rad
