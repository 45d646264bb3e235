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
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from deltasim.errors import ConfigError

__all__ = ["SOURCE_FILES", "WIN64_COMPILER", "CompiledSlave", "cache_folder", "compiled_slave", "compiled_win64_slave", "find_compiler",
           "mujoco_library", "platform_requirements"]

SOURCE_FILES = ("deltasim_plant.c", "fmi2/fmi2Functions.h", "fmi2/fmi2FunctionTypes.h", "fmi2/fmi2TypesPlatform.h")
"""The slave's source, relative to ``deltasim/fmu/native``."""
FLAGS = ("-std=c11", "-O2", "-fPIC", "-shared", "-fvisibility=hidden", "-Wall", "-Wl,--no-undefined", "-Wl,-rpath,$ORIGIN")
WIN64_FLAGS = ("-std=c11", "-O2", "-shared", "-Wall", "-static-libgcc")
SLAVE_FILE = "deltasim_plant.so"
WIN64_SLAVE_FILE = "deltasim_plant.dll"
WIN64_COMPILER = "x86_64-w64-mingw32-gcc"
"""mingw-w64's cross compiler (Debian: gcc-mingw-w64-x86-64); ``$CC_WIN64`` overrides it."""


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


def _digest(parts: list[bytes]) -> str:
    digest = hashlib.sha256()
    native = _native_folder()
    for name in SOURCE_FILES:
        digest.update(name.encode() + b"\0" + (native / name).read_bytes() + b"\0")
    for part in parts:
        digest.update(part + b"\0")
    return digest.hexdigest()[:24]


def _build_into_cache(folder: Path, file_name: str, command_for: Callable[[Path], list[str]], compiler: str,
                      extra: dict[str, bytes] | None = None) -> Path:
    """Compile into `folder` (a cache entry) unless it is there; the entry appears whole or not at all."""
    target = folder / file_name
    if target.is_file():
        return target
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create the FMU cache folder {folder.parent}: {exc.strerror}") from None
    with tempfile.TemporaryDirectory(prefix=".build-", dir=folder.parent) as scratch:
        staged = Path(scratch) / "complete"
        staged.mkdir()
        proc = subprocess.run(command_for(staged / file_name), capture_output=True, text=True, timeout=300)
        if proc.returncode != 0:
            errors = [line for line in proc.stderr.splitlines() if "error" in line] or proc.stderr.splitlines() or ["(no output)"]
            raise ConfigError(f"compiling the FMU's C plant with {compiler} failed: {errors[0]}")
        for name, data in (extra or {}).items():
            (staged / name).write_bytes(data)
        try:
            os.replace(staged, folder)  # atomic: a folder is there whole or not at all
        except OSError:
            if not target.is_file():  # not another exporter finishing first
                raise
    return target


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
    key = _digest([version.encode(), library.name.encode(), hashlib.sha256(library.read_bytes()).hexdigest().encode(),
                   " ".join(FLAGS).encode()])

    def command(output: Path) -> list[str]:
        return [compiler, *FLAGS, f"-I{native / 'fmi2'}", f"-I{include}", str(native / "deltasim_plant.c"), "-o", str(output),
                f"-L{library.parent}", f"-l:{library.name}", "-lm"]

    slave = _build_into_cache((cache or cache_folder()) / key, SLAVE_FILE, command, compiler)
    return CompiledSlave(slave, library, version)


def compiled_win64_slave(mujoco_wheel: str | os.PathLike, cache: Path | None = None) -> CompiledSlave:
    """The slave cross-compiled for 64-bit Windows with mingw-w64, beside the ``mujoco.dll`` of
    MuJoCo's Windows wheel (``mujoco-core``, ``win_amd64``, the installed MuJoCo's version).

    Raises
    ------
    ConfigError
        If the cross compiler is missing, the wheel is not MuJoCo's Windows wheel of the installed
        version, or the compilation fails.
    """
    import zipfile

    import mujoco

    wheel = Path(mujoco_wheel)
    match = re.fullmatch(r"mujoco(?:_core)?-([^-]+)-.*-win_amd64\.whl", wheel.name)
    if not wheel.is_file() or match is None:
        raise ConfigError(f"--win64-mujoco {wheel}: not MuJoCo's Windows wheel (get it with: pip download mujoco-core=={mujoco.__version__} "
                          "--platform win_amd64 --only-binary=:all: --no-deps)")
    if match.group(1) != mujoco.__version__:
        raise ConfigError(f"--win64-mujoco {wheel.name} is MuJoCo {match.group(1)}, the installed MuJoCo is {mujoco.__version__}: "
                          "the two platforms' binaries must be the same version")
    try:
        with zipfile.ZipFile(wheel) as archive:
            dll = archive.read("mujoco/mujoco.dll")
    except (OSError, KeyError, zipfile.BadZipFile) as exc:
        raise ConfigError(f"--win64-mujoco {wheel}: cannot read mujoco/mujoco.dll from it ({exc})") from None
    wanted = os.environ.get("CC_WIN64") or WIN64_COMPILER
    compiler = shutil.which(wanted)
    if compiler is None:
        raise ConfigError(f"a win64 FMU binary is cross-compiled with {wanted}, which is not on the PATH: install mingw-w64 "
                          "(Debian/Ubuntu: apt-get install gcc-mingw-w64-x86-64) or set CC_WIN64")
    include, _ = mujoco_library()  # the installed MuJoCo's headers: the same version as the wheel's
    version = _compiler_version(compiler)
    native = _native_folder()
    key = "win64-" + _digest([version.encode(), hashlib.sha256(dll).hexdigest().encode(), " ".join(WIN64_FLAGS).encode()])

    def command(output: Path) -> list[str]:
        return [compiler, *WIN64_FLAGS, f"-I{native / 'fmi2'}", f"-I{include}", str(native / "deltasim_plant.c"), "-o", str(output), "-lm"]

    slave = _build_into_cache((cache or cache_folder()) / key, WIN64_SLAVE_FILE, command, compiler, extra={"mujoco.dll": dll})
    return CompiledSlave(slave, slave.parent / "mujoco.dll", version)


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
