"""Shared numerics for the Lie-group modules: per-dtype thresholds, safe branches, Taylor series.

Every closed-form coefficient ``f(theta)`` with a removable singularity at ``theta = 0`` is
evaluated with the *double ``jnp.where``* trick: the closed form is computed on a *safe* argument
(``theta2 -> 1`` inside the small branch) so neither its value nor its gradient can be NaN, and the
Taylor polynomial in ``theta2`` is selected inside the small branch.  The thresholds are chosen so
the truncation error of the 4-term Taylor series is below machine epsilon while the closed form
above the threshold still has a small *absolute* error (the cancellations ``t - sin t`` etc. are
always multiplied by powers of ``theta`` in the callers).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array

# Taylor coefficients in powers of theta^2 (generated with sympy, see tests for the check).
SINC = (1.0, -1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0)  # sin t / t
COSC = (0.5, -1.0 / 24.0, 1.0 / 720.0, -1.0 / 40320.0)  # (1 - cos t) / t^2
SINC3 = (1.0 / 6.0, -1.0 / 120.0, 1.0 / 5040.0, -1.0 / 362880.0)  # (t - sin t) / t^3
JLINV = (1.0 / 12.0, 1.0 / 720.0, 1.0 / 30240.0, 1.0 / 1209600.0)  # 1/t^2 - cot(t/2)/(2t)
Q2 = (1.0 / 24.0, -1.0 / 720.0, 1.0 / 40320.0, -1.0 / 3628800.0)  # (t^2 + 2cos t - 2)/(2t^4)
Q3 = (1.0 / 120.0, -1.0 / 2520.0, 1.0 / 120960.0, -1.0 / 9979200.0)  # (2t - 3sin t + t cos t)/(2t^5)
HALF_SINC = (0.5, -1.0 / 48.0, 1.0 / 3840.0, -1.0 / 645120.0)  # sin(t/2) / t
HALF_COS = (1.0, -1.0 / 8.0, 1.0 / 384.0, -1.0 / 46080.0)  # cos(t/2)
ATANC = (1.0, -1.0 / 3.0, 1.0 / 5.0, -1.0 / 7.0)  # atan(x) / x
XCOT = (1.0, -1.0 / 12.0, -1.0 / 720.0, -1.0 / 30240.0)  # (t/2) cot(t/2)


def small_angle(x: Array) -> float:
    """Angle below which Taylor branches are used (1e-2 in float64, 1e-1 in float32).

    With 4 terms the truncation error is ``O(theta^8) < 1e-22`` (float64)."""
    return 1e-2 if jnp.result_type(x) == jnp.float64 else 1e-1


def poly(x2: Array, coeffs: tuple[float, ...]) -> Array:
    """Horner evaluation of ``sum_k coeffs[k] * x2**k``."""
    acc = jnp.full_like(x2, coeffs[-1])
    for c in reversed(coeffs[:-1]):
        acc = acc * x2 + c
    return acc


def safe_theta(theta2: Array, thresh: float) -> tuple[Array, Array, Array]:
    """``(small, theta2_safe, theta_safe)``: inside the small branch theta2 is replaced by 1."""
    small = theta2 < thresh * thresh
    theta2_safe = jnp.where(small, jnp.ones_like(theta2), theta2)
    return small, theta2_safe, jnp.sqrt(theta2_safe)


def safe_norm(v: Array) -> Array:
    """Euclidean norm of the last axis whose gradient at ``v = 0`` is 0 instead of NaN."""
    n2 = jnp.sum(v * v, axis=-1)
    pos = n2 > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, n2, 1.0)), 0.0)


def rotation_coefficients(w: Array) -> tuple[Array, Array, Array, Array]:
    """``(theta2, a, b, c)`` of rotation vectors ``w`` (..., 3), ``t = |w|``: ``a = sin t / t``,
    ``b = (1 - cos t) / t^2``, ``c = (t - sin t) / t^3`` (Taylor series below the small-angle
    threshold; ``b`` through ``2 sin^2(t/2)`` to avoid cancellation). The one definition the
    SO(3) / SE(3) maps, the batched kernels and the INS kernel share."""
    theta2 = jnp.sum(w * w, axis=-1)
    small, t2, t = safe_theta(theta2, small_angle(w))
    s = jnp.sin(t)
    half = jnp.sin(0.5 * t)
    a = jnp.where(small, poly(theta2, SINC), s / t)
    b = jnp.where(small, poly(theta2, COSC), 2.0 * half * half / t2)
    c = jnp.where(small, poly(theta2, SINC3), (t - s) / (t2 * t))
    return theta2, a, b, c
