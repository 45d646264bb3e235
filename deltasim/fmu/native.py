"""The FMU's C slave: its source in the package, compiled with the system C compiler, cached.

``native/deltasim_plant.c`` is the plant on MuJoCo's C API, with the FMI 2.0 headers it includes
(``native/fmi2/``, their provenance beside them). `compiled_slave` compiles it against the
headers and the shared library the installed ``mujoco`` wheel ships, once per source, compiler
and MuJoCo (the cache key hashes them), into the user's cache folder (``$XDG_CACHE_HOME/deltasim/fmu``
or ``~/.cache/deltasim/fmu``), written under a temporary name and renamed when complete.

The binary links MuJoCo's library by its file name and finds it in its own folder (rpath
``$ORIGIN``), so an FMU carries both side by side in ``binaries/linux64``. `platform_requirements`
reads what the two need of the importing machine's C library (the GLIBC symbol versions) from
their dynamic symbol tables.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from deltasim.errors import ConfigError

__all__ = ["SOURCE_FILES", "CompiledSlave", "cache_folder", "compiled_slave", "find_compiler", "mujoco_library", "platform_requirements"]

SOURCE_FILES = ("deltasim_plant.c", "fmi2/fmi2Functions.h", "fmi2/fmi2FunctionTypes.h", "fmi2/fmi2TypesPlatform.h")
"""The slave's source, relative to ``deltasim/fmu/native``."""
FLAGS = ("-std=c11", "-O2", "-fPIC", "-shared", "-fvisibility=hidden", "-Wall", "-Wl,--no-undefined", "-Wl,-rpath,$ORIGIN")
SLAVE_FILE = "deltasim_plant.so"


@dataclass(frozen=True)
class CompiledSlave:
    """The slave's binary and the MuJoCo library it links (to go side by side in an FMU)."""

    slave: Path
    mujoco: Path
    """MuJoCo's shared library, by the file name the slave needs (``libmujoco.so.X.Y.Z``)."""
    compiler: str
    """The compiler's first ``--version`` line."""


def _native_folder() -> Path:
    return Path(str(resources.files("deltasim.fmu") / "native"))


def find_compiler() -> str:
    """The C compiler to use: ``$CC``, else ``cc``, ``gcc`` or ``clang`` on the PATH.

    Raises
    ------
    ConfigError
        If there is none (one line saying what to install).
    """
    wanted = os.environ.get("CC")
    for name in ([wanted] if wanted else ["cc", "gcc", "clang"]):
        found = shutil.which(name)
        if found:
            return found
    raise ConfigError(f"exporting an FMU compiles its C plant, and {'CC=' + wanted + ' is not' if wanted else 'no C compiler is'} "
                      "on the PATH: install one (Debian/Ubuntu: apt-get install gcc; Fedora: dnf install gcc) or set CC")


def mujoco_library() -> tuple[Path, Path]:
    """(include folder, shared library) of the installed ``mujoco`` wheel."""
    import mujoco

    folder = Path(mujoco.__file__).parent
    libraries = sorted(p for p in folder.glob("libmujoco.so*") if p.is_file() and not p.is_symlink())
    include = folder / "include"
    if not libraries or not (include / "mujoco" / "mujoco.h").is_file():
        raise ConfigError(f"the mujoco package in {folder} has no C library and headers (libmujoco.so*, include/mujoco/): "
                          "reinstall it from its wheel (pip install --force-reinstall mujoco)")
    return include, libraries[-1]


def cache_folder() -> Path:
    """Where compiled slaves are kept: ``$XDG_CACHE_HOME/deltasim/fmu`` (default ``~/.cache``)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "deltasim" / "fmu"


def _compiler_version(compiler: str) -> str:
    try:
        proc = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise ConfigError(f"the C compiler {compiler} does not run: {exc}") from None
    return (proc.stdout or proc.stderr).splitlines()[0] if (proc.stdout or proc.stderr) else compiler


def compiled_slave(cache: Path | None = None) -> CompiledSlave:
    """The slave compiled for the installed MuJoCo: from the cache, or compiled now into it.

    Raises
    ------
    ConfigError
        If no C compiler is found, or the compilation fails (its first error line).
    """
    compiler = find_compiler()
    include, library = mujoco_library()
    version = _compiler_version(compiler)
    native = _native_folder()
    digest = hashlib.sha256()
    for name in SOURCE_FILES:
        digest.update(name.encode() + b"\0" + (native / name).read_bytes() + b"\0")
    for part in (version, library.name, hashlib.sha256(library.read_bytes()).hexdigest(), " ".join(FLAGS)):
        digest.update(part.encode() + b"\0")
    folder = (cache or cache_folder()) / digest.hexdigest()[:24]
    slave = folder / SLAVE_FILE
    if not slave.is_file():
        try:
            folder.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"cannot create the FMU cache folder {folder.parent}: {exc.strerror}") from None
        with tempfile.TemporaryDirectory(prefix=".build-", dir=folder.parent) as scratch:
            built = Path(scratch) / SLAVE_FILE
            command = [compiler, *FLAGS, f"-I{native / 'fmi2'}", f"-I{include}", str(native / "deltasim_plant.c"), "-o", str(built),
                       f"-L{library.parent}", f"-l:{library.name}", "-lm"]
            proc = subprocess.run(command, capture_output=True, text=True, timeout=300)
            if proc.returncode != 0:
                errors = [line for line in proc.stderr.splitlines() if "error" in line] or proc.stderr.splitlines() or ["(no output)"]
                raise ConfigError(f"compiling the FMU's C plant with {compiler} failed: {errors[0]}")
            staged = Path(scratch) / "complete"
            staged.mkdir()
            shutil.move(built, staged / SLAVE_FILE)
            try:
                os.replace(staged, folder)  # atomic: a folder is there whole or not at all
            except OSError:
                if not slave.is_file():  # not another exporter finishing first
                    raise
    return CompiledSlave(slave, library, version)


def platform_requirements(binaries: list[Path]) -> dict[str, str]:
    """The newest symbol versions the binaries need of the system libraries (``GLIBC``,
    ``GLIBCXX``...), from their dynamic symbol tables (``objdump -T``); empty without objdump."""
    objdump = shutil.which("objdump")
    if objdump is None:
        return {}
    newest: dict[str, tuple[int, ...]] = {}
    for binary in binaries:
        proc = subprocess.run([objdump, "-T", str(binary)], capture_output=True, text=True, timeout=60)
        for library, dotted in re.findall(r"\b(GLIBC|GLIBCXX|CXXABI|GCC)_(\d+(?:\.\d+)*)\b", proc.stdout):
            version = tuple(int(v) for v in dotted.split("."))
            if version > newest.get(library, ()):
                newest[library] = version
    return {library: ".".join(map(str, v)) for library, v in sorted(newest.items())}
