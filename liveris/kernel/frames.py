"""Rotations and frame conversions, in plain floats.

Quaternions are (w, x, y, z), Hamilton convention, active rotation body -> world:
``v_world = R(q) v_body``. Euler angles are ZYX (yaw, then pitch, then roll):
``R = Rz(yaw) Ry(pitch) Rx(roll)`` (paper eq. 10). The predictor runs once per
sample on 3- and 4-vectors, where numpy's per-call overhead dominates, hence floats.
"""

from __future__ import annotations

import math

import numpy as np

Quat = tuple[float, float, float, float]
V3 = tuple[float, float, float]

GRAVITY_M_S2 = 9.80665
# Gravity in the world frame, NED: the accelerometer reads specific force, so the
# world acceleration is R f_body + G_NED (docs/frames.md, Gravity and specific force).
G_NED_M_S2: V3 = (0.0, 0.0, GRAVITY_M_S2)


def euler_zyx_to_quat(roll: float, pitch: float, yaw: float) -> Quat:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        cy * cp * cr + sy * sp * sr,
        cy * cp * sr - sy * sp * cr,
        cy * sp * cr + sy * cp * sr,
        sy * cp * cr - cy * sp * sr,
    )


def quat_to_euler_zyx(q: Quat) -> V3:
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    # Clamp: rounding can push |sin(pitch)| a hair above 1 at +-90 deg.
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return (roll, pitch, yaw)


def quat_mul(a: Quat, b: Quat) -> Quat:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def quat_normalize(q: Quat) -> Quat:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def rotvec_to_quat(v: V3) -> Quat:
    """Rotation vector (axis * angle, rad) to a unit quaternion (the exponential map)."""
    angle = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if angle < 1e-12:
        # Second-order series; exact to float precision at this size.
        return quat_normalize((1.0, v[0] / 2, v[1] / 2, v[2] / 2))
    s = math.sin(angle / 2) / angle
    return (math.cos(angle / 2), v[0] * s, v[1] * s, v[2] * s)


def quat_rotate(q: Quat, v: V3) -> V3:
    """R(q) v for a unit quaternion q."""
    w, x, y, z = q
    # v + 2 w (u x v) + 2 u x (u x v), u = (x, y, z)
    tx = 2 * (y * v[2] - z * v[1])
    ty = 2 * (z * v[0] - x * v[2])
    tz = 2 * (x * v[1] - y * v[0])
    return (
        v[0] + w * tx + (y * tz - z * ty),
        v[1] + w * ty + (z * tx - x * tz),
        v[2] + w * tz + (x * ty - y * tx),
    )


def quat_rotate_inverse(q: Quat, v: V3) -> V3:
    """R(q)^T v."""
    return quat_rotate((q[0], -q[1], -q[2], -q[3]), v)


def euler_zyx_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


# NED <-> NWU (and FRD <-> FLU) is a rotation by pi about x: T = diag(1, -1, -1).
# Conjugating R = Rz(yaw) Ry(pitch) Rx(roll) by T flips the signs of yaw and pitch.
def ned_to_nwu(v: V3) -> V3:
    return (v[0], -v[1], -v[2])


def euler_ned_to_nwu(e: V3) -> V3:
    return (e[0], -e[1], -e[2])


# The map is its own inverse.
nwu_to_ned = ned_to_nwu
euler_nwu_to_ned = euler_ned_to_nwu
frd_to_flu = ned_to_nwu


def wrap_pi(angle: float) -> float:
    """Angle to [-pi, pi)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi
