"""Pure control laws: numpy in, numpy out; no I/O, no clock, no globals.

Every horizontal-axis controller has the same interface::

    ctl = make_controller("rmismc", design)
    cmd = ctl.step(estimate, target_mps)   # estimate = [theta, a, v, v_d], returns AxisCommand
    ctl.reset()

The command ``u_rad`` is the attitude target of that axis, already limited to ``u_max_rad``.
"""

from flightctl.control.base import AxisCommand, AxisController, make_controller, CONTROLLERS
from flightctl.control.kalman import SteadyStateKalman
from flightctl.control.reference_model import ReferenceModelState

__all__ = [
    "AxisCommand",
    "AxisController",
    "CONTROLLERS",
    "ReferenceModelState",
    "SteadyStateKalman",
    "make_controller",
]
