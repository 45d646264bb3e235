"""Tests of deltasim.logs: round trips, truncation, killed writers, malformed files.

Ground truth is the data written (exact float equality, since JSON floats round-trip through
orjson's shortest representation) and the `mcap` package's own reader and the channels' JSON
schemas (jsonschema), neither of which is the code under test.
"""

import json
import os
import signal
import subprocess
import sys

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from deltasim.errors import LogError
from deltasim.logs import (
    CHANNEL_SCHEMAS,
    RunLogWriter,
    list_channels,
    read_channel,
    read_run,
)
from deltasim.record import FIELD_NAMES

N_STEPS = 1200
DT_S = 1e-3
ARRAY_FIELDS = [
    "reference_position_mm", "reference_alpha_rad", "reference_alpha_dot_rad_s",
    "reference_alpha_ddot_rad_s2", "alpha_rad", "alpha_dot_rad_s", "alpha_measured_rad",
    "alpha_dot_measured_rad_s", "platform_position_mm", "loop_closure_error_mm",
    "platform_tilt_deg", "loop_force_n", "motor_power_w", "torque_nm", "applied_torque_nm", "disturbance_nm",
]
SHAPES = {"loop_closure_error_mm": (), "platform_tilt_deg": (), "loop_force_n": (6,)}
METADATA = {
    "scenario": "nominal",
    "seed": 7,
    "geometry": {"delta_r_m": 0.16, "la_m": 0.265, "lb_m": 0.56},
    "gains": {"kp": [2861.0, 2861.0, 2861.0], "lambda": 1.1},
    "flags": [True, False, None],
    "versions": {"deltasim": "0.1.0", "mujoco": "4.0.1"},
}


def make_steps(n=N_STEPS, seed=0):
    """A record's arrays for `write_steps`: a dict of arrays (N, 3) / (N,), full-precision."""
    rng = np.random.default_rng(seed)
    data = {name: rng.standard_normal((n, *SHAPES.get(name, (3,)))) for name in ARRAY_FIELDS}
    data["loop_closure_error_mm"] = np.abs(rng.standard_normal(n)) * 1e-4
    data["platform_tilt_deg"] = np.abs(rng.standard_normal(n)) * 1e-3
    data["time_s"] = np.arange(n) * DT_S
    return data


def write_steps(writer, data, start=0, stop=None, block=7):
    """Write steps [start, stop) in blocks of `block` steps (the loop writes blocks of 100)."""
    stop = len(data["time_s"]) if stop is None else stop
    for i in range(start, stop, block):
        writer.write_steps({name: values[i:min(i + block, stop)] for name, values in data.items()})


def test_field_table_names_every_logged_array():
    assert set(ARRAY_FIELDS) == set(FIELD_NAMES)


@pytest.fixture(scope="module")
def steps():
    return make_steps()


@pytest.fixture(scope="module")
def full_log(tmp_path_factory, steps):
    path = tmp_path_factory.mktemp("logs") / "run.mcap"
    # 0.05 s flush period: 24 chunks, so truncation tests cut through many of them.
    with RunLogWriter(path, METADATA, flush_period_s=0.05) as writer:
        write_steps(writer, steps)
    return path


def assert_prefix(run, steps):
    n = len(run)
    # 1e-12 s: times are stored as integer nanoseconds.
    np.testing.assert_allclose(run.time_s, steps["time_s"][:n], rtol=0, atol=1e-12)
    for name in ARRAY_FIELDS:
        np.testing.assert_array_equal(getattr(run, name), steps[name][:n], err_msg=name)


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_round_trip_is_exact(tmp_path, steps, compression):
    path = tmp_path / "run.mcap"
    with RunLogWriter(path, METADATA, compression=compression) as writer:
        write_steps(writer, steps)
    run = read_run(path)
    assert len(run) == N_STEPS
    assert run.complete and run.reason == ""
    assert run.end_time_s == pytest.approx(steps["time_s"][-1], abs=0)
    assert run.reference_position_mm.shape == (N_STEPS, 3)
    assert run.loop_closure_error_mm.shape == (N_STEPS,)
    assert_prefix(run, steps)


def test_metadata_round_trip(full_log):
    run = read_run(full_log)
    assert run.metadata == METADATA
    times, payloads = read_channel(full_log, "/metadata")
    assert times.tolist() == [0.0] and payloads == [METADATA]


def test_mcap_package_reads_the_log_and_messages_match_their_schemas(full_log):
    with open(full_log, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == 3 * N_STEPS + 1
        by_topic = {ch.topic: ch for ch in summary.channels.values()}
        assert {ch.message_encoding for ch in by_topic.values()} == {"json"}
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        validators = {}
        for schema in summary.schemas.values():
            parsed = json.loads(schema.data)
            jsonschema.Draft202012Validator.check_schema(parsed)
            validators[schema.id] = jsonschema.Draft202012Validator(parsed)
        counts = {}
        for schema, channel, message in reader.iter_messages():
            if message.sequence % 97 == 0:  # a sample keeps the test fast
                validators[schema.id].validate(json.loads(message.data))
            assert message.log_time == message.publish_time
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        assert counts == {"/reference": N_STEPS, "/state": N_STEPS, "/control": N_STEPS,
                          "/metadata": 1}
        names = {m.name for m in reader.iter_metadata()}
        assert names == {"deltasim", "deltasim.status"}


def test_list_channels(full_log):
    assert list_channels(full_log) == {
        topic: (CHANNEL_SCHEMAS[topic][0], {"/metadata": 1, "/events": 0}.get(topic, N_STEPS))
        for topic in ("/reference", "/state", "/control", "/metadata", "/events")
    }


def first_chunk_offset(path):
    with open(path, "rb") as f:
        return make_reader(f).get_summary().chunk_indexes[0].chunk_start_offset


def test_truncated_file_yields_a_prefix(tmp_path, full_log, steps):
    data = full_log.read_bytes()
    start = first_chunk_offset(full_log)
    rng = np.random.default_rng(1)
    cuts = sorted(set(rng.integers(start, len(data) - 1, size=8).tolist()) | {start, len(data) - 1})
    lengths = []
    for cut in cuts:
        path = tmp_path / f"cut_{cut}.mcap"
        path.write_bytes(data[:cut])
        run = read_run(path)
        assert not run.complete, cut
        assert "truncated" in run.reason
        assert_prefix(run, steps)
        lengths.append(len(run))
    assert lengths == sorted(lengths)
    # Cut one byte short of the end, only the footer's magic is lost: every step is there.
    assert lengths[-1] == N_STEPS
    assert lengths[0] == 0


def test_cut_before_the_channels_is_an_error(tmp_path, full_log):
    data = full_log.read_bytes()
    header_end = 8 + 9 + int.from_bytes(data[9:17], "little")  # magic, opcode+length, body
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[:header_end - 3])
    with pytest.raises(LogError, match="no MCAP header"):
        read_run(path)
    path.write_bytes(data[:header_end + 5])
    with pytest.raises(LogError, match="missing required channels /reference, /state, /control"):
        read_run(path)
    path.write_bytes(data[:5])
    with pytest.raises(LogError, match="truncated inside the MCAP magic"):
        read_run(path)


def test_incomplete_status_is_reported(tmp_path, steps):
    path = tmp_path / "diverged.mcap"
    writer = RunLogWriter(path, METADATA)
    write_steps(writer, steps, stop=100)
    writer.close(complete=False, reason="loop-closure error 3.1 mm at t=0.099 s")
    assert not path.exists()  # an incomplete log keeps its partial name
    run = read_run(tmp_path / "diverged.partial.mcap")
    assert not run.complete
    assert run.reason == "loop-closure error 3.1 mm at t=0.099 s"
    assert len(run) == 100
    assert run.end_time_s == pytest.approx(0.099, abs=1e-15)


def test_exception_in_with_block_marks_the_log_incomplete(tmp_path, steps):
    path = tmp_path / "interrupted.mcap"
    with pytest.raises(RuntimeError):
        with RunLogWriter(path, METADATA) as writer:
            write_steps(writer, steps, stop=10)
            raise RuntimeError("solver blew up")
    assert writer.written_path == str(tmp_path / "interrupted.partial.mcap") and not path.exists()
    run = read_run(writer.written_path)
    assert not run.complete and run.reason == "RuntimeError: solver blew up"
    assert len(run) == 10


KILLED_WRITER = """
import os, signal, sys
sys.path.insert(0, {tests!r})
from test_logs import make_steps, write_steps, METADATA
from deltasim.logs import RunLogWriter
writer = RunLogWriter({path!r}, METADATA)
write_steps(writer, make_steps(), stop={n})
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_killed_writer_leaves_a_readable_log(tmp_path, steps):
    path = tmp_path / "killed.mcap"
    n = 900
    code = KILLED_WRITER.format(tests=os.path.dirname(__file__), path=str(path), n=n)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    assert not path.exists()
    run = read_run(tmp_path / "killed.partial.mcap")
    assert not run.complete
    assert "never closed" in run.reason
    assert run.metadata == METADATA
    # A chunk is handed to the writer thread every 0.125 s of simulated time and at most one is
    # in flight, so at most 250 steps of the 900 written are lost.
    assert n - 250 <= len(run) < n
    assert_prefix(run, steps)


def test_not_an_mcap_file(tmp_path):
    path = tmp_path / "notes.mcap"
    path.write_text("time,alpha1\n0,0\n")
    with pytest.raises(LogError, match="not an MCAP file"):
        read_run(path)


def test_empty_file(tmp_path):
    path = tmp_path / "empty.mcap"
    path.write_bytes(b"")
    with pytest.raises(LogError, match="empty file"):
        read_run(path)


def test_missing_file(tmp_path):
    with pytest.raises(LogError, match="cannot read"):
        read_run(tmp_path / "absent.mcap")


def test_missing_channel_is_named(tmp_path):
    path = tmp_path / "partial.mcap"
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        for topic in ("/reference", "/state"):
            name, schema = CHANNEL_SCHEMAS[topic]
            sid = writer.register_schema(name, "jsonschema", json.dumps(schema).encode())
            writer.register_channel(topic, "json", sid)
        writer.finish()
    with pytest.raises(LogError, match=r"missing required channel /control$"):
        read_run(path)


def test_corrupted_chunk_is_an_error(tmp_path, full_log):
    data = bytearray(full_log.read_bytes())
    start = first_chunk_offset(full_log)
    data[start + 200:start + 216] = b"\xff" * 16  # inside the first chunk's compressed data
    path = tmp_path / "corrupted.mcap"
    path.write_bytes(bytes(data))
    with pytest.raises(LogError, match="corrupted"):
        read_run(path)


def test_non_finite_values_read_back_as_nan(tmp_path, steps):
    data = {k: np.array(v, copy=True) for k, v in steps.items()}
    data["torque_nm"][3] = [np.nan, np.inf, 1.0]
    data["loop_closure_error_mm"][4] = np.nan
    path = tmp_path / "nan.mcap"
    with RunLogWriter(path, METADATA) as writer:
        write_steps(writer, data, stop=6)
    run = read_run(path)
    np.testing.assert_array_equal(run.torque_nm[3], [np.nan, np.nan, 1.0])
    assert np.isnan(run.loop_closure_error_mm[4])


def test_lists_and_arrays_give_the_same_log(tmp_path, steps):
    path = tmp_path / "lists.mcap"
    with RunLogWriter(path, METADATA) as writer:
        writer.write_steps({name: values[:5].tolist() for name, values in steps.items()})
    assert_prefix(read_run(path), steps)


def test_strided_views_are_accepted(tmp_path, steps):
    # Column slices are not C-contiguous; orjson cannot encode them natively.
    block = np.asfortranarray(steps["torque_nm"])
    path = tmp_path / "views.mcap"
    with RunLogWriter(path, METADATA) as writer:
        writer.write_steps({**{name: values[:3] for name, values in steps.items()}, "torque_nm": block[:3]})
    np.testing.assert_array_equal(read_run(path).torque_nm, steps["torque_nm"][:3])


def test_wrong_length_is_rejected_on_the_first_step(tmp_path, steps):
    with RunLogWriter(tmp_path / "bad.mcap", METADATA) as writer:
        rows = {name: values[:1] for name, values in steps.items()}
        with pytest.raises(LogError, match=r"torque_nm must have shape \(1, 3\)"):
            writer.write_steps({**rows, "torque_nm": [[1.0, 2.0]]})
        with pytest.raises(LogError, match="missing field 'disturbance_nm'"):
            writer.write_steps({name: values for name, values in rows.items() if name != "disturbance_nm"})


def test_write_after_close_and_bad_time(tmp_path, steps):
    writer = RunLogWriter(tmp_path / "closed.mcap", METADATA)
    with pytest.raises(LogError, match="non-negative"):
        writer.write_message(1, -1.0, {})
    writer.close()
    writer.close()  # idempotent
    with pytest.raises(LogError, match="after close"):
        write_steps(writer, steps, stop=1)


def test_metadata_must_be_json(tmp_path):
    with pytest.raises(LogError, match="not JSON-serialisable"):
        RunLogWriter(tmp_path / "m.mcap", {"controller": object()})


def test_extra_channel(tmp_path, steps):
    path = tmp_path / "extra.mcap"
    schema = {"type": "object", "properties": {"transforms": {"type": "array"}}}
    with RunLogWriter(path, METADATA) as writer:
        channel = writer.add_channel("/tf", "foxglove.FrameTransforms", schema)
        write_steps(writer, steps, stop=3)
        writer.write_message(channel, 0.002, {"transforms": [{"parent_frame_id": "base"}]})
        writer.write_message(channel, 0.003, b'{"transforms":[]}')
        with pytest.raises(LogError, match="already registered"):
            writer.add_channel("/tf", "x", {})
    assert list_channels(path)["/tf"] == ("foxglove.FrameTransforms", 2)
    times, payloads = read_channel(path, "/tf")
    assert times.tolist() == [0.002, 0.003]
    assert payloads[1] == {"transforms": []}
    assert len(read_run(path)) == 3


# -- bounded reading ---------------------------------------------------------------------------------
MEASURED_CHILD = (
    "import resource, subprocess, sys, time\n"
    "started = time.perf_counter()\n"
    "proc = subprocess.run(sys.argv[1:], capture_output=True, text=True, timeout=600)\n"
    "print(proc.returncode, time.perf_counter() - started, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)\n"
    "sys.stderr.write(proc.stderr)\n"
)


def _replay_info(path):
    """(exit status, wall s, peak memory MB, stderr) of `deltasim replay PATH --info` in a fresh process."""
    deltasim = [sys.executable, "-m", "deltasim.cli"]
    proc = subprocess.run([sys.executable, "-c", MEASURED_CHILD, *deltasim, "replay", str(path), "--info"],
                          capture_output=True, text=True, timeout=900)
    code, wall_s, rss_kb = proc.stdout.split()
    return int(code), float(wall_s), int(rss_kb) / 1024, proc.stderr


def test_dev_zero_and_a_sparse_gigabyte_are_refused_at_once(tmp_path):
    sparse = tmp_path / "sparse.mcap"
    with open(sparse, "wb") as f:
        f.truncate(1 << 30)  # 1 GB of zeros that take no disk space
    says = {"/dev/zero": "not a regular file (a FIFO, device or folder); a run log is a file of known size",  # refused unopened
            sparse: "not an MCAP file (bad magic bytes)"}
    for path in ("/dev/zero", sparse):
        code, wall_s, peak_mb, err = _replay_info(path)
        assert code == 2 and err.strip().splitlines() == [f"deltasim: error: {path}: {says[path]}"], err
        # before: /dev/zero read until the kernel stopped it (24 GB), the sparse file took 1.1 GB;
        # now the 8 magic bytes are read. Bounds: 400 MB (the interpreter, numpy, MuJoCo), 60 s (a loaded machine)
        assert peak_mb < 400 and wall_s < 60, (path, peak_mb, wall_s)


def test_a_sparse_file_that_starts_like_a_log_is_refused_without_reading_it(tmp_path, full_log):
    data = full_log.read_bytes()
    header_end = 8 + 9 + int.from_bytes(data[9:17], "little")
    path = tmp_path / "sparse_log.mcap"
    with open(path, "wb") as f:
        f.write(data[:header_end])
        f.truncate(1 << 30)  # then 1 GB of zeros: opcode 0, not a record
    with pytest.raises(LogError, match=rf"unknown record opcode 0x0 at byte {header_end}"):
        read_run(path)


@pytest.mark.parametrize("declared", [1 << 40, (1 << 64) - 1])
def test_a_record_longer_than_the_file_is_a_cut_and_nothing_is_allocated(tmp_path, full_log, steps, declared):
    data = bytearray(full_log.read_bytes())
    start = first_chunk_offset(full_log)
    data[start + 1:start + 9] = declared.to_bytes(8, "little")  # the first chunk's length
    path = tmp_path / "liar.mcap"
    path.write_bytes(bytes(data[:len(data) - 1]))  # no footer magic: the record-by-record reader
    run = read_run(path)
    assert not run.complete and f"truncated at byte {start}" in run.reason and len(run) == 0


def test_a_chunk_declaring_a_huge_size_is_refused_before_decompressing(tmp_path, full_log):
    data = bytearray(full_log.read_bytes())
    start = first_chunk_offset(full_log)
    body = start + 9
    data[body + 16:body + 24] = (1 << 40).to_bytes(8, "little")  # uncompressed size: 1 TB
    path = tmp_path / "bomb.mcap"
    path.write_bytes(bytes(data))
    with pytest.raises(LogError, match=r"declares 1099511627776 bytes uncompressed"):
        read_run(path)


def test_a_whole_log_is_read_through_its_summary(full_log, monkeypatch):
    import deltasim.logs as logs

    def no_stream(*args, **kwargs):
        raise AssertionError("a whole log must not need the record-by-record scan")

    monkeypatch.setattr(logs.reader, "_scan_stream", no_stream)
    assert len(read_run(full_log)) == N_STEPS
    assert list_channels(full_log)["/state"] == ("deltasim.State", N_STEPS)
    assert logs.read_metadata(full_log) == METADATA


def test_the_reader_never_reads_a_whole_file():
    import inspect

    import deltasim.logs as logs

    reading = inspect.getsource(logs.reader)
    assert "def read_run(" in reading
    assert ".read()" not in reading and "read_bytes" not in reading  # only bounded reads: read(n), read_at
