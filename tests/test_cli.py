"""The command line: one-line errors with non-zero exits, files written, indexes printed."""

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import deltasim
from deltasim.cli import ExitCode, main

EXIT_INPUT, EXIT_DIVERGED = ExitCode.INPUT, ExitCode.RUN_FAILED

SHORT_TRAJ = {"name": "short", "waypoints_mm": [[0, 0, 360], [0, 0, 420], [60, 0, 420]], "speed_mm_s": 100, "blend_s": 0.2}


@pytest.fixture()
def short_file(tmp_path):
    path = tmp_path / "short.json"
    path.write_text(json.dumps(SHORT_TRAJ))
    return path


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0, err
    assert "Traceback" not in err
    return err


def test_run_writes_log_metrics_and_figures(tmp_path, short_file, capsys):
    assert main(["run", "--traj", str(short_file), "--ctrl", "iopid", "--out", str(tmp_path), "--plot", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "rmse_joint" in out and "global_tracking_norm" in out
    assert (tmp_path / "short_iopid.mcap").stat().st_size > 0
    doc = json.loads((tmp_path / "short_iopid.metrics.json").read_text())
    assert doc["controller"] == "iopid" and doc["complete"]
    for fig in ("tracking", "spatial_error", "joint_error", "torque"):
        assert (tmp_path / f"short_iopid_{fig}.png").stat().st_size > 1000


def test_unknown_trajectory_lists_the_valid_ones(tmp_path, capsys):
    assert main(["run", "--traj", "T9", "--out", str(tmp_path)]) == EXIT_INPUT
    err = _one_line_error(capsys)
    assert "T1" in err and "T2" in err and "T3" in err


def test_unknown_controller_is_a_usage_error(capsys):
    # not a built-in and not a plug-in spec: one line listing what a controller can be, exit 2
    assert main(["run", "--ctrl", "pid2"]) == EXIT_INPUT
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "fopid" in err and "iopid" in err and "FILE.py:NAME" in err


def test_unknown_gains_lists_the_presets(tmp_path, short_file, capsys):
    assert main(["run", "--traj", str(short_file), "--gains", "fast", "--out", str(tmp_path), "--quiet"]) == EXIT_INPUT
    err = _one_line_error(capsys)
    assert "paper" in err and "tuned" in err


def test_trajectory_outside_the_workspace_names_the_waypoint(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"name": "bad", "waypoints_mm": [[0, 0, 360], [0, 0, 1200]]}))
    assert main(["run", "--traj", str(bad), "--out", str(tmp_path)]) == EXIT_INPUT
    err = _one_line_error(capsys)
    assert "waypoint 1" in err and "1200" in err


def test_malformed_trajectory_file(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert main(["run", "--traj", str(bad), "--out", str(tmp_path)]) == EXIT_INPUT
    _one_line_error(capsys)


def test_diverging_run_exits_non_zero_and_keeps_its_log(tmp_path, short_file, capsys):
    from deltasim.logs import read_run

    code = main(["run", "--traj", str(short_file), "--ctrl", "iopid", "--condition", "disturbance", "--disturbance-start", "0.5",
                 "--disturbance-amplitude", "1e9", "--out", str(tmp_path), "--quiet"])
    assert code == EXIT_DIVERGED
    err = _one_line_error(capsys)
    assert "diverged" in err and "short_iopid_disturbance.partial.mcap" in err
    assert not (tmp_path / "short_iopid_disturbance.mcap").exists()  # only a complete run gets the name
    run = read_run(tmp_path / "short_iopid_disturbance.partial.mcap")
    assert not run.complete and len(run) > 400
    doc = json.loads((tmp_path / "short_iopid_disturbance.partial.metrics.json").read_text())
    assert doc["complete"] is False and doc["status"] == "diverged" and "t = 0.5" in doc["reason"]


def test_model_check_prints_the_lumped_parameters(capsys):
    assert main(["model"]) == 0
    out = capsys.readouterr().out
    assert "theta1 = 0.0692" in out and "theta5 = 0.2533" in out


@pytest.mark.parametrize("argv", [
    ["run", "--seed", "abc"], ["run", "--seed", "-1"], ["batch", "--jobs", "x"], ["tune", "--starts", "0"],
    ["identify", "--model", "neural"],
])
def test_usage_errors_are_one_line(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == EXIT_INPUT
    _one_line_error(capsys)


def test_a_diverged_run_never_touches_an_earlier_complete_run(tmp_path, short_file, capsys, monkeypatch):
    import deltasim.simulate
    from deltasim.logs import read_run

    argv = ["run", "--traj", str(short_file), "--ctrl", "iopid", "--out", str(tmp_path), "--quiet"]
    assert main(argv) == 0
    complete = {p.name: p.read_bytes() for p in tmp_path.glob("short_iopid.*")}
    assert set(complete) == {"short_iopid.mcap", "short_iopid.metrics.json"}
    # the same settings, but a torque limit the run exceeds at once: it diverges
    monkeypatch.setattr(deltasim.simulate, "TORQUE_LIMIT_NM", 1.0)
    assert main(argv) == EXIT_DIVERGED
    assert "runaway torque" in _one_line_error(capsys)
    assert {name: (tmp_path / name).read_bytes() for name in complete} == complete
    doc = json.loads((tmp_path / "short_iopid.partial.metrics.json").read_text())
    assert doc["complete"] is False and doc["status"] == "diverged"
    assert not read_run(tmp_path / "short_iopid.partial.mcap").complete
    # a complete run of the same settings takes the name again and leaves no partial file
    monkeypatch.undo()
    assert main(argv) == 0
    assert sorted(p.name for p in tmp_path.glob("short_iopid*")) == ["short_iopid.mcap", "short_iopid.metrics.json"]


def test_a_run_with_other_settings_refuses_to_replace_a_complete_run(tmp_path, short_file, capsys):
    argv = ["run", "--traj", str(short_file), "--ctrl", "iopid", "--condition", "disturbance", "--disturbance-amplitude", "1",
            "--out", str(tmp_path), "--quiet"]
    assert main(argv + ["--disturbance-start", "0.8"]) == 0
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert main(argv + ["--disturbance-start", "0.5"]) == EXIT_INPUT
    err = _one_line_error(capsys)
    assert "other settings" in err and "scenario.disturbance.start_s: 0.8 there, 0.5 now" in err
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    # settings the condition does not use do not count: --payload-kg does not change a disturbance run
    assert main(argv + ["--disturbance-start", "0.8", "--payload-kg", "3"]) == 0


@pytest.mark.parametrize("argv, says", [
    (["run", "--condition", "storm"], "unknown condition 'storm'"),
    (["run", "--condition", "payload+payload"], "both set payload"),
    (["run", "--ctrl", "no_such.py:Ctrl"], "no such file"),
    (["run", "--ctrl-args", "[1]"], "JSON object"),
    (["run", "--scenario", "no_such.json"], "no_such.json"),
    (["batch", "--condition", "noise+storm"], "unknown condition 'storm'"),
])
def test_bad_conditions_and_controllers_are_one_line(argv, says, tmp_path, short_file, capsys):
    assert main([*argv, "--traj", str(short_file), "--out", str(tmp_path)]) == EXIT_INPUT
    assert says in _one_line_error(capsys)



def test_a_file_cannot_pose_as_a_paper_trajectory(tmp_path, capsys):
    fake = tmp_path / "fake.json"
    fake.write_text(json.dumps({**SHORT_TRAJ, "name": "T1"}))
    assert main(["run", "--traj", str(fake), "--out", str(tmp_path), "--quiet"]) == EXIT_INPUT
    assert "reserved" in _one_line_error(capsys)


@pytest.mark.parametrize("gains, message", [({"kp": None, "ki": 1, "kd": 1}, "must be numbers"), ({"kp": "a", "ki": 1, "kd": 1}, "must be numbers")])
def test_bad_gains_file_names_the_gain(tmp_path, short_file, capsys, gains, message):
    path = tmp_path / "g.json"
    path.write_text(json.dumps({"iopid": gains}))
    assert main(["run", "--traj", str(short_file), "--ctrl", "iopid", "--gains", str(path), "--out", str(tmp_path), "--quiet"]) == EXIT_INPUT
    assert message in _one_line_error(capsys)


@pytest.mark.parametrize("extra, message", [
    (["--condition", "noise", "--noise-rate-hz", "5000"], "exceeds the control rate"),
    (["--out", "__FILE__"], "is not a folder"),
])
def test_bad_run_options(tmp_path, short_file, capsys, extra, message):
    extra = [str(short_file) if a == "__FILE__" else a for a in extra]
    argv = ["run", "--traj", str(short_file), "--quiet"] + (extra if "--out" in extra else extra + ["--out", str(tmp_path)])
    assert main(argv) == EXIT_INPUT
    assert message in _one_line_error(capsys)


def test_a_very_slow_trajectory_is_refused(tmp_path, capsys):
    slow = tmp_path / "slow.json"
    slow.write_text(json.dumps({**SHORT_TRAJ, "speed_mm_s": 1e-300}))
    assert main(["run", "--traj", str(slow), "--out", str(tmp_path), "--quiet"]) == EXIT_INPUT
    assert "at most 3600 s" in _one_line_error(capsys)


# -- the CLI is a face: exit codes, error mapping, start-up ------------------------------------
PACKAGE = Path(deltasim.__file__).resolve().parent


def _imported_modules(path: Path) -> set[str]:
    """Absolute names of the modules a source file imports (relative imports resolved)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = ".".join(("deltasim",) + path.relative_to(PACKAGE).with_suffix("").parts)
    if path.name != "__init__.py":
        package = package.rpartition(".")[0]
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{parent}.{base}" if base else parent
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names)  # `from deltasim import cli`
    return names


def test_the_library_never_imports_the_cli():
    modules = [p for p in PACKAGE.rglob("*.py") if "cli" not in p.relative_to(PACKAGE).parts]
    assert len(modules) > 20  # the walk found the library
    offenders = {str(p.relative_to(PACKAGE)): sorted(n for n in _imported_modules(p) if n == "deltasim.cli" or n.startswith("deltasim.cli."))
                 for p in modules}
    assert not {k: v for k, v in offenders.items() if v}


def test_the_import_walk_sees_every_spelling(tmp_path, monkeypatch):
    # the check above cannot fail silently: each way of importing the CLI is caught
    for source in ("import deltasim.cli", "from deltasim.cli import main", "from deltasim import cli", "from .cli import common"):
        path = PACKAGE / "_probe.py"
        monkeypatch.setattr(Path, "read_text", lambda self, *a, source=source, **k: source)
        assert any(n.startswith("deltasim.cli") for n in _imported_modules(path)), source


def test_exit_codes_are_the_documented_ones():
    assert {c.name: int(c) for c in ExitCode} == {
        "OK": 0, "METRICS_DIFFER": 1, "INPUT": 2, "RUN_FAILED": 3, "AT_STOP": 4, "INTERNAL": 70, "INTERRUPTED": 130, "PIPE_CLOSED": 141,
        "TERMINATED": 143}


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"deltasim {deltasim.__version__}"


@pytest.mark.parametrize("error", [ValueError("a bug's message"), KeyError("key"), OSError("not a user's file")])
def test_a_bug_exits_70_in_one_line(monkeypatch, tmp_path, capsys, error):
    # a built-in exception from inside the library is a bug, even a ValueError or an OSError
    import deltasim.motion

    def broken(*args, **kwargs):
        raise error

    monkeypatch.delenv("DELTASIM_TRACEBACK", raising=False)
    monkeypatch.setattr(deltasim.motion, "resolve_motion", broken)
    assert main(["run", "--traj", "T1", "--out", str(tmp_path), "--quiet"]) == ExitCode.INTERNAL
    err = _one_line_error(capsys)
    assert err.startswith(f"deltasim: internal error: {type(error).__name__}") and "DELTASIM_TRACEBACK=1" in err


def test_traceback_on_request(monkeypatch, tmp_path, capsys):
    import deltasim.motion

    def broken(*args, **kwargs):
        raise KeyError("where")

    monkeypatch.setenv("DELTASIM_TRACEBACK", "1")
    monkeypatch.setattr(deltasim.motion, "resolve_motion", broken)
    assert main(["run", "--traj", "T1", "--out", str(tmp_path), "--quiet"]) == ExitCode.INTERNAL
    err = capsys.readouterr().err
    assert "Traceback" in err and "def broken" not in err and "in broken" in err
    assert err.strip().splitlines()[-1] == "deltasim: internal error: KeyError: 'where'"


def test_a_file_that_cannot_be_written_is_a_user_error_naming_it(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("DELTASIM_TRACEBACK", raising=False)
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    target = blocker / "gains.json"  # a file where the folder should be
    assert main(["tune", "--phase-margin-deg", "60", "--starts", "1", "--write", str(target)]) == ExitCode.INPUT
    err = _one_line_error(capsys)
    assert err.startswith(f"deltasim: error: cannot write the gains file {target}: ")  # then the reason


def test_an_unwritable_output_file_is_a_user_error(tmp_path, capsys):
    from deltasim.control.gains import load_gains, save_gains_file
    from deltasim.errors import FileAccessError

    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(FileAccessError, match=f"cannot write the gains file {blocker / 'g.json'}: "):
        save_gains_file(blocker / "g.json", {"iopid": load_gains("iopid")})
    with pytest.raises(OSError):  # still an OSError for callers that catch those
        save_gains_file(blocker / "g.json", {"iopid": load_gains("iopid")})


def test_interrupt_exits_130_in_one_line(monkeypatch, tmp_path, capsys):
    import deltasim.motion

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(deltasim.motion, "resolve_motion", interrupted)
    assert main(["run", "--traj", "T1", "--out", str(tmp_path), "--quiet"]) == ExitCode.INTERRUPTED
    assert "interrupted" in _one_line_error(capsys)


def test_a_closed_stdout_ends_quietly():
    # `deltasim model | head -0`: the reader is gone before the first line is written
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        proc = subprocess.run([sys.executable, "-m", "deltasim.cli", "model"], stdout=write_end, stderr=subprocess.PIPE,
                              text=True, timeout=120)
    finally:
        os.close(write_end)
    assert proc.stderr == "" and proc.returncode == ExitCode.PIPE_CLOSED


def _modules_after(code: str, **env: str) -> set[str]:
    environment = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"} | env
    proc = subprocess.run([sys.executable, "-c", code + "\nimport sys; print(' '.join(sorted(sys.modules)))"],
                          capture_output=True, text=True, timeout=120, check=True, env=environment)
    return set(proc.stdout.split())


def test_building_the_parser_imports_no_numeric_library():
    modules = _modules_after("from deltasim.cli import build_parser; build_parser()")
    heavy = {"numpy", "scipy", "mujoco", "matplotlib", "trimesh", "control", "pandas", "mcap", "orjson"}
    assert not heavy & {m.split(".")[0] for m in modules}
    assert "deltasim.names" in modules


def test_run_imports_only_what_it_uses(tmp_path, short_file):
    modules = _modules_after(f"from deltasim.cli import main; main(['run', '--traj', {str(short_file)!r}, '--out', {str(tmp_path)!r}, '--quiet'])")
    assert "mujoco" in modules and "deltasim.simulate" in modules  # it did run
    for unused in ("scipy.optimize", "scipy.signal", "scipy.special", "matplotlib", "trimesh", "control", "pandas", "deltasim.control.tuning",
                   "OpenGL", "mujoco.egl", "mujoco.glfw"):  # it draws nothing: MuJoCo comes without an OpenGL backend
        assert unused not in modules, unused


def test_a_backend_the_user_chose_is_kept_and_the_environment_put_back(tmp_path, short_file):
    run = f"from deltasim.cli import main; main(['run', '--traj', {str(short_file)!r}, '--out', {str(tmp_path)!r}, '--quiet'])"
    assert "mujoco.egl" in _modules_after(run, MUJOCO_GL="egl")
    after = _modules_after(run + "\nimport os; assert 'MUJOCO_GL' not in os.environ or os.environ['MUJOCO_GL'] == 'egl'")
    assert "mujoco.egl" not in after


def test_help_lists_the_names_from_their_enums(capsys):
    from deltasim.names import Condition, Controller, DerivativeInput, VelocitySource

    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = capsys.readouterr().out
    for names in (VelocitySource, DerivativeInput):
        assert "{" + ",".join(names.values()) + "}" in out
    flat = " ".join(out.split())  # argparse wraps the help text
    assert Controller.listing(" or ") in flat and Condition.listing() in flat


UNIT_SUFFIXES = {"_deg": "deg", "_s": " s", "_hz": "Hz", "_kg": "kg", "_db": "dB", "_rad_s": "rad/s", "_nm": "N·m", "_deg_s": "deg/s"}


def test_every_option_help_lists_its_default_and_unit():
    import argparse

    from deltasim.cli import build_parser

    parser = build_parser()
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
    missing = []
    for name, command in commands.items():
        for action in command._actions:
            if not action.option_strings or action.nargs == 0 or action.help in (None, argparse.SUPPRESS):
                continue  # positionals, flags and --help say no default
            text = action.help % {"default": action.default, "prog": name} if "%(" in action.help else action.help
            if action.default is not None and "default" not in text:
                missing.append(f"{name} {action.option_strings[0]}: no default in {text!r}")
            dest = action.dest.replace("disturbance_amplitude", "disturbance_amplitude_nm")
            suffix = max((s for s in UNIT_SUFFIXES if dest.endswith(s)), key=len, default=None)  # _rad_s, not _s
            if suffix is not None and UNIT_SUFFIXES[suffix] not in text:
                missing.append(f"{name} {action.option_strings[0]}: no unit {UNIT_SUFFIXES[suffix].strip()!r} in {text!r}")
    assert not missing, "\n".join(missing)


# -- hostile input: one line naming the key or the path, nothing written outside --out ----------------------
@pytest.mark.parametrize("option, what", [("--gains", "gains file"), ("--model", "parameter file"), ("--traj", "trajectory file")])
def test_a_file_of_a_hundred_thousand_nested_brackets_is_bad_input(tmp_path, short_file, capsys, option, what):
    nested = tmp_path / "nested.json"
    nested.write_text("[" * 10**5 + "]" * 10**5)
    argv = ["run", "--traj", str(short_file), "--out", str(tmp_path / "out"), "--quiet", option, str(nested)]
    assert main(argv) == EXIT_INPUT  # was: internal error: RecursionError, exit 70
    assert _one_line_error(capsys) == f"deltasim: error: {what} {nested} is nested too deeply to be a {what} (thousands of brackets)"


@pytest.mark.parametrize("option", ["--gains", "--model", "--traj"])
def test_a_symlink_loop_is_not_called_a_missing_file(tmp_path, short_file, capsys, option):
    loop = tmp_path / "loop.json"
    loop.symlink_to(loop)
    assert main(["run", "--traj", str(short_file), "--out", str(tmp_path / "out"), "--quiet", option, str(loop)]) == EXIT_INPUT
    err = _one_line_error(capsys)
    assert "Too many levels of symbolic links (a symbolic link loop)" in err and str(loop) in err


def test_replay_of_a_symlink_loop(tmp_path, capsys):
    loop = tmp_path / "loop.mcap"
    loop.symlink_to(loop)
    assert main(["replay", str(loop), "--info"]) == EXIT_INPUT
    assert _one_line_error(capsys) == f"deltasim: error: {loop}: cannot read: Too many levels of symbolic links"


def test_gains_and_parameter_files_given_to_each_other_s_option(tmp_path, short_file, capsys):
    from deltasim.resources import data_path

    gains, parameters = data_path("gains", "paper.json"), data_path("parameters", "physical_T1.json")
    assert main(["run", "--traj", str(short_file), "--out", str(tmp_path), "--quiet", "--model", str(gains)]) == EXIT_INPUT
    assert "has no 'model' and 'parameters' keys (it has keys fopid, iopid" in (err := _one_line_error(capsys)) and "pass it to --gains" in err
    assert main(["run", "--traj", str(short_file), "--out", str(tmp_path), "--quiet", "--gains", str(parameters)]) == EXIT_INPUT
    assert "has no 'fopid' gains" in (err := _one_line_error(capsys)) and "pass it to --model" in err


def test_replay_plot_out_a_file_names_it(tmp_path, short_file, capsys):
    assert main(["run", "--traj", str(short_file), "--out", str(tmp_path), "--quiet"]) == 0
    capsys.readouterr()
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert main(["replay", str(tmp_path / "short_fopid.mcap"), "--plot", "--out", str(blocker)]) == EXIT_INPUT
    assert _one_line_error(capsys) == f"deltasim: error: --out {blocker} exists and is not a folder"


def test_out_empty_is_refused(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["run", "--out", ""])
    assert exc.value.code == EXIT_INPUT and "expected a path, got an empty string" in _one_line_error(capsys)


@pytest.mark.parametrize("name", ["../../x", "/tmp/deltasim_escape_x", "a/b", ".hidden"])
def test_a_trajectory_name_cannot_write_outside_out(tmp_path, capsys, name):
    out = tmp_path / "a" / "b" / "out"
    path = tmp_path / "escape.json"
    path.write_text(json.dumps({**SHORT_TRAJ, "name": name}))
    assert main(["run", "--traj", str(path), "--out", str(out), "--quiet"]) == EXIT_INPUT
    assert f"trajectory name {name!r}" in _one_line_error(capsys)
    written = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*") if p.is_file())
    assert written == ["escape.json"]
    assert not Path("/tmp/deltasim_escape_x_fopid.mcap").exists()


def test_model_into_head_ends_quietly():
    # the shell's `deltasim model | head -1`: head leaves after the first line
    deltasim = Path(sys.executable).parent / "deltasim"
    command = f"{deltasim if deltasim.exists() else sys.executable + ' -m deltasim.cli'} model | head -1"
    proc = subprocess.run(["bash", "-o", "pipefail", "-c", command], capture_output=True, text=True, timeout=120)
    assert proc.stdout.startswith("geometry:") and proc.stdout.count("\n") == 1
    # 141 if head left before deltasim's last write, 0 if the pipe took everything first
    assert proc.stderr == "" and proc.returncode in (ExitCode.OK, ExitCode.PIPE_CLOSED)


def test_a_composed_condition_on_a_paper_trajectory_runs_without_a_paper_column(tmp_path, capsys):
    # the paper has columns for its four conditions only: payload+noise on T1 is compared with nothing
    assert main(["run", "--traj", "T1", "--condition", "payload+noise", "--out", str(tmp_path), "--quiet"]) == 0
    assert "T1_fopid_payload+noise" in capsys.readouterr().out
