"""Drive a deltasim plant FMU from DNV's libcosim (``libcosimpy``: the FMI Library inside), a PD law
on the host side, and print what it saw as one JSON line. Standard library and libcosimpy only: it
runs in a subprocess, so that a hang or a crash at teardown shows as a timeout or an exit code.

    python tests/fmu_cosim_driver.py FMU --steps N --step-ms H --kp KP --kd KD --alpha0 A1 A2 A3 --hold T1 T2 T3 [--payload KG]

The law: ``tau = hold + kp (alpha - alpha0) + kd alpha_dot`` (N·m, rad; a positive torque lifts the arm,
alpha is positive downward), from the outputs at each communication point.
"""

from __future__ import annotations

import argparse
import json
import sys

from libcosimpy.CosimExecution import CosimExecution
from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
from libcosimpy.CosimManipulator import CosimManipulator
from libcosimpy.CosimObserver import CosimObserver
from libcosimpy.CosimSlave import CosimLocalSlave


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("fmu")
    parser.add_argument("--steps", type=int, required=True)
    parser.add_argument("--step-ms", type=float, default=1.0)
    parser.add_argument("--kp", type=float, default=0.0)
    parser.add_argument("--kd", type=float, default=0.0)
    parser.add_argument("--alpha0", type=float, nargs=3, default=[0.0, 0.0, 0.0])
    parser.add_argument("--hold", type=float, nargs=3, default=[0.0, 0.0, 0.0])
    parser.add_argument("--payload", type=float, default=None)
    args = parser.parse_args()
    log_output_level(CosimLogLevel.WARNING)  # libcosim logs its debug lines to stdout otherwise

    execution = CosimExecution.from_step_size(step_size=round(args.step_ms * 1e6))  # ns
    slave = execution.add_local_slave(CosimLocalSlave(fmu_path=args.fmu, instance_name="plant"))
    refs = {v.name.decode(): v.reference for v in execution.slave_variables(slave)}
    if args.payload is not None:
        execution.real_initial_value(slave, refs["payload_mass"], args.payload)
    observer = CosimObserver.create_last_value()
    manipulator = CosimManipulator.create_override()
    execution.add_observer(observer)
    execution.add_manipulator(manipulator)
    state_refs = [refs[f"alpha[{i}]"] for i in (1, 2, 3)] + [refs[f"alpha_dot[{i}]"] for i in (1, 2, 3)]
    position_refs = [refs[f"position[{i}]"] for i in (1, 2, 3)]
    torque_refs = [refs[f"torque[{i}]"] for i in (1, 2, 3)]
    manipulator.slave_real_values(slave, torque_refs, list(args.hold))
    ok = execution.step(1)  # initialisation and the first step (the hold torque)
    seen = []
    for _ in range(args.steps - 1):
        if not ok:
            break
        y = observer.last_real_values(slave, state_refs)
        tau = [args.hold[i] + args.kp * (y[i] - args.alpha0[i]) + args.kd * y[3 + i] for i in range(3)]
        seen.append(y)
        manipulator.slave_real_values(slave, torque_refs, tau)
        ok = execution.step(1)
    error = ""
    if not ok:
        from libcosimpy._internal import get_last_error_message

        error = get_last_error_message()
    result = {"ok": ok, "error": error, "time_s": execution.status().current_time * 1e-9, "seen": seen,
              "alpha": observer.last_real_values(slave, state_refs)[:3], "position_mm": observer.last_real_values(slave, position_refs)}
    del manipulator, observer, execution  # libcosim frees the instance here (fmi2Terminate, fmi2FreeInstance)
    print(json.dumps(result))
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
