"""The package as a user gets it: a wheel that carries its own files, installed outside the repository.

Ground truth: the wheel's own file list, and the CLI of a fresh virtual environment run from a
folder that is not the repository, where nothing can be found relative to the source tree.

The fresh environment gets the third-party dependencies without downloading them again: a
``.pth`` file in it appends the test interpreter's site-packages to ``sys.path``. Directories
added that way are not scanned for ``.pth`` files, so the editable install of the repository
(activated by a ``.pth`` file in that site-packages) stays inactive there; the tests check that
the ``deltasim`` imported is the one the wheel installed.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

# Costs, measured on 2 cores with other jobs running (≈ 9 s for the module): wheel build 1 s,
# fresh venv 1 s, T1 run and replay 3 s, 2-run batch with its report 4-6 s. Each test states its share.

ROOT = Path(__file__).resolve().parents[1]
BUILD_INPUTS = ("pyproject.toml", "README.md", "LICENSE")  # besides the deltasim/ package
TIMEOUT_S = 180

# Files the program reads at run time; each must be in the wheel (paths inside the wheel).
RUNTIME_FILES = (
    "deltasim/models/delta/scene.xml",
    "deltasim/models/delta/delta.xml",
    "deltasim/models/delta/README.md",
    "deltasim/models/delta/assets/arm.stl",
    "deltasim/models/delta/assets/base.stl",
    "deltasim/models/delta/assets/platform.stl",
    "deltasim/models/delta/assets/rod.stl",
    "deltasim/data/gains/paper.json",
    "deltasim/data/gains/tuned.json",
    "deltasim/data/parameters/physical_T1.json",
    "deltasim/data/parameters/paper_T1.json",
    "deltasim/data/reference/README.md",
    "deltasim/fmu/native/deltasim_plant.c",  # compiled by export-fmu
    "deltasim/fmu/native/fmi2/fmi2Functions.h",
    "deltasim/fmu/native/fmi2/fmi2FunctionTypes.h",
    "deltasim/fmu/native/fmi2/fmi2TypesPlatform.h",
    "deltasim/fmu/native/fmi2/PROVENANCE.md",
    "deltasim/data/reference/authors_theta.csv",
    "deltasim/data/reference/authors_planner_xyz_mm.txt",
    "deltasim/data/reference/authors_planner_joint_rad.txt",
    "deltasim/data/reference/paper_results.csv",
    "deltasim/data/foxglove/FrameTransforms.json",
    "deltasim/data/foxglove/SceneUpdate.json",
    "deltasim/data/foxglove/PosesInFrame.json",
    "deltasim/data/foxglove/sources.json",
    "deltasim/data/trajectories/t3_authors.json",
)


def _run(args, cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(a) for a in args], check=False, cwd=cwd, env=env, capture_output=True, text=True, timeout=TIMEOUT_S)
    assert proc.returncode == 0, f"{' '.join(map(str, args))} exited {proc.returncode}:\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"
    return proc


def _inside(path: Path, folder: Path) -> bool:
    return Path(path).resolve().is_relative_to(folder.resolve())


def _clean_env(venv: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP", "VIRTUAL_ENV")}
    env["PATH"] = os.pathsep.join([str(venv / "bin"), env.get("PATH", "")])
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    env.setdefault("MUJOCO_GL", "egl")
    return env


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """A wheel built offline from a copy of the sources (so the build leaves nothing in the repository)."""
    if not (ROOT / "pyproject.toml").is_file():
        pytest.skip(f"not a source checkout: no pyproject.toml in {ROOT}")
    src = tmp_path_factory.mktemp("src")
    shutil.copytree(ROOT / "deltasim", src / "deltasim", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    for name in BUILD_INPUTS:
        shutil.copy2(ROOT / name, src / name)
    dist = tmp_path_factory.mktemp("dist")
    env = dict(os.environ, PIP_DISABLE_PIP_VERSION_CHECK="1")
    # No build isolation and no index: the build uses this environment's setuptools (the [test]
    # extra pins one recent enough for pyproject.toml) and needs no network.
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "--quiet", "-w", dist, src], cwd=src, env=env)
    wheels = sorted(dist.glob("deltasim-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


@pytest.fixture(scope="module")
def venv(wheel, tmp_path_factory) -> Path:
    """A fresh virtual environment outside the repository with only the wheel installed in it."""
    venv = tmp_path_factory.mktemp("venv")
    assert not _inside(venv, ROOT)
    env = _clean_env(venv)
    _run([sys.executable, "-m", "venv", "--without-pip", venv], cwd=venv, env=env)
    python = venv / "bin" / "python"
    _run([sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "--no-index", "--quiet", wheel], cwd=venv, env=env)
    site_packages = Path(_run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=venv, env=env).stdout.strip())
    assert _inside(site_packages, venv)
    ours = dict.fromkeys([sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]])  # ordered, no repeats
    (site_packages / "_deltasim_test_dependencies.pth").write_text("".join(f"{p}\n" for p in ours))
    return venv


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("elsewhere")
    assert not _inside(work, ROOT)
    return work


@pytest.mark.slow(seconds=1)
def test_wheel_holds_every_file_read_at_run_time(wheel):
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
    missing = [f for f in RUNTIME_FILES if f not in names]
    assert not missing, f"{wheel.name} lacks {missing}"
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names), "LICENSE not in the wheel"
    assert "deltasim/resources.py" in names


@pytest.mark.slow(seconds=3)
def test_pip_resolves_the_wheels_dependencies_and_refuses_python_3_10(wheel, tmp_path):
    """pip's own resolver, without an index (only what this environment holds): the wheel's
    Requires-Dist are all satisfied by the installed packages (nothing but deltasim to install),
    and its Requires-Python refuses 3.10, for which mujoco>=4 has no wheels. (The fresh venv
    below borrows these packages rather than installing them, so this is where pip checks them.)"""
    env = dict(os.environ, PIP_DISABLE_PIP_VERSION_CHECK="1")
    pip = [sys.executable, "-m", "pip", "install", "--dry-run", "--no-index", "--quiet"]
    report = json.loads(_run([*pip, "--report", "-", wheel], cwd=tmp_path, env=env).stdout)
    assert [item["metadata"]["name"] for item in report["install"]] == ["deltasim"]
    assert report["install"][0]["metadata"]["requires_python"] == ">=3.11"
    refused = subprocess.run([str(a) for a in [*pip, "--no-deps", "--python-version", "3.10", "--only-binary=:all:", wheel]],
                             cwd=tmp_path, env=env, capture_output=True, text=True, timeout=TIMEOUT_S)
    assert refused.returncode != 0 and "requires a different Python: 3.10" in refused.stderr


@pytest.mark.slow(seconds=1)
def test_installed_deltasim_is_the_wheel_not_the_repository(venv, workdir):
    probe = (
        "import json, importlib.metadata, deltasim, deltasim.resources as r, deltasim.plant;"
        "print(json.dumps({'file': deltasim.__file__, 'version': deltasim.__version__,"
        " 'metadata_version': importlib.metadata.version('deltasim'),"
        " 'model': str(r.model_dir()), 'gains': str(r.data_path('gains', 'paper.json'))}))"
    )
    found = json.loads(_run([venv / "bin" / "python", "-c", probe], cwd=workdir, env=_clean_env(venv)).stdout)
    for key in ("file", "model", "gains"):
        assert _inside(Path(found[key]), venv), f"{key}: {found[key]} is not in the fresh venv {venv}"
        assert not _inside(Path(found[key]), ROOT), f"{key}: {found[key]} is in the repository"
    assert found["version"] == found["metadata_version"]  # one source: pyproject reads deltasim.__version__


@pytest.mark.slow(seconds=3)
def test_run_and_replay_from_outside_the_repository(venv, workdir):
    out = workdir / "run"
    deltasim = venv / "bin" / "deltasim"
    _run([deltasim, "run", "--traj", "T1", "--ctrl", "fopid", "--out", out, "--quiet"], cwd=workdir, env=_clean_env(venv))
    log = out / "T1_fopid.mcap"
    assert log.is_file() and (out / "T1_fopid.metrics.json").is_file()
    info = _run([deltasim, "replay", log, "--info"], cwd=workdir, env=_clean_env(venv)).stdout
    assert "complete" in info and "/scene" in info, info


@pytest.mark.slow(seconds=5)
def test_batch_from_outside_the_repository(venv, workdir):
    out = workdir / "batch"
    _run([venv / "bin" / "deltasim", "batch", "--traj", "T1", "--condition", "nominal", "--out", out, "--quiet"], cwd=workdir, env=_clean_env(venv))
    for name in ("T1_fopid.mcap", "T1_iopid.mcap", "results.csv", "batch.json", "report.md"):
        assert (out / name).is_file(), f"batch did not write {name}"


# -- the repository cites only what it holds ------------------------------------------------------
CITING_FILES = sorted(
    [ROOT / "README.md", ROOT / "pyproject.toml", ROOT / "Makefile"]
    + [p for pattern in ("docs/*.md", "deltasim/**/*.md", "deltasim/**/*.py", "tests/*.py", "scripts/*.py")
       for p in ROOT.glob(pattern)]
)
# A path in the repository written in a doc or a docstring, e.g. `deltasim/data/gains/paper.json`.
CITED_PATH = re.compile(r"(?<![\w/.])((?:deltasim|docs|scripts|tests|examples)/[\w./*-]*[\w*/])")
GYMNASIUM_ID = re.compile(r"[\w-]+/[\w.-]+-v\d+")
"""`deltasim/DeltaTracking-v0` is a Gymnasium environment id (namespace/Name-vN), not a path."""
OUTSIDE = re.compile(r"\.\./shared|shared/reference|shared reference|shared README|reference README", re.IGNORECASE)


def _text(path: Path) -> str:
    text = path.read_text(encoding="utf-8")
    # this file names the patterns it looks for
    return text.split("# -- the repository cites only what it holds", 1)[0] if path.name == "test_packaging.py" else text


def test_no_file_points_outside_the_repository():
    offending = [f"{p.relative_to(ROOT)}: {m.group(0)!r}" for p in CITING_FILES for m in OUTSIDE.finditer(_text(p))]
    assert not offending, "cite deltasim/data/reference/README.md instead:\n" + "\n".join(offending)


def test_every_cited_repository_path_exists():
    missing = []
    for path in CITING_FILES:
        for match in CITED_PATH.finditer(_text(path)):
            cited = match.group(1)
            if GYMNASIUM_ID.fullmatch(cited):
                continue
            found = any(ROOT.glob(cited)) if "*" in cited else (ROOT / cited).exists() or (path.parent / cited).exists()
            if not found:
                missing.append(f"{path.relative_to(ROOT)}: {cited}")
    assert not missing, "\n".join(missing)
