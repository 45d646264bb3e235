"""Fractional operators against closed forms: D^α t^k, steady-state D^α sin(ωt), (jω)^α."""

import math

import numpy as np
import pytest

from deltasim.control.fractional import (
    OustaloupSpec,
    StateSpaceBank,
    fractional_operator_ss,
    grunwald_letnikov,
    integrator_ss,
    oustaloup_frequency_response,
    power_derivative,
)

DT_S = 1e-3
ORDERS = [-1.5, -1.1, -0.9, -0.5, -0.12, -0.1, 0.1, 0.5, 0.88, 0.9]


def _errors(h, omega, alpha):
    ratio = h / (1j * omega) ** alpha
    return np.abs(20 * np.log10(np.abs(ratio))).max(), np.abs(np.degrees(np.angle(ratio))).max()


@pytest.mark.parametrize("alpha", ORDERS)
def test_discrete_frequency_response_matches_fractional_power(alpha):
    # Claimed band at dt = 1 ms: [0.01, 300] rad/s, within 0.1 dB and 0.6 deg (|alpha| <= 0.9
    # remainder after splitting integer parts).
    omega = np.logspace(-2, math.log10(300.0), 120)
    mag_db, phase_deg = _errors(fractional_operator_ss(alpha, DT_S).frequency_response(omega), omega, alpha)
    assert mag_db < 0.1
    assert phase_deg < 0.6


@pytest.mark.parametrize("alpha", [-0.5, 0.5, 0.88])
def test_continuous_filter_band(alpha):
    # The continuous filter is within 0.05 dB / 0.6 deg over [1e-2, 1e3] rad/s, and visibly
    # wrong (> 3 deg) one decade inside its edge, so the band claim means something.
    spec = OustaloupSpec()
    omega = np.logspace(-2, 3, 200)
    mag_db, phase_deg = _errors(oustaloup_frequency_response(alpha, omega, spec), omega, alpha)
    assert mag_db < 0.05 and phase_deg < 0.6
    edge = np.array([10.0 * spec.band_lo_rad_s])
    assert _errors(oustaloup_frequency_response(alpha, edge, spec), edge, alpha)[1] > 3.0 * abs(alpha)


@pytest.mark.parametrize("alpha", [-1.1, -0.5, -0.1, 0.5, 0.88])
@pytest.mark.parametrize("k", [1, 2])
def test_power_law_closed_form(alpha, k):
    # D^alpha t^k = Gamma(k+1)/Gamma(k+1-alpha) t^(k-alpha); relative error (to the max of the
    # closed form over the window) below 5e-3 on t in [0.1, 2] s.
    t = np.arange(0.0, 2.0, DT_S)
    y = fractional_operator_ss(alpha, DT_S).simulate(t**k)
    ref = power_derivative(t, k, alpha)
    window = t >= 0.1
    assert np.abs(y[window] - ref[window]).max() / np.abs(ref[window]).max() < 5e-3


@pytest.mark.parametrize("alpha", [-1.1, -0.5, 0.5, 0.88])
def test_grunwald_letnikov_reference(alpha):
    # Full-memory GL is first order: relative error below 2e-3 on t^2 over [0.1, 2] s.
    t = np.arange(0.0, 2.0, DT_S)
    ref = power_derivative(t, 2, alpha)
    window = t >= 0.1
    gl = grunwald_letnikov(t**2, alpha, DT_S)
    assert np.abs(gl[window] - ref[window]).max() / np.abs(ref[window]).max() < 2e-3


def test_short_memory_gl_is_wrong_for_integrals():
    # Why the controller does not use GL: 100 samples of memory lose most of D^-1.1 t over 2 s.
    t = np.arange(0.0, 2.0, DT_S)
    j = np.arange(1, 100)
    weights = np.concatenate([[1.0], np.cumprod(1.0 - (-1.1 + 1.0) / j)])
    short = np.convolve(t, weights)[: t.size] * DT_S**1.1
    ref = power_derivative(t, 1, -1.1)
    assert abs(short[-1] - ref[-1]) / ref[-1] > 0.5


@pytest.mark.parametrize("alpha", [-1.1, -0.5, 0.5, 0.88])
@pytest.mark.parametrize("omega", [2.0, 20.0, 100.0])
def test_sinusoid_steady_state(alpha, omega):
    # Steady state D^alpha sin(wt) = w^alpha sin(wt + alpha*pi/2). Compared over the last period
    # of a 40 s run after removing the mean (the slowly decaying memory transient of a
    # fractional integral started at t = 0): error below 1 % of the amplitude w^alpha.
    t = np.arange(0.0, 40.0, DT_S)
    y = fractional_operator_ss(alpha, DT_S).simulate(np.sin(omega * t))
    ref = omega**alpha * np.sin(omega * t + alpha * math.pi / 2)
    last = t >= t[-1] - 2 * math.pi / omega
    err = (y[last] - y[last].mean()) - (ref[last] - ref[last].mean())
    assert np.abs(err).max() < 0.01 * omega**alpha


def test_trapezoidal_integrator_is_exact_for_ramps():
    # The trapezoidal rule integrates piecewise-linear signals exactly: ∫ t dt = t²/2 to 1e-12.
    t = np.arange(0.0, 1.0, DT_S)
    y = integrator_ss(DT_S).simulate(t)
    # The realisation includes u[k] at step k (y[k] = ∫_0^t_k), starting from y[0] = dt/2 u[0] = 0.
    np.testing.assert_allclose(y, t**2 / 2, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1])
def test_bank_matches_single_channel_simulation(seed):
    # Three channels in the bank equal three separate offline simulations to 1e-9.
    rng = np.random.default_rng(seed)
    system = fractional_operator_ss(-1.1, DT_S)
    u = rng.normal(size=(500, 3))
    bank = StateSpaceBank(system, 3)
    out = np.array([bank.step(row).copy() for row in u])
    for j in range(3):
        np.testing.assert_allclose(out[:, j], system.simulate(u[:, j]), rtol=1e-9, atol=1e-9)
    bank.reset()
    np.testing.assert_allclose(bank.step(u[0]), out[0], atol=1e-12)


@pytest.mark.parametrize("bad", [1.0, 1.3])
def test_integer_derivative_parts_are_refused(bad):
    with pytest.raises(ValueError, match="alpha < 1"):
        fractional_operator_ss(bad, DT_S)


def test_spec_validation():
    with pytest.raises(ValueError, match="band"):
        OustaloupSpec(band_lo_rad_s=10.0, band_hi_rad_s=1.0)
    with pytest.raises(ValueError, match="order"):
        OustaloupSpec(order=0)


def test_bilinear_zpk_equals_scipy():
    # the hand-written Tustin map against scipy.signal's, on an Oustaloup zpk (tolerance 1e-12 relative)
    from scipy import signal

    from deltasim.control.fractional import OustaloupSpec, bilinear_zpk, oustaloup_zpk

    z, p, k = oustaloup_zpk(0.88, OustaloupSpec())
    ours = bilinear_zpk(z, p, k, 1000.0)
    ref = signal.bilinear_zpk(z, p, k, 1000.0)
    np.testing.assert_allclose(np.sort_complex(ours[0]), np.sort_complex(ref[0]), rtol=1e-12)
    np.testing.assert_allclose(np.sort_complex(ours[1]), np.sort_complex(ref[1]), rtol=1e-12)
    assert ours[2] == pytest.approx(np.real(ref[2]), rel=1e-12)
