"""``deltasim batch``: the robustness batch (trajectories x controllers x conditions) and its report."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from deltasim.cli.common import (
    ExitCode,
    add_robot_argument,
    add_scenario_arguments,
    check_controller_args,
    model_default,
    output_folder,
    path_type,
    scenario_from_args,
    seed_type,
)
from deltasim.names import Condition, Controller, GainsPreset, ParametersPreset, TrajectoryName


def add_parser(sub) -> None:
    """Register ``deltasim batch`` on the CLI's subparsers."""
    from deltasim.executors import default_jobs

    p = sub.add_parser(
        "batch", help="run the robustness batch (trajectories x controllers x conditions) and write results.csv and report.md",
        description="Run every selected trajectory x controller x condition headless in parallel worker processes; "
                    "write each run's MCAP log and metrics file, results.csv, batch.json and report.md into --out. "
                    f"Exit status {ExitCode.RUN_FAILED:d} if any run failed or diverged (the others still complete), "
                    f"{ExitCode.AT_STOP:d} if all completed but some rode a mechanical stop.",
    )
    p.add_argument("--traj", nargs="+", default=list(TrajectoryName.values()), metavar="T",
                   help=f"{TrajectoryName.listing()}, waypoint JSON files or sampled trajectories (FILE.csv|.json|.npz; docs/trajectories.md) (default: %(default)s)")
    p.add_argument("--allow-stops", action="store_true", help="run motions whose path reaches a mechanical stop (refused otherwise)")
    p.add_argument("--ctrl", nargs="+", default=list(Controller.values()), metavar="CTRL",
                   help=f"controllers: {Controller.listing()} or FILE.py:NAME / package.module:NAME plug-ins (default: %(default)s)")
    p.add_argument("--ctrl-args", metavar="JSON", default="{}", help="keyword arguments of every plug-in controller, a JSON object (default {})")
    p.add_argument("--condition", nargs="+", default=None, metavar="C[+C...]",
                   help=f"test conditions of Section 5 ({Condition.listing()}) or several joined with '+' "
                        "(default: the four, unless --scenario is given)")
    p.add_argument("--scenario", nargs="+", type=path_type, default=[], metavar="FILE.json", help="scenario files, run besides the conditions (default: none)")
    engine = p.add_mutually_exclusive_group()
    engine.add_argument("--jobs", type=int, default=default_jobs(), metavar="N", help="worker processes; 1 runs in this process (default: %(default)s, the CPUs available)")
    engine.add_argument("--scheduler", metavar="ADDRESS", default=None,
                        help="run on an existing Dask cluster (tcp://HOST:PORT; docs/cluster.md); its workers must see --out")
    p.add_argument("--seed", type=seed_type, default=0, help="seed of the sensor-noise generator, the same for every run (default %(default)s)")
    p.add_argument("--out", type=path_type, default=Path("runs") / "batch", help="output folder (default %(default)s)")
    p.add_argument("--gains", default=GainsPreset.PAPER.value,
                   help=f"a preset ({GainsPreset.listing()}; {GainsPreset.PAPER} is Table 4) or a gains JSON file (default %(default)s)")
    p.add_argument("--model", default=None,
                   help=f"CTC parameters: {ParametersPreset.AUTHORS} (their θ, the authors' robot only), {ParametersPreset.ROBOT} "
                        "(the robot's own physical model) or an identified parameter file "
                        f"(default {ParametersPreset.AUTHORS} on the authors' delta, {ParametersPreset.ROBOT} on another)")
    p.add_argument("--no-report", action="store_true", help="do not write report.md and the figures")
    p.add_argument("--no-figures", action="store_true", help="write report.md without the figures")
    p.add_argument("--quiet", action="store_true", help="no per-run progress lines")
    add_robot_argument(p)
    add_scenario_arguments(p)
    p.set_defaults(handler=handle)


def handle(args: argparse.Namespace) -> ExitCode:
    """Run the batch, write its files and report; `ExitCode.RUN_FAILED` if any run did not complete."""
    from contextlib import closing

    from deltasim.batch import batch_configs
    from deltasim.executors import check_local_workers, make_executor
    from deltasim.kinematics import DeltaKinematics
    from deltasim.motion import resolve_motion
    from deltasim.robot.folder import robot_folder

    check_controller_args(args.ctrl, args.ctrl_args)
    if args.scheduler is None:  # cheap checks first: the workers before any trajectory is read
        check_local_workers(args.jobs)
    robot = robot_folder(args.robot)
    kinematics = DeltaKinematics(robot.geometry)  # named trajectories must fit this robot's workspace
    trajectories = [resolve_motion(t, kinematics, allow_stops=args.allow_stops) for t in dict.fromkeys(args.traj)]
    conditions = args.condition if args.condition is not None else ([] if args.scenario else list(Condition.values()))
    scenarios = [scenario_from_args(args, c) for c in dict.fromkeys(conditions)]
    scenarios += [scenario_from_args(args, None, path) for path in dict.fromkeys(args.scenario)]
    configs = batch_configs(
        trajectories, args.ctrl, scenarios, seed=args.seed, gains_source=args.gains, parameters_source=model_default(args, robot),
        fopid_derivative=args.fopid_derivative, controller_args=args.ctrl_args, robot=robot,
    )
    output_folder(args.out)
    if args.scheduler is not None:
        from deltasim.executors import DaskExecutor

        with closing(DaskExecutor(scheduler=args.scheduler)) as dask:
            return _run(args, configs, dask)
    # More workers than runs would only start idle processes.
    with closing(make_executor(min(args.jobs, len(configs)))) as executor:
        return _run(args, configs, executor)


def _run(args: argparse.Namespace, configs, executor) -> ExitCode:
    from deltasim.batch import progress_printer, run_batch

    started = time.perf_counter()
    where = f" of the Dask cluster at {args.scheduler}" if getattr(args, "scheduler", None) else ""
    def say(text: str) -> None:  # the batch's account of itself, which --quiet leaves out (errors are always shown)
        if not args.quiet:
            print(text, file=sys.stderr, flush=True)

    say(f"deltasim batch: {len(configs)} runs on {getattr(executor, 'workers', 1)} worker process(es){where} -> {args.out}")
    result = run_batch(configs, args.out, executor=executor,
                       progress=None if args.quiet else progress_printer(started=started),
                       settings={"trajectories": sorted({c.trajectory.name for c in configs}),
                                 "controllers": list(dict.fromkeys(c.controller_spec.label for c in configs)),
                                 "conditions": list(dict.fromkeys(c.scenario.condition for c in configs))})
    say(f"runs finished in {result.wall_time_s:.1f} s wall "
        f"({sum(o.wall_time_s for o in result.outcomes):.1f} s of run time); results: {result.results_path}")
    if not args.no_report:
        from deltasim.report import write_report

        say(f"writing the report{'' if args.no_figures else ' and its figures'} into {args.out} ...")
        report = write_report(args.out, executor=executor, figures=not args.no_figures)
        say(f"report: {report}")
    say(f"total: {time.perf_counter() - started:.1f} s wall")
    if result.failed:
        print(f"deltasim: {len(result.failed)} of {len(result.outcomes)} runs did not complete: "
              + "; ".join(f"{o.run_name} {o.status.value}" for o in result.failed), file=sys.stderr)
        return ExitCode.RUN_FAILED
    stopped = [o for o in result.outcomes if o.stops]
    for o in stopped:
        print(f"deltasim: warning: {o.run_name} rode a mechanical stop: {o.stops}", file=sys.stderr)
    if stopped:
        print(f"deltasim: {len(stopped)} of {len(result.outcomes)} runs rode a mechanical stop; their torques are not the motion's "
              f"(exit status {ExitCode.AT_STOP:d})", file=sys.stderr)
        return ExitCode.AT_STOP
    return ExitCode.OK
