"""``deltasim campaign``: a Monte Carlo robustness campaign on Dask, resumable, with its report."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from deltasim.cli.common import ExitCode, add_robot_argument, positive_int


def add_parser(sub) -> None:
    """Register ``deltasim campaign`` on the CLI's subparsers."""
    p = sub.add_parser(
        "campaign", help="run a Monte Carlo robustness campaign (TOML spec) on Dask and write its table and report",
        description="Draw every sample of SPEC.toml (examples/campaigns/), run each trajectory x controller x sample on a "
                    "Dask cluster (a local one by default), write one Parquet row per run into --out as tasks finish, then "
                    "DIR/results.parquet and DIR/report.md. A killed campaign continues with --resume. "
                    f"Exit status {ExitCode.RUN_FAILED:d} if tasks were lost or runs failed (diverged runs are results).",
    )
    p.add_argument("spec", nargs="?", type=Path, metavar="SPEC.toml", help="the campaign spec (see examples/campaigns/paper_claims.toml)")
    p.add_argument("--out", type=Path, metavar="DIR", help="the campaign's folder (required with SPEC)")
    engine = p.add_mutually_exclusive_group()
    engine.add_argument("--workers", type=positive_int, metavar="N",
                        help="worker processes of the local Dask cluster (default: the CPUs available)")
    engine.add_argument("--scheduler", metavar="ADDRESS",
                        help="run on an existing Dask cluster, e.g. tcp://10.0.0.5:8786 (docs/cluster.md)")
    p.add_argument("--dashboard", nargs="?", const="127.0.0.1:8787", default=None, metavar="HOST:PORT",
                   help="serve the local cluster's Dask dashboard (needs bokeh; without HOST:PORT on 127.0.0.1:8787)")
    p.add_argument("--resume", action="store_true", help="finish the campaign DIR holds: run only the tasks it lacks")
    p.add_argument("--keep-logs", action="store_true",
                   help="keep every run's MCAP log (each run is then simulated twice); by default only diverged runs keep theirs")
    p.add_argument("--report-only", type=Path, metavar="DIR", help="regenerate DIR/report.md and its figures from DIR's table")
    p.add_argument("--no-figures", action="store_true", help="write report.md without the figures")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_robot_argument(p, "the robot to simulate, in place of the spec's campaign.robot")
    p.set_defaults(handler=handle)


DASK_SCRATCH = ".dask-scratch"
"""The local Dask workers' scratch folder inside the campaign's folder (Dask removes what it puts
there; a killed cluster's leftovers are purged by the next one)."""


def handle(args: argparse.Namespace) -> ExitCode:
    """Check the spec, then run the campaign and its report (or only the report)."""
    from deltasim.errors import ConfigError

    if args.report_only is not None:
        if args.spec is not None or args.out is not None or args.resume or args.robot is not None:
            raise ConfigError("--report-only DIR takes no SPEC, --out, --resume or --robot")
        return _report(args.report_only, figures=not args.no_figures)
    if args.spec is None or args.out is None:
        raise ConfigError("deltasim campaign needs SPEC.toml and --out DIR (or --report-only DIR)")
    if args.dashboard is not None and args.scheduler is not None:
        raise ConfigError("--dashboard is for the local cluster; an existing cluster serves its own (see docs/cluster.md)")

    from deltasim.campaign import require
    from deltasim.campaign.spec import load_spec
    from deltasim.cli.common import output_folder

    if args.workers is not None:
        from deltasim.executors import check_local_workers

        check_local_workers(args.workers, "--workers")
    spec = load_spec(args.spec, args.robot)  # every check of the spec, before anything starts
    for module in ("pyarrow.parquet", "distributed", "tqdm"):
        require(module)
    from deltasim.campaign.run import check_folder

    output_folder(args.out)
    check_folder(spec, args.out, args.resume)  # before the cluster starts
    return _run(args, spec)


def _run(args: argparse.Namespace, spec) -> ExitCode:
    from contextlib import closing

    from deltasim.campaign.run import run_campaign
    from deltasim.executors import DaskExecutor

    def say(text: str) -> None:  # the campaign's account of itself, which --quiet leaves out (problems are always shown)
        if not args.quiet:
            print(text, file=sys.stderr, flush=True)

    started = time.perf_counter()
    where = f"the Dask cluster at {args.scheduler}" if args.scheduler else "a local Dask cluster"
    say(f"deltasim campaign {spec.name}: {spec.samples} samples x {len(spec.trajectories)} trajectories x "
        f"{len(spec.controllers)} controllers = {spec.runs} runs in tasks of up to {min(spec.chunk_size, spec.samples)} samples, on {where} -> {args.out}")
    # The local workers' scratch space inside the campaign's folder, not the system temp folder.
    scratch = None if args.scheduler else args.out / DASK_SCRATCH
    with closing(DaskExecutor(scheduler=args.scheduler, workers=args.workers, dashboard_address=args.dashboard,
                              local_directory=scratch)) as executor:
        workers = executor.workers
        link = executor.dashboard_link
        say(f"Dask scheduler {executor.scheduler_address}, {workers} worker(s)" + (f"; dashboard {link}" if link else ""))
        if workers == 0:
            print("deltasim: note: the scheduler has no workers yet; the tasks wait for them", file=sys.stderr)
        bar = _ProgressBar(enabled=not args.quiet)
        try:
            outcome = run_campaign(spec, args.out, executor, resume=args.resume, keep_logs=args.keep_logs, progress=bar,
                                   spec_text=args.spec.read_text(),
                                   settings={"engine": "dask " + ("scheduler " + args.scheduler if args.scheduler else "LocalCluster"),
                                             "workers": workers, "command": " ".join(sys.argv[1:])})
        finally:
            bar.close()
    say(f"{outcome.tasks_run} task(s) run in {outcome.wall_time_s:.1f} s wall ({outcome.tasks_done_before} already done); "
        f"runs: " + ", ".join(f"{n} {s}" for s, n in sorted(outcome.statuses.items())))
    code = ExitCode.OK
    if outcome.lost:
        key, why = outcome.lost[0]
        print(f"deltasim: {len(outcome.lost)} of {outcome.tasks} tasks did not finish (first: {key}: {why}); "
              f"the others are kept: run again with --resume", file=sys.stderr)
        code = ExitCode.RUN_FAILED
    if outcome.statuses.get("failed"):
        print(f"deltasim: {outcome.statuses['failed']} run(s) failed (could not run; see the reason column)", file=sys.stderr)
        code = ExitCode.RUN_FAILED
    if outcome.results_path is not None:
        say(f"results: {outcome.results_path}")
    if outcome.statuses:  # some rows: a report of what there is
        _report(args.out, figures=not args.no_figures, quiet=args.quiet)
    elif code == ExitCode.OK:
        say("no run finished: no report")
    say(f"total: {time.perf_counter() - started:.1f} s wall")
    return code


def _report(out: Path, figures: bool, quiet: bool = False) -> ExitCode:
    from deltasim.campaign import require
    from deltasim.campaign.report import write_report

    require("pyarrow.parquet")
    report = write_report(out, figures=figures)
    if not quiet:
        print(f"report: {report}", file=sys.stderr)
    return ExitCode.OK


class _ProgressBar:
    """A tqdm bar of runs on stderr (with ETA), updated as tasks finish; diverged runs in its postfix."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self._bar = None
        self._diverged = 0

    def __call__(self, done: int, total: int, result) -> None:
        if not self.enabled:
            return
        if self._bar is None:
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=done, unit="run", desc="campaign", file=sys.stderr, dynamic_ncols=True,
                             smoothing=0.1, mininterval=0.5)
            return
        if result is not None:
            self._diverged += sum(1 for row in result.rows if row["status"] == "diverged")
            self._bar.set_postfix_str(f"diverged {self._diverged}", refresh=False)
        self._bar.update(done - self._bar.n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
