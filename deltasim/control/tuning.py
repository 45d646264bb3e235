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
The phase margin is ∠C(jω_c), so pm = 100° needs μ > 1.11, and Table 4's μ = 0.88 caps it at
79.2°. :func:`tune_fopid` minimises the paper's (pm - pm_req)² subject to (39), (41), (42) and
the paper's ISE target on the *sampled* loop (stable, ISE after a unit initial error bounded),
with the flat phase (40) as a penalty: no flat-phase design with gains above the floor regulates the
sampled loop (the tuner counts them and says so). With the default μ ≤ 1 it reports pm as not
met, with this reason; ``mu_max > 1.11`` lifts the cap, and the tuner then reports which
constraints are active instead.

References
----------
Angel & Viola (2018), eq. (27), (34), (38)-(42), Section 4.1, Fig. 8.
C. A. Monje, B. M. Vinagre, V. Feliu, Y. Chen, "Tuning and auto-tuning of fractional order
controllers for industry applications", Control Eng. Practice 16 (2008) 798-812.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import optimize

from deltasim.control.gain_sets import FOPIDGains, IOPIDGains
from deltasim.control.gains import save_gains_file
from deltasim.control.loopshape import (
    LoopEvaluation,
    SpecCheck,
    check_specs,
    controller_response,
    decibels,
    describe_gains,
    evaluate_gains,
    format_checks,
    format_evaluation,
    gains_for_crossover,
    loop_response,
)
from deltasim.control.sampled import SampledLoopEvaluation, evaluate_sampled_loop, ise_and_spectral_radius, sampled_closed_loop, sampled_loop_decay
from deltasim.control.specs import DEFAULT_MU_MAX, DEFAULT_STARTS, FOPIDSpecs, reference_ise_s
from deltasim.errors import ConfigError, TuningError
from deltasim.names import Controller

__all__ = [
    "FOPIDSpecs",
    "LoopEvaluation",
    "SampledLoopEvaluation",
    "SpecCheck",
    "TuningResult",
    "check_specs",
    "controller_response",
    "describe_gains",
    "evaluate_gains",
    "evaluate_sampled_loop",
    "format_checks",
    "format_evaluation",
    "gains_for_crossover",
    "loop_response",
    "reference_ise_s",
    "sampled_closed_loop",
    "sampled_loop_decay",
    "tune_fopid",
    "write_tuned_gains",
]


@dataclass(frozen=True)
class TuningResult:
    """Outcome of :func:`tune_fopid`: the best gains found and how they fare against every spec.

    Attributes
    ----------
    gains : FOPIDGains
    specs : FOPIDSpecs
    checks : tuple of SpecCheck
        Requested vs achieved for every spec (achieved values from :func:`evaluate_gains` and
        :func:`evaluate_sampled_loop`).
    evaluation : LoopEvaluation
    sampled : SampledLoopEvaluation
    feasible : bool
        True if every spec is met.
    reasons : tuple of str
        For every unmet spec, why (an analytic bound or the tuner's own search where one exists).
    mu_max : float
        Upper bound on μ used.
    max_phase_margin_deg : float
        Largest phase margin found compatible with (39), (41), (42) and the ISE target.
    optimizer_message : str
    """

    gains: FOPIDGains
    specs: FOPIDSpecs
    checks: tuple[SpecCheck, ...]
    evaluation: LoopEvaluation
    sampled: SampledLoopEvaluation
    feasible: bool
    reasons: tuple[str, ...]
    mu_max: float
    max_phase_margin_deg: float
    optimizer_message: str = field(default="")
    flat_phase_regulating_count: int = 0
    flat_phase_candidates: int = 0


def tune_fopid(
    specs: FOPIDSpecs = FOPIDSpecs(),
    mu_max: float = DEFAULT_MU_MAX,
    lam_bounds: tuple[float, float] = (0.5, 1.5),
    mu_min: float = 0.1,
    gain_floor: float = 1e-3,
    slope_weight_deg_per_rad_s: float = 0.1,
    n_starts: int = DEFAULT_STARTS,
    grid_points: int = 7,
    maxiter: int = 100,
    dt_s: float = 0.001,
    seed: int | None = None,
) -> TuningResult:
    """FOPID gains for C(s)/s² by constrained optimisation of eq. (38)-(42) and the ISE (Fig. 8).

    Variables are the orders and the loop's shape at ω_c, x = (λ, μ, pm, d∠L/dω(ω_c)); the
    gains follow from :func:`gains_for_crossover`, so (39) holds exactly. SLSQP (in place of
    Matlab's fmincon) then minimises the paper's cost (pm - pm_req)² (eq. 38), with the phase
    slope (40) as a penalty (slope / ``slope_weight``)², subject to

    * k_p, k_i, k_d ≥ ``gain_floor`` times their scale at ω_c (ω_c², ω_c^(2+λ), ω_c^(2-μ)),
    * |T| ≤ M_t on [ω_t, 1000 ω_t] (41) and |S| ≤ M_s on [ω_s/1000, ω_s] (42),
    * a single gain crossover (|L| > 1 on [ω_s, ω_c), < 1 on (ω_c, ω_t]),
    * the paper's ISE target: the sampled loop (the discrete controller at ``dt_s`` on the ZOH
      double integrator, :func:`sampled_closed_loop`) is stable and its ISE after a unit initial
      error is at most ``specs.ise_limit_s``.

    Why (40) is a penalty and not a constraint: on a grid over (λ, μ, pm) no flat-phase gain set
    with positive gains gives a stable sampled loop (the flat phase needs an integral term that
    dominates below ω_c, whose phase winds past -180°); the count is returned in the result and
    reported. SLSQP starts from the ``n_starts`` best points of a deterministic grid
    (``grid_points`` values per variable, the best point of each (λ, μ) cell), so the result is
    reproducible. With a ``seed``, each start is moved by a uniform random offset of up to half a
    grid step in every variable (from ``numpy.random.default_rng(seed)``; a moved start that
    violates a constraint stays on its grid point): the same seed gives the same result, and
    different seeds show how much the optimum depends on where SLSQP starts. ``None`` (default)
    starts on the grid points themselves.

    Returns
    -------
    TuningResult
        Never raises for infeasible specs: the best compromise is returned with ``feasible``
        False and ``reasons`` saying which spec fails and why.

    Raises
    ------
    ConfigError
        Bad bounds. TuningError: no grid point meets the hard constraints.
    """
    if int(n_starts) < 1:
        raise ConfigError(f"need at least one SLSQP start, got n_starts={n_starts}")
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
    ise_limit = specs.ise_limit_s
    pm_hi = min(179.0, 90.0 * mu_max + 10.0)
    bounds = [lam_bounds, (mu_min, mu_max), (5.0 / 100.0, pm_hi / 100.0), (-5.0, 5.0)]
    cache: dict[tuple, tuple] = {}

    def decode(x: np.ndarray):
        key = tuple(np.round(np.asarray(x, dtype=float), 12))
        if key in cache:
            return cache[key]
        lam, mu, pm, slope = float(x[0]), float(x[1]), 100.0 * float(x[2]), float(x[3])
        k = gains_for_crossover(lam, mu, pm, slope, w_c)
        if k is None:
            k = np.full(3, -1.0)
        positivity = k / gain_scale(lam, mu, w_c) - gain_floor
        if np.all(positivity >= 0.0):
            gains = FOPIDGains(float(k[0]), float(k[1]), float(k[2]), lam, mu)
            lt, ls = loop_response(gains, grid_t), loop_response(gains, grid_s)
            frequency = np.concatenate(
                [
                    specs.complementary_max_db - decibels(lt / (1.0 + lt)),
                    specs.sensitivity_max_db - decibels(1.0 / (1.0 + ls)),
                    decibels(loop_response(gains, grid_below)),
                    -decibels(loop_response(gains, grid_above)),
                ]
            )
            ise = ise_and_spectral_radius(gains, dt_s)[0] if frequency.min() > -1.0 else math.inf
        else:
            gains, frequency, ise = None, np.full(grid_t.size + grid_s.size + 80, -100.0), math.inf
        ise_margin = 1.0 - ise / ise_limit if math.isfinite(ise) else -10.0
        out = (gains, np.concatenate([positivity * 10.0, frequency, [ise_margin * 10.0]]), ise)
        cache[key] = out
        return out

    slope_weight = slope_weight_deg_per_rad_s if specs.flat_phase else math.inf

    def objective(x: np.ndarray) -> float:
        return ((100.0 * x[2] - specs.phase_margin_deg) / 10.0) ** 2 + (x[3] / slope_weight) ** 2

    def constraints(x: np.ndarray) -> np.ndarray:
        return decode(x)[1]

    # Deterministic global stage: a grid over the box, keep the feasible points.
    # The μ and pm axes also hold the grid of the μ ≤ 1 problem, so that widening mu_max only
    # adds candidates (the result can only improve).
    pm_lo = bounds[2][0]
    axes = [
        np.linspace(*lam_bounds, grid_points),
        np.unique(np.concatenate([np.linspace(mu_min, mu_max, grid_points), np.linspace(mu_min, min(mu_max, 1.0), grid_points)])),
        np.unique(np.concatenate([np.linspace(pm_lo, bounds[2][1], grid_points), np.linspace(pm_lo, min(bounds[2][1], 1.0), grid_points)])),
        np.array([0.0, 0.05, 0.1, 0.2, 0.5, 1.0]),
    ]
    candidates = []
    for lam in axes[0]:
        for mu in axes[1]:
            for pm in axes[2]:
                for slope in axes[3]:
                    x = np.array([lam, mu, pm, slope])
                    gains, cons, ise = decode(x)
                    if cons.min() >= 0.0:
                        candidates.append((objective(x), ise, x))
    # The evidence for treating (40) as a penalty: flat-phase gain sets on a finer grid.
    flat_candidates = flat_regulating = 0
    if specs.flat_phase:
        for lam in np.linspace(*lam_bounds, 21):
            for mu in np.linspace(mu_min, mu_max, 19):
                for pm in np.arange(5.0, pm_hi, 2.5):
                    k = gains_for_crossover(lam, mu, pm, 0.0, w_c)
                    # Gains above the tuner's floor only: a gain left by a cancellation at
                    # roundoff (k_p ~ 1e-13) is a pure derivative whose loop sits at |z| = 1.
                    if k is None or not np.all(k >= gain_floor * gain_scale(lam, mu, w_c)):
                        continue
                    flat_candidates += 1
                    flat = FOPIDGains(float(k[0]), float(k[1]), float(k[2]), lam, mu)
                    flat_regulating += int(math.isfinite(ise_and_spectral_radius(flat, dt_s)[0]))
    if not candidates:
        raise TuningError(
            "no grid point meets the crossover, |T|, |S| and ISE constraints together; "
            f"try a larger --ise-max-s (now {ise_limit:.4g} s) or wider bounds"
        )
    # Diverse starts: the best feasible point of each (λ, μ) cell first, so that SLSQP explores
    # different basins instead of polishing one (the cost alone ranks neighbours together).
    candidates.sort(key=lambda c: (c[0], c[1]))
    per_cell: dict[tuple[float, float], tuple] = {}
    for c in candidates:
        per_cell.setdefault((round(float(c[2][0]), 9), round(float(c[2][1]), 9)), c)
    starts = [c[2] for c in sorted(per_cell.values(), key=lambda c: (c[0], c[1]))[:n_starts]]
    if seed is not None:
        starts = _moved_starts(starts, seed, bounds, grid_points, constraints)
    best = None
    for x0 in starts:
        with np.errstate(all="ignore"):
            res = optimize.minimize(
                objective, x0, method="SLSQP", bounds=bounds,
                constraints=[{"type": "ineq", "fun": constraints}],
                options={"maxiter": maxiter, "ftol": 1e-9},
            )
        x = res.x if np.all(np.isfinite(res.x)) and constraints(res.x).min() >= -1e-6 else x0
        key = (objective(x), decode(x)[2])
        if best is None or key < best[0]:
            best = (key, x, res)
    assert best is not None  # there is at least one start: candidates is not empty, n_starts >= 1
    _, x_best, res = best
    gains = decode(x_best)[0]
    evaluation = evaluate_gains(gains, specs)
    sampled = evaluate_sampled_loop(gains, dt_s)
    checks = check_specs(evaluation, specs, sampled)
    pm_max = 100.0 * float(x_best[2])
    reasons = list(_reasons(checks, specs, pm_max, mu_max))
    by_eq = {c.equation: c for c in checks}
    if not by_eq["(38)"].met:
        active = [
            c.name + " " + c.equation
            for c in checks
            if (c.equation in ("(41)", "(42)") and c.achieved >= float(c.requested.split()[-1]) - 0.1)
            or (c.equation == "ISE" and c.achieved >= 0.995 * specs.ise_limit_s)
        ]
        if active:
            reasons.append("the phase margin is held down by the active constraints: " + ", ".join(active))
    if specs.flat_phase and not by_eq["(40)"].met:
        reasons.append(
            f"phase slope (40) = 0 is not compatible with a regulating sampled loop: of {flat_candidates} "
            f"flat-phase gain sets with gains above the floor on a 21 x 19 x 2.5-deg (lam, mu, pm) grid, "
            f"{flat_regulating} give a stable loop with finite ISE"
            + ("" if flat_regulating == 0 else " and none of those meets the other constraints")
            + f"; the slope is traded against the phase margin (weight {slope_weight_deg_per_rad_s:g} deg/(rad/s) ~ 10 deg)"
        )
    return TuningResult(
        gains=gains,
        specs=specs,
        checks=checks,
        evaluation=evaluation,
        sampled=sampled,
        feasible=all(c.met for c in checks),
        reasons=tuple(reasons),
        mu_max=mu_max,
        max_phase_margin_deg=pm_max,
        optimizer_message=str(res.message),
        flat_phase_regulating_count=flat_regulating,
        flat_phase_candidates=flat_candidates,
    )


def gain_scale(lam: float, mu: float, crossover_rad_s: float) -> np.ndarray:
    """(k_p, k_i, k_d)'s natural scales at the crossover: ω_c², ω_c^(2+λ), ω_c^(2-μ)."""
    w_c = crossover_rad_s
    return np.array([w_c**2, w_c ** (2.0 + lam), w_c ** (2.0 - mu)])


def _moved_starts(starts: list, seed: int, bounds: Sequence[tuple[float, float]], grid_points: int, constraints) -> list:
    """Each start moved by a seeded uniform offset of up to half a grid step per variable.

    The best grid points sit against the constraints, so a full offset often leaves the
    feasible set: it is halved until the moved start is feasible (at most 6 times; then the grid
    point itself is kept).
    """
    steps = np.array([(b[1] - b[0]) / (grid_points - 1) for b in bounds[:3]] + [0.05])
    lower, upper = np.array([b[0] for b in bounds]), np.array([b[1] for b in bounds])
    rng = np.random.default_rng(seed)
    moved = []
    for x0 in starts:
        offset = rng.uniform(-0.5, 0.5, x0.size) * steps
        for halving in range(7):
            x = np.clip(x0 + offset / 2.0**halving, lower, upper)
            if constraints(x).min() >= 0.0:
                break
        else:
            x = x0
        moved.append(x)
    return moved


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
                f"(needs mu > {specs.phase_margin_deg / 90.0:.3f}); the best the optimiser found is "
                f"{gains_pm_max:.1f} deg"
            )
        elif c.equation == "(38)":
            reasons.append(
                f"phase margin {specs.phase_margin_deg:g} deg not reached together with (39), (41), (42) "
                f"and the ISE target: "
                f"best compromise {c.achieved:.1f} deg"
            )
        elif c.equation == "(27)":
            reasons.append(
                f"{c.name}: {c.achieved:.4g}; the returned gains do not regulate the sampled double "
                "integrator: do not use them"
            )
        elif c.equation == "(40)":
            continue  # explained by tune_fopid, which knows its search
        elif c.equation == "ISE":
            reasons.append(
                f"ISE {c.achieved:.4g} s above the target {c.requested} s together with the other constraints"
            )
        else:
            reasons.append(
                f"{c.name} {c.equation}: requested {c.requested} {c.unit}, best found {c.achieved:.4g} {c.unit} "
                "(no start of the optimiser satisfied it together with the other constraints)"
            )
    return tuple(reasons)


def write_tuned_gains(path: str | Path, result: TuningResult, n_starts: int, seed: int | None = None) -> Path:
    """Write the tuned FOPID and the eq. (33) IOPID to a gains JSON file, with a note of how they were made.

    The IOPID is eq. (33) with ζ = 1, ω_n = 80 rad/s, β = 0.5 (k_d = 160.5), the paper's design.
    """
    specs = result.specs
    jitter = "" if seed is None else f", seed={seed}"
    note = (
        f"FOPID from deltasim.control.tuning.tune_fopid(mu_max={result.mu_max:g}, starts={n_starts}{jitter}) "
        f"(`deltasim tune --write`) for pm={specs.phase_margin_deg:g} deg, w_c={specs.crossover_rad_s:g} rad/s, "
        f"M_t={specs.complementary_max_db:g} dB for w >= {specs.omega_t_rad_s:g} rad/s, "
        f"M_s={specs.sensitivity_max_db:g} dB for w <= {specs.omega_s_rad_s:g} rad/s, "
        f"ISE <= {specs.ise_limit_s:.4g} s on the sampled loop; "
        + ("all specs met. " if result.feasible else "unmet: " + "; ".join(result.reasons) + ". ")
        + "IOPID from eq. (33) with zeta=1, omega_n=80 rad/s, beta=0.5 (kd=160.5)."
    )
    return save_gains_file(
        path,
        {Controller.FOPID.value: result.gains, Controller.IOPID.value: IOPIDGains.from_pole_placement(1.0, 80.0, 0.5)},
        note=note,
    )
