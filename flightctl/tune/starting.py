"""A starting gains file for a vehicle nobody has identified yet (``flightctl gains new``).

Pure: numbers in, a :class:`~flightctl.gains.Gains` out. The model is a placeholder of the
right order for a multirotor of that mass (attitude loop ``K_att`` 1, ``T_att`` 0.2 s with a
0.1 s dead time, drag 0.5 1/s, no velocity lag), so that the first design flies softly; the
tunables are the ones that held up on every airframe flightctl has flown (PX4 SIH hexacopter
and quadrotor, the SITL's hexacopters): the reference tuned from the tilt limit with the
feed-forward law and hedging, the force state in the Kalman filter, the integral on the
measured velocity. The envelope is conservative (3 m/s, 0.35 rad of tilt, 50 m leash) until a
tune has measured the vehicle.
"""

from __future__ import annotations

import math

from flightctl.gains import (EnvelopeParams, Gains, IsmcParams, KalmanParams, LqrIsmcParams, ModelParams, PidParams,
                             ReferenceModelParams)

PLACEHOLDER_K_ATT = 1.0
PLACEHOLDER_T_ATT_S = 0.2
PLACEHOLDER_DELAY_S = 0.1
PLACEHOLDER_DRAG_PER_S = 0.5  # 2 C_v / m
PLACEHOLDER_T_D_S = 0.02
DEFAULT_MAX_SPEED_MPS = 3.0
DEFAULT_MAX_TILT_RAD = 0.35  # 20 deg: far inside any autopilot's own tilt limit
DEFAULT_MAX_DISTANCE_M = 50.0
DEFAULT_ALTITUDE_BAND_M = (2.0, 50.0)
PAPER_K_M = (-15.0, -40.0, -3.0, -2.0)  # the paper's reference shape, scaled in time by the tuning
SURFACE_S = (-0.5268, 0.3255, 0.9954, 0.5511)  # the paper's surface on the extended error system


def starting_gains(mass_kg: float, max_speed_mps: float = DEFAULT_MAX_SPEED_MPS,
                   max_tilt_rad: float = DEFAULT_MAX_TILT_RAD, payload_kg: float = 0.0,
                   max_distance_m: float = DEFAULT_MAX_DISTANCE_M, name: str = "new_vehicle") -> Gains:
    """A conservative first gains file for a vehicle of ``mass_kg`` (kg) that must fly up to
    ``max_speed_mps`` (m/s) at most ``max_tilt_rad`` (rad), with up to ``payload_kg`` (kg) added."""
    for what, value, lo, hi in (("mass", mass_kg, 0.05, 500.0), ("max speed", max_speed_mps, 0.1, 50.0),
                                ("max tilt", max_tilt_rad, 0.05, 1.0), ("payload", payload_kg, 0.0, 500.0),
                                ("max distance", max_distance_m, 1.0, 100_000.0)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and lo <= value <= hi):
            raise ValueError(f"{what} must be in [{lo:g}, {hi:g}] (got {value!r})")
    return Gains(
        name=name,
        description=f"starting point for a {mass_kg:g} kg vehicle (flightctl gains new): placeholder model, "
                    "run flightctl tune to identify it",
        loop_rate_hz=50.0,
        model=ModelParams(mass_kg=mass_kg, gravity_mps2=9.81, k_att=PLACEHOLDER_K_ATT, t_att_s=PLACEHOLDER_T_ATT_S,
                          c_v=PLACEHOLDER_DRAG_PER_S * mass_kg / 2.0, t_d_s=PLACEHOLDER_T_D_S,
                          t_delay_s=PLACEHOLDER_DELAY_S),
        reference_model=ReferenceModelParams(k_m=PAPER_K_M, tune=True, tune_margin=0.1, tune_step_mps=0.4,
                                             feedforward=True, hedge=True),
        ismc=IsmcParams(s=SURFACE_S, c=4.0, delta=0.2, u_max_rad=max_tilt_rad, integrate_innovation=True),
        kalman=KalmanParams(q=0.1, r=(0.003, 0.02), disturbance_q=0.01),
        pid=PidParams(kp=-0.25, ki=-0.04, kd=0.0, derivative_on_measurement=True),
        lqr_ismc=LqrIsmcParams(rho=0.01, r_l=120.0, q_l=(0.5, 0.5, 1.0)),
        envelope=EnvelopeParams(max_speed_mps=max_speed_mps, mass_range_kg=(mass_kg, mass_kg + payload_kg),
                                max_distance_m=max_distance_m, altitude_band_m=DEFAULT_ALTITUDE_BAND_M),
    )


def starting_header(gains: Gains) -> str:
    """The comment block a starting file is written with."""
    env = gains.envelope
    return "\n".join([
        f"Starting gains for an unidentified {gains.model.mass_kg:g} kg vehicle (flightctl gains new).",
        "[model] is a placeholder (K_att 1, T_att 0.2 s, dead time 0.1 s, drag 0.5 1/s): do not fly",
        "missions on it; it is the --base of `flightctl tune`, which identifies the vehicle and designs.",
        f"Envelope: {env.max_speed_mps:g} m/s, tilt limit {gains.ismc.u_max_rad:g} rad, masses "
        f"{env.mass_range_kg[0]:g}-{env.mass_range_kg[1]:g} kg, leash {env.max_distance_m:g} m, "
        f"altitude {env.altitude_band_m[0]:g}-{env.altitude_band_m[1]:g} m.",
    ])
