"""A motion as the commands take it: a named trajectory, a waypoint file or a sampled file, checked
against the robot before anything runs.

`resolve_motion` is the one entry point of ``--traj``: ``T1``/``T2``/``T3`` and waypoint JSON files
give a planned `deltasim.trajectory.TrajectorySpec`; ``.csv``, ``.npz`` (and other tables) and
JSON files with ``columns``/``samples`` give a `deltasim.sampled.SampledTrajectory`. Both are
`deltasim.trajectory.Motion` objects: the loop only asks them for a name, an end, their identity
and the joint reference at its rate.

`check_motion` refuses a motion the robot cannot follow: for a planned one every waypoint and
every segment at 1 mm against the workspace and singularities (`deltasim.trajectory.validate`),
for a sampled one every sample at the loop's rate (`SampledTrajectory.joint_reference`); and, for
both, any pose along the way where a shoulder leaves its range or a forearm's rods leave their
ball joints' cone (the robot's mechanical stops, `DeltaGeometry.shoulder_range_deg` and
`ball_cone_deg`) unless stops are allowed: a run that rides a stop is not the motion asked for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deltasim.config import read_json_file
from deltasim.errors import TrajectoryError
from deltasim.kinematics import DeltaKinematics, format_mm
from deltasim.names import TrajectoryName
from deltasim.sampled import SampledTrajectory, is_sampled_document, load_sampled_trajectory
from deltasim.trajectory import WORKSPACE_CHECK_SPACING_M, Motion, TrajectorySpec, load_trajectory, named_trajectory, resolve_trajectory, validate

CHECK_PERIOD_S = 0.001
"""Period at which a sampled motion is checked: the loop's (`deltasim.simulate.CONTROL_PERIOD_S`)."""
TABLE_SUFFIXES = (".csv", ".tsv", ".tab", ".txt", ".dat")
"""File suffixes read as sampled tables (a header row of column names, then numbers)."""
ALLOW_STOPS_HINT = "pass --allow-stops to run it anyway"


def resolve_motion(name_or_path: str | Path, kinematics: DeltaKinematics | None = None, *, allow_stops: bool = False,
                   interpolation: str | None = None) -> Motion:
    """``--traj`` as the commands take it: a name, a waypoint file or a sampled file; checked
    against the robot (`check_motion`) when `kinematics` is given.

    Parameters
    ----------
    name_or_path
        ``T1``, ``T2``, ``T3`` (any case), a ``.json`` file (waypoints, or ``columns`` and
        ``samples``), a ``.csv`` / ``.npz`` / whitespace table of samples.
    kinematics
        The robot's kinematics, for the check; None: not checked.
    allow_stops
        Accept a motion whose path reaches a mechanical stop.
    interpolation
        For a sampled file: overrides the file's own (`deltasim.names.Interpolation`).

    Raises
    ------
    TrajectoryError
        One line naming the file (or the name) and what is wrong, or the first pose the robot
        cannot take.
    """
    text = str(name_or_path)
    path = Path(text)
    suffix = path.suffix.lower()
    motion: Motion
    if TrajectoryName.has(text.upper()):
        motion = named_trajectory(text)
    elif suffix == ".npz" or suffix in TABLE_SUFFIXES:
        motion = load_sampled_trajectory(path, interpolation)
    elif suffix == ".json":
        document = read_json_file(path, "trajectory file", TrajectoryError)
        if is_sampled_document(document):
            motion = load_sampled_trajectory(path, interpolation, document)
        elif isinstance(document, dict) and "waypoints_mm" not in document:
            raise TrajectoryError(f"{path}: neither a waypoint file ('waypoints_mm') nor a sampled trajectory ('columns' and "
                                  f"'samples'); it has {sorted(document)[:6]} (docs/trajectories.md)")
        else:
            motion = load_trajectory(path)
    else:
        motion = resolve_trajectory(name_or_path)  # an existing file of another suffix, or an unknown name: it says which
    if kinematics is not None:
        check_motion(motion, kinematics, allow_stops=allow_stops)
    return motion


def check_motion(motion: Motion, kinematics: DeltaKinematics, allow_stops: bool = False) -> None:
    """Refuse a motion the robot cannot follow, or (unless `allow_stops`) one that rides a mechanical stop.

    Raises
    ------
    TrajectoryError
        Naming the first bad pose (a planned motion: its segment and position; a sampled one: its
        time at the loop's rate) and what it violates.
    """
    where = f"trajectory {motion.name!r}"
    if isinstance(motion, TrajectorySpec):
        validate(motion, kinematics)
        if allow_stops:
            return
        points, segment = _path_points(motion)
        hit = first_stop(kinematics, points)
        if hit is not None:
            w = motion.waypoints_array_m
            i = int(segment[hit.index])
            raise TrajectoryError(f"{where}: the segment from waypoint {i} {format_mm(w[i])} to waypoint {i + 1} {format_mm(w[i + 1])} "
                                  f"reaches a mechanical stop at {format_mm(points[hit.index])}: {hit.describe()}; {ALLOW_STOPS_HINT}")
        return
    reference = motion.joint_reference(kinematics, CHECK_PERIOD_S)
    if allow_stops:
        return
    hit = first_stop(kinematics, reference.position_m, reference.alpha_rad)
    if hit is not None:
        t = reference.t_s
        raise TrajectoryError(f"{where}: at t = {t[hit.index]:.4f} s (platform at {format_mm(reference.position_m[hit.index])}) it reaches "
                              f"a mechanical stop: {hit.describe()} (until t = {t[hit.last]:.4f} s, deepest "
                              f"{hit.deepest_deg:.2f} deg beyond at t = {t[hit.deepest]:.4f} s); {ALLOW_STOPS_HINT}")


def _path_points(spec: TrajectorySpec) -> tuple[np.ndarray, np.ndarray]:
    """The planned path at `WORKSPACE_CHECK_SPACING_M` (the points `validate` checks) and each point's segment."""
    w = spec.waypoints_array_m
    counts = np.maximum(2, np.ceil(spec.segment_lengths_m / WORKSPACE_CHECK_SPACING_M).astype(int) + 1)
    points = np.concatenate([w[i] + np.linspace(0.0, 1.0, counts[i])[:, None] * (w[i + 1] - w[i]) for i in range(len(counts))])
    return points, np.repeat(np.arange(len(counts)), counts)


# -- the mechanical stops along a path ----------------------------------------------------------
@dataclass(frozen=True)
class StopHit:
    """The first stretch of a path where a stop is reached: which stop and how far beyond it."""

    index: int
    """First sample beyond the stop."""
    last: int
    """Last sample of that stretch beyond the same stop."""
    deepest: int
    """Sample of that stretch farthest beyond it."""
    stop: str
    """``shoulder1``..``shoulder3`` (the shoulder's range) or ``rods1``..``rods3`` (the rod ball joints' cone)."""
    value_deg: float
    """The shoulder angle or rod angle at `index`."""
    limit_deg: float
    """The stop it passes."""
    deepest_deg: float
    """How far beyond the stop the path goes at `deepest` (deg)."""

    def describe(self) -> str:
        chain = self.stop[-1]
        if self.stop.startswith("shoulder"):
            return (f"shoulder {chain} at {self.value_deg:.2f} deg, beyond its stop at {self.limit_deg:g} deg (shoulder_range_deg)")
        return (f"chain {chain}'s rods lean {self.value_deg:.2f} deg from the arm's z axis, beyond their ball joints' "
                f"{self.limit_deg:g} deg cone (ball_cone_deg)")


def first_stop(kinematics: DeltaKinematics, position_m: np.ndarray, alpha_rad: np.ndarray | None = None) -> StopHit | None:
    """The first pose of a path (N, 3) beyond a mechanical stop, with that stretch's extent and depth; None if none is."""
    g = kinematics.geometry
    p = np.asarray(position_m, float).reshape(-1, 3)
    alpha = kinematics.inverse(p, check=False) if alpha_rad is None else np.asarray(alpha_rad, float).reshape(-1, 3)
    excess = kinematics.stop_excess_deg(p, alpha)
    beyond = excess > 0
    if not beyond.any():
        return None
    k = int(np.argmax(beyond.any(axis=1)))
    which = int(np.argmax(np.where(beyond[k], excess[k], -math.inf)))
    column = beyond[k:, which]
    last = k + (int(np.argmax(~column)) - 1 if not column.all() else len(column) - 1)
    deepest = k + int(np.argmax(excess[k:last + 1, which]))
    if which < 3:
        degrees = math.degrees(float(alpha[k, which]))
        low, high = g.shoulder_range_deg
        limit = high if degrees > high else low
        return StopHit(k, last, deepest, f"shoulder{which + 1}", degrees, limit, float(excess[deepest, which]))
    chain = which - 3
    return StopHit(k, last, deepest, f"rods{chain + 1}", float(excess[k, which] + g.ball_cone_deg), g.ball_cone_deg,
                   float(excess[deepest, which]))


__all__ = ["Motion", "SampledTrajectory", "StopHit", "check_motion", "first_stop", "resolve_motion"]
