"""The log written by a forked child (`deltasim.runlog`): the same file as in-process, the child's
errors raised in the loop, a killed loop's blocks kept, Ctrl-C's reason recorded."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from deltasim.effects import Delay, Quantisation, SensorNoise
from deltasim.errors import DivergenceError, LogError
from deltasim.logs import RunLogWriter, read_run
from deltasim.record import BodyPoses, StepRecord, is_shared, shared_empty
from deltasim.runlog import open_run_log
from deltasim.scenarios import Scenario, compose
from deltasim.simulate import BLOCK_STEPS, RunConfig, simulate
from deltasim.trajectory import TrajectorySpec

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the log child is forked on Linux only")

SHORT = TrajectorySpec(name="short", waypoints_m=((0, 0, 0.36), (0, 0, 0.42), (0.06, 0, 0.42)))  # 1829 steps
PLUGIN = str(Path(__file__).resolve().parent / "plugins" / "controllers.py")
BOOM = compose("disturbance").with_parameters(disturbance={"start_s": 0.5, "amplitude_nm": 1e9})


def _both(tmp_path, config):
    """Run `config` with the log in this process and in a child; (result or error) and log bytes of each."""
    out = {}
    for in_child in (False, True):
        path = tmp_path / f"{in_child}" / "run.mcap"
        path.parent.mkdir()
        try:
            outcome = simulate(config, log_path=path, log_in_child=in_child)
        except DivergenceError as exc:
            outcome = str(exc)
        written = path if path.exists() else path.with_name("run.partial.mcap")
        out[in_child] = outcome, written.name, written.read_bytes()
    return out


@pytest.mark.parametrize("case", ["nominal", "noise", "stops", "diverges"])
def test_the_child_writes_the_in_process_log_byte_for_byte(tmp_path, case):
    config = {
        "nominal": RunConfig(SHORT, "fopid"),
        "noise": RunConfig(SHORT, "iopid", scenario=Scenario("sensors", noise=SensorNoise(0.1), quantisation=Quantisation(4096),
                                                              delay=Delay(2)), seed=3),
        "stops": RunConfig(SHORT, f"{PLUGIN}:Constant", controller_args='{"torque_nm": [3, 3, 3]}'),  # events on /events
        "diverges": RunConfig(SHORT, "iopid", scenario=BOOM),  # closed incomplete, with the reason
    }[case]
    both = _both(tmp_path, config)
    here, child = both[False], both[True]
    assert here[1:] == child[1:]  # the same name (published or partial) and the same bytes
    if case == "diverges":
        assert here[0] == child[0] and "diverged at t = " in child[0]
        assert child[1] == "run.partial.mcap" and not read_run(tmp_path / "True" / child[1]).complete
    else:
        assert np.array_equal(here[0].series["torque_nm"], child[0].series["torque_nm"])
        assert child[0].series.shared and not here[0].series.shared


def test_the_child_s_error_opening_the_log_is_raised_in_the_loop(tmp_path):
    blocked = tmp_path / "file"
    blocked.write_text("")  # a file where the log's folder should be
    errors = []
    for in_child in (False, True):
        with pytest.raises(OSError) as caught:
            simulate(RunConfig(SHORT, "fopid"), log_path=blocked / "run.mcap", log_in_child=in_child)
        errors.append((type(caught.value), str(caught.value)))
    assert errors[0] == errors[1]


def test_a_write_failure_in_the_child_stops_the_run_and_keeps_the_log_readable(tmp_path, monkeypatch):
    written = []

    def failing(self, rows):  # the child inherits this at the fork
        if len(written) == 3:
            raise LogError(f"{self.partial_path}: writing failed: No space left on device")
        written.append(len(rows["time_s"]))
        original(self, rows)

    original = RunLogWriter.write_steps
    monkeypatch.setattr(RunLogWriter, "write_steps", failing)
    with pytest.raises(LogError, match="No space left on device"):
        simulate(RunConfig(SHORT, "fopid"), log_path=tmp_path / "run.mcap", log_in_child=True)
    run = read_run(tmp_path / "run.partial.mcap")
    assert not run.complete and len(run) == 3 * BLOCK_STEPS
    assert "No space left on device" in run.reason


KILLED = """
import os, signal, sys
from deltasim.simulate import RunConfig, simulate
from deltasim.trajectory import TrajectorySpec
short = TrajectorySpec(name="short", waypoints_m=((0, 0, 0.36), (0, 0, 0.42), (0.06, 0, 0.42)))
n = round(short.duration_s * 1000) + 1
def progress(fraction):
    if fraction > 0.5:
        print(round(fraction * n), flush=True)  # the steps handed to the child so far
        os.{how}
simulate(RunConfig(short, "fopid"), log_path=sys.argv[1], progress=progress, log_in_child=True)
"""


def test_a_killed_loop_leaves_every_block_it_sent_unclosed(tmp_path):
    path = tmp_path / "run.mcap"
    proc = subprocess.run([sys.executable, "-c", KILLED.format(how="kill(os.getpid(), signal.SIGKILL)"), str(path)],
                          capture_output=True, text=True, timeout=120)  # returns once the child closed stderr too
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    sent = int(proc.stdout.split()[-1])
    run = read_run(tmp_path / "run.partial.mcap")
    assert "never closed" in run.reason
    assert len(run) == sent  # an in-process writer would have lost up to two flush periods


def test_ctrl_c_reaches_the_loop_not_the_child_and_the_log_says_why(tmp_path):
    # SIGINT to the whole process group, as a terminal's Ctrl-C: the child ignores it, the loop
    # stops and has the child close the log with the reason
    path = tmp_path / "run.mcap"
    proc = subprocess.run([sys.executable, "-c", KILLED.format(how="killpg(0, signal.SIGINT)"), str(path)],
                          capture_output=True, text=True, timeout=120, start_new_session=True,
                          preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # a suite run in the background inherits SIGINT ignored
    assert proc.returncode == -signal.SIGINT and "KeyboardInterrupt" in proc.stderr  # Python's exit on Ctrl-C
    sent = int(proc.stdout.split()[-1])
    run = read_run(tmp_path / "run.partial.mcap")
    assert not run.complete and "KeyboardInterrupt" in run.reason
    assert len(run) == sent


def test_a_child_is_forked_only_from_a_single_threaded_process():
    # in a fresh interpreter (this one may have threads): a fork copies one thread, and another
    # thread's locks could stay held in the child forever
    code = ("import threading; from deltasim.runlog import can_fork; alone = can_fork(); stop = threading.Event(); "
            "t = threading.Thread(target=stop.wait); t.start(); print(alone, can_fork()); stop.set(); t.join()")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60).stdout.split()
    assert out == [str(len(os.sched_getaffinity(0)) >= 2), "False"]


def test_a_child_needs_the_record_in_shared_memory(tmp_path):
    t = np.arange(10) * 1e-3
    assert is_shared(shared_empty((4, 3))[1:]) and not is_shared(np.empty(3))
    with pytest.raises(ValueError, match="shared memory"):
        open_run_log(tmp_path / "x.mcap", {}, StepRecord.allocate(t), BodyPoses.allocate(10, 2, 5), in_child=True)
    assert StepRecord.allocate(t, shared=True).shared


def test_body_poses_rows_are_the_sampled_steps():
    poses = BodyPoses.allocate(steps=45, nbody=2, every_steps=20)
    assert poses.xpos_m.shape == (3, 2, 3) and np.isnan(poses.xquat).all()
    steps, xpos, _ = poses.between(15, 41)
    assert steps.tolist() == [20, 40] and xpos.shape == (2, 2, 3)
    assert poses.between(21, 40)[0].tolist() == []
    assert json.dumps(poses.steps().tolist()) == "[0, 20, 40]"
