"""Nothing lost, nothing mixed: runs interrupted (SIGINT, SIGKILL) at several points, a full disk,
two processes writing into one folder, a batch killed while it writes its report (issue 10).

Each case starts from a complete earlier run in the output folder and checks what the rules of
docs/outputs.md promise: the earlier run's files are untouched, or replaced by a complete run of
the same settings; a run that stopped keeps its log as `<stem>.partial.mcap`, readable and marked
incomplete; a log and the metrics file beside it always describe the same run; Ctrl-C is one
line and exit 130. Signals are sent when the run is observed to be in a phase (numpy being
imported, the partial log growing, the figures being drawn), at times measured from then; every
time bound is generous (the machine is shared).
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from deltasim.cli import ExitCode, main
from deltasim.logs import read_run
from deltasim.metrics import indexes_from_log
from deltasim.outputs import OutputLock
from deltasim.replay import compare_indexes

SCRIPT = Path(sys.executable).parent / "deltasim"
DELTASIM = [str(SCRIPT)] if SCRIPT.exists() else [sys.executable, "-m", "deltasim.cli"]
ENV = {**os.environ, "MUJOCO_GL": "egl"}
ENV.pop("DELTASIM_TRACEBACK", None)
INTERRUPTED = "deltasim: interrupted (logs written so far are kept, marked incomplete)"
SHORT = {"name": "short", "waypoints_mm": [[0, 0, 360], [0, 0, 420], [60, 0, 420]], "speed_mm_s": 100, "blend_s": 0.2}
# 13 segments, about 55 s simulated (2-4 s of wall time): a run that holds its lock for a while
LONG = {"name": "long", "waypoints_mm": [[0, 0, 360]] + [[120 * (i % 2), 120 * ((i // 2) % 2), 420 + 40 * (i % 3)] for i in range(1, 13)] + [[0, 0, 360]],
        "speed_mm_s": 60, "blend_s": 0.2}


def _sigint_as_a_terminal_gives_it():
    """preexec_fn: SIGINT at its default in the child, whatever this process inherited. A suite
    started in the background by a non-interactive shell (``make test &``) has SIGINT ignored, a
    child would inherit that, and Python would then install no KeyboardInterrupt handler at all."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(*args, cwd=None):
    return subprocess.Popen(DELTASIM + list(args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=cwd,
                            preexec_fn=_sigint_as_a_terminal_gives_it)


def _wait_for(condition, proc, timeout_s=120.0):
    """Poll `condition` every 2 ms until it holds (True) or `proc` has ended first (False)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return proc.poll() is None
        if proc.poll() is not None:
            return False
        time.sleep(0.002)
    raise AssertionError(f"timed out after {timeout_s} s waiting for the run to reach its phase")


def _numpy_loaded(proc):
    def loaded():
        try:
            return "_multiarray_umath" in Path(f"/proc/{proc.pid}/maps").read_text()
        except OSError:
            return False
    return loaded


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def _assert_complete_pair(folder: Path, stem: str, indexes: dict):
    """`<stem>.mcap` is complete, its metrics file is complete, and both hold `indexes` (the runs are deterministic)."""
    run = read_run(folder / f"{stem}.mcap")
    assert run.complete, run.reason
    document = json.loads((folder / f"{stem}.metrics.json").read_text())
    assert document["complete"] is True
    assert not compare_indexes(indexes_from_log(run), document["indexes"])  # the metrics are this log's
    assert not compare_indexes(document["indexes"], indexes)


def _assert_whole_pngs(folder: Path):
    for png in folder.glob("*.png"):
        data = png.read_bytes()
        assert data.startswith(b"\x89PNG") and data.rstrip(b"\0").endswith(b"IEND\xaeB`\x82"), png.name


@pytest.fixture(scope="module")
def complete_t1(tmp_path_factory):
    """A folder holding a complete `deltasim run --traj T1 --plot`: log, metrics, four figures."""
    out = tmp_path_factory.mktemp("complete")
    proc = subprocess.run(DELTASIM + ["run", "--traj", "T1", "--out", str(out), "--quiet", "--plot"], capture_output=True,
                          text=True, env=ENV, timeout=300)
    assert proc.returncode == 0, proc.stderr
    indexes = json.loads((out / "T1_fopid.metrics.json").read_text())["indexes"]
    return out, _snapshot(out), indexes


def _phase(name):
    """(condition factory, what the phase is) for a run of T1 with --plot into `out`."""
    def imports(proc, out):
        return _numpy_loaded(proc)

    def loop(proc, out):
        partial = out / "T1_fopid.partial.mcap"
        return lambda: partial.exists() and partial.stat().st_size > 200_000

    def plotting(proc, out):
        partial = out / "T1_fopid.partial.mcap"
        seen = []

        def published():  # the partial log appeared, then took its name: the figures are being drawn
            if partial.exists():
                seen.append(True)
            return bool(seen) and not partial.exists()
        return published

    return {"imports": imports, "loop": loop, "plotting": plotting}[name]


@pytest.mark.slow(30)
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL], ids=["SIGINT", "SIGTERM", "SIGKILL"])
@pytest.mark.parametrize("phase, delay_s", [("imports", 0.0), ("imports", 0.15), ("loop", 0.0), ("plotting", 0.0)])
def test_a_run_stopped_by_a_signal_loses_and_mixes_nothing(complete_t1, tmp_path, signum, phase, delay_s):
    base, before, indexes = complete_t1
    out = tmp_path / "out"
    shutil.copytree(base, out)
    proc = _start("run", "--traj", "T1", "--out", str(out), "--quiet", "--plot")
    in_phase = _wait_for(_phase(phase)(proc, out), proc)
    time.sleep(delay_s)
    if in_phase:
        proc.send_signal(signum)
    _, err = proc.communicate(timeout=300)
    lines = err.strip().splitlines()
    if signum == signal.SIGINT and proc.returncode != 0:
        assert proc.returncode == ExitCode.INTERRUPTED and lines == [INTERRUPTED], err
    elif signum == signal.SIGTERM and proc.returncode != 0:  # as Ctrl-C, once the command line has started
        assert proc.returncode in (ExitCode.TERMINATED, -signal.SIGTERM), err
        if proc.returncode == ExitCode.TERMINATED:
            assert lines == [INTERRUPTED.replace("interrupted", "terminated (SIGTERM)", 1)], err
    elif signum == signal.SIGKILL and in_phase:
        assert proc.returncode == -signal.SIGKILL
    # the complete run's name holds a complete run: the earlier one, or a new one of the same settings
    _assert_complete_pair(out, "T1_fopid", indexes)
    _assert_whole_pngs(out)
    now = _snapshot(out)
    if phase != "plotting":  # it never got as far as publishing: every earlier file is untouched
        assert {k: v for k, v in now.items() if k in before} == before
    partial = out / "T1_fopid.partial.mcap"
    if partial.exists():
        run = read_run(partial)
        assert not run.complete and len(run) < 18231
        if signum in (signal.SIGINT, signal.SIGTERM):
            assert ("KeyboardInterrupt" if signum == signal.SIGINT else "Terminated") in run.reason
            assert json.loads((out / "T1_fopid.partial.metrics.json").read_text())["status"] == "interrupted"
        else:
            assert "never closed" in run.reason
    if signum in (signal.SIGINT, signal.SIGTERM):  # cleaned up: no lock, no hidden temporary file
        assert not [name for name in now if name.startswith(".") or name.endswith(".lock")], sorted(now)


@pytest.mark.parametrize("module", ["deltasim.cli.common", "deltasim.names", "numpy", "mujoco", "deltasim.simulate"])
def test_ctrl_c_during_the_start_up_imports_is_one_line(tmp_path, module):
    # The interrupt is raised from inside the import of `module`, as the console script runs.
    code = (
        "import builtins, os, signal, sys\n"
        "real = builtins.__import__\n"
        "def hook(name, *args, **kwargs):\n"
        f"    if name == {module!r}:\n"
        "        builtins.__import__ = real\n"
        "        os.kill(os.getpid(), signal.SIGINT)\n"
        "    return real(name, *args, **kwargs)\n"
        "builtins.__import__ = hook\n"
        f"sys.argv = ['deltasim', 'run', '--traj', 'T1', '--out', {str(tmp_path)!r}, '--quiet']\n"
        "from deltasim.cli import main\n"
        "sys.exit(main())\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV, timeout=120,
                          preexec_fn=_sigint_as_a_terminal_gives_it)
    assert proc.returncode == ExitCode.INTERRUPTED and proc.stderr.strip().splitlines() == [INTERRUPTED], proc.stderr


# -- a full disk -----------------------------------------------------------------------------------------
@pytest.fixture()
def small_disk(tmp_path):
    """A 2 MiB tmpfs (root can mount one); skipped, saying why, where it cannot be mounted."""
    mount = tmp_path / "small"
    mount.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs to fill the disk needs root")
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mount)], capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.strip() or proc.returncode}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def _fill(folder: Path) -> Path:
    filler = folder / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT)
    try:
        while True:
            os.write(fd, b"\0" * 4096)
    except OSError:
        pass
    finally:
        os.close(fd)
    return filler


def test_a_full_disk_stops_the_run_and_keeps_the_earlier_one(small_disk, tmp_path, capsys):
    trajectory = tmp_path / "short.json"
    trajectory.write_text(json.dumps(SHORT))
    argv = ["run", "--traj", str(trajectory), "--out", str(small_disk), "--quiet"]
    assert main(argv) == 0  # a 0.55 MB log in 2 MiB (room for a second one while it replaces the first)
    before = _snapshot(small_disk)
    indexes = json.loads(before["short_fopid.metrics.json"])["indexes"]
    filler = _fill(small_disk)
    capsys.readouterr()
    assert main(argv) == ExitCode.INPUT
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "No space left on device" in err, err
    assert {k: v for k, v in _snapshot(small_disk).items() if k in before} == before
    assert not (small_disk / "short_fopid.lock").exists()
    filler.unlink()
    for name in ("short_fopid.partial.mcap", "short_fopid.partial.metrics.json"):
        (small_disk / name).unlink(missing_ok=True)
    assert main(argv) == 0  # with room again, the same run replaces its name whole
    _assert_complete_pair(small_disk, "short_fopid", indexes)


# -- two processes ---------------------------------------------------------------------------------------
def test_two_runs_of_different_settings_into_one_folder_both_succeed_into_their_own_files(tmp_path):
    # `deltasim run --out X & deltasim run --out X --gains tuned & wait`
    first = _start("run", "--traj", "T1", "--out", str(tmp_path), "--quiet")
    second = _start("run", "--traj", "T1", "--out", str(tmp_path), "--quiet", "--gains", "tuned")
    for proc in (first, second):
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
    for stem in ("T1_fopid", "T1_fopid_gains-tuned"):
        run = read_run(tmp_path / f"{stem}.mcap")
        assert run.complete and run.metadata["gains_source"] == ("tuned" if "tuned" in stem else "paper")
        document = json.loads((tmp_path / f"{stem}.metrics.json").read_text())
        assert not compare_indexes(indexes_from_log(run), document["indexes"])


def test_a_second_process_writing_the_same_run_fails_at_once(tmp_path):
    trajectory = tmp_path / "long.json"
    trajectory.write_text(json.dumps(LONG))
    out = tmp_path / "out"
    args = ("run", "--traj", str(trajectory), "--out", str(out), "--quiet")
    first = _start(*args)
    assert _wait_for(lambda: (out / "long_fopid.partial.mcap").exists(), first), first.communicate()[1]
    second = _start(*args)
    _, err = second.communicate(timeout=300)
    first_still_running = first.poll() is None
    assert second.returncode == ExitCode.INPUT, err
    assert err.strip().splitlines() == [
        f"deltasim: error: {out}: another deltasim process (pid {first.pid}) is writing run long_fopid "
        "(lock long_fopid.lock); wait for it to finish or use another --out"]
    assert first_still_running  # it failed at once, without waiting for the first
    _, err = first.communicate(timeout=300)
    assert first.returncode == 0, err
    assert read_run(out / "long_fopid.mcap").complete
    assert sorted(p.name for p in out.iterdir()) == ["long_fopid.mcap", "long_fopid.metrics.json"]


def test_a_run_whose_name_is_locked_touches_nothing(tmp_path, capsys):
    trajectory = tmp_path / "short.json"
    trajectory.write_text(json.dumps(SHORT))
    out = tmp_path / "out"
    out.mkdir()
    with OutputLock(out, "short_fopid"):  # as another process would hold it
        assert main(["run", "--traj", str(trajectory), "--out", str(out), "--quiet"]) == ExitCode.INPUT
    assert "another deltasim process" in capsys.readouterr().err
    assert list(out.iterdir()) == []


# -- a batch killed while it writes its report -------------------------------------------------------------
@pytest.mark.slow(20)
def test_a_batch_killed_during_its_report_leaves_one_batch_s_files(tmp_path):
    trajectory = tmp_path / "short.json"
    trajectory.write_text(json.dumps(SHORT))
    out = tmp_path / "batch"
    common = ["batch", "--traj", str(trajectory), "--jobs", "1", "--out", str(out)]
    proc = subprocess.run(DELTASIM + common + ["--condition", "nominal", "noise", "--seed", "0", "--quiet"],
                          capture_output=True, text=True, env=ENV, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert (out / "report.md").exists() and (out / "figures" / "nominal_tracking.png").exists()
    old_logs = {p.name: p.read_bytes() for p in out.glob("*.mcap")}

    proc = _start(*common, "--condition", "noise", "--seed", "7")
    reached = threading.Event()

    def watch():
        for line in proc.stderr:
            if "writing the report" in line:
                reached.set()
                proc.send_signal(signal.SIGKILL)
                break

    watcher = threading.Thread(target=watch)
    watcher.start()
    proc.wait(timeout=300)
    watcher.join(timeout=60)
    assert reached.is_set() and proc.returncode == -signal.SIGKILL

    manifest = json.loads((out / "batch.json").read_text())
    assert manifest["settings"]["seed"] == 7 and manifest["status"] == "finished" and manifest["report"] is None
    assert [r["run"] for r in manifest["runs"]] == ["short_fopid_noise_seed7", "short_iopid_noise_seed7"]
    assert not (out / "report.md").exists()  # the seed-0 report is gone with its batch, the new one was never finished
    assert not (out / "figures" / "nominal_tracking.png").exists()
    rows = (out / "results.csv").read_text().splitlines()[1:]
    assert rows and {row.split(",")[0] for row in rows} == {"noise"}
    for name, data in old_logs.items():  # the earlier batch's runs are still there, untouched
        assert (out / name).read_bytes() == data
    from deltasim.report import write_report

    assert "Seed 7" in write_report(out, figures=False).read_text()  # the report can be made again
    assert json.loads((out / "batch.json").read_text())["report"] == "report.md"


@pytest.mark.slow(15)
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["Ctrl-C", "SIGTERM"])
def test_ctrl_c_in_a_terminal_stops_a_parallel_batch_in_one_line(tmp_path, signum):
    # Ctrl-C reaches the whole process group: the parent and its worker processes; so does a
    # scheduler's SIGTERM at the end of a job (`timeout`, SLURM), handled the same way.
    trajectory = tmp_path / "long.json"
    trajectory.write_text(json.dumps(LONG))
    out = tmp_path / "batch"
    proc = subprocess.Popen(DELTASIM + ["batch", "--traj", str(trajectory), "--condition", "nominal", "payload", "--jobs", "2",
                                        "--out", str(out), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=ENV, start_new_session=True, preexec_fn=_sigint_as_a_terminal_gives_it)
    assert _wait_for(lambda: any(out.glob("*.partial.mcap")), proc)
    os.killpg(proc.pid, signum)
    _, err = proc.communicate(timeout=300)
    said = INTERRUPTED if signum == signal.SIGINT else INTERRUPTED.replace("interrupted", "terminated (SIGTERM)", 1)
    status = ExitCode.INTERRUPTED if signum == signal.SIGINT else ExitCode.TERMINATED
    assert proc.returncode == status and err.strip().splitlines()[-1] == said, err
    assert [line for line in err.strip().splitlines() if not line.startswith("deltasim batch:")] == [said], err
    assert json.loads((out / "batch.json").read_text())["status"] == "running"  # marked: the batch did not finish
    assert not (out / "results.csv").exists() and not (out / "report.md").exists()
    for log in out.glob("*.mcap"):
        run = read_run(log)
        assert run.complete == (".partial" not in log.name), (log.name, run.reason)
        assert "never closed" not in run.reason, (log.name, run.reason)  # the worker closed it, whichever signal came
