"""Component-wise INS kernels (jaxslam.kernels._ins) against the plain matrix formulas.

The kernel replaced 3x3 ``dot`` products and the ``argmax`` gather of Shepperd's method by
component-wise arithmetic (so XLA fuses an INS step); the maps must not change: here each is
compared with the matrix form written with `jaxslam.lie.so3` (the code it replaced), on random
states, rates up to 3 rad/s, Earth rotation on and off, single states and batches.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxslam  # noqa: F401  (float64)
from jaxslam.kernels import _ins as kins
from jaxslam.lie import so3
from jaxslam.models import ins


def _reference_propagate(x, gyro, accel, dt, params, noise):
    """The matrix form of ins.propagate (so3.exp, jac_left, gamma2, 3x3 products)."""
    w = params.earth_rate_ned
    f = accel - x.ba - noise[0:3]
    om = gyro - x.bg - noise[3:6]
    phi = om * dt
    R_new = so3.exp(-w * dt) @ x.R @ so3.exp(phi)
    R_mid = so3.exp(-0.5 * w * dt) @ x.R
    dv_n = R_mid @ (so3.jac_left(phi) @ f) * dt
    dp_n = R_mid @ (ins.gamma2(phi) @ f) * dt**2
    v_mid = x.v + 0.5 * (dv_n + params.gravity_ned * dt)
    a_n = params.gravity_ned - 2.0 * jnp.cross(w, v_mid)
    return ins.NavState(
        R=R_new,
        v=x.v + dv_n + a_n * dt,
        p=x.p + x.v * dt + dp_n + 0.5 * a_n * dt**2,
        ba=jnp.exp(-params.noise.inv_tau_a * dt) * x.ba + noise[6:9],
        bg=jnp.exp(-params.noise.inv_tau_g * dt) * x.bg + noise[9:12],
    )


def _params(earth: bool):
    noise = ins.ImuNoise(*(jnp.asarray(v) for v in (6e-4, 1.2e-4, 2e-5, 2e-6, 1e-3, 1 / 300.0)))
    w = jnp.array([3e-5, 0.0, -6e-5]) if earth else jnp.zeros(3)
    return ins.InsParams(noise=noise, gravity_ned=jnp.array([0.0, 0.0, 9.81]), earth_rate_ned=w)


def _state(rng):
    return ins.NavState(
        R=so3.exp(jnp.asarray(rng.normal(size=3))),
        v=jnp.asarray(rng.normal(size=3) * 3),
        p=jnp.asarray(rng.normal(size=3) * 100),
        ba=jnp.asarray(rng.normal(size=3) * 0.01),
        bg=jnp.asarray(rng.normal(size=3) * 1e-3),
    )


@pytest.mark.parametrize("earth", [False, True])
def test_propagate_equals_matrix_form(earth):
    rng = np.random.default_rng(3)
    params = _params(earth)
    new = jax.jit(lambda x, g, a, dt, n: ins.propagate(x, g, a, dt, params, noise=n))
    ref = jax.jit(lambda x, g, a, dt, n: _reference_propagate(x, g, a, dt, params, n))
    for rate in (0.3, 3.0):  # rad/s: small-angle branch at 200 Hz, closed forms at 5 Hz
        for dt in (0.005, 0.2):
            for _ in range(3):
                x = _state(rng)
                gyro = jnp.asarray(rng.normal(size=3) * rate)
                accel = jnp.asarray(rng.normal(size=3) + [0, 0, -9.8])
                noise = jnp.asarray(rng.normal(size=12) * 1e-3)
                a = new(x, gyro, accel, jnp.asarray(dt), noise)
                b = ref(x, gyro, accel, jnp.asarray(dt), noise)
                for fa, fb in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
                    tol = 1e-13 * max(1.0, float(jnp.max(jnp.abs(fb))))
                    np.testing.assert_allclose(np.asarray(fa), np.asarray(fb), rtol=0, atol=tol)


def test_retract_local_equal_so3_forms_and_batch():
    rng = np.random.default_rng(5)
    xs = [_state(rng) for _ in range(6)]
    dxs = [jnp.asarray(rng.normal(size=15) * s) for s in (1e-6, 1e-3, 0.1, 1.0, 2.5, 3.1)]
    for x, dx in zip(xs, dxs):
        y = ins.retract(x, dx)
        np.testing.assert_allclose(np.asarray(y.R), np.asarray(so3.exp(dx[6:9]) @ x.R), atol=1e-14)
        ref = jnp.concatenate([y.p - x.p, y.v - x.v, so3.log(y.R @ x.R.T), y.ba - x.ba, y.bg - x.bg])
        np.testing.assert_allclose(np.asarray(ins.local(x, y)), np.asarray(ref), atol=1e-12)
        if float(jnp.linalg.norm(dx[6:9])) < np.pi - 1e-3:  # else the rotation wraps
            np.testing.assert_allclose(np.asarray(ins.local(x, y)), np.asarray(dx), atol=1e-10)
    # near pi and exact identity (Shepperd pivots other than the trace)
    for th in (np.pi - 1e-7, np.pi / 2, 0.0):
        w = jnp.asarray(np.array([0.3, -0.5, 0.81]) / np.linalg.norm([0.3, -0.5, 0.81]) * th)
        R = so3.exp(w)
        np.testing.assert_allclose(np.asarray(kins.so3_log(R)), np.asarray(so3.log(R)), atol=1e-12)
    # a batch of states through the kernel equals the per-state map
    X = jax.tree.map(lambda *a: jnp.stack(a), *xs)
    D = jnp.stack(dxs)
    Y = jax.vmap(ins.retract)(X, D)
    Rb, vb, pb, bab, bgb = kins.retract_left(X.R, X.v, X.p, X.ba, X.bg, D)
    np.testing.assert_allclose(np.asarray(Rb), np.asarray(Y.R), atol=1e-15)
    E = kins.local_left((X.R, X.v, X.p, X.ba, X.bg), (Y.R, Y.v, Y.p, Y.ba, Y.bg))
    np.testing.assert_allclose(np.asarray(E), np.asarray(jax.vmap(ins.local)(X, Y)), atol=1e-15)


def test_batched_step_broadcasts_one_input_over_points():
    """All sigma points through one call (states batched, IMU sample and dt shared)."""
    rng = np.random.default_rng(8)
    params = _params(True)
    xs = [_state(rng) for _ in range(7)]
    X = jax.tree.map(lambda *a: jnp.stack(a), *xs)
    W = jnp.asarray(rng.normal(size=(7, 12)) * 1e-3)
    gyro, accel = jnp.array([0.1, -0.2, 0.3]), jnp.array([0.2, 0.1, -9.7])
    n = params.noise
    out = kins.ins_step(X.R, X.v, X.p, X.ba, X.bg, gyro, accel, jnp.asarray(0.005),
                        params.gravity_ned, params.earth_rate_ned, n.inv_tau_a, n.inv_tau_g, W)
    for i, x in enumerate(xs):
        ref = _reference_propagate(x, gyro, accel, 0.005, params, W[i])
        for fa, fb in zip(out, jax.tree.leaves(ref)):
            np.testing.assert_allclose(np.asarray(fa[i]), np.asarray(fb), atol=1e-13)


def test_mm_terms_equals_matmul_batched():
    """``mm_terms`` (a @ b as explicit broadcast products) equals ``jnp.matmul`` to 1e-14 for
    inner dimensions 1-15 and batched leading axes."""
    rng = np.random.default_rng(4)
    for n, k, m, lead in [(15, 3, 15, ()), (3, 15, 15, ()), (7, 4, 4, (5,)), (3, 9, 6, (2, 3)), (4, 1, 2, ())]:
        a = jnp.asarray(rng.normal(size=lead + (n, k)))
        b = jnp.asarray(rng.normal(size=lead + (k, m)))
        out = kins.mm_terms(a, b)
        assert out.shape == lead + (n, m)
        np.testing.assert_allclose(np.asarray(out), np.asarray(a @ b), rtol=0, atol=1e-14 * k)
