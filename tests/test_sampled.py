"""Sampled trajectories: time series in CSV, JSON or NPZ, interpolated and sampled at the loop's rate.

Truths: the planner's closed form (a T1 resampled and fed back is T1), the kinematics' own
forward/inverse consistency, SciPy's `BPoly.from_derivatives` (the quintic Hermite), and a run of
the same motion given twice in different units.
"""

import hashlib
import json

import numpy as np
import pytest

from deltasim.cli import ExitCode, main
from deltasim.errors import TrajectoryError
from deltasim.geometry import PAPER_GEOMETRY
from deltasim.kinematics import DeltaKinematics
from deltasim.motion import resolve_motion
from deltasim.sampled import SampledTrajectory, _quintic_hermite, load_sampled_trajectory, sampled_from_columns
from deltasim.simulate import RunConfig, simulate
from deltasim.tables import read_table
from deltasim.trajectory import joint_reference, named_trajectory, sample, trajectory_from_dict

KIN = DeltaKinematics(PAPER_GEOMETRY)
SHORT = trajectory_from_dict({"name": "short", "waypoints_mm": [[0, 0, 360], [0, 0, 440], [80, -40, 440]], "speed_mm_s": 200,
                              "blend_s": 0.15, "dwell_s": 0.0, "start_time_s": 0.0})


def _write_csv(path, columns, rows, comments=()):
    lines = [f"# {c}" for c in comments] + [",".join(columns)] + [",".join(f"{v:.15g}" for v in row) for row in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def _grid(duration_s, period_s):
    """Every `period_s` from 0, and the end."""
    t = np.arange(0.0, duration_s - 1e-9, period_s)
    return np.append(t, duration_s)


def _platform_csv(path, spec, period_s, unit="mm"):
    t = _grid(spec.duration_s, period_s)
    p = sample(spec, t)[0] * (1e3 if unit == "mm" else 1.0)
    return _write_csv(path, ["t_s", f"x_{unit}", f"y_{unit}", f"z_{unit}"], np.column_stack([t, p]))


@pytest.mark.slow(5)
def test_t1_resampled_at_2_ms_gives_t1s_run(tmp_path):
    """The planner's output every 2 ms, fed back as a file, runs as T1 does: joint angles within 1e-6 rad."""
    path = _platform_csv(tmp_path / "t1_2ms.csv", named_trajectory("T1"), 0.002)
    sampled = resolve_motion(path, KIN)
    planned = simulate(RunConfig(named_trajectory("T1")))
    replayed = simulate(RunConfig(sampled))
    assert len(replayed.series) == len(planned.series)
    assert np.max(np.abs(replayed.series.alpha_rad - planned.series.alpha_rad)) < 1e-6  # measured 2.1e-8 rad
    assert np.max(np.abs(replayed.series.torque_nm - planned.series.torque_nm)) < 5e-3  # N·m; measured 5.6e-4


def test_the_reference_of_a_resampled_plan_is_the_plans():
    """Cubic spline through 10 ms samples of SHORT (coarse for its 0.15 s blends, and not-a-knot where it starts
    from rest as t⁵): the loop's reference within the spline's error."""
    t = _grid(SHORT.duration_s, 0.01)
    p = sample(SHORT, t)[0]
    motion = sampled_from_columns(["t_s", "x_m", "y_m", "z_m"], np.column_stack([t, p]), "short10")
    got, want = joint_reference(motion, KIN), joint_reference(SHORT, KIN)
    assert len(got) == len(want)
    assert np.max(np.abs(got.alpha_rad - want.alpha_rad)) < 5e-6  # rad; measured 2.4e-6
    assert np.max(np.abs(got.alpha_dot_rad_s - want.alpha_dot_rad_s)) < 3e-3  # rad/s; measured 1.6e-3
    assert np.max(np.abs(got.position_m - want.position_m)) < 1.5e-6  # m; measured 6.1e-7


def test_units_in_the_column_names(tmp_path):
    """The same motion in mm and s, in m and ms, and as joint angles in degrees gives one reference."""
    t = _grid(SHORT.duration_s, 0.005)
    p = sample(SHORT, t)[0]
    alpha = KIN.inverse(p)
    mm = _write_csv(tmp_path / "mm.csv", ["t_s", "x_mm", "y_mm", "z_mm"], np.column_stack([t, p * 1e3]))
    m = _write_csv(tmp_path / "m.csv", ["t_ms", "x_m", "y_m", "z_m"], np.column_stack([t * 1e3, p]))
    deg = _write_csv(tmp_path / "deg.csv", ["t_s", "alpha1_deg", "alpha2_deg", "alpha3_deg"], np.column_stack([t, np.degrees(alpha)]))
    refs = [joint_reference(resolve_motion(f, KIN), KIN) for f in (mm, m, deg)]
    for r in refs[1:2]:
        assert np.max(np.abs(r.alpha_rad - refs[0].alpha_rad)) < 1e-12
    # a joint-space spline is another spline: equal within both splines' error
    assert np.max(np.abs(refs[2].alpha_rad - refs[0].alpha_rad)) < 1e-7
    assert np.max(np.abs(refs[2].position_m - refs[0].position_m)) < 1e-7
    assert refs[2].name.startswith("deg-") and refs[0].name.startswith("mm-")


def test_joint_file_platform_quantities_come_from_the_kinematics():
    """α̇ = J ṗ inverted: a joint-space file's platform velocity and acceleration are the plan's."""
    t = _grid(SHORT.duration_s, 0.001)
    p, v, a = sample(SHORT, t)
    alpha = KIN.inverse(p)
    alpha_dot = KIN.joint_velocity(p, alpha, v)
    alpha_ddot = KIN.joint_acceleration(p, alpha, v, alpha_dot, a)
    motion = SampledTrajectory("given", "joint", t, alpha, alpha_dot, alpha_ddot)
    ref = joint_reference(motion, KIN)
    assert np.max(np.abs(ref.velocity_m_s - v)) < 1e-12 and np.max(np.abs(ref.acceleration_m_s2 - a)) < 1e-9


def test_quintic_hermite_is_scipys():
    """Given positions, velocities and accelerations: the same polynomials as SciPy's BPoly.from_derivatives."""
    from scipy.interpolate import BPoly

    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.01, 0.1, 12))
    y, dy, ddy = rng.normal(size=(3, 12, 3))
    ours = _quintic_hermite(t, y, dy, ddy)
    x = np.linspace(t[0], t[-1], 500)
    for axis in range(3):
        theirs = BPoly.from_derivatives(t, np.stack([y[:, axis], dy[:, axis], ddy[:, axis]], axis=1))
        for nu in (0, 1, 2):
            assert np.allclose(ours(x, nu)[:, axis], theirs(x, nu), rtol=1e-9, atol=1e-9)


def test_uneven_samples_and_the_three_interpolations():
    rng = np.random.default_rng(7)
    t = np.concatenate([[0.0], np.sort(rng.uniform(0.0, SHORT.duration_s, 120)), [SHORT.duration_s]])
    p = sample(SHORT, t)[0]
    want = joint_reference(SHORT, KIN)
    errors = {}
    for kind in ("cubic", "akima", "linear"):
        motion = sampled_from_columns(["t_s", "x_m", "y_m", "z_m"], np.column_stack([t, p]), "uneven", interpolation=kind)
        got = joint_reference(motion, KIN)
        errors[kind] = float(np.max(np.abs(got.alpha_rad - want.alpha_rad)))
        q = motion.sample(t[1:-1])[0]
        assert np.allclose(q, p[1:-1], atol=1e-15)  # every interpolation passes through the samples
        if kind == "linear":
            inner = 0.5 * (t[1:-2] + t[2:-1])
            assert np.all(motion.sample(inner)[2] == 0.0)  # straight lines: no acceleration between samples
    # rad, 122 samples at random times over 1.15 s; measured 4.4e-5, 1.9e-4, 1.5e-3
    assert errors["cubic"] < 1e-4 and errors["akima"] < 4e-4 and errors["linear"] < 3e-3
    assert errors["cubic"] < errors["akima"] < errors["linear"]


def test_holds_before_the_first_and_after_the_last_sample():
    t = np.array([0.2, 0.3, 0.4, 0.5])
    p = np.array([[0, 0, 0.36], [0, 0, 0.37], [0, 0, 0.38], [0, 0, 0.39]])
    motion = sampled_from_columns(["t_s", "x_m", "y_m", "z_m"], np.column_stack([t, p]), "late")
    q, qd, qdd = motion.sample([0.0, 0.1, 0.7])
    assert np.allclose(q, [p[0], p[0], p[-1]]) and not np.any(qd) and not np.any(qdd)
    assert len(joint_reference(motion, KIN)) == 501  # t = 0 to the last sample, every ms


@pytest.mark.parametrize("form", ["json", "npz"])
def test_json_and_npz_files(tmp_path, form):
    t = _grid(SHORT.duration_s, 0.01)
    p = sample(SHORT, t)[0] * 1e3
    if form == "json":
        path = tmp_path / "motion.json"
        path.write_text(json.dumps({"name": "cam_path", "interpolation": "akima", "columns": ["t_s", "x_mm", "y_mm", "z_mm"],
                                    "samples": np.column_stack([t, p]).tolist()}))
    else:
        path = tmp_path / "motion.npz"
        np.savez(path, t_s=t, x_mm=p[:, 0], y_mm=p[:, 1], z_mm=p[:, 2], name=np.array("cam_path"), interpolation=np.array("akima"))
    motion = resolve_motion(path, KIN)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    assert motion.name == f"cam_path-{digest[:8]}" and motion.interpolation == "akima"
    assert motion.to_dict()["sha256"] == digest and motion.to_dict()["file"] == path.name


def test_csv_directives_and_whitespace_columns(tmp_path):
    t = _grid(SHORT.duration_s, 0.01)
    p = sample(SHORT, t)[0] * 1e3
    path = tmp_path / "export.tab"
    rows = "\n".join("  ".join(f"{v:.12g}" for v in row) for row in np.column_stack([t, p]))
    path.write_text(f"! exported by a CAM system\n# name = pick\n# interpolation = linear\n t_s   x_mm   y_mm   z_mm\n{rows}\n")
    motion = load_sampled_trajectory(path)
    assert motion.name.startswith("pick-") and motion.interpolation == "linear" and len(motion.time_s) == len(t)


@pytest.mark.parametrize(("columns", "rows", "message"), [
    (["t_s", "x_mm", "y_mm", "q_mm"], [[0, 0, 0, 360], [1, 0, 0, 370], [2, 0, 0, 380]], "unknown column 'q_mm'"),
    (["t_s", "x_mm", "y_mm"], [[0, 0, 0], [1, 0, 0], [2, 0, 0]], "axis z missing"),
    (["x_mm", "y_mm", "z_mm"], [[0, 0, 360], [0, 0, 370], [0, 0, 380]], "no time column"),
    (["t_s", "x_mm", "y_mm", "z_mm", "alpha1_rad", "alpha2_rad", "alpha3_rad"], [[0, 0, 0, 360, 0, 0, 0]] * 3, "not both"),
    (["t_s", "x_mm", "y_mm", "z_mm"], [[0, 0, 0, 360], [0.2, 0, 0, 370], [0.1, 0, 0, 380]], r"sample 2 \(t = 0.1 s\) does not come after"),
    (["t_s", "x_mm", "y_mm", "z_mm"], [[-1, 0, 0, 360], [0.2, 0, 0, 370], [0.3, 0, 0, 380]], "times start at 0"),
    (["t_s", "x_mm", "y_mm", "z_mm"], [[0, 0, 0, 360], [0.2, 0, 0, 370]], "needs at least 3"),
    (["t_s", "x_mm", "y_mm", "z_mm", "ax_mm_s2", "ay_mm_s2", "az_mm_s2"], [[0, 0, 0, 360, 0, 0, 0]] * 3, "need the velocity columns"),
    (["t_s", "x_mm", "x_m", "z_mm"], [[0, 0, 0, 360]] * 3, "repeats"),
])
def test_bad_columns_are_one_line(tmp_path, columns, rows, message):
    path = _write_csv(tmp_path / "bad.csv", columns, rows)
    with pytest.raises(TrajectoryError, match=message) as info:
        resolve_motion(path, KIN)
    assert "\n" not in str(info.value) and "bad.csv" in str(info.value)


def test_bad_rows_name_their_line(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("# a comment\nt_s,x_mm,y_mm,z_mm\n0,0,0,360\n0.1,0,zero,361\n")
    with pytest.raises(TrajectoryError, match=r"line 4, column 3: 'zero' is not a number"):
        resolve_motion(path)
    path.write_text("t_s,x_mm,y_mm,z_mm\n0,0,0,360\n0.1,0,361\n")
    with pytest.raises(TrajectoryError, match="line 3 has 3 fields, the header 4"):
        resolve_motion(path)
    path.write_text("0,0,0,360\n0.1,0,0,361\n")
    with pytest.raises(TrajectoryError, match="numbers, not a header"):
        resolve_motion(path)


def test_cheap_limits_come_first(tmp_path):
    path = _write_csv(tmp_path / "long.csv", ["t_s", "x_mm", "y_mm", "z_mm"], [[k * 0.01, 0, 0, 360] for k in range(50)])
    with pytest.raises(TrajectoryError, match="larger than the 100 bytes"):
        read_table(path, "trajectory file", TrajectoryError, max_bytes=100)
    with pytest.raises(TrajectoryError, match="more than 20 rows"):
        read_table(path, "trajectory file", TrajectoryError, max_rows=20)


def test_json_that_is_neither_kind_says_so(tmp_path):
    path = tmp_path / "what.json"
    path.write_text(json.dumps({"name": "x", "points": [[0, 0, 360]]}))
    with pytest.raises(TrajectoryError, match=r"neither a waypoint file .* nor a sampled trajectory"):
        resolve_motion(path)


def test_a_reserved_name_is_refused(tmp_path):
    path = _write_csv(tmp_path / "T1.csv", ["t_s", "x_mm", "y_mm", "z_mm"], [[0, 0, 0, 360], [0.1, 0, 0, 361], [0.2, 0, 0, 362]])
    with pytest.raises(TrajectoryError, match="reserved"):
        resolve_motion(path)


def test_the_first_bad_sample_is_named_with_its_time(tmp_path):
    """Out of reach at t = 0.3 s (the spline between samples is checked at the loop's rate, not only the samples)."""
    t = np.linspace(0.0, 0.6, 7)
    z = np.array([360, 500, 700, 900, 700, 500, 360.0])  # 900 mm is beyond the arms' reach
    path = _write_csv(tmp_path / "reach.csv", ["t_s", "x_mm", "y_mm", "z_mm"], np.column_stack([t, 0 * t, 0 * t, z]))
    with pytest.raises(TrajectoryError) as info:
        resolve_motion(path, KIN)
    text = str(info.value)
    assert "at t = 0.2" in text and "(0.0, 0.0, 8" in text, text  # the first loop sample beyond reach, before the 0.3 s sample
    t_reach = float(text.split("at t = ")[1].split(" s")[0])
    assert 0.2 < t_reach < 0.3


def test_cli_run_of_a_sampled_file_records_name_and_hash(tmp_path, capsys):
    path = _platform_csv(tmp_path / "cam.csv", SHORT, 0.005)
    assert main(["run", "--traj", str(path), "--out", str(tmp_path), "--quiet"]) == 0
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    stem = f"cam-{digest[:8]}_fopid"
    from deltasim.logs import read_metadata

    metadata = read_metadata(tmp_path / f"{stem}.mcap")
    assert metadata["trajectory"]["sha256"] == digest and metadata["trajectory"]["kind"] == "sampled"
    assert json.loads((tmp_path / f"{stem}.metrics.json").read_text())["settings"]["trajectory"]["sha256"] == digest
    assert main(["run", "--traj", str(tmp_path / "missing.csv"), "--out", str(tmp_path)]) == ExitCode.INPUT
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "missing.csv" in err


def test_batch_campaign_and_env_take_sampled_files(tmp_path):
    from deltasim.campaign.spec import parse_spec
    from deltasim.envs.tracking import DeltaTrackingEnv

    path = _platform_csv(tmp_path / "cam.csv", SHORT, 0.005)
    spec = parse_spec({"campaign": {"samples": 2, "trajectories": ["cam.csv"]}}, base_dir=tmp_path)
    assert spec.trajectories[0].name.startswith("cam-") and spec.to_dict()["trajectories"][0]["kind"] == "sampled"
    env = DeltaTrackingEnv(trajectory=str(path))
    observation, _ = env.reset(seed=0)
    assert observation.shape == env.observation_space.shape
    env.close()
