"""A hostile new user, second round: symlinks, overwrites, plug-ins that exit, long logs, nonsense
inputs. Every case gets the documented behaviour (docs/outputs.md): one line on stderr, exit 2
for a user error (3 for a run that stopped, 130/141 for Ctrl-C and closed pipes), nothing written
outside --out at any moment, no complete run's file replaced by another command's output, every
input bounded before work starts, non-regular inputs refused up front, physically meaningless
values refused with their unit and range.

The cases are numbered as in the report that listed them. Most drive `deltasim.cli.main` in this
process; signals, closed pipes, /dev/full, FIFOs and the system temp folder need a process of
their own. Each case is a fraction of a second unless marked slow.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from deltasim.cli import ExitCode, main

SCRIPT = Path(sys.executable).parent / "deltasim"
DELTASIM = [str(SCRIPT)] if SCRIPT.exists() else [sys.executable, "-m", "deltasim.cli"]
ENV = {**os.environ, "MUJOCO_GL": "egl"}
ENV.pop("DELTASIM_TRACEBACK", None)
TINY = {"name": "tiny", "waypoints_mm": [[0, 0, 360], [0, 0, 400], [30, 0, 400]], "speed_mm_s": 100, "blend_s": 0.2}
"""1.1 s of motion: a run in about a third of a second."""
PLUGINS = '''
import os, sys
import numpy as np
class Exits:
    def __init__(self, dt_s): pass
    def reset(self, sensors, reference): pass
    def torque(self, sensors, reference): sys.exit(0)
class Raises:
    def __init__(self, dt_s): pass
    def reset(self, sensors, reference): pass
    def torque(self, sensors, reference): raise ValueError("boom")
class Base:
    def __init__(self, dt_s): pass
    def reset(self, sensors, reference): pass
    def torque(self, sensors, reference): raise BaseException("base")
class Complex:
    def __init__(self, dt_s): pass
    def reset(self, sensors, reference): pass
    def torque(self, sensors, reference): return np.array([1 + 1j, 0, 0])
class Prints:
    def __init__(self, dt_s): pass
    def reset(self, sensors, reference): pass
    def torque(self, sensors, reference):
        print("a line of the controller's own " * 4)
        # gravity and a PD on the reference: the robot follows it, away from every stop
        return 1.95 + 300.0 * (sensors.alpha_rad - reference.alpha_rad) + 20.0 * (sensors.alpha_dot_rad_s - reference.alpha_dot_rad_s)
class Kills:
    def __init__(self, dt_s): pass
    def reset(self, sensors, reference): pass
    def torque(self, sensors, reference): os._exit(0)
'''


def _sigint_default():
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _deltasim(*args, cwd=None, env=None, timeout=120, **kwargs):
    return subprocess.run(DELTASIM + [str(a) for a in args], capture_output=True, text=True, cwd=cwd, env=env or ENV,
                          timeout=timeout, preexec_fn=_sigint_default, **kwargs)


def _status(argv: list[str]) -> int:
    """`main`'s exit status, usage errors (argparse's SystemExit) included."""
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


def _fill(word: str, **values) -> str:
    """`word` with each ``{key}`` replaced by its value (JSON words keep their own braces)."""
    for key, value in values.items():
        word = word.replace("{" + key + "}", str(value))
    return word


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("deltasim"), err
    assert "Traceback" not in err
    return lines[0]


def _error(capsys) -> str:
    """The one stderr line of a failed command (and nothing on stdout that looks like a traceback)."""
    captured = capsys.readouterr()
    assert "Traceback" not in captured.out
    return _one_line(captured.err)


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file() and not p.is_symlink()}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("tiny")
    path = folder / "tiny.json"
    path.write_text(json.dumps(TINY))
    (folder / "plugs.py").write_text(PLUGINS)
    (folder / "exits_at_import.py").write_text("import sys\nsys.exit(3)\n")
    return path


@pytest.fixture(scope="module")
def complete(tiny, tmp_path_factory) -> Path:
    """A folder holding one complete run, tiny_fopid (log and metrics file)."""
    out = tmp_path_factory.mktemp("complete")
    assert main(["run", "--traj", str(tiny), "--out", str(out), "--quiet"]) == 0
    return out


@pytest.fixture()
def run_copy(complete, tmp_path) -> Path:
    out = tmp_path / "runs"
    shutil.copytree(complete, out)
    return out


# -- 1. nothing written through a symbolic link --------------------------------------------------------------
@pytest.mark.parametrize("planted", ["tiny_fopid.partial.mcap", "tiny_fopid.mcap", "tiny_fopid.lock", "tiny_fopid.metrics.json"])
@pytest.mark.parametrize("target", ["outside", "inside"])
def test_1_a_symlink_where_a_run_writes_is_refused_before_the_first_byte(tiny, tmp_path, capsys, planted, target):
    out = tmp_path / "out"
    out.mkdir()
    victim = tmp_path / "victim.txt" if target == "outside" else out / "victim.txt"
    victim.write_text("precious\n")
    (out / planted).symlink_to(victim if target == "outside" else victim.name)
    assert main(["run", "--traj", str(tiny), "--out", str(out), "--quiet"]) == ExitCode.INPUT
    err = _error(capsys)
    assert "symbolic link" in err or "outside the output folder" in err, err
    assert victim.read_text() == "precious\n"
    assert {p.name for p in out.iterdir()} == {planted} | ({"victim.txt"} if target == "inside" else set())


# -- 2. no complete run's file replaced by another command's output ----------------------------------------
@pytest.mark.parametrize("argv", [
    ["identify", "{log}", "--out", "{out}/tiny_fopid.metrics.json"],
    ["identify", "{log}", "--out", "{log}"],
    ["tune", "--write", "{log}"],
    ["tune", "--write", "{out}/tiny_fopid.lock"],
    ["excite", "--out", "{log}"],
    ["excite", "--out", "{out}/renamed.json"],  # a log under another name is recognised by its bytes
], ids=["identify-metrics", "identify-log", "tune-log", "tune-lock", "excite-log", "excite-renamed-log"])
def test_2_another_commands_output_never_replaces_a_run_s_file(run_copy, capsys, argv):
    log = run_copy / "tiny_fopid.mcap"
    shutil.copy(log, run_copy / "renamed.json")
    before = _snapshot(run_copy)
    words = [_fill(w, log=log, out=run_copy) for w in argv]
    assert main(words) == ExitCode.INPUT
    err = _error(capsys)
    assert "run's" in err or "MCAP run log" in err, err
    assert _snapshot(run_copy) == before


# -- 3. a closed or full stdout: the files are still written ------------------------------------------------
def test_3_a_closed_pipe_after_the_first_line_still_writes_the_log(tiny, tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen(DELTASIM + ["run", "--traj", str(tiny), "--out", str(out), "--quiet"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env=ENV, preexec_fn=_sigint_default)
    assert proc.stdout is not None
    proc.stdout.readline()  # `| head -1`
    proc.stdout.close()
    _, err = proc.communicate(timeout=120)
    assert proc.returncode in (0, ExitCode.PIPE_CLOSED) and err == b"", err
    assert (out / "tiny_fopid.mcap").exists() and (out / "tiny_fopid.metrics.json").exists()


@pytest.mark.parametrize("argv", [["model"], ["tune", "--evaluate", "paper"], ["replay", "--info", "{log}"],
                                  ["replay", "--metrics", "{log}"], ["run", "--traj", "{traj}", "--out", "{tmp}/out", "--quiet"]],
                         ids=["model", "tune-evaluate", "replay-info", "replay-metrics", "run"])
def test_3_8_stdout_on_a_full_disk_is_one_line_and_status_2(complete, tiny, tmp_path, argv):
    words = [_fill(w, log=complete / "tiny_fopid.mcap", traj=tiny, tmp=tmp_path) for w in argv]
    with open("/dev/full", "w") as full:
        proc = subprocess.run(DELTASIM + words, stdout=full, stderr=subprocess.PIPE, text=True, env=ENV, timeout=120)
    assert proc.returncode == ExitCode.INPUT
    assert _one_line(proc.stderr) == "deltasim: error: cannot write to standard output: No space left on device"
    if argv[0] == "run":  # the run is complete all the same
        assert (tmp_path / "out" / "tiny_fopid.metrics.json").exists()


# -- 4. the shipped robot is never overwritten --------------------------------------------------------------
def test_4_model_refuses_the_installed_package_s_robot_folder(capsys):
    from deltasim.resources import model_dir

    shipped = model_dir()
    before = _snapshot(shipped)
    assert main(["model", "--out", str(shipped), "--replace"]) == ExitCode.INPUT
    assert "inside the installed deltasim package" in _error(capsys)
    assert main(["run", "--traj", "T1", "--out", str(shipped.parent / "runs"), "--quiet"]) == ExitCode.INPUT
    assert "inside the installed deltasim package" in _error(capsys)
    assert _snapshot(shipped) == before and not (shipped.parent / "runs").exists()


# -- 5. nothing staged in the system temp folder; no stray folders ------------------------------------------
def test_5_a_dot_dot_after_a_missing_folder_creates_nothing(tiny, tmp_path, capsys):
    assert main(["run", "--traj", str(tiny), "--out", str(tmp_path / "a" / ".." / "b"), "--quiet"]) == ExitCode.INPUT
    assert "does not exist, so '..' after it means nothing" in _error(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_5_checking_a_description_writes_nowhere(tmp_path, monkeypatch, capsys):
    import tempfile

    system_temp = tmp_path / "system-temp"
    system_temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(system_temp))
    description = Path(__file__).resolve().parents[1] / "examples" / "robots" / "industrial_delta.json"
    assert main(["model", "--geometry", str(description)]) == 0
    assert "valid; nothing written" in capsys.readouterr().out
    assert list(system_temp.iterdir()) == []


def test_5_export_fmu_stages_beside_its_output(tmp_path):
    system_temp = tmp_path / "system-temp"
    system_temp.mkdir()
    proc = _deltasim("export-fmu", "--out", tmp_path / "fmu" / "delta.fmu", env={**ENV, "TMPDIR": str(system_temp)}, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert list(system_temp.iterdir()) == []
    assert sorted(p.name for p in (tmp_path / "fmu").iterdir()) == ["delta.fmu"]  # the stage is gone too


# -- 6. plug-ins that exit, raise anything, return nonsense -------------------------------------------------
@pytest.mark.parametrize("name, says", [
    ("Exits", "controller Exits called sys.exit(0) in torque() at step 0"),
    ("Raises", "controller Raises raised ValueError: boom in torque() at step 0"),
    ("Base", "controller Base raised BaseException: base in torque() at step 0"),
    ("Complex", "controller Complex returned complex torques"),
])
def test_6_a_plug_in_that_exits_or_misbehaves_stops_the_run_with_one_line(tiny, tmp_path, capsys, name, says):
    out = tmp_path / "out"
    assert main(["run", "--traj", str(tiny), "--ctrl", f"{tiny.parent / 'plugs.py'}:{name}", "--out", str(out), "--quiet"]) == ExitCode.RUN_FAILED
    err = _error(capsys)
    assert err.startswith("deltasim: run stopped:") and says in err, err
    assert (out / f"tiny_{name}.partial.mcap").exists() and not (out / f"tiny_{name}.mcap").exists()
    status = json.loads((out / f"tiny_{name}.partial.metrics.json").read_text())["status"]
    assert status == ("diverged" if name == "Complex" else "failed")  # the controller's code failed, not the loop


def test_6_sys_exit_at_import_is_an_input_error_not_a_run_status(tiny, tmp_path, capsys):
    plug = tiny.parent / "exits_at_import.py"
    assert main(["run", "--traj", str(tiny), "--ctrl", f"{plug}:X", "--out", str(tmp_path), "--quiet"]) == ExitCode.INPUT
    assert _error(capsys).endswith("exits_at_import.py called sys.exit(3)")
    assert list(tmp_path.iterdir()) == []


def test_6_a_plug_in_printing_into_a_closed_pipe_completes_its_run(tiny, tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen(DELTASIM + ["run", "--traj", str(tiny), "--ctrl", f"{tiny.parent / 'plugs.py'}:Prints", "--out", str(out),
                                        "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV, preexec_fn=_sigint_default)
    assert proc.stdout is not None
    proc.stdout.read(10)
    proc.stdout.close()
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == ExitCode.PIPE_CLOSED and err == b"", err
    assert json.loads((out / "tiny_Prints.metrics.json").read_text())["complete"] is True


# -- 7. campaigns ------------------------------------------------------------------------------------------------
def _campaign_spec(tiny: Path, controller: str, name: str, mass="{ uniform = [0.0, 1.0] }") -> Path:
    spec = tiny.parent / f"{name}.toml"
    spec.write_text(f'[campaign]\nname = "{name}"\nsamples = 4\nseed = 1\ntrajectories = ["{tiny.name}"]\n'
                    f'controllers = ["{controller}"]\nchunk_size = 2\n[scenario]\npresets = []\n[parameters]\npayload.mass_kg = {mass}\n')
    return spec


def test_7_workers_beyond_the_cap_are_refused_before_any_starts(tiny, tmp_path, capsys):
    assert main(["campaign", str(_campaign_spec(tiny, "fopid", "cap")), "--out", str(tmp_path / "c"), "--workers", "10000"]) == 2
    assert "at most" in _error(capsys) and not (tmp_path / "c").exists()
    assert main(["batch", "--traj", str(tiny), "--jobs", "10000", "--out", str(tmp_path / "b")]) == 2
    assert "local worker processes" in _error(capsys)


def test_15_a_campaign_reaching_an_absurd_payload_is_refused_up_front(tiny, tmp_path, capsys):
    spec = _campaign_spec(tiny, "fopid", "heavy", mass="{ uniform = [0.0, 1e300] }")
    assert main(["campaign", str(spec), "--out", str(tmp_path / "c"), "--workers", "1"]) == 2
    assert "payload.mass_kg = 1e+300 kg is outside [0, 1000] kg" in _error(capsys)
    assert not (tmp_path / "c").exists()


@pytest.mark.slow(10)
@pytest.mark.parametrize("plug, says", [("Raises", "4 run(s) failed"), ("Kills", "2 of 2 tasks did not finish")])
def test_7_a_campaign_whose_plug_in_raises_or_kills_its_worker_is_one_line_and_status_3(tiny, tmp_path, plug, says):
    pytest.importorskip("distributed")
    system_temp = tmp_path / "system-temp"
    system_temp.mkdir()
    spec = _campaign_spec(tiny, f"{tiny.parent / 'plugs.py'}:{plug}", f"c{plug}")
    proc = _deltasim("campaign", spec, "--out", tmp_path / "c", "--workers", "1", "--quiet", env={**ENV, "TMPDIR": str(system_temp)},
                     timeout=600)
    assert proc.returncode == ExitCode.RUN_FAILED, proc.stderr
    assert says in _one_line(proc.stderr)
    assert list(system_temp.iterdir()) == []  # Dask's scratch and the workers' logs stay in the campaign's folder


# -- 8. internal errors for user conditions ------------------------------------------------------------------
def test_8_a_model_folder_on_a_full_disk_is_one_line(tmp_path, capsys):
    mount = tmp_path / "small"
    mount.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mount)], capture_output=True).returncode != 0:
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    try:
        assert main(["model", "--out", str(mount / "robot")]) == ExitCode.INPUT
        err = _error(capsys)
        assert err.startswith(f"deltasim: error: cannot write the robot folder {mount / 'robot'}") and "No space left" in err, err
        assert list(mount.iterdir()) == []  # its temporary folder is gone too
    finally:
        subprocess.run(["umount", str(mount)], check=True)


@pytest.mark.parametrize("speed, fps, says", [("1e-9", "30", "the video would have 33330000000 frames"),
                                              ("1", "1e9", "--fps must be a frame rate in (0, 240]"),
                                              ("1", "10000", "--fps must be a frame rate in (0, 240]")])
def test_8_12_a_video_too_long_to_render_is_refused_before_a_frame(complete, tmp_path, capsys, speed, fps, says):
    video = tmp_path / "v.mp4"
    assert main(["replay", str(complete / "tiny_fopid.mcap"), "--video", str(video), "--speed", speed, "--fps", fps]) == 2
    assert says in _error(capsys) and not list(tmp_path.iterdir())


# -- 9. a display that does not open ------------------------------------------------------------------------------
def test_9_the_viewer_on_a_display_without_an_x_server_is_one_line(complete, tmp_path):
    proc = _deltasim("replay", complete / "tiny_fopid.mcap", cwd=tmp_path, env={**ENV, "DISPLAY": ":99", "MUJOCO_GL": "glfw"})
    assert proc.returncode == ExitCode.INPUT
    assert "cannot open display ':99' for the MuJoCo viewer" in _one_line(proc.stderr)
    assert list(tmp_path.iterdir()) == []  # no MUJOCO_LOG.TXT


# -- 10. Ctrl-C that a library would swallow, and one after the command -----------------------------------------------
_INTERRUPT_INSIDE_TRIMESH = (
    "import builtins, os, signal, sys\n"
    "real = builtins.__import__\n"
    "def hook(name, *args, **kwargs):\n"
    "    if name == 'scipy.spatial':\n"  # first imported inside `import trimesh`, by a try that catches BaseException
    "        builtins.__import__ = real\n"
    "        os.kill(os.getpid(), signal.SIGINT)\n"
    "    return real(name, *args, **kwargs)\n"
    "builtins.__import__ = hook\n"
    "sys.argv = ['deltasim', 'model', '--geometry', {description!r}]\n"
    "from deltasim.cli import main\n"
    "sys.exit(main())\n"
)


def test_10_ctrl_c_while_trimesh_is_imported_is_not_swallowed(tmp_path):
    description = Path(__file__).resolve().parents[1] / "examples" / "robots" / "industrial_delta.json"
    proc = subprocess.run([sys.executable, "-c", _INTERRUPT_INSIDE_TRIMESH.format(description=str(description))], capture_output=True,
                          text=True, env=ENV, timeout=120, preexec_fn=_sigint_default)
    assert proc.returncode == ExitCode.INTERRUPTED, proc.stderr
    assert _one_line(proc.stderr) == "deltasim: interrupted (files are written whole or not at all: none is left half-written)"
    assert "valid" not in proc.stdout


def test_10_ctrl_c_once_the_command_has_finished_changes_nothing(tiny, tmp_path):
    # the console script's main(), then SIGINT while the interpreter shuts down (where it used to die of it without a word)
    code = ("import os, signal, sys, atexit\n"
            f"sys.argv = ['deltasim', 'run', '--traj', {str(tiny)!r}, '--out', {str(tmp_path / 'out')!r}, '--quiet']\n"
            "from deltasim.cli import main\n"
            "atexit.register(lambda: os.kill(os.getpid(), signal.SIGINT))\n"
            "status = main()\n"
            "os.kill(os.getpid(), signal.SIGINT)\n"
            "sys.exit(status)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV, timeout=120, preexec_fn=_sigint_default)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    assert (tmp_path / "out" / "tiny_fopid.metrics.json").exists()


def test_messages_ctrl_c_in_a_command_that_writes_no_log_does_not_speak_of_logs(tmp_path):
    code = ("import builtins, os, signal, sys\n"
            "real = builtins.__import__\n"
            "def hook(name, *args, **kwargs):\n"
            "    if name == 'deltasim.control.tuning':\n"
            "        builtins.__import__ = real\n"
            "        os.kill(os.getpid(), signal.SIGINT)\n"
            "    return real(name, *args, **kwargs)\n"
            "builtins.__import__ = hook\n"
            "sys.argv = ['deltasim', 'tune', '--evaluate', 'paper']\n"
            "from deltasim.cli import main\n"
            "sys.exit(main())\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV, timeout=120, preexec_fn=_sigint_default)
    assert proc.returncode == ExitCode.INTERRUPTED
    assert "logs" not in _one_line(proc.stderr)


# -- 11. a long log is read a chunk at a time -------------------------------------------------------------------
def test_11_info_on_a_whole_log_decompresses_no_chunk(complete, monkeypatch, capsys):
    import deltasim.logs.reader as reader

    def refuse(*args, **kwargs):
        raise AssertionError("--info decompressed a chunk")

    monkeypatch.setattr(reader, "_decompress", refuse)
    assert main(["replay", "--info", str(complete / "tiny_fopid.mcap")]) == 0
    out = capsys.readouterr().out
    assert "status:      complete" in out and "(1111 steps, t = 0.000 to 1.110 s)" in out and "/state      deltasim.State" in out


def test_11_metrics_streams_and_equals_the_run_s_to_round_off(complete, monkeypatch, capsys):
    import deltasim.logs.reader as reader
    from deltasim.logs import read_run
    from deltasim.metrics import indexes_from_log, indexes_from_log_file

    log = complete / "tiny_fopid.mcap"
    blocks: list[int | None] = []
    reader.fold_steps(log, lambda b: blocks.append(None if b is None else len(b["time_s"])), ["alpha_rad"])
    assert None not in blocks and sum(b for b in blocks if b) == 1111
    assert max(b for b in blocks if b) <= 130  # a chunk (0.125 s of steps) at a time, never the whole log
    streamed, summary = indexes_from_log_file(log)
    whole = indexes_from_log(read_run(log))
    for index, signals in whole.items():
        for name, value in signals.items():
            assert streamed[index][name] == pytest.approx(value, rel=1e-13)  # summation order only
    assert summary.complete and len(summary) == 1111
    assert main(["replay", "--metrics", str(log)]) == 0 and "matches" in capsys.readouterr().out


def test_11_a_cut_log_is_summarised_and_scored_from_the_steps_it_holds(complete, tmp_path, capsys):
    from deltasim.logs import read_log_summary, read_run
    from deltasim.metrics import indexes_from_log, indexes_from_log_file

    data = (complete / "tiny_fopid.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    run = read_run(cut)
    summary = read_log_summary(cut)
    assert not summary.complete and len(summary) == len(run) > 0
    assert summary.first_time_s == run.time_s[0] and summary.last_time_s == run.time_s[-1]
    assert "disk filled up" in summary.reason and summary.reason == run.reason
    streamed, _ = indexes_from_log_file(cut)
    assert streamed["rmse_joint"]["alpha1"] == pytest.approx(indexes_from_log(run)["rmse_joint"]["alpha1"], rel=1e-13)


# -- 13. FIFOs and devices are refused before they are opened --------------------------------------------------
@pytest.mark.parametrize("argv, says", [
    (["run", "--traj", "{fifo}.json", "--out", "{tmp}/o"], "is a FIFO (named pipe), not a regular file"),
    (["replay", "--info", "{fifo}.mcap"], "not a regular file"),
    (["identify", "{fifo}.mcap"], "not a regular file"),
    (["run", "--traj", "{traj}", "--gains", "/dev/zero", "--out", "{tmp}/o"], "is a device, not a regular file"),
    (["run", "--traj", "{traj}", "--scenario", "{fifo}.json", "--out", "{tmp}/o"], "FIFO"),
])
def test_13_a_fifo_or_a_device_as_input_is_refused_at_once(tiny, tmp_path, argv, says):
    for suffix in (".json", ".mcap"):
        os.mkfifo(tmp_path / f"fifo{suffix}")
    words = [_fill(w, fifo=tmp_path / "fifo", tmp=tmp_path, traj=tiny) for w in argv]
    proc = _deltasim(*words, timeout=60)  # a hang would time out and fail the test
    assert proc.returncode == ExitCode.INPUT and says in _one_line(proc.stderr), proc.stderr


# -- 14. MuJoCo's own stops are never silent; a disturbance that never comes is refused --------------------------
def test_14_mujoco_zeroing_the_controls_stops_the_run_and_its_metrics_say_so(tiny, tmp_path):
    import dataclasses

    from deltasim.errors import DivergenceError
    from deltasim.runconfig import RunConfig
    from deltasim.runfiles import RunFiles
    from deltasim.scenarios import compose
    from deltasim.simulate import simulate_into
    from deltasim.trajectory import load_trajectory

    scenario = compose("disturbance").with_parameters(disturbance={"form": "step", "start_s": 0.3, "duration_s": 0.2})
    object.__setattr__(scenario.disturbance, "amplitude_nm", 1e11)  # past the refused range: what a log of an older deltasim held
    config = RunConfig(load_trajectory(tiny), scenario=dataclasses.replace(scenario, condition="bigstep"))
    files = RunFiles(tmp_path, config.run_name)
    with files.lock(), pytest.raises(DivergenceError, match=r"MuJoCo refused a motor command .* \(MuJoCo warning BADCTRL"):
        simulate_into(files, config)
    metrics = json.loads(files.partial_metrics.read_text())
    assert metrics["status"] == "diverged" and "BADCTRL" in metrics["reason"] and "between t = 0.300 and" in metrics["reason"]


def test_14_a_disturbance_after_the_trajectory_s_end_is_refused(tiny, tmp_path, capsys):
    assert main(["run", "--traj", str(tiny), "--condition", "disturbance", "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "the disturbance starts at 7 s but trajectory 'tiny' ends at 1.11 s" in _error(capsys)
    assert not (tmp_path / "o").exists() or not list((tmp_path / "o").iterdir())


# -- 15. physically meaningless values ----------------------------------------------------------------------------
@pytest.mark.parametrize("extra, says", [
    (["--condition", "payload", "--payload-kg", "1e6"], "payload.mass_kg = 1e+06 kg is outside [0, 1000] kg"),
    # Without the effect the option changes nothing, but a value outside its range is refused all the same.
    (["--payload-kg", "1e6"], "payload.mass_kg = 1e+06 kg is outside [0, 1000] kg"),
    (["--payload-kg", "nan"], "payload.mass_kg must be a finite number, got nan"),
    (["--noise-deg", "-5"], "noise.position_deg must be >= 0 deg, got -5.0"),
    (["--disturbance-start", "-1"], "disturbance.start_s must be >= 0 s, got -1.0"),
    (["--condition", "noise", "--noise-deg", "1e9"], "noise.position_deg = 1e+09 deg is outside [0, 90] deg"),
    (["--condition", "noise", "--noise-rate-hz", "1e-9"], "noise.rate_hz = 1e-09 Hz is below 0.01 Hz"),
    (["--condition", "disturbance", "--disturbance-start", "0.3", "--disturbance-amplitude", "1e11"],
     "disturbance.amplitude_nm = 1e+11 N·m is outside [-1e+09, 1e+09] N·m"),
    (["--condition", ""], "a condition is one of nominal, disturbance, payload, noise"),
    (["--ctrl-args", '{"kp": 1}'], "--ctrl-args are keyword arguments of a plug-in controller"),
    (["--gains", "{zero_gains}"], "gains kp, ki and kd are all zero"),
    (["--ctrl", "iopid", "--model", "{negative}"], "arm_inertia_kgm2 = -5 kg·m² is outside [0 (excluded), 1000] kg·m²"),
    (["--scenario", "{counts}"], "quantisation.counts_per_rev must be a whole number of counts per turn in [1, 4294967296]"),
])
def test_15_a_meaningless_run_setting_is_refused_with_its_unit_and_range(tiny, tmp_path, capsys, extra, says):
    (tmp_path / "zero.json").write_text(json.dumps({"fopid": {"kp": 0, "ki": 0, "kd": 0, "lam": 1.1, "mu": 0.88}}))
    (tmp_path / "negative.json").write_text(json.dumps({"model": "physical", "parameters": {
        "arm_inertia_kgm2": -5.0, "arm_gravity_moment_nm": 0.25, "platform_effective_mass_kg": 2.0}}))
    (tmp_path / "counts.json").write_text(json.dumps({"name": "enc", "quantisation": {"counts_per_rev": 1e300}}))
    words = [_fill(w, zero_gains=tmp_path / "zero.json", negative=tmp_path / "negative.json", counts=tmp_path / "counts.json")
             for w in extra]
    out = tmp_path / "o"
    assert main(["run", "--traj", str(tiny), "--out", str(out), "--quiet", *words]) == ExitCode.INPUT
    assert says in _error(capsys)
    assert not out.exists() or list(out.iterdir()) == []  # nothing written, not even a partial metrics file


@pytest.mark.parametrize("field, value, says", [
    ("rod_radius_m", 1e-9, "rod_radius_m = 1e-09 m is outside 0.001-10 m"),
    ("rod_radius_m", 1e-5, "rod_radius_m = 1e-05 m is outside 0.001-10 m"),
    ("gear_ratio", 1e12, "gear_ratio = 1e+12 is outside 0.01-10000"),
    ("base_height_m", 1e9, "base_height_m = 1e+09 m is outside 0.001-10 m"),
])
def test_8_15_a_meaningless_robot_is_refused_with_its_unit_and_range(tmp_path, capsys, field, value, says):
    description = tmp_path / "robot.json"
    description.write_text(json.dumps({field: value}))
    assert main(["model", "--geometry", str(description)]) == ExitCode.INPUT
    assert says in _error(capsys)


def test_15_a_cruise_speed_beyond_any_delta_is_refused(tmp_path, capsys):
    trajectory = tmp_path / "fast.json"
    trajectory.write_text(json.dumps({**TINY, "name": "fast", "speed_mm_s": 1e308}))
    assert main(["run", "--traj", str(trajectory), "--out", str(tmp_path / "o")]) == ExitCode.INPUT
    assert "speed 1e+308 mm/s is outside (0, 10000] mm/s" in _error(capsys)


# -- 12. excite is bounded before it starts ------------------------------------------------------------------------
@pytest.mark.parametrize("extra, says", [(["--duration", "1e9"], "is more than 600 s"), (["--candidates", "1000000000"], "more than 2000"),
                                         (["--name", "../../evil"], "--name '../../evil' contains a path separator"),
                                         (["--speed-mm-s", "1e308"], "more than 10000 mm/s")])
def test_12_excite_refuses_unbounded_or_unsafe_options_at_once(tmp_path, capsys, extra, says):
    assert _status(["excite", "--out", str(tmp_path / "e.json"), *extra]) == ExitCode.INPUT
    assert says in _error(capsys) and not list(tmp_path.iterdir())


# -- 16. a short log does not pass for a well-excited one -----------------------------------------------------------------
def test_16_a_short_log_reports_every_parameter_poorly_excited(tmp_path, capsys):
    trajectory = tmp_path / "short08.json"
    trajectory.write_text(json.dumps({"name": "short08", "waypoints_mm": [[0, 0, 360], [0, 0, 410]], "speed_mm_s": 100, "blend_s": 0.2}))
    assert main(["run", "--traj", str(trajectory), "--out", str(tmp_path), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["identify", str(tmp_path / "short08_fopid.mcap"), "--out", str(tmp_path / "p.json")]) == 0
    out = capsys.readouterr().out
    # 4 decimated samples x 3 joints: 12 equations for 3 parameters; the white-noise σ of I is 0.2 %
    # while its error against the meshes is 2.7 %: no claim of "none" on such data
    assert "poorly excited: all: 12 equations for 3 parameters" in out and "poorly excited: none" not in out
    doc = json.loads((tmp_path / "p.json").read_text())
    assert doc["poorly_excited"] == ["arm_inertia_kgm2", "arm_gravity_moment_nm", "platform_effective_mass_kg"]


def test_16_newey_west_covariance_matches_the_closed_form_of_an_ar1_residual():
    # y = x θ + u, x = 1 (a mean), u AR(1) with ρ = 0.8: Var(mean) → σ_u² (1 + ρ)/(1 − ρ) / n for large n,
    # nine times the white formula σ_u²/n. Newey-West with its automatic lag (here 8 for n = 40000)
    # reaches a good part of it; the white formula is 9x too small. Tolerance: between 4x and 11x.
    from deltasim.identification.estimators import newey_west_covariance

    rng = np.random.default_rng(3)
    n, rho = 40_000, 0.8
    u = np.empty(n)
    e = rng.standard_normal(n) * np.sqrt(1 - rho**2)
    u[0] = rng.standard_normal()
    for t in range(1, n):
        u[t] = rho * u[t - 1] + e[t]
    x = np.ones((n, 1))
    residual = u - u.mean()
    white = np.var(residual) / n
    hac = newey_west_covariance(x * residual[:, None], np.zeros(n, int), np.linalg.pinv(x.T @ x), 1)[0, 0]
    assert 4.0 < hac / white < 11.0


# -- messages that mislead ---------------------------------------------------------------------------------------
def test_messages_a_hundred_kilobyte_seed_is_not_echoed(capsys):
    with pytest.raises(SystemExit) as info:
        main(["run", "--seed", "9" * 100_000])
    assert info.value.code == ExitCode.INPUT
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and len(err) < 300 and "(100000 characters)" in err


@pytest.mark.parametrize("kind, says", [
    ("wrong_count", "a binary STL whose header says 159 triangles (8034 bytes) but the file has 7684 bytes"),
    ("degenerate", "152 of its 152 triangles are degenerate (zero area"),
])
def test_messages_a_broken_mesh_says_what_is_broken(tmp_path, capsys, kind, says):
    import struct

    example = Path(__file__).resolve().parents[1] / "examples" / "robots" / "desktop_cad"
    shutil.copytree(example, tmp_path / "cad")
    arm = tmp_path / "cad" / "meshes" / "arm.stl"
    data = arm.read_bytes()
    (count,) = struct.unpack_from("<I", data, 80)
    assert count == 152 and len(data) == 84 + 50 * count
    if kind == "wrong_count":
        arm.write_bytes(data[:80] + struct.pack("<I", count + 7) + data[84:])
    else:
        arm.write_bytes(data[:84] + struct.pack("<12fH", 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0) * count)
    assert main(["model", "--geometry", str(tmp_path / "cad" / "description.json")]) == ExitCode.INPUT
    err = _error(capsys)
    assert says in err and "charset_normalizer" not in err and "0 open edges" not in err, err


def test_messages_quiet_batch_and_campaign_print_nothing_but_problems(tiny, tmp_path, capsys):
    assert main(["batch", "--traj", str(tiny), "--ctrl", "fopid", "--condition", "nominal", "--jobs", "1", "--out", str(tmp_path / "b"),
                 "--no-report", "--quiet"]) == 0
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("case", ["missing-folder", "read-only-file", "not-a-video-name"])
def test_messages_a_video_that_cannot_be_written_is_refused_before_rendering(complete, tmp_path, capsys, case):
    target = {"missing-folder": tmp_path / "no" / "v.mp4", "read-only-file": tmp_path / "v.mp4", "not-a-video-name": tmp_path / "v.txt"}[case]
    if case == "read-only-file":
        target.write_bytes(b"an earlier video")
        target.chmod(stat.S_IRUSR | stat.S_IRGRP | stat.S_IROTH)
    assert main(["replay", str(complete / "tiny_fopid.mcap"), "--video", str(target)]) == ExitCode.INPUT
    err = _error(capsys)
    assert {"missing-folder": "does not exist", "read-only-file": "is read-only", "not-a-video-name": "name it v.mp4"}[case] in err
    assert ".tmp" not in err and "rendering" not in capsys.readouterr().err
    if case == "read-only-file":
        assert target.read_bytes() == b"an earlier video"


def test_the_whole_file_rule_covers_every_writer():
    # every publishing writer goes through check_destination: a run's file name is refused unless the writer owns it
    from deltasim.errors import OutputError
    from deltasim.outputs import write_json

    with pytest.raises(OutputError, match=r"a name ending in \.metrics\.json is a run's metrics file"):
        write_json(Path("/nonexistent/x.metrics.json"), {})

