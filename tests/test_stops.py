"""Never silent at a mechanical stop: the trajectory check refuses a path that reaches one, and a run that
rides one says so (a warning line, the metrics file, exit status 4).

Truths: the rods' angle from the closed-chain configuration's ball-joint quaternions (MuJoCo's own joint
coordinates), and poses of the authors' delta whose angles are computed independently below.
"""

import json
import math

import numpy as np
import pytest

from deltasim.cli import ExitCode, main
from deltasim.errors import TrajectoryError
from deltasim.geometry import PAPER_GEOMETRY
from deltasim.kinematics import DeltaKinematics, closed_chain_qpos
from deltasim.motion import check_motion, first_stop
from deltasim.names import TrajectoryName
from deltasim.sampled import sampled_from_columns
from deltasim.trajectory import named_trajectory, trajectory_from_dict

KIN = DeltaKinematics(PAPER_GEOMETRY)
UP_TO_CONE = {"name": "up_to_cone", "waypoints_mm": [[0, 0, 360], [0, 0, 300], [0, 0, 360]], "speed_mm_s": 100, "blend_s": 0.2}
"""At z = 300 mm on the axis the rods lean 64.7° from their arms (cone 60°); the shoulders stay at -17°."""
OUT_TO_SHOULDER = {"name": "out_to_shoulder", "waypoints_mm": [[0, 0, 400], [300, 0, 360], [0, 0, 400]], "speed_mm_s": 200, "blend_s": 0.2}
"""Shoulder 1 rises to -48.6° (its stop: -45°) while the rods stay within 55°."""


def test_rod_angles_are_the_ball_joints_angles():
    """The vectorised rod angle equals the rotation angle of the rod ball joints' quaternions in MuJoCo's qpos
    (the smallest rotation from the arm's z axis onto the rod: no spin) and the robot's per-pose helper."""
    rng = np.random.default_rng(1)
    points = np.column_stack([rng.uniform(-0.2, 0.2, 50), rng.uniform(-0.2, 0.2, 50), rng.uniform(0.3, 0.65, 50)])
    points = points[KIN.regular(points)]
    angles = np.degrees(KIN.rod_angles_rad(points))
    for p, row in zip(points, angles):
        qpos = closed_chain_qpos(PAPER_GEOMETRY, p)
        quaternions = [qpos[1 + 9 * i: 5 + 9 * i] for i in range(3)]  # shoulder, rod a (4), rod b (4) per chain
        assert np.allclose([math.degrees(2 * math.acos(min(1.0, abs(q[0])))) for q in quaternions], row, atol=1e-6)


def test_the_papers_trajectories_reach_no_stop():
    for name in TrajectoryName:
        check_motion(named_trajectory(name), KIN)  # raises if a pose of the path is beyond a stop


def test_a_planned_path_reaching_the_cone_is_refused():
    with pytest.raises(TrajectoryError) as info:
        check_motion(trajectory_from_dict(UP_TO_CONE), KIN)
    text = str(info.value)
    assert "waypoint 0 (0.0, 0.0, 360.0) mm to waypoint 1 (0.0, 0.0, 300.0) mm" in text and "(0.0, 0.0, 318.0) mm" in text
    assert "60.02 deg" in text and "ball_cone_deg" in text and "--allow-stops" in text
    check_motion(trajectory_from_dict(UP_TO_CONE), KIN, allow_stops=True)


def test_a_planned_path_reaching_a_shoulder_stop_is_refused():
    with pytest.raises(TrajectoryError, match=r"shoulder 1 at -45\.\d\d deg, beyond its stop at -45 deg \(shoulder_range_deg\)"):
        check_motion(trajectory_from_dict(OUT_TO_SHOULDER), KIN)


def test_a_sampled_motion_riding_the_cone_is_named_with_its_times():
    t = np.linspace(0.0, 2.0, 41)
    z = 0.36 - 0.06 * np.sin(np.pi * t / 2.0) ** 2  # to 300 mm and back
    motion = sampled_from_columns(["t_s", "x_m", "y_m", "z_m"], np.column_stack([t, 0 * t, 0 * t, z]), "rise")
    with pytest.raises(TrajectoryError) as info:
        check_motion(motion, KIN)
    text = str(info.value)
    # the cone is reached where z = 318 mm: sin²(πt/2) = 0.7, t = 2 asin(√0.7)/π
    t_in = 2 * math.asin(math.sqrt(0.7)) / math.pi
    first = float(text.split("at t = ")[1].split(" s")[0])
    until = float(text.split("until t = ")[1].split(" s")[0])
    assert abs(first - t_in) < 2e-3 and abs(until - (2 - t_in)) < 2e-3
    top = float(np.degrees(KIN.rod_angles_rad(np.array([0, 0, 0.30])))[0]) - 60.0  # at the top, t = 1 s
    assert f"deepest {top:.2f} deg beyond at t = 1.0000 s" in text


def test_first_stop_reports_the_stretch_and_its_depth():
    p = np.array([[0, 0, 0.36], [0, 0, 0.31], [0, 0, 0.30], [0, 0, 0.31], [0, 0, 0.36], [0, 0, 0.30]])
    hit = first_stop(KIN, p)
    assert hit is not None and (hit.index, hit.last, hit.deepest) == (1, 3, 2) and hit.stop == "rods1"
    assert hit.deepest_deg == pytest.approx(float(np.degrees(KIN.rod_angles_rad(p[2]))[0]) - 60.0)
    assert first_stop(KIN, p[[0, 4]]) is None


def test_a_run_riding_a_stop_warns_records_and_exits_4(tmp_path, capsys):
    path = tmp_path / "up_to_cone.json"
    path.write_text(json.dumps(UP_TO_CONE))
    assert main(["run", "--traj", str(path), "--out", str(tmp_path), "--quiet"]) == ExitCode.INPUT
    assert "--allow-stops" in capsys.readouterr().err
    assert main(["run", "--traj", str(path), "--out", str(tmp_path), "--quiet", "--allow-stops"]) == ExitCode.AT_STOP == 4
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0, err
    assert "warning: up_to_cone_fopid rode a mechanical stop: ball cone of rod1a_ball" in err and "deg beyond" in err and "exit status 4" in err
    stops = json.loads((tmp_path / "up_to_cone_fopid.metrics.json").read_text())["mechanical_stops"]
    assert set(stops) == {f"rod{i}{s}_ball" for i in (1, 2, 3) for s in "ab"}
    for record in stops.values():
        assert record["stop"] == "ball cone" and 0.4 < record["first_s"] < record["deepest_s"] < record["last_s"] < 1.2
        assert 3.0 < record["deepest_deg"] < 5.0  # the planned path goes 4.7° beyond the cone; MuJoCo's stop is soft
    # a batch says it for each run that rode one, and exits 4 when none failed
    assert main(["batch", "--traj", str(path), "--ctrl", "fopid", "--condition", "nominal", "--allow-stops", "--jobs", "1",
                 "--out", str(tmp_path / "batch"), "--no-report", "--quiet"]) == ExitCode.AT_STOP
    assert "warning: up_to_cone_fopid rode a mechanical stop" in capsys.readouterr().err
