"""``deltasim run``: one tracking run, logged to MCAP, with the paper's indexes printed."""

from __future__ import annotations

import argparse
import sys
from contextlib import contextmanager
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
    p.add_argument("--traj", default=TrajectoryName.T1.value, help=f"{TrajectoryName.listing()}, a waypoint JSON file, or a sampled trajectory FILE.csv|.json|.npz "
                        "(a time series of joint angles or platform positions: docs/trajectories.md) (default %(default)s)")
    p.add_argument("--allow-stops", action="store_true", help="run a motion whose path reaches a mechanical stop (refused otherwise)")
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
    watch = p.add_argument_group("watching it run (docs/live.md)")
    watch.add_argument("--live", nargs="?", const="", default=None, metavar="HOST:PORT",
                       help="stream the log's channels to Foxglove over its WebSocket protocol while the run goes "
                            "(default address 127.0.0.1:8765; needs the live extra)")
    watch.add_argument("--realtime", action="store_true", help="pace the run to the wall clock (one simulated second per second)")
    watch.add_argument("--view", action=_ViewAction, help="show the run in MuJoCo's viewer as it goes (needs a display)")
    add_robot_argument(p)
    add_scenario_arguments(p)
    p.set_defaults(handler=handle, renders=False)


def handle(args: argparse.Namespace) -> ExitCode:
    """Simulate, write the log and the metrics file, print the indexes (beside the paper's for T1-T3)."""
    from deltasim.control.plugins import ControllerSpec, parse_controller_args
    from deltasim.metrics import format_table, load_paper_results, paper_indexes
    from deltasim.motion import resolve_motion
    from deltasim.plant import plant_for, route_mujoco_warnings_to_logging
    from deltasim.robot.folder import robot_folder
    from deltasim.runconfig import RunConfig
    from deltasim.runfiles import RunFiles
    from deltasim.simulate import simulate_into

    route_mujoco_warnings_to_logging()
    live = _live_stream(args.live, args.realtime)
    if args.view:
        from deltasim.viewer import require_display

        require_display("run without --view, or watch it in Foxglove with --live")
    ControllerSpec(args.ctrl).check()
    parse_controller_args(args.ctrl_args)
    check_controller_args([args.ctrl], args.ctrl_args)
    scenario = scenario_from_args(args, args.condition, args.scenario)  # checks the values before the plant uses one
    robot = robot_folder(args.robot)
    plant = plant_for(scenario, robot.geometry, robot.path)
    trajectory = resolve_motion(args.traj, plant.kinematics, allow_stops=args.allow_stops)  # named ones too: another robot's workspace differs
    config = RunConfig.on_robot(
        robot, trajectory=trajectory, controller=args.ctrl, gains_source=args.gains, parameters_source=model_default(args, robot),
        scenario=scenario, seed=args.seed, fopid_derivative=args.fopid_derivative, controller_args=args.ctrl_args,
    )
    settings = config.settings(plant)
    files = RunFiles(output_folder(args.out), config.run_name)
    progress = progress_bar(config.run_name, not args.quiet and sys.stderr.isatty())
    with files.lock(), _watchers(args, plant, trajectory.duration_s, progress) as progress:
        if live is not None:
            live.check_available()  # then the warning, if any: an address that fails is one line
            if not live.address.is_loopback:
                print(f"deltasim: warning: --live {live.address.host}: the live server accepts connections from other machines "
                      "(the Foxglove WebSocket protocol has no authentication)", file=sys.stderr)
            print(f"deltasim: live: {live.url} (in Foxglove: Open connection -> Foxglove WebSocket)", file=sys.stderr, flush=True)
        result = simulate_into(files, config, settings, plant=plant, progress=progress, live=live)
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
    if args.plot:
        for path in figures:
            print(f"figure:  {path}")
    if result.stop_details:
        from deltasim.simulate import describe_stops

        sys.stdout.flush()
        print(f"deltasim: warning: {config.run_name} rode a mechanical stop: {describe_stops(result.stop_details)}; "
              f"its torques are not the motion's (exit status {ExitCode.AT_STOP:d})", file=sys.stderr)
        return ExitCode.AT_STOP
    return ExitCode.OK


class _ViewAction(argparse.Action):
    """``--view``: also marks the command as one that draws (MuJoCo then keeps its OpenGL backend)."""

    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest, nargs=0, default=False, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, True)
        namespace.renders = True


def _live_stream(text: str | None, paced: bool):
    """The `LiveStream` of ``--live`` (None without it)."""
    if text is None:
        return None
    from deltasim.live import LiveAddress, LiveStream

    return LiveStream(LiveAddress.parse(text), paced)


@contextmanager
def _watchers(args: argparse.Namespace, plant, duration_s: float, progress):
    """The progress callback with real-time pacing and the viewer, if asked for; the viewer closes on leaving."""
    from deltasim.pacing import RealTimePacer, chain

    viewer = None
    if args.view:
        from deltasim.viewer import RunViewer

        viewer = RunViewer(plant)
    try:
        yield chain(progress, RealTimePacer(duration_s) if args.realtime else None, viewer)
    finally:
        if viewer is not None:
            viewer.close()
