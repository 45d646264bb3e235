"""Tests of the 6-1-6 planner, the named trajectories, trajectory files and the joint reference.

Ground truth: the authors' planner output (deltasim/data/reference/authors_planner_*.txt, copied from
tartanus/Parallel-Delta-Robot), the closed-form blend polynomial of Section 2.6.2, and finite
differences of positions and of the inverse kinematics.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from deltasim.errors import TrajectoryError
from deltasim.geometry import PAPER_GEOMETRY
from deltasim.kinematics import DeltaKinematics
from deltasim.names import TrajectoryName
from deltasim.resources import data_path
from deltasim.trajectory import (
    JointReference,
    TrajectorySpec,
    joint_reference,
    load_trajectory,
    named_trajectory,
    resolve_trajectory,
    sample,
    sample_jerk,
    trajectory_from_dict,
    validate,
)

REFERENCE = data_path("reference")
TRAJECTORIES = data_path("trajectories")
EXAMPLES = sorted(TRAJECTORIES.glob("*.json"))
AUTHORS_XYZ_MM = np.loadtxt(REFERENCE / "authors_planner_xyz_mm.txt")
AUTHORS_JOINT_RAD = np.loadtxt(REFERENCE / "authors_planner_joint_rad.txt")


@pytest.fixture(scope="module")
def kinematics() -> DeltaKinematics:
    return DeltaKinematics(PAPER_GEOMETRY)


def _mm(*points):
    return tuple(tuple(c * 1e-3 for c in p) for p in points)


def _write(tmp_path, content) -> Path:
    path = tmp_path / "traj.json"
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    return path


# -- the authors' file ----------------------------------------------------------------------------
def test_t3_reproduces_authors_planner_file_within_0p01_mm():
    # The file's k-th row (k = 1..2566) is the planner at k·5 ms; its time column is that value
    # rounded to 4 decimals with drift, so the planner is evaluated on the exact grid.
    spec = named_trajectory("T3")
    k = np.arange(1, len(AUTHORS_XYZ_MM) + 1)
    assert np.max(np.abs(AUTHORS_XYZ_MM[:, 0] - 0.005 * k)) <= 0.00021  # s: the drift of the column
    p, _, _ = sample(spec, 0.005 * k)
    error_mm = np.abs(p * 1e3 - AUTHORS_XYZ_MM[:, 1:])
    assert error_mm.max() < 0.01  # mm, at every one of the 2566 samples (measured 4.8e-5)


def test_authors_time_column_is_not_the_sampling_grid():
    # Why the planner is evaluated at k·5 ms: at the file's rounded, drifting times it misses
    # the file by more than the 0.01 mm the exact grid achieves (measured 0.020 mm).
    p, _, _ = sample(named_trajectory("T3"), AUTHORS_XYZ_MM[:, 0])
    assert np.abs(p * 1e3 - AUTHORS_XYZ_MM[:, 1:]).max() > 0.01  # mm


def test_t3_segment_start_times_match_the_file():
    expected = [0.005, 1.605, 3.810, 6.015, 8.220, 10.425, 11.630]  # s, deltasim/data/reference/README.md (planner timing)
    spec = named_trajectory("T3")
    np.testing.assert_allclose(spec.segment_start_times_s, expected, rtol=0, atol=1e-12)
    assert spec.duration_s == pytest.approx(12.83, abs=1e-12)  # s: the file's last sample


def test_joint_reference_matches_authors_joint_file_within_1e_4_rad(kinematics):
    ref = joint_reference(named_trajectory("T3"), kinematics, dt_s=0.001)
    every_5ms = ref.alpha_rad[5::5]  # t = 5 ms, 10 ms, ... like the file's rows
    assert every_5ms.shape == AUTHORS_JOINT_RAD[:, 1:].shape
    assert np.abs(every_5ms - AUTHORS_JOINT_RAD[:, 1:]).max() < 1e-4  # rad (file rounded to 5e-5)


# -- the 6-1-6 profile ----------------------------------------------------------------------------
def _in_motion_times(spec, n=4000, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0.0, spec.duration_s + 0.5, n)


@pytest.mark.parametrize("name", TrajectoryName.values())
def test_velocity_and_acceleration_match_finite_differences_of_position(name):
    spec = named_trajectory(name)
    t = _in_motion_times(spec)
    p, v, a = sample(spec, t)
    h1, h2 = 1e-6, 1e-4
    v_fd = (sample(spec, t + h1)[0] - sample(spec, t - h1)[0]) / (2 * h1)
    a_fd = (sample(spec, t + h2)[0] - 2 * p + sample(spec, t - h2)[0]) / h2**2
    assert np.abs(v - v_fd).max() < 1e-8  # m/s (peak speed 0.1 m/s; measured 1.1e-10)
    assert np.abs(a - a_fd).max() < 1e-5  # m/s² (peak 0.94 m/s²; measured 6e-7, FD truncation)


@pytest.mark.parametrize("name", TrajectoryName.values())
def test_jerk_matches_finite_differences_of_acceleration(name):
    spec = named_trajectory(name)
    t = _in_motion_times(spec, seed=1)
    h = 1e-6
    j_fd = (sample(spec, t + h)[2] - sample(spec, t - h)[2]) / (2 * h)
    assert np.abs(sample_jerk(spec, t) - j_fd).max() < 1e-6  # m/s³ (peak jerk 14 m/s³; measured 1.3e-8)


@pytest.mark.parametrize("name", TrajectoryName.values())
def test_rest_at_segment_ends_and_cruise_at_speed(name):
    spec = named_trajectory(name)
    w = spec.waypoints_array_m
    starts, ends = spec.segment_start_times_s, spec.segment_start_times_s + spec.segment_durations_s
    for t_end, target in ((starts, w[:-1]), (ends, w[1:])):
        p, v, a = sample(spec, t_end)
        np.testing.assert_allclose(p, target, rtol=0, atol=1e-12)  # m
        assert np.abs(v).max() < 1e-12  # m/s
        assert np.abs(a).max() < 1e-12  # m/s²
        assert np.abs(sample_jerk(spec, t_end)).max() < 1e-9  # m/s³
    for t0, t1 in zip(starts, ends):
        cruise = np.linspace(t0 + spec.blend_s, t1 - spec.blend_s, 50)
        _, v, a = sample(spec, cruise)
        np.testing.assert_allclose(np.linalg.norm(v, axis=1), spec.speed_m_s, rtol=1e-12)
        assert np.abs(a).max() < 1e-12  # m/s²


def test_blend_follows_the_6_1_6_polynomials():
    spec = named_trajectory("T3")
    V, tb = spec.speed_m_s, spec.blend_s
    x = np.linspace(0.0, 1.0, 101)
    speed_ratio = 10 * x**3 - 15 * x**4 + 6 * x**5  # Section 2.6.2
    distance = V * tb * (x**4 * 5 / 2 - 3 * x**5 + x**6)  # its integral: the sixth-order position
    w = spec.waypoints_array_m
    for k, (t0, T) in enumerate(zip(spec.segment_start_times_s, spec.segment_durations_s)):
        unit = (w[k + 1] - w[k]) / np.linalg.norm(w[k + 1] - w[k])
        p, v, _ = sample(spec, t0 + x * tb)  # acceleration blend
        np.testing.assert_allclose(v @ unit / V, speed_ratio, rtol=0, atol=1e-12)
        np.testing.assert_allclose((p - w[k]) @ unit, distance, rtol=0, atol=1e-12)  # m
        p, v, _ = sample(spec, t0 + T - x * tb)  # deceleration blend, mirrored
        np.testing.assert_allclose(v @ unit / V, speed_ratio, rtol=0, atol=1e-12)
        np.testing.assert_allclose((w[k + 1] - p) @ unit, distance, rtol=0, atol=1e-12)  # m


def test_short_segment_scales_speed_so_blends_meet():
    # 10 mm at 100 mm/s would need 20 mm of blends: the speed drops to L/T_b = 50 mm/s.
    spec = TrajectorySpec("short", _mm((0, 0, 450), (10, 0, 450), (10, 0, 500)), start_time_s=0.0, dwell_s=0.0)
    assert spec.segment_speeds_m_s == pytest.approx([0.05, 0.1], rel=1e-12)
    assert spec.segment_durations_s[0] == pytest.approx(2 * spec.blend_s, rel=1e-12)  # s, no cruise
    x = np.linspace(0.0, 1.0, 41)
    _, v, _ = sample(spec, x * spec.blend_s)
    np.testing.assert_allclose(v[:, 0] / 0.05, 10 * x**3 - 15 * x**4 + 6 * x**5, rtol=0, atol=1e-12)
    p, v, a = sample(spec, 2 * spec.blend_s)
    np.testing.assert_allclose(p, [0.010, 0.0, 0.450], rtol=0, atol=1e-12)  # m
    assert np.abs(v).max() < 1e-12 and np.abs(a).max() < 1e-12


def test_dwell_holds_at_waypoint_and_start_time_holds_at_start():
    spec = TrajectorySpec("hold", _mm((0, 0, 400), (0, 0, 450), (50, 0, 450)), dwell_s=0.3, start_time_s=0.1)
    assert spec.segment_start_times_s == pytest.approx([0.1, 0.1 + 0.7 + 0.3], abs=1e-12)  # s
    p, v, _ = sample(spec, np.linspace(0.0, 0.1, 5))
    np.testing.assert_allclose(p, np.tile([0, 0, 0.4], (5, 1)), atol=1e-15)
    p, v, _ = sample(spec, np.linspace(0.8, 1.1, 7))
    np.testing.assert_allclose(p, np.tile([0, 0, 0.45], (7, 1)), atol=1e-15)
    assert np.abs(v).max() == 0.0


# -- joint reference ------------------------------------------------------------------------------
def test_joint_rates_from_jacobian_match_finite_differences_of_ik(kinematics):
    spec = named_trajectory("T1")
    ref = joint_reference(spec, kinematics, dt_s=0.001)
    t = ref.t_s[::37]
    h = 1e-5

    def alpha_at(tt):
        return kinematics.inverse(sample(spec, tt)[0], check=False)

    a_plus, a_0, a_minus = alpha_at(t + h), alpha_at(t), alpha_at(t - h)
    alpha_dot_fd = (a_plus - a_minus) / (2 * h)
    alpha_ddot_fd = (a_plus - 2 * a_0 + a_minus) / h**2
    np.testing.assert_allclose(ref.alpha_rad[::37], a_0, rtol=0, atol=1e-15)
    assert np.abs(ref.alpha_dot_rad_s[::37] - alpha_dot_fd).max() < 1e-8  # rad/s (peak 0.42; measured 1e-9)
    assert np.abs(ref.alpha_ddot_rad_s2[::37] - alpha_ddot_fd).max() < 2e-4  # rad/s² (peak 3.8; measured 2e-5, FD truncation)


def test_joint_reference_grid_and_final_hold(kinematics):
    spec = named_trajectory("T2")
    ref = joint_reference(spec, kinematics, dt_s=0.001, duration_s=spec.duration_s + 1.0)
    assert isinstance(ref, JointReference)
    assert ref.t_s[0] == 0.0 and ref.t_s[-1] == pytest.approx(spec.duration_s + 1.0, abs=1e-9)
    np.testing.assert_allclose(np.diff(ref.t_s), 0.001, rtol=1e-9)
    for arr in (ref.position_m, ref.velocity_m_s, ref.acceleration_m_s2, ref.alpha_rad, ref.alpha_dot_rad_s, ref.alpha_ddot_rad_s2):
        assert arr.shape == (len(ref.t_s), 3) and not arr.flags.writeable
    np.testing.assert_allclose(ref.position_m[0], [0, 0, 0.36], atol=1e-15)  # at rest at the start
    after = ref.t_s > spec.duration_s
    np.testing.assert_allclose(ref.position_m[after], np.tile(spec.waypoints_m[-1], (after.sum(), 1)), atol=1e-15)
    assert np.abs(ref.alpha_dot_rad_s[after]).max() == 0.0 and np.abs(ref.alpha_ddot_rad_s2[after]).max() == 0.0
    assert len(joint_reference(spec, kinematics, dt_s=0.001)) == round(spec.duration_s / 0.001) + 1


# -- named trajectories and files -----------------------------------------------------------------
def test_named_trajectories_read_from_table_1():
    t1 = np.array(named_trajectory("T1").waypoints_m) * 1e3
    t2 = np.array(named_trajectory("T2").waypoints_m) * 1e3
    np.testing.assert_allclose(t1, [(0, 0, 360), (0, 0, 500), (200, 0, 500), (0, 200, 400), (0, -200, 400), (200, 0, 500), (0, 0, 500), (0, 0, 360)], atol=1e-9)
    np.testing.assert_allclose(t2, [(0, 0, 360), (0, 0, 500), (0, 200, 500), (0, 0, 500), (200, 0, 500), (0, 0, 500), (0, 0, 360)], atol=1e-9)


@pytest.mark.parametrize("name", TrajectoryName.values())
def test_named_trajectories_are_inside_the_workspace(name, kinematics):
    validate(named_trajectory(name), kinematics)


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_example_files_load_and_are_inside_the_workspace(path, kinematics):
    spec = load_trajectory(path, kinematics)
    assert spec.duration_s > 0


def test_t3_file_equals_named_t3():
    from_file = resolve_trajectory(TRAJECTORIES / "t3_authors.json")
    t = np.linspace(0, 13, 2001)
    np.testing.assert_array_equal(sample(from_file, t)[0], sample(named_trajectory("T3"), t)[0])


def test_to_dict_round_trips():
    spec = named_trajectory("T1")
    again = trajectory_from_dict(spec.to_dict())
    assert again == spec


def test_resolve_accepts_names_in_any_case_and_paths(tmp_path):
    assert resolve_trajectory("t2").name == "T2"
    path = _write(tmp_path, {"name": "mine", "waypoints_mm": [[0, 0, 400], [0, 0, 450]]})
    spec = resolve_trajectory(str(path))
    assert spec.name == "mine" and spec.speed_m_s == pytest.approx(0.1) and spec.start_time_s == pytest.approx(0.005)


# -- error paths ----------------------------------------------------------------------------------
def test_unknown_name_lists_valid_names():
    with pytest.raises(TrajectoryError, match=r"unknown trajectory 'T9'.*T1, T2, T3"):
        resolve_trajectory("T9")


@pytest.mark.parametrize(
    "content, message",
    [
        ("{not json", "not valid JSON"),
        ([1, 2], "expected a JSON object"),
        ({"name": "x"}, "missing 'waypoints_mm'"),
        ({"waypoints_mm": [[0, 0, 400]]}, "at least 2"),
        ({"waypoints_mm": [[0, 0, 400], [0, 0]]}, r"waypoint 1 must be \[x, y, z\]"),
        ({"waypoints_mm": [[0, 0, 400], [0, "a", 450]]}, "waypoint 1 must be"),
        ({"waypoints_mm": [[0, 0, 400], [0, 0, 450]], "sped_mm_s": 10}, r"unknown key\(s\) \['sped_mm_s'\]"),
        ({"waypoints_mm": [[0, 0, 400], [0, 0, 450]], "speed_mm_s": "fast"}, "'speed_mm_s' must be a number"),
        ({"waypoints_mm": [[0, 0, 400], [0, 0, 450]], "blend_s": -0.1}, "blend_s must be a positive number"),
        ({"waypoints_mm": [[0, 0, 400], [0, 0, 450], [0, 0, 500]], "dwell_s": [0.1, 0.2]}, "2 holds but there are 1"),
    ],
)
def test_malformed_file_is_a_one_line_trajectory_error(tmp_path, content, message):
    path = _write(tmp_path, content)
    with pytest.raises(TrajectoryError, match=message) as info:
        load_trajectory(path)
    assert "\n" not in str(info.value) and str(path) in str(info.value)


def test_missing_file_is_a_trajectory_error(tmp_path):
    with pytest.raises(TrajectoryError, match="cannot read trajectory file"):
        resolve_trajectory(tmp_path / "nope.json")


def test_waypoint_outside_workspace_names_the_waypoint(tmp_path, kinematics):
    path = _write(tmp_path, {"name": "far", "waypoints_mm": [[0, 0, 400], [0, 0, 500], [0, 0, 900], [0, 0, 500]]})
    with pytest.raises(TrajectoryError, match=r"'far': waypoint 2 \(0\.0, 0\.0, 900\.0\) mm is not reachable: .*too far"):
        load_trajectory(path, kinematics)


def test_segment_leaving_workspace_names_segment_and_first_bad_point(kinematics):
    # Both ends are reachable; the straight line between them passes too close to chain 2's shoulder.
    spec = TrajectorySpec("dip", _mm((0, 0, 400), (0, 0, 250), (-300, 0, 250)))
    expected = (r"segment from waypoint 1 \(0\.0, 0\.0, 250\.0\) mm to waypoint 2 \(-300\.0, 0\.0, 250\.0\) mm "
                r"leaves the workspace at \((-[0-9.]+), 0\.0, 250\.0\) mm")
    with pytest.raises(TrajectoryError, match=expected) as info:
        validate(spec, kinematics)
    first_bad_x_mm = float(str(info.value).split("workspace at (")[1].split(",")[0])
    before = np.array([first_bad_x_mm + 1.0, 0.0, 250.0]) * 1e-3  # the check's 1 mm spacing
    kinematics.inverse(before, check=True)  # the point 1 mm earlier on the segment is fine
    with pytest.raises(TrajectoryError, match="leaves the workspace"):
        joint_reference(spec, kinematics)  # nothing is simulated from an invalid trajectory
    # docs/trajectories.md quotes this error (wrapped) for the same segment from (0, 0, 360) mm.
    with pytest.raises(TrajectoryError) as quoted:
        validate(TrajectorySpec("dip", _mm((0, 0, 360), (0, 0, 250), (-300, 0, 250))), kinematics)
    docs = " ".join((Path(__file__).resolve().parents[1] / "docs" / "trajectories.md").read_text().split())
    assert f"trajectory 'dip': {quoted.value}" in docs or str(quoted.value) in docs, str(quoted.value)


def test_zero_length_segment_names_the_waypoint():
    with pytest.raises(TrajectoryError, match=r"waypoint 2 \(0\.0, 0\.0, 450\.0\) mm repeats waypoint 1: zero-length segment"):
        trajectory_from_dict({"name": "dup", "waypoints_mm": [[0, 0, 400], [0, 0, 450], [0, 0, 450], [0, 0, 500]]})


# -- cheap limits first, the user's key and unit ---------------------------------------------------------
def test_a_million_waypoints_are_refused_before_any_per_waypoint_work(tmp_path, kinematics):
    import time

    path = tmp_path / "million.json"
    path.write_text(json.dumps({"name": "million", "waypoints_mm": [[0, 0, 360 + i % 100] for i in range(10**6)]}))
    started = time.perf_counter()
    with pytest.raises(TrajectoryError, match="lists 1000000 waypoints; deltasim takes at most 10000"):
        load_trajectory(path, kinematics)
    # before: 294 s and 880 MB to say "at most 3600 s"; now the count is checked after parsing (about 1 s)
    assert time.perf_counter() - started < 30


def test_the_duration_and_the_path_length_are_checked_before_the_workspace(kinematics, monkeypatch):
    import deltasim.trajectory as trajectory

    monkeypatch.setattr(trajectory, "validate", lambda *a, **k: pytest.fail("the workspace check ran"))
    back_and_forth = [[0, 0, 400], [0, 0, 500]] * 2000  # 4000 waypoints, 400 m of path, about an hour and a half
    with pytest.raises(TrajectoryError, match=r"lasts [0-9.e+]+ s; deltasim simulates at most 3600 s"):
        trajectory_from_dict({"name": "long", "waypoints_mm": back_and_forth, "dwell_s": 0.5})
    with pytest.raises(TrajectoryError, match=r"the path is 105\d(\.\d+)? m long; deltasim takes paths of at most 1000 m"):
        trajectory_from_dict({"name": "far", "waypoints_mm": [[0, 0, 360], [0, 0, 800]] * 1200, "speed_mm_s": 1e4, "blend_s": 0.01})


@pytest.mark.parametrize("key, value, message", [
    ("speed_mm_s", -250, "speed_mm_s must be a positive number, got -250"),
    ("speed_mm_s", 0, "speed_mm_s must be a positive number, got 0"),
    ("blend_s", 0, "blend_s must be a positive number, got 0"),
    ("start_time_s", -1, "start_time_s must be a number >= 0, got -1"),
])
def test_a_bad_value_is_named_with_the_file_s_key_and_unit(key, value, message):
    with pytest.raises(TrajectoryError, match=message) as info:
        trajectory_from_dict({"name": "x", "waypoints_mm": [[0, 0, 400], [0, 0, 450]], key: value})
    assert "speed_m_s" not in str(info.value)


def test_the_stretched_arm_waypoint_is_refused(kinematics):
    with pytest.raises(TrajectoryError, match=r"waypoint 1 \(0\.0, 0\.0, 809\.3\) mm is not reachable: .*too close to a singularity: "
                                              r"chain \d's arm is nearly stretched out or folded"):
        validate(trajectory_from_dict({"name": "stretched", "waypoints_mm": [[0, 0, 400], [0, 0, 809.336]]}), kinematics)
