"""``deltasim torques``: motor sizing by inverse dynamics, the torques that follow a motion exactly.

MuJoCo's closed-chain inverse dynamics of the plant (``deltasim.inverse_dynamics``) along the
motion sampled every ``--dt-ms``, and beside it the analytic physical model's (eq. 14-15); per
joint the peak and RMS torque, peak speed and peak power at the shoulder and at the motor
(through the robot's gear ratio). Writes ``<motion>_torques[...].csv``, ``.json`` and ``.png``
into ``--out`` (docs/torques.md).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from deltasim.cli.common import ExitCode, add_robot_argument, output_folder, path_type
from deltasim.names import TrajectoryName


def add_parser(sub) -> None:
    """Register ``deltasim torques`` on the CLI's subparsers."""
    p = sub.add_parser("torques", help="motor sizing: the shoulder torques that follow a motion exactly (inverse dynamics), CSV, JSON, figure",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--traj", required=True, metavar="TRAJ",
                   help=f"{TrajectoryName.listing()}, a waypoint JSON file or a sampled trajectory FILE.csv|.json|.npz (docs/trajectories.md)")
    p.add_argument("--payload-kg", type=float, default=0.0, metavar="KG", help="payload fixed under the platform, kg (default 0 kg)")
    p.add_argument("--dt-ms", type=float, default=1.0, metavar="MS", help="sample period of the results (default %(default)s ms, the loop's)")
    p.add_argument("--exact", action="store_true",
                   help="MuJoCo at every sample (default: at knots every 20 mm of travel, splined: within 1e-4 of it)")
    p.add_argument("--allow-stops", action="store_true", help="accept a motion whose path reaches a mechanical stop (refused otherwise)")
    p.add_argument("--no-figure", action="store_true", help="write the CSV and the JSON summary only")
    p.add_argument("--out", type=path_type, default=Path("runs"), help="output folder (default %(default)s)")
    add_robot_argument(p, "the robot")
    p.set_defaults(handler=handle)


def handle(args: argparse.Namespace) -> ExitCode:
    """Compute, write the three files, print the per-joint summary."""
    import math

    from deltasim.effects import Payload
    from deltasim.errors import ConfigError
    from deltasim.inverse_dynamics import KNOT_SPACING_M, motor_torques, write_torques
    from deltasim.motion import resolve_motion
    from deltasim.outputs import check_destination, check_name, inside
    from deltasim.plant import DeltaPlant, route_mujoco_warnings_to_logging
    from deltasim.robot.folder import is_authors_robot, robot_folder
    from deltasim.sampled import MAX_SAMPLES
    from deltasim.trajectory import joint_reference

    route_mujoco_warnings_to_logging()
    Payload(mass_kg=args.payload_kg)  # its range, in a run's words
    if not (math.isfinite(args.dt_ms) and 0.01 <= args.dt_ms <= 1000):
        raise ConfigError(f"--dt-ms must be a period from 0.01 to 1000 ms, got {args.dt_ms}")
    robot = robot_folder(args.robot)
    plant = DeltaPlant(robot.geometry, model_dir=robot.path, payload_kg=args.payload_kg)
    motion = resolve_motion(args.traj, plant.kinematics, allow_stops=args.allow_stops)
    samples = int(motion.duration_s / (args.dt_ms * 1e-3)) + 1
    if samples > MAX_SAMPLES:
        raise ConfigError(f"{motion.name}: {motion.duration_s:.6g} s at --dt-ms {args.dt_ms:g} is {samples} samples; at most {MAX_SAMPLES} "
                          "(about 1 kB of memory each): a longer --dt-ms")
    shipped = is_authors_robot(robot)
    stem = f"{motion.name}_torques" + (f"_payload{args.payload_kg:g}kg" if args.payload_kg else "") + ("" if shipped else f"_robot-{robot.name}")
    check_name(stem, "output name", ConfigError)
    folder = output_folder(args.out)
    for suffix in (".csv", ".json") + (() if args.no_figure else (".png",)):  # before the work, not after it
        check_destination(inside(folder, stem + suffix))
    started = time.perf_counter()
    reference = joint_reference(motion, plant.kinematics, dt_s=args.dt_ms * 1e-3)
    result = motor_torques(plant, reference, 0.0 if args.exact else KNOT_SPACING_M)
    elapsed = time.perf_counter() - started
    identity = {"robot": {"name": robot.name, "hash": robot.hash, "path": None if shipped else str(robot.path)},
                "trajectory": motion.to_dict(), "sample_period_s": args.dt_ms * 1e-3,
                "method": "MuJoCo at every sample" if args.exact else f"MuJoCo at knots every {KNOT_SPACING_M * 1e3:g} mm of travel, splined"}
    paths = write_torques(result, folder, stem, identity, figure=not args.no_figure)
    summary = result.summary()
    print(f"{stem}: {result.t_s[-1]:.3f} s of motion, {len(result.t_s)} samples, computed in {elapsed:.2f} s (the motion sampled, "
          f"MuJoCo's inverse dynamics and the analytic model's); gear ratio N = {result.gear_ratio:g}")
    print(f"{'joint':<7}{'peak τ':>10}{'RMS τ':>10}{'at t':>9}{'peak speed':>12}{'peak power':>12}{'motor peak τ':>14}{'motor RMS τ':>13}"
          f"{'motor speed':>13}{'model RMS Δ':>13}")
    print(f"{'':<7}{'N·m':>10}{'N·m':>10}{'s':>9}{'rad/s':>12}{'W':>12}{'N·m':>14}{'N·m':>13}{'rpm':>13}{'%':>13}")
    for i in range(3):
        joint = summary["joints"][f"joint{i + 1}"]
        s, m, pm = joint["shoulder"], joint["motor"], joint["physical_model"]
        print(f"{i + 1:<7}{s['peak_torque_nm']:>10.4g}{s['rms_torque_nm']:>10.4g}{s['peak_torque_time_s']:>9.3f}{s['peak_speed_rad_s']:>12.4g}"
              f"{s['peak_power_w']:>12.4g}{m['peak_torque_nm']:>14.4g}{m['rms_torque_nm']:>13.4g}{m['peak_speed_rpm']:>13.4g}"
              f"{100 * pm['rms_difference_relative']:>13.3g}")
    for kind, path in paths.items():
        print(f"{kind + ':':<8} {path}")
    return ExitCode.OK
