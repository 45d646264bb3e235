"""Write the example of docs/migrating-from-adams.md: a sampled motion and an ADAMS-like results table.

examples/adams/ holds what someone leaving ADAMS brings, constructed here (deltasim has no ADAMS file):

- ``delta_description.json`` (written by hand): the point-mass delta of an ADAMS model as a description;
- ``motion.csv``: 251 samples of the three joint angles on an uneven time grid, as an ADAMS MOTION
  spline or a planner exports them: three straight pick-and-place moves of the platform, each with
  a bang-bang acceleration (the acceleration jumps at both ends and in the middle of every move),
  0.1 s holds between them;
- ``adams_torques.tab``: the torques the motors need along that motion, every 0.4 ms, as an ADAMS
  spreadsheet export would hold them: whitespace columns under a header, time in s, torques in
  N·mm with ADAMS' sign (positive lowering the arm: the opposite of deltasim's). They are computed
  in closed form from the description's point masses (Lagrange's equations of the point-mass delta
  with the loops as constraints, written out below: the lumped model is exact for it), along the
  motion as deltasim interpolates it: the reference the comparison in the document is checked against.

Usage: python scripts/make_adams_example.py [--out examples/adams]
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np

from deltasim.kinematics import DeltaKinematics
from deltasim.motion import resolve_motion
from deltasim.robot import load_description
from deltasim.trajectory import joint_reference

ROOT = Path(__file__).resolve().parent.parent
WAYPOINTS_MM = ((0.0, 0.0, 389.0), (120.0, -60.0, 460.0), (-100.0, 80.0, 430.0), (0.0, 0.0, 389.0))
MOVE_S = 0.5
HOLD_S = 0.1
SAMPLES = 251
TABLE_PERIOD_S = 0.0004
SEED = 22


def platform_path(t_s: np.ndarray) -> np.ndarray:
    """Platform position (m) at times t: hold, then each move with constant acceleration for half its time and
    constant deceleration for the other half (velocity a triangle), holds between."""
    w = np.array(WAYPOINTS_MM) * 1e-3
    p = np.repeat(w[:1], len(t_s), axis=0)
    start = HOLD_S
    for a, b in itertools.pairwise(w):
        s = np.clip((t_s - start) / MOVE_S, 0.0, 1.0)
        fraction = np.where(s < 0.5, 2 * s * s, 1 - 2 * (1 - s) ** 2)  # bang-bang: s'' = ±4 / MOVE_S²
        moving = t_s >= start
        p[moving] = a + fraction[moving, None] * (b - a)
        start += MOVE_S + HOLD_S
    return p


def closed_form_torques_nm(description: dict, reference) -> np.ndarray:
    """Lagrange's equations of the point-mass delta, the loops |p − C_i|² = L_b² as constraints (multipliers λ):
    m_p (p̈ − g ẑ) = Σ 2 λ_i (p − C_i),   τ_i = −I α̈_i + g k cos α_i − 2 λ_i (p − C_i)·C_i',
    I = Σ m r² and k = Σ m r of the arm's point masses, m_p the platform's (deltasim's torque: positive lifting)."""
    geometry, links = description["geometry"], description["links"]
    la = geometry["arm_length_m"]
    dr = geometry["base_radius_m"] - geometry["platform_radius_m"]
    g = geometry["gravity_m_s2"]
    arm = [(p["mass_kg"], p["position_m"][0] if "position_m" in p else la) for p in links["arm"]["point_masses"]]
    inertia, moment = sum(m * r * r for m, r in arm), sum(m * r for m, r in arm)
    platform_kg = 6 * links["platform"]["point_masses"][0]["mass_kg"]
    phi = np.radians([0.0, 120.0, 240.0])
    radial = np.stack([np.cos(phi), np.sin(phi), np.zeros(3)], axis=-1)
    down = np.array([0.0, 0.0, 1.0])
    alpha = reference.alpha_rad
    centre = (dr + la * np.cos(alpha))[..., None] * radial + (la * np.sin(alpha))[..., None] * down
    centre_dalpha = (-la * np.sin(alpha))[..., None] * radial + (la * np.cos(alpha))[..., None] * down
    rod = reference.position_m[:, None, :] - centre
    lam = np.linalg.solve(2 * np.swapaxes(rod, 1, 2), (platform_kg * (reference.acceleration_m_s2 - g * down))[..., None])[..., 0]
    return -inertia * reference.alpha_ddot_rad_s2 + g * moment * np.cos(alpha) - 2 * lam * np.sum(rod * centre_dalpha, axis=-1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=ROOT / "examples" / "adams")
    args = parser.parse_args()
    source = ROOT / "examples" / "adams" / "delta_description.json"
    description = json.loads(source.read_text())
    kinematics = DeltaKinematics(load_description(source).geometry)
    duration = 2 * HOLD_S + len(WAYPOINTS_MM[1:]) * MOVE_S + (len(WAYPOINTS_MM) - 2) * HOLD_S
    rng = np.random.default_rng(SEED)
    grid = np.linspace(0.0, duration, SAMPLES)
    t = np.concatenate([[0.0], grid[1:-1] + rng.uniform(-0.35, 0.35, SAMPLES - 2) * (grid[1] - grid[0]), [duration]])  # uneven
    alpha_deg = np.degrees(kinematics.inverse(platform_path(t)))
    rows = "\n".join(f"{ti:.6f},{a[0]:.8f},{a[1]:.8f},{a[2]:.8f}" for ti, a in zip(t, alpha_deg))
    motion = args.out / "motion.csv"
    motion.write_text("# Three pick-and-place moves of the point-mass delta, bang-bang accelerations, joint angles in deg (alpha positive down).\n"
                      "# Written by scripts/make_adams_example.py.\nt_s,alpha1_deg,alpha2_deg,alpha3_deg\n" + rows + "\n")
    reference = joint_reference(resolve_motion(motion, kinematics), kinematics, dt_s=TABLE_PERIOD_S)
    torque_nmm = -1e3 * closed_form_torques_nm(description, reference)  # ADAMS' sign, N·mm
    lines = [f" {ti:.6E}  {a:.8E}  {b:.8E}  {c:.8E}" for ti, (a, b, c) in zip(reference.t_s, torque_nmm)]
    (args.out / "adams_torques.tab").write_text(
        "! Constructed by scripts/make_adams_example.py in the form of an ADAMS spreadsheet export: the point-mass closed form,\n"
        "! not an ADAMS run. Torques in N*mm, positive lowering the arm.\n"
        " Time  .adams_delta.MOTOR_1.Torque  .adams_delta.MOTOR_2.Torque  .adams_delta.MOTOR_3.Torque\n" + "\n".join(lines) + "\n")
    print(f"wrote {motion} ({SAMPLES} samples over {duration:.2f} s) and {args.out / 'adams_torques.tab'} ({len(lines)} rows)")


if __name__ == "__main__":
    main()
