"""``deltasim excite``: design an identification trajectory (waypoints for the 6-1-6 planner)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from deltasim.cli.common import ExitCode, positive_int, seed_type

MAX_DURATION_S = 600.0
"""Longest design: the search costs about 0.2 s of CPU per second of trajectory at 250 candidates
(T1 lasts 18 s; a longer identification run can repeat a design)."""
MAX_CANDIDATES = 2000
"""Most candidate waypoints: every step of the search scores a segment to each of them."""


def _positive(unit: str, maximum: float | None = None, why: str = ""):
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number in {unit}, got {text[:40]!r}") from None
        if not (value > 0 and math.isfinite(value)):
            raise argparse.ArgumentTypeError(f"expected a positive number in {unit}, got {text[:40]}")
        if maximum is not None and value > maximum:
            raise argparse.ArgumentTypeError(f"{value:g} {unit} is more than {maximum:g} {unit}" + (f": {why}" if why else ""))
        return value

    return parse


def _candidates(text: str) -> int:
    value = positive_int(text)
    if value > MAX_CANDIDATES:
        raise argparse.ArgumentTypeError(f"{value} is more than {MAX_CANDIDATES} candidates (every step of the search scores a "
                                         "segment to each; 250 is plenty)")
    return value


def add_parser(sub) -> None:
    """Register ``deltasim excite`` on the CLI's subparsers."""
    p = sub.add_parser("excite", help="design an identification trajectory for the physical model (a trajectory file for `run --traj`)",
                       description="Choose waypoints for the 6-1-6 planner that minimise the condition number of the physical model's "
                                   "observation matrix (at most half of T1's), within the workspace and the limits you state.")
    p.add_argument("--out", type=Path, required=True, metavar="TRAJ.json", help="trajectory file to write (`deltasim run --traj TRAJ.json`)")
    p.add_argument("--duration", type=_positive("s", MAX_DURATION_S, "the search costs about 0.2 s of CPU per second of trajectory"),
                   default=20.0, metavar="S", help="about this long (default %(default)s s; T1 is 18.2 s)")
    p.add_argument("--seed", type=seed_type, default=0, help="seed of the candidate points (default %(default)s)")
    p.add_argument("--max-joint-speed-deg-s", type=_positive("deg/s"), default=180.0, metavar="DEG_S",
                   help="joint-speed limit (default %(default)s deg/s)")
    p.add_argument("--max-torque-nm", type=_positive("N·m"), default=10.0, metavar="NM",
                   help="motor-torque limit on the model's feed-forward torque along the plan (default %(default)s N·m)")
    p.add_argument("--margin-deg", type=float, default=5.0, metavar="DEG",
                   help="distance kept from the shoulder stops and the rod ball joints' cones (default %(default)s deg)")
    p.add_argument("--speed-mm-s", type=_positive("mm/s", 10000.0, "10 m/s, the fastest industrial deltas"), default=250.0, metavar="MM_S",
                   help="cruise speed, lowered if the joint-speed limit needs it (default %(default)s mm/s)")
    p.add_argument("--blend-s", type=_positive("s"), default=0.3, metavar="S", help="6-1-6 blend time (default %(default)s s)")
    p.add_argument("--candidates", type=_candidates, default=250, metavar="N", help="candidate waypoints drawn (default %(default)s)")
    p.add_argument("--model", default=None, metavar="PARAMS.json",
                   help="physical-model parameters for the torque check (default: the robot's own mass properties)")
    p.add_argument("--name", default="excite", help="the trajectory's name in logs (default %(default)s)")
    p.set_defaults(handler=handle)


def handle(args: argparse.Namespace) -> ExitCode:
    """Design, print what it achieves beside T1, write the trajectory file."""
    from deltasim.dynamics import load_parameters
    from deltasim.errors import ConfigError
    from deltasim.excitation import ExcitationLimits, design_excitation, write_trajectory
    from deltasim.outputs import check_destination, check_name
    from deltasim.plant import route_mujoco_warnings_to_logging

    route_mujoco_warnings_to_logging()  # the torque check compiles the robot: MuJoCo's text never goes to MUJOCO_LOG.TXT here
    check_name(args.name, "--name", ConfigError)  # it becomes part of the run's file names
    check_destination(args.out, what="the trajectory file")  # before the search: never a run's log, a link or a folder
    limits = ExcitationLimits(joint_speed_rad_s=math.radians(args.max_joint_speed_deg_s), torque_nm=args.max_torque_nm, margin_deg=args.margin_deg)
    parameters = load_parameters(args.model) if args.model else None
    design = design_excitation(duration_s=args.duration, seed=args.seed, limits=limits, speed_m_s=args.speed_mm_s * 1e-3, blend_s=args.blend_s,
                               parameters=parameters, candidates=args.candidates, name=args.name)
    spec = design.trajectory
    print(f"{spec.name}: {len(spec.waypoints_m)} waypoints, {spec.duration_s:.2f} s at {spec.speed_m_s * 1e3:.0f} mm/s, blends {spec.blend_s:g} s "
          f"(seed {design.seed}, {design.candidates} candidate points)")
    print(f"condition number of the physical model's observation matrix: {design.condition_number:.3g} "
          f"(T1: {design.reference_condition_number:.3g}; ratio {design.condition_number / design.reference_condition_number:.2f}, at most 0.5 asked)")
    print(f"peak joint speed {math.degrees(design.peak_joint_speed_rad_s):.0f} deg/s (limit {args.max_joint_speed_deg_s:g}), "
          f"peak feed-forward torque {design.peak_torque_nm:.2f} N·m (limit {args.max_torque_nm:g}), margin {args.margin_deg:g} deg")
    print(f"trajectory: {write_trajectory(spec, args.out)}   (deltasim run --traj {args.out})")
    return ExitCode.OK
