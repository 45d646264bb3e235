"""Export the plant as an FMI 2.0 co-simulation FMU (``deltasim export-fmu``).

The FMU's code is C on MuJoCo's C library (`deltasim.fmu.native`, compiled here with the system C
compiler and cached): nothing but the FMU is needed where it is imported. The archive holds

* ``modelDescription.xml`` — the variables of `deltasim.fmu.variables`, their units, no direct
  feedthrough; its GUID is a hash of its own content, the plant's configuration and the model
  files, so the same export gives the same GUID;
* ``binaries/linux64/`` — ``deltasim_plant.so`` and the MuJoCo library it links (found through
  the rpath ``$ORIGIN``); with ``win64_mujoco``, also ``binaries/win64/`` — ``deltasim_plant.dll``
  cross-compiled by mingw-w64 and ``mujoco.dll`` from MuJoCo's Windows wheel (the slave loads it
  from its own folder);
* ``resources/model/`` — the robot's MJCF and meshes (the built-in robot, or a robot folder's files);
* ``resources/deltasim_plant.cfg`` — what the C slave reads at instantiation: the geometry, the
  default start position and payload, the scenario's plant effects, each model file's sha256;
* ``resources/deltasim_fmu.json`` — the same for people and tools (`deltasim.fmu.manifest`),
  with what was left to the importing controller and the platform the binaries need.

Only the plant-side effects of a scenario go inside (payload, disturbance, shoulder friction;
the mechanical stops are part of the model): sensor effects (noise, quantisation, a velocity
signal by difference), actuator effects (delay, rate limit, saturation) and controller effects
(model mismatch) belong to the importing controller. A scenario that has any is refused, unless
``plant_effects_only`` asks to leave them out (they are then listed in the manifest).

Every entry is deflate-compressed and carries a fixed date, so the same export is the same file.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path
from xml.etree.ElementTree import Element, SubElement, indent, tostring

from deltasim import __version__
from deltasim.errors import ConfigError, user_file
from deltasim.fmu.manifest import MANIFEST_FILE, MODEL_FOLDER, FmuManifest, hash_model_folder
from deltasim.fmu.native import CompiledSlave, compiled_slave, compiled_win64_slave, platform_requirements
from deltasim.fmu.variables import MODEL_IDENTIFIER, UNITS, VARIABLES
from deltasim.geometry import PAPER_GEOMETRY, DeltaGeometry
from deltasim.names import VelocitySource
from deltasim.outputs import check_destination, publishing
from deltasim.scenarios import Scenario

__all__ = ["CONFIG_FILE", "CONTROLLER_SIDE", "PLANT_EFFECTS", "ExportedFmu", "export_fmu", "plant_side", "stage_resources"]

PLANT_EFFECTS = ("payload", "disturbance", "friction")
"""Scenario effects the FMU applies inside (`deltasim.effects`: they act on the plant)."""
CONTROLLER_SIDE = {"noise": "sensors", "quantisation": "sensors", "delay": "actuators", "limits": "actuators",
                   "mismatch": "controller"}
"""Effects that belong to the importing controller, and where they act."""
CONFIG_FILE = "deltasim_plant.cfg"
"""In ``resources/``: what the C slave reads (``native/deltasim_plant.c``, `read_config`)."""
CONFIG_FORMAT = "deltasim-fmu-native/1"
PLATFORM = "linux64"
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
_GUID_PLACEHOLDER = "{00000000-0000-0000-0000-000000000000}"


@dataclass(frozen=True)
class ExportedFmu:
    """What `export_fmu` wrote."""

    path: Path
    manifest: FmuManifest
    size_bytes: int
    guid: str
    requirements: dict[str, str]
    """Newest system-library symbol versions the binaries need (``{"GLIBC": "2.29"}``)."""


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


def _number(value: float) -> str:
    return repr(float(value))  # the shortest text that reads back as the same double (C's strtod too)


def _config_text(manifest: FmuManifest, guid: str) -> str:
    """``deltasim_plant.cfg``: one ``key values...`` line each, numbers in SI (the start position in mm)."""
    from deltasim.plant import PAYLOAD_HEIGHT_M, PAYLOAD_RADIUS_M

    g = DeltaGeometry.from_dict(manifest.geometry)
    scenario = Scenario.from_dict(manifest.scenario)
    payload = scenario.payload
    offset_m = [v * 1e-3 for v in payload.com_offset_mm] if payload is not None else [0.0, 0.0, 0.0]
    friction = scenario.friction
    d = scenario.disturbance
    numbers = lambda *values: " ".join(_number(v) for v in values)  # noqa: E731
    lines = [
        f"format {CONFIG_FORMAT}",
        "# deltasim's plant FMU: read by the C slave at fmi2Instantiate (deltasim/fmu/native/deltasim_plant.c)",
        f"guid {guid}",
        f"model_sha256 {manifest.model_sha256}",
        "# base radius R, platform radius r, arm L_a, forearm L_b, base height (m); chain angles (deg)",
        f"geometry {numbers(g.base_radius_m, g.platform_radius_m, g.arm_length_m, g.forearm_length_m, g.base_height_m, *g.chain_angles_deg)}",
        f"start_position_mm {numbers(*manifest.start_position_mm)}",
        "# mass (kg), centre-of-mass offset (m, base frame), cylinder radius and height (m)",
        f"payload {numbers(scenario.plant_payload_kg, *offset_m, PAYLOAD_RADIUS_M, PAYLOAD_HEIGHT_M)}",
        "# shoulder viscous (N.m.s/rad) and Coulomb (N.m) friction, added to the model's",
        f"friction {numbers(friction.viscous_nms if friction else 0.0, friction.coulomb_nm if friction else 0.0)}",
        "# form, amplitude (N.m), start (s), duration (s), decay (1/s), frequency (rad/s); t absolute",
        f"disturbance {d.form} {numbers(d.amplitude_nm, d.start_s, d.duration_s, d.decay_1_s, d.frequency_rad_s)}"
        if d is not None else "disturbance none",
        *(f"file {digest} {name}" for name, digest in sorted(manifest.files.items())),
    ]
    return "\n".join(lines) + "\n"


def stage_resources(target: str | os.PathLike, scenario: Scenario = Scenario(), robot_dir: str | os.PathLike | None = None,
                    plant_effects_only: bool = False) -> FmuManifest:
    """Write an FMU's model folder into `target` and return its manifest (not yet written).

    The plant is built once from the copies (deltasim's `DeltaPlant`, started at home), so a
    model or scenario the FMU could not run is an error here rather than in the importing tool.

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
    if hash_model_folder(target / MODEL_FOLDER) != files:
        raise ConfigError(f"{model_dir} changed while it was copied into the FMU; export again")
    manifest = FmuManifest(
        deltasim_version=__version__, geometry=geometry.to_dict(), scenario=plant_scenario.to_dict(), start_position_mm=_home_mm(geometry),
        files=files, robot=robot, left_to_controller=left, exported_scenario=scenario.condition,
    )
    _check_plant(target / MODEL_FOLDER, geometry, plant_scenario, manifest.start_position_mm)
    return manifest


def _check_plant(model: Path, geometry: DeltaGeometry, scenario: Scenario, start_mm: tuple[float, float, float]) -> None:
    import numpy as np

    from deltasim.plant import plant_for

    try:
        plant_for(scenario, geometry, model_dir=model).reset(np.array(start_mm) / 1e3)
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"the exported plant does not start: {type(exc).__name__}: {exc}") from None


def model_description(manifest: FmuManifest, guid: str) -> bytes:
    """``modelDescription.xml`` (FMI 2.0 co-simulation) of the exported plant."""
    scenario = Scenario.from_dict(manifest.scenario)
    root = Element("fmiModelDescription", {
        "fmiVersion": "2.0", "modelName": MODEL_IDENTIFIER, "guid": guid, "version": __version__, "author": "the deltasim authors",
        "license": "MIT (deltasim); MuJoCo: Apache-2.0", "generationTool": f"deltasim {__version__} export-fmu",
        "variableNamingConvention": "structured", "numberOfEventIndicators": "0",
        "description": ("The 3-DOF delta robot of Angel & Viola (2018) simulated by deltasim's MuJoCo plant, in C on MuJoCo's C library: "
                        "motor torques in; joint angles, velocities and platform position out. MuJoCo steps at 1 ms; communication "
                        f"steps are whole multiples of 1 ms. Plant effects inside: {scenario.describe()}."),
    })
    SubElement(root, "CoSimulation", {
        "modelIdentifier": MODEL_IDENTIFIER, "needsExecutionTool": "false", "canHandleVariableCommunicationStepSize": "true",
        "canInterpolateInputs": "false", "maxOutputDerivativeOrder": "0", "canRunAsynchronuously": "false",
        "canBeInstantiatedOnlyOncePerProcess": "false", "canNotUseMemoryManagementFunctions": "true",
        "canGetAndSetFMUstate": "true", "canSerializeFMUstate": "true", "providesDirectionalDerivative": "false",
    })
    units = SubElement(root, "UnitDefinitions")
    for name, base in UNITS.items():
        SubElement(SubElement(units, "Unit", name=name), "BaseUnit", {k: f"{v:.17g}" for k, v in base.items()})
    SubElement(root, "DefaultExperiment", startTime="0.0", stepSize="0.001")
    variables = SubElement(root, "ModelVariables")
    start = {**{f"start_position[{i + 1}]": v for i, v in enumerate(manifest.start_position_mm)}, "payload_mass": scenario.plant_payload_kg}
    for reference, v in enumerate(VARIABLES):
        attributes = {"name": v.name, "valueReference": str(reference), "description": v.description, "causality": v.causality}
        real: dict[str, str] = {"unit": v.unit} if v.unit else {}
        if v.causality == "parameter":
            attributes.update(variability="fixed", initial="exact")
            real["start"] = _number(start[v.name]).removesuffix(".0")
        elif v.causality == "input":
            attributes["variability"] = "continuous"
            real["start"] = "0"
        else:
            attributes.update(variability="continuous", initial="calculated")
        SubElement(SubElement(variables, "ScalarVariable", attributes), "Real", real)
    structure = SubElement(root, "ModelStructure")
    outputs = SubElement(structure, "Outputs")
    initial = SubElement(structure, "InitialUnknowns")
    for reference, v in enumerate(VARIABLES):
        if v.causality == "output":  # no direct feedthrough: the outputs are the state at the communication point
            SubElement(outputs, "Unknown", index=str(reference + 1), dependencies="")
            SubElement(initial, "Unknown", index=str(reference + 1))
    indent(root)
    return b'<?xml version="1.0" encoding="UTF-8"?>\n' + tostring(root, encoding="unicode").encode() + b"\n"


def _guid(manifest: FmuManifest) -> str:
    """A GUID from the content: the model description (with a placeholder GUID), the slave's
    configuration and the model files' digests."""
    digest = hashlib.sha256()
    digest.update(model_description(manifest, _GUID_PLACEHOLDER))
    digest.update(_config_text(manifest, _GUID_PLACEHOLDER).encode())
    h = digest.hexdigest()
    return f"{{{h[0:8]}-{h[8:12]}-{h[12:16]}-{h[16:20]}-{h[20:32]}}}"


def _write_archive(dest: Path, entries: list[tuple[str, bytes | Path]]) -> None:
    with zipfile.ZipFile(dest, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=9) as archive:
        for name, content in entries:
            info = zipfile.ZipInfo(name, date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = (0o755 if name.startswith("binaries/") else 0o644) << 16
            data = content.read_bytes() if isinstance(content, Path) else content
            archive.writestr(info, data, compress_type=zipfile.ZIP_DEFLATED, compresslevel=9)


def export_fmu(out: str | os.PathLike, scenario: Scenario = Scenario(), robot_dir: str | os.PathLike | None = None,
               plant_effects_only: bool = False, slave: CompiledSlave | None = None,
               win64_mujoco: str | os.PathLike | None = None) -> ExportedFmu:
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
    slave
        The compiled slave (default `compiled_slave`: from the cache, or compiled now).
    win64_mujoco
        MuJoCo's Windows wheel (``mujoco-core``, ``win_amd64``, the installed version) to add
        ``binaries/win64`` from (`compiled_win64_slave`); None: Linux only.

    Raises
    ------
    ConfigError
        If `out` is not a ``.fmu`` path, there is no C compiler (or, for win64, no mingw-w64 or
        not the right wheel), or `stage_resources` refuses.
    FileAccessError
        If `out` cannot be written.
    """
    out = Path(out)
    if out.suffix.lower() != ".fmu":
        raise ConfigError(f"--out {out}: an FMU file name ends in .fmu")
    if out.is_dir():
        raise ConfigError(f"--out {out} is a folder; name the .fmu file to write")
    slave = slave or compiled_slave()
    windows = compiled_win64_slave(win64_mujoco) if win64_mujoco is not None else None
    requirements = platform_requirements([slave.slave, slave.mujoco])
    check_destination(out, what="--out")
    with user_file(out.parent, "write the FMU into"):
        out.parent.mkdir(parents=True, exist_ok=True)
    # Staged beside the FMU (hidden), never in the system temp folder: nothing outside the folder
    # the user named, and what a killed export leaves is next to its output.
    with user_file(out.parent, "write the FMU into"), \
            tempfile.TemporaryDirectory(prefix=f".{out.stem}.", suffix=".tmp-stage", dir=out.parent) as scratch:
        stage = Path(scratch)
        manifest = stage_resources(stage, scenario, robot_dir, plant_effects_only)
        import mujoco

        manifest = FmuManifest(**{**manifest.__dict__, "notes": {
            "platforms": [PLATFORM, *(["win64"] if windows else [])], "mujoco": mujoco.__version__, "compiler": slave.compiler,
            **({"win64_compiler": windows.compiler} if windows else {}),
            "needs": {name: f">= {version}" for name, version in requirements.items()}}})
        guid = _guid(manifest)
        model = stage / MODEL_FOLDER
        entries: list[tuple[str, bytes | Path]] = [
            ("modelDescription.xml", model_description(manifest, guid)),
            (f"binaries/{PLATFORM}/{MODEL_IDENTIFIER}.so", slave.slave),
            (f"binaries/{PLATFORM}/{slave.mujoco.name}", slave.mujoco),
            *([("binaries/win64/deltasim_plant.dll", windows.slave), ("binaries/win64/mujoco.dll", windows.mujoco)] if windows else []),
            (f"resources/{CONFIG_FILE}", _config_text(manifest, guid).encode()),
            (f"resources/{MANIFEST_FILE}", (json.dumps(manifest.to_dict(), indent=2) + "\n").encode()),
            *((f"resources/{MODEL_FOLDER}/{name}", model / name) for name in sorted(manifest.files)),
        ]
        with publishing(out, "write the FMU") as partial:
            _write_archive(partial, entries)
    return ExportedFmu(out, manifest, out.stat().st_size, guid, requirements)
