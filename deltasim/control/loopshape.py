"""The outer loop on the CTC-linearised joint in the frequency domain (Section 3.3): with computed
torque every joint is P(s) = 1/s² (eq. 27), so the open loop is L(s) = C(s)/s² with the exact
fractional response C(jω) = k_p + k_i (jω)^-λ + k_d (jω)^μ (eq. 34). Crossover, margins, phase
slope, the gains that place a loop shape, and the paper's specifications (38)-(42) checked
(`deltasim.control.tuning` explains how they are read).

References
----------
Angel & Viola (2018), eq. (27), (34), (38)-(42).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import optimize

from deltasim.control.gain_sets import FOPIDGains, Gains
from deltasim.control.sampled import SampledLoopEvaluation
from deltasim.control.specs import MAX_FREQUENCY_RAD_S, FOPIDSpecs
from deltasim.errors import TuningError


def decibels(x: np.ndarray) -> np.ndarray:
    return 20.0 * np.log10(np.abs(x))


def _orders(gains: Gains) -> tuple[float, float]:
    if isinstance(gains, FOPIDGains):
        return gains.lam, gains.mu
    return 1.0, 1.0


def controller_response(gains: Gains, omega_rad_s: np.ndarray | float) -> np.ndarray:
    """Exact C(jω) = k_p + k_i (jω)^-λ + k_d (jω)^μ (eq. 34; λ = μ = 1 for the IOPID, eq. 28)."""
    lam, mu = _orders(gains)
    jw = 1j * np.asarray(omega_rad_s, dtype=float)
    return gains.kp + gains.ki * jw ** (-lam) + gains.kd * jw**mu


def loop_response(gains: Gains, omega_rad_s: np.ndarray) -> np.ndarray:
    """Open loop L(jω) = C(jω) P(jω) with the CTC-linearised joint P(s) = 1/s² (eq. 27)."""
    omega = np.asarray(omega_rad_s, dtype=float)
    return -controller_response(gains, omega) / omega**2


def _phase_deg(gains: Gains, omega: np.ndarray) -> np.ndarray:
    """∠L in degrees (principal ∠C - 180°).

    For λ + μ ≤ 2 the principal value is the continuous phase (∠C ∈ (-90λ, 90μ)); otherwise
    :func:`_continuous_phase_deg` resolves the branch.
    """
    return np.degrees(np.angle(controller_response(gains, omega))) - 180.0


def _continuous_phase_deg(gains: Gains, omega: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """∠L at ``omega`` on the branch continuous in ω and equal to 90μ - 180° as ω → ∞."""
    lam, mu = _orders(gains)
    principal = _phase_deg(gains, omega)
    if lam + mu <= 2.0:
        return principal
    dense = np.degrees(np.unwrap(np.angle(controller_response(gains, grid[::-1]))))[::-1]
    dense += 90.0 * mu - dense[-1] - 180.0
    nearest = np.interp(np.log(omega), np.log(grid), dense)
    return principal + 360.0 * np.round((nearest - principal) / 360.0)


def phase_slope_deg_per_rad_s(gains: Gains, omega: np.ndarray) -> np.ndarray:
    """d∠L/dω = Im(C'(ω)/C(ω)), with C' the analytic derivative of C(jω) in ω."""
    lam, mu = _orders(gains)
    omega = np.asarray(omega, dtype=float)
    dc = -lam * gains.ki * (1j) ** (-lam) * omega ** (-lam - 1.0) + mu * gains.kd * (1j) ** mu * omega ** (mu - 1.0)
    return np.degrees(np.imag(dc / controller_response(gains, omega)))


@dataclass(frozen=True)
class LoopEvaluation:
    """Frequency-domain figures of merit of the loop C(s)/s² for one gain set.

    Attributes
    ----------
    crossover_rad_s : float
        Gain crossover |L| = 1 (the one with the smallest phase margin if several).
    phase_margin_deg : float
        180° + ∠L at that crossover.
    phase_slope_deg_per_rad_s : float
        d∠L/dω at that crossover (eq. 40).
    gain_margin_db : float
        -|L|_dB at the phase crossover ∠L = -180° (negative: the loop tolerates a gain *drop*
        of that much, typical of 1/s² with integral action); ``inf`` if the phase never crosses.
    phase_crossover_rad_s : float
        Frequency of that phase crossover (``nan`` if none).
    peak_sensitivity_db, peak_complementary_db : float
        max_ω |S|, max_ω |T| over [1e-3, 1e6] rad/s.
    complementary_above_db : float
        max |T(jω)| for ω ≥ ω_t (eq. 41).
    sensitivity_below_db : float
        max |S(jω)| for ω ≤ ω_s (eq. 42).
    phase_at_spec_crossover_deg : float
        180° + ∠L at the *specified* ω_c, the quantity eq. (38) constrains.
    omega_t_rad_s, omega_s_rad_s, spec_crossover_rad_s : float
        The bands used.
    """

    crossover_rad_s: float
    phase_margin_deg: float
    phase_slope_deg_per_rad_s: float
    gain_margin_db: float
    phase_crossover_rad_s: float
    peak_sensitivity_db: float
    peak_complementary_db: float
    complementary_above_db: float
    sensitivity_below_db: float
    phase_at_spec_crossover_deg: float
    omega_t_rad_s: float
    omega_s_rad_s: float
    spec_crossover_rad_s: float


def _roots_on_grid(func, grid: np.ndarray) -> list[float]:
    values = func(grid)
    roots = []
    for i in np.flatnonzero(np.sign(values[:-1]) * np.sign(values[1:]) < 0):
        roots.append(optimize.brentq(func, grid[i], grid[i + 1], xtol=1e-12, rtol=1e-12))
    return roots


def evaluate_gains(
    gains: Gains,
    specs: FOPIDSpecs = FOPIDSpecs(),
    omega_lo_rad_s: float = 1e-3,
    omega_hi_rad_s: float = MAX_FREQUENCY_RAD_S,
    n_grid: int = 4000,
) -> LoopEvaluation:
    """Crossover, margins, phase slope and |S|, |T| bounds of C(s)/s² for any FOPID or IOPID gains.

    Uses the exact fractional response (no rational approximation). Crossovers are bracketed on
    a log grid of ``n_grid`` points over [omega_lo_rad_s, omega_hi_rad_s] and refined by Brent's
    method.

    Raises
    ------
    TuningError
        If the loop gain never crosses 0 dB in the searched band.
    """
    grid = np.logspace(math.log10(omega_lo_rad_s), math.log10(omega_hi_rad_s), n_grid)
    crossings = _roots_on_grid(lambda w: np.log(np.abs(loop_response(gains, w))), grid)
    if not crossings:
        raise TuningError(
            f"loop gain of {gains} never crosses 0 dB in [{omega_lo_rad_s:g}, {omega_hi_rad_s:g}] rad/s"
        )
    margins = [180.0 + float(_continuous_phase_deg(gains, np.array([w]), grid)[0]) for w in crossings]
    k = int(np.argmin(margins))
    w_gc = crossings[k]
    phase_crossings = _roots_on_grid(
        lambda w: np.imag(controller_response(gains, w)), grid
    )
    phase_crossings = [w for w in phase_crossings if np.real(controller_response(gains, w)) > 0]
    if phase_crossings:
        gms = [-float(decibels(loop_response(gains, np.array([w])))[0]) for w in phase_crossings]
        j = int(np.argmin(np.abs(gms)))
        gm_db, w_pc = gms[j], phase_crossings[j]
    else:
        gm_db, w_pc = math.inf, math.nan
    loop = loop_response(gains, grid)
    s_db = decibels(1.0 / (1.0 + loop))
    t_db = decibels(loop / (1.0 + loop))
    w_t, w_s = specs.omega_t_rad_s, specs.omega_s_rad_s
    return LoopEvaluation(
        crossover_rad_s=float(w_gc),
        phase_margin_deg=float(margins[k]),
        phase_slope_deg_per_rad_s=float(phase_slope_deg_per_rad_s(gains, np.array([w_gc]))[0]),
        gain_margin_db=float(gm_db),
        phase_crossover_rad_s=float(w_pc),
        peak_sensitivity_db=float(s_db.max()),
        peak_complementary_db=float(t_db.max()),
        complementary_above_db=float(t_db[grid >= w_t].max()),
        sensitivity_below_db=float(s_db[grid <= w_s].max()),
        phase_at_spec_crossover_deg=180.0
        + float(_continuous_phase_deg(gains, np.array([specs.crossover_rad_s]), grid)[0]),
        omega_t_rad_s=float(w_t),
        omega_s_rad_s=float(w_s),
        spec_crossover_rad_s=float(specs.crossover_rad_s),
    )


def gains_for_crossover(
    lam: float, mu: float, phase_margin_deg: float, phase_slope_deg_per_rad_s: float, crossover_rad_s: float
) -> np.ndarray | None:
    """(k_p, k_i, k_d) giving C/s² a crossover, phase margin and phase slope at ω_c (eq. 38-40).

    C(jω) is linear in the gains, so |L(jω_c)| = 1 with ∠L(jω_c) = pm - 180° (two real equations)
    and d∠L/dω = Im(C'/C) = slope (one more) fix them for given orders (λ, μ), as in Monje et
    al. (2008). Returns ``None`` when the system is singular (the gains may come out negative:
    callers check).
    """
    w = float(crossover_rad_s)
    phi = math.radians(phase_margin_deg)
    a = w ** (-lam) * np.exp(-0.5j * math.pi * lam)
    b = w**mu * np.exp(0.5j * math.pi * mu)
    r = np.exp(-1j * phi)
    m = np.array(
        [[1.0, a.real, b.real], [0.0, a.imag, b.imag], [0.0, -lam * (a * r).imag / w, mu * (b * r).imag / w]]
    )
    rhs = np.array([w * w * math.cos(phi), w * w * math.sin(phi), math.radians(phase_slope_deg_per_rad_s) * w * w])
    try:
        return np.linalg.solve(m, rhs)
    except np.linalg.LinAlgError:
        return None


@dataclass(frozen=True)
class SpecCheck:
    """One specification: what was asked, what the gains achieve, and whether that meets it."""

    name: str
    equation: str
    requested: str
    achieved: float
    unit: str
    met: bool


def check_specs(
    evaluation: LoopEvaluation, specs: FOPIDSpecs, sampled: SampledLoopEvaluation | None = None
) -> tuple[SpecCheck, ...]:
    """Compare an evaluation with the specifications (38)-(42) (and, given ``sampled``, the
    sampled loop's ISE target, stability and decay), using the specs' tolerances."""
    e = evaluation
    checks = [
        SpecCheck(
            "phase margin", "(38)", f"{specs.phase_margin_deg:g}", e.phase_margin_deg, "deg",
            abs(e.phase_margin_deg - specs.phase_margin_deg) <= specs.phase_margin_tol_deg,
        ),
        SpecCheck(
            "gain crossover", "(39)", f"{specs.crossover_rad_s:g}", e.crossover_rad_s, "rad/s",
            abs(e.crossover_rad_s - specs.crossover_rad_s) <= specs.crossover_rel_tol * specs.crossover_rad_s,
        ),
    ]
    if specs.flat_phase:
        checks.append(
            SpecCheck(
                "phase slope at crossover", "(40)", "0", e.phase_slope_deg_per_rad_s, "deg/(rad/s)",
                abs(e.phase_slope_deg_per_rad_s) <= specs.phase_slope_tol_deg_per_rad_s,
            )
        )
    checks += [
        SpecCheck(
            f"max |T|, w >= {e.omega_t_rad_s:g} rad/s", "(41)", f"<= {specs.complementary_max_db:g}",
            e.complementary_above_db, "dB",
            e.complementary_above_db <= specs.complementary_max_db + specs.magnitude_tol_db,
        ),
        SpecCheck(
            f"max |S|, w <= {e.omega_s_rad_s:g} rad/s", "(42)", f"<= {specs.sensitivity_max_db:g}",
            e.sensitivity_below_db, "dB",
            e.sensitivity_below_db <= specs.sensitivity_max_db + specs.magnitude_tol_db,
        ),
    ]
    if sampled is not None:
        checks += [
            SpecCheck(
                "ISE, unit initial error, sampled loop", "ISE", f"<= {specs.ise_limit_s:.4g}", sampled.ise_s, "s",
                sampled.ise_s <= specs.ise_limit_s * (1.0 + specs.ise_rel_tol),
            ),
            SpecCheck(
                "sampled closed loop: 1 - max |eigenvalue|", "(27)", "> 0", 1.0 - sampled.spectral_radius, "-",
                sampled.spectral_radius < 1.0,
            ),
            SpecCheck(
                "sampled closed loop: max|e| in 4-5 s / e(0)", "(27)", "< 0.05", sampled.decay_ratio, "-",
                sampled.decay_ratio < 0.05,
            ),
        ]
    return tuple(checks)


def format_checks(title: str, checks: Sequence[SpecCheck]) -> str:
    """A readable table: spec, equation, requested, achieved, met?"""
    rows = [(c.name, c.equation, c.requested, f"{c.achieved:.4g}", c.unit, "yes" if c.met else "NO") for c in checks]
    header = ("spec", "eq.", "requested", "achieved", "unit", "met?")
    widths = [max(len(r[i]) for r in rows + [header]) for i in range(len(header))]
    line = lambda r: "  ".join(str(v).ljust(w) for v, w in zip(r, widths)).rstrip()  # noqa: E731
    return "\n".join([title, line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


def format_evaluation(e: LoopEvaluation) -> str:
    """One indented line: gain margin, peak |S| and |T|, phase margin at the specified ω_c."""
    gm = (
        "no phase crossover (gain margin infinite)"
        if math.isinf(e.gain_margin_db)
        else f"gain margin {e.gain_margin_db:.1f} dB at {e.phase_crossover_rad_s:.3g} rad/s"
        + (" (negative: stable down to that gain drop)" if e.gain_margin_db < 0 else "")
    )
    return (
        f"  {gm}; peak |S| {e.peak_sensitivity_db:.2f} dB, "
        f"peak |T| {e.peak_complementary_db:.2f} dB; phase margin at the specified "
        f"w_c = {e.spec_crossover_rad_s:g} rad/s: {e.phase_at_spec_crossover_deg:.1f} deg"
    )


def describe_gains(gains: Gains) -> str:
    """The gains in one line, e.g. ``FOPID kp=2861 ki=10500 kd=350 lam=1.1 mu=0.88``."""
    if isinstance(gains, FOPIDGains):
        return f"FOPID kp={gains.kp:.6g} ki={gains.ki:.6g} kd={gains.kd:.6g} lam={gains.lam:.4g} mu={gains.mu:.4g}"
    return f"IOPID kp={gains.kp:.6g} ki={gains.ki:.6g} kd={gains.kd:.6g}"
