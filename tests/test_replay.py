"""`deltasim replay`: video frame count and size, metrics equal to the run's, info, bad input."""

import json
import math
import re

import mujoco
import numpy as np
import pytest
from mcap.writer import Writer

from deltasim.cli import ExitCode, main
from deltasim.logs import CHANNEL_SCHEMAS, read_run
from deltasim.metrics import indexes_from_log
from deltasim.plant import DeltaPlant
from deltasim.replay import (
    compare_indexes,
    log_duration_s,
    replay_qpos,
    video_frame_count,
    video_frame_steps,
)
from deltasim.simulate import RunConfig, simulate, write_metrics
from deltasim.trajectory import TrajectorySpec

SHORT = TrajectorySpec(name="short", waypoints_m=((0.0, 0.0, 0.36), (0.06, 0.0, 0.40)))


@pytest.fixture(scope="module")
def run_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("replay")
    log = folder / "short_fopid.mcap"
    result = simulate(RunConfig(SHORT, seed=11), log_path=log)
    metrics = write_metrics(result, folder / "short_fopid.metrics.json")
    return log, metrics, result


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err and err.count("\n") == 0, err
    assert "Traceback" not in err
    return err


@pytest.mark.parametrize("duration_s, fps, speed, frames", [
    (1.0, 10, 1.0, 10),    # exactly 10 frame periods: no extra frame
    (0.988, 30, 1.0, 30),  # ceil(29.64)
    (1.0, 10, 2.0, 5),     # twice as fast: half the frames
    (1.0, 10, 0.5, 20),
    (0.0005, 30, 1.0, 1),  # at least one frame
])
def test_frame_count(duration_s, fps, speed, frames):
    assert video_frame_count(duration_s, fps, speed) == frames


def test_frames_show_the_step_at_their_time():
    t_s = np.arange(1000) * 1e-3
    steps = video_frame_steps(t_s, fps=10, speed=2.0, duration_s=1.0)
    assert steps.tolist() == [0, 200, 400, 600, 800]


def test_replay_pose_matches_the_logged_platform(run_files):
    # FK of the logged angles, loops closed: the model's platform is where MuJoCo had it
    log, _, _ = run_files
    run = read_run(log)
    plant = DeltaPlant()
    index = np.array([0, len(run) // 2, len(run) - 1])
    qpos = replay_qpos(plant, run.alpha_rad[index], run.platform_position_mm[index])
    for row, i in zip(qpos, index):
        plant.data.qpos[:] = row
        mujoco.mj_forward(plant.model, plant.data)
        np.testing.assert_allclose(plant.platform_position_m() * 1e3, run.platform_position_mm[i], atol=1e-3)  # mm
        np.testing.assert_allclose(plant.alpha_rad(), run.alpha_rad[i], atol=1e-9)


def test_video_has_the_expected_frame_count_and_size(tmp_path, run_files, capsys):
    import imageio.v3 as iio

    log, _, _ = run_files
    out = tmp_path / "short.mp4"
    assert main(["replay", str(log), "--video", str(out), "--fps", "10", "--width", "64", "--height", "48"]) == 0
    frames = iio.imread(out, index=None)
    expected = math.ceil(log_duration_s(read_run(log)) * 10 - 1e-9)
    assert expected == 10  # ~930 steps of 1 ms
    assert frames.shape == (expected, 48, 64, 3)
    assert frames.std() > 5  # not a blank picture
    printed = capsys.readouterr()
    assert "10 frames" in printed.out
    # the frame count and a time estimate up front, before any rendering (stderr: a progress line)
    assert re.search(r"^deltasim: rendering 10 frames \(64x48\); about \d+ s with software rendering$", printed.err, re.M)


def test_metrics_from_the_log_equal_the_run_s(run_files, capsys):
    log, metrics, result = run_files
    replayed = indexes_from_log(read_run(log))
    recorded = json.loads(metrics.read_text())["indexes"]
    assert compare_indexes(replayed, recorded) == []  # relative 1e-12
    for index, signals in result.indexes.items():
        for signal, value in signals.items():
            assert replayed[index][signal] == value  # in fact bit-for-bit: the floats round-trip
    assert main(["replay", str(log), "--metrics"]) == 0
    out = capsys.readouterr().out
    assert "global_tracking_norm" in out and "matches" in out


def test_metrics_mismatch_is_reported(tmp_path, run_files, capsys):
    log, metrics, _ = run_files
    copy = tmp_path / log.name
    copy.write_bytes(log.read_bytes())
    doc = json.loads(metrics.read_text())
    doc["indexes"]["rmse_position"]["x"] *= 1 + 1e-9
    (tmp_path / metrics.name).write_text(json.dumps(doc))
    assert main(["replay", str(copy), "--metrics"]) == 1
    assert "DIFFERS" in capsys.readouterr().out


def test_info_describes_the_run(run_files, capsys):
    log, _, _ = run_files
    assert main(["replay", str(log), "--info"]) == 0
    out = capsys.readouterr().out
    assert "status:      complete" in out
    n = len(read_run(log))
    assert 900 < n < 1000 and f"duration:    {n / 1000:.3f} s ({n} steps" in out
    assert "controller:  fopid" in out and "seed:        11" in out and '"kp": 2861.0' in out
    assert '"condition": "nominal"' in out
    for line in ("/state", "/tf", "/scene"):
        assert line in out
    assert f"foxglove.FrameTransforms     {math.ceil(n / 20)} messages" in out  # 50 Hz


def test_plot_writes_the_figures(tmp_path, run_files, capsys):
    log, _, _ = run_files
    assert main(["replay", str(log), "--plot", "--out", str(tmp_path)]) == 0
    for fig in ("tracking", "spatial_error", "joint_error", "torque"):
        assert (tmp_path / f"short_fopid_{fig}.png").stat().st_size > 1000


def test_truncated_log_replays_what_it_holds(tmp_path, run_files, capsys):
    log, _, _ = run_files
    data = log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    assert main(["replay", str(cut), "--info", "--metrics"]) == 0
    captured = capsys.readouterr()
    assert "incomplete" in captured.err and captured.err.count("\n") == 1
    assert "status:      INCOMPLETE" in captured.out and "truncated at byte" in captured.out
    steps = len(read_run(cut))
    assert 0 < steps < len(read_run(log)) and f"({steps} steps" in captured.out


def test_without_a_display_the_viewer_points_to_video(monkeypatch, run_files, capsys):
    log, _, _ = run_files
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["replay", str(log)]) == ExitCode.INPUT
    assert "--video" in _one_line_error(capsys)


def test_not_an_mcap_file(tmp_path, capsys):
    path = tmp_path / "notes.mcap"
    path.write_text("t,alpha\n0,0\n")
    assert main(["replay", str(path), "--info"]) == ExitCode.INPUT
    assert "not an MCAP file" in _one_line_error(capsys)


def test_missing_file(tmp_path, capsys):
    assert main(["replay", str(tmp_path / "nope.mcap"), "--info"]) == ExitCode.INPUT
    assert "no such file" in _one_line_error(capsys)


def test_corrupted_log(tmp_path, run_files, capsys):
    from mcap.reader import make_reader

    log, _, _ = run_files
    data = bytearray(log.read_bytes())
    with open(log, "rb") as f:
        start = make_reader(f).get_summary().chunk_indexes[0].chunk_start_offset
    data[start + 200:start + 216] = b"\xff" * 16
    path = tmp_path / "corrupted.mcap"
    path.write_bytes(bytes(data))
    assert main(["replay", str(path), "--metrics"]) == ExitCode.INPUT
    assert "corrupted" in _one_line_error(capsys)


def test_log_without_the_step_channels(tmp_path, capsys):
    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        name, schema = CHANNEL_SCHEMAS["/state"]
        sid = writer.register_schema(name, "jsonschema", json.dumps(schema).encode())
        writer.register_channel("/state", "json", sid)
        writer.finish()
    assert main(["replay", str(path), "--video", str(tmp_path / "x.mp4")]) == ExitCode.INPUT
    err = _one_line_error(capsys)
    assert "missing required channels /reference, /control" in err


@pytest.mark.parametrize("option, value", [("--width", "63"), ("--fps", "0"), ("--speed", "-1"), ("--height", "10000")])
def test_bad_video_options(tmp_path, run_files, capsys, option, value):
    log, _, _ = run_files
    assert main(["replay", str(log), "--video", str(tmp_path / "x.mp4"), option, value]) == ExitCode.INPUT
    assert option in _one_line_error(capsys)


def test_headless_video_from_the_command_line_without_mujoco_gl(tmp_path, run_files):
    # The console script imports mujoco (through other commands) before replay can set
    # MUJOCO_GL; rendering must still pick EGL when there is no display.
    import os
    import subprocess
    import sys

    log, _, _ = run_files
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY", "PYOPENGL_PLATFORM")}
    out = tmp_path / "cli.mp4"
    proc = subprocess.run([sys.executable, "-m", "deltasim.cli", "replay", str(log), "--video", str(out), "--fps", "5",
                           "--width", "32", "--height", "32", "--speed", "4"], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr
    assert "2 frames" in proc.stdout  # ceil(~0.93 s * 5 fps / 4)


class _FakeViewer:
    """Stands in for mujoco.viewer's passive handle (no display here): records what each sync shows."""

    def __init__(self, model, data, frames):
        self.model, self.data, self.frames_left = model, data, frames
        self.user_scn = mujoco.MjvScene(model, maxgeom=5000)
        self.cam = mujoco.MjvCamera()
        self.shown = []

    def close(self):
        self.frames_left = 0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def is_running(self):
        return self.frames_left > 0

    def lock(self):
        import contextlib

        return contextlib.nullcontext()

    def sync(self):
        self.frames_left -= 1
        self.shown.append(self.data.qpos.copy())


def test_viewer_mode_drives_the_model_from_the_log(monkeypatch, run_files):
    # the viewer loop with a fake window: it draws the reference path, poses the model from the
    # logged joint angles, and ends on the last logged pose (platform within 1e-9 m of the log)
    import mujoco.viewer

    log, _, result = run_files
    created = {}

    def launch_passive(model, data, **options):
        created["viewer"] = _FakeViewer(model, data, frames=400)
        return created["viewer"]

    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setattr("deltasim.viewer.require_display", lambda alternative="": None)  # the fake window needs no X server
    monkeypatch.setattr("deltasim.replay.require_display", lambda alternative="": None)
    monkeypatch.setattr(mujoco.viewer, "launch_passive", launch_passive)
    monkeypatch.setattr("time.sleep", lambda s: None)
    # a fast clock: 1/60 s of replay per frame, so 400 frames cover the 1.3 s run at 10x speed
    ticks = iter(np.arange(0, 1e6, 1.0 / 60.0))
    monkeypatch.setattr("time.perf_counter", lambda: next(ticks))
    assert main(["replay", str(log), "--speed", "10"]) == 0
    viewer = created["viewer"]
    assert viewer.user_scn.ngeom > 10  # the reference path
    plant = DeltaPlant()
    platform = plant.model.body("platform").id
    qadr = plant.model.jnt_qposadr[plant.model.joint("platform").id]
    from deltasim.geometry import world_to_base

    shown_mm = np.array([world_to_base(plant.geometry, q[qadr:qadr + 3]) * 1e3 for q in viewer.shown])
    logged_mm = result.series["platform_position_mm"]
    # every frame shows a logged pose (the FK of the logged angles: within 0.01 mm of MuJoCo's
    # logged platform), in time order, ending on the last one
    nearest = [int(np.argmin(np.linalg.norm(logged_mm - p, axis=1))) for p in shown_mm]
    assert all(np.linalg.norm(logged_mm[i] - p) < 0.01 for i, p in zip(nearest, shown_mm))
    assert nearest == sorted(nearest) and nearest[-1] == len(logged_mm) - 1
    assert len(set(nearest)) > 5  # it moved
    assert platform > 0
