"""Build the delta robot's MJCF from meshes: trimesh solids, their mass properties, the closed chains.

Each link is a trimesh solid whose density is set so that it has the mass chosen in
`DeltaGeometry`; centre of mass and inertia tensor come from the mesh (``trimesh``'s volume
integrals) and are written as explicit ``<inertial>`` elements. Each forearm is a parallelogram of
two rods hanging from ball joints on the arm's elbow bar; the six rod ends are tied to the free
platform by ``<connect>`` equality constraints, so the platform only translates (the three
parallelograms keep it parallel to the base).

Model tree (qpos order): for each chain i: ``shoulder{i}`` hinge (qpos = α_i, positive down),
``rod{i}a_ball``, ``rod{i}b_ball``; then the ``platform`` free joint.

References
----------
Angel & Viola (2018), Section 2 (geometry, Fig. 2-3), Section 2.5 (the co-simulation model this
replaces).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from deltasim.dynamics import LumpedParameters, MassProperties, lumped_parameters_from
from deltasim.errors import GeometryError
from deltasim.geometry import (
    BASE_QUAT_WORLD,
    DeltaGeometry,
    base_to_world,
)
from deltasim.interrupts import interrupts_deferred
from deltasim.kinematics import arm_rotation, closed_chain_qpos, home_position_m

with interrupts_deferred():  # trimesh's optional imports catch BaseException: a Ctrl-C must not vanish in them
    import trimesh

TIMESTEP_S = 0.001
"""Physics step: equal to the 1 kHz control period (see `deltasim/models/delta/README.md`)."""
EQUALITY_SOLREF = (0.002, 1.0)
"""Loop-closure softness: time constant twice the timestep, critically damped. MuJoCo's default
(0.02 s) lets the loops open by millimetres under the platform's weight."""
EQUALITY_SOLIMP = (0.9999, 0.9999, 0.001, 0.5, 2.0)
"""Impedance ~1 at any violation: the constraint is as hard as the solver allows."""
BALL_DAMPING_NMS = 1e-4
"""Tiny viscous damping on the rod ball joints: it only damps the rods' free spin about their own
axis (their spin inertia is ~4e-7 kg·m²); its torque on the mechanism is < 1e-4 N·m."""
STOP_SOLREF = (0.004, 1.0)
"""Stiffness of the mechanical stops: time constant four timesteps, critically damped (MuJoCo's
default 0.02 s would let an arm sink centimetres into its stop)."""
ROD_SUFFIXES = ("a", "b")
ROD_SIGNS = {"a": 1.0, "b": -1.0}


def _mass_properties(mesh, mass_kg: float, link: str = "link") -> MassProperties:
    if not mesh.is_watertight:  # the generated shapes are closed; a CAD mesh was checked when it was read
        raise GeometryError(f"the {link}'s mesh is not watertight (its shape's dimensions are too small or too thin to "
                            "mesh?); its volume integrals would be wrong")
    mesh.density = mass_kg / mesh.volume
    i = mesh.moment_inertia
    x, y, z = (float(v) for v in mesh.center_mass)
    return MassProperties(
        mass_kg=float(mesh.mass),
        com_m=(x, y, z),
        inertia_kgm2=(i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2]),
    )


def _box(extents, centre):
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(centre))


# -- link meshes (each in its body frame) ------------------------------------------------------
def arm_mesh(g: DeltaGeometry) -> trimesh.Trimesh:
    """Arm in its body frame: x from the shoulder axis to the elbow, y along the hinge axis, z down.

    A beam of section ``arm_section_m`` from the shoulder to the elbow bar, and the elbow bar that
    carries the two rod ball joints; the two boxes do not overlap, so their volume integrals add.
    """
    width, thick = g.arm_section_m
    half_bar = 0.5 * width
    beam = _box((g.arm_length_m - half_bar, width, thick), ((g.arm_length_m - half_bar) / 2, 0, 0))
    bar = _box((2 * half_bar, g.parallelogram_width_m + 2 * half_bar, thick), (g.arm_length_m, 0, 0))
    arm = trimesh.util.concatenate([beam, bar])
    assert isinstance(arm, trimesh.Trimesh)  # concatenating two meshes gives a mesh
    return arm


def rod_mesh(g: DeltaGeometry) -> trimesh.Trimesh:
    """Forearm rod in its body frame: a solid cylinder from the top ball (origin) down +z to L_b."""
    rod = trimesh.creation.cylinder(radius=g.rod_radius_m, height=g.forearm_length_m, sections=24)
    rod.apply_translation((0, 0, g.forearm_length_m / 2))
    return rod


def platform_mesh(g: DeltaGeometry) -> trimesh.Trimesh:
    """Mobile platform: a disk through the six rod attachment points, thickness along z."""
    reach = math.hypot(g.platform_radius_m, g.parallelogram_width_m / 2)
    disk = trimesh.creation.cylinder(radius=reach + 0.015, height=g.platform_thickness_m, sections=48)
    return disk


def base_mesh(g: DeltaGeometry) -> trimesh.Trimesh:
    """Fixed base plate above the shoulders (visual only; the base is welded to the world)."""
    plate = trimesh.creation.cylinder(radius=g.base_radius_m + 0.06, height=0.015, sections=48)
    plate.apply_translation((0, 0, -0.04))
    return plate


def link_meshes(g: DeltaGeometry) -> dict[str, trimesh.Trimesh]:
    """All link meshes by asset name."""
    return {"base": base_mesh(g), "arm": arm_mesh(g), "rod": rod_mesh(g), "platform": platform_mesh(g)}


def link_mass_properties(g: DeltaGeometry, meshes: dict[str, trimesh.Trimesh] | None = None) -> dict[str, MassProperties]:
    """Mass properties of the moving links, from their meshes (`link_meshes` unless given), by asset name."""
    meshes = link_meshes(g) if meshes is None else meshes
    return {
        "arm": _mass_properties(meshes["arm"], g.arm_mass_kg, "arm"),
        "rod": _mass_properties(meshes["rod"], g.rod_mass_kg, "rod"),
        "platform": _mass_properties(meshes["platform"], g.platform_mass_kg, "platform"),
    }


def lumped_parameters(g: DeltaGeometry, meshes: dict[str, trimesh.Trimesh] | None = None) -> LumpedParameters:
    """θ1, θ5 and the effective platform mass of the model, from the meshes' mass properties."""
    return lumped_parameters_from(g, link_mass_properties(g, meshes))


# -- MJCF writer -------------------------------------------------------------------------------
def _f(v: float) -> str:
    v = 0.0 if abs(float(v)) < 1e-15 else float(v)  # round-off of the volume integrals
    s = f"{v:.9g}"
    return "0" if s == "-0" else s


def as_written(v: float) -> float:
    """The value a number has once written into the MJCF (9 significant digits)."""
    return float(_f(v))


def _v(values) -> str:
    return " ".join(_f(v) for v in values)


def _inertial(props: MassProperties) -> str:
    return f'<inertial pos="{_v(props.com_m)}" mass="{_f(props.mass_kg)}" fullinertia="{_v(props.inertia_kgm2)}"/>'


def _quat_from_matrix(rot: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(rot).reshape(-1))
    return q


def robot_xml(g: DeltaGeometry, meshes: dict[str, trimesh.Trimesh] | None = None, name: str = "delta",
              inertials: dict[str, MassProperties] | None = None) -> str:
    """MJCF text of the robot (`delta.xml`) named `name`, its links' inertials from `meshes`
    (each in its body frame; default `link_meshes`, the shapes generated from the dimensions), or
    `inertials` where given (a description's stated mass properties: `deltasim.robot.links`)."""
    props = {**link_mass_properties(g, meshes), **(inertials or {})}
    lp = lumped_parameters_from(g, props)
    home = home_position_m(g)
    qpos_home = closed_chain_qpos(g, home)
    lines: list[str] = []
    add = lines.append
    add(f'<mujoco model="{name}">')
    add("  <!-- Generated by scripts/build_model.py from deltasim.geometry.DeltaGeometry; do not edit.")
    if meshes is not None:
        add("       Link meshes, masses and inertias from the CAD files that robot.json names, placed in the link frames.")
    add(f"       Lumped parameters from the meshes: theta1 = {lp.arm_inertia_kgm2:.5f} kg m^2,"
        f" theta5 = {lp.arm_gravity_moment_nm:.5f} N m, m_mp + 3 m_b = {lp.platform_effective_mass_kg:.4f} kg. -->")
    add('  <compiler angle="radian" meshdir="assets" autolimits="true"/>')
    add(f'  <option timestep="{_f(TIMESTEP_S)}" solver="Newton" integrator="implicitfast" iterations="50" tolerance="1e-10" gravity="0 0 {_f(-g.gravity_m_s2)}"/>')
    add("  <default>")
    add('    <default class="delta">')
    add('      <geom contype="0" conaffinity="0" density="0"/>')
    add(f'      <equality solref="{_v(EQUALITY_SOLREF)}" solimp="{_v(EQUALITY_SOLIMP)}"/>')
    add('      <site size="0.004" group="4"/>')
    add('      <default class="visual"><geom type="mesh" group="2"/></default>')
    lo, hi = np.radians(g.shoulder_range_deg)
    add("      <!-- Mechanical stops: the shoulders' range and the ball joints' cone (DeltaGeometry); a stop")
    add("           only adds a constraint while a joint is at it. -->")
    add(f'      <default class="shoulder"><joint type="hinge" axis="0 -1 0" armature="{_f(g.reflected_motor_inertia_kgm2)}" damping="{_f(g.joint_damping_nms)}"'
        f' range="{_f(lo)} {_f(hi)}" solreflimit="{_v(STOP_SOLREF)}"/></default>')
    add(f'      <default class="rod_ball"><joint type="ball" damping="{_f(BALL_DAMPING_NMS)}"'
        f' range="0 {_f(np.radians(g.ball_cone_deg))}" solreflimit="{_v(STOP_SOLREF)}"/></default>')
    add('      <default class="motor"><motor gear="-1"/></default>')
    add("    </default>")
    add("  </default>")
    add("  <asset>")
    add('    <material name="aluminium" rgba="0.75 0.77 0.8 1"/>')
    add('    <material name="carbon" rgba="0.12 0.12 0.13 1"/>')
    add('    <material name="steel" rgba="0.45 0.47 0.5 1"/>')
    add('    <material name="base" rgba="0.25 0.35 0.55 1"/>')
    for name in ("base", "arm", "rod", "platform"):
        add(f'    <mesh name="{name}" file="{name}.stl"/>')
    add("  </asset>")
    add("  <worldbody>")
    add('    <!-- The base frame is the paper\'s Sigma: z along gravity (down), rotated pi about world x. -->')
    add(f'    <body name="base" childclass="delta" pos="0 0 {_f(g.base_height_m)}" quat="{_v(BASE_QUAT_WORLD)}">')
    add('      <geom name="base" class="visual" mesh="base" material="base"/>')
    add('      <site name="base_origin" pos="0 0 0"/>')
    for i in range(3):
        n = i + 1
        u = g.radial_unit(i)
        rot0 = arm_rotation(g, i, 0.0)
        add(f'      <!-- chain {n}: phi = {g.chain_angles_deg[i]:g} deg; arm frame x radial-out, y along the hinge, z down -->')
        add(f'      <body name="arm{n}" pos="{_v(g.base_radius_m * u)}" quat="{_v(_quat_from_matrix(rot0))}">')
        add(f'        <joint name="shoulder{n}" class="shoulder"/>')
        add(f"        {_inertial(props['arm'])}")
        add(f'        <geom name="arm{n}" class="visual" mesh="arm" material="aluminium"/>')
        add(f'        <site name="elbow{n}" pos="{_f(g.arm_length_m)} 0 0"/>')
        for s in ROD_SUFFIXES:
            y = ROD_SIGNS[s] * g.parallelogram_width_m / 2
            add(f'        <body name="rod{n}{s}" pos="{_f(g.arm_length_m)} {_f(y)} 0">')
            add(f'          <joint name="rod{n}{s}_ball" class="rod_ball"/>')
            add(f"          {_inertial(props['rod'])}")
            add(f'          <geom name="rod{n}{s}" class="visual" mesh="rod" material="carbon"/>')
            add(f'          <site name="rod{n}{s}_end" pos="0 0 {_f(g.forearm_length_m)}"/>')
            add("        </body>")
        add("      </body>")
    add("    </body>")
    add("    <!-- The platform is free; the six rod ends hold it (equality/connect below). Its frame is")
    add("         parallel to Sigma at home. -->")
    add(f'    <body name="platform" childclass="delta" pos="{_v(base_to_world(g, home))}" quat="{_v(BASE_QUAT_WORLD)}">')
    add('      <freejoint name="platform"/>')
    add(f"      {_inertial(props['platform'])}")
    add('      <geom name="platform" class="visual" mesh="platform" material="steel"/>')
    add('      <site name="platform_centre" pos="0 0 0"/>')
    add(f'      <site name="payload_mount" pos="0 0 {_f(g.platform_thickness_m / 2)}"/>')
    for i in range(3):
        n = i + 1
        u, t = g.radial_unit(i), g.tangent_unit(i)
        for s in ROD_SUFFIXES:
            pos = g.platform_radius_m * u + ROD_SIGNS[s] * g.parallelogram_width_m / 2 * t
            add(f'      <site name="platform_joint{n}{s}" pos="{_v(pos)}"/>')
    add("    </body>")
    add("  </worldbody>")
    add("  <equality>")
    for i in range(3):
        for s in ROD_SUFFIXES:
            add(f'    <connect name="loop{i + 1}{s}" class="delta" site1="rod{i + 1}{s}_end" site2="platform_joint{i + 1}{s}"/>')
    add("  </equality>")
    add("  <actuator>")
    add("    <!-- gear -1: ctrl is the paper's torque, positive when it lifts the arm (against alpha). -->")
    for i in range(3):
        add(f'    <motor name="motor{i + 1}" class="motor" joint="shoulder{i + 1}"/>')
    add("  </actuator>")
    add("  <sensor>")
    for i in range(3):
        add(f'    <jointpos name="alpha{i + 1}" joint="shoulder{i + 1}"/>')
    for i in range(3):
        add(f'    <jointvel name="alpha{i + 1}_dot" joint="shoulder{i + 1}"/>')
    for i in range(3):
        add(f'    <actuatorfrc name="torque{i + 1}" actuator="motor{i + 1}"/>')
    add('    <framepos name="platform_position" objtype="site" objname="platform_centre" reftype="site" refname="base_origin"/>')
    add('    <framequat name="platform_orientation" objtype="site" objname="platform_centre" reftype="site" refname="base_origin"/>')
    add("  </sensor>")
    add("  <keyframe>")
    add(f'    <key name="home" qpos="{_v(qpos_home)}"/>')
    add("  </keyframe>")
    add("</mujoco>")
    return "\n".join(lines) + "\n"


SCENE_XML = """<mujoco model="delta scene">
  <!-- The scene only adds floor, lights and cameras to the robot. -->
  <include file="delta.xml"/>
  <statistic center="0 0 0.6" extent="1.2"/>
  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global azimuth="150" elevation="-20" offwidth="1280" offheight="720"/>
  </visual>
  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.3 0.5 0.7" rgb2="0 0 0" width="512" height="3072"/>
    <texture type="2d" name="groundplane" builtin="checker" mark="edge" rgb1="0.2 0.3 0.4" rgb2="0.1 0.2 0.3" markrgb="0.8 0.8 0.8" width="300" height="300"/>
    <material name="groundplane" texture="groundplane" texuniform="true" texrepeat="5 5" reflectance="0.2"/>
  </asset>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" size="0 0 0.05" type="plane" material="groundplane" contype="0" conaffinity="0"/>
    <camera name="front" pos="1.6 -1.6 1.1" xyaxes="0.707 0.707 0 -0.22 0.22 0.95"/>
    <camera name="side" pos="0 -2.0 0.7" xyaxes="1 0 0 0 0 1"/>
  </worldbody>
</mujoco>
"""


def model_files(g: DeltaGeometry, meshes: dict[str, trimesh.Trimesh] | None = None, name: str = "delta",
                inertials: dict[str, MassProperties] | None = None) -> dict[str, bytes]:
    """The model's files by path relative to its folder: ``assets/*.stl``, ``delta.xml``, ``scene.xml``.

    `meshes` are the moving links' meshes in their body frames (``arm``, ``rod``, ``platform``;
    a ``base`` is generated if absent); default `link_meshes`. `inertials` replace the meshes'
    mass properties of the links it names (the shapes stay the visuals).
    """
    generated = link_meshes(g)
    shapes = generated if meshes is None else {"base": generated["base"], **meshes}
    files = {}
    for asset in ("base", "arm", "rod", "platform"):
        stl = shapes[asset].export(file_type="stl")
        assert isinstance(stl, bytes)  # binary STL
        files[f"assets/{asset}.stl"] = stl
    files["delta.xml"] = robot_xml(g, meshes, name, inertials).encode()
    files["scene.xml"] = SCENE_XML.encode()
    return files


def write_model(g: DeltaGeometry, folder: str | Path, meshes: dict[str, trimesh.Trimesh] | None = None, name: str = "delta") -> list[Path]:
    """Write delta.xml, scene.xml and assets/*.stl into `folder`; returns the written paths."""
    folder = Path(folder)
    (folder / "assets").mkdir(parents=True, exist_ok=True)
    written = []
    for relative, content in model_files(g, meshes, name).items():
        path = folder / relative
        path.write_bytes(content)
        written.append(path)
    return written
