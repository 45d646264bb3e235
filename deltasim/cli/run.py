"""``deltasim run``: one tracking run, logged to MCAP, with the paper's indexes printed."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from deltasim.cli.common import (
    ExitCode,
    add_robot_argument,
    add_scenario_arguments,
    check_controller_args,
    model_default,
    output_folder,
    path_type,
    progress_bar,
    scenario_from_args,
    seed_type,
)
from deltasim.names import Condition, Controller, GainsPreset, ParametersPreset, TrajectoryName


def add_parser(sub) -> None:
    """Register ``deltasim run`` on the CLI's subparsers."""
    p = sub.add_parser("run", help="simulate one tracking run, log it to MCAP and print the paper's indexes")
    p.add_argument("--traj", default=TrajectoryName.T1.value, help=f"{TrajectoryName.listing()} or a trajectory JSON file (default %(default)s)")
    p.add_argument("--ctrl", default=Controller.FOPID.value, metavar="CTRL",
                   help=f"{Controller.listing(' or ')} (computed torque with that outer loop), or your controller: FILE.py:NAME or "
                        "package.module:NAME, NAME a class or function called with dt_s= and --ctrl-args (default %(default)s)")
    p.add_argument("--ctrl-args", metavar="JSON", default="{}", help="keyword arguments of a plug-in controller, a JSON object (default {})")
    p.add_argument("--gains", default=GainsPreset.PAPER.value,
                   help=f"a preset ({GainsPreset.listing()}; {GainsPreset.PAPER} is Table 4) or a gains JSON file (default %(default)s)")
    p.add_argument("--model", default=None,
                   help=f"CTC parameters: {ParametersPreset.AUTHORS} (their θ, the authors' robot only), {ParametersPreset.ROBOT} "
                        "(the robot's own physical model) or a file from `deltasim identify` "
                        f"(default {ParametersPreset.AUTHORS} on the authors' delta, {ParametersPreset.ROBOT} on another)")
    p.add_argument("--condition", default=None, metavar="C[+C...]",
                   help=f"test condition of Section 5 ({Condition.listing()}), or several joined with '+' (default {Condition.NOMINAL})")
    p.add_argument("--scenario", type=path_type, metavar="FILE.json", help="a scenario file (effects and their parameters; docs/scenarios.md), "
                   "combined with --condition if both are given")
    p.add_argument("--seed", type=seed_type, default=0, help="seed of the sensor-noise generator (default %(default)s)")
    p.add_argument("--out", type=path_type, default=Path("runs"), help="output folder (default %(default)s)")
    p.add_argument("--plot", action="store_true", help="also write Figs. 10-13 for the run as PNG")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_robot_argument(p)
    add_scenario_arguments(p)
    p.set_defaults(handler=handle)


def handle(args: argparse.Namespace) -> ExitCode:
    """Simulate, write the log and the metrics file, print the indexes (beside the paper's for T1-T3)."""
    from deltasim.control.plugins import ControllerSpec, parse_controller_args
    from deltasim.metrics import format_table, load_paper_results, paper_indexes
    from deltasim.plant import plant_for, route_mujoco_warnings_to_logging
    from deltasim.robot.folder import robot_folder
    from deltasim.runconfig import RunConfig
    from deltasim.runfiles import RunFiles
    from deltasim.simulate import simulate_into
    from deltasim.trajectory import resolve_trajectory

    route_mujoco_warnings_to_logging()
    ControllerSpec(args.ctrl).check()
    parse_controller_args(args.ctrl_args)
    check_controller_args([args.ctrl], args.ctrl_args)
    scenario = scenario_from_args(args, args.condition, args.scenario)  # checks the values before the plant uses one
    robot = robot_folder(args.robot)
    plant = plant_for(scenario, robot.geometry, robot.path)
    trajectory = resolve_trajectory(args.traj, plant.kinematics)  # named ones too: another robot's workspace differs
    config = RunConfig.on_robot(
        robot, trajectory=trajectory, controller=args.ctrl, gains_source=args.gains, parameters_source=model_default(args, robot),
        scenario=scenario, seed=args.seed, fopid_derivative=args.fopid_derivative, controller_args=args.ctrl_args,
    )
    settings = config.settings(plant)
    files = RunFiles(output_folder(args.out), config.run_name)
    progress = progress_bar(config.run_name, not args.quiet and sys.stderr.isatty())
    with files.lock():
        result = simulate_into(files, config, settings, plant=plant, progress=progress)
        log_path, metrics_path = files.log, files.metrics
        if args.plot:
            from deltasim.plots import plot_run

            figures = plot_run(result.series, args.out, config.run_name, title=config.run_name)
    compare = None
    if (TrajectoryName.has(str(args.traj).upper()) and Controller.has(args.ctrl) and Condition.has(scenario.condition)
            and config.robot_dir is None):
        # the paper has columns only for its robot, trajectories, controllers and four conditions
        compare = paper_indexes(load_paper_results(), scenario.condition, trajectory.name, args.ctrl)
    print(f"{config.run_name}: {trajectory.duration_s:.2f} s simulated in {result.wall_time_s:.2f} s "
          f"({trajectory.duration_s / result.wall_time_s:.0f}x real time)")
    print(format_table(result.indexes, compare=compare))
    print(f"log:     {log_path}")
    print(f"metrics: {metrics_path}")
    for joint, t in result.stops.items():
        print(f"note:    {joint} reached its mechanical stop at t = {t:.3f} s")
    if args.plot:
        for path in figures:
            print(f"figure:  {path}")
    return ExitCode.OK
