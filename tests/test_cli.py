"""The command line: one-line errors with non-zero exits, files written, indexes printed."""

import json

import pytest

from deltasim.cli import EXIT_DIVERGED, EXIT_INPUT, main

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
    with pytest.raises(SystemExit) as exc:
        main(["run", "--ctrl", "pid2"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "fopid" in err and "iopid" in err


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
                 "--disturbance-amplitude", "1e12", "--out", str(tmp_path), "--quiet"])
    assert code == EXIT_DIVERGED
    err = _one_line_error(capsys)
    assert "diverged" in err
    run = read_run(tmp_path / "short_iopid_disturbance.mcap")
    assert not run.complete and len(run) > 400


def test_model_check_prints_the_lumped_parameters(capsys):
    assert main(["model"]) == 0
    out = capsys.readouterr().out
    assert "theta1 = 0.0692" in out and "theta5 = 0.2533" in out
