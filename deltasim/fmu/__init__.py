"""The plant as an FMI 2.0 co-simulation FMU: keep a Simulink (or Modelica, or Python) controller and
let it drive deltasim's MuJoCo robot (``deltasim export-fmu``, ``docs/fmu.md``).

* `deltasim.fmu.variables` — the FMU's variables, value references and units;
* `deltasim.fmu.manifest` — what an FMU carries besides its code, for people and tools;
* `deltasim.fmu.native` — the slave in C (``native/deltasim_plant.c``) on MuJoCo's C library, compiled and cached;
* `deltasim.fmu.build` — `export_fmu`: the model description, the resources and the archive.

Nothing here is imported by ``import deltasim``; the FMU itself needs neither Python nor deltasim.
"""
