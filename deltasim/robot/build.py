"""Building a robot folder from a description (build time: trimesh, MuJoCo), atomically.

`write_robot_folder` (``deltasim model --geometry ROBOT.json --out DIR``) writes, in the menagerie
layout, ``delta.xml``, ``scene.xml``, ``assets/``, a README with the derived facts, and
``robot.json`` (`deltasim.robot.folder`). The same description gives the same bytes; writing is
atomic (a temporary folder next to the target, renamed when complete) and never replaces a
different robot unless asked to.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from deltasim.config import read_capped
from deltasim.errors import FileAccessError, GeometryError, user_file
from deltasim.robot.description import MAX_DESCRIPTION_BYTES, RobotDescription
from deltasim.robot.folder import FOLDER_FILES, FOLDER_FORMAT, IDENTITY_FILE, README_FILE, identity_hash, sha256_hex
from deltasim.robot.readme import HoldingTorque, readme_text
from deltasim.robot.workspace import workspace_envelope

if TYPE_CHECKING:
    from deltasim.dynamics import LumpedParameters, MassProperties


def _flat(value: Any) -> bool:
    return not isinstance(value, dict | list) or (isinstance(value, list) and all(not isinstance(v, dict | list) for v in value))


def _json_text(value: Any, indent: int = 0) -> str:
    """Indented JSON with lists of numbers (and lists of points) on one line."""
    pad = " " * indent
    if isinstance(value, dict) and value:
        items = [f"{pad}  {json.dumps(k, ensure_ascii=False)}: {_json_text(v, indent + 2)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(value, list) and not all(_flat(v) for v in value):
        return "[\n" + ",\n".join(f"{pad}  {_json_text(v, indent + 2)}" for v in value) + "\n" + pad + "]"
    return json.dumps(value, ensure_ascii=False, allow_nan=False, separators=(", ", ": "))


def _mass_properties_doc(props: MassProperties, volume_m3: float | None = None) -> dict:
    doc = {"mass_kg": props.mass_kg, "com_m": list(props.com_m), "inertia_kgm2": list(props.inertia_kgm2)}
    if volume_m3 is not None:
        doc["volume_m3"] = float(f"{volume_m3:.12g}")
    return doc


def _identity(description: RobotDescription, links: dict[str, MassProperties], lumped: LumpedParameters, files: dict[str, bytes]) -> dict:
    source: dict[str, Any] = {"kind": description.kind, "description": description.document}
    if description.links is not None:
        source["meshes"] = {k: {"file": link.file, "sha256": link.sha256} for k, link in description.links.items()}
    volumes = {k: link.volume_m3 for k, link in (description.links or {}).items()}
    identity = {
        "format": FOLDER_FORMAT,
        "name": description.name,
        "hash": "",
        "geometry": description.geometry.to_dict(),
        "links": {k: _mass_properties_doc(p, volumes.get(k)) for k, p in links.items()},
        "lumped_parameters": {k: float(f"{v:.12g}") for k, v in dataclasses.asdict(lumped).items()},
        "source": source,
        "files": {name: sha256_hex(files[name]) for name in FOLDER_FILES},
    }
    identity = json.loads(json.dumps(identity))  # tuples become lists: the form robot.json reads back as
    identity["hash"] = identity_hash(identity)
    return identity


def build_robot_files(description: RobotDescription, scratch: str | os.PathLike | None = None) -> dict[str, bytes]:
    """Every file of the robot folder by relative path, deterministic for a description.

    The model files are compiled by MuJoCo and balanced statically (the README's holding torque is
    MuJoCo's, and a model that does not compile or close its loops fails here rather than at run
    time): from `scratch`, where they are written first, or from memory (`scratch` None: nothing
    is written anywhere).
    """
    from deltasim import modelgen
    from deltasim.plant import DeltaPlant

    g = description.geometry
    meshes = description.meshes()
    from deltasim.dynamics import MassProperties, lumped_parameters_from
    from deltasim.robot.links import resolve_links

    resolved = resolve_links(g, description.link_specs or {}, modelgen.link_mass_properties(g, meshes))
    files = modelgen.model_files(g, meshes, description.name, resolved.inertials)
    # the mass properties as the MJCF states them (9 significant digits), and the lumped parameters
    # from those: what run time reads back from the compiled model
    links = {kind: MassProperties(modelgen.as_written(p.mass_kg), tuple(modelgen.as_written(v) for v in p.com_m),  # type: ignore[arg-type]
                                  tuple(modelgen.as_written(v) for v in p.inertia_kgm2))  # type: ignore[arg-type]
             for kind, p in resolved.inertials.items()}
    lumped = lumped_parameters_from(g, links)
    if scratch is None:
        plant = DeltaPlant(g, model_files=files)
    else:
        folder = Path(scratch)
        for name, content in files.items():
            (folder / name).parent.mkdir(parents=True, exist_ok=True)
            (folder / name).write_bytes(content)
        plant = DeltaPlant(g, model_dir=folder)
    home = np.array(g.home_position_m)
    tau = plant.holding_torque_nm(home)
    closure = plant.loop_closure_error_m()
    if plant.last_static_residual > 1e-6 or closure > 1e-9:  # a builder bug, not bad input
        raise RuntimeError(f"built model does not balance at home (residual {plant.last_static_residual:.3g}, closure {closure:.3g} m)")
    holding = HoldingTorque((float(home[0]), float(home[1]), float(home[2])), (float(tau[0]), float(tau[1]), float(tau[2])), closure)
    identity = _identity(description, links, lumped, files)
    files[IDENTITY_FILE] = (_json_text(identity) + "\n").encode()
    files[README_FILE] = readme_text(description, identity, links, lumped, holding, workspace_envelope(g), resolved.notes).encode()
    return files


@dataclass(frozen=True)
class WrittenRobot:
    """Where `write_robot_folder` put a robot, its hash, and whether anything changed."""

    path: Path
    name: str
    hash: str
    status: str
    """``written`` (a new folder), ``replaced`` (another robot was there), ``updated`` (the same
    robot, some file rewritten) or ``unchanged``."""


def _existing_hash(folder: Path) -> str | None:
    try:
        doc = json.loads(read_capped(folder / IDENTITY_FILE, MAX_DESCRIPTION_BYTES, IDENTITY_FILE, GeometryError))
        return str(doc["hash"]) if isinstance(doc, dict) and "hash" in doc else None
    except (FileAccessError, GeometryError, ValueError, RecursionError):
        return None


def _foreign_files(folder: Path) -> list[str]:
    """Files in `folder` that a robot folder does not have."""
    known = {*FOLDER_FILES, IDENTITY_FILE, README_FILE}
    found = []
    for path in sorted(folder.rglob("*")):
        relative = path.relative_to(folder).as_posix()
        if path.is_dir() and relative == "assets":
            continue
        if relative not in known:
            found.append(relative)
    return found


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_robot_folder(description: RobotDescription, out: str | os.PathLike, replace: bool = False) -> WrittenRobot:
    """Build `description`'s robot folder at `out`, atomically.

    Everything is written into a temporary folder next to `out` and renamed into place when
    complete. An existing `out` is left alone when it already holds this robot byte for byte,
    updated when it holds the same robot (same hash), and otherwise refused unless `replace` —
    and even then only if it holds nothing but a robot folder's files.

    Raises
    ------
    FileAccessError
        If `out` holds another robot (without `replace`) or other files, or cannot be written.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FileAccessError(f"cannot write the robot folder {out}: it exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        foreign = _foreign_files(out)
        if foreign:
            raise FileAccessError(f"cannot write the robot folder {out}: it holds files a robot folder does not ({', '.join(foreign[:3])}"
                                  f"{', ...' if len(foreign) > 3 else ''}); choose an empty or new folder")
    parent = out.parent
    files = build_robot_files(description)  # compiled and checked in memory: nothing is written until it is whole
    with user_file(parent, "create the folder"):
        parent.mkdir(parents=True, exist_ok=True)
    with user_file(parent, "write into"):
        scratch = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=parent))
    try:
        identity_hash_ = json.loads(files[IDENTITY_FILE])["hash"]
        status = "written"
        if out.is_dir() and any(out.iterdir()):
            existing = _existing_hash(out)
            if existing == identity_hash_:
                with user_file(out, "read"):
                    same = all((out / n).is_file() and (out / n).read_bytes() == c for n, c in files.items()) and not _foreign_files(out)
                if same:
                    return WrittenRobot(out, description.name, identity_hash_, "unchanged")
                status = "updated"
            elif not replace:
                what = f"robot {existing}" if existing else "a robot folder without robot.json"
                raise FileAccessError(f"cannot write the robot folder {out}: it holds another robot ({what}); "
                                      "choose another --out, or pass --replace to replace it")
            else:
                status = "replaced"
        with user_file(out, "write the robot folder"):
            for name, content in files.items():
                (scratch / name).parent.mkdir(parents=True, exist_ok=True)
                (scratch / name).write_bytes(content)
            mode = 0o777 & ~_umask()
            os.chmod(scratch, mode)
            os.chmod(scratch / "assets", mode)
        with user_file(out, "write"):
            if out.is_dir():
                old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=parent))
                os.replace(out, old / "robot")
                os.replace(scratch, out)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(scratch, out)
        return WrittenRobot(out, description.name, identity_hash_, status)
    finally:
        if scratch.exists():
            shutil.rmtree(scratch, ignore_errors=True)
