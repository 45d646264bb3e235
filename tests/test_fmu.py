"""The plant as a native FMI 2.0 co-simulation FMU, driven by two importers as tools would drive it.

Ground truth: FMPy's validation of the model description; deltasim's own `DeltaPlant` and
``deltasim run`` (`simulate`), which the C slave must equal; deltasim's closed-form kinematics for
the start configuration the C slave computes; DNV's libcosim (with the FMI Library) as a second,
independent importer; and the FMU itself (a rollback must repeat a run bit for bit).
"""

import ctypes
import hashlib
import importlib.util
import json
import math
import os
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave, fmi2LastSuccessfulTime, fmi2Terminated
from fmpy.validation import validate_fmu

from deltasim.cli import ExitCode, main
from deltasim.errors import ConfigError, DeltaSimError
from deltasim.fmu.build import CONFIG_FILE, export_fmu
from deltasim.fmu.manifest import read_manifest
from deltasim.fmu.native import compiled_slave
from deltasim.fmu.variables import UNITS, VARIABLES, value_reference
from deltasim.geometry import PAPER_GEOMETRY
from deltasim.kinematics import DeltaKinematics, closed_chain_qpos
from deltasim.metrics import performance_indexes
from deltasim.plant import DeltaPlant
from deltasim.scenarios import Scenario, compose, load_scenario
from deltasim.simulate import RunConfig, plant_for, simulate
from deltasim.trajectory import resolve_trajectory

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "fmu_closed_loop.py"
COSIM_DRIVER = Path(__file__).resolve().parent / "fmu_cosim_driver.py"
_spec = importlib.util.spec_from_file_location("fmu_closed_loop", EXAMPLE)
assert _spec is not None and _spec.loader is not None
example = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = example  # its dataclass looks its module up there
_spec.loader.exec_module(example)

FMI_WARNING, FMI_DISCARD, FMI_ERROR, FMI_FATAL = 1, 2, 3, 4
OUTPUTS = ("alpha[1]", "alpha[2]", "alpha[3]", "alpha_dot[1]", "alpha_dot[2]", "alpha_dot[3]", "position[1]", "position[2]",
           "position[3]", "loop_closure_error")
SHORT_TRAJ = {"name": "short", "waypoints_mm": [[0, 0, 360], [0, 0, 420], [60, 0, 420]], "speed_mm_s": 150, "blend_s": 0.15}
PLANT_EFFECTS = {"name": "plant_effects", "payload": {"mass_kg": 4.0, "com_offset_mm": [15, -5, 0]},
                 "disturbance": {"form": "sinusoid", "amplitude_nm": 3.0, "start_s": 0.25, "duration_s": 0.4, "frequency_rad_s": 40},
                 "friction": {"viscous_nms": 0.2, "coulomb_nm": 0.15}}
HAMMER = {"name": "hammer", "disturbance": {"form": "step", "amplitude_nm": 1e6, "start_s": 0.002, "duration_s": 1.0}}
EQ47_EARLY = {"name": "eq47_early", "disturbance": {"form": "eq47", "amplitude_nm": 40.0, "start_s": 0.1, "duration_s": 0.3,
                                                    "decay_1_s": 2.0, "frequency_rad_s": 60.0}}
EQUAL_TOLERANCE = 1e-9
"""The issue's bound between the FMU's outputs and `DeltaPlant` stepping (same MuJoCo); observed 0."""


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp("fmu")


@pytest.fixture(scope="module")
def nominal_fmu(folder):
    return export_fmu(folder / "delta.fmu").path


@pytest.fixture(scope="module")
def payload_fmu(folder):
    return export_fmu(folder / "payload.fmu", compose("payload")).path


@pytest.fixture(scope="module")
def hammer_fmu(folder):
    return export_fmu(folder / "hammer.fmu", load_scenario(_scenario_file(folder, HAMMER))).path


@pytest.fixture(scope="module")
def t1_run():
    """``deltasim run --traj T1 --ctrl fopid``."""
    return simulate(RunConfig(trajectory=resolve_trajectory("T1", _kinematics())))


@pytest.fixture(scope="module")
def short_traj(folder):
    path = folder / "short.json"
    path.write_text(json.dumps(SHORT_TRAJ))
    return path


def _scenario_file(folder: Path, document: dict) -> Path:
    path = folder / f"{document['name']}.json"
    path.write_text(json.dumps(document))
    return path


def _kinematics():
    return DeltaKinematics(PAPER_GEOMETRY)


class Instance:
    """One FMU instance through FMPy's FMI 2.0 API, every message the FMU logs kept as (status, text)."""

    def __init__(self, fmu_path: Path, unzip_dir: Path | None = None, name: str = "plant"):
        self.description = read_model_description(str(fmu_path))
        self.vr = {v.name: v.valueReference for v in self.description.modelVariables}
        self.unzipped = unzip_dir or Path(extract(str(fmu_path)))
        self.messages: list[tuple[int, str]] = []
        self.callbacks = example.fmi_callbacks(lambda status, text: self.messages.append((status, text)))
        self.fmu = FMU2Slave(guid=self.description.guid, unzipDirectory=str(self.unzipped),
                             modelIdentifier=self.description.coSimulation.modelIdentifier, instanceName=name)
        self.fmu.instantiate(callbacks=self.callbacks, loggingOn=True)
        self.t = 0.0

    def start(self, start_mm=None, payload_kg=None, start_time=0.0) -> "Instance":
        self.fmu.setupExperiment(startTime=start_time)
        self.t = start_time
        self.fmu.enterInitializationMode()
        if start_mm is not None:
            self.fmu.setReal([self.vr[f"start_position[{i}]"] for i in (1, 2, 3)], list(start_mm))
        if payload_kg is not None:
            self.fmu.setReal([self.vr["payload_mass"]], [payload_kg])
        self.fmu.exitInitializationMode()
        return self

    def get(self, *names: str) -> list[float]:
        return self.fmu.getReal([self.vr[n] for n in names])

    def step(self, torque, h=0.001, t=None) -> int:
        """Set the torques and advance; the FMI status (0 when fine)."""
        self.fmu.setReal([self.vr[f"torque[{i}]"] for i in (1, 2, 3)], [float(v) for v in torque])
        try:
            self.fmu.doStep(currentCommunicationPoint=self.t if t is None else t, communicationStepSize=h)
        except FMICallException as exc:
            return exc.status
        self.t += h
        return 0

    def errors(self) -> list[str]:
        return [text for status, text in self.messages if status >= FMI_ERROR]

    def close(self) -> None:
        self.fmu.terminate()
        self.fmu.freeInstance()
        self.fmu.freeLibrary()


def _flat(indexes: dict) -> dict[str, float]:
    return {f"{index}.{signal}": value for index, signals in indexes.items() for signal, value in signals.items()}


def _wiggle(k: int, scale: float = 1.0) -> list[float]:
    return [scale * (1.95 + 0.4 * math.sin(0.01 * k)), scale * (1.95 + 0.3 * math.cos(0.013 * k)), scale * 1.9]


# -- the archive and its model description ------------------------------------------------------------
def test_fmpy_validation_finds_nothing_and_the_variables_have_their_units(nominal_fmu):
    assert validate_fmu(str(nominal_fmu)) == []
    md = read_model_description(str(nominal_fmu))
    assert md.fmiVersion == "2.0" and md.coSimulation is not None and md.modelExchange is None
    cs = md.coSimulation
    assert cs.canGetAndSetFMUstate and cs.canSerializeFMUstate and cs.canHandleVariableCommunicationStepSize
    assert not cs.needsExecutionTool and not cs.canInterpolateInputs
    assert md.defaultExperiment.stepSize == "0.001"
    assert [(v.name, v.causality, v.unit, v.valueReference) for v in md.modelVariables] == \
        [(v.name, v.causality, v.unit, i) for i, v in enumerate(VARIABLES)]
    units = {u.name: u.baseUnit for u in md.unitDefinitions}
    assert set(units) == set(UNITS)
    assert (units["N.m"].kg, units["N.m"].m, units["N.m"].s) == (1, 2, -2) and units["mm"].factor == 0.001
    start = {v.name: v.start for v in md.modelVariables if v.causality == "parameter"}
    assert start == {"start_position[1]": "0", "start_position[2]": "0", "start_position[3]": "360", "payload_mass": "0"}
    assert all(u.dependencies == [] for u in md.outputs)  # no direct feedthrough: the master sees no algebraic loop


def test_the_documented_variables_are_the_fmus_and_the_c_slaves():
    text = (ROOT / "docs" / "fmu.md").read_text()
    table = text[text.index("## Variables"):text.index("## How it steps")]
    documented = []
    for row in table.splitlines():
        cells = [c.strip() for c in row.strip().strip("|").split("|")]
        if len(cells) == 4 and cells[0].startswith("`"):
            names = [n.strip().strip("`") for n in cells[0].split(",")]
            documented += [(n, cells[1], cells[2]) for n in names]
    assert documented == [(v.name, v.causality, v.unit) for v in VARIABLES]
    # The C slave's value references are the table's (its enum, by first member of each group).
    source = (ROOT / "deltasim" / "fmu" / "native" / "deltasim_plant.c").read_text()
    enum = dict(re.findall(r"^\s+VR_(\w+) = (\d+),", source, flags=re.M))
    for group in ("TORQUE", "ALPHA", "ALPHA_DOT", "POSITION", "LOOP_CLOSURE_ERROR", "START_POSITION", "PAYLOAD_MASS"):
        name = next(v.name for v in VARIABLES if v.name.split("[")[0] == group.lower())
        assert int(enum[group]) == value_reference(name), group
    assert int(enum["COUNT"]) == len(VARIABLES)


def test_the_archive_is_deflated_and_the_same_export_is_the_same_fmu(nominal_fmu, folder, payload_fmu):
    again = export_fmu(folder / "delta_again.fmu")
    assert again.path.read_bytes() == nominal_fmu.read_bytes()  # same GUID, same bytes
    guid = read_model_description(str(nominal_fmu)).guid
    assert again.guid == guid and re.fullmatch(r"\{[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}\}", guid)
    assert read_model_description(str(payload_fmu)).guid != guid  # another plant, another GUID
    with zipfile.ZipFile(nominal_fmu) as archive:
        infos = archive.infolist()
        names = [i.filename for i in infos]
        assert all(i.compress_type == zipfile.ZIP_DEFLATED for i in infos)
        assert sum(i.compress_size for i in infos) < 0.5 * sum(i.file_size for i in infos)
        config = archive.read(f"resources/{CONFIG_FILE}").decode()
    assert "binaries/linux64/deltasim_plant.so" in names and any(re.fullmatch(r"binaries/linux64/libmujoco\.so\.[\d.]+", n) for n in names)
    assert "resources/model/scene.xml" in names and "resources/model/assets/rod.stl" in names
    assert not any(n.endswith(".py") for n in names)
    assert f"guid {guid}" in config


def test_the_binaries_need_no_python_and_the_docs_say_what_they_need(nominal_fmu, folder):
    unzipped = Path(extract(str(nominal_fmu), unzipdir=str(folder / "inspect")))
    slave = unzipped / "binaries" / "linux64" / "deltasim_plant.so"
    dynamic = subprocess.run(["objdump", "-p", str(slave)], capture_output=True, text=True, check=True).stdout
    needed = re.findall(r"NEEDED\s+(\S+)", dynamic)
    assert not any("python" in n for n in needed) and any(n.startswith("libmujoco.so") for n in needed)
    assert re.search(r"(RUNPATH|RPATH)\s+\$ORIGIN\b", dynamic)
    needs = read_manifest(unzipped / "resources").notes["needs"]
    assert set(needs) == {"GLIBC"}  # no libstdc++: MuJoCo's library carries its own
    docs = (ROOT / "docs" / "fmu.md").read_text()
    assert f"glibc {needs['GLIBC'].removeprefix('>= ')}" in docs  # the requirement measured now is the one documented


# -- the start configuration, computed in C ------------------------------------------------------------
def test_the_c_start_configuration_is_deltasims_closed_chain(nominal_fmu, folder):
    library = ctypes.CDLL(str(compiled_slave().slave))
    function = library.deltasim_closed_chain_qpos
    function.restype = ctypes.c_int
    g = PAPER_GEOMETRY
    geometry = (ctypes.c_double * 8)(g.base_radius_m, g.platform_radius_m, g.arm_length_m, g.forearm_length_m, g.base_height_m,
                                     *g.chain_angles_deg)
    kinematics = _kinematics()
    rng = np.random.default_rng(24)
    points = np.column_stack([rng.uniform(-0.25, 0.25, 400), rng.uniform(-0.25, 0.25, 400), rng.uniform(0.28, 0.75, 400)])
    points = points[kinematics.regular(points)]
    assert len(points) > 150
    why = ctypes.create_string_buffer(512)
    for p in points:
        qpos = (ctypes.c_double * 34)()
        assert function(geometry, (ctypes.c_double * 3)(*p), qpos, why, 512) == 1, why.value
        # the same closed form on the same doubles: equal to a few ulps (libm vs numpy's cos/atan2)
        np.testing.assert_allclose(np.array(qpos), closed_chain_qpos(g, p, kinematics), rtol=0, atol=1e-14)
    assert function(geometry, (ctypes.c_double * 3)(0.0, 0.0, 0.9), (ctypes.c_double * 34)(), why, 512) == 0
    assert b"outside the workspace: chain 1 cannot reach it (too far from the shoulder" in why.value


@pytest.mark.parametrize("start_mm", [(0.0, 0.0, 360.0), (80.0, -60.0, 450.0), (-120.0, 40.0, 600.0)])
def test_the_fmu_starts_at_rest_with_every_loop_closed(nominal_fmu, start_mm):
    plant = Instance(nominal_fmu).start(start_mm=start_mm)
    y = plant.get(*OUTPUTS)
    alpha = _kinematics().inverse(np.array(start_mm) / 1e3)
    np.testing.assert_allclose(y[0:3], alpha, rtol=0, atol=1e-14)
    assert y[3:6] == [0.0, 0.0, 0.0]
    np.testing.assert_allclose(y[6:9], start_mm, rtol=0, atol=1e-9)  # mm
    direct = DeltaPlant()
    direct.reset(np.array(start_mm) / 1e3)
    assert y[9] == pytest.approx(direct.loop_closure_error_m() * 1e3, abs=1e-12) and y[9] < 1e-6  # mm: closed (to the MJCF's digits)
    plant.close()


# -- outputs equal deltasim's plant --------------------------------------------------------------------------
@pytest.mark.parametrize("document", [None, PLANT_EFFECTS, EQ47_EARLY])
def test_the_outputs_equal_deltaplant_driven_by_the_same_torques(folder, nominal_fmu, document):
    scenario = Scenario() if document is None else load_scenario(_scenario_file(folder, document))
    fmu = nominal_fmu if document is None else export_fmu(folder / f"{document['name']}.fmu", scenario).path
    plant = Instance(fmu).start(start_time=0.0)
    direct = plant_for(scenario, PAPER_GEOMETRY)
    scale = 3.0 if scenario.payload is not None else 1.0
    worst = 0.0
    for k in range(700):
        torque = _wiggle(k, scale)
        assert plant.step(torque) == 0
        direct.step(np.array(torque) + scenario.disturbance_nm(np.array([k * 0.001]))[0])
        expected = [*direct.alpha_rad(), *direct.alpha_dot_rad_s(), *(direct.platform_position_m() * 1e3)]
        got = plant.get(*OUTPUTS[:9])
        worst = max(worst, float(np.max(np.abs(np.array(got) - expected))))
        if k % 100 == 99:
            assert plant.get("loop_closure_error")[0] == pytest.approx(direct.loop_closure_now_m() * 1e3, abs=EQUAL_TOLERANCE)
    assert worst <= EQUAL_TOLERANCE
    if document is not None:
        assert abs(direct.alpha_rad()[0] - plant_for(Scenario(), PAPER_GEOMETRY).alpha_rad()[0]) > 1e-3  # the effects acted
    plant.close()


@pytest.mark.slow(6)
def test_a_1ms_closed_loop_reproduces_deltasim_run(nominal_fmu, t1_run):
    fmu_run = example.closed_loop(str(nominal_fmu), "T1", 0.001, on_message=lambda s, m: pytest.fail(m))
    ours, theirs = _flat(fmu_run.indexes), _flat(t1_run.indexes)
    assert ours.keys() == theirs.keys()
    for key in theirs:  # the same physics on the same doubles: equal to rounding (observed: bit for bit)
        assert ours[key] == pytest.approx(theirs[key], rel=1e-12, abs=0), key
    np.testing.assert_allclose(fmu_run.alpha_rad, t1_run.series["alpha_rad"], rtol=0, atol=EQUAL_TOLERANCE)


@pytest.mark.slow(5)
def test_a_5ms_exchange_holds_the_torque_and_tracks_nearly_as_well(nominal_fmu, t1_run, capsys):
    five_run = example.closed_loop(str(nominal_fmu), "T1", 0.005, on_message=lambda s, m: pytest.fail(m))
    five, one = _flat(five_run.indexes), _flat(t1_run.indexes)
    change = {key: five[key] / one[key] - 1 for key in one}
    with capsys.disabled():
        print("\nT1, FOPID on the host, FMU exchanging every 5 ms vs deltasim run (1 ms), indexes at the communication points:")
        for key in ("rmse_position.x", "rmse_position.z", "rmse_joint.alpha1", "rms_torque.alpha1", "tracking_norm.alpha1",
                    "global_tracking_norm.all"):
            print(f"  {key:<26} 1 ms {one[key]:<9.5g} 5 ms {five[key]:<9.5g} {change[key]:+.2%}")
    assert all(abs(c) < 0.05 for c in change.values()), change  # the controller at 200 Hz is still the paper's
    assert change["global_tracking_norm.all"] > 0  # holding the torque 5 ms costs some tracking


def test_plant_effects_inside_the_fmu_are_deltasim_runs(folder, short_traj):
    scenario = load_scenario(_scenario_file(folder, PLANT_EFFECTS))
    fmu = export_fmu(folder / "effects.fmu", scenario).path
    ours = example.closed_loop(str(fmu), str(short_traj), 0.001, on_message=lambda s, m: pytest.fail(m))
    theirs = simulate(RunConfig(trajectory=resolve_trajectory(str(short_traj), _kinematics()), scenario=scenario))
    assert np.abs(theirs.series["disturbance_nm"]).max() > 2.9  # the disturbance acted within the run
    np.testing.assert_allclose(ours.alpha_rad, theirs.series["alpha_rad"], rtol=0, atol=EQUAL_TOLERANCE)
    np.testing.assert_allclose(ours.position_mm, theirs.series["platform_position_mm"], rtol=0, atol=EQUAL_TOLERANCE)


def test_the_payload_parameter_is_the_payload_condition(nominal_fmu, short_traj):
    ours = example.closed_loop(str(nominal_fmu), str(short_traj), 0.001, payload_kg=10.0, on_message=lambda s, m: pytest.fail(m))
    theirs = simulate(RunConfig(trajectory=resolve_trajectory(str(short_traj), _kinematics()), scenario=compose("payload")))
    np.testing.assert_allclose(ours.alpha_rad, theirs.series["alpha_rad"], rtol=0, atol=EQUAL_TOLERANCE)
    np.testing.assert_allclose(ours.torque_nm, theirs.series["torque_nm"], rtol=0, atol=1e-6)


def test_the_example_runs_as_a_script(nominal_fmu, short_traj):
    proc = subprocess.run([sys.executable, str(EXAMPLE), str(nominal_fmu), "--traj", str(short_traj), "--step-ms", "2"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "global_tracking_norm" in proc.stdout and "communication steps of 2 ms" in proc.stdout


def test_simulate_fmu_runs_it_with_constant_inputs(nominal_fmu):
    from fmpy import simulate_fmu

    hold = DeltaPlant().holding_torque_nm(np.array(PAPER_GEOMETRY.home_position_m))
    result = simulate_fmu(str(nominal_fmu), stop_time=0.2, step_size=0.001, output_interval=0.001,
                          start_values={f"torque[{i + 1}]": float(hold[i]) for i in range(3)}, output=list(OUTPUTS))
    assert len(result) == 201 and result["time"][-1] == pytest.approx(0.2)
    # held by its static torques, the robot stays at home (the hold is MuJoCo's own balance)
    assert np.max(np.abs(result["position[3]"] - 360.0)) < 0.05 and np.max(result["loop_closure_error"]) < 1e-3


# -- the FMU needs nothing where it is imported ----------------------------------------------------------
def test_the_fmu_runs_where_neither_deltasim_nor_mujocos_python_can_be_imported(nominal_fmu, tmp_path):
    import fmpy

    site = str(Path(fmpy.__file__).parents[1])  # FMPy's site-packages: no .pth is read, so the editable deltasim is not on it
    code = (f"import sys; sys.path.append({site!r}); sys.modules['mujoco'] = None\n"
            "import importlib.util; assert importlib.util.find_spec('deltasim') is None, 'deltasim importable'\n"
            "from fmpy import extract, read_model_description\n"
            "from fmpy.fmi2 import FMU2Slave\n"
            f"fmu = {str(nominal_fmu)!r}; d = extract(fmu, unzipdir={str(tmp_path / 'fresh')!r})\n"
            "s = FMU2Slave(guid=read_model_description(fmu).guid, unzipDirectory=d, modelIdentifier='deltasim_plant', instanceName='x')\n"
            "s.instantiate(); s.setupExperiment(startTime=0.0); s.enterInitializationMode(); s.exitInitializationMode()\n"
            "s.setReal([0, 1, 2], [1.9, 1.9, 1.9]); s.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.002)\n"
            "print(s.getReal([5])[0]); print([l.split()[-1] for l in open('/proc/self/maps') if 'libmujoco' in l][0])\n"
            "s.terminate(); s.freeInstance()\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "LD_"))}
    proc = subprocess.run([sys.executable, "-I", "-S", "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr
    alpha3, mapped = proc.stdout.split()
    assert math.isfinite(float(alpha3)) and Path(mapped).is_relative_to(tmp_path / "fresh" / "binaries" / "linux64")


def _fmpy_teardown_script(fmu: Path, unzip: Path, free_library: bool) -> str:
    return ("from fmpy import extract, read_model_description\nfrom fmpy.fmi2 import FMU2Slave\n"
            f"fmu = {str(fmu)!r}; d = extract(fmu, unzipdir={str(unzip)!r})\n"
            "for name in ('a', 'b'):\n"
            "    s = FMU2Slave(guid=read_model_description(fmu).guid, unzipDirectory=d, modelIdentifier='deltasim_plant', instanceName=name)\n"
            "    s.instantiate(); s.setupExperiment(startTime=0.0); s.enterInitializationMode(); s.exitInitializationMode()\n"
            "    for k in range(50):\n"
            "        s.setReal([0, 1, 2], [1.9, 1.9, 1.9]); s.doStep(currentCommunicationPoint=k * 0.001, communicationStepSize=0.001)\n"
            "    s.terminate(); s.freeInstance()\n"
            + ("    s.freeLibrary()\n" if free_library else "")  # without: the library is unloaded at the process's exit
            + "print('done')\n")


@pytest.mark.slow(10)
def test_teardown_is_clean_in_both_importers_ten_times(nominal_fmu, tmp_path):
    for i in range(10):
        proc = subprocess.run([sys.executable, "-c", _fmpy_teardown_script(nominal_fmu, tmp_path / f"f{i}", free_library=i % 2 == 0)],
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 0 and proc.stdout.strip() == "done", (i, proc.returncode, proc.stderr[-2000:])
        proc = subprocess.run([sys.executable, str(COSIM_DRIVER), str(nominal_fmu), "--steps", "50", "--hold", "1.9", "1.9", "1.9"],
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 0, (i, proc.returncode, proc.stderr[-2000:])
        result = json.loads(proc.stdout.splitlines()[-1])
        assert result["ok"] and result["time_s"] == pytest.approx(0.05), result["error"]


# -- libcosim (FMI Library) as the second importer ------------------------------------------------------
def _pd_law() -> dict:
    home = np.array(PAPER_GEOMETRY.home_position_m)
    return {"alpha0": _kinematics().inverse(home), "hold": DeltaPlant().holding_torque_nm(home), "kp": 300.0, "kd": 8.0}


def _cosim(fmu: Path, steps: int, step_ms: float = 1.0, payload: float | None = None) -> dict:
    law = _pd_law()
    command = [sys.executable, str(COSIM_DRIVER), str(fmu), "--steps", str(steps), "--step-ms", str(step_ms), "--kp", str(law["kp"]),
               "--kd", str(law["kd"]), "--alpha0", *(repr(float(v)) for v in law["alpha0"]), "--hold", *(repr(float(v)) for v in law["hold"])]
    if payload is not None:
        command += ["--payload", str(payload)]
    proc = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return {**json.loads(proc.stdout.splitlines()[-1]), "log": proc.stdout + proc.stderr}  # libcosim logs to stdout


def _pd_on_deltaplant(steps: int, payload_kg: float = 0.0) -> DeltaPlant:
    """The driver's PD law on deltasim's plant, in the same order: the first step with the hold
    torque, then the law on the state at each communication point."""
    law = _pd_law()
    plant = DeltaPlant(payload_kg=payload_kg)
    plant.step(law["hold"])
    for _ in range(steps - 1):
        alpha, alpha_dot = plant.alpha_rad(), plant.alpha_dot_rad_s()
        plant.step(np.array([law["hold"][i] + law["kp"] * (alpha[i] - law["alpha0"][i]) + law["kd"] * alpha_dot[i] for i in range(3)]))
    return plant


def test_libcosim_closes_a_pd_loop_that_holds_home_and_a_payload_sags_as_the_plant_does(nominal_fmu, payload_fmu):
    steps = 1500
    held = _cosim(nominal_fmu, steps)
    assert held["ok"] and held["time_s"] == pytest.approx(1.5), held["error"]
    assert np.max(np.abs(np.array(held["position_mm"]) - (0.0, 0.0, 360.0))) < 0.01  # mm: the PD law holds home
    direct = _pd_on_deltaplant(steps)
    np.testing.assert_allclose(held["alpha"], direct.alpha_rad(), rtol=0, atol=EQUAL_TOLERANCE)
    for fmu, parameter in ((payload_fmu, None), (nominal_fmu, 10.0)):  # baked in at export, or set as the parameter
        sagged = _cosim(fmu, steps, payload=parameter)
        assert sagged["ok"], sagged["error"]
        sag_mm = sagged["position_mm"][2] - 360.0
        assert sag_mm > 1.0  # 10 kg the law does not know: the platform hangs lower (z along gravity)
        payload = _pd_on_deltaplant(steps, payload_kg=10.0)
        assert sagged["position_mm"][2] == pytest.approx(payload.platform_position_m()[2] * 1e3, abs=EQUAL_TOLERANCE)


def test_libcosim_is_refused_a_1_5ms_step(nominal_fmu):
    result = _cosim(nominal_fmu, 5, step_ms=1.5)
    assert not result["ok"] and result["time_s"] == 0.0
    assert "not a whole multiple of the 1 ms physics step" in result["log"]


# -- the FMI error path: a status and a message, never a crash --------------------------------------------
def test_a_step_size_that_is_not_whole_milliseconds_is_refused(nominal_fmu):
    plant = Instance(nominal_fmu).start()
    assert plant.step([1.9, 1.9, 1.9], h=0.002) == 0
    alpha0 = plant.get("alpha[1]", "alpha[2]", "alpha[3]")
    for h in (0.0015, 0.0, -0.001, 0.0004, math.nan):
        assert plant.step([1.9, 1.9, 1.9], h=h) == FMI_DISCARD
        assert "whole multiple of the 1 ms physics step" in plant.errors()[-1], plant.errors()
        assert plant.fmu.getRealStatus(fmi2LastSuccessfulTime) == pytest.approx(0.002, abs=1e-15)
        assert not plant.fmu.getBooleanStatus(fmi2Terminated)  # refused, not failed: the master may go on
    assert plant.step([1.9, 1.9, 1.9], t=0.5) == FMI_DISCARD and "differs from the FMU's time" in plant.errors()[-1]
    assert plant.fmu.getRealStatus(fmi2LastSuccessfulTime) == pytest.approx(0.002, abs=1e-15)  # the last good time, not 0.5
    assert plant.step([math.nan, 0, 0]) == FMI_DISCARD and "not finite" in plant.errors()[-1]
    assert plant.step([600, 0, 0]) == FMI_DISCARD and "runaway-torque limit" in plant.errors()[-1]
    assert plant.get("alpha[1]", "alpha[2]", "alpha[3]") == alpha0  # nothing was stepped
    assert plant.step([1.9, 1.9, 1.9], h=0.003) == 0  # a refused step leaves the FMU usable
    plant.close()


def test_a_failed_loop_is_a_discard_with_a_message_and_stops_the_fmu(hammer_fmu):
    plant = Instance(hammer_fmu).start()
    statuses = [plant.step([0, 0, 0]) for _ in range(10)]
    failed = statuses.index(FMI_DISCARD)
    assert failed < 9 and not any(statuses[:failed]) and all(statuses[failed:])
    first, later = plant.errors()[0], plant.errors()[-1]
    assert "physics diverged" in first and "loop-closure error" in first and "exceeds 1 mm" in first
    assert "stopped at an earlier error" in later
    assert plant.fmu.getBooleanStatus(fmi2Terminated)
    plant.close()


@pytest.mark.parametrize("damage, says", [
    ("missing", "resource model/assets/rod.stl is missing"),
    ("altered", "resource model/scene.xml differs from the exported one"),
    ("config", "resources lack deltasim_plant.cfg"),
    ("guid", "is not this FMU's"),
])
def test_a_damaged_fmu_is_not_instantiated_and_says_why(nominal_fmu, tmp_path, damage, says):
    unzipped = Path(extract(str(nominal_fmu), unzipdir=str(tmp_path / "x")))
    resources = unzipped / "resources"
    guid = read_model_description(str(nominal_fmu)).guid
    if damage == "missing":
        (resources / "model" / "assets" / "rod.stl").unlink()
    elif damage == "altered":
        with open(resources / "model" / "scene.xml", "a") as f:
            f.write("<!-- edited -->\n")
    elif damage == "config":
        (resources / CONFIG_FILE).unlink()
    else:
        guid = "{" + "1" * 8 + guid[9:]
    messages: list[tuple[int, str]] = []
    fmu = FMU2Slave(guid=guid, unzipDirectory=str(unzipped), modelIdentifier="deltasim_plant", instanceName="damaged")
    with pytest.raises(Exception, match="Failed to instantiate"):
        fmu.instantiate(callbacks=example.fmi_callbacks(lambda status, text: messages.append((status, text))), loggingOn=True)
    assert any(status == FMI_FATAL and says in text for status, text in messages), messages
    fmu.freeLibrary()


def test_bad_parameters_stop_the_first_step_with_a_message(nominal_fmu):
    plant = Instance(nominal_fmu).start(start_mm=(0, 0, 900))  # below the workspace
    assert plant.step([0, 0, 0]) == FMI_DISCARD
    assert any("cannot start the plant: WorkspaceError: point (0.0, 0.0, 900.0) mm is outside the workspace" in e
               for e in plant.errors()), plant.errors()
    assert math.isnan(plant.get("alpha[1]")[0])
    plant.close()
    plant = Instance(nominal_fmu).start(payload_kg=-1.0)
    assert plant.step([0, 0, 0]) == FMI_DISCARD and any("payload_mass must be >= 0" in e for e in plant.errors())
    plant.close()


def test_a_fixed_parameter_set_after_initialisation_is_ignored_with_a_warning(nominal_fmu):
    plant = Instance(nominal_fmu).start()
    plant.fmu.setReal([plant.vr["payload_mass"]], [10.0])
    assert plant.fmu.getReal([plant.vr["payload_mass"]]) == [0.0]
    assert any(status == FMI_WARNING and "fixed parameter" in text for status, text in plant.messages)
    assert plant.step([1.9, 1.9, 1.9]) == 0
    plant.close()


def test_reset_starts_over(nominal_fmu):
    plant = Instance(nominal_fmu).start(payload_kg=3.0)
    for k in range(120):
        assert plant.step(_wiggle(k)) == 0
    first_run = plant.get(*OUTPUTS)
    plant.fmu.reset()
    assert plant.fmu.getReal([plant.vr["payload_mass"]]) == [0.0]  # back to the start values
    plant.start(payload_kg=3.0)
    for k in range(120):
        assert plant.step(_wiggle(k)) == 0
    assert plant.get(*OUTPUTS) == first_run
    plant.close()


# -- state: save, restore, serialise ------------------------------------------------------------------
def test_get_and_set_fmu_state_roll_back_exactly(nominal_fmu):
    plant = Instance(nominal_fmu).start()
    for k in range(150):
        assert plant.step(_wiggle(k)) == 0
    saved, t_saved = plant.fmu.getFMUState(), plant.t

    def branch(steps: int) -> list[list[float]]:
        seen = []
        for k in range(150, 150 + steps):
            assert plant.step(_wiggle(k)) == 0
            seen.append(plant.get(*OUTPUTS))
        return seen

    first = branch(250)
    plant.fmu.setFMUState(saved)
    plant.t = t_saved
    assert branch(250) == first  # bit for bit
    serialized = plant.fmu.serializeFMUstate(saved)
    plant.fmu.freeFMUState(saved)
    restored = plant.fmu.deSerializeFMUstate(serialized)
    plant.fmu.setFMUState(restored)
    plant.t = t_saved
    assert branch(250) == first
    plant.fmu.freeFMUState(restored)
    assert plant.errors() == []
    # a second instance, given the bytes, continues the same run
    other = Instance(nominal_fmu, name="other").start()
    moved = other.fmu.deSerializeFMUstate(serialized)
    other.fmu.setFMUState(moved)
    other.t = t_saved
    assert other.step(_wiggle(150)) == 0 and other.get(*OUTPUTS) == first[0]
    other.fmu.freeFMUState(moved)
    other.close()
    plant.close()


def test_bytes_that_are_not_a_state_of_this_fmu_are_refused_when_deserialised(nominal_fmu, hammer_fmu, folder):
    plant = Instance(nominal_fmu).start()
    state = plant.fmu.getFMUState()
    good = bytes(plant.fmu.serializeFMUstate(state))
    for garbage, says in ((b"not a state", "not a state of this FMU"), (good[:-8], "do not fit this FMU's state"),
                          (b"\0" * len(good), "not a state of this FMU")):
        with pytest.raises(FMICallException):
            plant.fmu.deSerializeFMUstate(garbage)
        assert says in plant.errors()[-1], plant.errors()
    other_robot = export_fmu(folder / "industrial.fmu", robot_dir=_industrial_robot(folder)).path
    elsewhere = Instance(other_robot, name="elsewhere").start()
    with pytest.raises(FMICallException):
        elsewhere.fmu.deSerializeFMUstate(good)
    assert "another FMU (another robot model)" in elsewhere.errors()[-1]
    elsewhere.close()
    heavy = Instance(nominal_fmu, name="heavy").start(payload_kg=5.0)
    with pytest.raises(FMICallException):
        heavy.fmu.deSerializeFMUstate(good)
    assert "payload_mass 0 kg" in heavy.errors()[-1]
    heavy.close()
    plant.fmu.freeFMUState(state)
    plant.close()


def test_a_state_restored_after_a_failure_runs_on(hammer_fmu):
    plant = Instance(hammer_fmu).start()
    saved = plant.fmu.getFMUState()
    assert plant.step([0, 0, 0]) == 0
    while plant.step([0, 0, 0]) == 0:
        pass
    plant.fmu.setFMUState(saved)
    plant.t = 0.0
    assert not plant.fmu.getBooleanStatus(fmi2Terminated)
    assert plant.step([0, 0, 0]) == 0  # the failure belonged to the state left behind
    plant.fmu.freeFMUState(saved)
    plant.close()


def test_reading_the_loop_closure_changes_nothing(nominal_fmu):
    reader, quiet = Instance(nominal_fmu, name="reader").start(), Instance(nominal_fmu, name="quiet").start()
    read = []
    for k in range(300):
        read.append(reader.get("loop_closure_error")[0])
        for plant in (reader, quiet):
            assert plant.step(_wiggle(k)) == 0
    assert reader.get(*OUTPUTS[:9]) == quiet.get(*OUTPUTS[:9])
    assert 0 < max(read) < 1e-3  # mm: the loops hold, and the error is computed
    reader.close()
    quiet.close()


# -- export: scenarios, the command line, the compiler, robot folders ----------------------------------
def test_controller_side_effects_are_refused_or_left_to_the_importer(tmp_path, capsys):
    assert main(["export-fmu", "--out", str(tmp_path / "a.fmu"), "--condition", "payload+noise"]) == ExitCode.INPUT
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "noise (sensors)" in err and "--plant-effects-only" in err
    assert main(["export-fmu", "--out", str(tmp_path / "a.fmu"), "--condition", "payload+noise", "--plant-effects-only"]) == ExitCode.OK
    out = capsys.readouterr().out
    assert "left out:  noise (sensors)" in out and "payload 10.0 kg" in out and "glibc" in out
    unzipped = Path(extract(str(tmp_path / "a.fmu"), unzipdir=str(tmp_path / "a")))
    manifest = read_manifest(unzipped / "resources")
    assert manifest.left_to_controller == ("noise (sensors)",) and Scenario.from_dict(manifest.scenario).noise is None
    assert main(["export-fmu", "--out", str(tmp_path / "a.zip")]) == ExitCode.INPUT
    assert "ends in .fmu" in capsys.readouterr().err


def test_without_a_compiler_export_says_what_to_install(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))  # nothing cached: it would have to compile
    monkeypatch.setenv("CC", "no-such-cc")
    assert main(["export-fmu", "--out", str(tmp_path / "x.fmu")]) == ExitCode.INPUT
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "apt-get install gcc" in err and "CC=no-such-cc" in err
    assert not (tmp_path / "x.fmu").exists()


def test_the_slave_is_compiled_once_into_the_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    first = compiled_slave()
    assert first.slave.is_relative_to(tmp_path / "cache" / "deltasim" / "fmu")
    stamp = first.slave.stat().st_mtime_ns
    again = compiled_slave()
    assert again.slave == first.slave and again.slave.stat().st_mtime_ns == stamp  # from the cache
    assert [p.name for p in (tmp_path / "cache" / "deltasim" / "fmu").iterdir()] == [first.slave.parent.name]  # no leftovers
    key = hashlib.sha256(first.slave.read_bytes()).hexdigest()
    assert key == hashlib.sha256(again.slave.read_bytes()).hexdigest()


def test_a_broken_compiler_is_one_line(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    fake = tmp_path / "fakecc"
    fake.write_text("#!/bin/sh\nif [ \"$1\" = --version ]; then echo fakecc 1.0; exit 0; fi\necho 'x.c:1: error: no' >&2; exit 1\n")
    fake.chmod(0o755)
    monkeypatch.setenv("CC", str(fake))
    with pytest.raises(ConfigError, match=r"compiling the FMU's C plant with .*fakecc failed: x.c:1: error: no"):
        compiled_slave()
    assert [p.name for p in (tmp_path / "cache" / "deltasim" / "fmu").iterdir()] == []  # nothing half-written


def _industrial_robot(folder: Path) -> Path:
    from deltasim.robot import load_description, write_robot_folder

    target = folder / "industrial"
    if not target.exists():
        write_robot_folder(load_description(EXAMPLE.parent / "robots" / "industrial_delta.json"), target)
    return target


def test_a_robot_folder_goes_inside_the_fmu(folder):
    from deltasim.robot import load_robot_folder

    robot_dir = _industrial_robot(folder)
    robot = load_robot_folder(robot_dir)
    fmu = export_fmu(folder / "industrial.fmu", robot_dir=robot_dir)
    assert fmu.manifest.robot == {"name": robot.name, "hash": robot.hash}
    start = {v.name: float(v.start) for v in read_model_description(str(fmu.path)).modelVariables if v.name.startswith("start_")}
    assert [start[f"start_position[{i}]"] for i in (1, 2, 3)] == pytest.approx(np.array(robot.geometry.home_position_m) * 1e3)
    plant = Instance(fmu.path).start()
    direct = DeltaPlant(robot.geometry, model_dir=robot_dir)
    np.testing.assert_allclose(plant.get("alpha[1]", "alpha[2]", "alpha[3]"), direct.alpha_rad(), rtol=0, atol=1e-14)
    for k in range(200):
        torque = [20 * v for v in _wiggle(k)]
        assert plant.step(torque) == 0
        direct.step(np.array(torque))
    np.testing.assert_allclose(plant.get("alpha[1]", "alpha[2]", "alpha[3]"), direct.alpha_rad(), rtol=0, atol=EQUAL_TOLERANCE)
    plant.close()


def test_export_refuses_a_robot_folder_it_cannot_read(tmp_path):
    with pytest.raises(DeltaSimError):
        export_fmu(tmp_path / "r.fmu", robot_dir=tmp_path / "no_such_robot")


def test_deltasim_imports_without_the_fmi_extra():
    code = ("import sys; sys.modules['fmpy'] = None; sys.modules['libcosimpy'] = None\n"
            "import deltasim, deltasim.fmu, deltasim.fmu.variables, deltasim.fmu.manifest, deltasim.fmu.build\n"
            "from deltasim.cli import build_parser; build_parser(); print('ok')")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.stdout.strip() == "ok", proc.stderr


def test_performance_indexes_of_a_held_home_are_small(nominal_fmu):
    # A loop the host closes on the FMU's outputs only: the indexes deltasim computes from them.
    law = _pd_law()
    plant = Instance(nominal_fmu).start()
    seen = []
    for _ in range(300):
        y = plant.get(*OUTPUTS[:9])
        seen.append(y)
        assert plant.step([law["hold"][i] + law["kp"] * (y[i] - law["alpha0"][i]) + law["kd"] * y[3 + i] for i in range(3)]) == 0
    plant.close()
    seen_arr = np.array(seen)
    n = len(seen_arr)
    home_mm = np.tile(np.array(PAPER_GEOMETRY.home_position_m) * 1e3, (n, 1))
    alpha0 = np.tile(law["alpha0"], (n, 1))
    indexes = performance_indexes(home_mm, seen_arr[:, 6:9], alpha0, seen_arr[:, 0:3], np.zeros((n, 3)), seen_arr[:, 3:6],
                                  np.tile(law["hold"], (n, 1)))
    assert max(indexes["rmse_position"].values()) < 0.05  # mm


def test_a_resource_location_with_spaces_and_percent_signs_is_found(nominal_fmu, tmp_path):
    unzipped = Path(extract(str(nominal_fmu), unzipdir=str(tmp_path / "my models 100% ünïcode")))
    plant = Instance(nominal_fmu, unzip_dir=unzipped).start()  # FMPy passes a percent-encoded file URI
    assert plant.step([1.9, 1.9, 1.9]) == 0 and plant.errors() == []
    plant.close()
