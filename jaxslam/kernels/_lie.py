"""Batched Lie-group kernels on ``(N, ...)`` arrays for hot loops.

Same maps and conventions as `jaxslam.lie.so3` / `jaxslam.lie.se3` (SE(3) tangent
``[phi (rad); rho (m)]``, GTSAM Pose3 order), written as vectorised formulas on the leading axis
(component-wise arithmetic, ``cross`` products and outer products instead of per-element 3x3
matrix products), so one fused XLA computation handles the whole batch under ``jit``.  The same
double-``where`` Taylor branches as `jaxslam.lie` keep values and gradients finite at
``theta = 0``; logs go through Shepperd's quaternion and ``atan2`` (accurate at ``theta = pi``).

Each kernel has a plain-numpy ``_reference_*`` twin (scipy's ``Rotation`` for the rotation part,
``numpy.linalg.solve`` for ``V^-1``) that ``tests/test_kernels_lie.py`` compares against.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxslam.lie import _numerics as nm

__all__ = [
    "so3_exp_batch",
    "so3_log_batch",
    "so3_between_log",
    "se3_exp_batch",
    "se3_log_batch",
    "se3_compose_batch",
    "se3_inverse_batch",
    "between_log",
]


# ----------------------------------------------------------------------------- helpers


def _hat_batch(w: Float[Array, "N 3"]) -> Float[Array, "N 3 3"]:
    z = jnp.zeros_like(w[:, 0])
    x, y, zz = w[:, 0], w[:, 1], w[:, 2]
    return jnp.stack(
        [jnp.stack([z, -zz, y], -1), jnp.stack([zz, z, -x], -1), jnp.stack([-y, x, z], -1)], -2
    )


def _coeffs_batch(w: Float[Array, "N 3"]) -> tuple[Array, Array, Array, Array]:
    """``theta2``, ``a = sin t/t``, ``b = (1-cos t)/t^2``, ``c = (t - sin t)/t^3`` per row."""
    return nm.rotation_coefficients(w)


def _rodrigues(w: Array, theta2: Array, a: Array, b: Array) -> Float[Array, "N 3 3"]:
    """``I + a W + b W^2`` with ``W^2 = w w^T - theta2 I``."""
    eye = jnp.eye(3, dtype=w.dtype)[None]
    return (
        eye * (1.0 - b * theta2)[:, None, None]
        + a[:, None, None] * _hat_batch(w)
        + b[:, None, None] * (w[:, :, None] * w[:, None, :])
    )


def _to_quat_batch(R: Float[Array, "N 3 3"]) -> Float[Array, "N 4"]:
    """Branch-free Shepperd on each row (largest pivot), ``w >= 0``."""
    r00, r11, r22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    tr = r00 + r11 + r22
    d21, d02, d10 = R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]
    s01, s02, s12 = R[:, 0, 1] + R[:, 1, 0], R[:, 0, 2] + R[:, 2, 0], R[:, 1, 2] + R[:, 2, 1]
    cands = jnp.stack(
        [
            jnp.stack([1.0 + tr, d21, d02, d10], -1),
            jnp.stack([d21, 1.0 + 2.0 * r00 - tr, s01, s02], -1),
            jnp.stack([d02, s01, 1.0 + 2.0 * r11 - tr, s12], -1),
            jnp.stack([d10, s02, s12, 1.0 + 2.0 * r22 - tr], -1),
        ],
        1,
    )  # (N, 4 candidates, 4)
    k = jnp.argmax(jnp.stack([tr, r00, r11, r22], -1), axis=-1)
    c = jnp.take_along_axis(cands, k[:, None, None], axis=1)[:, 0]
    q = c / jnp.linalg.norm(c, axis=-1, keepdims=True)
    return jnp.where(q[:, :1] < 0.0, -q, q)


def _quat_log_batch(q: Float[Array, "... 4"]) -> Float[Array, "... 3"]:
    """Rotation vectors ``2 atan2(|v|, |w|) sign(w) v/|v|`` (shortest rotation); any leading shape."""
    qw, v = q[..., 0], q[..., 1:]
    n2 = jnp.sum(v * v, axis=-1)
    small, _, n = nm.safe_theta(n2, 0.1 * nm.small_angle(q))
    aw = jnp.abs(qw)
    aw_safe = jnp.where(small, aw, 1.0)
    scale = jnp.where(
        small,
        2.0 / aw_safe * nm.poly(n2 / (aw_safe * aw_safe), nm.ATANC),
        2.0 * jnp.arctan2(n, aw) / n,
    )
    sgn = jnp.where(qw < 0.0, -1.0, 1.0)
    return (sgn * scale)[..., None] * v


def _jlinv_apply(phi: Float[Array, "N 3"], t: Float[Array, "N 3"]) -> Float[Array, "N 3"]:
    """``J_l(phi)^-1 t = t - phi x t / 2 + d phi x (phi x t)``, ``d = 1/th^2 - cot(th/2)/(2 th)``."""
    theta2 = jnp.sum(phi * phi, axis=-1)
    small, t2, th = nm.safe_theta(theta2, nm.small_angle(phi))
    closed = 1.0 / t2 - jnp.cos(0.5 * th) / (2.0 * th * jnp.sin(0.5 * th))
    d = jnp.where(small, nm.poly(theta2, nm.JLINV), closed)
    pxt = jnp.cross(phi, t)
    return t - 0.5 * pxt + d[:, None] * jnp.cross(phi, pxt)


def _from_rt_batch(R: Float[Array, "N 3 3"], t: Float[Array, "N 3"]) -> Float[Array, "N 4 4"]:
    n = R.shape[0]
    top = jnp.concatenate([R, t[:, :, None]], axis=2)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype=R.dtype), (n, 1, 4))
    return jnp.concatenate([top, bottom], axis=1)


# ----------------------------------------------------------------------------- kernels


def so3_exp_batch(w: Float[Array, "N 3"]) -> Float[Array, "N 3 3"]:
    """Rodrigues ``Exp(w_i)`` for every row (rad)."""
    theta2, a, b, _ = _coeffs_batch(w)
    return _rodrigues(w, theta2, a, b)


def so3_log_batch(R: Float[Array, "N 3 3"]) -> Float[Array, "N 3"]:
    """``Log(R_i)`` with ``|w| <= pi`` for every row."""
    return _quat_log_batch(_to_quat_batch(R))


def so3_between_log(Ra: Float[Array, "N 3 3"], Rb: Float[Array, "N 3 3"]) -> Float[Array, "N 3"]:
    """Fused ``Log(Ra_i^T Rb_i)``."""
    return so3_log_batch(jnp.einsum("nji,njk->nik", Ra, Rb))


def se3_exp_batch(xi: Float[Array, "N 6"]) -> Float[Array, "N 4 4"]:
    """``Exp(xi_i)``, ``xi = [phi; rho]``: ``[[Exp(phi), J_l(phi) rho], [0, 1]]``."""
    phi, rho = xi[:, :3], xi[:, 3:]
    theta2, a, b, c = _coeffs_batch(phi)
    R = _rodrigues(phi, theta2, a, b)
    pxr = jnp.cross(phi, rho)
    t = rho + b[:, None] * pxr + c[:, None] * jnp.cross(phi, pxr)
    return _from_rt_batch(R, t)


def _se3_log_rt(R: Float[Array, "N 3 3"], t: Float[Array, "N 3"]) -> Float[Array, "N 6"]:
    phi = so3_log_batch(R)
    return jnp.concatenate([phi, _jlinv_apply(phi, t)], axis=-1)


def se3_log_batch(T: Float[Array, "N 4 4"]) -> Float[Array, "N 6"]:
    """``Log(T_i) = [Log(R); J_l(phi)^-1 t]`` (GTSAM Pose3::Logmap)."""
    return _se3_log_rt(T[:, :3, :3], T[:, :3, 3])


def se3_compose_batch(A: Float[Array, "N 4 4"], B: Float[Array, "N 4 4"]) -> Float[Array, "N 4 4"]:
    """``A_i B_i`` (rotation block and translation only, bottom row rebuilt exactly)."""
    Ra, ta, Rb, tb = A[:, :3, :3], A[:, :3, 3], B[:, :3, :3], B[:, :3, 3]
    R = jnp.einsum("nij,njk->nik", Ra, Rb)
    t = jnp.einsum("nij,nj->ni", Ra, tb) + ta
    return _from_rt_batch(R, t)


def se3_inverse_batch(T: Float[Array, "N 4 4"]) -> Float[Array, "N 4 4"]:
    """``T_i^-1 = [[R^T, -R^T t], [0, 1]]``."""
    Rt = jnp.swapaxes(T[:, :3, :3], 1, 2)
    return _from_rt_batch(Rt, -jnp.einsum("nij,nj->ni", Rt, T[:, :3, 3]))


def between_log(A: Float[Array, "N 4 4"], B: Float[Array, "N 4 4"]) -> Float[Array, "N 6"]:
    """Fused ``Log(A_i^-1 B_i)`` (the SE(3) between-factor residual), ``[phi; rho]``."""
    Ra, ta, Rb, tb = A[:, :3, :3], A[:, :3, 3], B[:, :3, :3], B[:, :3, 3]
    R = jnp.einsum("nji,njk->nik", Ra, Rb)
    t = jnp.einsum("nji,nj->ni", Ra, tb - ta)
    return _se3_log_rt(R, t)


# ----------------------------------------------------------------------------- numpy references


def _reference_so3_exp(w: np.ndarray) -> np.ndarray:
    """scipy ``Rotation.from_rotvec(w).as_matrix()``."""
    from scipy.spatial.transform import Rotation  # reference only: not imported with the kernels

    return Rotation.from_rotvec(np.array(w, dtype=np.float64)).as_matrix()


def _reference_so3_log(R: np.ndarray) -> np.ndarray:
    """scipy ``Rotation.from_matrix(R).as_rotvec()``."""
    from scipy.spatial.transform import Rotation  # reference only: not imported with the kernels

    return Rotation.from_matrix(np.array(R, dtype=np.float64)).as_rotvec()


def _reference_so3_between_log(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation  # reference only: not imported with the kernels

    return (Rotation.from_matrix(Ra).inv() * Rotation.from_matrix(Rb)).as_rotvec()


def _reference_v(phi: np.ndarray) -> np.ndarray:
    """``V = I + (1-cos t)/t^2 W + (t - sin t)/t^3 W^2`` per row (series below 1e-4)."""
    th = np.linalg.norm(phi, axis=-1)
    W = np.zeros(phi.shape[:-1] + (3, 3))
    W[..., 0, 1], W[..., 0, 2], W[..., 1, 2] = -phi[..., 2], phi[..., 1], -phi[..., 0]
    W = W - np.swapaxes(W, -1, -2)
    small = th < 1e-4
    ts = np.where(small, 1.0, th)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ts)) / ts**2)
    c = np.where(small, 1.0 / 6.0 - th**2 / 120.0, (ts - np.sin(ts)) / ts**3)
    return np.eye(3) + b[..., None, None] * W + c[..., None, None] * (W @ W)


def _reference_se3_exp(xi: np.ndarray) -> np.ndarray:
    xi = np.array(xi, dtype=np.float64)
    T = np.zeros(xi.shape[:-1] + (4, 4))
    T[..., :3, :3] = _reference_so3_exp(xi[..., :3])
    T[..., :3, 3] = np.einsum("nij,nj->ni", _reference_v(xi[..., :3]), xi[..., 3:])
    T[..., 3, 3] = 1.0
    return T


def _reference_se3_log(T: np.ndarray) -> np.ndarray:
    T = np.array(T, dtype=np.float64)
    phi = _reference_so3_log(T[..., :3, :3])
    rho = np.linalg.solve(_reference_v(phi), T[..., :3, 3][..., None])[..., 0]
    return np.concatenate([phi, rho], axis=-1)


def _reference_se3_compose(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    return np.matmul(A, B)


def _reference_se3_inverse(T: np.ndarray) -> np.ndarray:
    return np.linalg.inv(T)


def _reference_between_log(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    return _reference_se3_log(np.linalg.inv(A) @ B)
