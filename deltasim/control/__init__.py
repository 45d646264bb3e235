"""Controllers of the delta: the interface any controller implements, and the paper's own.

`Controller` (with its `Sensors` and `Reference` records) is what a controller is given and must
give back each control step; `PlannedController` is its planned form. The paper's controllers are
computed torque (`deltasim.control.ctc.ComputedTorque`, eq. 25) around an `OuterLoop`: the IOPID
(eq. 28, `deltasim.control.pid`) or the FOPID (eq. 35, `deltasim.control.fopid`), tuned by
`deltasim.control.tuning`.

References
----------
Angel & Viola (2018), eq. (23)-(42).
"""

from __future__ import annotations

from deltasim.control.gain_sets import FOPIDGains, IOPIDGains
from deltasim.control.gains import load_gains, make_controller
from deltasim.control.interface import Controller, OuterLoop, PlannedController, Reference, Sensors

__all__ = [
    "Controller",
    "FOPIDGains",
    "IOPIDGains",
    "OuterLoop",
    "PlannedController",
    "Reference",
    "Sensors",
    "load_gains",
    "make_controller",
]
