"""Campaigns end to end on a tiny trajectory (0.2 s): the table, logs of diverged runs, a real
LocalCluster through the command, `dask scheduler` and `dask worker` as separate processes,
resume after SIGKILL equal to an uninterrupted campaign, a killed worker retried, the report."""

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("pyarrow")
pytest.importorskip("distributed")

import pyarrow.parquet as pq

from deltasim.campaign.run import LOGS_DIR, MANIFEST_FILE, PARTS_DIR, RESULTS_FILE, read_results, run_campaign
from deltasim.campaign.sampling import draw_samples
from deltasim.campaign.spec import load_spec
from deltasim.cli import main
from deltasim.errors import ConfigError
from deltasim.executors import SerialExecutor

TINY = {"name": "tiny", "waypoints_mm": [[0, 0, 360], [0, 0, 380]], "blend_s": 0.1, "speed_mm_s": 200}
PARAMETERS = """
[parameters]
payload.mass_kg = { uniform = [0, 10] }
noise.position_deg = { uniform = [0, 0.5] }
delay.steps = { choice = [0, 1, 2] }
noise.distribution = { choice = ["uniform", "gaussian"] }
# a CTC model 100 times too heavy diverges within 5 ms: about one sample in four
mismatch.inertia_scale = { choice = [1.0, 1.0, 1.0, 100.0] }
"""

KILL_ONCE = '''
"""A PD controller that SIGKILLs the Dask worker it is first built in (a marker file says it did)."""
import os
import signal
from pathlib import Path

import numpy as np


class KillOnce:
    def __init__(self, dt_s, marker):
        try:
            from distributed import get_worker

            get_worker()
            in_worker = True
        except Exception:
            in_worker = False
        if in_worker and not Path(marker).exists():
            Path(marker).write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)

    def reset(self, sensors, reference):
        pass

    def torque(self, sensors, reference):
        error = reference.alpha_rad - sensors.alpha_rad
        rate = reference.alpha_dot_rad_s - sensors.alpha_dot_rad_s
        return 1.95 + 400.0 * error + 20.0 * rate
'''


def write_spec(folder: Path, samples: int = 6, chunk_size: int = 2, extra: str = "") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "tiny.json").write_text(json.dumps(TINY))
    path = folder / "tiny.toml"
    path.write_text(f'[campaign]\nname = "tiny"\nsamples = {samples}\nseed = 3\ntrajectories = ["tiny.json"]\n'
                    f"chunk_size = {chunk_size}\n{extra}\n{PARAMETERS}")
    return path


def assert_same_table(a, b) -> None:
    """Value for value, NaN equal to NaN; the same columns, types and campaign metadata."""
    assert a.schema.equals(b.schema, check_metadata=True)
    assert a.num_rows == b.num_rows
    for name in a.column_names:
        for u, v in zip(a.column(name).to_pylist(), b.column(name).to_pylist()):
            assert u == v or (isinstance(u, float) and math.isnan(u) and math.isnan(v)), (name, u, v)


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    """The tiny campaign run in this process, uninterrupted: (spec path, folder, table)."""
    folder = tmp_path_factory.mktemp("serial")
    spec_path = write_spec(folder / "spec")
    out = folder / "out"
    outcome = run_campaign(load_spec(spec_path), out, SerialExecutor())
    assert outcome.complete and not outcome.lost
    return spec_path, out, pq.read_table(out / RESULTS_FILE)


def test_the_table_has_a_row_per_sample_trajectory_and_controller(serial):
    spec_path, out, table = serial
    spec = load_spec(spec_path)
    rows = table.to_pylist()
    assert [(r["sample"], r["controller"]) for r in rows] == [(i, c) for i in range(6) for c in ("fopid", "iopid")]
    samples = draw_samples(spec)
    for r in rows:
        sample = samples[r["sample"]]
        assert r["seed"] == sample.seed and r["trajectory"] == "tiny"
        assert {k: r[k] for k in sample.values} == sample.values
    assert {"rmse_position.x", "rmse_joint.alpha3", "rms_torque.alpha1", "tracking_norm.alpha2", "global_tracking_norm.all",
            "peak_torque_nm", "max_loop_closure_error_mm", "max_platform_tilt_deg", "status", "reason"} <= set(table.column_names)
    diverged = [r for r in rows if r["status"] == "diverged"]
    ok = [r for r in rows if r["status"] == "ok"]
    assert diverged and ok and all(r["mismatch.inertia_scale"] == 100.0 for r in diverged)
    assert all(math.isnan(r["rmse_joint.alpha1"]) and "runaway torque" in r["reason"] for r in diverged)
    assert all(r["rmse_joint.alpha1"] > 0 and r["max_loop_closure_error_mm"] < 1e-2 and r["log"] == "" and r["reason"] == "" for r in ok)
    manifest = json.loads((out / MANIFEST_FILE).read_text())
    assert manifest["complete"] and manifest["fingerprint"] == spec.fingerprint
    assert manifest["statuses"] == {"ok": len(ok), "diverged": len(diverged)}


def test_a_diverged_run_keeps_a_log_that_replay_reads(serial):
    from deltasim.replay import read_log

    _, out, table = serial
    logged = [r for r in table.to_pylist() if r["log"]]
    assert logged and all(r["status"] == "diverged" and r["log"].endswith(".partial.mcap") for r in logged)  # incomplete: says so
    assert sorted(p.name for p in (out / LOGS_DIR).iterdir()) == sorted(r["log"] for r in logged)
    run = read_log(out / LOGS_DIR / logged[0]["log"])
    assert not run.complete and "runaway torque" in run.reason
    assert main(["replay", str(out / LOGS_DIR / logged[0]["log"]), "--info"]) == 0


def test_a_used_folder_needs_resume_and_the_same_spec(serial, tmp_path, capsys):
    spec_path, out, table = serial
    assert main(["campaign", str(spec_path), "--out", str(out)]) == 2
    assert "--resume" in capsys.readouterr().err
    other = write_spec(tmp_path / "other", extra="")
    other.write_text(other.read_text().replace("seed = 3", "seed = 4"))
    assert main(["campaign", str(other), "--out", str(out), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "seed differs" in err and len(err.strip().splitlines()) == 1
    from deltasim.errors import DeltaSimError
    from deltasim.outputs import OutputLock

    with OutputLock(out, "campaign"), pytest.raises(DeltaSimError, match="campaign"):  # another session is writing it
        run_campaign(load_spec(spec_path), out, SerialExecutor(), resume=True)
    again = run_campaign(load_spec(spec_path), out, SerialExecutor(), resume=True)  # all done: nothing runs
    assert again.tasks_run == 0 and again.complete
    assert_same_table(pq.read_table(out / RESULTS_FILE), table)


def test_a_real_local_cluster_gives_the_serial_table(serial, tmp_path, capsys):
    spec_path, _, table = serial
    out = tmp_path / "dask"
    assert main(["campaign", str(spec_path), "--out", str(out), "--workers", "2", "--no-figures"]) == 0
    err = capsys.readouterr().err
    assert "2 worker(s)" in err and "tcp://127.0.0.1:" in err and "dashboard" not in err
    assert "12/12" in err  # the progress bar
    assert_same_table(pq.read_table(out / RESULTS_FILE), table)
    assert (out / "report.md").exists() and (out / "spec.toml").read_text() == spec_path.read_text()
    sessions = json.loads((out / MANIFEST_FILE).read_text())["sessions"]
    assert sessions[0]["workers"] == 2 and sessions[0]["engine"] == "dask LocalCluster"


def test_resume_after_sigkill_equals_an_uninterrupted_campaign(tmp_path):
    """Kill the campaign's whole process group (client, scheduler, workers) with SIGKILL once some
    parts are written; --resume runs only the missing tasks; the table equals the uninterrupted one."""
    spec_path = write_spec(tmp_path / "spec", samples=16, chunk_size=1)
    out = tmp_path / "killed"
    command = [sys.executable, "-m", "deltasim.cli", "campaign", str(spec_path), "--out", str(out), "--workers", "1", "--quiet", "--no-figures"]
    process = subprocess.Popen(command, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    parts = out / PARTS_DIR
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline and process.poll() is None:
            if parts.is_dir() and len(list(parts.glob("part-*.parquet"))) >= 3:
                break
            time.sleep(0.01)
        os.killpg(process.pid, signal.SIGKILL)
    finally:
        process.wait(timeout=30)
    done_at_kill = len(list(parts.glob("part-*.parquet")))
    assert process.returncode == -signal.SIGKILL, process.stderr.read().decode() if process.stderr else ""
    assert 3 <= done_at_kill < 32, done_at_kill  # midway: some tasks done, some not
    assert not (out / RESULTS_FILE).exists()

    assert main(["campaign", str(spec_path), "--out", str(out), "--resume", "--workers", "1", "--quiet", "--no-figures"]) == 0
    sessions = json.loads((out / MANIFEST_FILE).read_text())["sessions"]
    assert sessions[-1]["tasks_done_before"] >= done_at_kill and sessions[-1]["tasks_run"] == 32 - sessions[-1]["tasks_done_before"]
    assert not [p for p in (*out.iterdir(), *parts.iterdir(), *(out / LOGS_DIR).iterdir()) if p.name.startswith(".") and ".tmp" in p.name]

    uninterrupted = tmp_path / "uninterrupted"
    run_campaign(load_spec(spec_path), uninterrupted, SerialExecutor())
    assert_same_table(pq.read_table(out / RESULTS_FILE), pq.read_table(uninterrupted / RESULTS_FILE))
    assert sorted(p.name for p in (out / LOGS_DIR).iterdir()) == sorted(p.name for p in (uninterrupted / LOGS_DIR).iterdir())


def test_a_worker_killed_mid_campaign_is_retried(tmp_path):
    folder = tmp_path / "spec"
    folder.mkdir()
    (folder / "killonce.py").write_text(KILL_ONCE)
    marker = tmp_path / "killed"
    spec_path = write_spec(folder, samples=4, extra=f'controllers = ["fopid", "killonce.py:KillOnce"]\ncontroller_args = {{ marker = "{marker}" }}')
    out = tmp_path / "out"
    assert main(["campaign", str(spec_path), "--out", str(out), "--workers", "2", "--quiet", "--no-figures"]) == 0
    assert marker.exists()  # a worker did die mid-task
    table = pq.read_table(out / RESULTS_FILE)
    assert table.num_rows == 8 and set(table.column("controller").to_pylist()) == {"fopid", "KillOnce"}
    reference = tmp_path / "reference"
    run_campaign(load_spec(spec_path), reference, SerialExecutor())
    assert_same_table(table, pq.read_table(reference / RESULTS_FILE))


@pytest.fixture
def dask_processes(tmp_path):
    """`dask scheduler` and one `dask worker` as separate processes on 127.0.0.1; yields the address."""
    scheduler_file = tmp_path / "scheduler.json"
    scheduler = subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                  "--scheduler-file", str(scheduler_file)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    worker = None
    try:
        deadline = time.monotonic() + 60
        while not scheduler_file.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        address = json.loads(scheduler_file.read_text())["address"]
        worker = subprocess.Popen([sys.executable, "-m", "dask", "worker", "--scheduler-file", str(scheduler_file), "--nworkers", "1",
                                   "--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard"], cwd=tmp_path,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        from distributed import Client

        with Client(address, timeout="30s") as client:
            client.wait_for_workers(1, timeout=60)
        yield address
    finally:
        for process in (worker, scheduler):  # the worker first, so that it does not wait for the scheduler
            if process is not None:
                process.terminate()
                try:
                    process.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()


def test_campaign_and_batch_on_separate_scheduler_and_worker_processes(serial, dask_processes, tmp_path, capsys):
    spec_path, _, table = serial
    assert dask_processes.startswith("tcp://127.0.0.1:")
    out = tmp_path / "remote"
    assert main(["campaign", str(spec_path), "--out", str(out), "--scheduler", dask_processes, "--quiet", "--no-figures"]) == 0
    assert capsys.readouterr().err == ""  # --quiet: only problems are shown
    assert json.loads((out / MANIFEST_FILE).read_text())["sessions"][0]["workers"] == 1
    assert_same_table(pq.read_table(out / RESULTS_FILE), table)
    assert json.loads((out / MANIFEST_FILE).read_text())["sessions"][0]["engine"] == f"dask scheduler {dask_processes}"

    batch = tmp_path / "batch"
    assert main(["batch", "--traj", str(spec_path.parent / "tiny.json"), "--ctrl", "fopid", "--condition", "nominal", "payload",
                 "--scheduler", dask_processes, "--out", str(batch), "--no-report", "--quiet"]) == 0
    assert (batch / "tiny_fopid.mcap").exists() and (batch / "tiny_fopid_payload.metrics.json").exists()
    assert json.loads((batch / "batch.json").read_text())["settings"]["executor"] == "DaskExecutor"


class FailsOnce(SerialExecutor):
    """Loses its second job (as if a task raised), runs the others."""

    def map_unordered(self, fn, jobs):
        jobs = list(jobs)

        def maybe(job):
            if job is jobs[1]:
                raise RuntimeError("lost in transit")
            return fn(job)

        yield from super().map_unordered(maybe, jobs)


def test_a_lost_task_leaves_the_others_and_resume_finishes(serial, tmp_path):
    spec_path, _, table = serial
    out = tmp_path / "lost"
    outcome = run_campaign(load_spec(spec_path), out, FailsOnce())
    assert [why for _, why in outcome.lost] == ["RuntimeError: lost in transit"] and outcome.results_path is None
    assert outcome.tasks_run == outcome.tasks - 1 and not (out / RESULTS_FILE).exists()
    assert read_results(out).num_rows == table.num_rows - 2  # a partial table can be read (and reported)
    with pytest.raises(ConfigError, match="--resume"):
        run_campaign(load_spec(spec_path), out, SerialExecutor())
    finished = run_campaign(load_spec(spec_path), out, SerialExecutor(), resume=True)
    assert finished.tasks_run == 1 and finished.complete
    assert_same_table(pq.read_table(out / RESULTS_FILE), table)


def test_keep_logs_keeps_every_runs_log(tmp_path):
    from deltasim.replay import read_log

    spec_path = write_spec(tmp_path / "spec", samples=3, extra='controllers = ["iopid"]')
    out = tmp_path / "out"
    run_campaign(load_spec(spec_path), out, SerialExecutor(), keep_logs=True)
    rows = pq.read_table(out / RESULTS_FILE).to_pylist()
    assert all(r["log"] for r in rows)
    for r in rows:
        assert read_log(out / LOGS_DIR / r["log"]).complete == (r["status"] == "ok") == (not r["log"].endswith(".partial.mcap"))


def test_report_only_regenerates_the_report_and_figures(serial, tmp_path, capsys):
    from deltasim.campaign.stats import wilson_interval

    _, out, table = serial
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    for name in ("report.md", "statistics.json", "figures"):
        path = copy / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()
    shutil.rmtree(copy / PARTS_DIR)  # the final table alone is enough
    assert main(["campaign", "--report-only", str(copy)]) == 0
    text = (copy / "report.md").read_text()
    rows = table.to_pylist()
    k = sum(r["status"] == "diverged" for r in rows if r["controller"] == "fopid")
    low, high = wilson_interval(k, 6)
    assert f"| tiny | fopid | 6 | {k} | {100 * k / 6:.1f} % | {100 * low:.1f} % – {100 * high:.1f} % | 0 |" in text
    for section in ("## Divergence probability", "## Indexes over the completed runs", "## FOPID / IOPID, paired by sample",
                    "## Sensitivity", "## Named parameters", "## Where runs diverge", "## Figures"):
        assert section in text
    assert sorted(p.name for p in (copy / "figures").iterdir()) == ["distributions_tiny.png", "failures_tiny.png", "parameters_tiny.png"]
    statistics = json.loads((copy / "statistics.json").read_text())
    assert {r["controller"]: r["diverged"] for r in statistics["failures"]}["fopid"] == k
