"""Vectorised float64 ``sin`` / ``cos`` for hot loops (`sincos`), tested against numpy.

XLA:CPU (jaxlib 0.10.2) evaluates float64 ``sin`` and ``cos`` element by element, at ~11-13 ns
per element on this repository's 2-core CI machine, about 15x an ``exp`` or a division; in the
preintegration's SO(3) series (`jaxslam.smoother._preint_factored`) three of them per sample
were a tenth of the tangent form's time. `sincos` is the textbook method written as array
arithmetic, so XLA fuses and vectorises it (~4.5 ns per element for both, 2026-12-24):

* Cody-Waite reduction ``r = x - k pi/2``, ``k = round(2 x / pi)``, with ``pi/2`` split in three
  parts (``_P1``, ``_P2`` hold at most 32 significant bits, so ``k _P1`` and ``k _P2`` are exact
  for ``|k| < 2^21``; ``_P3`` the rest), hence ``|r| <= pi/4`` to ~1 ulp for ``|x| < ~3e6``;
* the Taylor series of ``sin r`` to ``r^17`` and of ``cos r`` to ``r^18`` (the first omitted
  terms are below ``1e-19`` at ``|r| = pi/4``), by Horner in ``r^2``;
* the quadrant ``k mod 4`` swaps and signs the two.

Accuracy (``tests/test_kernels_lie.py``): within 2.3e-16 absolute of ``numpy`` on
``|x| <= 1e4``; the derivative (JAX differentiates the arithmetic; ``k`` is piecewise constant)
agrees with ``cos`` / ``-sin`` to the same order.  Limits: beyond ``|x| ~ 3e6`` the reduction
may lose digits (under ``jit`` LLVM contracts ``x - k _P1`` into an FMA, which keeps ~1e-16 to
``|x| ~ 1e16``; numpy's reduction is exact everywhere) and past ``~1e16`` the result is
meaningless (not even bounded); ``sin(-0.0)`` is ``+0.0``; ``inf`` and NaN give NaN as numpy
does.  The callers here pass half rotation angles.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = ["sincos", "reference_sincos"]

# pi/2 = _P1 + _P2 + _P3 (_P1, _P2: 32 significant bits; from the decimal expansion of pi/2)
_P1 = 1.5707963267341256
_P2 = 6.077100506303966e-11
_P3 = 2.0222662487959506e-21
_TWO_OVER_PI = 0.6366197723675814
_SIN = tuple((-1) ** k / math.factorial(2 * k + 1) for k in range(1, 9))  # r^3 .. r^17
_COS = tuple((-1) ** k / math.factorial(2 * k) for k in range(1, 10))  # r^2 .. r^18


def sincos(x: Float[Array, "..."]) -> tuple[Float[Array, "..."], Float[Array, "..."]]:
    """``(sin x, cos x)`` elementwise (radians, float64), as fusible array arithmetic (module doc)."""
    k = jnp.round(x * _TWO_OVER_PI)
    r = ((x - k * _P1) - k * _P2) - k * _P3
    z = r * r
    ps = _SIN[-1]
    for c in _SIN[-2::-1]:
        ps = ps * z + c
    pc = _COS[-1]
    for c in _COS[-2::-1]:
        pc = pc * z + c
    s = r + r * (z * ps)
    co = 1.0 + z * pc
    q = k - 4.0 * jnp.floor(0.25 * k)  # quadrant 0..3
    odd = (q == 1.0) | (q == 3.0)
    sn, cs = jnp.where(odd, co, s), jnp.where(odd, s, co)
    return jnp.where(q >= 2.0, -sn, sn), jnp.where((q == 1.0) | (q == 2.0), -cs, cs)


def reference_sincos(x) -> tuple[np.ndarray, np.ndarray]:
    """The plain reference: ``numpy.sin``, ``numpy.cos``."""
    x = np.asarray(x, dtype=np.float64)
    return np.sin(x), np.cos(x)
