"""The example controllers (examples/controllers/): they run as plug-ins, track as control theory
says they should, use nothing but the public API, and the comparison document agrees with results.md.

Short trajectories keep this file to a few seconds of simulation (1.6 s of motion per run).
"""

import ast
import hashlib
import importlib.util
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from deltasim.batch import read_results_csv
from deltasim.cli import main
from deltasim.control import PlannedController
from deltasim.control.ctc import planned_state
from deltasim.dynamics import PhysicalModel, load_parameters
from deltasim.geometry import PAPER_GEOMETRY
from deltasim.kinematics import DeltaKinematics
from deltasim.plant import DeltaPlant
from deltasim.scenarios import compose
from deltasim.simulate import RunConfig, simulate
from deltasim.trajectory import joint_reference, named_trajectory, trajectory_from_dict

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples" / "controllers"
PD = f"{EXAMPLES / 'pd_gravity' / 'controller.py'}:PDGravity"
SMC = f"{EXAMPLES / 'sliding_mode' / 'controller.py'}:SlidingMode"
SHORT_DICT = {"name": "short", "waypoints_mm": [[0, 0, 360], [0, 0, 430], [40, 20, 430]]}
SHORT = trajectory_from_dict(SHORT_DICT)
KINEMATICS = DeltaKinematics(PAPER_GEOMETRY)
PLANNED = planned_state(joint_reference(SHORT, KINEMATICS, dt_s=0.001))


def _load(path: Path):
    spec = importlib.util.spec_from_file_location(f"example_{path.parent.name}_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


DESIGN = _load(EXAMPLES / "design.py")
SLIDING = _load(EXAMPLES / "sliding_mode" / "controller.py")


def _errors(result):
    """(q̃, q̃̇) as the controller saw them, rad and rad/s, (N, 3)."""
    s = result.series
    return s.alpha_measured_rad - s.reference_alpha_rad, s.alpha_dot_measured_rad_s - s.reference_alpha_dot_rad_s


def _sliding_variable(result, lambda_1_s: float) -> np.ndarray:
    """s = q̃̇ + 2Λq̃ + Λ²∫q̃ recomputed from the log's series (the integral as the controller sums it)."""
    error, rate = _errors(result)
    integral = np.cumsum(error, axis=0) * result.config.dt_s
    return rate + 2 * lambda_1_s * error + lambda_1_s**2 * integral


# -- PD with gravity compensation --------------------------------------------------------------
def test_pd_gravity_error_is_the_inertial_torque_it_does_not_feed_forward():
    # With the plant's own gravity, what PD + g(q) leaves is the inertial torque M(q) q̈_d it does not
    # feed forward; quasi-statically (the loop's 40-60 rad/s is far above the planner's content)
    # |q̃| <= max eig M(q) · max|q̈_d| / K_p. M(q) from the physical model, not from the controller.
    result = simulate(RunConfig(SHORT, PD))
    error, _ = _errors(result)
    parameters = DeltaPlant(PAPER_GEOMETRY).physical_parameters().values
    inertia = max(np.linalg.eigvalsh(-DESIGN.joint_inertia(PhysicalModel(PAPER_GEOMETRY), KINEMATICS, PLANNED.position_m[k],
                                                           PLANNED.alpha_rad[k], parameters)).max()
                  for k in range(0, len(PLANNED.alpha_rad), 50))
    bound_rad = inertia * np.abs(PLANNED.alpha_ddot_rad_s2).max() / 450.0
    assert 0.2 * bound_rad < np.abs(error).max() <= bound_rad  # measured 0.050° against 0.134°
    assert result.stops == {}


def test_pd_gravity_under_an_unknown_payload_sags_by_its_weight_over_kp():
    # Textbook: without integral action a constant unmodelled load L leaves q̃ = L / K_p. The load is
    # the payload's share of the physical model's torque along the plan (10 kg on the platform).
    result = simulate(RunConfig(SHORT, PD, scenario=compose("payload")))
    error, _ = _errors(result)
    load_nm = np.abs(PhysicalModel(PAPER_GEOMETRY).regressor(PLANNED) @ np.array([0.0, 0.0, 10.0])).max()
    np.testing.assert_allclose(np.abs(error).max(), load_nm / 450.0, rtol=0.10)  # 1.61° against 1.56°: the rest is inertia


def test_pd_gravity_checks_its_arguments():
    with pytest.raises(ValueError, match="kp_nm_rad"):
        _load(EXAMPLES / "pd_gravity" / "controller.py").PDGravity(0.001, kp_nm_rad=-1)
    with pytest.raises(ValueError, match="gravity_at"):
        _load(EXAMPLES / "pd_gravity" / "controller.py").PDGravity(0.001, gravity_at="somewhere")


# -- sliding mode --------------------------------------------------------------------------------
@pytest.mark.parametrize("condition", ["nominal", "payload"])
def test_sliding_mode_never_leaves_its_boundary_layer(condition):
    # The run starts on the reference (s = 0). With K above the model error (286 rad/s² for the
    # payload, below), Slotine & Li's boundary layer |s| <= Φ is invariant; inside it the integral
    # surface bounds the error by |q̃| <= 2Φ/(eΛ) (the L1 norm of p/(p+Λ)²). s is recomputed here
    # from the logged errors, not read from the controller.
    lam, phi = 10.0, 1.0
    result = simulate(RunConfig(SHORT, SMC, scenario=compose(condition)))
    s = _sliding_variable(result, lam)
    error, _ = _errors(result)
    assert np.abs(s).max() < phi  # measured 0.023 (nominal), 0.47 (payload)
    assert np.abs(error).max() <= 2 * phi / (math.e * lam)
    assert max(result.indexes["rmse_joint"].values()) < (0.02 if condition == "nominal" else 0.5)  # deg; FOPID: 0.89° with the payload


def test_the_switching_gain_exceeds_the_payload_model_error():
    # The design rule of the default K: above the worst model error of the payload condition along
    # T1 (computed-torque model with the authors' θ against the physical model with the robot's
    # parameters and 10 kg more on the platform), in joint-acceleration units.
    reference = joint_reference(named_trajectory("T1"), KINEMATICS, dt_s=0.001)
    state = planned_state(reference)
    theta = load_parameters("authors")
    truth = DeltaPlant(PAPER_GEOMETRY).physical_parameters().values + np.array([0.0, 0.0, 10.0])
    error = PhysicalModel(PAPER_GEOMETRY).regressor(state) @ truth - theta.dynamic_model(PAPER_GEOMETRY).regressor(state) @ theta.values
    bound = np.abs(error).max() / abs(theta.values[0])
    default_k = SLIDING.SlidingMode(0.001).surface.k_rad_s2
    assert 1.2 * bound < default_k  # 286 rad/s² against 400


def test_sliding_mode_linear_part_is_stable_at_1_khz_for_the_payload_inertia():
    # Inside the layer the law is linear; computed torque scales it by β = θ1 / eig M(q), 0.048-0.61
    # on this robot (design.py). Stable over [β_min / 2, 2 β_max]: a gain margin of 2 both ways.
    kv, kp, ki = DESIGN.sliding_mode_linear_gains(10.0, 400.0, 1.0, integral=True)
    assert (kv, kp, ki) == (420.0, 8100.0, 40000.0)
    for beta in (0.024, 0.048, 0.2, 0.61, 1.22):
        assert DESIGN.linear_loop_radius(kv, kp, ki, beta) < 1.0
    # and the sampled model is right about instability: Λ = 40, Φ = 4 fails below β ≈ 0.09
    assert DESIGN.linear_loop_radius(*DESIGN.sliding_mode_linear_gains(40.0, 400.0, 4.0, True), 0.048) > 1.0


def test_sliding_mode_planned_and_plain_forms_give_the_same_run():
    class PlainOnly:  # hides prepare/torque_at, so the loop calls torque(sensors, reference)
        def __init__(self):
            self.inner = SLIDING.SlidingMode(0.001)

        def reset(self, sensors, reference):
            self.inner.reset(sensors, reference)

        def torque(self, sensors, reference):
            return self.inner.torque(sensors, reference)

    smc = SLIDING.SlidingMode(0.001)
    assert isinstance(smc, PlannedController) and not isinstance(PlainOnly(), PlannedController)
    planned = simulate(RunConfig(SHORT, "planned:SlidingMode"), controller=smc)
    plain = simulate(RunConfig(SHORT, "plain:SlidingMode"), controller=PlainOnly())
    np.testing.assert_allclose(plain.series.torque_nm, planned.series.torque_nm, rtol=0, atol=1e-12)  # N·m


def test_sliding_mode_reset_clears_the_integral():
    smc = SLIDING.SlidingMode(0.001)
    first = simulate(RunConfig(SHORT, "again:SlidingMode"), controller=smc)
    second = simulate(RunConfig(SHORT, "again:SlidingMode"), controller=smc)
    np.testing.assert_array_equal(first.series.torque_nm, second.series.torque_nm)


# -- through the command line ---------------------------------------------------------------------
def test_both_examples_run_in_deltasim_run_and_batch(tmp_path, capsys):
    short = tmp_path / "short.json"
    short.write_text(json.dumps(SHORT_DICT))
    assert main(["run", "--traj", str(short), "--ctrl", PD, "--ctrl-args", '{"kp_nm_rad": 600, "kd_nms_rad": 25}',
                 "--out", str(tmp_path / "run"), "--quiet"]) == 0
    args_label = hashlib.sha256(b'{"kd_nms_rad":25,"kp_nm_rad":600}').hexdigest()[:8]  # --ctrl-args name the run
    metrics = json.loads((tmp_path / "run" / f"short_PDGravity_args-{args_label}.metrics.json").read_text())
    assert metrics["complete"] and max(metrics["indexes"]["rmse_joint"].values()) < 0.05
    out = tmp_path / "batch"
    assert main(["batch", "--traj", str(short), "--ctrl", "fopid", "iopid", PD, SMC, "--condition", "nominal",
                 "--jobs", "1", "--out", str(out), "--no-report", "--quiet"]) == 0
    results = read_results_csv(out / "results.csv")
    assert {k[2] for k in results} == {"fopid", "iopid", "PDGravity", "SlidingMode"}
    capsys.readouterr()


# -- public API only ------------------------------------------------------------------------------
CONTROLLER_MODULES = {"deltasim.control", "deltasim.control.ctc", "deltasim.dynamics", "deltasim.geometry",
                      "deltasim.kinematics", "deltasim.plant"}
"""What a controller may import: the interface, computed torque, the models, the robot's data."""
TOOL_MODULES = CONTROLLER_MODULES | {"deltasim.simulate", "deltasim.scenarios", "deltasim.trajectory", "deltasim.executors",
                                     "deltasim.errors"}
"""What the examples' design and sweep scripts may import besides."""
STANDARD_LIBRARY = {"__future__", "argparse", "itertools", "json", "math", "pathlib", "sys"}


def _imports(path: Path) -> list[tuple[str, list[str]]]:
    """(module, imported names) of every import statement in a file."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [(a.name, []) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            found.append((node.module or "", [a.name for a in node.names]))
    return found


@pytest.mark.parametrize("path", sorted(EXAMPLES.rglob("*.py")), ids=lambda p: str(p.relative_to(EXAMPLES)))
def test_examples_use_only_the_public_api(path):
    allowed = CONTROLLER_MODULES if path.name == "controller.py" else TOOL_MODULES
    for module, names in _imports(path):
        top = module.split(".")[0]
        assert top != "mujoco", f"{path.name} imports MuJoCo"
        if top == "deltasim":
            assert module in allowed, f"{path.name} imports {module}"
            assert not any(n.startswith("_") for n in names), f"{path.name} imports private {names} from {module}"
        else:
            assert top in STANDARD_LIBRARY | {"numpy"}, f"{path.name} imports {module}"
    private = [n.attr for n in ast.walk(ast.parse(path.read_text()))
               if isinstance(n, ast.Attribute) and n.attr.startswith("_") and not n.attr.startswith("__")
               and not (isinstance(n.value, ast.Name) and n.value.id == "self")]
    assert not private, f"{path.name} reaches into private attributes {private}"


def test_each_example_has_a_readme():
    for folder in (EXAMPLES / "pd_gravity", EXAMPLES / "sliding_mode"):
        text = (folder / "README.md").read_text()
        assert "deltasim run" in text and "References" in text


# -- the comparison document ----------------------------------------------------------------------
def _doc_tables(text: str) -> dict[tuple[str, str, str, str, str], str]:
    """{(condition, trajectory, controller, index label, signal label): cell} of docs/controllers.md's per-condition tables."""
    cells, condition = {}, None
    header: list[str] = []
    index = ""
    for line in text.splitlines():
        heading = re.match(r"## As Table \d+ — .*\(`(\w+)`\)", line)
        if heading:
            condition, header = heading.group(1), []
            continue
        if condition is None or not line.startswith("|") or line.startswith("|:") or line.startswith("|-"):
            continue
        row = [c.strip() for c in line.strip("|").split("|")]
        if row[0] == "Performance index":
            header = row
            continue
        index = row[0] or index
        for name, cell in zip(header[2:], row[2:]):
            trajectory, controller = name.split(" ", 1)
            cells[(condition, trajectory, controller, index, row[1])] = cell
    return cells


def test_the_comparison_document_has_the_fopid_and_iopid_numbers_of_results_md():
    from deltasim.metrics import INDEX_UNITS
    from deltasim.report import INDEX_LABELS, SIGNAL_LABELS

    cells = _doc_tables((ROOT / "docs" / "controllers.md").read_text())
    golden = read_results_csv(ROOT / "docs" / "results.csv")
    checked = 0
    for (condition, trajectory, controller, index, signal), value in golden.items():
        label = f"{INDEX_LABELS[index]} [{INDEX_UNITS[index]}]"
        cell = cells[(condition, trajectory, controller, label, SIGNAL_LABELS[signal])]
        assert cell == (f"{value:.4g}" if abs(value) < 1000 else f"{value:.0f}"), (condition, trajectory, controller, index, signal)
        checked += 1
    assert checked == 4 * 3 * 2 * 13  # conditions x trajectories x controllers x (index, signal)
    assert {k[2] for k in cells} == {"fopid", "iopid", "PDGravity", "SlidingMode"}


def test_the_own_controller_page_example_runs(tmp_path):
    # The ~30-line controller of docs/own-controller.md, as printed there, tracks the short path.
    text = (ROOT / "docs" / "own-controller.md").read_text()
    code = re.search(r"```python\n(# my_controller\.py.*?)```", text, re.S)
    assert code, "docs/own-controller.md has no '# my_controller.py' code block"
    assert len(code.group(1).splitlines()) <= 40
    path = tmp_path / "my_controller.py"
    path.write_text(code.group(1))
    result = simulate(RunConfig(SHORT, f"{path}:MyController"))
    assert max(result.indexes["rmse_joint"].values()) < 0.1  # deg
