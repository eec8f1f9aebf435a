"""The vertical axis as one more eq. (5) axis: RM-ISMC on the climb rate.

The collective maps onto the horizontal model term by term. Input ``u = T / T_hover - 1`` (the
thrust relative to the hover thrust, tilt-compensated by the runtime): its realised value
``theta_z`` is a first-order lag of ``k_thrust u`` with ``t_thrust_s`` (the motors' spin-up), the
vertical acceleration ``a = g theta_z - (2 C_v / m) v`` and the climb-rate measurement a lag of
``t_d_s``: eq. (5) with ``K_att, T_att`` replaced by ``k_thrust, t_thrust_s``. So the reference
model, the surface, the Kalman filter and the feed-forward law are the horizontal design's
functions, run on :func:`vertical_axis_gains`.

The realised collective is not measured (only the climb rate is): the filter is designed with a
measurement variance on it so large (:data:`UNMEASURED_R`) that its gain on that innovation is
nil, i.e. it estimates the collective from the commands and the climb rate alone.

:func:`flightctl.design.design` designs it with the horizontal axis (``Design.vertical``).
"""

from __future__ import annotations

import dataclasses

from flightctl.gains import Gains, ModelParams

UNMEASURED_R = 1.0e6  # measurement variance of the realised collective: the filter ignores it
VERTICAL_DESIGN_SPEED_MPS = 1.5  # the climb rate the authority check holds (the runtime's max climb)


def vertical_axis_gains(gains: Gains) -> Gains:
    """The horizontal file with the vertical model and tunables of ``[vertical]`` in its place."""
    v = gains.vertical
    if v is None:
        raise ValueError(f"{gains.name}: no [vertical] section")
    m = gains.model
    model = ModelParams(mass_kg=m.mass_kg, gravity_mps2=m.gravity_mps2, k_att=v.k_thrust, t_att_s=v.t_thrust_s,
                        c_v=v.c_v, t_d_s=v.t_d_s, t_delay_s=v.t_delay_s)
    return dataclasses.replace(
        gains, name=f"{gains.name} [vertical]", model=model, vertical=None,
        # the reference is always tuned to the collective's authority: the horizontal k_m fits a tilt
        reference_model=dataclasses.replace(gains.reference_model, tune=True, tune_step_mps=v.tune_step_mps,
                                            tune_mass_kg=0.0),
        ismc=dataclasses.replace(gains.ismc, c=v.c, delta=v.delta, u_max_rad=v.u_max),
        kalman=dataclasses.replace(gains.kalman, r=(UNMEASURED_R, v.r_vz), disturbance_q=v.disturbance_q),
        envelope=dataclasses.replace(gains.envelope, max_speed_mps=VERTICAL_DESIGN_SPEED_MPS))


def flies_vertical_rmismc(gains: Gains) -> bool:
    """The file asks for RM-ISMC on the vertical axis (else the altitude PI flies)."""
    return gains.vertical is not None and gains.vertical.controller == "rmismc"
