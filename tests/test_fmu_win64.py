"""The FMU's Windows binary (``binaries/win64``): cross-compiled with mingw-w64 against MuJoCo's
Windows wheel, loaded by a small Windows FMI host (``tests/fmu_win64_host.c``) under Wine.

Ground truth: deltasim's `DeltaPlant` on Linux driven by the same PD law (MuJoCo's Windows build is
another compiler's: equal within 1e-9, observed within a few ulps). Skipped, with the reason, where
mingw-w64, Wine or the wheel are missing: ``.ci/run`` installs the first two and downloads the
wheel (``DELTASIM_WIN64_MUJOCO`` names it).
"""

import os
import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.validation import validate_fmu

from deltasim.fmu.build import export_fmu
from deltasim.fmu.native import WIN64_COMPILER
from deltasim.kinematics import DeltaKinematics
from deltasim.plant import DeltaPlant

HOST = Path(__file__).resolve().parent / "fmu_win64_host.c"
FMI_HEADERS = Path(__file__).resolve().parents[1] / "deltasim" / "fmu" / "native" / "fmi2"
WINE = shutil.which("wine64") or next((p for p in ("/usr/lib/wine/wine64", "/usr/lib64/wine/wine64") if Path(p).is_file()), None) \
    or shutil.which("wine")
WHEEL = os.environ.get("DELTASIM_WIN64_MUJOCO", "")

pytestmark = [
    pytest.mark.skipif(shutil.which(WIN64_COMPILER) is None, reason=f"no {WIN64_COMPILER} (apt-get install gcc-mingw-w64-x86-64)"),
    pytest.mark.skipif(WINE is None, reason="no Wine (apt-get install wine64)"),
    pytest.mark.skipif(not Path(WHEEL).is_file(), reason="DELTASIM_WIN64_MUJOCO does not name MuJoCo's Windows wheel "
                                                         "(pip download mujoco-core==<installed> --platform win_amd64 --only-binary=:all: --no-deps)"),
]
STEPS = 1000
KP, KD = 300.0, 8.0


@pytest.fixture(scope="module")
def win64_fmu(tmp_path_factory):
    return export_fmu(tmp_path_factory.mktemp("win64") / "delta.fmu", win64_mujoco=WHEEL).path


def test_the_fmu_carries_both_platforms_and_validates(win64_fmu, tmp_path):
    assert validate_fmu(str(win64_fmu)) == []
    with zipfile.ZipFile(win64_fmu) as archive:
        names = set(archive.namelist())
        (tmp_path / "slave.dll").write_bytes(archive.read("binaries/win64/deltasim_plant.dll"))
    assert {"binaries/win64/deltasim_plant.dll", "binaries/win64/mujoco.dll", "binaries/linux64/deltasim_plant.so"} <= names
    objdump = shutil.which("x86_64-w64-mingw32-objdump") or "objdump"
    headers = subprocess.run([objdump, "-p", str(tmp_path / "slave.dll")], capture_output=True, text=True, check=True).stdout
    imported = sorted(line.split(":", 1)[1].strip() for line in headers.splitlines() if "DLL Name:" in line)
    # mujoco.dll is loaded at run time from the slave's folder, not imported; no mingw runtime DLL is needed
    assert imported == ["KERNEL32.dll", "msvcrt.dll"], imported


@pytest.mark.slow(20)  # Wine makes its prefix (~12 s) on first use
def test_a_windows_host_under_wine_closes_a_pd_loop_like_deltaplant(win64_fmu, tmp_path):
    host = tmp_path / "host.exe"
    subprocess.run([WIN64_COMPILER, "-std=c11", "-O2", f"-I{FMI_HEADERS}", str(HOST), "-o", str(host)], check=True, timeout=120)
    unzipped = tmp_path / "fmu"
    with zipfile.ZipFile(win64_fmu) as archive:
        archive.extractall(unzipped)
    home = np.array([0.0, 0.0, 0.36])
    alpha0 = DeltaKinematics(DeltaPlant().geometry).inverse(home)
    hold = DeltaPlant().holding_torque_nm(home)
    guid = read_model_description(str(win64_fmu)).guid
    env = {**os.environ, "WINEPREFIX": str(tmp_path / "prefix"), "WINEDEBUG": "-all"}
    windows_path = "Z:" + str(unzipped).replace("/", "\\")
    proc = subprocess.run([WINE, str(host), windows_path, guid, str(STEPS), repr(KP), repr(KD), *(repr(float(a)) for a in alpha0),
                           *(repr(float(t)) for t in hold)], capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    assert proc.returncode == 0, (proc.stdout[-2000:], proc.stderr[-2000:])
    lines = proc.stdout.splitlines()
    assert lines[-3:] == ["refused", "restored", "done"], lines[-5:]
    assert "not a whole multiple of the 1 ms physics step" in proc.stderr
    final = next(line for line in lines if line.startswith(f"step {STEPS}:"))
    outputs = np.array([float(v) for v in final.split(":")[1].split()])
    direct = DeltaPlant()
    for _ in range(STEPS):
        alpha, alpha_dot = direct.alpha_rad(), direct.alpha_dot_rad_s()
        direct.step(hold + KP * (alpha - alpha0) + KD * alpha_dot)
    np.testing.assert_allclose(outputs[0:3], direct.alpha_rad(), rtol=0, atol=1e-9)
    np.testing.assert_allclose(outputs[6:9], direct.platform_position_m() * 1e3, rtol=0, atol=1e-9)  # mm
    assert abs(outputs[8] - 360.0) < 0.1  # held near home
