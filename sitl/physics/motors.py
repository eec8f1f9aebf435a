"""Hexacopter X rotor geometry, control allocation (mixer) and motor spin-up dynamics.

Geometry (PX4 ``hexa_x``), body FRD, angles from the nose, clockwise seen from above:

====== ======= ========= =====
rotor  angle   position  spin
====== ======= ========= =====
1      90 deg  right     CW
2      270 deg left      CCW
3      330 deg front-l.  CW
4      150 deg rear-r.   CCW
5      30 deg  front-r.  CCW
6      210 deg rear-l.   CW
====== ======= ========= =====

Per rotor i at ``r_i = (x_i, y_i, 0)`` with thrust ``T_i`` along -z body:
``tau_roll = -y_i T_i``, ``tau_pitch = x_i T_i``, ``tau_yaw = -s_i k_Q/k_T T_i``
(s_i = +1 for CW: the rotor's drag torque acts on the body against its spin).

Motor model: the command ``u`` in [0, 1] sets the rotor-speed target
``omega_cmd = omega_max sqrt(u)`` (an ESC with thrust linearisation, so static thrust is
``u T_max``); rotor speed follows with a first-order lag tau:
``d omega/dt = (omega_cmd - omega) / tau``; ``T = k_T omega^2``, ``Q = k_Q omega^2``.
"""

from __future__ import annotations

import math

import numpy as np

# (angle_deg, spin) in PX4 hexa_x order; spin +1 = CW seen from above
HEXA_X_LAYOUT: tuple[tuple[float, int], ...] = (
    (90.0, +1), (270.0, -1), (330.0, +1), (150.0, -1), (30.0, -1), (210.0, +1),
)


def rotor_positions_m(arm_length_m: float) -> tuple[tuple[float, float], ...]:
    """Rotor hub (x, y) positions in the body frame, m."""
    return tuple((arm_length_m * math.cos(math.radians(a)),
                  arm_length_m * math.sin(math.radians(a))) for a, _ in HEXA_X_LAYOUT)


def effectiveness_matrix(arm_length_m: float, torque_coeff_m: float) -> np.ndarray:
    """4x6 matrix E mapping rotor thrusts (N) to [tau_x, tau_y, tau_z (N m), thrust (N)]."""
    pos = rotor_positions_m(arm_length_m)
    e = np.zeros((4, 6))
    for i, ((x, y), (_, spin)) in enumerate(zip(pos, HEXA_X_LAYOUT)):
        e[:, i] = (-y, x, -spin * torque_coeff_m, 1.0)
    return e


class Mixer:
    """Desired torque + collective thrust -> normalized motor commands, with desaturation.

    Allocation is the pseudo-inverse of the effectiveness matrix about the rotor centre (the
    mixer does not know a CG offset, like PX4's). Saturation priorities like PX4 without
    airmode: roll/pitch first (shift the collective to fit, then scale roll/pitch), yaw last.
    """

    def __init__(self, arm_length_m: float, torque_coeff_m: float, max_thrust_n: float,
                 idle_norm: float):
        pinv = np.linalg.pinv(effectiveness_matrix(arm_length_m, torque_coeff_m)) / max_thrust_n
        # plain tuples: the mixer runs every physics step
        self._roll = tuple(float(v) for v in pinv[:, 0])
        self._pitch = tuple(float(v) for v in pinv[:, 1])
        self._yaw = tuple(float(v) for v in pinv[:, 2])
        self._thr = tuple(float(v) for v in pinv[:, 3])
        self._rp = tuple(zip(self._roll, self._pitch))
        self._rpy = tuple(zip(self._roll, self._pitch, self._yaw))
        self.max_collective_n = 6.0 * max_thrust_n
        self.idle_norm = idle_norm
        self.saturated = False

    def mix(self, tau_x_nm: float, tau_y_nm: float, tau_z_nm: float,
            thrust_norm: float) -> list[float]:
        """Motor commands u_i in [idle, 1] for torques (N m) and collective thrust_norm (0..1).

        ``thrust_norm`` is the mean motor command (collective / (6 T_max)).
        """
        # fast path (almost every call in hover and cruise): nothing saturates
        fast = [thrust_norm + r * tau_x_nm + p * tau_y_nm + y * tau_z_nm
                for r, p, y in self._rpy]
        if min(fast) >= self.idle_norm and max(fast) <= 1.0:
            self.saturated = False
            return fast
        rp = [r * tau_x_nm + p * tau_y_nm for r, p in self._rp]
        lo, hi = min(rp), max(rp)
        span = hi - lo
        sat = False
        if span > 1.0:            # roll/pitch alone exceed the range: scale them down
            k = 1.0 / span
            rp = [v * k for v in rp]
            lo, hi = lo * k, hi * k
            sat = True
        c = thrust_norm
        if c + hi > 1.0:          # upper saturation: give up collective
            c = 1.0 - hi
            sat = True
        if c + lo < 0.0:          # lower saturation: raise collective just enough
            c = -lo
            sat = True
        u = [c + v for v in rp]
        # yaw last: scale it so no motor leaves [0, 1]
        yw = [y * tau_z_nm for y in self._yaw]
        k = 1.0
        for ui, yi in zip(u, yw):
            if yi > 0.0 and ui + yi > 1.0:
                k = min(k, (1.0 - ui) / yi)
            elif yi < 0.0 and ui + yi < 0.0:
                k = min(k, -ui / yi)
        if k < 1.0:
            sat = True
            k = max(k, 0.0)
        idle = self.idle_norm
        out = [ui + k * yi for ui, yi in zip(u, yw)]
        if min(out) < idle or max(out) > 1.0:
            out = [idle if v < idle else (1.0 if v > 1.0 else v) for v in out]
        self.saturated = sat
        return out


class MotorBank:
    """Six rotors with first-order speed lag; thrust and drag torque quadratic in speed."""

    def __init__(self, max_thrust_n: float, max_speed_radps: float, tau_s: float,
                 torque_coeff_m: float, dt_s: float):
        self.k_thrust = max_thrust_n / max_speed_radps ** 2          # N / (rad/s)^2
        self.torque_coeff_m = torque_coeff_m                          # k_Q / k_T
        self.max_speed_radps = max_speed_radps
        # exact discretisation of the first-order lag over one physics step
        self.alpha = 1.0 - math.exp(-dt_s / tau_s)
        self.speed_radps = [0.0] * 6
        self.thrust_n = [0.0] * 6
        # per-rotor thrust multipliers (a failed or damaged motor); None: all healthy
        self.thrust_scale: tuple | None = None

    def set_thrust_scale(self, scale: tuple | None) -> None:
        """Rotor i gives only scale[i] of its thrust (and drag torque); None: all healthy.

        The mixer is not told (PX4 without motor-failure detection): the attitude and
        position loops see the lost thrust only through the vehicle's motion."""
        if scale is not None and all(k == 1.0 for k in scale):
            scale = None
        self.thrust_scale = None if scale is None else tuple(float(k) for k in scale)

    def reset(self) -> None:
        self.speed_radps = [0.0] * 6
        self.thrust_n = [0.0] * 6

    def speed_targets(self, command_norm: list[float]) -> list[float]:
        """Rotor-speed targets omega_cmd = omega_max sqrt(u) (rad/s) for commands u."""
        wmax = self.max_speed_radps
        return [wmax * math.sqrt(u) if u > 0.0 else 0.0 for u in command_norm]

    def set_geometry(self, rotor_xy_m: tuple, spins: tuple, cg_x_m: float, cg_y_m: float) -> None:
        """Per-rotor torque arms about the CG for :meth:`step_wrench` (dynamics.rotor_wrench)."""
        kq = self.torque_coeff_m
        self._arms = tuple((-(y - cg_y_m), x - cg_x_m, -s * kq)
                           for (x, y), s in zip(rotor_xy_m, spins))

    def step_wrench(self, speed_target_radps: list[float]) -> tuple[float, float, float, float]:
        """Advance rotor speeds one step and return (thrust N, tau_x, tau_y, tau_z N m).

        Fused form of :meth:`step` + :func:`sitl.physics.dynamics.rotor_wrench` for the hot loop
        (400 Hz); unrolled over the six rotors because a Python loop costs more than the maths.
        """
        a, k = self.alpha, self.k_thrust
        sp, th = self.speed_radps, self.thrust_n
        c0, c1, c2, c3, c4, c5 = speed_target_radps
        w0 = sp[0] + a * (c0 - sp[0])
        w1 = sp[1] + a * (c1 - sp[1])
        w2 = sp[2] + a * (c2 - sp[2])
        w3 = sp[3] + a * (c3 - sp[3])
        w4 = sp[4] + a * (c4 - sp[4])
        w5 = sp[5] + a * (c5 - sp[5])
        sp[:] = (w0, w1, w2, w3, w4, w5)
        t0, t1, t2, t3, t4, t5 = (k * w0 * w0, k * w1 * w1, k * w2 * w2, k * w3 * w3,
                                  k * w4 * w4, k * w5 * w5)
        if self.thrust_scale is not None:
            s0, s1, s2, s3, s4, s5 = self.thrust_scale
            t0, t1, t2, t3, t4, t5 = s0 * t0, s1 * t1, s2 * t2, s3 * t3, s4 * t4, s5 * t5
        th[:] = (t0, t1, t2, t3, t4, t5)
        (x0, y0, z0), (x1, y1, z1), (x2, y2, z2), (x3, y3, z3), (x4, y4, z4), (x5, y5, z5) = \
            self._arms
        return (t0 + t1 + t2 + t3 + t4 + t5,
                x0 * t0 + x1 * t1 + x2 * t2 + x3 * t3 + x4 * t4 + x5 * t5,
                y0 * t0 + y1 * t1 + y2 * t2 + y3 * t3 + y4 * t4 + y5 * t5,
                z0 * t0 + z1 * t1 + z2 * t2 + z3 * t3 + z4 * t4 + z5 * t5)

    def step(self, command_norm: list[float]) -> list[float]:
        """Advance rotor speeds one step toward the commands; returns thrusts (N)."""
        a, wmax, k = self.alpha, self.max_speed_radps, self.k_thrust
        sp = self.speed_radps
        th = self.thrust_n
        for i in range(6):
            u = command_norm[i]
            w_cmd = wmax * math.sqrt(u) if u > 0.0 else 0.0
            w = sp[i] + a * (w_cmd - sp[i])
            sp[i] = w
            th[i] = k * w * w * (1.0 if self.thrust_scale is None else self.thrust_scale[i])
        return list(th)

    def mean_speed_fraction(self) -> float:
        """Mean rotor speed / max speed (drives the vibration model)."""
        return sum(self.speed_radps) / (6.0 * self.max_speed_radps)
