"""The robustness batch: results.csv schema and reproducibility, failure isolation, the CLI."""

import csv
import json

import pytest

from deltasim.batch import (
    RESULTS_COLUMNS,
    RunStatus,
    batch_configs,
    read_manifest,
    read_results_csv,
    run_batch,
)
from deltasim.cli import ExitCode, main
from deltasim.errors import ConfigError
from deltasim.executors import Executor, ProcessExecutor, SerialExecutor, make_executor
from deltasim.logs import read_run
from deltasim.metrics import INDEXES, load_paper_results
from deltasim.scenarios import compose
from deltasim.simulate import RunConfig
from deltasim.trajectory import TrajectorySpec

# 1.2 s of motion (~1.4 s with the holds): two short segments
SHORT = TrajectorySpec(name="short", waypoints_m=((0, 0, 0.36), (0, 0, 0.40), (0.03, 0, 0.40)))
SIGNALS_PER_RUN = sum(len(s) for s in INDEXES.values())  # 13
# a 1e9 N m disturbance at 0.5 s throws the robot apart (see test_simulate)
BOOM = compose("disturbance").with_parameters(disturbance={"start_s": 0.5, "amplitude_nm": 1e9})


def _configs(seed=0):
    return batch_configs([SHORT], scenarios=[compose("nominal"), compose("noise")], seed=seed)


@pytest.fixture(scope="module")
def serial_batch(tmp_path_factory):
    out = tmp_path_factory.mktemp("serial")
    return run_batch(_configs(), out, executor=SerialExecutor())


def test_results_csv_schema_and_order(serial_batch):
    paper_names = set(load_paper_results())
    with open(serial_batch.results_path, newline="") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == RESULTS_COLUMNS
    body = rows[1:]
    assert len(body) == 4 * SIGNALS_PER_RUN  # 2 conditions x 2 controllers, every index and signal
    assert {r[0] for r in body} == {"nominal", "noise"}
    assert {r[2] for r in body} == {"fopid", "iopid"}
    # index/signal names are exactly those of the paper's table file
    assert {(r[3], r[4]) for r in body} <= {(k[2], k[3]) for k in paper_names}
    order = [(["nominal", "noise"].index(r[0]), r[1], r[2]) for r in body]
    assert order == sorted(order)  # condition in CONDITIONS order, then trajectory, controller
    first = body[:SIGNALS_PER_RUN]
    assert [(r[3], r[4]) for r in first] == [(i, s) for i, ss in INDEXES.items() for s in ss]
    for r in body:
        assert repr(float(r[5])) == r[5]  # shortest round-trip repr: exact, stable text


def test_every_run_keeps_its_log_and_metrics(serial_batch):
    assert len(serial_batch.outcomes) == 4 and not serial_batch.failed
    results = read_results_csv(serial_batch.results_path)
    for outcome in serial_batch.outcomes:
        run = read_run(outcome.log_path)
        assert run.complete and outcome.log_path.name == f"{outcome.run_name}.mcap"
        metrics = json.loads(outcome.metrics_path.read_text())
        assert metrics["complete"] and metrics["condition"] == outcome.condition
        # results.csv carries the metrics file's numbers exactly
        for index, signals in metrics["indexes"].items():
            for signal, value in signals.items():
                assert results[(outcome.condition, "short", outcome.controller, index, signal)] == value
    manifest = read_manifest(serial_batch.out_dir)
    assert [r["status"] for r in manifest["runs"]] == ["ok"] * 4


def test_same_seed_gives_byte_identical_results_on_any_executor(serial_batch, tmp_path):
    # the rerun uses two worker processes: results cannot depend on where a run executes
    with ProcessExecutor(2) as executor:
        again = run_batch(_configs(), tmp_path, executor=executor)
        # the pool is reused by a second call (the report's figures do that)
        assert sorted(executor.map_unordered(_square, [1, 2])) == [1, 4]
    assert again.results_path.read_bytes() == serial_batch.results_path.read_bytes()


def test_another_seed_changes_only_the_noise_runs(serial_batch, tmp_path):
    other = run_batch(_configs(seed=1), tmp_path, executor=SerialExecutor())
    a, b = read_results_csv(serial_batch.results_path), read_results_csv(other.results_path)
    assert a.keys() == b.keys()
    assert all(a[k] == b[k] for k in a if k[0] == "nominal")
    assert any(a[k] != b[k] for k in a if k[0] == "noise")


def test_a_diverging_run_is_reported_and_the_rest_complete(tmp_path):
    configs = batch_configs([SHORT], scenarios=[compose("nominal")]) + [RunConfig(SHORT, "iopid", scenario=BOOM)]
    seen = []
    result = run_batch(configs, tmp_path, executor=SerialExecutor(), progress=lambda o, done, total: seen.append((o.run_name, done, total)))
    status = {o.run_name: o.status for o in result.outcomes}
    assert status == {"short_fopid": RunStatus.OK, "short_iopid": RunStatus.OK, "short_iopid_disturbance": RunStatus.DIVERGED}
    assert [s[1:] for s in seen] == [(1, 3), (2, 3), (3, 3)]
    (failed,) = result.failed
    assert "t = 0.5" in failed.reason
    assert not read_run(failed.log_path).complete  # the log is kept, marked incomplete
    assert json.loads(failed.metrics_path.read_text())["complete"] is False
    rows = read_results_csv(result.results_path)
    assert {k[0] for k in rows} == {"nominal"} and len(rows) == 2 * SIGNALS_PER_RUN
    manifest = read_manifest(tmp_path)
    assert {r["run"]: r["status"] for r in manifest["runs"]}["short_iopid_disturbance"] == "diverged"


def test_a_crashing_run_is_reported_and_the_rest_complete(tmp_path, monkeypatch):
    import deltasim.simulate

    real = deltasim.simulate.simulate  # what the batch's simulate_into runs

    def flaky(config, log_path=None, **kw):
        if config.controller == "fopid":
            raise RuntimeError("simulated worker crash")
        return real(config, log_path=log_path, **kw)

    monkeypatch.setattr(deltasim.simulate, "simulate", flaky)
    result = run_batch(batch_configs([SHORT], scenarios=[compose("nominal")]), tmp_path, executor=SerialExecutor())
    by_name = {o.run_name: o for o in result.outcomes}
    assert by_name["short_fopid"].status is RunStatus.FAILED
    assert "RuntimeError: simulated worker crash" in by_name["short_fopid"].reason
    assert by_name["short_iopid"].ok


class _LosesJobs:
    """An engine whose workers die after the first job (like a BrokenProcessPool)."""

    def map_unordered(self, fn, jobs):
        jobs = list(jobs)
        yield fn(jobs[0])
        raise RuntimeError("worker process died")


def test_jobs_lost_by_the_executor_are_reported_as_failed_runs(tmp_path):
    result = run_batch(batch_configs([SHORT], scenarios=[compose("nominal")]), tmp_path, executor=_LosesJobs())
    assert [o.status for o in result.outcomes] == [RunStatus.OK, RunStatus.FAILED]
    assert "worker process died" in result.outcomes[1].reason
    assert len(read_results_csv(result.results_path)) == SIGNALS_PER_RUN


def test_cli_batch_exit_status_and_files(tmp_path, capsys):
    trajectory = tmp_path / "short.json"
    trajectory.write_text(json.dumps({"name": "short", "waypoints_mm": [[0, 0, 360], [0, 0, 400], [30, 0, 400]]}))
    out = tmp_path / "ok"
    assert main(["batch", "--traj", str(trajectory), "--condition", "nominal", "--jobs", "1", "--out", str(out), "--no-figures"]) == 0
    err = capsys.readouterr().err
    assert "[1/2] short_" in err and "[2/2] short_" in err and " ok " in err
    assert (out / "report.md").exists() and (out / "short_fopid.mcap").exists() and (out / "short_iopid.metrics.json").exists()

    out = tmp_path / "boom"
    code = main(["batch", "--traj", str(trajectory), "--condition", "nominal", "disturbance", "--ctrl", "iopid", "--jobs", "1",
                 "--out", str(out), "--no-figures", "--disturbance-start", "0.5", "--disturbance-amplitude", "1e9"])
    assert code == ExitCode.RUN_FAILED == 3
    err = capsys.readouterr().err
    assert "short_iopid_disturbance diverged" in err
    assert "short_iopid_disturbance" in (out / "report.md").read_text()
    assert len(read_results_csv(out / "results.csv")) == SIGNALS_PER_RUN  # the nominal run completed


@pytest.mark.parametrize("kwargs, match", [
    (dict(controllers=("pid",)), "FILE.py:NAME"),
    (dict(controllers=("no_such_file.py:Ctrl",)), "no such file"),
    (dict(scenarios=()), "at least one"),
    (dict(gains_source="no_such_gains"), "no_such_gains"),
])
def test_batch_configs_checks_its_inputs(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        batch_configs([SHORT], **kwargs)


def test_duplicate_trajectory_names_are_rejected():
    with pytest.raises(ConfigError, match="short"):
        batch_configs([SHORT, SHORT])


def test_default_batch_is_the_papers_24_runs():
    from deltasim.trajectory import named_trajectory

    configs = batch_configs([named_trajectory(n) for n in ("T3", "T1", "T2")])
    assert len(configs) == 24 and len({c.run_name for c in configs}) == 24
    assert configs[0].run_name == "T1_fopid" and configs[-1].run_name == "T3_iopid_noise"


def _square(x):
    if x == 3:
        raise ValueError("three")
    return x * x


def test_serial_executor_finishes_the_other_jobs_before_raising():
    got = []
    with pytest.raises(ValueError, match="three"):
        for value in SerialExecutor().map_unordered(_square, [1, 2, 3, 4]):
            got.append(value)
    assert got == [1, 4, 16]


def test_executors_satisfy_the_interface():
    assert isinstance(SerialExecutor(), Executor) and isinstance(ProcessExecutor(2), Executor)
    assert isinstance(make_executor(1), SerialExecutor) and isinstance(make_executor(2), ProcessExecutor)
    with pytest.raises(ConfigError, match="jobs"):
        make_executor(0)
