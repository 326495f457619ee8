"""SO(3) as 3x3 rotation matrices, and the unit-quaternion helpers it shares.

Pure functions on single elements; batch with `jax.vmap` (hot loops: `jaxslam.kernels`).
Conventions (thesis 4.2, Sola et al. 2018 "A micro Lie theory", eqs. 143-146):

* ``hat(w)`` is the skew matrix with ``hat(w) @ x == cross(w, x)``.
* ``exp(w)`` is Rodrigues' formula ``I + sin t/t [w]x + (1-cos t)/t^2 [w]x^2``, ``log`` its
  inverse with ``|log(R)| <= pi``.
* Right Jacobian: ``exp(w + d) ~= exp(w) @ exp(jac_right(w) @ d)``;
  left Jacobian:  ``exp(w + d) ~= exp(jac_left(w) @ d) @ exp(w)``;
  ``d/dd log(R exp(d)) = jac_right_inv(log R)``.
* Quaternions are Hamilton, scalar first ``(w, x, y, z)``, and rotate vectors like the matrix
  ``R(q)`` (body FRD -> NED for attitudes).

Numerics: every closed form has a Taylor branch near ``theta = 0`` selected with the
double-``jnp.where`` trick (see `_numerics`), so values *and* gradients are finite at zero;
``log`` goes through the quaternion and ``atan2`` so it is accurate up to and at ``theta = pi``.

Review notes (changes from the first version): the Taylor thresholds were raised from 1e-6 to
1e-2 with 4-term series (the closed forms ``(t - sin t)/t^3`` and the inverse-Jacobian
coefficient lose up to 1e-3 relative accuracy just above 1e-6); ``(1 + cos t)/(2 t sin t)`` became
``cot(t/2)/(2t)`` (no 0/0 at ``t = pi``); ``project`` now returns the true nearest rotation
(polar factor) instead of Shepperd's quaternion of a non-orthogonal matrix.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from jaxslam.lie import _numerics as nm

__all__ = [
    "hat",
    "vee",
    "exp",
    "log",
    "jac_left",
    "jac_right",
    "jac_left_inv",
    "jac_right_inv",
    "compose",
    "inverse",
    "act",
    "adjoint",
    "identity",
    "between",
    "distance",
    "slerp",
    "from_quat",
    "to_quat",
    "quat_exp",
    "quat_log",
    "quat_mul",
    "quat_conj",
    "quat_normalize",
    "quat_act",
    "project",
]

DIM = 3


def hat(w: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """Skew-symmetric matrix ``[w]_x`` (``hat(w) @ x == cross(w, x)``)."""
    z = jnp.zeros_like(w[0])
    return jnp.stack(
        [
            jnp.stack([z, -w[2], w[1]]),
            jnp.stack([w[2], z, -w[0]]),
            jnp.stack([-w[1], w[0], z]),
        ]
    )


def vee(W: Float[Array, "3 3"]) -> Float[Array, "3"]:
    """Inverse of :func:`hat` (vector of the antisymmetric part)."""
    return 0.5 * jnp.stack([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]])


def _coeffs(w: Float[Array, "3"]) -> tuple[Array, Array, Array]:
    """``a = sin t / t``, ``b = (1 - cos t) / t^2``, ``c = (t - sin t) / t^3`` with ``t = |w|``
    (:func:`jaxslam.lie._numerics.rotation_coefficients`)."""
    _, a, b, c = nm.rotation_coefficients(w)
    return a, b, c


def _jlinv_coeff(w: Float[Array, "3"]) -> Array:
    """``d = 1/t^2 - cot(t/2) / (2 t)`` (inverse-Jacobian coefficient; singular at 2 pi)."""
    theta2 = jnp.dot(w, w)
    small, t2, t = nm.safe_theta(theta2, nm.small_angle(w))
    closed = 1.0 / t2 - jnp.cos(0.5 * t) / (2.0 * t * jnp.sin(0.5 * t))
    return jnp.where(small, nm.poly(theta2, nm.JLINV), closed)


def exp(w: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """Exponential map (Rodrigues): ``I + a [w]x + b [w]x^2``.  ``w`` in rad."""
    a, b, _ = _coeffs(w)
    W = hat(w)
    return jnp.eye(3, dtype=W.dtype) + a * W + b * (W @ W)


def jac_left(w: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """Left Jacobian ``J_l(w) = I + b [w]x + c [w]x^2`` (Sola eq. 145)."""
    _, b, c = _coeffs(w)
    W = hat(w)
    return jnp.eye(3, dtype=W.dtype) + b * W + c * (W @ W)


def jac_right(w: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """Right Jacobian ``J_r(w) = J_l(-w) = J_l(w)^T`` (Sola eq. 143)."""
    return jac_left(-w)


def jac_left_inv(w: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """Inverse left Jacobian ``I - [w]x/2 + d [w]x^2``, ``d = 1/t^2 - cot(t/2)/(2t)``.

    Singular at ``theta = 2 pi`` (never reached for ``w = log(R)``, ``|w| <= pi``)."""
    d = _jlinv_coeff(w)
    W = hat(w)
    return jnp.eye(3, dtype=W.dtype) - 0.5 * W + d * (W @ W)


def jac_right_inv(w: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """Inverse right Jacobian ``J_r^{-1}(w) = J_l^{-1}(-w)``."""
    return jac_left_inv(-w)


def identity(dtype=jnp.float64) -> Float[Array, "3 3"]:
    """Identity rotation."""
    return jnp.eye(3, dtype=dtype)


def compose(A: Float[Array, "3 3"], B: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """Group product ``A B``."""
    return A @ B


def inverse(R: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """Group inverse ``R^T``."""
    return R.T


def between(A: Float[Array, "3 3"], B: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """Relative rotation ``A^-1 B``."""
    return A.T @ B


def act(R: Float[Array, "3 3"], x: Float[Array, "3"]) -> Float[Array, "3"]:
    """Rotate a vector: ``R x``."""
    return R @ x


def adjoint(R: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """``Ad_R = R``: ``R exp(w) R^T = exp(R w)``."""
    return R


def project(M: Float[Array, "3 3"], iterations: int = 10) -> Float[Array, "3 3"]:
    """Nearest rotation matrix in Frobenius norm (orthogonal polar factor of ``M``, det > 0).

    Scaled Newton iteration ``X <- (g X + X^-T / g) / 2``, ``g = sqrt(|X^-1|_F / |X|_F)``
    (Higham 1986), a fixed number of steps so it is differentiable in both modes; converges
    quadratically, an exact rotation is a fixed point."""

    def step(_, X):
        Xi = jnp.linalg.inv(X)
        g = jnp.sqrt(jnp.linalg.norm(Xi) / jnp.linalg.norm(X))
        return 0.5 * (g * X + Xi.T / g)

    return jax.lax.fori_loop(0, iterations, step, M)


# ----------------------------------------------------------------------------- quaternions


def quat_mul(p: Float[Array, "4"], q: Float[Array, "4"]) -> Float[Array, "4"]:
    """Hamilton product ``p (x) q`` (w, x, y, z); ``R(p q) = R(p) R(q)``."""
    pw, pv = p[0], p[1:]
    qw, qv = q[0], q[1:]
    w = pw * qw - jnp.dot(pv, qv)
    v = pw * qv + qw * pv + jnp.cross(pv, qv)
    return jnp.concatenate([w[None], v])


def quat_conj(q: Float[Array, "4"]) -> Float[Array, "4"]:
    """Conjugate ``(w, -v)`` (the inverse of a unit quaternion)."""
    return jnp.concatenate([q[:1], -q[1:]])


def quat_normalize(q: Float[Array, "4"]) -> Float[Array, "4"]:
    """Unit norm with non-negative scalar part (one representative of the double cover)."""
    q = q / jnp.linalg.norm(q)
    return jnp.where(q[0] < 0.0, -q, q)


def quat_act(q: Float[Array, "4"], x: Float[Array, "3"]) -> Float[Array, "3"]:
    """Rotate ``x`` by unit ``q``: ``x + 2 w (v x x) + 2 v x (v x x)`` (= ``R(q) x``)."""
    w, v = q[0], q[1:]
    t = 2.0 * jnp.cross(v, x)
    return x + w * t + jnp.cross(v, t)


def quat_exp(w: Float[Array, "3"]) -> Float[Array, "4"]:
    """Unit quaternion of rotation vector ``w``: ``(cos(t/2), sin(t/2) w / t)``.

    Not sign-normalised: for ``|w| > pi`` the scalar part is negative (same rotation)."""
    theta2 = jnp.dot(w, w)
    small, _, t = nm.safe_theta(theta2, nm.small_angle(w))
    half_sinc = jnp.where(small, nm.poly(theta2, nm.HALF_SINC), jnp.sin(0.5 * t) / t)
    c = jnp.where(small, nm.poly(theta2, nm.HALF_COS), jnp.cos(0.5 * t))
    return jnp.concatenate([c[None], half_sinc * w])


def quat_log(q: Float[Array, "4"]) -> Float[Array, "3"]:
    """Rotation vector of unit ``q`` with ``|w| <= pi``; ``q`` and ``-q`` give the same answer.

    ``w = 2 atan2(|v|, |qw|) sign(qw) v / |v|``: accurate at 0 and at pi (shortest rotation)."""
    qw = q[0]
    v = q[1:]
    sgn = jnp.where(qw < 0.0, -1.0, 1.0)
    n2 = jnp.dot(v, v)
    # |v| < 1e-3: 2 atan(n/|w|)/n = (2/|w|) atanc((n/|w|)^2), truncation (n/|w|)^8/9 < 1e-24
    small, _, n = nm.safe_theta(n2, 0.1 * nm.small_angle(q))
    aw = jnp.abs(qw)
    aw_safe = jnp.where(small, aw, 1.0)
    scale = jnp.where(
        small,
        2.0 / aw_safe * nm.poly(n2 / (aw_safe * aw_safe), nm.ATANC),
        2.0 * jnp.arctan2(n, aw) / n,
    )
    return sgn * scale * v


def from_quat(q: Float[Array, "4"]) -> Float[Array, "3 3"]:
    """Rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
        ]
    )


def to_quat(R: Float[Array, "3 3"]) -> Float[Array, "4"]:
    """Unit quaternion (w >= 0) of a rotation matrix, branch-free Shepperd's method.

    All four candidate formulas ``4 q_k q`` are computed and the one with the largest pivot
    ``q_k^2`` is selected, so the result is accurate everywhere including theta = pi."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    pivots = jnp.stack([tr, R[0, 0], R[1, 1], R[2, 2]])
    k = jnp.argmax(pivots)
    c0 = jnp.stack([1.0 + tr, R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    c1 = jnp.stack([R[2, 1] - R[1, 2], 1.0 + 2 * R[0, 0] - tr, R[0, 1] + R[1, 0], R[0, 2] + R[2, 0]])
    c2 = jnp.stack([R[0, 2] - R[2, 0], R[0, 1] + R[1, 0], 1.0 + 2 * R[1, 1] - tr, R[1, 2] + R[2, 1]])
    c3 = jnp.stack([R[1, 0] - R[0, 1], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], 1.0 + 2 * R[2, 2] - tr])
    c = jnp.stack([c0, c1, c2, c3])[k]
    q = c / jnp.linalg.norm(c)
    return jnp.where(q[0] < 0.0, -q, q)


def log(R: Float[Array, "3 3"]) -> Float[Array, "3"]:
    """Logarithm map, ``|w| <= pi``, via the quaternion (stable at 0 and pi)."""
    return quat_log(to_quat(R))


def distance(A: Float[Array, "3 3"], B: Float[Array, "3 3"]) -> Float[Array, ""]:
    """Geodesic distance ``|log(A^T B)|`` in rad, in [0, pi] (gradient 0 at ``A = B``)."""
    q = to_quat(A.T @ B)
    return 2.0 * jnp.arctan2(nm.safe_norm(q[1:]), jnp.abs(q[0]))


def slerp(A: Float[Array, "3 3"], B: Float[Array, "3 3"], t: Float[Array, ""]) -> Float[Array, "3 3"]:
    """Geodesic interpolation ``A Exp(t Log(A^T B))`` (t in [0, 1]; shortest arc)."""
    return A @ exp(t * log(A.T @ B))


# vmapped conveniences used across the library (hot loops: jaxslam.kernels)
exp_batch = jax.vmap(exp)
log_batch = jax.vmap(log)
