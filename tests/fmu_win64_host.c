/* A small FMI 2.0 co-simulation host for Windows, run under Wine by tests/test_fmu_win64.py:
 * loads an extracted FMU's binaries/win64/deltasim_plant.dll with a plain LoadLibrary (as a tool
 * that does nothing special for the FMU's dependencies), closes a PD loop on it and prints the
 * outputs.
 *
 *   fmu_win64_host.exe FMU_DIR GUID STEPS KP KD A1 A2 A3 T1 T2 T3
 *
 * The law: tau = hold + kp (alpha - alpha0) + kd alpha_dot, from the outputs at each 1 ms
 * communication point. Prints "step k: 10 outputs" every 100 steps and at the end, then checks a
 * 1.5 ms step is refused and a saved state restores, and prints "refused", "restored".
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <windows.h>

#include "fmi2Functions.h"

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status, fmi2String category, fmi2String message, ...) {
  (void)env;
  fprintf(stderr, "[%s %d %s] %s\n", name, (int)status, category, message);
}

#define LOAD(name) name##TYPE* name = (name##TYPE*)(void*)GetProcAddress(dll, #name); if (!name) { printf("missing %s\n", #name); return 3; }

int main(int argc, char** argv) {
  if (argc != 12) {
    fprintf(stderr, "usage: %s FMU_DIR GUID STEPS KP KD A1 A2 A3 T1 T2 T3\n", argv[0]);
    return 2;
  }
  char dll_path[4096], uri[4096];
  snprintf(dll_path, sizeof dll_path, "%s\\binaries\\win64\\deltasim_plant.dll", argv[1]);
  HMODULE dll = LoadLibraryA(dll_path);
  if (!dll) {
    printf("cannot load %s: error %lu\n", dll_path, (unsigned long)GetLastError());
    return 3;
  }
  LOAD(fmi2Instantiate) LOAD(fmi2SetupExperiment) LOAD(fmi2EnterInitializationMode) LOAD(fmi2ExitInitializationMode)
  LOAD(fmi2SetReal) LOAD(fmi2GetReal) LOAD(fmi2DoStep) LOAD(fmi2Terminate) LOAD(fmi2FreeInstance) LOAD(fmi2GetFMUstate)
  LOAD(fmi2SetFMUstate) LOAD(fmi2FreeFMUstate)
  snprintf(uri, sizeof uri, "file:///%s/resources", argv[1]);
  for (char* c = uri; *c; c++)
    if (*c == '\\') *c = '/';
  fmi2CallbackFunctions callbacks = {logger, calloc, free, NULL, NULL};
  fmi2Component c = fmi2Instantiate("win64", fmi2CoSimulation, argv[2], uri, &callbacks, fmi2False, fmi2True);
  if (!c) {
    printf("fmi2Instantiate failed\n");
    return 4;
  }
  int steps = atoi(argv[3]);
  double kp = atof(argv[4]), kd = atof(argv[5]), alpha0[3], hold[3], y[10], tau[3];
  for (int i = 0; i < 3; i++) {
    alpha0[i] = atof(argv[6 + i]);
    hold[i] = atof(argv[9 + i]);
  }
  const fmi2ValueReference outputs[10] = {3, 4, 5, 6, 7, 8, 9, 10, 11, 12}, inputs[3] = {0, 1, 2};
  fmi2SetupExperiment(c, fmi2False, 0.0, 0.0, fmi2False, 0.0);
  fmi2EnterInitializationMode(c);
  fmi2ExitInitializationMode(c);
  for (int k = 0; k <= steps; k++) {
    if (fmi2GetReal(c, outputs, 10, y) != fmi2OK) return 5;
    if (k % 100 == 0 || k == steps) {
      printf("step %d:", k);
      for (int i = 0; i < 10; i++) printf(" %.17g", y[i]);
      printf("\n");
    }
    if (k == steps) break;
    for (int i = 0; i < 3; i++) tau[i] = hold[i] + kp * (y[i] - alpha0[i]) + kd * y[3 + i];
    fmi2SetReal(c, inputs, 3, tau);
    if (fmi2DoStep(c, k * 0.001, 0.001, fmi2True) != fmi2OK) {
      printf("step %d failed\n", k);
      return 6;
    }
  }
  if (fmi2DoStep(c, steps * 0.001, 0.0015, fmi2True) == fmi2Discard) printf("refused\n");
  fmi2FMUstate state = NULL;
  double before[10], after[10];
  fmi2GetFMUstate(c, &state);
  fmi2GetReal(c, outputs, 10, before);
  fmi2DoStep(c, steps * 0.001, 0.005, fmi2True);
  fmi2SetFMUstate(c, state);
  fmi2GetReal(c, outputs, 3, after);
  if (memcmp(before, after, 3 * sizeof(double)) == 0) printf("restored\n");
  fmi2FreeFMUstate(c, &state);
  fmi2Terminate(c);
  fmi2FreeInstance(c);
  FreeLibrary(dll);
  printf("done\n");
  return 0;
}
