"""Runs on another robot: its folder drives the plant, its own physical model the computed torque,
and the log records which robot it was."""

from pathlib import Path

import numpy as np
import pytest

from deltasim.errors import ConfigError
from deltasim.lockstep import run_single, run_summaries
from deltasim.logs import read_run
from deltasim.robot import is_authors_robot, load_description, robot_folder, write_robot_folder
from deltasim.scenarios import compose
from deltasim.simulate import RunConfig, simulate
from deltasim.trajectory import TrajectorySpec

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "robots" / "industrial_delta.json"


@pytest.fixture(scope="module")
def industrial(tmp_path_factory):
    folder = tmp_path_factory.mktemp("robots") / "industrial"
    write_robot_folder(load_description(EXAMPLE), folder)
    return robot_folder(folder)


def _probe(folder) -> TrajectorySpec:
    """A short move from the robot's home, a tenth of its forearm down and sideways."""
    home = np.array(folder.geometry.home_position_m)
    step = 0.1 * folder.geometry.forearm_length_m
    return TrajectorySpec("probe", (tuple(home), tuple(home + [0, 0, step]), tuple(home + [step, 0, step])),
                          speed_m_s=2 * step)


def test_the_shipped_folder_is_the_authors_robot():
    assert is_authors_robot(robot_folder()) and RunConfig.on_robot(None, trajectory=_probe(robot_folder())).robot_dir is None


def test_a_run_on_another_robot_uses_its_folder_and_its_own_model(industrial, tmp_path):
    config = RunConfig.on_robot(industrial, trajectory=_probe(industrial), controller="fopid", parameters_source="robot")
    assert config.geometry == industrial.geometry and config.robot_dir == str(industrial.path)
    log = tmp_path / "run.mcap"
    r = simulate(config, log_path=log)
    assert max(r.indexes["rmse_joint"].values()) < 0.1  # deg: its own exact model linearises it
    assert np.max(r.series.loop_closure_error_mm) < 1e-3
    meta = read_run(log).metadata
    assert meta["robot"] == {"name": industrial.name, "hash": industrial.hash, "path": str(industrial.path)}
    assert meta["parameters"]["model"] == "physical"


def test_the_authors_theta_belongs_to_the_authors_robot(industrial):
    config = RunConfig.on_robot(industrial, trajectory=_probe(industrial), parameters_source="authors")
    with pytest.raises(ConfigError, match="authors' θ was identified on the authors' delta"):
        simulate(config)


def test_lockstep_on_another_robot_equals_single_runs(industrial):
    configs = [RunConfig.on_robot(industrial, trajectory=_probe(industrial), parameters_source="robot", scenario=s, seed=1)
               for s in (compose("nominal"), compose("payload+noise"))]
    for a, b in zip(run_summaries(configs), [run_single(c) for c in configs]):
        assert a.status == b.status == "ok"
        assert a.indexes["rmse_joint"]["alpha1"] == pytest.approx(b.indexes["rmse_joint"]["alpha1"], rel=1e-9)


def test_replay_finds_the_logs_robot_and_refuses_another(industrial, tmp_path):
    from deltasim.errors import LogError
    from deltasim.replay import _replay_plant
    from deltasim.robot import robot_of_run

    log = tmp_path / "run.mcap"
    simulate(RunConfig.on_robot(industrial, trajectory=_probe(industrial), parameters_source="robot"), log_path=log)
    run = read_run(log)
    assert robot_of_run(run.metadata).hash == industrial.hash
    plant = _replay_plant(run)
    assert plant.geometry == industrial.geometry
    with pytest.raises(LogError, match="not on 'delta'"):
        robot_of_run(run.metadata, robot_folder().path)
    moved = dict(run.metadata, robot={**run.metadata["robot"], "path": str(tmp_path / "gone")})
    with pytest.raises(LogError, match="pass --robot DIR"):
        robot_of_run(moved)
    assert robot_of_run(moved, industrial.path).hash == industrial.hash  # told where it is
    assert robot_of_run({}).hash == robot_folder().hash  # logs from before robots were recorded


def test_cli_run_batch_and_replay_on_another_robot(industrial, tmp_path, capsys):
    import json

    from deltasim.cli import main

    probe = tmp_path / "probe.json"
    spec = _probe(industrial)
    probe.write_text(json.dumps({"name": "probe", "waypoints_mm": [list(np.array(w) * 1e3) for w in spec.waypoints_m],
                                 "speed_mm_s": spec.speed_m_s * 1e3}))
    out = tmp_path / "out"
    assert main(["run", "--robot", str(industrial.path), "--traj", str(probe), "--out", str(out), "--quiet"]) == 0
    log = out / f"probe_fopid_robot-{industrial.name}.mcap"
    assert log.exists()
    assert main(["replay", str(log), "--info"]) == 0
    # the authors' θ is refused there, with one line; T1 (the authors' workspace) does not fit it
    assert main(["run", "--robot", str(industrial.path), "--traj", str(probe), "--model", "authors", "--out", str(out)]) == 2
    assert "authors' θ was identified on the authors' delta" in capsys.readouterr().err
    assert main(["batch", "--robot", str(industrial.path), "--traj", str(probe), "--ctrl", "iopid", "--condition", "payload",
                 "--jobs", "1", "--out", str(tmp_path / "batch"), "--no-figures", "--quiet"]) == 0
    # replaying with the wrong robot is refused
    assert main(["replay", str(log), "--info", "--robot", str(robot_folder().path)]) == 2
    assert "not on 'delta'" in capsys.readouterr().err


def test_a_named_trajectory_outside_a_small_robots_workspace_fails_up_front(tmp_path, capsys):
    from deltasim.cli import main

    desktop = tmp_path / "desktop"
    write_robot_folder(load_description(EXAMPLE.parent / "desktop_cad" / "description.json"), desktop)
    assert main(["run", "--robot", str(desktop), "--traj", "T1", "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "waypoint" in err and "outside the workspace" in err
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())  # nothing simulated, nothing written


def test_a_campaign_on_another_robot(industrial, tmp_path, capsys):
    """campaign.robot (relative to the spec) or --robot: every run on that folder with its own
    physical model, the robot's hash in the spec's fingerprint; a named trajectory outside its
    workspace, or a folder that is not a robot's, is one line naming the key."""
    import json

    pytest.importorskip("pyarrow")
    pytest.importorskip("distributed")
    from deltasim.campaign.run import plan_tasks, run_chunk
    from deltasim.campaign.spec import load_spec
    from deltasim.cli import main

    spec = _probe(industrial)
    (tmp_path / "probe.json").write_text(json.dumps({"name": "probe", "waypoints_mm": [list(np.array(w) * 1e3) for w in spec.waypoints_m],
                                                     "speed_mm_s": spec.speed_m_s * 1e3}))
    text = ('[campaign]\nsamples = 2\ntrajectories = ["probe.json"]\ncontrollers = ["iopid"]\nrobot = "{robot}"\n'
            "[parameters]\npayload.mass_kg = { uniform = [0, 5] }\n")
    path = tmp_path / "robot.toml"
    path.write_text(text.replace("{robot}", str(industrial.path)))
    on_robot = load_spec(path)
    assert on_robot.robot_dir == str(industrial.path) and on_robot.parameters_source == "robot"
    assert dict(on_robot.file_hashes)["robot"] == industrial.hash
    (task,) = plan_tasks(on_robot)
    assert all(c.robot_dir == str(industrial.path) and c.geometry == industrial.geometry for c in task.configs)
    result = run_chunk(task)
    assert [r["status"] for r in result.rows] == ["ok", "ok"]
    # --robot in place of the key: the same spec; without either, the authors' delta, whose workspace the probe leaves
    path.write_text(text.replace('robot = "{robot}"\n', ""))
    assert load_spec(path, industrial.path).fingerprint == on_robot.fingerprint
    with pytest.raises(ConfigError, match=r"campaign\.trajectories: .*outside the workspace"):
        load_spec(path)
    path.write_text(text.replace("probe.json", "T1").replace("{robot}", str(industrial.path)))
    assert main(["campaign", str(path), "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert "campaign.trajectories" in err and "outside the workspace" in err and err.count("\n") == 1
    path.write_text(text.replace("{robot}", str(tmp_path)))
    assert main(["campaign", str(path), "--out", str(tmp_path / "c")]) == 2
    assert "campaign.robot" in capsys.readouterr().err


def test_the_documented_run_on_the_industrial_example(industrial, tmp_path):
    """docs/robots.md's run on the industrial example: its probe trajectory fits the robot, and the
    log is named as the page says."""
    from deltasim.cli import main

    probe = EXAMPLE.parent / "industrial_probe.json"
    out = tmp_path / "runs"
    assert main(["run", "--robot", str(industrial.path), "--traj", str(probe), "--out", str(out), "--quiet"]) == 0
    name = "industrial_probe_fopid_robot-industrial_delta.mcap"
    assert (out / name).exists()
    docs = (Path(__file__).resolve().parent.parent / "docs" / "robots.md").read_text()
    assert f"runs/{name} --info" in docs and "--traj examples/robots/industrial_probe.json" in docs
