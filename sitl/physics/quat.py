"""Scalar quaternion and rotation helpers (Hamilton convention, w first).

A quaternion ``q = (w, x, y, z)`` rotates body-frame (FRD) vectors into the world frame (NED):
``v_ned = q * v_frd * q^-1``. This is the convention of MAVLink ATTITUDE_QUATERNION and
SET_ATTITUDE_TARGET ("FRD -> NED").

Everything here works on plain floats and tuples: the physics loop calls these functions at
hundreds of hertz, and at that size numpy's per-call overhead (about 1 us) costs more than the
arithmetic itself.
"""

from __future__ import annotations

import math

Quat = tuple[float, float, float, float]
Vec3 = tuple[float, float, float]

IDENTITY: Quat = (1.0, 0.0, 0.0, 0.0)


def mul(a: Quat, b: Quat) -> Quat:
    """Hamilton product ``a * b`` (apply b first, then a)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def conj(q: Quat) -> Quat:
    """Conjugate, the inverse of a unit quaternion."""
    return (q[0], -q[1], -q[2], -q[3])


def normalize(q: Quat) -> Quat:
    """Unit quaternion with a non-negative scalar part (one of the two equivalent signs)."""
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if n < 1e-12 or not math.isfinite(n):
        return IDENTITY
    if w < 0.0:
        n = -n
    return (w / n, x / n, y / n, z / n)


def rotate(q: Quat, v: Vec3) -> Vec3:
    """Rotate body vector v into the world frame: ``R(q) v``."""
    w, x, y, z = q
    vx, vy, vz = v
    # t = 2 q_vec x v ; v' = v + w t + q_vec x t  (the cheap form of q v q*)
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + y * tz - z * ty,
        vy + w * ty + z * tx - x * tz,
        vz + w * tz + x * ty - y * tx,
    )


def rotate_inv(q: Quat, v: Vec3) -> Vec3:
    """Rotate world vector v into the body frame: ``R(q)^T v``."""
    return rotate(conj(q), v)


def from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Quat:
    """Quaternion from ZYX (yaw, then pitch, then roll) Euler angles, as MAVLink/PX4 use."""
    cr, sr = math.cos(0.5 * roll_rad), math.sin(0.5 * roll_rad)
    cp, sp = math.cos(0.5 * pitch_rad), math.sin(0.5 * pitch_rad)
    cy, sy = math.cos(0.5 * yaw_rad), math.sin(0.5 * yaw_rad)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def to_euler(q: Quat) -> Vec3:
    """ZYX Euler angles (roll, pitch, yaw) in rad from a unit quaternion."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    pitch = math.asin(-1.0 if s < -1.0 else (1.0 if s > 1.0 else s))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return (roll, pitch, yaw)


def integrate(q: Quat, wx_radps: float, wy_radps: float, wz_radps: float, dt_s: float) -> Quat:
    """Propagate attitude by body rate omega over dt: ``q <- q * exp(omega dt / 2)``.

    Uses the exact exponential of the constant-rate rotation, so the quaternion stays on the
    unit sphere up to round-off (renormalised anyway).
    """
    ang = math.sqrt(wx_radps * wx_radps + wy_radps * wy_radps + wz_radps * wz_radps) * dt_s
    if ang < 1e-9:
        dq = (1.0, 0.5 * wx_radps * dt_s, 0.5 * wy_radps * dt_s, 0.5 * wz_radps * dt_s)
    else:
        s = math.sin(0.5 * ang) / ang * dt_s
        dq = (math.cos(0.5 * ang), wx_radps * s, wy_radps * s, wz_radps * s)
    return normalize(mul(q, dq))


def body_z_axis(q: Quat) -> Vec3:
    """World (NED) direction of the body z axis (down through the vehicle): third column of R."""
    w, x, y, z = q
    return (2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y))


def tilt_rad(q: Quat) -> float:
    """Angle between body z and world z (the tilt), in rad."""
    c = body_z_axis(q)[2]
    return math.acos(-1.0 if c < -1.0 else (1.0 if c > 1.0 else c))


def limit_tilt(q: Quat, tilt_max_rad: float) -> Quat:
    """Clamp the tilt of an attitude target to tilt_max, keeping its heading and tilt direction.

    The target is split into a yaw part and a tilt part ``q = q_tilt * q_yaw`` (tilt about a
    horizontal axis applied after yaw); only the tilt angle is reduced.
    """
    tilt = tilt_rad(q)
    if tilt <= tilt_max_rad:
        return q
    yaw = to_euler(q)[2]
    q_yaw = (math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw))
    q_tilt = mul(q, conj(q_yaw))
    # q_tilt is a rotation by `tilt` about a horizontal axis: rescale its angle.
    vx, vy = q_tilt[1], q_tilt[2]
    n = math.hypot(vx, vy)
    if n < 1e-12:
        return q
    half = 0.5 * tilt_max_rad
    s = math.sin(half) / n
    q_tilt_lim = (math.cos(half), vx * s, vy * s, 0.0)
    return normalize(mul(q_tilt_lim, q_yaw))


def from_tilt_vector_and_yaw(body_z_ned: Vec3, yaw_rad: float) -> Quat:
    """Attitude whose body z axis points along ``body_z_ned`` (unit, NED) with heading yaw.

    PX4's ``bodyzToAttitude``: build body x from the yaw direction projected perpendicular to
    body z, then the rotation matrix, then the quaternion.
    """
    zx, zy, zz = body_z_ned
    # y_c: heading-frame y axis; body_x = y_c x body_z, body_y = body_z x body_x
    ycx, ycy, ycz = -math.sin(yaw_rad), math.cos(yaw_rad), 0.0
    bx = (ycy * zz - ycz * zy, ycz * zx - ycx * zz, ycx * zy - ycy * zx)
    n = math.sqrt(bx[0] ** 2 + bx[1] ** 2 + bx[2] ** 2)
    if n < 1e-9:
        bx = (0.0, 0.0, 1.0)
        n = 1.0
    bx = (bx[0] / n, bx[1] / n, bx[2] / n)
    by = (zy * bx[2] - zz * bx[1], zz * bx[0] - zx * bx[2], zx * bx[1] - zy * bx[0])
    return from_matrix_columns(bx, by, (zx, zy, zz))


def from_matrix_columns(c0: Vec3, c1: Vec3, c2: Vec3) -> Quat:
    """Quaternion from a rotation matrix given by its columns (Shepperd's method)."""
    r00, r10, r20 = c0
    r01, r11, r21 = c1
    r02, r12, r22 = c2
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 > r11 and r00 > r22:
        s = math.sqrt(1.0 + r00 - r11 - r22) * 2.0
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 > r22:
        s = math.sqrt(1.0 + r11 - r00 - r22) * 2.0
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = math.sqrt(1.0 + r22 - r00 - r11) * 2.0
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    return normalize(q)
