"""deltasim.outputs and deltasim.runfiles: names, confinement, whole files, locks, the naming,
replacement and partial rules (docs/outputs.md)."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from deltasim.errors import ConfigError, FileAccessError, OutputError, TrajectoryError
from deltasim.outputs import (
    MAX_NAME_LENGTH,
    OutputLock,
    check_name,
    inside,
    output_folder,
    partial_path,
    publishing,
    write_json,
    write_text,
)
from deltasim.runconfig import RunConfig, run_stem, settings_from_metadata
from deltasim.runfiles import RunFiles, check_replaceable
from deltasim.scenarios import compose
from deltasim.trajectory import TrajectorySpec, trajectory_from_dict

SHORT = TrajectorySpec(name="short", waypoints_m=((0, 0, 0.36), (0, 0, 0.40)))


# -- names -------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["T1", "my_path", "square-z450", "payload+noise", "v1.2", "_x", "A" * MAX_NAME_LENGTH])
def test_names_that_may_reach_a_path(name):
    assert check_name(name) == name


@pytest.mark.parametrize("name, why", [
    ("../../x", "path separator"), ("/tmp/x", "path separator"), ("a\\b", "path separator"),
    (".hidden", "starts with a dot"), ("..", "starts with a dot"), ("a b", "contains ' '"),
    ("naïve", "contains 'ï'"), ("", "non-empty"), ("A" * (MAX_NAME_LENGTH + 1), "at most 64"), ("-x", "starts with '-'"),
])
def test_names_that_may_not(name, why):
    with pytest.raises(TrajectoryError, match=why) as info:
        check_name(name, "trajectory name", TrajectoryError)
    assert "\n" not in str(info.value)


def test_a_trajectory_file_name_is_checked_before_anything_else():
    with pytest.raises(TrajectoryError, match=r"trajectory name '\.\./\.\./x' contains a path separator"):
        trajectory_from_dict({"name": "../../x", "waypoints_mm": [[0, 0, 360], [0, 0, 400]]})


def test_inside_refuses_what_leaves_the_folder(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    assert inside(out, "T1_fopid.mcap") == out / "T1_fopid.mcap"
    for bad in ("../x.mcap", "/etc/passwd", "a/b", "..", ""):
        with pytest.raises(OutputError):
            inside(out, bad)
    (tmp_path / "elsewhere.mcap").write_text("not yours")
    (out / "link.mcap").symlink_to(tmp_path / "elsewhere.mcap")  # a symlink pointing out of --out
    with pytest.raises(OutputError, match="outside the output folder"):
        inside(out, "link.mcap")


def test_output_folder(tmp_path):
    with pytest.raises(ConfigError, match="--out is empty"):
        output_folder("")
    (tmp_path / "file").write_text("")
    with pytest.raises(ConfigError, match="exists and is not a folder"):
        output_folder(tmp_path / "file")
    assert output_folder(tmp_path / "a" / "b").is_dir()


# -- whole files -------------------------------------------------------------------------------
def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = write_text(tmp_path / "report.md", "old\n")
    with pytest.raises(RuntimeError):
        with publishing(path) as temporary:
            temporary.write_text("half of the new")
            raise RuntimeError("killed half-way")
    assert path.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.md"]
    with publishing(path) as temporary:
        assert temporary.parent == path.parent and temporary.name.startswith(".") and temporary.suffix == ".md"
        temporary.write_text("new\n")
    assert path.read_text() == "new\n" and sorted(p.name for p in tmp_path.iterdir()) == ["report.md"]


def test_an_os_error_names_the_file(tmp_path):
    with pytest.raises(FileAccessError, match=f"cannot write {tmp_path / 'missing' / 'x.json'}: No such file"):
        write_text(tmp_path / "missing" / "x.json", "{}")


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_json_is_never_written_with_non_finite_numbers(tmp_path, value):
    with pytest.raises(ConfigError, match=r"parameters\.theta\.1 = (nan|inf|-inf) is not a finite number"):
        write_json(tmp_path / "p.json", {"parameters": {"theta": [1.0, value]}})
    assert not list(tmp_path.iterdir())
    write_json(tmp_path / "p.json", {"parameters": {"theta": [1.0, 2.0]}})
    assert json.loads((tmp_path / "p.json").read_text()) == {"parameters": {"theta": [1.0, 2.0]}}


def test_partial_names():
    assert partial_path("runs/T1_fopid.mcap").as_posix() == "runs/T1_fopid.partial.mcap"
    files = RunFiles(__import__("pathlib").Path("runs"), "T1_fopid")
    assert (files.log.name, files.metrics.name, files.partial_log.name, files.partial_metrics.name) == (
        "T1_fopid.mcap", "T1_fopid.metrics.json", "T1_fopid.partial.mcap", "T1_fopid.partial.metrics.json")


# -- one writer ----------------------------------------------------------------------------------
def test_the_lock_is_exclusive_never_waits_and_is_removed(tmp_path):
    with OutputLock(tmp_path, "T1_fopid", "run T1_fopid") as lock:
        assert lock.path.read_text().strip() == str(os.getpid())
        with pytest.raises(OutputError, match=rf"another deltasim process \(pid {os.getpid()}\) is writing run T1_fopid"):
            OutputLock(tmp_path, "T1_fopid", "run T1_fopid").acquire()
        OutputLock(tmp_path, "T2_fopid").acquire().release()  # another run's lock is another lock
    assert not (tmp_path / "T1_fopid.lock").exists()


def test_a_lock_file_left_by_a_killed_process_does_not_block(tmp_path):
    code = ("import os, signal, sys; from deltasim.outputs import OutputLock; "
            f"OutputLock({str(tmp_path)!r}, 'T1_fopid').acquire(); os.kill(os.getpid(), signal.SIGKILL)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=60)
    assert proc.returncode == -9 and (tmp_path / "T1_fopid.lock").exists()
    with OutputLock(tmp_path, "T1_fopid"):  # the kernel released the dead process's lock
        pass


# -- the naming rule -------------------------------------------------------------------------------
def test_default_settings_keep_their_names():
    assert RunConfig(SHORT).run_name == "short_fopid"
    assert RunConfig(SHORT, "iopid", scenario=compose("payload")).run_name == "short_iopid_payload"
    assert RunConfig(SHORT, scenario=compose("noise")).run_name == "short_fopid_noise"  # seed 0


def test_every_setting_that_changes_the_result_is_in_the_name():
    noise = compose("noise")
    assert RunConfig(SHORT, scenario=noise, seed=3).run_name == "short_fopid_noise_seed3"
    assert RunConfig(SHORT, scenario=compose("payload+noise"), seed=3).run_name == "short_fopid_payload+noise_seed3"
    assert RunConfig(SHORT, seed=3).run_name == "short_fopid"  # no random numbers: the seed changes nothing
    assert RunConfig(SHORT, gains_source="tuned").run_name == "short_fopid_gains-tuned"
    assert RunConfig(SHORT, parameters_source="deltasim/data/parameters/physical_T1.json").run_name == "short_fopid_model-physical_T1"
    assert run_stem("T1", "fopid", "payload+noise", "my gains.json", "x/p.json", seed=7) == "T1_fopid_payload+noise_seed7_gains-my-gains_model-p"


def test_a_name_that_would_escape_is_refused_even_from_python():
    with pytest.raises(ConfigError, match="path separator"):
        run_stem("../x", "fopid")


# -- the replacement rule ----------------------------------------------------------------------------
def test_settings_hold_only_what_changes_the_result():
    nominal = RunConfig(SHORT, "iopid", seed=5, scenario=compose("nominal").with_parameters(payload={"mass_kg": 3.0})).settings()
    assert nominal["scenario"] == {"condition": "nominal", "velocity_source": "sensor"}  # no effect, no parameter
    assert nominal["seed"] is None and "fopid_derivative" not in nominal and "versions" not in nominal
    payload = RunConfig(SHORT, scenario=compose("payload").with_parameters(payload={"mass_kg": 3.0})).settings()
    assert payload["scenario"]["payload"]["mass_kg"] == 3.0 and payload["fopid_derivative"] == "rate"
    # the log's metadata gives the same settings (that is how an older metrics file is checked)
    config = RunConfig(SHORT, scenario=compose("noise"), seed=2)
    metadata = json.loads(json.dumps(config.metadata(config.controller_identity())))
    assert settings_from_metadata(metadata) == config.settings() and config.settings()["seed"] == 2


def test_a_complete_run_is_replaced_only_by_the_same_settings(tmp_path):
    files = RunFiles(tmp_path, "short_fopid_payload")
    settings = RunConfig(SHORT, scenario=compose("payload")).settings()
    check_replaceable(files, settings)  # nothing there yet
    files.log.write_bytes(b"")
    write_json(files.metrics, {"complete": True, "settings": settings}, run_file=True)
    check_replaceable(files, settings)
    check_replaceable(files, {**settings, "gains_source": "elsewhere/paper.json"})  # where the gains came from: not compared
    other = RunConfig(SHORT, scenario=compose("payload").with_parameters(payload={"mass_kg": 5.0})).settings()
    with pytest.raises(OutputError, match=r"scenario\.payload\.mass_kg: 10\.0 there, 5\.0 now.*use another --out"):
        check_replaceable(files, other)


def test_input_files_are_read_capped_with_the_cheap_limit_first(tmp_path):
    """`config.read_capped`, the one reader of capped input files (JSON inputs, robot descriptions,
    meshes, scenario and campaign specs, controller files, FMU manifests): each bad case is one
    error naming the file, and no more than the cap is ever read."""
    from deltasim.config import read_capped

    small = tmp_path / "small.json"
    small.write_bytes(b"x" * 100)
    assert read_capped(small, 100, "spec", ConfigError) == b"x" * 100
    with pytest.raises(ConfigError, match=rf"^spec {small}: 100 bytes is larger than the 99 bytes a spec may be$"):
        read_capped(small, 99, "spec", ConfigError)
    with pytest.raises(ConfigError, match=rf"^spec {tmp_path} is a folder, not a file$"):
        read_capped(tmp_path, 99, "spec", ConfigError)
    with pytest.raises(ConfigError, match=rf"^cannot read spec {tmp_path / 'none'}: No such file"):
        read_capped(tmp_path / "none", 99, "spec", ConfigError)
    loop = tmp_path / "loop"
    loop.symlink_to(loop)
    with pytest.raises(ConfigError, match=r"\(a symbolic link loop\)$"):
        read_capped(loop, 99, "spec", ConfigError)
    if Path("/dev/zero").exists():  # size 0 by stat, endless by read: a device is refused before it is opened
        with pytest.raises(ConfigError, match=r"^spec /dev/zero is a device, not a regular file"):
            read_capped("/dev/zero", 4096, "spec", ConfigError)


def test_a_runs_claim_removes_the_temporaries_a_killed_run_of_that_name_left(tmp_path):
    """What SIGKILL leaves (`publishing`'s hidden temporaries) goes when the next run of that name
    holds its lock; another run's temporaries, and other hidden files, stay."""
    from deltasim.outputs import _temporary_path
    from deltasim.runfiles import RunFiles, claim

    files = RunFiles(tmp_path, "T1_fopid")
    mine = [_temporary_path(p) for p in (files.log, files.metrics, files.partial_log, files.partial_metrics)]
    others = [_temporary_path(RunFiles(tmp_path, "T1_fopid_payload").log), tmp_path / ".T1_fopid.notes", tmp_path / ".T1_fopid.mcap"]
    for path in mine + others:
        path.write_bytes(b"x")
    with claim(files, {}):
        pass
    assert not any(p.exists() for p in mine)
    assert all(p.exists() for p in others)
