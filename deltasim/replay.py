"""`deltasim replay LOG.mcap`: show, render, plot, re-score or describe a run from its log alone.

The log is the only input: the robot is posed from the logged joint angles (platform position by
forward kinematics, every loop closed by `kinematics.closed_chain_qpos`), the figures and the
performance indexes are computed from the logged channels, and the description comes from the
log's metadata and status. A truncated or unfinished log replays the steps it holds, with a note
that it is incomplete.

Modes (any combination; none of them opens the MuJoCo viewer):

- ``--info``: duration, status, channels (schema, message count), scenario, controller, gains, seed.
- ``--metrics``: eq. (43)-(46) from the log, compared with ``<log stem>.metrics.json`` if present.
- ``--plot``: the run's figures (Figs. 10-13) as PNG.
- ``--video out.mp4``: offscreen rendering (EGL when there is no display) with the reference path
  (green) and the platform's path so far (orange); frame k shows the last logged step at or
  before t0 + k * speed / fps, and there are ``video_frame_count`` frames.

Without a mode, `view` shows the motion in the MuJoCo viewer (needs a display). The command
line (`deltasim.cli.replay`) chooses the modes and prints; this module computes.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import time
from pathlib import Path

import numpy as np

from deltasim.errors import ConfigError, LogError
from deltasim.outputs import publishing

__all__ = [
    "check_video_destination",
    "check_video_length",
    "check_video_options",
    "compare_indexes",
    "estimated_render_s",
    "format_info",
    "has_display",
    "log_duration_s",
    "metrics_file_for",
    "plant_of_log",
    "read_log",
    "read_recorded_indexes",
    "read_summary",
    "render_video",
    "replay_qpos",
    "replayed_indexes",
    "video_frame_count",
    "video_frame_steps",
    "view",
]

MAX_VIDEO_SIDE_PX = 4096
MAX_FPS = 240.0
"""Highest video frame rate (high-speed playback; players show at most this)."""
MAX_VIDEO_FRAMES = 100_000
"""Most frames a video may have: about 3.5 hours of software rendering at `RENDER_S_PER_FRAME`
(an hour's run at 30 fps is 108 000 frames: use --speed or a lower --fps)."""
VIDEO_SUFFIXES = (".mp4", ".mov", ".mkv")
"""Containers the H.264 video is written in (ffmpeg chooses by the suffix)."""
PATH_SEGMENTS = 300
"""The paths drawn in the video and the viewer use at most this many segments each."""
PATH_RADIUS_M = 0.0025
REFERENCE_RGBA = (0.1, 0.85, 0.3, 1.0)
PLATFORM_PATH_RGBA = (1.0, 0.55, 0.1, 1.0)
RENDER_S_PER_FRAME = 0.12
RENDER_S_PER_MEGAPIXEL = 0.4
"""Offscreen rendering cost with Mesa's software EGL on the development machine, when quiet: about
0.12 s a frame (most of it the ~600 capsules of the two paths) plus 0.4 s per megapixel (0.15 s a
320 x 240 frame, 0.24 s a 640 x 480 one; twice that with other jobs running). Used for the
up-front estimate only."""
METRICS_RELATIVE_TOLERANCE = 1e-12
"""Replay indexes are computed from the exact floats the run logged, so they agree to round-off."""


if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):  # `deltasim.viewer.has_display`, before mujoco is imported
    # MuJoCo picks its OpenGL backend when it is first imported; headless, only EGL works here.
    os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402

from deltasim.viewer import default_camera, has_display, open_viewer, require_display  # noqa: E402


# -- what a log holds --------------------------------------------------------------------------
def _check_exists(path: Path) -> None:
    try:
        path.stat()
    except FileNotFoundError:
        raise LogError(f"{path}: no such file") from None
    except OSError as exc:  # a symlink loop, a folder it cannot enter, ...
        raise LogError(f"{path}: cannot read: {exc.strerror or exc}") from None


def read_log(path: str | Path):
    """The `RunLog` of `path` (complete or not; `RunLog.complete` says which): every step in memory.

    Raises
    ------
    LogError
        If the file does not exist or is not a readable run log.
    """
    from deltasim.logs.reader import read_run

    path = Path(path)
    _check_exists(path)
    return read_run(path)


def read_summary(path: str | Path):
    """The `deltasim.logs.LogSummary` of `path`: status, metadata, channels and the steps' span,
    from the log's summary and index alone when it is whole (``--info`` on an hour's log reads a
    few kilobytes), by one pass in the memory of one chunk when it is cut.

    Raises
    ------
    LogError
        If the file does not exist or is not a readable run log.
    """
    from deltasim.logs.reader import read_log_summary

    path = Path(path)
    _check_exists(path)
    return read_log_summary(path)


def _control_period_s(run) -> float:
    dt = run.metadata.get("control_period_s") if isinstance(run.metadata, dict) else None
    if isinstance(dt, (int, float)) and dt > 0:
        return float(dt)
    if len(run) > 1:
        if hasattr(run, "first_time_s"):  # a summary: the mean step
            return (float(run.last_time_s) - float(run.first_time_s)) / (len(run) - 1)
        return float(np.median(np.diff(run.time_s)))
    return 0.001


def log_duration_s(run) -> float:
    """Time the logged steps cover: (number of steps) × control period (0 for an empty log).

    `run` is a `RunLog` or a `LogSummary` (its first and last step times)."""
    if len(run) == 0:
        return 0.0
    first, last = _span(run)
    return float(last - first) + _control_period_s(run)


def _span(run) -> tuple[float, float]:
    """(first, last) logged step time of a `RunLog` or a `LogSummary`."""
    if hasattr(run, "first_time_s"):
        return float(run.first_time_s), float(run.last_time_s)
    return float(run.time_s[0]), float(run.time_s[-1])


def video_frame_count(duration_s: float, fps: float, speed: float = 1.0) -> int:
    """Frames of a replay video: ceil(duration × fps / speed), at least 1.

    The video lasts duration / speed seconds; frame k shows log time t0 + k · speed / fps.
    """
    if not (fps > 0 and speed > 0):
        raise ConfigError(f"fps and speed must be positive, got fps={fps!r}, speed={speed!r}")
    # 1e-9: a duration of exactly k frames must not round up to k + 1.
    return max(1, math.ceil(duration_s * fps / speed - 1e-9))


def estimated_render_s(frames: int, width: int, height: int) -> float:
    """Rough wall time of `render_video` for `frames` frames of width x height (`RENDER_S_PER_FRAME`, `RENDER_S_PER_MEGAPIXEL`)."""
    return frames * (RENDER_S_PER_FRAME + width * height * 1e-6 * RENDER_S_PER_MEGAPIXEL)


def video_frame_steps(time_s: np.ndarray, fps: float, speed: float, duration_s: float) -> np.ndarray:
    """Index of the logged step each video frame shows (the last step at or before its time)."""
    n = video_frame_count(duration_s, fps, speed)
    frame_times = time_s[0] + np.arange(n) * (speed / fps)
    steps = np.searchsorted(time_s, frame_times + 1e-9, side="right") - 1
    return np.clip(steps, 0, len(time_s) - 1)


def _replay_plant(run, robot_dir=None):
    """The plant the run simulated (`plant_of_log`)."""
    return plant_of_log(run.metadata, robot_dir, where=str(run.path))


def plant_of_log(metadata, robot_dir=None, where: str = "log"):
    """The plant a logged run simulated, from its metadata: its robot (`deltasim.robot.robot_of_run`) with its payload.

    Raises
    ------
    LogError
        If the metadata names no usable robot or scenario.
    """
    from deltasim.plant import DeltaPlant
    from deltasim.robot.folder import robot_of_run
    from deltasim.scenarios import Scenario

    meta = metadata if isinstance(metadata, dict) else {}
    robot = robot_of_run(meta, robot_dir, where=where)
    try:
        scenario = Scenario.from_dict(meta["scenario"]) if "scenario" in meta else Scenario()
    except (TypeError, ValueError) as exc:
        raise LogError(f"{where}: metadata does not describe a plant: {str(exc).splitlines()[0]}") from None
    return DeltaPlant(robot.geometry, model_dir=robot.path, payload_kg=scenario.plant_payload_kg)


def replay_qpos(plant, alpha_rad: np.ndarray, fallback_position_mm: np.ndarray) -> np.ndarray:
    """qpos rows posing the model at logged joint angles (N, 3), every loop closed.

    The platform position is the forward kinematics of the angles; where they admit no assembly
    (a run at the edge of divergence) the logged MuJoCo platform position is used instead.
    """
    from deltasim.errors import WorkspaceError
    from deltasim.kinematics import closed_chain_qpos

    kin, geometry = plant.kinematics, plant.geometry
    alpha = np.asarray(alpha_rad, float).reshape(-1, 3)
    fallback = np.asarray(fallback_position_mm, float).reshape(-1, 3) / 1e3
    rows = np.empty((alpha.shape[0], plant.model.nq))
    for i in range(alpha.shape[0]):
        try:
            position = kin.forward(alpha[i])
        except WorkspaceError:
            position = fallback[i]
        if not np.all(np.isfinite(position)):
            position = fallback[i]
        rows[i] = closed_chain_qpos(geometry, position, kin)
    return rows


def path_points_world(plant, position_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(indices into the log, world points in m) of a path decimated to PATH_SEGMENTS segments."""
    from deltasim.geometry import base_to_world

    n = position_mm.shape[0]
    index = np.unique(np.linspace(0, n - 1, min(n, PATH_SEGMENTS + 1)).round().astype(int))
    points = base_to_world(plant.geometry, np.asarray(position_mm, float)[index] / 1e3)
    finite = np.all(np.isfinite(points), axis=1)
    return index[finite], points[finite]


def add_path(scene, points: np.ndarray, rgba, radius_m: float = PATH_RADIUS_M) -> None:
    """Append a polyline of capsules to an mjvScene (stops quietly when the scene is full)."""
    rgba = np.asarray(rgba, np.float32)
    size = np.zeros(3)
    pos = np.zeros(3)
    mat = np.eye(3).reshape(-1)
    for a, b in itertools.pairwise(points):
        if scene.ngeom >= scene.maxgeom:
            return
        geom = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_CAPSULE, size, pos, mat, rgba)
        mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_CAPSULE, radius_m, a, b)
        scene.ngeom += 1


def offscreen_renderer(model: mujoco.MjModel, width: int, height: int) -> mujoco.Renderer:
    from mujoco.rendering.classic import gl_context

    backend = os.environ.get("MUJOCO_GL", "").lower()
    if not has_display() and backend not in ("egl", "osmesa"):
        from mujoco.egl import GLContext as EGLContext

        if getattr(gl_context, "GLContext", None) is not EGLContext:
            # mujoco was imported (by another deltasim module) before MUJOCO_GL could be set,
            # and chose a windowed backend that cannot work without a display. A headless
            # backend the user chose (egl, osmesa) is MuJoCo's already: it is left alone.
            gl_context.GLContext = EGLContext
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
    try:
        renderer = mujoco.Renderer(model, height=height, width=width)
    except Exception as exc:  # GL context errors come in many types
        raise ConfigError(f"offscreen rendering is not available ({type(exc).__name__}: "
                          f"{str(exc).strip().splitlines()[0] if str(exc).strip() else 'no detail'}); "
                          f"try MUJOCO_GL=egl or MUJOCO_GL=osmesa (Debian: libosmesa6)") from None
    # Mesa's software renderer spends two thirds of a frame on shadows and the floor's reflection.
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    return renderer


def render_video(run, out_path: str | Path, fps: float = 30.0, width: int = 640, height: int = 480,
                 speed: float = 1.0, progress=None, robot_dir: str | Path | None = None) -> tuple[Path, int, float]:
    """Render the logged motion to `out_path` (MP4, H.264); returns (path, frames, wall seconds).

    The robot is the log's (or `robot_dir`, which must be it)."""
    try:
        import imageio.v2 as imageio
    except ImportError:
        raise ConfigError("--video needs imageio and imageio-ffmpeg (pip install 'deltasim[video]')") from None
    check_video_options(fps, width, height, speed)
    if len(run) == 0:
        raise LogError(f"{run.path}: holds no control step; nothing to render")
    started = time.perf_counter()
    plant = _replay_plant(run, robot_dir)
    steps = video_frame_steps(run.time_s, fps, speed, log_duration_s(run))
    qpos = replay_qpos(plant, run.alpha_rad[steps], run.platform_position_mm[steps])
    _, reference_world = path_points_world(plant, run.reference_position_mm)
    path_index, platform_world = path_points_world(plant, run.platform_position_mm)
    camera = default_camera(plant)
    renderer = offscreen_renderer(plant.model, width, height)
    out_path = Path(out_path)
    if out_path.parent and not out_path.parent.exists():
        raise ConfigError(f"--video: folder {out_path.parent} does not exist")
    try:
        with publishing(out_path, "write the video") as temporary:  # the MP4 appears only when whole
            try:
                # macro_block_size 2: any even size is written as is (H.264 with yuv420p needs even sides).
                writer = imageio.get_writer(temporary, fps=fps, codec="libx264", macro_block_size=2,
                                            ffmpeg_log_level="error", pixelformat="yuv420p")
            except Exception as exc:
                raise ConfigError(f"--video: cannot write {out_path}: {_first_line(exc)}") from None
            try:
                for k, step in enumerate(steps.tolist()):
                    plant.set_configuration(qpos[k])
                    renderer.update_scene(plant.data, camera=camera)
                    add_path(renderer.scene, reference_world, REFERENCE_RGBA)
                    shown = int(np.searchsorted(path_index, step, side="right"))
                    # Slightly thicker than the reference, so the path travelled shows over it.
                    add_path(renderer.scene, platform_world[:shown], PLATFORM_PATH_RGBA, 1.4 * PATH_RADIUS_M)
                    writer.append_data(renderer.render())
                    if progress is not None:
                        progress((k + 1) / len(steps))
            except (OSError, RuntimeError, BrokenPipeError) as exc:  # ffmpeg stopped (a full disk, a vanished folder)
                raise ConfigError(f"--video: writing {out_path} failed: {_first_line(exc)}") from None
            finally:
                try:
                    writer.close()
                except (OSError, RuntimeError) as exc:
                    raise ConfigError(f"--video: writing {out_path} failed: {_first_line(exc)}") from None
    finally:
        renderer.close()
    return out_path, len(steps), time.perf_counter() - started


def _first_line(exc: BaseException) -> str:
    """An exception's first non-empty line, without the temporary file's hidden name (the user named another)."""
    import re

    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    text = lines[0] if lines else type(exc).__name__
    return re.sub(r"\S*/\.[^/\s]*\.[0-9a-f]{8}\.tmp\.\w+", "the video file", text)


def check_video_options(fps: float, width: int, height: int, speed: float) -> None:
    """Raise `ConfigError` unless fps is in (0, `MAX_FPS`], speed positive and the frame size even, in [16, 4096] px."""
    if not (math.isfinite(fps) and 0 < fps <= MAX_FPS):
        raise ConfigError(f"--fps must be a frame rate in (0, {MAX_FPS:g}] frames/s, got {fps!r}")
    if not (math.isfinite(speed) and speed > 0):
        raise ConfigError(f"--speed must be a positive number, got {speed!r}")
    for name, value in (("--width", width), ("--height", height)):
        if not (16 <= value <= MAX_VIDEO_SIDE_PX) or value % 2:
            raise ConfigError(f"{name} must be an even number of pixels in [16, {MAX_VIDEO_SIDE_PX}], got {value}")


def check_video_length(duration_s: float, fps: float, speed: float, width: int, height: int) -> int:
    """The frame count of a video of a log lasting `duration_s`; `ConfigError` above `MAX_VIDEO_FRAMES`
    (with the rendering time it would take), before anything is allocated or rendered."""
    frames = video_frame_count(duration_s, fps, speed)
    if frames > MAX_VIDEO_FRAMES:
        hours = estimated_render_s(frames, width, height) / 3600.0
        raise ConfigError(f"the video would have {frames} frames ({duration_s:.4g} s of log at {fps:g} fps and speed {speed:g}), "
                          f"about {hours:.3g} hours of rendering; at most {MAX_VIDEO_FRAMES} frames: raise --speed or lower --fps")
    return frames


def check_video_destination(path: str | Path) -> Path:
    """Refuse (`ConfigError`/`OutputError`) a video path that could not be written whole, before rendering:
    a suffix ffmpeg would not write H.264 into, a missing or read-only folder, a read-only file, a
    link, a run's file (`deltasim.outputs.check_destination`)."""
    import stat

    from deltasim.outputs import check_destination

    path = Path(path)
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise ConfigError(f"--video {path}: the video is H.264 in an MP4, MOV or MKV file; name it {path.stem}.mp4")
    check_destination(path, what="--video")
    folder = path.parent
    if not folder.is_dir():
        raise ConfigError(f"--video {path}: folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ConfigError(f"--video {path}: cannot write into the folder {folder} (permission denied)")
    if path.exists() and not path.stat().st_mode & (stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH):
        raise ConfigError(f"--video {path} exists and is read-only; deltasim does not replace a file you protected: "
                          "choose another name, or make it writable")
    return path


# -- viewer ------------------------------------------------------------------------------------
def view(run, speed: float = 1.0, robot_dir: str | Path | None = None) -> None:
    """Replay in the MuJoCo viewer at real time × speed; the last pose stays until the window closes.

    Raises
    ------
    ConfigError
        If there is no display the viewer can open (`deltasim.viewer.require_display`), or the speed is not positive.
    """
    if not (math.isfinite(speed) and speed > 0):
        raise ConfigError(f"--speed must be a positive number, got {speed!r}")
    if len(run) == 0:
        raise LogError(f"{run.path}: holds no control step; nothing to replay")
    require_display("render offscreen instead with --video out.mp4")
    plant = _replay_plant(run, robot_dir)
    frame_rate_hz = 60.0
    check_video_length(log_duration_s(run), frame_rate_hz, speed, 640, 480)  # the viewer's poses are computed ahead too
    steps = video_frame_steps(run.time_s, frame_rate_hz, speed, log_duration_s(run))
    if steps[-1] != len(run) - 1:  # end on the last logged pose, which stays until the window closes
        steps = np.append(steps, len(run) - 1)
    qpos = replay_qpos(plant, run.alpha_rad[steps], run.platform_position_mm[steps])
    _, reference_world = path_points_world(plant, run.reference_position_mm)
    with open_viewer(plant.model, plant.data, default_camera(plant)) as viewer:
        with viewer.lock():
            viewer.user_scn.ngeom = 0
            add_path(viewer.user_scn, reference_world, REFERENCE_RGBA)
        start = time.perf_counter()
        while viewer.is_running():
            k = min(int((time.perf_counter() - start) * frame_rate_hz), len(steps) - 1)
            with viewer.lock():
                plant.set_configuration(qpos[k])
            viewer.sync()
            time.sleep(1.0 / frame_rate_hz)


# -- info and metrics --------------------------------------------------------------------------
def _compact(value) -> str:
    return json.dumps(value, separators=(", ", ": "), sort_keys=True)


def format_info(run) -> str:
    """Human-readable description of a log (a `LogSummary` or a `RunLog`): status, duration, run
    identity, channels."""
    meta = run.metadata if isinstance(run.metadata, dict) else {}
    n = len(run)
    lines = [f"log:         {run.path}"]
    lines.append("status:      complete" if run.complete else f"status:      INCOMPLETE: {run.reason}")
    if n:
        first, last = _span(run)
        lines.append(f"duration:    {log_duration_s(run):.3f} s ({n} steps, t = {first:.3f} to {last:.3f} s)")
    else:
        lines.append("duration:    0 s (no control step logged)")
    if run.end_time_s is not None:
        lines.append(f"end time:    {run.end_time_s:.3f} s (from the status record)")
    trajectory = meta.get("trajectory")
    if isinstance(trajectory, dict) and trajectory.get("kind") == "sampled":
        lines.append(f"trajectory:  {trajectory.get('name', '?')} ({trajectory.get('samples', '?')} samples of {trajectory.get('space', '?')} "
                     f"{trajectory.get('interpolation', '?')}-interpolated from {trajectory.get('file', '?')}, sha256 {str(trajectory.get('sha256', ''))[:16]})")
    elif isinstance(trajectory, dict):
        waypoints = trajectory.get("waypoints_mm") or trajectory.get("waypoints_m") or []
        lines.append(f"trajectory:  {trajectory.get('name', '?')} ({len(waypoints)} waypoints)")
    for label, key in (("run", "run"), ("controller", "controller"), ("fopid D", "fopid_derivative"),
                       ("gains from", "gains_source"), ("gains", "gains"), ("parameters", "parameters"),
                       ("scenario", "scenario"), ("seed", "seed"), ("period", "control_period_s"),
                       ("versions", "versions")):
        if key in meta:
            value = meta[key]
            text = _compact(value) if isinstance(value, (dict, list)) else str(value)
            if key == "parameters" and isinstance(value, dict):
                text = f"{value.get('source', value.get('model', '?'))} ({value.get('model', '?')} model)"
            if key == "control_period_s":
                text += " s"
            lines.append(f"{label + ':':<12} {text}")
    lines.append("channels:")
    width = max((len(t) for t in run.channels), default=0)
    for topic, (schema, count) in run.channels.items():
        lines.append(f"  {topic:<{width}}  {schema:<28} {count} messages")
    return "\n".join(lines)


def compare_indexes(replayed: dict, recorded: dict, rtol: float = METRICS_RELATIVE_TOLERANCE) -> list[str]:
    """Entries of two index tables that differ by more than `rtol` (relative), as text lines."""
    problems = []
    for index in sorted(set(replayed) | set(recorded)):
        a, b = replayed.get(index, {}), recorded.get(index, {})
        for signal in sorted(set(a) | set(b)):
            if signal not in a or signal not in b:
                problems.append(f"{index}.{signal}: only in {'the log' if signal in a else 'the metrics file'}")
                continue
            x, y = float(a[signal]), float(b[signal])
            if not (x == y or abs(x - y) <= rtol * max(abs(x), abs(y))):
                problems.append(f"{index}.{signal}: log {x!r} vs metrics file {y!r}")
    return problems


def replayed_indexes(run) -> dict[str, dict[str, float]]:
    """Eq. (43)-(46) recomputed from a log (`deltasim.metrics.indexes_from_log`).

    Raises
    ------
    LogError
        If the log holds no control step, or a channel is not finite.
    """
    from deltasim.metrics import indexes_from_log

    if len(run) == 0:
        raise LogError(f"{run.path}: holds no control step; no index to compute")
    return indexes_from_log(run)


def metrics_file_for(log_path: str | Path) -> Path:
    """The metrics file beside a run's log (complete or partial: `deltasim.runfiles.RunFiles`)."""
    from deltasim.runfiles import RunFiles

    return RunFiles.of_log(log_path).metrics_of(log_path)


def read_recorded_indexes(path: str | Path) -> dict | None:
    """The ``indexes`` of a metrics file; None if there is no such file.

    Raises
    ------
    ConfigError
        If the file exists but is not a metrics file.
    """
    from deltasim.runfiles import read_metrics_file

    document = read_metrics_file(path)
    if document is None:
        return None
    if not isinstance(document.get("indexes"), dict):
        raise ConfigError(f"{path}: not a metrics file (no 'indexes' object)")
    return document["indexes"]
