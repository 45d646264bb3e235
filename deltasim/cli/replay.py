"""``deltasim replay LOG.mcap``: show, render, plot, re-score or describe a run from its log alone."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from deltasim.cli.common import ExitCode, add_robot_argument, output_folder, path_type, progress_bar


def add_parser(sub) -> None:
    """Register ``deltasim replay`` on the CLI's subparsers."""
    p = sub.add_parser(
        "replay", help="replay a run log: MuJoCo viewer (--view), --video, --plot, --metrics, --info",
        description="Replay a run from its MCAP log alone. --view (the default without --video/--plot/--metrics/--info): "
                    "the MuJoCo viewer shows the motion (needs a display).")
    p.add_argument("log", type=path_type, help="run log (.mcap) written by `deltasim run`")
    p.add_argument("--view", action="store_true",
                   help="show the motion in MuJoCo's viewer at --speed x real time, the last pose until the window is closed "
                        "(needs a display; the default when no other mode is given)")
    p.add_argument("--video", type=path_type, metavar="OUT.mp4", help="render the run offscreen to an MP4 file")
    p.add_argument("--fps", type=float, default=30.0, help="video frame rate (default %(default)g frames/s)")
    p.add_argument("--width", type=int, default=640, help="video width in pixels, even (default %(default)s)")
    p.add_argument("--height", type=int, default=480, help="video height in pixels, even (default %(default)s)")
    p.add_argument("--speed", type=float, default=1.0, help="replay speed factor: 2 = twice real time (default %(default)g)")
    p.add_argument("--plot", action="store_true", help="write the run's figures (Figs. 10-13) as PNG")
    p.add_argument("--out", type=path_type, default=None, help="folder for --plot figures (default: the log's folder)")
    p.add_argument("--metrics", action="store_true", help="recompute the performance indexes from the log and print them")
    p.add_argument("--info", action="store_true", help="print duration, status, channels, scenario, controller, gains, seed")
    add_robot_argument(p, "the robot the run was made on, if it is not where its log says (default: the log's)")
    p.set_defaults(handler=handle, renders=True)  # the MuJoCo viewer or offscreen video frames


def handle(args: argparse.Namespace) -> ExitCode:
    """Run the selected modes in order (info, metrics, plot, video, viewer); the viewer if none is given."""
    from deltasim import replay
    from deltasim.errors import LogError
    from deltasim.plant import route_mujoco_warnings_to_logging

    route_mujoco_warnings_to_logging()
    log_path = Path(args.log)
    view = args.view or not (args.info or args.metrics or args.plot or args.video is not None)
    if args.video is not None:  # before reading: a long log need not be read to learn the size is odd
        replay.check_video_options(args.fps, args.width, args.height, args.speed)
        replay.check_video_destination(args.video)
    if view:
        from deltasim.viewer import require_display

        require_display("render offscreen instead with --video out.mp4")  # before reading: no window, no work
    summary = replay.read_summary(log_path)  # the summary and index only, for a whole log
    if args.robot is not None or args.video is not None or view:
        from deltasim.robot.folder import robot_of_run

        robot_of_run(summary.metadata, args.robot, where=str(log_path))  # the log's robot, found before any work
    if args.video is not None:  # the frame count is known from the summary: refused before any frame
        replay.check_video_length(replay.log_duration_s(summary), args.fps, args.speed, args.width, args.height)
    if not summary.complete:
        print(f"deltasim: note: {log_path} is incomplete ({summary.reason}); replaying the {len(summary)} steps it holds",
              file=sys.stderr)
    status = ExitCode.OK
    if args.info:
        print(replay.format_info(summary))
    if args.metrics:
        status = max(status, _print_metrics(log_path))
    if not (args.plot or args.video is not None or view):
        return status
    run = replay.read_log(log_path)  # every step: the figures, the video and the viewer draw them all
    if args.plot:
        from deltasim.plots import plot_run

        if len(run) == 0:
            raise LogError(f"{log_path}: holds no control step; nothing to plot")
        out = output_folder(args.out) if args.out is not None else log_path.parent
        for path in plot_run(run.record, out, log_path.stem, title=log_path.stem):
            print(f"figure:  {path}")
    if args.video is not None:
        frames = replay.video_frame_count(replay.log_duration_s(run), args.fps, args.speed)
        print(f"deltasim: rendering {frames} frames ({args.width}x{args.height}); about "
              f"{replay.estimated_render_s(frames, args.width, args.height):.0f} s with software rendering", file=sys.stderr, flush=True)
        progress = progress_bar(f"video {args.video.name}", sys.stderr.isatty())
        path, frames, wall_s = replay.render_video(run, args.video, args.fps, args.width, args.height, args.speed, progress=progress,
                                                   robot_dir=args.robot)
        print(f"video:   {path} ({frames} frames, {args.width}x{args.height} at {args.fps:g} fps, "
              f"speed {args.speed:g}; rendered in {wall_s:.1f} s)")
    if view:
        replay.view(run, args.speed, robot_dir=args.robot)
    return status


def _print_metrics(log_path: Path) -> ExitCode:
    """Print the indexes recomputed from the log (streamed: memory independent of its length) and
    how they compare with its metrics file."""
    from deltasim.metrics import format_table, indexes_from_log_file
    from deltasim.replay import METRICS_RELATIVE_TOLERANCE, compare_indexes, metrics_file_for, read_recorded_indexes

    indexes, _ = indexes_from_log_file(log_path)
    print(format_table(indexes))
    recorded_path = metrics_file_for(log_path)
    recorded = read_recorded_indexes(recorded_path)
    if recorded is None:
        print(f"metrics file: {recorded_path.name} not found (nothing to compare)")
        return ExitCode.OK
    problems = compare_indexes(indexes, recorded)
    if problems:
        print(f"metrics file: {recorded_path.name} DIFFERS from the log in {len(problems)} value(s):")
        for line in problems:
            print(f"  {line}")
        return ExitCode.METRICS_DIFFER
    print(f"metrics file: {recorded_path.name} matches (relative tolerance {METRICS_RELATIVE_TOLERANCE:g})")
    return ExitCode.OK
