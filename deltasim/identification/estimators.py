"""Estimators of θ in τ = W θ: recursive least squares (eq. 16-19), batch and weighted least squares,
instrumental variables, and the parameters the data barely constrain."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from deltasim.errors import ConfigError, IdentificationError

POORLY_EXCITED_PERCENT = 10.0
"""A parameter whose relative standard deviation exceeds 10 % (and ten times the best-determined
parameter's) is reported as poorly excited: the data barely constrain it."""


@dataclass(frozen=True, eq=False)
class RLSResult:
    """Recursive least squares output: final estimate, covariance P and (optionally) the history."""

    theta: np.ndarray
    covariance: np.ndarray
    """P(N): the estimate's covariance is σ² P for measurement noise of variance σ² (λ = 1)."""
    history: np.ndarray | None
    forgetting: float
    initial_covariance: float


def recursive_least_squares(
    regressor: np.ndarray,
    measurement: np.ndarray,
    forgetting: float = 1.0,
    initial_covariance: float = 1e6,
    initial_estimate: np.ndarray | None = None,
    keep_history: bool = False,
) -> RLSResult:
    """RLS, eq. (17)-(19) read as in the module docstring: one update per sample (m rows at once).

    Parameters
    ----------
    regressor : (N, m, p) or (N, p)
        Per-sample regressor rows (Ψ(k)ᵀ); (N, p) is a single-output regression.
    measurement : (N, m) or (N,)
        y(k).
    forgetting : float in (0, 1], default 1.0
        λ: 1 weights all samples equally; λ < 1 forgets with time constant ≈ 1/(1 − λ) samples.
    initial_covariance : float > 0, default 1e6
        δ of P(0) = δ I (a diffuse prior: large against 1/σ_min(Y)²).
    initial_estimate : (p,), default zeros
    keep_history : bool
        Keep θ̂(k) for every k (N, p).
    """
    y_rows = np.asarray(regressor, float)
    z = np.asarray(measurement, float)
    if y_rows.ndim == 2:
        y_rows = y_rows[:, None, :]
        z = z[:, None]
    if y_rows.ndim != 3 or z.shape != y_rows.shape[:2]:
        raise ValueError(f"regressor (N, m, p) and measurement (N, m) do not match: {y_rows.shape} vs {z.shape}")
    if not (0.0 < forgetting <= 1.0):
        raise ConfigError(f"forgetting factor must be in (0, 1], got {forgetting!r}")
    if not (initial_covariance > 0 and math.isfinite(initial_covariance)):
        raise ConfigError(f"initial covariance must be a positive number, got {initial_covariance!r}")
    n, m, p = y_rows.shape
    theta = np.zeros(p) if initial_estimate is None else np.array(initial_estimate, float).reshape(p)
    cov = np.eye(p) * float(initial_covariance)
    eye_m = np.eye(m) * forgetting
    history = np.empty((n, p)) if keep_history else None
    inv_lambda = 1.0 / forgetting
    solve = np.linalg.solve
    for k in range(n):
        psi_t = y_rows[k]                      # m × p (Ψ(k)ᵀ)
        p_psi = cov @ psi_t.T                  # p × m
        gain = solve(eye_m + psi_t @ p_psi, p_psi.T).T   # K = PΨ (λI + ΨᵀPΨ)⁻¹ (S symmetric)
        theta = theta + gain @ (z[k] - psi_t @ theta)
        cov = (cov - gain @ p_psi.T) * inv_lambda
        cov = 0.5 * (cov + cov.T)              # keep P symmetric against round-off
        if history is not None:
            history[k] = theta
    return RLSResult(theta, cov, history, float(forgetting), float(initial_covariance))


@dataclass(frozen=True, eq=False)
class LeastSquaresResult:
    """A batch estimate: θ, the residual variance of the (weighted) rows and the estimate's covariance."""

    theta: np.ndarray
    residual_variance: float
    """σ̂² = ‖ρ‖² / (rows − p) of the weighted rows (≈ 1 when the weights are the residual deviations)."""
    covariance: np.ndarray
    """σ̂² (WᵀW)⁻¹ (IV: σ̂² (VᵀW)⁻¹ VᵀV (WᵀV)⁻¹), in the units of θ."""


def least_squares_rows(regressor: np.ndarray, measurement: np.ndarray, weights: np.ndarray | None):
    a = np.asarray(regressor, float).reshape(-1, np.shape(regressor)[-1])
    b = np.asarray(measurement, float).reshape(-1)
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"regressor rows {a.shape[0]} and measurements {b.shape[0]} do not match")
    if weights is None:
        return a, b
    w = np.asarray(weights, float).reshape(-1)
    return a * w[:, None], b * w


def batch_least_squares(regressor: np.ndarray, measurement: np.ndarray, weights: np.ndarray | None = None) -> LeastSquaresResult:
    """(Weighted) least squares over the stacked rows (numpy ``lstsq``, SVD-based).

    ``weights`` multiply each row (regressor and measurement): 1/σ_g for WLS (`group_weights`).
    """
    a, b = least_squares_rows(regressor, measurement, weights)
    theta, *_ = np.linalg.lstsq(a, b, rcond=None)
    dof = max(a.shape[0] - a.shape[1], 1)
    sigma2 = float(np.sum((a @ theta - b) ** 2) / dof)
    return LeastSquaresResult(theta, sigma2, sigma2 * np.linalg.pinv(a.T @ a))


def group_weights(regressor: np.ndarray, measurement: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """WLS weights: each row's 1/σ̂_g, σ̂_g² the residual variance of its group (a joint of a log).

    Gautier's weighting: σ̂_g² = ‖y_g − W_g θ̂_g‖² / (n_g − rank W_g) with θ̂_g the least-squares
    solution of the group's own equations (minimum norm where they do not fix every parameter),
    so that a quiet joint is not charged with the others' noise; every group's equations then
    have unit residual variance and a noisier joint or log counts for less.
    """
    a = np.asarray(regressor, float).reshape(-1, np.shape(regressor)[-1])
    b = np.asarray(measurement, float).reshape(-1)
    labels = np.asarray(groups).reshape(-1)
    weights = np.ones_like(b)
    for g in np.unique(labels):
        rows = labels == g
        theta, _, rank, _ = np.linalg.lstsq(a[rows], b[rows], rcond=None)
        dof = max(int(rows.sum()) - int(rank), 1)
        sigma = math.sqrt(float(np.sum((a[rows] @ theta - b[rows]) ** 2)) / dof)
        if sigma > 0:
            weights[rows] = 1.0 / sigma
    return weights


def instrumental_variables(regressor: np.ndarray, instruments: np.ndarray, measurement: np.ndarray,
                           weights: np.ndarray | None = None) -> LeastSquaresResult:
    """θ = (VᵀW)⁻¹ Vᵀ y over the (weighted) rows, V the instruments (same shape as W).

    Covariance σ̂² (VᵀW)⁻¹ VᵀV (WᵀV)⁻¹ with σ̂² the residual variance of y − Wθ.

    Raises
    ------
    IdentificationError
        If VᵀW is singular (instruments that do not excite the parameters).
    """
    a, b = least_squares_rows(regressor, measurement, weights)
    v, _ = least_squares_rows(instruments, measurement, weights)
    cross = v.T @ a
    try:
        theta = np.linalg.solve(cross, v.T @ b)
    except np.linalg.LinAlgError:
        raise IdentificationError("the IV instruments do not excite every parameter (VᵀW is singular)") from None
    dof = max(a.shape[0] - a.shape[1], 1)
    sigma2 = float(np.sum((a @ theta - b) ** 2) / dof)
    inv = np.linalg.inv(cross)
    return LeastSquaresResult(theta, sigma2, sigma2 * inv @ (v.T @ v) @ inv.T)


def newey_west_covariance(scores: np.ndarray, groups: np.ndarray, bread: np.ndarray, parameters: int) -> np.ndarray:
    """The estimate's covariance when its residuals are correlated in time: Newey & West's (1987)
    heteroskedasticity- and autocorrelation-consistent sandwich ``B S Bᵀ``.

    `scores` are the rows' s_t = x_t u_t (x the regressor row, or the instrument row for IV; u the
    residual), `bread` B = (XᵀW)⁻¹. S sums, within each group (a joint of a log, its rows in time
    order), the lag-l products Γ_l = Σ_t s_t s_(t−l)ᵀ with Bartlett weights 1 − l/(L+1) up to
    L = ⌊4 (n_g/100)^(2/9)⌋ (Newey & West 1994), times n/(n − p). The filtered, decimated residuals
    of a run are not white (model error is smooth, and the zero-phase filter correlates neighbouring
    samples): the white-noise formula σ̂²(WᵀW)⁻¹ then understates the uncertainty.
    """
    s = np.asarray(scores, float)
    labels = np.asarray(groups).reshape(-1)
    meat = np.zeros((s.shape[1], s.shape[1]))
    for g in np.unique(labels):
        rows = s[labels == g]
        n = rows.shape[0]
        meat += rows.T @ rows
        lags = int(4.0 * (n / 100.0) ** (2.0 / 9.0)) if n > 1 else 0
        for lag in range(1, min(lags, n - 1) + 1):
            gamma = rows[lag:].T @ rows[:-lag]
            meat += (1.0 - lag / (lags + 1.0)) * (gamma + gamma.T)
    n_rows = s.shape[0]
    meat *= n_rows / max(n_rows - parameters, 1)
    return bread @ meat @ bread.T


MIN_EQUATIONS_PER_PARAMETER = 10
"""Fewer equations per parameter than this and a residual variance says little about anything (its
own relative uncertainty is √(2/dof), and neighbouring decimated samples are not independent):
every parameter is then reported poorly excited."""


def poorly_excited(names: Sequence[str], relative_std_percent: np.ndarray, threshold_percent: float = POORLY_EXCITED_PERCENT,
                   equations: int | None = None) -> list[str]:
    """Names whose relative standard deviation exceeds `threshold_percent` and ten times the smallest
    one; every name when there are fewer than `MIN_EQUATIONS_PER_PARAMETER` `equations` per parameter."""
    rel = np.asarray(relative_std_percent, float)
    if equations is not None and equations < MIN_EQUATIONS_PER_PARAMETER * len(names):
        return list(names)
    best = float(np.min(rel)) if len(rel) else 0.0
    return [n for n, r in zip(names, rel) if r > threshold_percent and r > 10.0 * best]
