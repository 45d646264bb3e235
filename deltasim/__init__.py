"""deltasim: an open MuJoCo co-simulation of the 3-DOF delta robot of Angel & Viola (2018).

References
----------
L. Angel, J. Viola, "Fractional order PID for tracking control of a parallel robotic
manipulator type delta", ISA Transactions 79 (2018) 172-188.
"""

import os as _os

__version__ = "0.1.0"  # the only place: pyproject.toml reads it (dynamic version), logs record it

# MuJoCo fixes its OpenGL backend when it is first imported; without a display, offscreen
# rendering (replay --video) needs EGL (Mesa's software renderer works here).
OPENGL_CHOSEN_BY_USER = "MUJOCO_GL" in _os.environ
"""Whether MUJOCO_GL came from the user's environment (the CLI then leaves it alone)."""
if not _os.environ.get("DISPLAY"):
    _os.environ.setdefault("MUJOCO_GL", "egl")
