"""`deltasim compare`: two simulators' results on one time base.

Truths: signals whose RMS, difference and correlation are known in closed form, and deltasim's own
results re-exported the way another tool would write them (other units, sign, joint order, time
offset, sample rate, whitespace columns), which must compare as equal.
"""

import json

import numpy as np
import pytest

from deltasim.cli import ExitCode, main
from deltasim.comparison import Series, SeriesOptions, acceleration_jumps, compare, read_series
from deltasim.errors import ConfigError
from deltasim.units import unit_factor

SHORT = {"name": "short", "waypoints_mm": [[0, 0, 360], [0, 0, 450], [120, 60, 450], [0, 0, 400]], "speed_mm_s": 300, "blend_s": 0.15}


@pytest.fixture()
def short_path(tmp_path):
    path = tmp_path / "short.json"
    path.write_text(json.dumps(SHORT))
    return path


def _series(t, values, acceleration=None, label="x"):
    return Series(label, "table", "torque", np.asarray(t, float), np.asarray(values, float), acceleration, ("a", "b", "c"))


def test_closed_form_statistics():
    """A = sin, B = 1.25 sin (joint 1); A = sin, B = cos over whole periods (joint 2, uncorrelated); A = B (joint 3)."""
    t = np.linspace(0.0, 4.0, 40001)
    s, c = np.sin(2 * np.pi * t), np.cos(2 * np.pi * t)
    result = compare(_series(t, np.column_stack([s, s, 2 + s])), _series(t, np.column_stack([1.25 * s, c, 2 + s])))
    j1, j2, j3 = result.joints
    assert j1["rms_a"] == pytest.approx(np.sqrt(0.5), rel=1e-4) and j1["rms_b"] == pytest.approx(1.25 * np.sqrt(0.5), rel=1e-4)
    assert j1["rms_difference_relative"] == pytest.approx(0.25 / 1.25, rel=1e-6) and j1["correlation"] == pytest.approx(1.0, abs=1e-12)
    assert j1["peak_b"] == pytest.approx(1.25, rel=1e-6) and j1["peak_b_time_s"] == pytest.approx(0.25, abs=1e-4)
    assert abs(j2["correlation"]) < 1e-3 and j2["rms_difference_relative"] == pytest.approx(np.sqrt(2), rel=1e-4)
    assert j3["rms_difference"] == 0.0


def test_a_common_grid_over_the_shared_span():
    t_a = np.arange(0.0, 2.0001, 0.001)
    t_b = np.arange(0.5, 3.0001, 0.0004)  # 0.4 ms, as an ADAMS table; starts later, ends later
    f = lambda t: np.column_stack([t**2, np.sin(t), np.exp(-t)])  # noqa: E731
    result = compare(_series(t_a, f(t_a)), _series(t_b, f(t_b)))
    assert result.t_s[0] == pytest.approx(0.5) and result.t_s[-1] == pytest.approx(2.0, abs=1e-9)
    assert result.t_s[1] - result.t_s[0] == pytest.approx(0.001)  # the coarser side's period
    assert max(j["rms_difference_relative"] for j in result.joints) < 1e-6  # linear interpolation of smooth signals
    with pytest.raises(ConfigError, match="share no time span"):
        compare(_series(t_a, f(t_a)), _series(t_a + 5, f(t_a)))


def test_jumps_are_found_and_their_windows_left_out():
    t = np.arange(0.0, 1.0, 0.001)
    acceleration = np.zeros((len(t), 3))
    acceleration[(t >= 0.2) & (t < 0.5), 0] = 3.0  # steps up at 0.2 s and down at 0.5 s
    acceleration[:, 1] = 0.5 * np.sin(2 * np.pi * t)  # smooth: never a jump
    jumps = acceleration_jumps(t, acceleration)
    assert np.allclose(jumps, [0.1995, 0.4995])
    a = _series(t, np.column_stack([t, t, t]), acceleration)
    b = _series(t, np.column_stack([t, t, t]) + np.where(np.abs(t - 0.2) < 0.004, 1.0, 0.0)[:, None])  # B rings at the jump
    ringing = compare(a, b).joints[0]["rms_difference"]
    clean = compare(a, b, exclude_jumps_s=0.005)
    assert ringing > 0.05 and clean.joints[0]["rms_difference"] == 0.0
    assert int(np.sum(~clean.kept)) == 20  # two windows of ±5 ms at 1 ms
    with pytest.raises(ConfigError, match="needs the motion's accelerations"):
        compare(b, b, exclude_jumps_s=0.005)
    assert compare(b, b, exclude_jumps_s=0.005, jump_times_s=(0.2,)).kept.sum() == len(t) - 10


@pytest.mark.parametrize(("unit", "factor"), [("N*m", 1.0), ("N·mm", 1e-3), ("Nmm", 1e-3), ("N.mm", 1e-3), ("kN*m", 1e3), ("lbf*in", 0.112984829)])
def test_torque_units(unit, factor):
    assert unit_factor(unit, "torque") == pytest.approx(factor)


def test_deltasim_results_rewritten_by_another_tool_compare_as_equal(tmp_path, short_path, capsys):
    """`deltasim torques` of a short motion, written as an ADAMS table would hold it: N·mm, the other sign, joints in the
    order 2, 3, 1, time in ms from an offset of 100 ms, every 0.4 ms, whitespace columns under comment lines."""
    assert main(["torques", "--traj", str(short_path), "--out", str(tmp_path), "--no-figure"]) == 0
    ours = tmp_path / "short_torques.csv"
    table = np.genfromtxt(ours, delimiter=",", names=True)
    t = np.arange(0.0, table["t_s"][-1], 0.0004)
    tau = np.column_stack([np.interp(t, table["t_s"], table[f"tau{i}_nm"]) for i in (1, 2, 3)])
    foreign = tmp_path / "adams.tab"
    rows = "\n".join(f" {100 + 1e3 * ti:.6E}  {-1e3 * t2:.8E}  {-1e3 * t3:.8E}  {-1e3 * t1:.8E}" for ti, (t1, t2, t3) in zip(t, tau))
    foreign.write_text(f"! ADAMS/View spreadsheet export\n Time  .delta.J2.Torque  .delta.J3.Torque  .delta.J1.Torque\n{rows}\n")
    argv = ["compare", str(ours), str(foreign), "--b-time-unit", "ms", "--b-shift-ms", "-100", "--b-unit", "N*mm", "--b-sign", "-1",
            "--b-order", "2,3,1", "--out", str(tmp_path)]
    assert main(argv) == 0
    out = capsys.readouterr().out
    document = json.loads((tmp_path / "compare_short_torques_vs_adams.json").read_text())
    for joint in document["joints"]:
        assert joint["rms_difference_relative"] < 1e-4 and joint["correlation"] > 0.99999  # two linear interpolations: measured 1.5-3.2e-5
    assert (tmp_path / "compare_short_torques_vs_adams.png").stat().st_size > 10_000 and "RMS(A-B)" in out
    # a wrong joint order is seen at once
    assert main(argv[:-4] + ["--b-order", "1,2,3", "--out", str(tmp_path), "--no-figure"]) == 0
    wrong = json.loads((tmp_path / "compare_short_torques_vs_adams.json").read_text())
    assert max(j["rms_difference_relative"] for j in wrong["joints"]) > 0.1


def test_a_log_against_itself_and_angles(tmp_path, short_path):
    assert main(["run", "--traj", str(short_path), "--out", str(tmp_path), "--quiet"]) == 0
    log = tmp_path / "short_fopid.mcap"
    same = compare(read_series(log), read_series(log))
    assert all(j["rms_difference"] == 0.0 for j in same.joints)
    assert main(["torques", "--traj", str(short_path), "--out", str(tmp_path), "--no-figure"]) == 0
    angles = compare(read_series(log, "angle"), read_series(tmp_path / "short_torques.csv", "angle"))
    assert all(j["rms_difference"] < 3e-3 for j in angles.joints)  # rad: the closed loop's tracking error at 300 mm/s (1.0-1.6e-3)


@pytest.mark.parametrize(("options", "message"), [
    (["--b-columns", "J1,J2,J9"], "no column 'J9'"),
    (["--b-unit", "N*in"], "unknown torque unit 'N\\*in'"),
    (["--b-time", "clock"], "no column 'clock'"),
    (["--b-order", "1,1,2"], "permutation"),
    (["--b-time-unit", "h"], "unknown time unit"),
    ([], "say which three are the joints with --b-columns"),  # the option of the side at fault, as the parser knows it
])
def test_bad_columns_and_units_are_one_line(tmp_path, capsys, options, message):
    good, table = tmp_path / "good.csv", tmp_path / "other.csv"
    good.write_text("time,J1,J2,J3\n0,1,2,3\n1,1,2,3\n2,1,2,3\n")
    table.write_text("time,J1,J2,J3,J4\n0,1,2,3,4\n1,1,2,3,4\n2,1,2,3,4\n")
    if options and options[0] != "--b-columns":
        options = ["--b-columns", "J1,J2,J3", *options]
    assert main(["compare", str(good), str(table), *options, "--out", str(tmp_path), "--no-figure"]) == ExitCode.INPUT
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "Traceback" not in err
    assert __import__("re").search(message, err), err


def test_series_options_are_checked():
    with pytest.raises(ConfigError, match="sign"):
        read_series(__file__, options=SeriesOptions(sign=(1.0, 2.0, 1.0)))
