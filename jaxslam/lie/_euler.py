"""ZYX Euler angles ``(roll, pitch, yaw)`` in rad, ``R = Rz(yaw) Ry(pitch) Rx(roll)``.

Thesis 4.2.1 / 4.2.4.  The thesis writes the product as ``R = Rx(phi) Ry(theta) Rz(psi)``, but its
expanded matrix ``R_b^n`` is ``Rz(psi) Ry(theta) Rx(phi)``; we follow the expanded matrix (scipy ``from_euler("ZYX", [yaw, pitch, roll])``,
GTSAM ``Rot3.Ypr``).  The thesis' quaternion-to-Euler uses ``asin`` for pitch, which loses
accuracy near +-90 deg; here every extraction goes through ``atan2``.

``R`` is ``R_ned_frd`` (body FRD -> NED) for vehicle attitudes (ARCHITECTURE.md); quaternions are
Hamilton ``(w, x, y, z)`` with the same meaning and ``w >= 0``.  Ranges returned: roll and yaw in
(-pi, pi], pitch in [-pi/2, pi/2].

``matrix_to_euler`` extracts the angles *sequentially* (roll from the last row, then yaw from
``R Rx(-roll) = Rz(yaw) Ry(pitch)``, pitch from ``-R20`` and ``cos(pitch) = |R[2, 1:]|``), so
the angles reproduce ``R`` to rounding error even next to gimbal lock, where roll and yaw are
individually ill-conditioned.  At gimbal lock (``cos(pitch) < 1e-15``) roll is set to 0 and the
whole rotation about the vertical goes into yaw; no value or gradient is NaN there.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from jaxslam.lie import _so3 as so3

__all__ = [
    "rot_x",
    "rot_y",
    "rot_z",
    "euler_to_matrix",
    "euler_to_matrix_jit",
    "matrix_to_euler",
    "euler_to_quat",
    "quat_to_euler",
]

_LOCK_COS2 = 1e-30  # cos(pitch)^2 below which roll is set to 0 (error of that choice <= |cos(pitch)|)


def rot_x(a: Float[Array, ""]) -> Float[Array, "3 3"]:
    """Rotation about x by ``a`` rad."""
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(c), jnp.zeros_like(c)
    return jnp.stack([jnp.stack([o, z, z]), jnp.stack([z, c, -s]), jnp.stack([z, s, c])])


def rot_y(a: Float[Array, ""]) -> Float[Array, "3 3"]:
    """Rotation about y by ``a`` rad."""
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(c), jnp.zeros_like(c)
    return jnp.stack([jnp.stack([c, z, s]), jnp.stack([z, o, z]), jnp.stack([-s, z, c])])


def rot_z(a: Float[Array, ""]) -> Float[Array, "3 3"]:
    """Rotation about z by ``a`` rad."""
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(c), jnp.zeros_like(c)
    return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def euler_to_matrix(rpy: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """``R = Rz(yaw) Ry(pitch) Rx(roll)`` of ``rpy = (roll, pitch, yaw)`` (rad)."""
    cr, sr = jnp.cos(rpy[0]), jnp.sin(rpy[0])
    cp, sp = jnp.cos(rpy[1]), jnp.sin(rpy[1])
    cy, sy = jnp.cos(rpy[2]), jnp.sin(rpy[2])
    return jnp.stack(
        [
            jnp.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr]),
            jnp.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr]),
            jnp.stack([-sp, cp * sr, cp * cr]),
        ]
    )


# for host-side calls (alignment, IMU mounting): run eagerly, each of its operations would be
# compiled separately in every process (one executable here)
euler_to_matrix_jit = jax.jit(euler_to_matrix)


def matrix_to_euler(R: Float[Array, "3 3"]) -> Float[Array, "3"]:
    """``(roll, pitch, yaw)`` (rad) with ``R = Rz(yaw) Ry(pitch) Rx(roll)``; see module notes."""
    n2 = R[2, 1] * R[2, 1] + R[2, 2] * R[2, 2]  # cos(pitch)^2
    lock = n2 < _LOCK_COS2
    one, zero = jnp.ones_like(n2), jnp.zeros_like(n2)
    roll = jnp.where(
        lock, zero, jnp.arctan2(jnp.where(lock, zero, R[2, 1]), jnp.where(lock, one, R[2, 2]))
    )
    cp = jnp.where(lock, zero, jnp.sqrt(jnp.where(lock, one, n2)))
    pitch = jnp.arctan2(-R[2, 0], cp)
    cr, sr = jnp.cos(roll), jnp.sin(roll)
    # M = R Rx(-roll) = Rz(yaw) Ry(pitch): M01 = -sin(yaw), M11 = cos(yaw)
    m01 = R[0, 1] * cr - R[0, 2] * sr
    m11 = R[1, 1] * cr - R[1, 2] * sr
    yaw = jnp.arctan2(-m01, m11)
    return jnp.stack([roll, pitch, yaw])


def euler_to_quat(rpy: Float[Array, "3"]) -> Float[Array, "4"]:
    """Quaternion ``q_z(yaw) q_y(pitch) q_x(roll)`` (w, x, y, z), sign-normalised to ``w >= 0``."""
    cr, sr = jnp.cos(0.5 * rpy[0]), jnp.sin(0.5 * rpy[0])
    cp, sp = jnp.cos(0.5 * rpy[1]), jnp.sin(0.5 * rpy[1])
    cy, sy = jnp.cos(0.5 * rpy[2]), jnp.sin(0.5 * rpy[2])
    q = jnp.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )
    return jnp.where(q[0] < 0.0, -q, q)


def quat_to_euler(q: Float[Array, "4"]) -> Float[Array, "3"]:
    """``(roll, pitch, yaw)`` of a unit quaternion (through the matrix, same lock handling)."""
    return matrix_to_euler(so3.from_quat(q))
