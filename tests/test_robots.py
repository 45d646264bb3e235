"""Robot descriptions, CAD links and robot folders: validation, closed forms, determinism, integrity."""

import filecmp
import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from deltasim import cad
from deltasim.cli import main
from deltasim.errors import FileAccessError, GeometryError
from deltasim.geometry import GRAVITY_M_S2, PAPER_GEOMETRY
from deltasim.plant import DeltaPlant
from deltasim.resources import model_dir
from deltasim.robot import (
    DESCRIPTION_FORMAT,
    IDENTITY_FILE,
    authors_description,
    description_from_document,
    load_description,
    load_robot_folder,
    write_robot_folder,
)

REPOSITORY = Path(__file__).resolve().parent.parent
EXAMPLES = REPOSITORY / "examples" / "robots"
CAD_EXAMPLE = EXAMPLES / "desktop_cad" / "description.json"

# -- a CAD robot of primitive shapes, each link drawn in a CAD frame of its own -----------------------
ARM_MM = 100.0
ROD_M = 0.250
RADIUS_MM = 30.0
WIDTH_MM = 40.0
ARM_BOX_MM = (120.0, 50.0, 10.0)  # body frame: x from -10 to 110, centred on (50, 0, 0)
ARM_CENTRE_MM = (50.0, 0.0, 0.0)
ROD_RADIUS_M, ROD_SECTIONS = 0.003, 24
PLATE_BOX_MM = (100.0, 100.0, 12.0)  # square: its in-plane inertia does not depend on its turn about z
MASSES_KG = {"arm": 0.12, "rod": 0.02, "platform": 0.4}


def _rotation(seed):
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


# CAD placement of each link: x_cad = Q x_body + t (in the link's unit)
PLACEMENT = {"arm": (_rotation(1), np.array([15.0, -40.0, 7.0])), "rod": (_rotation(2), np.array([0.1, 0.02, -0.3])),
             "platform": (_rotation(3), np.array([-5.0, 60.0, 12.0]))}


def _to_cad(kind, points):
    q, t = PLACEMENT[kind]
    return (np.atleast_2d(points) @ q.T + t).tolist()


def _platform_balls_body_mm(angles_deg=(0.0, 120.0, 240.0), width_mm=WIDTH_MM):
    balls = []
    for phi in np.radians(angles_deg):
        u, t = np.array([np.cos(phi), np.sin(phi), 0.0]), np.array([-np.sin(phi), np.cos(phi), 0.0])
        balls += [RADIUS_MM * u + width_mm / 2 * t, RADIUS_MM * u - width_mm / 2 * t]
    return np.array(balls)


def primitive_meshes():
    """Body-frame meshes: a box arm, an n-gon prism rod (m), a square plate."""
    arm = trimesh.creation.box(extents=ARM_BOX_MM, transform=trimesh.transformations.translation_matrix(ARM_CENTRE_MM))
    rod = trimesh.creation.cylinder(radius=ROD_RADIUS_M, segment=((0, 0, 0), (0, 0, ROD_M)), sections=ROD_SECTIONS)
    plate = trimesh.creation.box(extents=PLATE_BOX_MM)
    return {"arm": arm, "rod": rod, "platform": plate}


def write_cad_robot(folder: Path, meshes=None, edit=None) -> Path:
    """A CAD description of the primitive robot in `folder`; `edit(document)` may change it."""
    (folder / "meshes").mkdir(parents=True, exist_ok=True)
    for kind, mesh in (meshes or primitive_meshes()).items():
        placed = mesh.copy()
        q, t = PLACEMENT[kind]
        placed.apply_transform(np.block([[q, t[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]))
        (folder / "meshes" / f"{kind}.stl").write_bytes(placed.export(file_type="stl"))
    document = {
        "format": DESCRIPTION_FORMAT, "name": "primitive",
        "geometry": {"base_radius_m": 0.12, "motor_inertia_kgm2": 2e-5, "gear_ratio": 3.0},
        "meshes": {
            "arm": {"file": "meshes/arm.stl", "unit": "mm", "mass_kg": MASSES_KG["arm"],
                    "shoulder_axis": _to_cad("arm", [[0, -30, 0], [0, 30, 0]]),
                    "elbow_balls": _to_cad("arm", [[ARM_MM, WIDTH_MM / 2, 0], [ARM_MM, -WIDTH_MM / 2, 0]])},
            "rod": {"file": "meshes/rod.stl", "unit": "m", "mass_kg": MASSES_KG["rod"], "balls": _to_cad("rod", [[0, 0, 0], [0, 0, ROD_M]])},
            "platform": {"file": "meshes/platform.stl", "unit": "mm", "mass_kg": MASSES_KG["platform"],
                         "balls": _to_cad("platform", _platform_balls_body_mm())},
        },
    }
    if edit is not None:
        edit(document)
    path = folder / "description.json"
    path.write_text(json.dumps(document))
    return path


@pytest.fixture(scope="module")
def primitive_robot(tmp_path_factory):
    folder = tmp_path_factory.mktemp("primitive")
    description = load_description(write_cad_robot(folder))
    write_robot_folder(description, folder / "robot")
    return description, DeltaPlant(description.geometry, model_dir=folder / "robot")


def _box_inertia(mass, extents_m):
    a, b, c = extents_m
    return np.diag([b * b + c * c, a * a + c * c, a * a + b * b]) * mass / 12


def _tensor(p):
    ixx, iyy, izz, ixy, ixz, iyz = p.inertia_kgm2
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


def test_dimensions_come_from_the_declared_points(primitive_robot):
    # the points are JSON doubles: exact up to round-off of the placements (1e-12 m)
    g = primitive_robot[0].geometry
    for name, value in (("arm_length_m", ARM_MM / 1e3), ("forearm_length_m", ROD_M), ("platform_radius_m", RADIUS_MM / 1e3),
                        ("parallelogram_width_m", WIDTH_MM / 1e3), ("base_radius_m", 0.12)):
        assert getattr(g, name) == pytest.approx(value, abs=1e-12), name
    assert g.chain_angles_deg == (0.0, 120.0, 240.0)


def test_mass_properties_from_meshes_match_closed_forms(primitive_robot):
    # MuJoCo's compiled bodies (9 significant digits in the MJCF) against the closed forms of a box
    # and of a regular n-gon prism, in the link frames the declared points define: rel 1e-6 of the
    # largest moment; COM to 1e-7 m (STL stores float32: 1e-5 mm at these coordinates)
    _, plant = primitive_robot
    props = plant.link_mass_properties()
    arm, rod, plate = props["arm"], props["rod"], props["platform"]
    assert arm.mass_kg == pytest.approx(MASSES_KG["arm"], rel=1e-9)
    np.testing.assert_allclose(arm.com_m, np.array(ARM_CENTRE_MM) / 1e3, atol=1e-7)
    expected = _box_inertia(MASSES_KG["arm"], np.array(ARM_BOX_MM) / 1e3)
    np.testing.assert_allclose(_tensor(arm), expected, rtol=0, atol=1e-6 * expected.max())
    # regular n-gon of circumradius R: polar moment per unit area R² (1 + 2 cos²(π/n)) / 6
    k = ROD_RADIUS_M**2 * (1 + 2 * math.cos(math.pi / ROD_SECTIONS) ** 2) / 6
    m = MASSES_KG["rod"]
    expected = np.diag([m * (k / 2 + ROD_M**2 / 12), m * (k / 2 + ROD_M**2 / 12), m * k])
    np.testing.assert_allclose(rod.com_m, [0, 0, ROD_M / 2], atol=1e-7)
    np.testing.assert_allclose(_tensor(rod), expected, rtol=0, atol=1e-6 * expected.max())
    expected = _box_inertia(MASSES_KG["platform"], np.array(PLATE_BOX_MM) / 1e3)
    np.testing.assert_allclose(plate.com_m, 0.0, atol=1e-7)
    np.testing.assert_allclose(_tensor(plate), expected, rtol=0, atol=1e-6 * expected.max())


def test_fine_prism_approaches_the_cylinder_closed_form():
    # the n-gon's inertia tends to the circle's as 1 - (2/3)(π/n)²: with 4096 sides within 1e-6
    r, h, m = 0.004, 0.56, 0.045
    mesh = trimesh.creation.cylinder(radius=r, height=h, sections=4096)
    mesh.density = m / mesh.volume
    cylinder = np.diag([m * (3 * r * r + h * h) / 12] * 2 + [m * r * r / 2])
    np.testing.assert_allclose(mesh.moment_inertia, cylinder, rtol=0, atol=1e-6 * cylinder.max())
    assert np.diag(mesh.moment_inertia)[2] == pytest.approx(cylinder[2, 2], rel=2e-6)


def test_lumped_parameters_of_the_primitive_robot(primitive_robot):
    # θ1 = N² I_m + I_yy + m_a (x_c² + z_c²) + m_b L_a², θ5 = (m_a x_c + m_b L_a) g, M = m_mp + 3 m_b
    _, plant = primitive_robot
    a, _, c = np.array(ARM_BOX_MM) / 1e3
    m_a, m_b, x_c, la = MASSES_KG["arm"], MASSES_KG["rod"], ARM_CENTRE_MM[0] / 1e3, ARM_MM / 1e3
    theta1 = 9 * 2e-5 + m_a * (a * a + c * c) / 12 + m_a * x_c**2 + m_b * la**2
    lp = plant.lumped_parameters()
    # rel 1e-6: the STL's float32 vertices (the placement itself is exact to 1e-12)
    assert lp.arm_inertia_kgm2 == pytest.approx(theta1, rel=1e-6)
    assert lp.arm_gravity_moment_nm == pytest.approx((m_a * x_c + m_b * la) * GRAVITY_M_S2, rel=1e-6)
    # the rods are lumped at their ends as their centre of mass divides them: at the middle, to the STL's float32
    assert lp.platform_effective_mass_kg == pytest.approx(MASSES_KG["platform"] + 3 * m_b, rel=1e-6)


def test_density_gives_the_mass(tmp_path):
    def by_density(doc):
        del doc["meshes"]["arm"]["mass_kg"]
        doc["meshes"]["arm"]["density_kg_m3"] = 2700.0

    g = load_description(write_cad_robot(tmp_path, edit=by_density)).geometry
    assert g.arm_mass_kg == pytest.approx(2700.0 * np.prod(ARM_BOX_MM) * 1e-9, rel=1e-6)  # float32 STL


# -- what a CAD description may not do -------------------------------------------------------------------
def _opened(mesh):
    mesh = mesh.copy()
    mesh.update_faces(np.arange(1, len(mesh.faces)))
    return mesh


def _inside_out(mesh):
    mesh = mesh.copy()
    mesh.invert()
    return mesh


def _edit(path, value):
    def apply(doc):
        node = doc
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value(node[path[-1]]) if callable(value) else value
    return apply


BAD_CAD = [
    ("open mesh", {"arm": _opened}, None, r"meshes/arm\.stl: not watertight \(3 open edges\)"),
    ("inside out", {"platform": _inside_out}, None, r"meshes/platform\.stl: inside out"),
    ("point off the mesh", None, _edit(("meshes", "arm", "elbow_balls"), lambda p: _to_cad("arm", [[ARM_MM + 40, WIDTH_MM / 2, 0], [ARM_MM + 40, -WIDTH_MM / 2, 0]])),
     r"meshes/arm\.stl: declared point elbow_balls\[0\] lies 30 mm outside the mesh's extent"),
    ("mesh much larger than its points", None, _edit(("meshes", "rod", "balls"), lambda p: _to_cad("rod", [[0, 0, 0], [0, 0, 0.05]])),
     r"meshes/rod\.stl: the mesh is 250.* but its declared points span only 50"),
    ("wrong unit", None, _edit(("meshes", "rod", "unit"), "mm"), r"meshes/rod\.stl: .* apart"),
    ("wrong unit (density)", None, _edit(("meshes", "platform", "unit"), "m"), r"meshes/platform\.stl: .* is the unit \(m\) or the mass right\?"),
    ("not a parallelogram", None, _edit(("meshes", "platform", "balls"), _to_cad("platform", _platform_balls_body_mm(width_mm=46.0))),
     r"meshes/platform\.stl: chain 1's balls are 46 mm apart but the arm's elbow balls \(meshes/arm\.stl\) 40 mm"),
    ("chain angle", None, _edit(("meshes", "platform", "balls"), _to_cad("platform", _platform_balls_body_mm((0.0, 125.0, 240.0)))),
     r"chain 2's ball pair lies at 125\.000 deg, not at its chain angle 120 deg"),
    ("skewed elbow", None, _edit(("meshes", "arm", "elbow_balls"), _to_cad("arm", [[ARM_MM, WIDTH_MM / 2, 0], [ARM_MM + 3, -WIDTH_MM / 2, 0]])),
     r"meshes/arm\.stl: the line through the elbow balls is not parallel to the shoulder axis"),
    ("path outside", None, _edit(("meshes", "rod", "file"), "../rod.stl"), r"'\.\./rod\.stl' leads outside the description's folder"),
    ("absolute path", None, _edit(("meshes", "rod", "file"), "/etc/hostname"), r"is absolute; paths in a description are relative"),
    ("missing file", None, _edit(("meshes", "rod", "file"), "meshes/nope.stl"), r"'meshes/nope\.stl': no such file"),
    ("mass and density", None, _edit(("meshes", "rod", "density_kg_m3"), 1500.0), r"meshes\.rod: give exactly one of mass_kg and density_kg_m3"),
    ("a field the meshes give", None, _edit(("geometry", "arm_length_m"), 0.1), r"\['arm_length_m'\] come from the meshes"),
    ("not a mesh format", None, _edit(("meshes", "rod", "file"), "description.json"), r"a mesh must be an STL or OBJ file"),
    ("zero mass", None, _edit(("meshes", "arm", "mass_kg"), 0.0), r"meshes\.arm: mass_kg must be a positive number"),
]


@pytest.mark.parametrize("what, mesh_edits, doc_edit, message", BAD_CAD, ids=[c[0] for c in BAD_CAD])
def test_bad_cad_description_is_one_line_naming_the_defect(tmp_path, what, mesh_edits, doc_edit, message):
    meshes = primitive_meshes()
    for kind, change in (mesh_edits or {}).items():
        meshes[kind] = change(meshes[kind])
    path = write_cad_robot(tmp_path, meshes, doc_edit)
    with pytest.raises(GeometryError, match=message) as info:
        load_description(path)
    assert "\n" not in str(info.value) and str(info.value).startswith(str(path))


def test_mesh_size_is_capped_before_reading(tmp_path, monkeypatch):
    path = write_cad_robot(tmp_path)
    monkeypatch.setattr(cad, "MAX_MESH_BYTES", 1000)
    with pytest.raises(GeometryError, match=r"meshes/rod\.stl: \d+ bytes is larger than the 1000 bytes a mesh may be"):
        load_description(path)


def test_garbage_mesh_file(tmp_path):
    path = write_cad_robot(tmp_path)
    (tmp_path / "meshes" / "rod.stl").write_bytes(b"\x00\x01garbage" * 50)
    with pytest.raises(GeometryError, match=r"meshes/rod\.stl: "):
        load_description(path)


def test_symlink_out_of_the_folder_is_refused(tmp_path):
    inner = tmp_path / "robot"
    path = write_cad_robot(inner)
    (tmp_path / "elsewhere.stl").write_bytes((inner / "meshes" / "rod.stl").read_bytes())
    (inner / "meshes" / "rod.stl").unlink()
    (inner / "meshes" / "rod.stl").symlink_to(tmp_path / "elsewhere.stl")
    with pytest.raises(GeometryError, match="leads outside"):
        load_description(path)


def test_obj_meshes_are_read_too(tmp_path):
    path = write_cad_robot(tmp_path)
    doc = json.loads(path.read_text())
    rod = trimesh.load(tmp_path / "meshes" / "rod.stl")
    (tmp_path / "meshes" / "rod.obj").write_text(rod.export(file_type="obj"))
    doc["meshes"]["rod"]["file"] = "meshes/rod.obj"
    path.write_text(json.dumps(doc))
    assert load_description(path).geometry.forearm_length_m == pytest.approx(ROD_M, abs=1e-9)


# -- what a dimensions description may not do -------------------------------------------------------
INDUSTRIAL = EXAMPLES / "industrial_delta.json"


def _dimensions(**fields):
    geometry = json.loads(INDUSTRIAL.read_text())["geometry"]
    geometry.update(fields)
    return {"format": DESCRIPTION_FORMAT, "name": "test", "geometry": {k: v for k, v in geometry.items() if v is not None}}


BAD_DIMENSIONS = [
    ("no workspace below the base", {"base_radius_m": 3.0, "platform_radius_m": 0.0, "arm_length_m": 0.3, "forearm_length_m": 0.5},
     "cannot reach a workspace below the base"),
    ("home unreachable", {"home_position_m": [0.0, 0.0, 2.0]}, r"home pose \(0\.0, 0\.0, 2000\.0\) mm cannot be the home: .* outside the workspace"),
    ("home outside the axis' range", {"home_position_m": [0.0, 0.0, 0.52]}, r"outside the workspace: .*on the axis the robot works from z = 534\.4 to 1474\.2 mm"),
    ("home at a singularity", {"home_position_m": [0.95, 0.0, 0.8]}, r"cannot be the home: .* too close to a singularity: Jacobian condition number 120"),
    ("home above the base", {"home_position_m": [0.0, 0.0, -0.1]}, r"not below the base plane"),
    ("home beyond a shoulder stop", {"shoulder_range_deg": [10.0, 100.0], "home_position_m": [0.0, 0.0, 0.76]},
     r"shoulder 1 is at -?\d+\.\d deg there, outside its mechanical stops \[10, 100\] deg .*; a home that passes: \(0, 0, 845\) mm"),
    ("home beyond the ball cone", {"ball_cone_deg": 20.0, "home_position_m": [0.0, 0.0, 0.9]},
     r"chain 1's rods lean 26\.3 deg from the arm's z axis there, outside their ball joints' 20 deg cone .*; a home that passes: \(0, 0, 952\) mm"),
    ("zero mass", {"arm_mass_kg": 0.0}, r"arm_mass_kg must be a positive finite number, got 0"),
    ("negative mass", {"platform_mass_kg": -1.0}, r"platform_mass_kg must be a positive finite number, got -1"),
    ("gear of zero", {"gear_ratio": 0}, r"gear_ratio must be a positive finite number, got 0"),
    ("millimetres for metres", {"arm_length_m": 450.0, "forearm_length_m": 1050.0}, r"arm_length_m = 450 m is outside 0\.001-10 m: is the unit right"),
    ("a missing field", {"motor_inertia_kgm2": None}, r"missing \['motor_inertia_kgm2'\]"),
    ("an unknown field", {"wheel_count": 4}, r"unknown field\(s\) \['wheel_count'\]"),
    ("a string for a number", {"arm_mass_kg": "2.5"}, r"arm_mass_kg must be a number"),
    ("two chain angles", {"chain_angles_deg": [0, 120]}, r"need 3 chain angles"),
]


@pytest.mark.parametrize("what, fields, message", BAD_DIMENSIONS, ids=[c[0] for c in BAD_DIMENSIONS])
def test_bad_dimensions_are_refused_before_anything_is_built(tmp_path, what, fields, message):
    path = tmp_path / "robot.json"
    path.write_text(json.dumps(_dimensions(**fields)))
    with pytest.raises(GeometryError, match=message) as info:
        load_description(path)
    assert "\n" not in str(info.value)


def test_cli_refuses_a_bad_description_in_one_line_exit_2(tmp_path, capsys):
    path = tmp_path / "robot.json"
    path.write_text(json.dumps(_dimensions(gear_ratio=0)))
    assert main(["model", "--geometry", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "gear_ratio must be a positive" in err
    assert not (tmp_path / "out").exists()


def test_description_document_errors():
    for document, message in (([], "a JSON object"), ({"format": "other/1"}, "is not"), ({"format": DESCRIPTION_FORMAT, "name": "a b"}, "'name' must be"),
                              ({"format": DESCRIPTION_FORMAT, "name": "x", "wheels": 3}, r"unknown key\(s\) \['wheels'\]")):
        with pytest.raises(GeometryError, match=message):
            description_from_document(document, ".")


def test_deeply_nested_json_is_one_line(tmp_path):
    path = tmp_path / "robot.json"
    path.write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(GeometryError, match=r"nested too deeply|not valid JSON"):
        load_description(path)


def test_comment_keys_are_ignored_and_not_recorded(tmp_path):
    doc = _dimensions()
    doc["_comment"] = "top"
    doc["geometry"]["_note"] = "inner"
    path = tmp_path / "robot.json"
    path.write_text(json.dumps(doc))
    description = load_description(path)
    assert "_comment" not in description.document and "_note" not in description.document["geometry"]


def test_bare_geometry_file_is_a_description_with_the_authors_defaults(tmp_path):
    path = tmp_path / "heavy.json"
    PAPER_GEOMETRY.__class__(platform_mass_kg=2.5).to_json(path)
    description = load_description(path)
    assert description.name == "heavy" and description.geometry.platform_mass_kg == 2.5
    assert description.geometry.home_position_m == PAPER_GEOMETRY.home_position_m


def test_derived_home_and_base_height(tmp_path):
    # no home stated: the best-conditioned point of the axis, to the millimetre; a 1.5 m tall robot
    # hangs from 1.6 m
    path = tmp_path / "robot.json"
    path.write_text(json.dumps(_dimensions(home_position_m=None, base_height_m=None)))
    g = load_description(path).geometry
    assert g.home_position_m == (0.0, 0.0, 0.76) and g.base_height_m == 1.6  # best conditioned at 759.7 mm


# -- robot folders -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cad_example():
    return load_description(CAD_EXAMPLE)


def _same_tree(a: Path, b: Path) -> bool:
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    return files_a == files_b and all(filecmp.cmp(a / f, b / f, shallow=False) for f in files_a)


def test_same_description_gives_the_same_bytes(tmp_path, cad_example):
    write_robot_folder(cad_example, tmp_path / "one")
    write_robot_folder(load_description(CAD_EXAMPLE), tmp_path / "two")  # read again from the files
    assert _same_tree(tmp_path / "one", tmp_path / "two")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["one", "two"]  # no temporary folder left behind
    names = sorted(p.relative_to(tmp_path / "one").as_posix() for p in (tmp_path / "one").rglob("*") if p.is_file())
    assert names == ["README.md", "assets/arm.stl", "assets/base.stl", "assets/platform.stl", "assets/rod.stl", "delta.xml", "robot.json", "scene.xml"]


def test_robot_folder_identity(tmp_path, cad_example):
    written = write_robot_folder(cad_example, tmp_path / "robot")
    folder = load_robot_folder(written.path)
    assert folder.hash == written.hash and folder.name == "desktop_cad"
    assert folder.geometry == cad_example.geometry
    identity = folder.identity
    assert identity["source"]["kind"] == "cad"
    assert set(identity["source"]["meshes"]) == {"arm", "rod", "platform"}
    readme = (written.path / "README.md").read_text()
    assert written.hash in readme and "## Workspace envelope" in readme and "About this example" in readme
    # what robot.json records is what MuJoCo compiles (9 significant digits)
    plant = DeltaPlant(folder.geometry, model_dir=written.path)
    for kind, props in plant.link_mass_properties().items():
        np.testing.assert_allclose(identity["links"][kind]["inertia_kgm2"], props.inertia_kgm2, rtol=1e-8, atol=1e-15)
    assert identity["lumped_parameters"]["arm_inertia_kgm2"] == pytest.approx(plant.lumped_parameters().arm_inertia_kgm2, rel=1e-9)


def test_a_changed_folder_is_refused_at_load(tmp_path, cad_example):
    written = write_robot_folder(cad_example, tmp_path / "robot")
    stl = written.path / "assets" / "rod.stl"
    stl.write_bytes(stl.read_bytes()[:-1] + b"\x01")
    with pytest.raises(GeometryError, match=r"rod\.stl differs from what robot\.json records"):
        load_robot_folder(written.path)
    identity = json.loads((written.path / IDENTITY_FILE).read_text())
    identity["geometry"]["arm_mass_kg"] = 1.0
    (written.path / IDENTITY_FILE).write_text(json.dumps(identity))
    with pytest.raises(GeometryError, match="was edited after the build"):
        load_robot_folder(written.path)
    with pytest.raises(GeometryError, match="not a robot folder"):
        load_robot_folder(tmp_path)


def test_writing_never_replaces_another_robot_unless_asked(tmp_path, cad_example):
    out = tmp_path / "robot"
    assert write_robot_folder(cad_example, out).status == "written"
    assert write_robot_folder(cad_example, out).status == "unchanged"
    (out / "README.md").write_text("edited")
    assert write_robot_folder(cad_example, out).status == "updated"  # same robot: its README restored
    authors = authors_description()
    with pytest.raises(FileAccessError, match="holds another robot"):
        write_robot_folder(authors, out)
    assert load_robot_folder(out).name == "desktop_cad"  # untouched
    assert write_robot_folder(authors, out, replace=True).status == "replaced"
    assert load_robot_folder(out).name == "delta"
    (out / "my_notes.txt").write_text("mine")
    with pytest.raises(FileAccessError, match=r"holds files a robot folder does not \(my_notes\.txt\)"):
        write_robot_folder(cad_example, out, replace=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["robot"]


def test_a_failed_build_leaves_nothing(tmp_path, cad_example, monkeypatch):
    import deltasim.robot.build

    def broken(*args, **kwargs):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(deltasim.robot.build, "readme_text", broken)
    with pytest.raises(RuntimeError, match="disk on fire"):
        write_robot_folder(cad_example, tmp_path / "robot")
    assert list(tmp_path.iterdir()) == []


def test_cli_model_builds_checks_and_refuses(tmp_path, capsys):
    out = tmp_path / "robots" / "industrial"
    assert main(["model", "--geometry", str(INDUSTRIAL), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"robot 'industrial_delta' ({load_robot_folder(out).hash}): written {out}" in printed and "theta1 = " in printed
    assert main(["model", "--geometry", str(CAD_EXAMPLE)]) == 0  # check only
    assert "valid; nothing written" in capsys.readouterr().out
    assert main(["model", "--geometry", str(CAD_EXAMPLE), "--out", str(out)]) == 2
    assert "holds another robot" in capsys.readouterr().err
    assert main(["model", "--replace"]) == 2


# -- the shipped and example robots ---------------------------------------------------------------------
def test_shipped_authors_folder_is_a_robot_folder():
    folder = load_robot_folder(model_dir())
    assert folder.name == "delta" and folder.geometry == PAPER_GEOMETRY
    assert folder.identity["lumped_parameters"]["arm_gravity_moment_nm"] == pytest.approx(0.253389, rel=1e-5)


def test_example_files_are_what_the_script_writes(tmp_path):
    spec = importlib.util.spec_from_file_location("make_example_robot", REPOSITORY / "scripts" / "make_example_robot.py")
    assert spec is not None and spec.loader is not None
    subprocess.run([sys.executable, spec.origin, "--out", str(tmp_path)], check=True, capture_output=True)  # type: ignore[list-item]
    assert _same_tree(tmp_path, EXAMPLES / "desktop_cad")


def test_example_descriptions_load():
    cad_robot = load_description(CAD_EXAMPLE)
    assert cad_robot.kind == "cad"
    g = cad_robot.geometry
    # the declared points (mm) give the dimensions to round-off
    assert (g.arm_length_m, g.forearm_length_m) == pytest.approx((0.112, 0.232), abs=1e-12)
    assert g.platform_radius_m == pytest.approx(0.033, abs=1e-12) and g.parallelogram_width_m == pytest.approx(0.040, abs=1e-12)
    assert load_description(INDUSTRIAL).kind == "dimensions"


def test_the_documented_dimensions_example_is_a_valid_description():
    # docs/robots.md's first JSON block, comments and all
    text = (REPOSITORY / "docs" / "robots.md").read_text()
    block = text.split("```json\n", 1)[1].split("```", 1)[0]
    description = description_from_document(json.loads(block), REPOSITORY)
    assert description.geometry.reflected_motor_inertia_kgm2 == pytest.approx(0.375)
    assert description.geometry == load_description(INDUSTRIAL).geometry
