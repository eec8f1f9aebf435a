"""The parameters a gains file holds, as frozen dataclasses: the fitted velocity model (the
paper's Table 1) and the tunables of every controller (Table 2). No I/O: :mod:`flightctl.gains.schema`
checks a parsed document field by field and builds these; :mod:`flightctl.gains.files` reads and writes them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass


class GainsError(ValueError):
    """A gains file is missing, malformed or describes an unusable design (one line)."""


@dataclass(frozen=True)
class ModelParams:
    """Velocity model of eq. (5)-(6).

    ``c_v`` enters the dynamics as ``-2 C_v / m`` (1/s) on the acceleration state.
    """

    mass_kg: float
    gravity_mps2: float
    k_att: float
    t_att_s: float
    c_v: float
    t_d_s: float
    t_delay_s: float = 0.0  # pure attitude dead time (not in eq. 5; 0: the paper's model)


@dataclass(frozen=True)
class ReferenceModelParams:
    """``A_m = [[k0, 0, 0], [k1, k2, k3], [0, 1, 0]]`` of eq. (11); all k negative.

    Beyond the paper (all off by default, docs/design.md "Beyond the paper: the reference from
    the vehicle's limits"):

    - ``tune``: scale the shape ``k_m`` in time (``[l k0, l k1, l k2, l^2 k3]``) to the fastest
      ``l`` whose response to a ``tune_step_mps`` step (0: the envelope's top speed) needs no
      more than ``(1 - tune_margin) u_max_rad`` of attitude target, at the mass ``tune_mass_kg``
      (0: the lightest of the envelope, the most drag per kg), given K_att, T_att and the drag;
    - ``feedforward``: the sliding law follows the reference's physically consistent state
      (``theta = (a_m + d v_m) / g``) and feeds forward the attitude target that makes the model
      fly it (``u_ff``, from the reference's acceleration and its rate);
    - ``hedge``: what the limits take off the command is taken off the reference's input too
      (pseudo-control hedging), so a step beyond the vehicle's authority neither winds the law
      up nor overshoots.
    """

    k_m: tuple[float, float, float, float]
    tune: bool = False
    tune_margin: float = 0.1
    tune_step_mps: float = 0.0
    tune_mass_kg: float = 0.0
    feedforward: bool = False
    hedge: bool = False


@dataclass(frozen=True)
class IsmcParams:
    """Sliding surface ``S`` (1x4), switching gain ``c``, boundary ``delta``, output limit.

    ``integrate_innovation``: integrate ``(v_hat - v_m) + (v_meas - v_d_hat)`` instead of
    ``v_hat - v_m``, so the integral drives the *measured* velocity to the reference even
    when model mismatch leaves the Kalman estimate biased (not in the paper; off for it).
    """

    s: tuple[float, float, float, float]
    c: float
    delta: float
    u_max_rad: float
    integrate_innovation: bool


@dataclass(frozen=True)
class KalmanParams:
    """Input noise variance ``q``, measurement noise variances ``r`` on [theta, v_d], and
    ``disturbance_q``: variance of an unmodelled acceleration disturbance on ``a`` per tick
    ((m/s^2)^2; drag mismatch, wind). The paper has none (0): the filter is then designed on
    the three states input noise excites (docs/design.md, "The Kalman filter's invariant mode").

    ``tilt_bias_tau_s`` (0: off, the paper's): the attitude loop's steady tilt error (what it loses
    of every command: a weak motor's torque it cannot trim, PX4's own tilt bias) learnt from the
    filter's attitude innovation over this time, and fed forward (the runtime's RM-ISMC,
    :class:`flightctl.control.fast.RmIsmcAxisTick`). A matched disturbance the switching term alone
    holds only up to its authority.

    ``hover_r_v`` (0: off): the velocity's measurement variance while the vehicle holds a zero
    velocity target (after :data:`flightctl.runtime.design_schedule.HOVER_AFTER_S`; a hover variant of
    the design, :func:`flightctl.design.hover_variant`): an estimator's slow error is then most of
    what the measurement says, and the law would tilt to cancel it."""

    q: float
    r: tuple[float, float]
    disturbance_q: float
    tilt_bias_tau_s: float = 0.0
    hover_r_v: float = 0.0


@dataclass(frozen=True)
class PidParams:
    """Method A: PID on the velocity error ``v - r`` (Table 2 gains are negative)."""

    kp: float
    ki: float
    kd: float
    derivative_on_measurement: bool


@dataclass(frozen=True)
class LqrIsmcParams:
    """Method B of ref. [28]: switching gain ``rho``, LQR weights ``r_l`` and diag ``q_l``."""

    rho: float
    r_l: float
    q_l: tuple[float, float, float]


@dataclass(frozen=True)
class EnvelopeParams:
    """The flight envelope: top speed and payload (mass) range the design must cover, and the
    leash the runtime keeps (distance from where flightctl took control, altitude band above
    the local origin, m)."""

    max_speed_mps: float
    mass_range_kg: tuple[float, float]
    max_distance_m: float = 200.0
    altitude_band_m: tuple[float, float] = (1.0, 120.0)


@dataclass(frozen=True)
class VerticalParams:
    """The vertical axis (optional ``[vertical]``; without it the altitude PI flies).

    ``controller``: ``"pi"`` (altitude P around a climb-rate PI, the runtime's default gains) or
    ``"rmismc"``: altitude P (``kp_z``, 1/s; ``ki_z`` 1/s^2 an integral, for a climb rate that
    disagrees with the altitude: PX4's EKF's drifts from its own altitude at speed) around RM-ISMC
    on the climb rate; either closes on the reported climb rate less its drift from the altitude's
    derivative, learnt over ``climb_blend_s`` (0: as reported; :class:`flightctl.runtime.vertical.ClimbRate`).
    For RM-ISMC the
    collective is eq. (5)'s input: ``u = thrust / hover_thrust - 1`` (dimensionless, the vertical
    acceleration it asks is ``g u``), its realised value the first-order lag ``k_thrust``,
    ``t_thrust_s`` (the motors' spin-up and the autopilot's thrust path), ``c_v`` the vertical
    drag (as eq. 5's ``2 C_v / m``), ``t_d_s`` the climb-rate measurement's lag, ``t_delay_s``
    a dead time; ``u_max`` the authority (a fraction of the hover thrust: 1.0, twice the hover
    thrust, so that a payload the hover thrust does not know of is still held; 0.4 fell with the
    +81.5 % payload unlearnt), ``c``/``delta`` the
    switching law, ``r_vz`` the climb rate's noise variance ((m/s)^2) and ``disturbance_q`` the
    filter's force state (c 4 and 0.02: a hover thrust 45 % short is caught within 3.6 m, the PI's
    5.4 m; c 1.5 and 0.002 sank 15 m; tests/unit/test_vertical.py); ``tune_step_mps`` the climb-rate step the reference is tuned on (shaped to
    0.9 ``u_max``: 1.25 m/s at 1.0 is the speed of 0.5 m/s at 0.4). The
    surface ``s`` and the reference shape are the horizontal ones (design checks stability).
    """

    controller: str = "pi"
    kp_z: float = 0.8
    ki_z: float = 0.0
    climb_blend_s: float = 0.0
    k_thrust: float = 1.0
    t_thrust_s: float = 0.08
    c_v: float = 0.25
    t_d_s: float = 0.2
    t_delay_s: float = 0.0
    u_max: float = 1.0
    c: float = 4.0
    delta: float = 0.2
    r_vz: float = 0.02
    disturbance_q: float = 0.02
    tune_step_mps: float = 1.25


VERTICAL_CONTROLLERS = ("pi", "rmismc")


@dataclass(frozen=True)
class Gains:
    """Everything a gains file holds."""

    name: str
    description: str
    loop_rate_hz: float
    model: ModelParams
    reference_model: ReferenceModelParams
    ismc: IsmcParams
    kalman: KalmanParams
    pid: PidParams
    lqr_ismc: LqrIsmcParams
    envelope: EnvelopeParams
    vertical: VerticalParams | None = None  # no [vertical]: the altitude PI

    @property
    def dt_s(self) -> float:
        """Controller period (s)."""
        return 1.0 / self.loop_rate_hz

    def with_model(self, **changes: float) -> "Gains":
        """A copy with some model parameters replaced (e.g. ``mass_kg=7.96``)."""
        return dataclasses.replace(self, model=dataclasses.replace(self.model, **changes))
