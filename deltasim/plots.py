"""Figures of one run, as in the paper's Figs. 10-13: 3D tracking, spatial error, joint error, torque.

Every function takes the run's per-step record (`simulate.RunResult.series`, or `RunLog.record`
read back from a log; `deltasim.record.StepRecord`) and writes PNG files.

References
----------
Angel & Viola (2018), Figs. 10-16.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from deltasim.outputs import inside, output_folder, save_figure
from deltasim.record import StepRecord

FIGURES = ("tracking", "spatial_error", "joint_error", "torque", "plant")


def plot_run(series: StepRecord, out_dir: str | Path, stem: str, title: str = "") -> list[Path]:
    """Write `<stem>_{tracking,spatial_error,joint_error,torque}.png` (Figs. 10-13) into `out_dir`, and
    `<stem>_plant.png` (loop forces and motor power) when the record holds them."""
    out = output_folder(out_dir, "figure folder")
    t = series.time_s
    ref_p, p = series["reference_position_mm"], series["platform_position_mm"]
    paths = []

    fig = plt.figure(figsize=(6.4, 5.2))
    ax = fig.add_subplot(projection="3d")
    ax.computed_zorder = False  # draw in zorder, not by depth: the dashed reference stays on top of the path
    ax.plot(p[:, 0], p[:, 1], p[:, 2], "C0", lw=1.6, alpha=0.8, zorder=2, label="platform (MuJoCo)")
    ax.plot(ref_p[:, 0], ref_p[:, 1], ref_p[:, 2], "k--", lw=1.0, zorder=3, label="reference")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_zlabel("z [mm] (along gravity)")
    ax.invert_zaxis()
    ax.legend(loc="upper left")
    ax.set_title(f"{title} tracking (cf. Fig. 10)")
    paths.append(_save(fig, inside(out, f"{stem}_tracking.png")))

    fig = _three_panels(t, ref_p - p, [f"e_{name} [mm]" for name in "xyz"], f"{title} spatial error (cf. Fig. 11)")
    paths.append(_save(fig, inside(out, f"{stem}_spatial_error.png")))

    err = np.degrees(series["reference_alpha_rad"] - series["alpha_rad"])
    fig = _three_panels(t, err, [f"e_α{i + 1} [deg]" for i in range(3)], f"{title} joint error (cf. Fig. 12)")
    paths.append(_save(fig, inside(out, f"{stem}_joint_error.png")))

    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(7, 6))
    for i in range(3):
        axes[i].plot(t, series["torque_nm"][:, i], lw=0.8, label="motor")
        if np.any(series["disturbance_nm"][:, i]):
            axes[i].plot(t, series["disturbance_nm"][:, i], lw=0.6, alpha=0.7, label="disturbance")
            axes[i].legend(loc="upper right", fontsize=7)
        axes[i].set_ylabel(f"τ{i + 1} [N·m]")
        axes[i].grid(alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title(f"{title} joint torque, positive lifting (cf. Fig. 13)")
    paths.append(_save(fig, inside(out, f"{stem}_torque.png")))

    forces, power = series["loop_force_n"], series["motor_power_w"]
    if np.any(np.isfinite(forces)) or np.any(np.isfinite(power)):  # logs from before these were recorded have NaN
        fig, axes = plt.subplots(2, 1, sharex=True, figsize=(7, 5.5))
        for i, name in enumerate(("1a", "1b", "2a", "2b", "3a", "3b")):
            axes[0].plot(t, forces[:, i], lw=0.7, label=f"rod {name}")
        axes[0].set_ylabel("loop force [N]")
        axes[0].legend(loc="upper right", fontsize=7, ncol=3)
        for i in range(3):
            axes[1].plot(t, power[:, i], lw=0.7, label=f"motor {i + 1}")
        axes[1].set_ylabel("motor power [W]")
        axes[1].legend(loc="upper right", fontsize=7)
        for ax in axes:
            ax.grid(alpha=0.3)
        axes[-1].set_xlabel("t [s]")
        axes[0].set_title(f"{title} constraint forces closing the loops, and motor power")
        paths.append(_save(fig, inside(out, f"{stem}_plant.png")))
    return paths


def _three_panels(t, values, ylabels, title):
    """One panel per column of `values` (N, 3) against time."""
    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(7, 6))
    for i in range(3):
        axes[i].plot(t, values[:, i], lw=0.8)
        axes[i].set_ylabel(ylabels[i])
        axes[i].grid(alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title(title)
    return fig


def _save(fig, path: Path) -> Path:
    try:
        fig.tight_layout()
        save_figure(fig, path, dpi=110)
    finally:
        plt.close(fig)
    return path


def plot_torques(t_s: np.ndarray, torque_nm: np.ndarray, physical_torque_nm: np.ndarray, speed_rad_s: np.ndarray,
                 power_w: np.ndarray, path: str | Path, title: str = "") -> Path:
    """Motor sizing (`deltasim torques`): per joint the torque (MuJoCo and the analytic model), the speed and the power."""
    fig, axes = plt.subplots(3, 3, sharex=True, figsize=(11, 6.5))
    for i in range(3):
        axes[0, i].plot(t_s, torque_nm[:, i], lw=0.9, label="MuJoCo (closed chains)")
        axes[0, i].plot(t_s, physical_torque_nm[:, i], "k--", lw=0.7, label="physical model (eq. 14-15)")
        axes[0, i].set_title(f"joint {i + 1}")
        axes[1, i].plot(t_s, speed_rad_s[:, i], "C2", lw=0.9)
        axes[2, i].plot(t_s, power_w[:, i], "C3", lw=0.9)
        axes[2, i].set_xlabel("t [s]")
        for ax in axes[:, i]:
            ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("shoulder torque [N·m]\n(positive lifting)")
    axes[1, 0].set_ylabel("shoulder speed [rad/s]")
    axes[2, 0].set_ylabel("power [W]")
    axes[0, 0].legend(loc="best", fontsize=7)
    fig.suptitle(f"{title}: torques to follow the motion exactly (inverse dynamics)")
    return _save(fig, Path(path))
