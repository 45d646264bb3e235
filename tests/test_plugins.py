"""Controllers users bring: loaded from a file or a module, run through the plain interface,
recorded in the log, and stopped with one line when they misbehave."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from deltasim.cli import main
from deltasim.control.plugins import ControllerSpec, load_controller, parse_controller_args
from deltasim.errors import ConfigError, ControllerError
from deltasim.logs import read_run
from deltasim.simulate import RunConfig, simulate
from deltasim.trajectory import trajectory_from_dict

HERE = Path(__file__).resolve().parent
PLUGINS = HERE / "plugins" / "controllers.py"
SHORT = trajectory_from_dict({"name": "short", "waypoints_mm": [[0, 0, 360], [0, 0, 430], [40, 20, 430]]})
EXIT_INPUT, EXIT_DIVERGED = 2, 3


def _spec(name: str) -> str:
    return f"{PLUGINS}:{name}"


def test_a_plugin_tracks_through_the_plain_interface(tmp_path):
    log = tmp_path / "pd.mcap"
    r = simulate(RunConfig(SHORT, _spec("PDGravity"), controller_args='{"kp": 6400, "kd": 160}'), log_path=log)
    # The arguments are in the name: the sha256 of their JSON with sorted keys, 8 hex digits.
    assert r.config.run_name == "short_PDGravity_args-" + hashlib.sha256(b'{"kd":160,"kp":6400}').hexdigest()[:8]
    assert max(r.indexes["rmse_joint"].values()) < 0.5  # deg: a PD with gravity compensation follows
    run = read_run(log)
    spec = run.metadata["controller_spec"]
    assert run.metadata["controller"] == "PDGravity" and spec["args"] == {"kp": 6400, "kd": 160}
    assert spec["sha256"] == hashlib.sha256(PLUGINS.read_bytes()).hexdigest()


def test_functions_and_modules_are_factories_too(monkeypatch):
    monkeypatch.syspath_prepend(str(HERE / "plugins"))
    by_function = simulate(RunConfig(SHORT, _spec("make_pd")))
    by_module = simulate(RunConfig(SHORT, "controllers:PDGravity"))
    np.testing.assert_array_equal(by_function.series.torque_nm, by_module.series.torque_nm)


def test_a_controller_object_runs_through_the_python_api():
    from deltasim.control.ctc import ComputedTorque
    from deltasim.control.gains import load_gains, make_controller
    from deltasim.dynamics import load_parameters
    from deltasim.geometry import PAPER_GEOMETRY

    class Plain:  # the built-in FOPID seen only through the plain interface
        def __init__(self):
            self.ctc = ComputedTorque(make_controller("fopid", load_gains("fopid")), load_parameters("authors"), PAPER_GEOMETRY)

        def reset(self, sensors, reference):
            self.ctc.reset()

        def torque(self, sensors, reference):
            return self.ctc.torque(sensors, reference)

    builtin = simulate(RunConfig(SHORT, "fopid"))
    plain = simulate(RunConfig(SHORT, "plain_fopid:Plain"), controller=Plain())
    # the same controller through the plain interface: the same run, to the last digit
    np.testing.assert_array_equal(plain.series.torque_nm, builtin.series.torque_nm)
    assert plain.indexes == builtin.indexes


@pytest.mark.parametrize("mode, says", [
    ("raise", "raised RuntimeError: sensor fusion diverged in torque()"),
    ("shape", "of shape (2,), not three torques"),
    ("nan", "not finite"),
    ("runaway", "beyond ±500 N·m"),
])
def test_a_failing_controller_stops_the_run_with_its_name_step_and_time(tmp_path, mode, says):
    log = tmp_path / f"{mode}.mcap"
    config = RunConfig(SHORT, _spec("Failing"), controller_args=json.dumps({"mode": mode, "after_s": 0.3}))
    with pytest.raises(ControllerError, match="controller Failing") as info:
        simulate(config, log_path=log)
    message = str(info.value)
    assert says in message and "at step 300 (t = 0.300 s)" in message
    run = read_run(log.with_name(f"{mode}.partial.mcap"))  # an incomplete log keeps its partial name
    assert not run.complete and says in run.reason
    assert len(run) == 300 and np.all(np.isfinite(run.torque_nm))  # every step before the failure, kept


def test_cli_runs_a_plugin_and_a_failing_one_exits_like_a_divergence(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", "--traj", "T1", "--ctrl", _spec("PDGravity"), "--out", str(out), "--quiet"]) == 0
    assert (out / "T1_PDGravity.mcap").exists()
    code = main(["run", "--traj", "T1", "--ctrl", _spec("Failing"), "--ctrl-args", '{"mode": "raise"}', "--out", str(out), "--quiet"])
    assert code == EXIT_DIVERGED
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "controller Failing raised RuntimeError" in err[0]


@pytest.mark.parametrize("spec, args, says", [
    ("no_such_file.py:Ctrl", {}, "no such file"),
    (f"{PLUGINS}:Nothing", {}, "has no class or function 'Nothing'"),
    (f"{PLUGINS}:authors", {}, "has no class or function 'authors'"),
    (f"{PLUGINS}:NotAController", {}, "without reset and torque"),
    (f"{PLUGINS}:Constant", {"colour": "red"}, "unexpected keyword argument 'colour'"),
    ("no.such.module:Ctrl", {}, "cannot import module"),
    ("Ctrl", {}, "FILE.py:NAME"),
    (f"{PLUGINS}:1bad", {}, "FILE.py:NAME"),
])
def test_bad_plugin_specs_are_one_line_errors(spec, args, says):
    with pytest.raises(ConfigError, match=None) as info:
        load_controller(ControllerSpec(spec), 0.001, args)
    assert says in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("text", ["[1, 2]", "{bad json", '{"a": NaN}', "3"])
def test_ctrl_args_must_be_a_json_object(text):
    with pytest.raises(ConfigError, match="--ctrl-args"):
        parse_controller_args(text)


def test_the_constant_controller_costs_little():
    # a trivial plug-in runs end to end (its per-step cost is in scripts/bench.py, not asserted)
    r = simulate(RunConfig(SHORT, _spec("Constant")))
    np.testing.assert_allclose(r.series.torque_nm, 1.95)
