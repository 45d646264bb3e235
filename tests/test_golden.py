"""The published results stay published: the nominal runs, and T1 under the other three conditions,
are pinned to docs/results.csv, and docs/results.md's tables are that file rendered.

`make reproduce` (scripts/reproduce_paper.py) regenerates docs/results.md, docs/results.csv and the
README's results section together; a change that moves any of the numbers fails here until they
are regenerated (and the change explained).
"""

from pathlib import Path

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


@pytest.mark.parametrize("controller", list(Controller))
@pytest.mark.parametrize("trajectory", list(TrajectoryName))
def test_nominal_indexes_equal_the_published_ones(trajectory, controller):
    result = simulate(RunConfig(named_trajectory(trajectory), controller))
    for index, signal, value in flatten(result.indexes):
        published = GOLDEN[("nominal", trajectory.value, controller.value, index, signal)]
        assert value == pytest.approx(published, rel=RELATIVE_TOLERANCE), (trajectory, controller, index, signal)


@pytest.mark.parametrize("controller", list(Controller))
@pytest.mark.parametrize("condition", ["disturbance", "payload", "noise"])
def test_t1_under_each_condition_equals_the_published_run(condition, controller):
    """The batch's runs (seed 0, the preset's scenario) on T1; T2 and T3 under the conditions are
    left to `make compare` to keep the suite short (the nominal test covers every trajectory)."""
    result = simulate(RunConfig(named_trajectory(TrajectoryName.T1), controller, scenario=PRESETS[condition], seed=0))
    for index, signal, value in flatten(result.indexes):
        published = GOLDEN[(condition, TrajectoryName.T1.value, controller.value, index, signal)]
        assert value == pytest.approx(published, rel=RELATIVE_TOLERANCE), (condition, controller, index, signal)


def test_results_document_is_the_golden_file_rendered():
    document = (DOCS / "results.md").read_text()
    paper = load_paper_results()
    assert render_headline(GOLDEN, paper) in document
    assert render_tables(GOLDEN, paper) in document
    conditions = {key[0] for key in GOLDEN}
    assert conditions == {"nominal", "disturbance", "payload", "noise"}
    assert len(GOLDEN) == len(conditions) * 3 * 2 * 13  # 3 trajectories x 2 controllers x 13 signals
