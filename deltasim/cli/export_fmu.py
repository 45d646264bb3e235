"""``deltasim export-fmu``: the plant as an FMI 2.0 co-simulation FMU for Simulink, OpenModelica, FMPy."""

from __future__ import annotations

import argparse
from pathlib import Path

from deltasim.cli.common import ExitCode
from deltasim.names import Condition


def add_parser(sub) -> None:
    """Register ``deltasim export-fmu`` on the CLI's subparsers."""
    p = sub.add_parser(
        "export-fmu", help="write the plant as an FMI 2.0 co-simulation FMU (keep your Simulink or Modelica controller)",
        description="Write deltasim's MuJoCo plant of the robot as an FMI 2.0 co-simulation FMU: torques in; joint angles, velocities, "
                    "platform position and loop-closure error out; MuJoCo steps at 1 ms inside. The FMU's code is C on MuJoCo's C "
                    "library, compiled here with the system C compiler (once, then cached): the importing machine needs neither "
                    "Python nor deltasim (docs/fmu.md).")
    p.add_argument("--out", type=Path, default=Path("delta.fmu"), metavar="FILE.fmu", help="the FMU to write (default %(default)s)")
    p.add_argument("--robot", type=Path, metavar="DIR",
                   help="a robot folder (deltasim model --geometry ROBOT.json --out DIR); default: the built-in robot")
    p.add_argument("--condition", default=None, metavar="C[+C...]",
                   help=f"scenario presets ({Condition.listing()}, joined with '+') whose plant effects the FMU applies "
                        f"(default {Condition.NOMINAL})")
    p.add_argument("--scenario", type=Path, metavar="FILE.json", help="a scenario file (docs/scenarios.md), combined with --condition")
    p.add_argument("--plant-effects-only", action="store_true",
                   help="leave the scenario's sensor, actuator and controller effects to the importing controller instead of "
                        "refusing the scenario (the FMU applies payload, disturbance and friction)")
    p.add_argument("--win64-mujoco", type=Path, metavar="WHEEL",
                   help="also build binaries/win64 (cross-compiled with mingw-w64) against MuJoCo's Windows wheel of the installed "
                        "version: pip download mujoco-core==VERSION --platform win_amd64 --only-binary=:all: --no-deps")
    p.set_defaults(handler=handle)


def handle(args: argparse.Namespace) -> ExitCode:
    """Build the FMU and say what is in it."""
    from deltasim.fmu.build import export_fmu
    from deltasim.plant import route_mujoco_warnings_to_logging
    from deltasim.scenarios import Scenario, resolve_scenario

    route_mujoco_warnings_to_logging()
    scenario = resolve_scenario(args.condition, args.scenario)
    exported = export_fmu(args.out, scenario, robot_dir=args.robot, plant_effects_only=args.plant_effects_only,
                          win64_mujoco=args.win64_mujoco)
    m = exported.manifest
    robot = f"{m.robot['name']} ({m.robot['hash']})" if m.robot else "the built-in robot (the authors' prototype)"
    applied = Scenario.from_dict(m.scenario).describe()
    print(f"fmu:       {exported.path} ({exported.size_bytes / 1024:.0f} KiB, FMI 2.0 co-simulation, GUID {exported.guid})")
    print(f"robot:     {robot}")
    print(f"inside:    {applied}; mechanical stops")
    if m.left_to_controller:
        print(f"left out:  {', '.join(m.left_to_controller)}: the importing controller's to apply")
    start = ", ".join(f"{v:g}" for v in m.start_position_mm)
    print(f"defaults:  start_position = ({start}) mm, payload_mass = {(m.scenario.get('payload') or {}).get('mass_kg', 0.0):g} kg")
    needs = ", ".join(f"{name.lower()} >= {version}" for name, version in exported.requirements.items()) or "(objdump not found)"
    print(f"needs:     Linux x86-64 with {needs} where the FMU is imported (no Python, no deltasim)")
    if "win64" in m.notes.get("platforms", ()):
        print("           or Windows x86-64 with the Microsoft Visual C++ 2015-2022 runtime (MuJoCo's DLL needs it)")
    return ExitCode.OK
