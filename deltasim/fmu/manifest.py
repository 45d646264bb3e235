"""What an exported FMU carries besides its code: the robot's model files and ``deltasim_fmu.json``.

The manifest records what the plant inside the FMU is — the deltasim version that exported it, the
robot's geometry and model files (each with its sha256), the plant-side scenario, the default
start position, the platform its binaries need — and what was left to the importing controller.
It is for people and tools (`read_manifest`); the C slave reads the same facts from
``deltasim_plant.cfg`` (`deltasim.fmu.build`) and checks the model files' sha256 itself.

Standard library only (plus deltasim's own errors).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from deltasim.config import read_capped
from deltasim.errors import ConfigError

__all__ = [
    "FORMAT",
    "MANIFEST_FILE",
    "MAX_MODEL_BYTES",
    "MODEL_FOLDER",
    "FmuManifest",
    "FmuResourceError",
    "hash_model_folder",
    "model_digest",
    "read_manifest",
]

FORMAT = "deltasim-fmu/1"
MANIFEST_FILE = "deltasim_fmu.json"
"""In the FMU's ``resources/``."""
MODEL_FOLDER = "model"
"""The robot's model folder (``scene.xml``, ``delta.xml``, ``assets/``...) in ``resources/``."""
MAX_MODEL_BYTES = 256 * 2**20
"""Largest model folder an FMU carries (CAD meshes included)."""
MAX_MANIFEST_BYTES = 2**20


class FmuResourceError(ConfigError):
    """An FMU whose resources are missing or altered."""


def _sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def hash_model_folder(folder: str | os.PathLike) -> dict[str, str]:
    """sha256 of every file under a model folder, by POSIX path relative to it (sorted).

    Raises
    ------
    ConfigError
        If the folder has no ``scene.xml``, holds a link or more than `MAX_MODEL_BYTES`.
    """
    root = Path(folder)
    if not (root / "scene.xml").is_file():
        raise ConfigError(f"{root}: not a model folder (no scene.xml)")
    files: dict[str, str] = {}
    total = 0
    for path in sorted(root.rglob("*")):
        if "__pycache__" in path.parts or path.is_dir():
            continue
        if path.is_symlink() or not path.is_file():
            raise ConfigError(f"{path}: a model folder for an FMU holds regular files only")
        total += path.stat().st_size
        if total > MAX_MODEL_BYTES:
            raise ConfigError(f"{root}: more than {MAX_MODEL_BYTES // 2**20} MiB of model files; an FMU carries at most that")
        files[path.relative_to(root).as_posix()] = _sha256_file(path)
    return files


def model_digest(files: dict[str, str]) -> str:
    """One sha256 over a model folder's file list and digests: the model's identity in logs and checks."""
    text = "\n".join(f"{name} {digest}" for name, digest in sorted(files.items()))
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True)
class FmuManifest:
    """The contents of ``deltasim_fmu.json``."""

    deltasim_version: str
    geometry: dict
    """`DeltaGeometry.to_dict` of the robot."""
    scenario: dict
    """`Scenario.to_dict` of the plant-side effects the FMU applies (payload, disturbance, friction)."""
    start_position_mm: tuple[float, float, float]
    """Default of the ``start_position`` parameters (the robot's home)."""
    files: dict[str, str]
    """Model files (relative to `MODEL_FOLDER`) -> sha256."""
    robot: dict | None = None
    """Name and hash of the robot folder the model came from (``robot.json``), None for the built-in robot."""
    left_to_controller: tuple[str, ...] = ()
    """Effects of the exported scenario the FMU does not apply (sensor, actuator, controller side)."""
    physics_step_s: float = 0.001
    exported_scenario: str = ""
    """Name of the scenario the FMU was exported with."""
    notes: dict[str, Any] = field(default_factory=dict)

    @property
    def model_sha256(self) -> str:
        return model_digest(self.files)

    def to_dict(self) -> dict:
        return {
            "format": FORMAT, "deltasim_version": self.deltasim_version, "geometry": self.geometry,
            "scenario": self.scenario, "exported_scenario": self.exported_scenario,
            "start_position_mm": list(self.start_position_mm), "files": dict(sorted(self.files.items())),
            "model_sha256": self.model_sha256, "robot": self.robot, "left_to_controller": list(self.left_to_controller),
            "physics_step_s": self.physics_step_s, "notes": self.notes,
        }

    @classmethod
    def from_dict(cls, data: Any, where: str) -> FmuManifest:
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise FmuResourceError(f"{where}: not a {FORMAT} manifest")
        try:
            start = tuple(float(v) for v in data["start_position_mm"])
            if len(start) != 3:
                raise ValueError("start_position_mm must hold three numbers")
            manifest = cls(
                deltasim_version=str(data["deltasim_version"]), geometry=dict(data["geometry"]), scenario=dict(data["scenario"]),
                start_position_mm=start, files={str(k): str(v) for k, v in dict(data["files"]).items()},
                robot=data.get("robot"), left_to_controller=tuple(data.get("left_to_controller", ())),
                physics_step_s=float(data.get("physics_step_s", 0.001)), exported_scenario=str(data.get("exported_scenario", "")),
                notes=dict(data.get("notes", {})),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise FmuResourceError(f"{where}: malformed manifest: {exc}") from None
        if data.get("model_sha256") != manifest.model_sha256:
            raise FmuResourceError(f"{where}: the file list does not match its model_sha256 (the manifest was edited)")
        return manifest


def read_manifest(resources: str | os.PathLike) -> FmuManifest:
    """Read and check an FMU's manifest and model files in its (extracted) ``resources`` folder.

    Raises
    ------
    FmuResourceError
        If the manifest or a model file is missing or altered (the message says which file and
        what to do).
    """
    root = Path(resources)
    path = root / MANIFEST_FILE
    if not path.is_file():
        raise FmuResourceError(f"the FMU's resources lack {MANIFEST_FILE} (looked in {root}): the FMU is damaged; export it again "
                               "with 'deltasim export-fmu'")
    try:
        data = json.loads(read_capped(path, MAX_MANIFEST_BYTES, "FMU manifest", FmuResourceError).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FmuResourceError(f"{path}: not readable as JSON: {exc}") from None
    manifest = FmuManifest.from_dict(data, str(path))
    model = root / MODEL_FOLDER
    for name, digest in manifest.files.items():
        file = model / name
        if not file.is_file():
            raise FmuResourceError(f"the FMU's resource {MODEL_FOLDER}/{name} is missing (looked in {model}): the FMU is damaged; "
                                   "export it again with 'deltasim export-fmu'")
        if _sha256_file(file) != digest:
            raise FmuResourceError(f"the FMU's resource {MODEL_FOLDER}/{name} differs from the exported one (sha256 mismatch): "
                                   "the FMU was altered; export it again with 'deltasim export-fmu'")
    return manifest
