"""Links as a model has them, and one set of rules for every description.

Truths: the parallel-axis theorem written out here, the lumped θ of point masses in closed form,
MuJoCo's own compiled model and static balance, and a brute-force search of the axis.
"""

import copy
import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from deltasim.cli import main
from deltasim.errors import GeometryError
from deltasim.kinematics import DeltaKinematics
from deltasim.plant import DeltaPlant
from deltasim.robot import description_from_document, load_description, robot_folder
from deltasim.robot.workspace import can_be_home
from deltasim.runconfig import RunConfig
from deltasim.simulate import simulate
from deltasim.trajectory import named_trajectory

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
GEOMETRY = {"base_radius_m": 0.2, "platform_radius_m": 0.045, "arm_length_m": 0.262, "forearm_length_m": 0.48,
            "parallelogram_width_m": 0.05, "motor_inertia_kgm2": 0.0}


def _document(geometry=None, links=None):
    doc = {"format": "deltasim-robot-description/1", "name": "links_test", "geometry": {**GEOMETRY, **(geometry or {})}}
    if links is not None:
        doc["links"] = links
    return doc


def _build(tmp_path, document, name="robot"):
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(document))
    assert main(["model", "--geometry", str(path), "--out", str(tmp_path / name)]) == 0
    return tmp_path / name


def test_stated_link_properties_and_point_masses_are_the_bodies_inertials(tmp_path):
    """An arm with a stated COM and inertia and two point masses: MuJoCo's compiled arm body is their rigid sum."""
    own = {"mass_kg": 0.2, "com_m": [0.1, 0.0, 0.005], "inertia_kgm2": [2e-5, 4e-4, 4.1e-4, 0.0, 1e-6, 0.0]}
    points = [{"mass_kg": 0.05, "position_m": [0.2, 0.01, 0.0]}, {"mass_kg": 0.1, "at": "elbow"}]
    folder = _build(tmp_path, _document({"rod_mass_kg": 0.02, "platform_mass_kg": 0.5}, {"arm": {**own, "point_masses": points}}))
    plant = DeltaPlant(robot_folder(folder).geometry, model_dir=folder)
    arm = plant.link_mass_properties()["arm"]
    # the sum by hand: masses, centre of mass, inertia about it (parallel axes)
    masses = [0.2, 0.05, 0.1]
    centres = [np.array(own["com_m"]), np.array([0.2, 0.01, 0.0]), np.array([0.262, 0.0, 0.0])]
    total = sum(masses)
    com = sum(m * c for m, c in zip(masses, centres)) / total
    ixx, iyy, izz, ixy, ixz, iyz = own["inertia_kgm2"]
    inertia = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    for m, c in zip(masses, centres):
        d = c - com
        inertia = inertia + m * (d @ d * np.eye(3) - np.outer(d, d))
    assert arm.mass_kg == pytest.approx(total, rel=1e-8)
    assert np.allclose(arm.com_m, com, atol=1e-9)
    got = np.array(arm.inertia_kgm2)
    assert np.allclose(got, [inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]], rtol=1e-6, atol=1e-12)
    assert robot_folder(folder).geometry.arm_mass_kg == pytest.approx(total)


def test_point_masses_give_the_closed_form_lumped_parameters_and_gravity(tmp_path):
    """A point-mass delta with massless rods, no motor inertia and ADAMS' gravity: θ1 = m_a (L_a/2)² + m_e L_a²,
    θ5 = (m_a L_a/2 + m_e L_a) g, M = six corners; MuJoCo's gravity and its static balance at home are the closed form's."""
    description = json.loads((EXAMPLES / "adams" / "delta_description.json").read_text())
    folder = _build(tmp_path, description, "adams")
    identity = json.loads((folder / "robot.json").read_text())
    la, g = 0.262, 9.80665
    lumped = identity["lumped_parameters"]
    assert lumped["arm_inertia_kgm2"] == pytest.approx(0.3 * 0.131**2 + 0.15 * la**2, rel=1e-6)
    assert lumped["arm_gravity_moment_nm"] == pytest.approx((0.3 * 0.131 + 0.15 * la) * g, rel=1e-6)
    assert lumped["platform_effective_mass_kg"] == pytest.approx(6 * 0.08, rel=1e-6)
    plant = DeltaPlant(robot_folder(folder).geometry, model_dir=folder)
    assert plant.model.opt.gravity[2] == -g and np.all(plant.model.dof_armature[plant.shoulder_dofs] == 0)
    # static balance at home, by virtual work on the lumped masses: τ_i = k g cos α_i + m_p g (platform share of chain i)
    home = np.array(robot_folder(folder).geometry.home_position_m)
    kin = DeltaKinematics(robot_folder(folder).geometry)
    alpha = kin.inverse(home)
    jacobian = kin.jacobian(home, alpha)
    platform = np.linalg.solve(jacobian.T, np.array([0, 0, -6 * 0.08 * g]))  # lifting torques holding the platform's weight
    expected = (0.3 * 0.131 + 0.15 * la) * g * np.cos(alpha) - platform
    assert np.allclose(plant.holding_torque_nm(home), expected, rtol=1e-6)
    readme = (folder / "README.md").read_text()
    assert "9.80665 m/s²" in readme and "point mass on the arm: 0.15 kg at elbow" in readme and "MuJoCo gets uniform rods of 0.00048 kg" in readme


@pytest.mark.slow(6)
def test_a_massless_rod_robot_runs_with_its_loops_closed(tmp_path):
    """The closed loop on the point-mass delta with massless rods (given 1e-3 of the platform's mass): the loops stay closed."""
    folder = _build(tmp_path, json.loads((EXAMPLES / "adams" / "delta_description.json").read_text()), "adams")
    result = simulate(RunConfig.on_robot(folder, trajectory=named_trajectory("T2"), parameters_source="robot"))
    assert result.complete and not result.stop_details
    assert np.max(result.series.loop_closure_error_mm) < 5e-3  # mm; measured 1.1e-3 (the authors' robot: 4e-4)
    assert result.indexes["rmse_joint"]["alpha1"] < 0.05  # deg: its own physical model in the CTC law tracks it


@pytest.mark.parametrize(("links", "message"), [
    ({"forearm": {}}, r"unknown link\(s\) \['forearm'\]"),
    ({"arm": {"mass": 1}}, r"links.arm: unknown key\(s\) \['mass'\]"),
    ({"arm": {"mass_kg": -1}}, r"links.arm.mass_kg must be a number >= 0"),
    ({"arm": {"com_m": [0, 0, 0]}}, r"give mass_kg too"),
    ({"arm": {"mass_kg": 1, "inertia_kgm2": [1, 1, 1, 5, 0, 0]}}, r"not an inertia tensor"),
    ({"rod": {"point_masses": [{"mass_kg": 0.1, "at": "elbow"}]}}, r"at must be one of \['elbow_end', 'platform_end'\] on the rod"),
    ({"platform": {"point_masses": [{"mass_kg": 0.1}]}}, r"point_masses\[0\] must be"),
    ({"arm": {"mass_kg": 0.0}, "platform": {"mass_kg": 0.5}, "rod": {"mass_kg": 0.0}}, r"arm_mass_kg must be a positive"),
])
def test_bad_links_are_one_line(links, message):
    geometry = {"arm_mass_kg": 0.3, "rod_mass_kg": 0.01, "platform_mass_kg": 0.5}
    for kind in links:
        geometry.pop(f"{kind}_mass_kg", None)
    with pytest.raises(GeometryError, match=message) as info:
        description_from_document(_document(geometry, links), ".")
    assert "\n" not in str(info.value)


def test_a_mass_stated_twice_is_refused():
    with pytest.raises(GeometryError, match="both state the arm's own mass"):
        description_from_document(_document({"arm_mass_kg": 0.3, "rod_mass_kg": 0.01, "platform_mass_kg": 0.5}, {"arm": {"mass_kg": 0.3}}), ".")


# -- one set of rules -----------------------------------------------------------------------------
def test_a_derived_home_passes_the_robots_own_checks():
    """A 25° cone leaves the best-conditioned point of the axis (rods at 29.5°) out: the derived home is the
    best-conditioned point that passes every check (found here by brute force on a 0.1 mm grid), and it is accepted."""
    doc = _document({"arm_mass_kg": 0.3, "rod_mass_kg": 0.01, "platform_mass_kg": 0.5, "ball_cone_deg": 25.0})
    home = np.array(description_from_document(doc, ".").geometry.home_position_m)
    geometry = description_from_document(doc, ".").geometry
    kin = DeltaKinematics(geometry)
    z = np.arange(0.001, 0.742, 0.0001)
    axis = np.column_stack([0 * z, 0 * z, z])
    ok = can_be_home(kin, axis)
    cond = np.where(ok, 0.0, np.inf)
    cond[ok] = kin.condition_number(axis[ok])
    assert home[2] == pytest.approx(z[np.argmin(cond)], abs=1.5e-3)  # to the millimetre
    assert np.max(np.degrees(kin.rod_angles_rad(home))) <= 25.0
    free = description_from_document(_document({"arm_mass_kg": 0.3, "rod_mass_kg": 0.01, "platform_mass_kg": 0.5}), ".")
    assert free.geometry.home_position_m[2] < home[2] and np.degrees(kin.rod_angles_rad(np.array(free.geometry.home_position_m)))[0] > 25.0


def test_no_home_on_the_axis_is_refused_saying_why_and_what_would_pass():
    doc = _document({"arm_mass_kg": 0.3, "rod_mass_kg": 0.01, "platform_mass_kg": 0.5, "ball_cone_deg": 15.0, "shoulder_range_deg": [-45.0, 30.0]})
    with pytest.raises(GeometryError) as info:
        description_from_document(doc, ".")
    text = str(info.value)
    assert "no point of the axis can be the home" in text and "the shoulders' -45 to 30 deg, the rods' 15 deg cone), by 3.1 deg at least" in text
    assert "widen the stops" in text and "\n" not in text
    # one stop wider and the axis has a home again, which the robot's checks pass
    doc["geometry"]["ball_cone_deg"] = 25.0
    home = np.array(description_from_document(doc, ".").geometry.home_position_m)
    assert can_be_home(DeltaKinematics(description_from_document(doc, ".").geometry), home)


def test_dimensions_and_cad_take_the_chains_in_any_order(tmp_path):
    """Chains numbered clockwise (0, 240, 120 deg): a dimensions description and the CAD example with its platform's
    pairs listed chain by chain give the same robot as the counter-clockwise numbering (the same lumped θ)."""
    base = _document({"arm_mass_kg": 0.3, "rod_mass_kg": 0.01, "platform_mass_kg": 0.5})
    turned = copy.deepcopy(base)
    turned["geometry"]["chain_angles_deg"] = [0.0, 240.0, 120.0]
    assert description_from_document(turned, ".").geometry.chain_angles_deg == (0.0, 240.0, 120.0)
    source = EXAMPLES / "robots" / "desktop_cad"
    cad = json.loads((source / "description.json").read_text())
    balls = cad["meshes"]["platform"]["balls"]
    clockwise = copy.deepcopy(cad)
    clockwise["geometry"]["chain_angles_deg"] = [0.0, 240.0, 120.0]
    clockwise["meshes"]["platform"]["balls"] = balls[0:2] + balls[4:6] + balls[2:4]  # chain 2 is now the one at 240 deg
    a = description_from_document(cad, source)
    b = description_from_document(clockwise, source)
    assert b.geometry.platform_radius_m == pytest.approx(a.geometry.platform_radius_m, abs=1e-9)
    assert b.geometry.parallelogram_width_m == pytest.approx(a.geometry.parallelogram_width_m, abs=1e-9)
    # a chain's pair away from its angle is named, whichever way the chains go
    wrong = copy.deepcopy(clockwise)
    wrong["geometry"]["chain_angles_deg"] = [0.0, 200.0, 120.0]
    with pytest.raises(GeometryError, match=r"chain 2's ball pair lies at 240\.000 deg, not at its chain angle 200 deg .* list the pairs chain by chain"):
        description_from_document(wrong, source)


def test_a_links_section_is_for_dimensions_descriptions():
    cad = json.loads((EXAMPLES / "robots" / "desktop_cad" / "description.json").read_text())
    cad["links"] = {"arm": {"mass_kg": 0.1}}
    with pytest.raises(GeometryError, match="'links' is for a dimensions description"):
        description_from_document(cad, EXAMPLES / "robots" / "desktop_cad")


def test_gravity_is_recorded_only_when_not_the_default():
    plain = description_from_document(_document({"arm_mass_kg": 0.3, "rod_mass_kg": 0.01, "platform_mass_kg": 0.5}), ".")
    adams = description_from_document(_document({"arm_mass_kg": 0.3, "rod_mass_kg": 0.01, "platform_mass_kg": 0.5, "gravity_m_s2": 9.80665}), ".")
    assert "gravity_m_s2" not in plain.geometry.to_dict() and adams.geometry.to_dict()["gravity_m_s2"] == 9.80665
    assert load_description(EXAMPLES / "robots" / "industrial_delta.json").geometry.gravity_m_s2 == 9.81
    with pytest.raises(GeometryError, match="gravity_m_s2 must be a positive"):
        description_from_document(_document({"arm_mass_kg": 0.3, "rod_mass_kg": 0.01, "platform_mass_kg": 0.5, "gravity_m_s2": 0}), ".")
    model = mujoco.MjModel.from_xml_string("<mujoco/>")
    assert model.opt.gravity[2] == -9.81  # what the default stands for: MuJoCo's own
