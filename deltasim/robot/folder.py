"""A built robot folder read back at run time (standard library and numpy only: no trimesh, no MuJoCo).

``robot.json`` is the folder's machine-readable identity: the resolved geometry, the links' mass
properties, the lumped parameters, the source description, the sha256 of every model file, and a
hash of all of it. `load_robot_folder` refuses a folder whose files no longer match it;
`robot_of_run` finds the robot a logged run was made on.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from deltasim.config import read_capped
from deltasim.errors import GeometryError, LogError, user_file
from deltasim.geometry import DeltaGeometry
from deltasim.robot.description import MAX_DESCRIPTION_BYTES

FOLDER_FORMAT = "deltasim-robot/1"
"""The ``format`` of a robot folder's ``robot.json``."""


IDENTITY_FILE = "robot.json"


README_FILE = "README.md"


FOLDER_FILES = ("delta.xml", "scene.xml", "assets/base.stl", "assets/arm.stl", "assets/rod.stl", "assets/platform.stl")
"""The model files of a robot folder (what MuJoCo loads), hashed in ``robot.json``."""


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _canonical(doc: Any) -> bytes:
    return json.dumps(doc, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False).encode()


def identity_hash(identity: dict) -> str:
    """The hash of a robot folder's identity: sha256 of its canonical JSON without the ``hash`` key."""
    return "sha256:" + sha256_hex(_canonical({k: v for k, v in identity.items() if k != "hash"}))


@dataclass(frozen=True, eq=False)
class RobotFolder:
    """A built robot folder, checked against its ``robot.json``."""

    path: Path
    name: str
    hash: str
    geometry: DeltaGeometry
    identity: dict
    """``robot.json`` as read."""


def load_robot_folder(path: str | os.PathLike) -> RobotFolder:
    """Read a robot folder's identity and check that its model files are the ones it records.

    Raises
    ------
    GeometryError
        If ``robot.json`` is missing, malformed, of another format, edited after the build (its
        hash does not match), or a model file differs from its recorded sha256.
    """
    folder = Path(path)
    if not (folder / IDENTITY_FILE).is_file():
        raise GeometryError(f"{folder}: not a robot folder (no {IDENTITY_FILE}; build one with 'deltasim model --geometry ROBOT.json --out DIR')")
    try:
        identity = json.loads(read_capped(folder / IDENTITY_FILE, MAX_DESCRIPTION_BYTES, IDENTITY_FILE, GeometryError).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise GeometryError(f"{folder / IDENTITY_FILE}: not valid JSON: {exc}") from None
    except RecursionError:
        raise GeometryError(f"{folder / IDENTITY_FILE}: nested too deeply to be a robot identity") from None
    if not isinstance(identity, dict) or identity.get("format") != FOLDER_FORMAT:
        raise GeometryError(f"{folder / IDENTITY_FILE}: not a {FOLDER_FORMAT} identity file")
    try:
        recorded, computed = identity["hash"], identity_hash(identity)
        files = identity["files"]
        geometry = DeltaGeometry.from_dict(identity["geometry"])
    except (KeyError, TypeError, ValueError) as exc:
        raise GeometryError(f"{folder / IDENTITY_FILE}: malformed: {exc}") from None
    if recorded != computed:
        raise GeometryError(f"{folder / IDENTITY_FILE} was edited after the build (hash {computed} != recorded {recorded}): rebuild the folder with 'deltasim model'")
    for name in FOLDER_FILES:
        file = folder / name
        if not file.is_file():
            raise GeometryError(f"{folder}: {name} is missing: rebuild the folder with 'deltasim model'")
        with user_file(file, "read"):
            digest = sha256_hex(file.read_bytes())
        if digest != files.get(name):
            raise GeometryError(f"{file} differs from what {IDENTITY_FILE} records: rebuild the folder with 'deltasim model'")
    return RobotFolder(folder, str(identity["name"]), str(recorded), geometry, identity)


@functools.lru_cache(maxsize=16)
def _cached_folder(path: str, mtime_ns: int) -> RobotFolder:
    return load_robot_folder(path)


def robot_folder(path: str | os.PathLike | None = None) -> RobotFolder:
    """The robot folder at `path` (None: the authors' delta shipped with deltasim), read and checked
    once per process while ``robot.json`` is unchanged."""
    from deltasim.resources import model_dir

    folder = Path(model_dir() if path is None else path)
    identity = folder / IDENTITY_FILE
    try:
        mtime = identity.stat().st_mtime_ns
    except OSError:
        mtime = 0  # load_robot_folder says what is wrong
    return _cached_folder(str(folder), mtime)


def is_authors_robot(folder: RobotFolder) -> bool:
    """True for the authors' prototype (the robot the authors' θ was identified on)."""
    return folder.hash == robot_folder(None).hash


def robot_of_run(metadata: Any, robot_dir: str | os.PathLike | None = None, where: str = "log") -> RobotFolder:
    """The robot a logged run was made on, from its metadata's ``robot`` record (name, hash, path).

    With `robot_dir` given, that folder, which must be the recorded robot. Without it, the folder
    the log names, checked against its hash; logs that name no folder (the authors' delta, or
    written before robots were recorded) are the authors' delta.

    Raises
    ------
    LogError
        If the log's robot is not where it names, or has changed, or `robot_dir` is another robot.
    """
    recorded = metadata.get("robot") if isinstance(metadata, dict) else None
    recorded = recorded if isinstance(recorded, dict) else {}
    name, digest, path = recorded.get("name", "?"), recorded.get("hash"), recorded.get("path")
    if robot_dir is not None:
        folder = robot_folder(robot_dir)
        if digest is not None and folder.hash != digest:
            raise LogError(f"{where} was made on robot {name!r} (hash {digest[:12]}), not on {folder.name!r} in {robot_dir}")
        return folder
    if path is None:
        shipped = robot_folder(None)
        if digest is not None and digest != shipped.hash:
            raise LogError(f"{where} was made on robot {name!r} (hash {digest[:12]}), which it does not locate: pass --robot DIR")
        return shipped
    try:
        folder = robot_folder(path)
    except (GeometryError, OSError) as exc:
        raise LogError(f"{where} was made on robot {name!r} in {path}, which cannot be read ({str(exc).splitlines()[0]}): "
                       "pass --robot DIR") from None
    if digest is not None and folder.hash != digest:
        raise LogError(f"{where} was made on robot {name!r} in {path}, which has changed since (hash {folder.hash[:12]}, "
                       f"the log's {digest[:12]}): pass --robot DIR")
    return folder
