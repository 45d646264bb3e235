"""Frequency-domain tuning and evaluation of the outer loop on the CTC-linearised joint (Section 3.3).

With computed-torque control every joint is P(s) = 1/s² (eq. 27), so the open loop is
L(s) = C(s)/s² with the exact fractional response C(jω) = k_p + k_i (jω)^-λ + k_d (jω)^μ
(eq. 34). The paper's specifications, read as

* (38) phase margin: ∠L(jω_c) = -180° + pm,
* (39) gain crossover: |L(jω_c)| = 0 dB,
* (40) flat phase: d∠L/dω at ω_c = 0 (robustness to gain changes),
* (41) noise rejection: |T(jω)| ≤ M_t for ω ≥ ω_t (the paper prints ω_c inside (41); a bound
  *at* crossover is impossible since |T(jω_c)| ≥ 1/2 when |L| = 1),
* (42) disturbance rejection: |S(jω)| ≤ M_s for ω ≤ ω_s (same remark),

with pm = 100°, ω_c = 38.86 rad/s, M_s = M_t = -20 dB (Section 4.1) and this project's choice
ω_t = 10 ω_c, ω_s = ω_c / 10 (the paper gives none).

Feasibility: ∠C(jω) is the argument of a sum of three vectors with arguments 0, -90λ° and
+90μ°; when λ + μ ≤ 2 they lie in one half-plane, so ∠C < 90μ° for every ω and k_p, k_i > 0.
(For λ + μ > 2 the integral term can in principle add phase; the optimiser, searching
λ ≤ 1.5, μ ≤ 1, found no phase margin above 90° compatible with (39)-(42) either. Imposing
λ + μ ≤ 2 as a constraint made SLSQP stall at a far worse 45°, so it is not imposed.) The phase margin is ∠C(jω_c), so
pm ≥ 90μ_max° cannot be met: pm = 100° needs μ > 1.11, and Table 4's μ = 0.88 caps it at 79.2°.
As in the paper, the tuner minimises (pm - pm_req)² subject to (39)-(42); with the default
bound μ ≤ 1 it therefore returns the largest phase margin that the other specs allow and reports
the phase margin as not met, with this reason. ``mu_max > 1.11`` lifts the cap.

References
----------
Angel & Viola (2018), eq. (27), (34), (38)-(42), Section 4.1, Fig. 8.
C. A. Monje, B. M. Vinagre, V. Feliu, Y. Chen, "Tuning and auto-tuning of fractional order
controllers for industry applications", Control Eng. Practice 16 (2008) 798-812.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field
from typing import Optional, Sequence, Union

import numpy as np
from scipy import optimize

from deltasim.control.gains import (
    FOPIDGains,
    Gains,
    IOPIDGains,
    load_gains_file,
    load_gains,
    save_gains_file,
    PRESETS,
    GAINS_DIR,
)
from deltasim.errors import ConfigError, TuningError

__all__ = [
    "FOPIDSpecs",
    "LoopEvaluation",
    "SpecCheck",
    "TuningResult",
    "controller_response",
    "loop_response",
    "evaluate_gains",
    "check_specs",
    "tune_fopid",
    "add_tune_arguments",
    "run_tune",
]


def _db(x: np.ndarray) -> np.ndarray:
    return 20.0 * np.log10(np.abs(x))


def _orders(gains: Gains) -> tuple[float, float]:
    if isinstance(gains, FOPIDGains):
        return gains.lam, gains.mu
    return 1.0, 1.0


def controller_response(gains: Gains, omega_rad_s: np.ndarray) -> np.ndarray:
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


def _phase_slope_deg_per_rad_s(gains: Gains, omega: np.ndarray) -> np.ndarray:
    """d∠L/dω = Im(C'(ω)/C(ω)), with C' the analytic derivative of C(jω) in ω."""
    lam, mu = _orders(gains)
    omega = np.asarray(omega, dtype=float)
    dc = -lam * gains.ki * (1j) ** (-lam) * omega ** (-lam - 1.0) + mu * gains.kd * (1j) ** mu * omega ** (mu - 1.0)
    return np.degrees(np.imag(dc / controller_response(gains, omega)))


@dataclass(frozen=True)
class FOPIDSpecs:
    """Frequency-domain specifications of eq. (38)-(42) for the loop C(s)/s².

    Defaults are the paper's (Section 4.1) plus this project's ω_t = 10 ω_c and ω_s = ω_c / 10
    (``None``). Tolerances decide when an achieved value counts as meeting its spec.
    """

    phase_margin_deg: float = 100.0
    crossover_rad_s: float = 38.86
    flat_phase: bool = True
    complementary_max_db: float = -20.0
    noise_from_rad_s: Optional[float] = None
    sensitivity_max_db: float = -20.0
    disturbance_below_rad_s: Optional[float] = None
    phase_margin_tol_deg: float = 1.0
    crossover_rel_tol: float = 0.01
    phase_slope_tol_deg_per_rad_s: float = 0.01
    magnitude_tol_db: float = 0.05

    def __post_init__(self) -> None:
        if not 0.0 < self.phase_margin_deg < 180.0:
            raise ConfigError(f"phase margin must be in (0, 180) degrees, got {self.phase_margin_deg}")
        if not self.crossover_rad_s > 0.0:
            raise ConfigError(f"crossover frequency must be positive, got {self.crossover_rad_s} rad/s")
        if self.omega_t_rad_s <= self.crossover_rad_s or self.omega_s_rad_s >= self.crossover_rad_s:
            raise ConfigError(
                f"need omega_s < omega_c < omega_t, got {self.omega_s_rad_s:g} < "
                f"{self.crossover_rad_s:g} < {self.omega_t_rad_s:g} rad/s"
            )

    @property
    def omega_t_rad_s(self) -> float:
        """Lower edge of the noise band of (41)."""
        return self.noise_from_rad_s if self.noise_from_rad_s is not None else 10.0 * self.crossover_rad_s

    @property
    def omega_s_rad_s(self) -> float:
        """Upper edge of the disturbance band of (42)."""
        return (
            self.disturbance_below_rad_s
            if self.disturbance_below_rad_s is not None
            else self.crossover_rad_s / 10.0
        )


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
    omega_hi_rad_s: float = 1e6,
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
        gms = [-float(_db(loop_response(gains, np.array([w])))[0]) for w in phase_crossings]
        j = int(np.argmin(np.abs(gms)))
        gm_db, w_pc = gms[j], phase_crossings[j]
    else:
        gm_db, w_pc = math.inf, math.nan
    loop = loop_response(gains, grid)
    s_db = _db(1.0 / (1.0 + loop))
    t_db = _db(loop / (1.0 + loop))
    w_t, w_s = specs.omega_t_rad_s, specs.omega_s_rad_s
    return LoopEvaluation(
        crossover_rad_s=float(w_gc),
        phase_margin_deg=float(margins[k]),
        phase_slope_deg_per_rad_s=float(_phase_slope_deg_per_rad_s(gains, np.array([w_gc]))[0]),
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


def sampled_loop_decay(gains: Gains, dt_s: float = 0.001, duration_s: float = 5.0, error0_rad: float = 1e-3) -> float:
    """max |q̃| over the last second / q̃(0) for the discrete controller on the sampled q̈ = a.

    A time-domain check of closed-loop stability that the frequency-domain margins cannot
    give when the phase of C winds (λ + μ > 2): < 1 means the error decays, > 1 that it does
    not. Uses the controller exactly as the simulation runs it (default options).
    """
    from deltasim.control.gains import make_controller

    name = "fopid" if isinstance(gains, FOPIDGains) else "iopid"
    ctl = make_controller(name, gains, dt_s=dt_s)
    q = np.full(1, error0_rad)
    v = np.zeros(1)
    zero = np.zeros(1)
    ctl_bank = ctl._bank.__class__(ctl.system, 1)
    n = int(round(duration_s / dt_s))
    tail = int(round(1.0 / dt_s))
    worst = 0.0
    with np.errstate(all="ignore"):
        for k in range(n):
            a = -ctl_bank.step(q, v)[0]
            v = v + a * dt_s
            q = q + v * dt_s
            if not np.isfinite(q[0]) or abs(q[0]) > 1e3 * error0_rad:
                return math.inf
            if k >= n - tail:
                worst = max(worst, abs(q[0]))
    return worst / error0_rad


@dataclass(frozen=True)
class SpecCheck:
    """One specification: what was asked, what the gains achieve, and whether that meets it."""

    name: str
    equation: str
    requested: str
    achieved: float
    unit: str
    met: bool


def check_specs(evaluation: LoopEvaluation, specs: FOPIDSpecs) -> tuple[SpecCheck, ...]:
    """Compare an evaluation with the specifications (38)-(42), using the specs' tolerances."""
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
    return tuple(checks)


@dataclass(frozen=True)
class TuningResult:
    """Outcome of :func:`tune_fopid`: the best gains found and how they fare against every spec.

    Attributes
    ----------
    gains : FOPIDGains
    specs : FOPIDSpecs
    checks : tuple of SpecCheck
        Requested vs achieved for every spec (achieved values from :func:`evaluate_gains`).
    evaluation : LoopEvaluation
    feasible : bool
        True if every spec is met.
    reasons : tuple of str
        For every unmet spec, why (an analytic bound where one exists).
    mu_max : float
        Upper bound on μ used.
    max_phase_margin_deg : float
        Largest phase margin at ω_c found compatible with (39)-(42) (stage 1).
    phase_margin_target_deg : float
        Phase margin the returned gains were tuned for (the request, or the relaxed value).
    optimizer_message : str
    """

    gains: FOPIDGains
    specs: FOPIDSpecs
    checks: tuple[SpecCheck, ...]
    evaluation: LoopEvaluation
    feasible: bool
    reasons: tuple[str, ...]
    mu_max: float
    max_phase_margin_deg: float
    phase_margin_target_deg: float
    optimizer_message: str = field(default="")


def _unpack(x: np.ndarray) -> FOPIDGains:
    return FOPIDGains(kp=10.0 ** x[0], ki=10.0 ** x[1], kd=10.0 ** x[2], lam=float(x[3]), mu=float(x[4]))


def tune_fopid(
    specs: FOPIDSpecs = FOPIDSpecs(),
    mu_max: float = 1.0,
    lam_bounds: tuple[float, float] = (0.5, 1.5),
    mu_min: float = 0.1,
    gain_bounds: tuple[float, float] = (1e-2, 1e7),
    relax_phase_margin_deg: float = 10.0,
    n_starts: int = 16,
    seed: int = 0,
    maxiter: int = 300,
    feasibility_tol: float = 1e-4,
) -> TuningResult:
    """FOPID gains for C(s)/s² by constrained optimisation of eq. (38)-(42) (the paper's Fig. 8).

    The constraints are |L(jω_c)| = 1 (39), d∠L/dω(ω_c) = 0 (40), |T| ≤ M_t on a grid over
    [ω_t, 1000 ω_t] (41), |S| ≤ M_s on a grid over [ω_s/1000, ω_s] (42), a single gain
    crossover (|L| > 1 on [ω_s, ω_c) and < 1 on (ω_c, ω_t]). SLSQP (in place of Matlab's
    fmincon) works on (log10 k_p, log10 k_i, log10 k_d, λ, μ) from Table 4's gains and
    ``n_starts - 1`` seeded random starts, in two stages:

    1. As in the paper, minimise (∠L(jω_c) + 180° - pm)² (eq. 38) subject to the constraints.
       This gives the largest phase margin pm_max ≤ pm that the other specs allow.
    2. Fix the phase margin at pm if stage 1 reached it, else at pm_max -
       ``relax_phase_margin_deg`` (the compromise: at pm_max itself the optimum degenerates to a
       pure derivative, k_p → 0, with no stiffness), and among the gains meeting all
       constraints pick the one with the strongest disturbance rejection, i.e. minimise
       |S(jω_s)|. This pins down the two degrees of freedom the five specs leave free.

    Parameters
    ----------
    specs : FOPIDSpecs
    mu_max : float
        Upper bound on the derivative order μ. The default 1 keeps a (fractional) derivative of
        order at most one, as in the paper; pm ≥ 90 μ_max is then infeasible (module docstring).
    lam_bounds : (float, float)
        Bounds on the integral order λ.
    mu_min : float
        Lower bound on μ.
    gain_bounds : (float, float)
        Bounds on k_p, k_i, k_d.
    relax_phase_margin_deg : float
        How far below the largest reachable phase margin the compromise sits when pm is
        infeasible.
    n_starts : int
        Number of SLSQP starts per stage.
    seed : int
        Seed of the random starts.
    maxiter : int
        SLSQP iteration limit per start.
    feasibility_tol : float
        Largest summed constraint violation (dB, scaled slope) accepted as feasible.

    Returns
    -------
    TuningResult
        Never raises for infeasible specs: the best compromise is returned with ``feasible``
        False and ``reasons`` saying which spec fails and why.
    """
    if not (0.0 < mu_min < mu_max < 2.0):
        raise ConfigError(f"need 0 < mu_min < mu_max < 2, got mu_min={mu_min}, mu_max={mu_max}")
    if not (0.0 < lam_bounds[0] < lam_bounds[1] < 2.0):
        raise ConfigError(f"need 0 < lam_lo < lam_hi < 2, got {lam_bounds}")
    w_c = specs.crossover_rad_s
    w_t, w_s = specs.omega_t_rad_s, specs.omega_s_rad_s
    grid_t = np.logspace(math.log10(w_t), math.log10(w_t) + 3.0, 60)
    grid_s = np.logspace(math.log10(w_s) - 3.0, math.log10(w_s), 60)
    grid_below = np.logspace(math.log10(w_s), math.log10(0.98 * w_c), 40)
    grid_above = np.logspace(math.log10(1.02 * w_c), math.log10(w_t), 40)
    wc = np.array([w_c])
    ws = np.array([w_s])
    slope_scale = 1.0 / max(specs.phase_slope_tol_deg_per_rad_s, 1e-9)

    def phase_margin(x: np.ndarray) -> float:
        return 180.0 + float(_phase_deg(_unpack(x), wc)[0])

    def equalities(x: np.ndarray) -> np.ndarray:
        g = _unpack(x)
        out = [_db(loop_response(g, wc))[0]]
        if specs.flat_phase:
            out.append(_phase_slope_deg_per_rad_s(g, wc)[0] * slope_scale * 0.01)
        return np.array(out)

    def inequalities(x: np.ndarray) -> np.ndarray:
        g = _unpack(x)
        lt = loop_response(g, grid_t)
        ls = loop_response(g, grid_s)
        return np.concatenate(
            [
                specs.complementary_max_db - _db(lt / (1.0 + lt)),
                specs.sensitivity_max_db - _db(1.0 / (1.0 + ls)),
                _db(loop_response(g, grid_below)),
                -_db(loop_response(g, grid_above)),
            ]
        )

    def violation(x: np.ndarray, extra=None) -> float:
        v = float(np.abs(equalities(x)).sum() + np.clip(-inequalities(x), 0.0, None).sum())
        return v + (abs(extra(x)) if extra is not None else 0.0)

    lo, hi = math.log10(gain_bounds[0]), math.log10(gain_bounds[1])
    bounds = [(lo, hi)] * 3 + [lam_bounds, (mu_min, mu_max)]
    lower = np.array([b[0] for b in bounds])
    upper = np.array([b[1] for b in bounds])
    rng = np.random.default_rng(seed)
    starts = [np.array([math.log10(2861.0), math.log10(10500.0), math.log10(350.0), 1.1, min(0.88, mu_max)])]
    for _ in range(max(n_starts - 1, 0)):
        mu0 = rng.uniform(mu_min, mu_max)
        lam0 = rng.uniform(*lam_bounds)
        # Scale each random start so that every term of C(jω_c)/(jω_c)² is of order one.
        starts.append(
            np.array(
                [
                    math.log10(w_c**2) + rng.uniform(-1.0, 0.5),
                    math.log10(w_c ** (2.0 + lam0)) + rng.uniform(-2.0, 0.0),
                    math.log10(w_c ** (2.0 - mu0)) + rng.uniform(-0.5, 0.5),
                    lam0,
                    mu0,
                ]
            )
        )

    def solve(objective, extra_equality=None):
        constraints = [{"type": "eq", "fun": equalities}, {"type": "ineq", "fun": inequalities}]
        if extra_equality is not None:
            constraints.append({"type": "eq", "fun": extra_equality})
        best = None
        for x0 in starts:
            with np.errstate(all="ignore"):
                res = optimize.minimize(
                    objective, np.clip(x0, lower, upper), method="SLSQP", bounds=bounds,
                    constraints=constraints, options={"maxiter": maxiter, "ftol": 1e-10},
                )
            if not np.all(np.isfinite(res.x)):
                continue
            v = violation(res.x, extra_equality)
            decays = extra_equality is None or sampled_loop_decay(_unpack(res.x)) < 0.05
            key = (not decays, v > feasibility_tol, v if v > feasibility_tol else 0.0, float(objective(res.x)))
            if best is None or key < best[0]:
                best = (key, res)
        return None if best is None else best[1]

    stage1 = solve(lambda x: ((phase_margin(x) - specs.phase_margin_deg) / 10.0) ** 2)
    if stage1 is None:
        raise TuningError("SLSQP produced no finite FOPID gains from any start")
    pm_max = phase_margin(stage1.x)
    reached = abs(pm_max - specs.phase_margin_deg) <= specs.phase_margin_tol_deg
    pm_target = specs.phase_margin_deg if reached else pm_max - relax_phase_margin_deg
    stage2 = None
    if violation(stage1.x) <= feasibility_tol:
        stage2 = solve(
            lambda x: float(_db(1.0 / (1.0 + loop_response(_unpack(x), ws)))[0]) / 10.0,
            extra_equality=lambda x: (phase_margin(x) - pm_target) / 10.0,
        )
        if stage2 is not None and violation(stage2.x, lambda x: (phase_margin(x) - pm_target) / 10.0) > feasibility_tol:
            stage2 = None
    res = stage2 if stage2 is not None else stage1
    gains = _unpack(res.x)
    evaluation = evaluate_gains(gains, specs)
    decay = sampled_loop_decay(gains)
    checks = check_specs(evaluation, specs) + (
        SpecCheck("sampled closed loop: max|e| in 4-5 s / e(0)", "(27)", "< 0.05", decay, "-", decay < 0.05),
    )
    reasons = list(_reasons(checks, specs, pm_max, mu_max))
    if not reached:
        reasons.append(
            f"largest phase margin compatible with (39)-(42) is {pm_max:.1f} deg, reached only by a "
            f"degenerate pure-derivative controller; returned the compromise at {pm_target:.1f} deg "
            f"with the strongest disturbance rejection"
            if stage2 is not None
            else f"largest phase margin found compatible with (39)-(42) is {pm_max:.1f} deg"
        )
    return TuningResult(
        gains=gains,
        specs=specs,
        checks=checks,
        evaluation=evaluation,
        feasible=all(c.met for c in checks),
        reasons=tuple(reasons),
        mu_max=mu_max,
        max_phase_margin_deg=pm_max,
        phase_margin_target_deg=pm_target,
        optimizer_message=str(res.message),
    )


def _reasons(
    checks: Sequence[SpecCheck], specs: FOPIDSpecs, gains_pm_max: float, mu_max: float
) -> tuple[str, ...]:
    reasons = []
    for c in checks:
        if c.met:
            continue
        if c.equation == "(38)" and specs.phase_margin_deg >= 90.0 * mu_max:
            reasons.append(
                f"phase margin {specs.phase_margin_deg:g} deg cannot be met with mu <= {mu_max:g}: "
                f"angle C(jw) < 90*mu deg for every w when lam + mu <= 2, so pm < {90.0 * mu_max:g} deg "
                f"(needs mu > {specs.phase_margin_deg / 90.0:.3f}); the optimiser found at most "
                f"{gains_pm_max:.1f} deg"
            )
        elif c.equation == "(38)":
            reasons.append(
                f"phase margin {specs.phase_margin_deg:g} deg not reached together with (39)-(42): "
                f"best compromise {c.achieved:.1f} deg"
            )
        elif c.equation == "(27)":
            reasons.append(
                f"the returned gains do not regulate the sampled double integrator (error ratio "
                f"{c.achieved:.3g} after 5 s): do not use them"
            )
        else:
            reasons.append(
                f"{c.name} {c.equation}: requested {c.requested} {c.unit}, best found {c.achieved:.4g} {c.unit} "
                "(no start of the optimiser satisfied it together with the other constraints)"
            )
    return tuple(reasons)


# ---------------------------------------------------------------------------------------------
# CLI hook (registered by deltasim/cli.py as `deltasim tune`)


def add_tune_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``deltasim tune`` to ``parser``."""
    d = FOPIDSpecs()
    parser.add_argument("--evaluate", metavar="SOURCE",
                        help="evaluate gains instead of tuning: paper | tuned | path to a gains JSON file")
    parser.add_argument("--write", metavar="FILE",
                        help="write the tuned FOPID (and the eq. 33 IOPID) to this gains JSON file")
    parser.add_argument("--phase-margin-deg", type=float, default=d.phase_margin_deg, help="pm of eq. (38)")
    parser.add_argument("--crossover-rad-s", type=float, default=d.crossover_rad_s, help="w_c of eq. (39)")
    parser.add_argument("--mt-db", type=float, default=d.complementary_max_db, help="M_t of eq. (41)")
    parser.add_argument("--ms-db", type=float, default=d.sensitivity_max_db, help="M_s of eq. (42)")
    parser.add_argument("--omega-t-rad-s", type=float, default=None, help="noise band start (default 10 w_c)")
    parser.add_argument("--omega-s-rad-s", type=float, default=None, help="disturbance band end (default w_c/10)")
    parser.add_argument("--mu-max", type=float, default=1.0, help="upper bound on mu (default 1)")
    parser.add_argument("--starts", type=int, default=16, help="number of optimiser starts")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random starts")
    parser.add_argument("--strict", action="store_true", help="fail (non-zero exit) if any spec is not met")


def _specs_from_args(args: argparse.Namespace) -> FOPIDSpecs:
    return FOPIDSpecs(
        phase_margin_deg=args.phase_margin_deg,
        crossover_rad_s=args.crossover_rad_s,
        complementary_max_db=args.mt_db,
        sensitivity_max_db=args.ms_db,
        noise_from_rad_s=args.omega_t_rad_s,
        disturbance_below_rad_s=args.omega_s_rad_s,
    )


def format_checks(title: str, checks: Sequence[SpecCheck]) -> str:
    """A readable table: spec, equation, requested, achieved, met?"""
    rows = [(c.name, c.equation, c.requested, f"{c.achieved:.4g}", c.unit, "yes" if c.met else "NO") for c in checks]
    header = ("spec", "eq.", "requested", "achieved", "unit", "met?")
    widths = [max(len(r[i]) for r in rows + [header]) for i in range(len(header))]
    line = lambda r: "  ".join(str(v).ljust(w) for v, w in zip(r, widths)).rstrip()  # noqa: E731
    return "\n".join([title, line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


def _format_evaluation(e: LoopEvaluation) -> str:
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


def _describe(gains: Gains) -> str:
    if isinstance(gains, FOPIDGains):
        return f"FOPID kp={gains.kp:.6g} ki={gains.ki:.6g} kd={gains.kd:.6g} lam={gains.lam:.4g} mu={gains.mu:.4g}"
    return f"IOPID kp={gains.kp:.6g} ki={gains.ki:.6g} kd={gains.kd:.6g}"


def run_tune(args: argparse.Namespace) -> int:
    """Run ``deltasim tune``: tune (default) or ``--evaluate`` gains; print the spec table.

    Returns 0, or raises TuningError with ``--strict`` if a spec is not met.
    """
    specs = _specs_from_args(args)
    if args.evaluate:
        if args.evaluate in PRESETS:
            sets = load_gains_file(GAINS_DIR / f"{args.evaluate}.json")
        else:
            try:
                sets = load_gains_file(args.evaluate)
            except ConfigError:
                # Re-raise with the list of valid choices.
                load_gains("fopid", args.evaluate)
                raise
        all_met = True
        for name, gains in sets.items():
            evaluation = evaluate_gains(gains, specs)
            checks = check_specs(evaluation, specs)
            all_met &= all(c.met for c in checks)
            print(format_checks(f"{args.evaluate}: {_describe(gains)}", checks))
            print(_format_evaluation(evaluation))
            print()
        if args.strict and not all_met:
            raise TuningError(f"gains '{args.evaluate}' do not meet every spec")
        return 0
    result = tune_fopid(specs, mu_max=args.mu_max, n_starts=args.starts, seed=args.seed)
    print(format_checks(f"tuned: {_describe(result.gains)}", result.checks))
    print(_format_evaluation(result.evaluation))
    for reason in result.reasons:
        print(f"  not met: {reason}")
    if args.write:
        note = (
            f"FOPID from deltasim.control.tuning.tune_fopid(mu_max={args.mu_max:g}, starts={args.starts}, "
            f"seed={args.seed}) for pm={specs.phase_margin_deg:g} deg, w_c={specs.crossover_rad_s:g} rad/s, "
            f"M_t={specs.complementary_max_db:g} dB for w >= {specs.omega_t_rad_s:g} rad/s, "
            f"M_s={specs.sensitivity_max_db:g} dB for w <= {specs.omega_s_rad_s:g} rad/s; "
            + ("all specs met. " if result.feasible else "unmet: " + "; ".join(result.reasons) + ". ")
            + "IOPID from eq. (33) with zeta=1, omega_n=80 rad/s, beta=0.5 (kd=160.5)."
        )
        path = save_gains_file(
            args.write,
            {"fopid": result.gains, "iopid": IOPIDGains.from_pole_placement(1.0, 80.0, 0.5)},
            note=note,
        )
        print(f"wrote {path}")
    if args.strict and not result.feasible:
        raise TuningError("specs not met: " + "; ".join(result.reasons))
    return 0
