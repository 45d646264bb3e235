"""Drive deltasim's plant FMU from Python with FMPy, deltasim's FOPID computed torque on the host side.

What a Simulink model with an FMU Import block does, as a script: the host (here FMPy) owns the
controller and the clock; every communication step it reads the FMU's joint angles and
velocities, computes the torques, sets them, and asks the FMU to advance. ::

    deltasim export-fmu --out delta.fmu
    python examples/fmu_closed_loop.py delta.fmu --traj T1 --step-ms 1      # = deltasim run --traj T1 --ctrl fopid
    python examples/fmu_closed_loop.py delta.fmu --traj T1 --step-ms 5

With a 1 ms step the host repeats what ``deltasim run`` does, operation for operation, and prints
the same indexes; with a longer step the controller runs at that rate and the FMU holds its torque
over the step (zero-order hold) while MuJoCo still steps at 1 ms inside.

Written against deltasim's public API and FMPy only (``pip install 'deltasim[fmi]'``).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from fmpy import extract, read_model_description
from fmpy.fmi2 import (
    FMU2Slave,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
)

from deltasim.control.ctc import ComputedTorque
from deltasim.control.gains import load_gains, make_controller
from deltasim.dynamics import load_parameters
from deltasim.geometry import PAPER_GEOMETRY
from deltasim.kinematics import DeltaKinematics
from deltasim.metrics import format_table, performance_indexes
from deltasim.motion import resolve_motion
from deltasim.trajectory import joint_reference

ALPHA = ["alpha[1]", "alpha[2]", "alpha[3]"]
ALPHA_DOT = ["alpha_dot[1]", "alpha_dot[2]", "alpha_dot[3]"]
POSITION = ["position[1]", "position[2]", "position[3]"]
TORQUE = ["torque[1]", "torque[2]", "torque[3]"]
START = ["start_position[1]", "start_position[2]", "start_position[3]"]


@dataclass
class ClosedLoopRun:
    """What the host saw at each communication point, and the paper's indexes computed from it."""

    t_s: np.ndarray
    alpha_rad: np.ndarray
    alpha_dot_rad_s: np.ndarray
    position_mm: np.ndarray
    torque_nm: np.ndarray
    indexes: dict
    wall_s: float
    """The communication loop alone (get, control, set, step)."""


def fmi_callbacks(on_message: Callable[[int, str], None]) -> fmi2CallbackFunctions:
    """FMI callbacks whose logger hands each message (status, text) to `on_message`."""
    from fmpy import calloc, free

    def logger(component, instance, status, category, message):
        on_message(status, message.decode("utf-8", "replace"))

    callbacks = fmi2CallbackFunctions()
    callbacks.logger = fmi2CallbackLoggerTYPE(logger)
    callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    return callbacks


def closed_loop(fmu_path: str, trajectory: str = "T1", step_s: float = 0.001,
                on_message: Callable[[int, str], None] | None = None, payload_kg: float | None = None) -> ClosedLoopRun:
    """Run `trajectory` with deltasim's FOPID (Table 4 gains, the authors' θ) on the host, the FMU as the plant.

    The controller runs every `step_s` (its filters discretised for that period); the FMU advances
    `step_s` per call. `payload_kg` sets its payload parameter (None: the FMU's default).
    """
    kinematics = DeltaKinematics(PAPER_GEOMETRY)
    reference = joint_reference(resolve_motion(trajectory, kinematics), kinematics, dt_s=step_s)
    controller = ComputedTorque(make_controller("fopid", load_gains("fopid"), dt_s=step_s, derivative_input="rate"),
                                load_parameters("authors"), PAPER_GEOMETRY)
    controller.prepare(reference)
    controller.reset()

    description = read_model_description(fmu_path)
    vr = {v.name: v.valueReference for v in description.modelVariables}
    unzipped = extract(fmu_path, unzipdir=tempfile.mkdtemp(prefix="delta-fmu-"))
    fmu = FMU2Slave(guid=description.guid, unzipDirectory=unzipped, modelIdentifier=description.coSimulation.modelIdentifier,
                    instanceName="delta")
    callbacks = fmi_callbacks(on_message or (lambda status, text: print(f"[fmu] {text}")))
    fmu.instantiate(callbacks=callbacks, loggingOn=True)
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.setReal([vr[name] for name in START], (reference.position_m[0] * 1e3).tolist())  # start where the plan starts
        if payload_kg is not None:
            fmu.setReal([vr["payload_mass"]], [payload_kg])
        fmu.exitInitializationMode()

        n = len(reference)
        outputs = [vr[name] for name in ALPHA + ALPHA_DOT + POSITION]
        inputs = [vr[name] for name in TORQUE]
        seen, torque = np.empty((n, 9)), np.empty((n, 3))
        started = time.perf_counter()
        for k in range(n):
            y = np.array(fmu.getReal(outputs))  # the state at t_k
            seen[k] = y
            torque[k] = controller.torque_at(k, y[0:3], y[3:6])
            fmu.setReal(inputs, torque[k].tolist())
            fmu.doStep(currentCommunicationPoint=float(reference.t_s[k]), communicationStepSize=step_s)
        wall_s = time.perf_counter() - started
        fmu.terminate()
    finally:
        fmu.freeInstance()
        fmu.freeLibrary()
        shutil.rmtree(unzipped, ignore_errors=True)
    indexes = performance_indexes(reference.position_m * 1e3, seen[:, 6:9], reference.alpha_rad, seen[:, 0:3],
                                  reference.alpha_dot_rad_s, seen[:, 3:6], torque)
    return ClosedLoopRun(np.asarray(reference.t_s), seen[:, 0:3], seen[:, 3:6], seen[:, 6:9], torque, indexes, wall_s)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("fmu", help="an FMU written by deltasim export-fmu")
    parser.add_argument("--traj", default="T1", help="T1, T2, T3, a waypoint JSON file or a sampled trajectory (CSV, JSON, NPZ) (default %(default)s)")
    parser.add_argument("--step-ms", type=float, default=1.0, help="communication step = control period, a whole number of ms (default %(default)g)")
    args = parser.parse_args(argv)
    run = closed_loop(args.fmu, args.traj, args.step_ms / 1e3)
    n = len(run.t_s)
    print(f"{args.traj} through {args.fmu}: {n} communication steps of {args.step_ms:g} ms in {run.wall_s:.2f} s "
          f"({run.wall_s / n * 1e6:.0f} us per step, host -> FMU -> host)")
    print(format_table(run.indexes))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
