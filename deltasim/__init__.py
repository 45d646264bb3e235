"""deltasim: an open MuJoCo co-simulation of the 3-DOF delta robot of Angel & Viola (2018).

References
----------
L. Angel, J. Viola, "Fractional order PID for tracking control of a parallel robotic
manipulator type delta", ISA Transactions 79 (2018) 172-188.
"""

__version__ = "0.1.0"
