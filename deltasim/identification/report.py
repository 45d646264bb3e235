"""An identification's report: the estimates beside the authors' θ and the paper's Table 2, the
NRMSE beside Table 3, the predicted and logged torques as a figure."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deltasim.dynamics import (
    FRICTION_PARAMETER_NAME,
    load_authors_theta,
)
from deltasim.errors import DeltaSimError
from deltasim.geometry import PAPER_GEOMETRY
from deltasim.identification.estimators import MIN_EQUATIONS_PER_PARAMETER, POORLY_EXCITED_PERCENT
from deltasim.identification.procedure import IdentificationResult
from deltasim.names import DynamicModel
from deltasim.outputs import save_figure

PAPER_TABLE2 = (0.070, 0.023, 1e-5, 0.006, 0.253, 1.12, 8e-3, 6e-3, 0.006, 1.0, 8e-3, 6e-3, 0.006, 1.0)
"""Table 2 of the paper, θ1..θ14 as printed (magnitudes; signs and θ2 differ from the authors'
own vector, see ``deltasim/data/reference/README.md``)."""


PAPER_TABLE3 = {"T1": (0.879, 0.884, 0.883), "T2": (0.800, 0.881, 0.866)}
"""Table 3: NRMSE of the torque per joint, identification (T1) and validation (T2)."""


def format_estimates(result: IdentificationResult) -> str:
    """The estimates with their relative deviations beside their reference: the model's truth
    (physical, on the shipped robot: its mass properties) or the authors' θ and Table 2 (paper)."""
    names, values, std = result.parameters.names, result.parameters.values, result.standard_deviation
    rel = result.relative_standard_deviation_percent
    lines = []
    if result.model == DynamicModel.PHYSICAL:
        truth = _true_parameters(result)
        lines.append(f"{'parameter':<28} {'estimate':>12} {'± 1σ':>10} {'σ/|θ|':>8} {'true (meshes)':>14} {'error':>8}")
        for n, v, s, r in zip(names, values, std, rel):
            t = truth.get(n)
            if t is None:
                lines.append(f"{n:<28} {v:12.6g} {s:10.2g} {r:7.3g}% {'—':>14} {'—':>8}")
                continue
            err = f"{(v / t - 1) * 100:+7.2f}%" if t else f"{v - t:+.2e}"
            lines.append(f"{n:<28} {v:12.6g} {s:10.2g} {r:7.3g}% {t:14.6g} {err:>8}")
    else:
        authors = load_authors_theta().values
        lines.append(f"{'parameter':<10} {'estimate':>12} {'± 1σ':>10} {'σ/|θ|':>8} {'authors θ':>12} {'Table 2':>10}")
        for n, v, s, r, a, t2 in zip(names, values, std, rel, authors, PAPER_TABLE2):
            lines.append(f"{n:<10} {v:12.5g} {s:10.2g} {r:7.3g}% {a:12.5g} {t2:10.3g}")
    weak = result.poorly_excited
    p = len(names)
    if result.equations < MIN_EQUATIONS_PER_PARAMETER * p:
        lines.append(f"poorly excited: all: {result.equations} equations for {p} parameters (at least "
                     f"{MIN_EQUATIONS_PER_PARAMETER * p} needed for a σ to mean anything); use a longer log or several")
    elif weak:
        lines.append(f"poorly excited (σ/|θ| > {POORLY_EXCITED_PERCENT:g} % and 10x the best): " + ", ".join(
            f"{n} ({r:.3g} %)" for n, r in zip(names, rel) if n in weak))
    else:
        lines.append(f"poorly excited: none (every σ/|θ| within {POORLY_EXCITED_PERCENT:g} % or 10x the best, {np.nanmin(rel):.2g} %)")
    return "\n".join(lines)


def _true_parameters(result: IdentificationResult) -> dict[str, float]:
    """The physical parameters of the logs' robot from its MJCF's mass properties (the shipped
    delta, or the robot folder the logs name); empty if that folder cannot be read."""
    from deltasim.plant import DeltaPlant
    from deltasim.robot.folder import robot_folder

    if result.robot_dir is None and result.geometry != PAPER_GEOMETRY:
        return {}
    try:
        folder = robot_folder(result.robot_dir)
        truth_set = DeltaPlant(folder.geometry, model_dir=folder.path).physical_parameters()
    except DeltaSimError:
        return {}
    truth = dict(zip(truth_set.names, map(float, truth_set.values)))
    truth[FRICTION_PARAMETER_NAME] = folder.geometry.joint_damping_nms
    return truth


def format_nrmse(result: IdentificationResult) -> str:
    """NRMSE per joint and log (filtered torque), beside the paper's Table 3 for T1 and T2."""
    lines = [f"{'NRMSE (eq. 22)':<16} {'traj':<14} {'alpha1':>8} {'alpha2':>8} {'alpha3':>8}   paper Table 3 (same trajectory)"]
    for label, fits in (("identification", result.identification), ("validation", result.validation)):
        for f in fits:
            # Table 3 has T1 and T2 only; other trajectories have no paper value to set beside.
            paper = PAPER_TABLE3.get(f.trajectory or "")
            beside = f"{paper[0]:.3f} {paper[1]:.3f} {paper[2]:.3f}" if paper else "—"
            vals = f.nrmse
            lines.append(f"{label:<16} {f.trajectory or '?':<14} {vals[0]:8.4f} {vals[1]:8.4f} {vals[2]:8.4f}   {beside}")
    return "\n".join(lines)


def plot_predictions(result: IdentificationResult, path: str | Path) -> Path:
    """Logged (raw and filtered) against predicted torque per joint (PNG), one column per log."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fits = [("identification", f) for f in result.identification] + [("validation", f) for f in result.validation]
    fig, axes = plt.subplots(3, len(fits), figsize=(6.5 * len(fits), 7.5), sharex="col", squeeze=False)
    for c, (key, f) in enumerate(fits):
        score = f.nrmse
        for j in range(3):
            ax = axes[j, c]
            ax.plot(f.raw_time_s, f.raw_torque_nm[:, j], lw=0.4, color="0.75", label="logged (raw)")
            ax.plot(f.time_s, f.measured_nm[:, j], lw=1.2, label=f"logged, filtered ({result.filter.cutoff_hz:.3g} Hz)")
            ax.plot(f.time_s, f.predicted_nm[:, j], lw=0.9, ls="--", label=f"{result.model} model")
            ax.set_ylabel(f"τ{j + 1} [N·m]")
            ax.set_title(f"{key} {f.trajectory or Path(f.source).name}: joint {j + 1}, NRMSE {score[j]:.3f}", fontsize=9)
            ax.grid(alpha=0.3)
            low, high = np.min(f.measured_nm[:, j]), np.max(f.measured_nm[:, j])
            pad = 0.5 * (high - low) + 0.1
            ax.set_ylim(low - pad, high + pad)  # the raw torque of a noisy log would swamp the scale
        axes[-1, c].set_xlabel("t [s]")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    try:
        save_figure(fig, path, dpi=110)
    finally:
        plt.close(fig)
    return path
