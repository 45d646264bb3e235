"""``deltasim export-ros2 LOG --out BAG.mcap``: a run log as a ROS 2 bag for ``ros2 bag play``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from deltasim.cli.common import ExitCode, add_robot_argument, path_type


def add_parser(sub) -> None:
    """Register ``deltasim export-ros2`` on the CLI's subparsers."""
    p = sub.add_parser(
        "export-ros2", help="write a run log as a ROS 2 bag (MCAP, CDR): /clock, /joint_states, /tf, /tf_static, /robot_description",
        description="Write a run log as a ROS 2 bag, one MCAP file in rosbag2's layout, without ROS: play it with "
                    "'ros2 bag play -s mcap BAG.mcap --clock' (docs/ros2.md).")
    p.add_argument("log", type=path_type, help="run log (.mcap) written by `deltasim run`")
    p.add_argument("--out", type=path_type, required=True, metavar="BAG.mcap", help="the bag to write (its folder is created if needed)")
    add_robot_argument(p, "the robot the run was made on, if it is not where its log says (default: the log's)")
    p.set_defaults(handler=handle)


def handle(args: argparse.Namespace) -> ExitCode:
    """Write the bag and say what is in it."""
    from deltasim.plant import route_mujoco_warnings_to_logging
    from deltasim.ros2 import MESSAGE_TYPES, export_ros2

    route_mujoco_warnings_to_logging()
    from deltasim.logs.reader import read_log_summary

    log = Path(args.log)
    summary = export_ros2(log, Path(args.out), robot_dir=args.robot)  # a bad log or --out: its one line
    held = read_log_summary(log)
    if not held.complete:
        print(f"deltasim: note: {log} is incomplete ({held.reason}); the bag has the {held.steps} steps it holds", file=sys.stderr)
    print(f"bag:     {summary.path} ({summary.duration_s:.3f} s of simulation time)")
    for topic, count in summary.counts.items():
        print(f"  {topic:<20} {MESSAGE_TYPES[topic]:<28} {count} messages")
    print(f"play:    ros2 bag play -s mcap {summary.path} --clock")
    return ExitCode.OK
