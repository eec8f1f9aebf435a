"""Pure control laws: numpy in, numpy out; no I/O, no clock, no globals.

Every horizontal-axis controller has the same interface::

    ctl = make_controller("rmismc", design)
    cmd = ctl.step(estimate, target_mps)   # estimate = [theta, a, v, v_d], returns AxisCommand
    ctl.reset()

The command ``u_rad`` is the attitude target of that axis, already limited to ``u_max_rad``.
"""

from flightctl.control.base import CONTROLLERS, AxisCommand, AxisController, make_controller
from flightctl.control.reference_model import ReferenceModelState


def __getattr__(name):
    # filterpy pulls in scipy.stats (~1.4 s): load the Kalman filter only when asked for
    if name == "SteadyStateKalman":
        from flightctl.control.kalman import SteadyStateKalman

        return SteadyStateKalman
    raise AttributeError(name)

__all__ = [
    "AxisCommand",
    "AxisController",
    "CONTROLLERS",
    "ReferenceModelState",
    "SteadyStateKalman",
    "make_controller",
]
