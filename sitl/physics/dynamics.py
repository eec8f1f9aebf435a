"""6-DOF rigid-body dynamics of a multirotor: NED world, FRD body, quaternion attitude.

Equations (per physics step dt, semi-implicit Euler, which is stable for this stiff-free body):

* translation: ``m dv/dt = R(q) [0, 0, -T]^T + m g e_z + R(q) F_drag,b + F_ground``
* drag in body axes on the air-relative velocity ``v_b = R^T (v - w)``:
  ``F_drag,b = -c1 v_b - c2 |v_b| v_b`` (per axis, linear + quadratic)
* rotation: ``J dw/dt = tau - w x (J w)`` with diagonal J about the CG
* torque about the CG from rotor thrust T_i at hub r_i with CG offset c:
  ``tau_x = sum -(y_i - c_y) T_i``, ``tau_y = sum (x_i - c_x) T_i``,
  ``tau_z = sum -s_i (k_Q/k_T) T_i``, plus the rotor-flapping moment
  ``tau_flap = k_flap (v_b,x e_y - v_b,y e_x)`` (rotor discs tilt away from the relative wind)
  and rotational damping ``-c_w w``.
* ground: the plane z = 0 (NED) pushes back; while the thrust is below the weight the vehicle
  rests on its gear (level, no rates, no slide); landed detection is left to the commander.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from . import quat


@dataclass(slots=True)
class BodyState:
    """True vehicle state. Positions m NED from home, velocities m/s, rates rad/s body."""

    pos_ned_m: list
    vel_ned_mps: list
    q: tuple
    rate_frd_radps: list
    specific_force_ned_mps2: tuple = (0.0, 0.0, -9.81)   # a - g, NED
    on_ground: bool = True

    @staticmethod
    def at_rest(gravity_mps2: float = 9.81) -> "BodyState":
        return BodyState([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], quat.IDENTITY, [0.0, 0.0, 0.0],
                         (0.0, 0.0, -gravity_mps2), True)

    @property
    def accel_frd_mps2(self) -> tuple:
        """Specific force in the body frame: what an ideal accelerometer reads (m/s^2)."""
        return quat.rotate_inv(self.q, self.specific_force_ned_mps2)


def rotor_wrench(thrust_n: list, rotor_xy_m: tuple, spins: tuple, torque_coeff_m: float,
                 cg_x_m: float, cg_y_m: float) -> tuple[float, float, float, float]:
    """Total thrust (N) and torque about the CG (N m) from rotor thrusts: see module doc."""
    t_sum = tx = ty = tz = 0.0
    for i in range(6):
        t = thrust_n[i]
        x, y = rotor_xy_m[i]
        t_sum += t
        tx -= y * t
        ty += x * t
        tz -= spins[i] * torque_coeff_m * t
    # rotor forces act at r_i - c: shifting the CG by c adds (c_y T, -c_x T, 0)
    return t_sum, tx + cg_y_m * t_sum, ty - cg_x_m * t_sum, tz


class RigidBody:
    """Integrates :class:`BodyState` given thrust, torque and wind. Mass/inertia may change."""

    def __init__(self, mass_kg: float, inertia_kg_m2: tuple, gravity_mps2: float,
                 linear_drag: tuple, quadratic_drag: tuple, flap_nm_s_per_m: float,
                 angular_damping: float):
        self.mass_kg = mass_kg
        self.inertia_kg_m2 = tuple(inertia_kg_m2)
        self.g = gravity_mps2
        self.c1 = tuple(linear_drag)
        self.c2 = tuple(quadratic_drag)
        self.k_flap = flap_nm_s_per_m
        self.c_w = angular_damping
        self.state = BodyState.at_rest(gravity_mps2)

    def set_mass_properties(self, mass_kg: float, inertia_kg_m2: tuple) -> None:
        self.mass_kg = mass_kg
        self.inertia_kg_m2 = tuple(inertia_kg_m2)

    def step(self, dt_s: float, thrust_n: float, tau_x: float, tau_y: float, tau_z: float,
             wind_ned_mps: tuple) -> BodyState:
        """Advance the state by dt_s (s) under body thrust (N, along -z) and torque (N m)."""
        s = self.state
        q = s.q
        m = self.mass_kg
        vn, ve, vd = s.vel_ned_mps
        # rotation matrix body->world from q, computed once and used both ways (hot path)
        w, x, y, z = q
        r00 = 1.0 - 2.0 * (y * y + z * z)
        r01 = 2.0 * (x * y - w * z)
        r02 = 2.0 * (x * z + w * y)
        r10 = 2.0 * (x * y + w * z)
        r11 = 1.0 - 2.0 * (x * x + z * z)
        r12 = 2.0 * (y * z - w * x)
        r20 = 2.0 * (x * z - w * y)
        r21 = 2.0 * (y * z + w * x)
        r22 = 1.0 - 2.0 * (x * x + y * y)
        # air-relative velocity in the body frame: R^T (v - w)
        an_, ae_, ad_ = vn - wind_ned_mps[0], ve - wind_ned_mps[1], vd - wind_ned_mps[2]
        vbx = r00 * an_ + r10 * ae_ + r20 * ad_
        vby = r01 * an_ + r11 * ae_ + r21 * ad_
        vbz = r02 * an_ + r12 * ae_ + r22 * ad_
        c1, c2 = self.c1, self.c2
        fbx = -c1[0] * vbx - c2[0] * abs(vbx) * vbx
        fby = -c1[1] * vby - c2[1] * abs(vby) * vby
        fbz = -c1[2] * vbz - c2[2] * abs(vbz) * vbz - thrust_n
        inv_m = 1.0 / m
        an = (r00 * fbx + r01 * fby + r02 * fbz) * inv_m
        ae = (r10 * fbx + r11 * fby + r12 * fbz) * inv_m
        ad = (r20 * fbx + r21 * fby + r22 * fbz) * inv_m + self.g

        # rotational dynamics, diagonal inertia: J w' = tau - w x J w
        wx, wy, wz = s.rate_frd_radps
        jx, jy, jz = self.inertia_kg_m2
        tx = tau_x - self.k_flap * vby - self.c_w * wx
        ty = tau_y + self.k_flap * vbx - self.c_w * wy
        tz = tau_z - self.c_w * wz
        wx_n = wx + dt_s * (tx - (jz - jy) * wy * wz) / jx
        wy_n = wy + dt_s * (ty - (jx - jz) * wz * wx) / jy
        wz_n = wz + dt_s * (tz - (jy - jx) * wx * wy) / jz

        vn_n, ve_n, vd_n = vn + an * dt_s, ve + ae * dt_s, vd + ad * dt_s
        pn, pe, pd = s.pos_ned_m
        pn += vn_n * dt_s
        pe += ve_n * dt_s
        pd += vd_n * dt_s
        # q <- q * (1, w dt / 2), renormalised: the rotation per step is below 0.01 rad, so
        # the truncation error (third order in the angle) is far below the sensor noise
        hx, hy, hz = 0.5 * dt_s * wx_n, 0.5 * dt_s * wy_n, 0.5 * dt_s * wz_n
        qw = w - x * hx - y * hy - z * hz
        qx = x + w * hx + y * hz - z * hy
        qy = y + w * hy - x * hz + z * hx
        qz = z + w * hz + x * hy - y * hx
        inv_n = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        q_n = (qw * inv_n, qx * inv_n, qy * inv_n, qz * inv_n)

        on_ground = False
        if pd >= 0.0:
            # ground contact: no penetration; resting on the gear while thrust < weight
            pd = 0.0
            if vd_n > 0.0:
                vd_n = 0.0
            on_ground = True
            if thrust_n < m * self.g:
                vn_n = ve_n = vd_n = 0.0
                yaw = quat.to_euler(q_n)[2]
                q_n = (math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw))
                wx_n = wy_n = 0.0
                wz_n *= 0.5
        # specific force (NED) from the actual change of velocity, so it includes the ground
        # reaction; rotated into the body frame only when the IMU samples it
        inv_dt = 1.0 / dt_s
        s.specific_force_ned_mps2 = ((vn_n - vn) * inv_dt, (ve_n - ve) * inv_dt,
                                     (vd_n - vd) * inv_dt - self.g)
        s.pos_ned_m[0], s.pos_ned_m[1], s.pos_ned_m[2] = pn, pe, pd
        s.vel_ned_mps[0], s.vel_ned_mps[1], s.vel_ned_mps[2] = vn_n, ve_n, vd_n
        s.rate_frd_radps[0], s.rate_frd_radps[1], s.rate_frd_radps[2] = wx_n, wy_n, wz_n
        s.q = q_n
        s.on_ground = on_ground
        return s
