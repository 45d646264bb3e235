"""Live streaming to Foxglove: a WebSocket client written from the protocol's specification
(tests/foxglove_ws_client.py, not foxglove-sdk) subscribes to the run's server; every message
that arrives must decode and equal the log's message of the same channel and time, the step
channels must arrive whole from the first message received to the end, and the latched /scene
and /metadata must reach a client that subscribed late.

Ground truth: the MCAP log the same run wrote (read with the `mcap` package), Foxglove's
vendored JSON schemas for /tf and /scene.
"""

import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
import time

import jsonschema
import numpy as np
import pytest
from foxglove_ws_client import listen
from mcap.reader import make_reader

from deltasim.errors import ConfigError
from deltasim.foxglove import foxglove_schema
from deltasim.live import LATCHED_TOPICS, LiveAddress, LiveStream
from deltasim.logs import read_run
from deltasim.pacing import RealTimePacer
from deltasim.simulate import RunConfig, simulate
from deltasim.trajectory import TrajectorySpec

if importlib.util.find_spec("foxglove") is None:  # not imported here: the log-child test needs a process without it
    pytest.skip("the live extra (foxglove-sdk) is not installed", allow_module_level=True)

SHORT = TrajectorySpec(name="short", waypoints_m=((0.0, 0.0, 0.36), (0.06, 0.0, 0.40)))  # ~0.93 s
TOPICS = ("/reference", "/state", "/control", "/metadata", "/events", "/tf", "/scene")
STEP_TOPICS = ("/reference", "/state", "/control")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def log_messages(path) -> dict[str, dict[int, list[bytes]]]:
    """topic -> log time (ns) -> payloads, from the log itself."""
    out: dict[str, dict[int, list[bytes]]] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            out.setdefault(channel.topic, {}).setdefault(message.log_time, []).append(message.data)
    return out


def check_against_log(received, log_path):
    """Every received message equals the log's; step channels whole from the first one received."""
    assert received.error is None, received.error
    advertised = {c["topic"]: c for c in received.channels.values()}
    assert set(advertised) == set(TOPICS)
    for channel in advertised.values():
        assert channel["encoding"] == "json" and channel["schemaEncoding"] == "jsonschema"
        json.loads(channel["schema"])  # the JSON schema the log stores too
    assert "time" in received.server_info["capabilities"]
    log = log_messages(log_path)
    for topic, t, payload in received.messages:
        assert t in log[topic], (topic, t)
        document = json.loads(payload)  # decodes
        assert any(json.loads(d) == document for d in log[topic][t]), (topic, t)
    got = received.by_topic()
    for topic in STEP_TOPICS:
        times = [t for t, _ in got[topic]]
        expected = sorted(log[topic])
        assert times == expected[expected.index(times[0]):], f"{topic}: not every step from the first received"
        assert len(times) >= 0.5 * len(expected), f"{topic}: only {len(times)} of {len(expected)} steps arrived"
    tf_times = [t for t, _ in got["/tf"]]
    expected_tf = sorted(log["/tf"])
    assert tf_times == expected_tf[expected_tf.index(tf_times[0]):]
    for topic in LATCHED_TOPICS:  # sent on subscription even when the client came late
        assert got.get(topic), topic
    scene = foxglove_schema("foxglove.SceneUpdate")
    jsonschema.validate(json.loads(got["/scene"][0][1]), scene)
    frames = foxglove_schema("foxglove.FrameTransforms")
    jsonschema.validate(json.loads(got["/tf"][0][1]), frames)
    assert received.times_ns == sorted(received.times_ns)
    assert received.times_ns[-1] == max(log["/state"])  # the server's clock ends at the last step


@pytest.mark.parametrize("in_child, paced", [(True, False), (False, False), (False, True)], ids=["log-child", "in-process", "paced"])
def test_live_messages_equal_the_log(tmp_path, in_child, paced):
    if in_child:  # first: foxglove-sdk, once loaded here, keeps the log in this process (`open_run_log`)
        assert "foxglove._foxglove_py" not in sys.modules
    port = free_port()
    thread, received = listen(f"ws://127.0.0.1:{port}")
    waited = []

    def first_block(fraction):  # the run waits, once, for the client to subscribe
        if not waited:
            waited.append(received.subscribed.wait(20))
            time.sleep(0.3)

    path = tmp_path / "short.mcap"
    simulate(RunConfig(SHORT), log_path=path, progress=first_block, log_in_child=in_child,
             live=LiveStream(LiveAddress("127.0.0.1", port), paced))
    assert ("foxglove._foxglove_py" in sys.modules) is not in_child  # the server ran where it was asked to
    thread.join(20)
    assert waited == [True] and received.closed.is_set()  # the server closed at the end of the run
    check_against_log(received, path)
    # the client subscribed during the first block: at most the first two blocks are missing
    assert len(received.by_topic()["/state"]) >= len(read_run(path)) - 200


def test_live_address_parsing_and_checks():
    assert LiveAddress.parse(None) == LiveAddress("127.0.0.1", 8765)
    assert LiveAddress.parse("9000") == LiveAddress("127.0.0.1", 9000)
    assert LiveAddress.parse("0.0.0.0:9001") == LiveAddress("0.0.0.0", 9001)
    assert LiveAddress.parse("[::1]:9002") == LiveAddress("::1", 9002)
    assert LiveAddress.parse("localhost") == LiveAddress("localhost", 8765)
    assert LiveAddress("127.0.0.2").is_loopback and LiveAddress("::1").is_loopback
    assert not LiveAddress("0.0.0.0").is_loopback
    for bad in ("host:port", "1.2.3.4:70000", "[::1"):
        with pytest.raises(ConfigError):
            LiveAddress.parse(bad)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        with pytest.raises(ConfigError, match="cannot listen"):
            LiveAddress("127.0.0.1", taken.getsockname()[1]).check_available()


def test_realtime_pacer_keeps_to_the_wall_clock():
    pacer = RealTimePacer(duration_s=0.5)
    started = time.perf_counter()
    for k in range(1, 6):
        pacer(k / 5)  # blocks of 0.1 s
    elapsed = time.perf_counter() - started
    # the first block sets the clock: the other four take 0.4 s of wall time (scheduler: +50 ms)
    assert 0.4 - 1e-3 <= elapsed <= 0.45


def _sigint_as_a_terminal_gives_it():
    """preexec_fn: SIGINT at its default in the child (a suite started in the background by a
    non-interactive shell has SIGINT ignored, and a child would inherit that)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _deltasim(*args, **kwargs):
    return subprocess.Popen([sys.executable, "-m", "deltasim.cli", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"}, preexec_fn=_sigint_as_a_terminal_gives_it, **kwargs)


@pytest.mark.slow(6)
def test_cli_run_live_realtime_streams_the_run(tmp_path):
    """``deltasim run --live HOST:PORT --realtime``: a client that connects while the run starts
    gets every message from then on, equal to the log's; the run took real time; the server closed."""
    spec = {"name": "live2", "waypoints_mm": [[0, 0, 360], [60, 0, 400], [0, 0, 380]]}  # ~2 s
    traj = tmp_path / "live2.json"
    traj.write_text(json.dumps(spec))
    port = free_port()
    thread, received = listen(f"ws://127.0.0.1:{port}")
    process = _deltasim("run", "--traj", str(traj), "--out", str(tmp_path), "--live", f"127.0.0.1:{port}", "--realtime", "--quiet")
    out, err = process.communicate(timeout=60)
    assert process.returncode == 0, err
    thread.join(20)
    assert received.closed.is_set()
    assert f"ws://127.0.0.1:{port}" in err
    log_path = tmp_path / "live2_fopid.mcap"
    run = read_run(log_path)
    check_against_log(received, log_path)
    # paced to real time: the simulated seconds took at least as long on the wall clock
    duration_s = float(run.time_s[-1])
    line = next(x for x in out.splitlines() if "simulated in" in x)
    wall_s = float(line.split("simulated in ")[1].split(" s")[0])
    assert wall_s >= duration_s - 0.1
    assert np.isclose(received.times_ns[-1] / 1e9, duration_s, atol=1e-9)
    # paced: each /tf message arrives at its own time (20 ms apart), not with its block of 100 steps (bursts of 5, 10 a second)
    tf_arrivals = [a for (topic, _, _), a in zip(received.messages, received.arrivals_s) if topic == "/tf"]
    gaps_ms = np.diff(tf_arrivals) * 1e3
    assert 5 <= np.median(gaps_ms) <= 40, np.percentile(gaps_ms, [10, 50, 90])  # unpaced: 4 of 5 gaps are ~0.01 ms


def test_cli_live_errors_are_one_line(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        process = _deltasim("run", "--traj", "T1", "--out", str(tmp_path), "--live", f"127.0.0.1:{port}", "--quiet")
        _out, err = process.communicate(timeout=60)
    assert process.returncode == 2
    assert err.strip().count("\n") == 0 and "cannot listen" in err, err
    assert not list(tmp_path.glob("*.mcap"))  # nothing was started
    process = _deltasim("run", "--out", str(tmp_path), "--live", "nohost:x", "--quiet")
    _out, err = process.communicate(timeout=60)
    assert process.returncode == 2 and err.strip().count("\n") == 0, err


@pytest.mark.slow(5)
def test_cli_live_ctrl_c_closes_the_server(tmp_path):
    port = free_port()
    thread, received = listen(f"ws://127.0.0.1:{port}")
    process = _deltasim("run", "--traj", "T1", "--out", str(tmp_path), "--live", f"127.0.0.1:{port}", "--realtime", "--quiet")
    assert received.subscribed.wait(30)
    time.sleep(0.5)
    process.send_signal(signal.SIGINT)
    _out, err = process.communicate(timeout=30)
    assert process.returncode == 130, err
    thread.join(10)
    assert received.closed.is_set() and received.error is None  # the server closed the connection
    partial = tmp_path / "T1_fopid.partial.mcap"
    run = read_run(partial)
    assert not run.complete and "interrupted" in run.reason
    check_against_log(received, partial)
