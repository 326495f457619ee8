"""Batched Lie kernels (`jaxslam.kernels`) against their plain numpy / scipy references.

Every kernel is compared with its ``_reference_*`` twin (scipy ``Rotation`` for rotations,
``numpy.linalg.solve`` for ``V^-1``) to 1e-12, on batches mixing uniform, random-tangent,
near-identity (1e-9) and near-pi (pi - 1e-9) samples, and with the single-element `jaxslam.lie`
maps under ``vmap``.  At exactly pi the log is defined up to sign; there we check ``Exp(Log) = id``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxslam import kernels as K
from jaxslam.kernels import _lie as KL
from jaxslam.lie import se3, so3

TOL = 1e-12


@pytest.fixture(autouse=True)
def _strict_numpy():
    with jax.numpy_rank_promotion("raise"):
        yield


def _rotvecs(rng, n):
    """Mixed regimes in one batch: uniform, Gaussian, 1e-9, pi - 1e-9 (quarters)."""
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    k = np.arange(n) % 4
    angle = np.select(
        [k == 0, k == 1, k == 2],
        [rng.uniform(0, np.pi - 1e-6, n), np.minimum(np.abs(rng.normal(scale=1.5, size=n)), 3.0), 1e-9 * rng.uniform(size=n)],
        np.pi - 1e-9,
    )
    return axis * angle[:, None]


def _twists(rng, n):
    return np.concatenate([_rotvecs(rng, n), rng.normal(scale=2.0, size=(n, 3))], axis=1)


BATCHES = [1, 16, 257]


@jax.jit
def _so3_all(w, Rref, Rb):
    return {
        "exp": K.so3_exp_batch(w),
        "log": K.so3_log_batch(Rref),
        "between": K.so3_between_log(Rref, Rb),
        "exp_vmap": jax.vmap(so3.exp)(w),
    }


@jax.jit
def _se3_all(xi, Tref, B):
    return {
        "exp": K.se3_exp_batch(xi),
        "log": K.se3_log_batch(Tref),
        "compose": K.se3_compose_batch(Tref, B),
        "inverse": K.se3_inverse_batch(Tref),
        "between": K.between_log(B, Tref),
        "exp_vmap": jax.vmap(se3.exp)(xi),
        "log_vmap": jax.vmap(se3.log)(Tref),
    }


@pytest.mark.parametrize("n", BATCHES)
def test_so3_kernels(n):
    rng = np.random.default_rng(n)
    w = _rotvecs(rng, n)
    Rref = KL._reference_so3_exp(w)
    Rb = Rotation.random(n, random_state=n).as_matrix()
    out = jax.device_get(_so3_all(jnp.asarray(w), jnp.asarray(Rref), jnp.asarray(Rb)))
    assert out["exp"].shape == (n, 3, 3)
    np.testing.assert_allclose(out["exp"], Rref, atol=TOL)
    np.testing.assert_allclose(out["log"], KL._reference_so3_log(Rref), atol=TOL)
    np.testing.assert_allclose(out["between"], KL._reference_so3_between_log(Rref, Rb), atol=TOL)
    # same as the single-element maps under vmap
    np.testing.assert_allclose(out["exp"], out["exp_vmap"], atol=1e-15)


@pytest.mark.parametrize("n", BATCHES)
def test_se3_kernels(n):
    rng = np.random.default_rng(100 + n)
    xi = _twists(rng, n)
    Tref = KL._reference_se3_exp(xi)
    B = KL._reference_se3_exp(_twists(rng, n))
    out = jax.device_get(_se3_all(jnp.asarray(xi), jnp.asarray(Tref), jnp.asarray(B)))
    assert out["exp"].shape == (n, 4, 4)
    np.testing.assert_allclose(out["exp"], Tref, atol=TOL)
    np.testing.assert_allclose(out["log"], KL._reference_se3_log(Tref), atol=TOL)
    np.testing.assert_allclose(out["log"], xi, atol=1e-10)
    np.testing.assert_allclose(out["compose"], KL._reference_se3_compose(Tref, B), atol=TOL)
    np.testing.assert_allclose(out["inverse"], KL._reference_se3_inverse(Tref), atol=TOL)
    np.testing.assert_allclose(out["between"], KL._reference_between_log(B, Tref), atol=TOL)
    np.testing.assert_allclose(out["exp"], out["exp_vmap"], atol=1e-15)
    np.testing.assert_allclose(out["log"], out["log_vmap"], atol=1e-15)


def test_exactly_pi():
    """At theta = pi exactly: |phi| = pi, Exp(Log T) = T, sign-insensitive match with scipy."""
    axes = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1.0, 2.0, -2.0]])
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    K_ = np.stack([[[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]] for a in axes])
    R = np.eye(3) + 2.0 * K_ @ K_
    w = np.asarray(jax.jit(K.so3_log_batch)(jnp.asarray(R)))
    np.testing.assert_allclose(np.abs(w), np.pi * np.abs(axes), atol=1e-14)
    np.testing.assert_allclose(KL._reference_so3_exp(w), R, atol=1e-14)
    T = np.tile(np.eye(4), (4, 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, [[1.0, -2.0, 0.5]]
    np.testing.assert_allclose(KL._reference_se3_exp(np.asarray(jax.jit(K.se3_log_batch)(jnp.asarray(T)))), T, atol=1e-13)


def test_gradients_finite_at_zero_and_near_pi():
    z = jnp.zeros((3, 6))
    g = jax.jit(jax.grad(lambda v: jnp.sum(K.se3_log_batch(K.se3_exp_batch(v)) ** 2) + jnp.sum(K.se3_exp_batch(v))))(z)
    assert np.all(np.isfinite(np.asarray(g)))
    J = jax.jit(jax.jacfwd(lambda v: K.se3_log_batch(K.se3_exp_batch(v[None]))[0]))(jnp.zeros(6))
    np.testing.assert_allclose(np.asarray(J), np.eye(6), atol=1e-15)
    w = jnp.asarray(np.array([[np.pi - 1e-9, 0.0, 0.0, 1.0, 2.0, 3.0]]))
    J = jax.jit(jax.jacrev(lambda v: K.se3_log_batch(K.se3_exp_batch(v))[0]))(w)
    np.testing.assert_allclose(np.asarray(J)[:, 0], np.eye(6), atol=1e-6)
    A = K.se3_exp_batch(jnp.asarray(_twists(np.random.default_rng(0), 4)))
    gb = jax.jit(jax.grad(lambda a: jnp.sum(K.between_log(a, a))))(A)
    assert np.all(np.isfinite(np.asarray(gb)))


def test_sincos_against_numpy():
    """`kernels.sincos` (vectorised Cody-Waite + Taylor) within 2.3e-16 absolute of numpy on
    |x| <= 1e4 (dense grid, random points, the quadrant boundaries k pi/2 and their neighbours);
    near the zeros of sin the error is relative (the reduction keeps the digits of x - k pi)."""
    rng = np.random.default_rng(3)
    k = np.arange(-40, 41)
    edges = np.concatenate([k * np.pi / 2, np.nextafter(k * np.pi / 2, np.inf), np.nextafter(k * np.pi / 2, -np.inf)])
    x = np.concatenate([np.linspace(-30.0, 30.0, 400_001), rng.uniform(-1e4, 1e4, 200_000), edges,
                        [0.0, -0.0, 1e-300, 5e-324, 1e-8, np.pi - 1e-9]])  # fmt: skip
    s, c = (np.asarray(v) for v in jax.jit(K.sincos)(jnp.asarray(x)))
    s_ref, c_ref = K.reference_sincos(x)
    assert np.max(np.abs(s - s_ref)) <= 2.3e-16
    assert np.max(np.abs(c - c_ref)) <= 2.3e-16
    small = np.abs(s_ref) < 1e-3  # near k pi: relative accuracy of sin
    assert np.max(np.abs(s - s_ref)[small] / np.maximum(np.abs(s_ref[small]), 1e-300)) < 1e-13
    assert s[-4] == 1e-300 and c[-6] == 1.0 and s[-2] == 1e-8  # tiny arguments exact
    # derivatives through the arithmetic: d sin = cos, d cos = -sin
    xg = jnp.asarray(rng.uniform(-20.0, 20.0, 1000))
    ds = jax.vmap(jax.grad(lambda v: K.sincos(v)[0]))(xg)
    dc = jax.vmap(jax.grad(lambda v: K.sincos(v)[1]))(xg)
    np.testing.assert_allclose(np.asarray(ds), np.cos(np.asarray(xg)), rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(dc), -np.sin(np.asarray(xg)), rtol=0, atol=1e-15)
