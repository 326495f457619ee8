"""Fusion-friendly strapdown INS kernels on structure-of-arrays (any leading batch shape ``...``).

The INS step of `jaxslam.models.ins.propagate` and the NED-left retraction pair
(`jaxslam.models.ins.retract` / `local`) written without 3x3 ``dot`` ops and without gathers:
every matrix-vector and matrix-matrix product is spelled out component-wise (slices,
multiplies, adds) and Shepperd's quaternion picks its pivot with ``where`` instead of
``argmax`` + indexing. XLA's CPU backend then fuses a whole step into a few loop fusions instead
of ~50 small thunks, and the same code runs on one state (shapes ``(3, 3)``, ``(3,)``) or on all
sigma points of the UKF-M at once (``(N, 3, 3)``, ``(N, 3)``; ``jax.vmap`` of the single-state
functions gives the same batched elementwise program).

Numerics are those of `jaxslam.lie.so3` (same Taylor branches and thresholds; ``Gamma_2`` uses the
4-term series of `jaxslam.lie._numerics` below ``theta = 1e-2``); tests compare against the
plain matrix formulas (`reference_propagate_step`) to 1e-13.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from jaxslam.kernels._lie import _quat_log_batch
from jaxslam.lie import _numerics as nm

__all__ = [
    "mv",
    "mm_terms",
    "mtv",
    "mm",
    "mmt",
    "cross",
    "so3_exp",
    "so3_log",
    "rot_coeffs",
    "ins_step",
    "retract_left",
    "local_left",
]


def mv(R: Float[Array, "... 3 3"], v: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """``R v`` component-wise."""
    return R[..., :, 0] * v[..., None, 0] + R[..., :, 1] * v[..., None, 1] + R[..., :, 2] * v[..., None, 2]


def mtv(R: Float[Array, "... 3 3"], v: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """``R^T v`` component-wise."""
    return R[..., 0, :] * v[..., 0, None] + R[..., 1, :] * v[..., 1, None] + R[..., 2, :] * v[..., 2, None]


def mm(A: Float[Array, "... 3 3"], B: Float[Array, "... 3 3"]) -> Float[Array, "... 3 3"]:
    """``A B`` component-wise."""
    return (
        A[..., :, 0, None] * B[..., None, 0, :]
        + A[..., :, 1, None] * B[..., None, 1, :]
        + A[..., :, 2, None] * B[..., None, 2, :]
    )


def mm_terms(a: Float[Array, "... n k"], b: Float[Array, "... k m"]) -> Float[Array, "... n m"]:
    """``a @ b`` for any small inner dimension ``k`` as an explicit sum of ``k`` broadcast
    products (elementwise only): XLA fuses it with its neighbours instead of a library call or a
    multiply-reduce fusion per product (the affine prefix of the epoch engine, the rank-d terms
    of the ESKF update)."""
    out = a[..., :, 0:1] * b[..., 0:1, :]
    for k in range(1, a.shape[-1]):
        out = out + a[..., :, k : k + 1] * b[..., k : k + 1, :]
    return out


def mmt(A: Float[Array, "... 3 3"], B: Float[Array, "... 3 3"]) -> Float[Array, "... 3 3"]:
    """``A B^T`` component-wise."""
    return (
        A[..., :, 0, None] * B[..., None, :, 0]
        + A[..., :, 1, None] * B[..., None, :, 1]
        + A[..., :, 2, None] * B[..., None, :, 2]
    )


def cross(a: Float[Array, "... 3"], b: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """``a x b`` component-wise."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return jnp.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def rot_coeffs(w: Float[Array, "... 3"]) -> tuple[Array, Array, Array, Array, Array]:
    """``(theta2, a, b, c, d)`` of rotation vectors ``w``: ``a = sin t/t``, ``b = (1-cos t)/t^2``,
    ``c = (t - sin t)/t^3``, ``d = (t^2 + 2 cos t - 2)/(2 t^4)`` (Taylor below ``t = 1e-2``)."""
    theta2, a, b, c = nm.rotation_coefficients(w)
    small, t2, t = nm.safe_theta(theta2, nm.small_angle(w))
    d = jnp.where(small, nm.poly(theta2, nm.Q2), (t2 + 2.0 * jnp.cos(t) - 2.0) / (2.0 * t2 * t2))
    return theta2, a, b, c, d


def _rodrigues(w, theta2, a, b):
    """``I + a W + b W^2`` with ``W^2 = w w^T - theta2 I`` (component-wise)."""
    eye = jnp.eye(3, dtype=w.dtype)
    wx, wy, wz = w[..., 0], w[..., 1], w[..., 2]
    z = jnp.zeros_like(wx)
    W = jnp.stack(
        [jnp.stack([z, -wz, wy], -1), jnp.stack([wz, z, -wx], -1), jnp.stack([-wy, wx, z], -1)], -2
    )
    return (
        eye * (1.0 - b * theta2)[..., None, None]
        + a[..., None, None] * W
        + b[..., None, None] * (w[..., :, None] * w[..., None, :])
    )


def so3_exp(w: Float[Array, "... 3"]) -> Float[Array, "... 3 3"]:
    """Rodrigues ``Exp(w)`` (rad)."""
    theta2, a, b, _, _ = rot_coeffs(w)
    return _rodrigues(w, theta2, a, b)


def _small_exp(w: Float[Array, "... 3"]) -> Float[Array, "... 3 3"]:
    """``Exp(w)`` by its Taylor series ``I + W + W^2/2 + W^3/6 + W^4/24`` (no branch, no sqrt):
    for the Earth-rate rotation of one step (``|w| = 7.3e-5 rad/s * dt``), where the
    truncation error ``|w|^5 / 120`` is below 1e-17 for any ``dt < 100 s``."""
    eye = jnp.eye(3, dtype=w.dtype)
    theta2 = jnp.sum(w * w, axis=-1)[..., None, None]
    wx, wy, wz = w[..., 0], w[..., 1], w[..., 2]
    z = jnp.zeros_like(wx)
    W = jnp.stack(
        [jnp.stack([z, -wz, wy], -1), jnp.stack([wz, z, -wx], -1), jnp.stack([-wy, wx, z], -1)], -2
    )
    W2 = w[..., :, None] * w[..., None, :] - theta2 * eye  # W^2; W^3 = -theta2 W, W^4 = -theta2 W^2
    return eye + (1.0 - theta2 / 6.0) * W + (0.5 - theta2 / 24.0) * W2


def _to_quat(R: Float[Array, "... 3 3"]) -> Float[Array, "... 4"]:
    """Shepperd's quaternion (largest pivot, first one on ties as ``argmax``), ``w >= 0``."""
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = r00 + r11 + r22
    d21, d02, d10 = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    s01, s02, s12 = R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1]
    c0 = jnp.stack([1.0 + tr, d21, d02, d10], -1)
    c1 = jnp.stack([d21, 1.0 + 2.0 * r00 - tr, s01, s02], -1)
    c2 = jnp.stack([d02, s01, 1.0 + 2.0 * r11 - tr, s12], -1)
    c3 = jnp.stack([d10, s02, s12, 1.0 + 2.0 * r22 - tr], -1)
    k0 = (tr >= r00) & (tr >= r11) & (tr >= r22)
    k1 = (r00 >= r11) & (r00 >= r22)
    k2 = r11 >= r22
    c = jnp.where(k0[..., None], c0, jnp.where(k1[..., None], c1, jnp.where(k2[..., None], c2, c3)))
    q = c / jnp.sqrt(jnp.sum(c * c, axis=-1, keepdims=True))
    return jnp.where(q[..., :1] < 0.0, -q, q)


def so3_log(R: Float[Array, "... 3 3"]) -> Float[Array, "... 3"]:
    """``Log(R)``, ``|w| <= pi`` (via the quaternion, accurate at 0 and pi)."""
    return _quat_log_batch(_to_quat(R))


def ins_step(
    R, v, p, ba, bg, gyro, accel, dt, gravity_ned, earth_rate_ned, inv_tau_a, inv_tau_g, noise=None
):
    """One strapdown step (`jaxslam.models.ins.propagate`, same equations), component-wise.

    Shapes: R (..., 3, 3), v, p, ba, bg, gyro, accel (..., 3) (broadcast against each other),
    dt (...) s; noise None or (..., 12) ``[n_a, n_g, w_a, w_g]``. Returns ``(R, v, p, ba, bg)``.
    """
    f = accel - ba
    om = gyro - bg
    if noise is not None:
        f = f - noise[..., 0:3]
        om = om - noise[..., 3:6]
    dt_ = jnp.asarray(dt)[..., None]
    phi = om * dt_
    _, a, b, c, d = rot_coeffs(phi)
    pxf = cross(phi, f)
    ppxf = cross(phi, pxf)
    jl_f = f + b[..., None] * pxf + c[..., None] * ppxf  # J_l(phi) f
    g2_f = 0.5 * f + c[..., None] * pxf + d[..., None] * ppxf  # Gamma_2(phi) f
    theta2 = jnp.sum(phi * phi, axis=-1)
    E = _rodrigues(phi, theta2, a, b)
    w = earth_rate_ned
    R_e = _small_exp(-w * dt_)
    R_h = _small_exp(-0.5 * w * dt_)
    R_new = mm(R_e, mm(R, E))
    R_mid = mm(R_h, R)
    dv_n = mv(R_mid, jl_f) * dt_
    dp_n = mv(R_mid, g2_f) * dt_ * dt_
    v_mid = v + 0.5 * (dv_n + gravity_ned * dt_)
    a_n = gravity_ned - 2.0 * cross(jnp.broadcast_to(w, v_mid.shape), v_mid)
    v_new = v + dv_n + a_n * dt_
    p_new = p + v * dt_ + dp_n + 0.5 * a_n * dt_ * dt_
    ba_new = jnp.exp(-inv_tau_a * dt_) * ba
    bg_new = jnp.exp(-inv_tau_g * dt_) * bg
    if noise is not None:
        ba_new = ba_new + noise[..., 6:9]
        bg_new = bg_new + noise[..., 9:12]
    return R_new, v_new, p_new, ba_new, bg_new


def retract_left(R, v, p, ba, bg, dx: Float[Array, "... 15"]):
    """``x (+) dx`` for ``dx = [dp, dv, dtheta, dba, dbg]`` (left perturbation on attitude)."""
    return (
        mm(so3_exp(dx[..., 6:9]), R),
        v + dx[..., 3:6],
        p + dx[..., 0:3],
        ba + dx[..., 9:12],
        bg + dx[..., 12:15],
    )


def local_left(x, y) -> Float[Array, "... 15"]:
    """``y (-) x`` for tuples ``(R, v, p, ba, bg)``: ``[p_y - p_x, ..., Log(R_y R_x^T), ...]``."""
    Rx, vx, px, bax, bgx = x
    Ry, vy, py, bay, bgy = y
    th = so3_log(mmt(Ry, Rx))
    shape = th.shape
    b = lambda a: jnp.broadcast_to(a, shape)  # noqa: E731
    return jnp.concatenate([b(py - px), b(vy - vx), th, b(bay - bax), b(bgy - bgx)], axis=-1)
