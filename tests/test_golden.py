"""The published results stay published: the nominal runs, and T1 under the other three conditions,
are pinned to docs/results.csv, and docs/results.md's tables are that file rendered.

`make reproduce` (scripts/reproduce_paper.py) regenerates docs/results.md, docs/results.csv and the
README's results section together; a change that moves any of the numbers fails here until they
are regenerated (and the change explained).

docs/results.versions.json records the MuJoCo the golden file was made with. When the installed
MuJoCo is another and the numbers moved, the failure says so first ("results made with mujoco X,
installed Y"); when it is another and the numbers agree, the tests pass with a warning that says so.
"""

import json
import warnings
from pathlib import Path

import mujoco
import pytest

from deltasim.batch import read_results_csv
from deltasim.metrics import flatten, load_paper_results
from deltasim.names import Controller, TrajectoryName
from deltasim.report import render_headline, render_tables
from deltasim.scenarios import PRESETS
from deltasim.simulate import RunConfig, simulate
from deltasim.trajectory import named_trajectory

DOCS = Path(__file__).resolve().parent.parent / "docs"
GOLDEN = read_results_csv(DOCS / "results.csv")
RELATIVE_TOLERANCE = 1e-9
"""The runs are deterministic (same floats on the same machine); 1e-9 leaves room for another
CPU's libm and BLAS, and catches any change of the model, the planner or the controllers."""
MADE_WITH = json.loads((DOCS / "results.versions.json").read_text())["mujoco"]


def golden_mismatch(values, golden, key: tuple, made_with: str = MADE_WITH, installed: str = mujoco.__version__) -> str | None:
    """Why the run's `values` ((index, signal, value) rows) are not the golden ones under `key`,
    or None when they agree; the message leads with the MuJoCo versions when they differ."""
    moved = [(index, signal, value, golden[(*key, index, signal)]) for index, signal, value in values
             if value != pytest.approx(golden[(*key, index, signal)], rel=RELATIVE_TOLERANCE)]
    if not moved:
        return None
    index, signal, value, published = moved[0]
    versions = f"results made with mujoco {made_with}, installed {installed}: " if made_with != installed else ""
    return (f"{versions}{'/'.join(key)}: {len(moved)} of {len(values)} values moved beyond rel {RELATIVE_TOLERANCE:g}, "
            f"first {index}.{signal} = {value!r}, published {published!r}")


def check_golden(values, key: tuple) -> None:
    values = list(values)
    problem = golden_mismatch(values, GOLDEN, key)
    if problem is not None:
        pytest.fail(problem)
    if MADE_WITH != mujoco.__version__:
        warnings.warn(f"results made with mujoco {MADE_WITH}, installed {mujoco.__version__}: {'/'.join(key)} agree "
                      f"within rel {RELATIVE_TOLERANCE:g}", stacklevel=2)


@pytest.mark.parametrize("controller", list(Controller))
@pytest.mark.parametrize("trajectory", list(TrajectoryName))
def test_nominal_indexes_equal_the_published_ones(trajectory, controller):
    result = simulate(RunConfig(named_trajectory(trajectory), controller))
    check_golden(flatten(result.indexes), ("nominal", trajectory.value, controller.value))


@pytest.mark.parametrize("controller", list(Controller))
@pytest.mark.parametrize("condition", ["disturbance", "payload", "noise"])
def test_t1_under_each_condition_equals_the_published_run(condition, controller):
    """The batch's runs (seed 0, the preset's scenario) on T1; T2 and T3 under the conditions are
    left to `make compare` to keep the suite short (the nominal test covers every trajectory)."""
    result = simulate(RunConfig(named_trajectory(TrajectoryName.T1), controller, scenario=PRESETS[condition], seed=0))
    check_golden(flatten(result.indexes), (condition, TrajectoryName.T1.value, controller.value))


def test_results_document_is_the_golden_file_rendered():
    document = (DOCS / "results.md").read_text()
    paper = load_paper_results()
    assert render_headline(GOLDEN, paper) in document
    assert render_tables(GOLDEN, paper) in document
    conditions = {key[0] for key in GOLDEN}
    assert conditions == {"nominal", "disturbance", "payload", "noise"}
    assert len(GOLDEN) == len(conditions) * 3 * 2 * 13  # 3 trajectories x 2 controllers x 13 signals


def test_a_moved_result_names_the_mujoco_versions_when_they_differ():
    key = ("nominal", "T1", "fopid")
    rows = [(index, signal, GOLDEN[(*key, index, signal)]) for (*k, index, signal) in GOLDEN if tuple(k) == key]
    assert golden_mismatch(rows, GOLDEN, key, "4.0.1", "4.1.0") is None  # agree: no message, whatever the versions
    moved = [(rows[0][0], rows[0][1], rows[0][2] * (1 + 1e-6)), *rows[1:]]
    message = golden_mismatch(moved, GOLDEN, key, "4.0.1", "4.1.0")
    assert message.startswith("results made with mujoco 4.0.1, installed 4.1.0: nominal/T1/fopid: 1 of 13 values moved")
    assert not golden_mismatch(moved, GOLDEN, key, "4.1.0", "4.1.0").startswith("results made with")
    assert MADE_WITH.count(".") == 2  # docs/results.versions.json names a release
