"""Export the plant as an FMI 2.0 co-simulation FMU (``deltasim export-fmu``).

The FMU is built by pythonfmu (the ``[fmi]`` extra) from its prebuilt binaries (linux64 and
win64; nothing is compiled) and holds, in ``resources/``:

* ``deltasim_plant.py`` — three lines importing `deltasim.fmu.slave.DeltaPlantSlave`: the FMU runs
  the installed deltasim, so the importing tool's Python needs deltasim (the same version);
* ``model/`` — the robot's MJCF and meshes (the built-in robot, or a robot folder's files);
* ``deltasim_fmu.json`` — the manifest (`deltasim.fmu.manifest`): version, geometry, the
  plant-side scenario, the default start position, the model files' sha256;
* ``pythonfmu/`` — pythonfmu's Python half (so the importing side does not need it installed).

Only the plant-side effects of a scenario go inside (payload, disturbance, shoulder friction;
the mechanical stops are part of the model): sensor effects (noise, quantisation, a velocity
signal by difference), actuator effects (delay, rate limit, saturation) and controller effects
(model mismatch) belong to the importing controller. A scenario that has any is refused, unless
``plant_effects_only`` asks to leave them out (they are then listed in the manifest).
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from deltasim import __version__
from deltasim.errors import ConfigError, user_file
from deltasim.fmu.manifest import MANIFEST_FILE, MODEL_FOLDER, FmuManifest, hash_model_folder, read_manifest
from deltasim.fmu.variables import MODEL_IDENTIFIER
from deltasim.geometry import PAPER_GEOMETRY, DeltaGeometry
from deltasim.names import VelocitySource
from deltasim.outputs import check_destination, publishing
from deltasim.scenarios import Scenario

__all__ = ["CONTROLLER_SIDE", "PLANT_EFFECTS", "ExportedFmu", "export_fmu", "plant_side", "stage_resources"]

PLANT_EFFECTS = ("payload", "disturbance", "friction")
"""Scenario effects the FMU applies inside (`deltasim.effects`: they act on the plant)."""
CONTROLLER_SIDE = {"noise": "sensors", "quantisation": "sensors", "delay": "actuators", "limits": "actuators",
                   "mismatch": "controller"}
"""Effects that belong to the importing controller, and where they act."""

SCRIPT = '''"""deltasim's delta robot plant as an FMI 2.0 co-simulation FMU (the code: deltasim.fmu.slave).

The FMU runs in Python: the Python that loads it needs deltasim {version} installed.
"""
# pythonfmu 0.7's binaries release one reference too many to this module's namespace each time an
# instance is created (they run this code once more each time): keep one more, or the namespace is
# freed and the next instance in the same process fails or crashes.
globals().setdefault("_namespace_references", []).append(globals())
try:
    from deltasim.fmu.slave import DeltaPlantSlave
except ImportError as exc:
    raise ImportError("this FMU runs deltasim's MuJoCo plant in Python: install deltasim {version} in the Python the "
                      "importing tool loads (pip install 'deltasim=={version}'); " + str(exc)) from None
'''


@dataclass(frozen=True)
class ExportedFmu:
    """What `export_fmu` wrote."""

    path: Path
    manifest: FmuManifest
    size_bytes: int


def plant_side(scenario: Scenario) -> tuple[Scenario, tuple[str, ...]]:
    """The scenario's plant-side part (same name), and what it has that belongs to the controller
    (``"noise (sensors)"``, ``"velocity_source=difference (sensors)"``...)."""
    left = [f"{kind} ({CONTROLLER_SIDE[kind]})" for kind in scenario.effects() if kind not in PLANT_EFFECTS]
    if scenario.velocity_source == VelocitySource.DIFFERENCE:
        left.append("velocity_source=difference (sensors)")
    plant = Scenario(scenario.condition, **{kind: getattr(scenario, kind) for kind in PLANT_EFFECTS})
    return plant, tuple(left)


def _robot(robot_dir: str | os.PathLike | None) -> tuple[Path, DeltaGeometry, dict | None]:
    """(model folder, geometry, robot identity) of the built-in robot or of a robot folder."""
    if robot_dir is None:
        from deltasim.resources import model_dir

        return model_dir(), PAPER_GEOMETRY, None
    from deltasim.robot.folder import load_robot_folder

    folder = load_robot_folder(robot_dir)  # checks robot.json and every model file against it
    return Path(folder.path), folder.geometry, {"name": folder.name, "hash": folder.hash}


def _home_mm(geometry: DeltaGeometry) -> tuple[float, float, float]:
    from deltasim.kinematics import home_position_m

    home = home_position_m(geometry) * 1e3
    return (float(home[0]), float(home[1]), float(home[2]))


def stage_resources(target: str | os.PathLike, scenario: Scenario = Scenario(), robot_dir: str | os.PathLike | None = None,
                    plant_effects_only: bool = False) -> FmuManifest:
    """Write an FMU's ``resources`` (the model folder and the manifest; not the script) into `target`.

    The plant is then built once from them, so a model or scenario the FMU could not run is an
    error here rather than in the importing tool.

    Raises
    ------
    ConfigError
        If the scenario has controller-side effects (and `plant_effects_only` is False), or the
        plant cannot be built.
    GeometryError
        If `robot_dir` is not a robot folder or its files differ from its ``robot.json``.
    """
    plant_scenario, left = plant_side(scenario)
    if left and not plant_effects_only:
        raise ConfigError(f"scenario {scenario.condition} has effects an FMU of the plant cannot apply: {', '.join(left)}; they belong "
                          "to the controller that imports the FMU (docs/fmu.md). Export a scenario with plant effects only (payload, "
                          "disturbance, friction), or pass --plant-effects-only to leave them out")
    model_dir, geometry, robot = _robot(robot_dir)
    target = Path(target)
    files = hash_model_folder(model_dir)
    shutil.copytree(model_dir, target / MODEL_FOLDER, ignore=shutil.ignore_patterns("__pycache__"))
    manifest = FmuManifest(
        deltasim_version=__version__, geometry=geometry.to_dict(), scenario=plant_scenario.to_dict(), start_position_mm=_home_mm(geometry),
        files=files, robot=robot, left_to_controller=left, exported_scenario=scenario.condition,
    )
    (target / MANIFEST_FILE).write_text(json.dumps(manifest.to_dict(), indent=2) + "\n", encoding="utf-8")
    _check_plant(target, manifest)
    return manifest


def _check_plant(resources: Path, manifest: FmuManifest) -> None:
    from deltasim.fmu.runtime import FmuPlant, PlantParameters

    checked = read_manifest(resources)  # the copies are what was hashed
    payload = float((manifest.scenario.get("payload") or {}).get("mass_kg", 0.0))
    try:
        FmuPlant(resources, checked, PlantParameters(manifest.start_position_mm, payload))
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"the exported plant does not start: {type(exc).__name__}: {exc}") from None


def export_fmu(out: str | os.PathLike, scenario: Scenario = Scenario(), robot_dir: str | os.PathLike | None = None,
               plant_effects_only: bool = False) -> ExportedFmu:
    """Write the plant (the robot, the scenario's plant-side effects) as an FMI 2.0 co-simulation FMU.

    Parameters
    ----------
    out
        The ``.fmu`` file to write (replaced whole: built under a temporary name beside it).
    scenario
        Its payload, disturbance and friction are applied inside the FMU; see `stage_resources`.
    robot_dir
        A robot folder (``deltasim model --geometry ROBOT.json --out DIR``); None for the built-in robot.
    plant_effects_only
        Leave the scenario's controller-side effects out instead of refusing it.

    Raises
    ------
    ConfigError
        If pythonfmu is not installed (``pip install 'deltasim[fmi]'``), `out` is not a ``.fmu`` path,
        or `stage_resources` refuses.
    FileAccessError
        If `out` cannot be written.
    """
    try:
        from pythonfmu import FmuBuilder
    except ImportError:
        raise ConfigError("exporting an FMU needs pythonfmu: pip install 'deltasim[fmi]'") from None
    out = Path(out)
    if out.suffix.lower() != ".fmu":
        raise ConfigError(f"--out {out}: an FMU file name ends in .fmu")
    if out.is_dir():
        raise ConfigError(f"--out {out} is a folder; name the .fmu file to write")
    if not FmuBuilder.has_binary():
        raise ConfigError("pythonfmu has no prebuilt binary for this platform (it ships linux64 and win64)")
    check_destination(out, what="--out")
    with user_file(out.parent, "write the FMU into"):
        out.parent.mkdir(parents=True, exist_ok=True)
    # Staged beside the FMU (hidden), never in the system temp folder: nothing outside the folder
    # the user named, and what a killed export leaves is next to its output.
    with user_file(out.parent, "write the FMU into"), \
            tempfile.TemporaryDirectory(prefix=f".{out.stem}.", suffix=".tmp-stage", dir=out.parent) as scratch:
        stage = Path(scratch) / "stage"
        stage.mkdir()
        manifest = stage_resources(stage, scenario, robot_dir, plant_effects_only)
        script = stage / f"{MODEL_IDENTIFIER}.py"
        script.write_text(SCRIPT.format(version=__version__), encoding="utf-8")
        with publishing(out, "write the FMU") as partial:
            _build(FmuBuilder, script, partial, [stage / MODEL_FOLDER, stage / MANIFEST_FILE], Path(scratch))
    return ExportedFmu(out, manifest, out.stat().st_size)


def _build(builder: Any, script: Path, dest: Path, project_files: list[Path], scratch: Path) -> None:
    """pythonfmu's build, leaving the process as it found it (it edits sys.path and imports the script).

    pythonfmu stages in ``tempfile``'s folder: pointed at `scratch` for the build."""
    saved_path, saved_tempdir = list(sys.path), tempfile.tempdir
    tempfile.tempdir = str(scratch)
    try:
        builder.build_FMU(script, dest=dest, project_files=project_files, needsExecutionTool=True,
                          canHandleVariableCommunicationStepSize=True, canGetAndSetFMUstate=True, canSerializeFMUstate=True,
                          canInterpolateInputs=False, canBeInstantiatedOnlyOncePerProcess=False)
    finally:
        tempfile.tempdir = saved_tempdir
        sys.path[:] = saved_path
        sys.modules.pop(MODEL_IDENTIFIER, None)

