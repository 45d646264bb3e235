"""MuJoCo's viewer, for real, under Xvfb: ``deltasim replay --view`` and ``deltasim run --view``
open a window whose screenshot shows the robot, and end cleanly; without a usable display both
say so in one line (exit 2), with no GLFW noise and no MUJOCO_LOG.TXT.

Ground truth: the same scene rendered offscreen by MuJoCo (EGL) with the same camera, with and
without the robot's visual geoms. Where those two renders differ (the robot's silhouette), at
least 80 % of the screenshot's pixels must be nearer the render with the robot than the one
without, and their mean distance to it under half that to the empty scene (the window is drawn
by GLX with multisampling, the renders by EGL: both Mesa, not bit-equal; thin rods differ by a
pixel). Measured here: 91-92 % and 0.15.
Xvfb writes its screen to a file (``-fbdir``, XWD format), read here with numpy.
"""

import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest

from deltasim.replay import add_path, offscreen_renderer, path_points_world, replay_qpos
from deltasim.simulate import RunConfig, simulate
from deltasim.trajectory import TrajectorySpec
from deltasim.viewer import default_camera

pytestmark = pytest.mark.skipif(shutil.which("Xvfb") is None, reason="Xvfb is missing (Debian: apt-get install xvfb)")

SHORT = TrajectorySpec(name="short", waypoints_m=((0.0, 0.0, 0.36), (0.06, 0.0, 0.40)))
SCREEN = (800, 600)


def read_xwd(path) -> np.ndarray:
    """The RGB pixels of an XWD file (X Window Dump, as Xvfb's -fbdir writes it: 24-bit TrueColor in 32-bit pixels)."""
    raw = Path(path).read_bytes()
    header = struct.unpack(">25I", raw[:100])
    header_size, _, _, _, width, height = header[:6]
    byte_order, bits_per_pixel, bytes_per_line, ncolors = header[7], header[11], header[12], header[19]
    assert bits_per_pixel == 32
    offset = header_size + 12 * ncolors
    pixels = np.frombuffer(raw, np.uint8, count=height * bytes_per_line, offset=offset).reshape(height, bytes_per_line)
    pixels = pixels[:, : 4 * width].reshape(height, width, 4)
    return pixels[..., [2, 1, 0]] if byte_order == 0 else pixels[..., [1, 2, 3]]  # LSB first: B, G, R, pad


@pytest.fixture
def xvfb(tmp_path_factory):  # one per test: a closed window's pixels would stay on the screen
    folder = tmp_path_factory.mktemp("xvfb")
    for number in range(90, 140):
        if not Path(f"/tmp/.X11-unix/X{number}").exists() and not Path(f"/tmp/.X{number}-lock").exists():
            break
    process = subprocess.Popen(["Xvfb", f":{number}", "-screen", "0", f"{SCREEN[0]}x{SCREEN[1]}x24", "-fbdir", str(folder), "-nolisten", "tcp"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 10
    while not Path(f"/tmp/.X11-unix/X{number}").exists():
        assert process.poll() is None and time.monotonic() < deadline, "Xvfb did not start"
        time.sleep(0.05)
    yield f":{number}", folder / "Xvfb_screen0"
    process.terminate()
    process.wait(10)


def window_shot(screen_file, timeout_s=30.0) -> np.ndarray:
    """The viewer's window (the non-black rectangle of the screen), once something is drawn in it."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        screen = read_xwd(screen_file)
        lit = np.argwhere(screen.max(axis=2) > 0)
        if len(lit) > 1000:
            (y0, x0), (y1, x1) = lit.min(axis=0), lit.max(axis=0)
            return screen[y0:y1 + 1, x0:x1 + 1].astype(int)
        time.sleep(0.2)
    raise AssertionError("no window was drawn")


def render(plant, qpos, width, height, with_robot, path_mm=None) -> np.ndarray:
    plant.set_configuration(qpos)
    option = mujoco.MjvOption()
    option.geomgroup[2] = int(with_robot)  # the robot's visual meshes are in group 2
    renderer = offscreen_renderer(plant.model, width, height)
    try:
        renderer.update_scene(plant.data, default_camera(plant), scene_option=option)
        if path_mm is not None:
            from deltasim.replay import REFERENCE_RGBA

            add_path(renderer.scene, path_points_world(plant, path_mm)[1], REFERENCE_RGBA)
        return renderer.render().astype(int)
    finally:
        renderer.close()


def assert_shows_the_robot(shot, plant, qpos, path_mm=None):
    height, width = shot.shape[:2]
    robot = render(plant, qpos, width, height, True, path_mm)
    empty = render(plant, qpos, width, height, False, path_mm)
    silhouette = np.abs(robot - empty).sum(axis=2) > 60
    assert silhouette.mean() > 0.02, "the robot covers too little of the view to judge"
    to_robot, to_empty = np.abs(shot - robot).sum(axis=2)[silhouette], np.abs(shot - empty).sum(axis=2)[silhouette]
    share = (to_robot < to_empty).mean()
    assert share >= 0.8, f"only {share:.0%} of the robot's pixels look like the robot"
    assert to_robot.mean() < 0.5 * to_empty.mean(), (to_robot.mean(), to_empty.mean())


def _sigint_as_a_terminal_gives_it():
    """preexec_fn: SIGINT at its default in the child (a suite started in the background by a
    non-interactive shell has SIGINT ignored, and a child would inherit that)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _deltasim(display, *args, cwd):
    env = {**os.environ, "DISPLAY": display, "PYTHONUNBUFFERED": "1"}
    env.pop("MUJOCO_GL", None)
    return subprocess.Popen([sys.executable, "-m", "deltasim.cli", *args], cwd=cwd, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, preexec_fn=_sigint_as_a_terminal_gives_it)


@pytest.mark.slow(12)
def test_replay_view_shows_the_robot_and_ends_on_ctrl_c(xvfb, tmp_path):
    display, screen_file = xvfb
    log = tmp_path / "short.mcap"
    result = simulate(RunConfig(SHORT), log_path=log)
    process = _deltasim(display, "replay", str(log), "--view", "--speed", "4", cwd=tmp_path)
    try:
        window_shot(screen_file)
        time.sleep(2.5)  # the 0.93 s run at 4x is over: the last pose stays
        shot = window_shot(screen_file)
    finally:
        process.send_signal(signal.SIGINT)
        _out, err = process.communicate(timeout=30)
    assert process.returncode == 130, err
    assert err.strip().count("\n") == 0 and "interrupted" in err, err
    from deltasim.plant import DeltaPlant

    plant = DeltaPlant()
    r = result.series
    qpos = replay_qpos(plant, r.alpha_rad[-1:], r.platform_position_mm[-1:])[0]
    assert_shows_the_robot(shot, plant, qpos, r.reference_position_mm)
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


@pytest.mark.slow(10)
def test_run_view_shows_the_running_robot_and_closes_at_the_end(xvfb, tmp_path):
    display, screen_file = xvfb
    hold = tmp_path / "hold.json"  # rests at home for 3 s, then a short move
    hold.write_text(json.dumps({"name": "hold", "waypoints_mm": [[0, 0, 360], [20, 0, 370]], "start_time_s": 3.0}))
    process = _deltasim(display, "run", "--traj", str(hold), "--view", "--realtime", "--quiet", "--out", str(tmp_path), cwd=tmp_path)
    try:
        window_shot(screen_file)
        time.sleep(0.5)
        shot = window_shot(screen_file)
        _out, err = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 0, err
    assert "Traceback" not in err and "GLFW" not in err, err
    from deltasim.logs import read_run
    from deltasim.plant import DeltaPlant

    run = read_run(tmp_path / "hold_fopid.mcap")
    assert run.complete
    plant = DeltaPlant()
    qpos = replay_qpos(plant, run.alpha_rad[:1], run.platform_position_mm[:1])[0]  # at rest at home while shot
    assert_shows_the_robot(shot, plant, qpos)
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


@pytest.mark.parametrize("display", ["", ":57"], ids=["unset", "no-server"])
def test_without_a_usable_display_the_viewer_is_one_line_and_exit_2(tmp_path, display):
    if display and Path(f"/tmp/.X11-unix/X{display[1:]}").exists():
        pytest.skip(f"display {display} exists here")
    log = tmp_path / "short.mcap"
    simulate(RunConfig(SHORT), log_path=log)
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "MUJOCO_GL")}
    if display:
        env["DISPLAY"] = display
    for args in (["replay", str(log), "--view"], ["run", "--traj", "T1", "--view", "--out", str(tmp_path / "runs")]):
        done = subprocess.run([sys.executable, "-m", "deltasim.cli", *args], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
        assert done.returncode == 2, done.stderr
        assert done.stderr.strip().count("\n") == 0 and "display" in done.stderr, done.stderr
        assert "GLFW" not in done.stderr and done.stdout == ""
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    assert not (tmp_path / "runs").exists()  # nothing was started
