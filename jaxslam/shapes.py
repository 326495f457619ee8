"""Bucketed shapes: jitted row-wise functions called on arrays whose length follows the mission
(epochs, fixes, keyframes) compile once per bucket of lengths instead of once per length.

A batch of missions of different lengths then shares its compilations (issue 5: "missions of
different lengths do not trigger a compilation each"); the padding rows are copies of a real
row, so no padding value can produce a NaN, and they are sliced off the results."""

from __future__ import annotations

from typing import Callable

import jax
import numpy as np


def bucket(n: int, smallest: int = 16) -> int:
    """The length ``>= n`` arrays of ``n`` rows are padded to: ``smallest``, else the next
    multiple of ``2^(e-3)`` for ``2^(e-1) < n <= 2^e`` (4 sizes per octave: at most 25 %
    padding, ~12 % on average)."""
    n = int(n)
    if n <= smallest:
        return smallest
    step = 1 << ((n - 1).bit_length() - 3)
    return -(-n // step) * step


def pad_rows(a, n: int, fill) -> np.ndarray:
    """``a`` (m, ...) as a numpy array of ``n >= m`` rows, rows ``m .. n-1`` set to ``fill``
    (broadcast to a row)."""
    a = np.asarray(a)
    out = np.empty((n,) + a.shape[1:], a.dtype)
    out[: a.shape[0]] = a
    out[a.shape[0]:] = fill
    return out


def rowwise(f: Callable, *rows, shared=()):
    """``f(*rows, *shared)`` for a function ``f`` mapping the leading axis of every ``rows``
    array (length n > 0) to the leading axis of every output: called on the rows padded to
    :func:`bucket` ``(n)`` with copies of their first row, outputs (numpy) cut back to n."""
    n = int(np.shape(rows[0])[0])
    if n == 0:
        return jax.tree_util.tree_map(np.asarray, f(*rows, *shared))
    nb = bucket(n)
    padded = [pad_rows(r, nb, np.asarray(r)[0]) for r in rows]
    out = f(*padded, *shared)
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[:n], out)


def device_array(x) -> jax.Array:
    """``jnp.asarray(x)`` for a host value (numpy array or scalar, nested lists), by a transfer.

    In jax 0.10 ``jnp.asarray`` / ``jnp.array`` of a numpy array or a scalar outside any trace
    runs an identity computation (``lax.stage``) that is compiled once per shape and dtype in
    every process: ~20 ms each, ~40 of them in a worker's first mission, and again for every
    new mission length. ``jax.device_put`` gives the same array (dtype, weak type of a Python
    scalar, uncommitted) without compiling. JAX arrays and tracers are returned as they are."""
    if isinstance(x, jax.Array):  # tracers included
        return x
    if isinstance(x, (bool, int, float, complex)):
        return jax.device_put(x)  # weakly typed, as jnp.asarray makes it
    return jax.device_put(np.asarray(x))
