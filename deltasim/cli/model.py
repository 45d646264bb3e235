"""``deltasim model``: the default robot's facts, or a robot folder built from a description.

Without options it prints the shipped model's geometry, masses, lumped parameters, holding torques
and loop closure. ``--geometry ROBOT.json --out DIR`` builds a robot folder (``docs/robots.md``);
``--geometry`` alone checks a description and prints what its folder would hold, writing nothing.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from deltasim.cli.common import ExitCode

HOLDING_POSES_MM = ((0, 0, 360), (0, 0, 500), (200, 0, 500))
"""Platform positions at which the static holding torques are printed: home, and two of T1's waypoints."""


def add_parser(sub) -> None:
    """Register ``deltasim model`` on the CLI's subparsers."""
    p = sub.add_parser("model", help="print the model's facts, or build a robot folder from a description (--geometry, --out)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--geometry", type=Path, metavar="ROBOT.json",
                   help="robot description: DeltaGeometry fields or CAD meshes with their points (docs/robots.md); default: the authors' delta")
    p.add_argument("--out", type=Path, metavar="DIR",
                   help="write the robot folder here (delta.xml, scene.xml, assets/, robot.json, README.md), atomically")
    p.add_argument("--replace", action="store_true", help="let --out replace a folder that holds another robot")
    p.set_defaults(handler=handle)


def handle(args: argparse.Namespace) -> ExitCode:
    """Print the default plant's facts, or build (or check) a robot folder."""
    if args.geometry is None and args.out is None:
        if args.replace:
            from deltasim.errors import ConfigError

            raise ConfigError("--replace needs --out")
        return _print_default()
    return _build(args.geometry, args.out, args.replace)


def _build(geometry: Path | None, out: Path | None, replace: bool) -> ExitCode:
    import json

    from deltasim.outputs import check_folder_destination
    from deltasim.plant import route_mujoco_warnings_to_logging
    from deltasim.robot.build import build_robot_files, write_robot_folder
    from deltasim.robot.description import authors_description, load_description
    from deltasim.robot.folder import IDENTITY_FILE

    route_mujoco_warnings_to_logging()
    if out is not None:
        check_folder_destination(out)  # before the build: never the shipped robot, never a file
    description = authors_description() if geometry is None else load_description(geometry)
    if out is None:
        identity = json.loads(build_robot_files(description)[IDENTITY_FILE])  # compiled in memory: nothing written
        print(f"robot {description.name!r} ({identity['hash']}): valid; nothing written (add --out DIR to write its folder)")
    else:
        written = write_robot_folder(description, out, replace=replace)
        identity = json.loads((written.path / IDENTITY_FILE).read_text())
        print(f"robot {written.name!r} ({written.hash}): {written.status} {written.path}")
    g = description.geometry
    lp = identity["lumped_parameters"]
    print(f"geometry: R = {g.base_radius_m * 1e3:.1f} mm, r = {g.platform_radius_m * 1e3:.1f} mm, L_a = {g.arm_length_m * 1e3:.1f} mm, "
          f"L_b = {g.forearm_length_m * 1e3:.1f} mm, phi = {', '.join(f'{a:g}' for a in g.chain_angles_deg)} deg, "
          f"home = ({', '.join(f'{c * 1e3:.1f}' for c in g.home_position_m)}) mm")
    print(f"masses:   arm {g.arm_mass_kg:.5g} kg, rod {g.rod_mass_kg:.5g} kg (x2 per forearm), platform {g.platform_mass_kg:.5g} kg, "
          f"motor {g.motor_inertia_kgm2:.5g} kg m^2 x gear {g.gear_ratio:g}^2")
    print(f"theta1 = {lp['arm_inertia_kgm2']:.5g} kg m^2, theta5 = {lp['arm_gravity_moment_nm']:.5g} N m, "
          f"m_mp + 3 m_b = {lp['platform_effective_mass_kg']:.5g} kg")
    return ExitCode.OK


def _print_default() -> ExitCode:
    """Print the plant's dimensions and masses beside the authors' θ1, θ5, and static checks."""
    import numpy as np

    from deltasim.dynamics import load_authors_theta
    from deltasim.plant import DeltaPlant, route_mujoco_warnings_to_logging

    route_mujoco_warnings_to_logging()
    plant = DeltaPlant()
    g = plant.geometry
    lp = plant.lumped_parameters()
    theta = load_authors_theta().values
    print(f"geometry: R = {g.base_radius_m} m, r = {g.platform_radius_m} m (R - r = {g.delta_r_m:.3f} m), "
          f"L_a = {g.arm_length_m} m, L_b = {g.forearm_length_m} m, phi = {g.chain_angles_deg} deg")
    print(f"masses:   arm {g.arm_mass_kg} kg, rod {g.rod_mass_kg} kg (x2 per forearm), platform {g.platform_mass_kg} kg, motor inertia {g.motor_inertia_kgm2} kg m^2")
    print(f"theta1 = {lp.arm_inertia_kgm2:.5f} kg m^2 (authors {abs(theta[0]):.5f}), theta5 = {lp.arm_gravity_moment_nm:.5f} N m (authors {abs(theta[4]):.5f}), "
          f"m_mp + 3 m_b = {lp.platform_effective_mass_kg:.3f} kg")
    for pose_mm in HOLDING_POSES_MM:
        tau = plant.holding_torque_nm(np.array(pose_mm) / 1e3)
        print(f"holding torque at {pose_mm} mm: {np.array2string(tau, precision=3)} N m; loop-closure error {plant.loop_closure_error_m() * 1e3:.2e} mm")
    return ExitCode.OK
