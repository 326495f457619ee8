"""Generic UKF-M properties against independent references.

* linear Gaussian model: UKF-M (any weights, sigma or additive noise, either mean) == a textbook
  Kalman filter written here in numpy, to 1e-9 (means, covariances, innovations, log-lik);
* branch-free chi-square gating rejects an outlier (== the KF that skips it);
* S^1 measurements with ``y_minus`` wrapping == the KF on unwrapped angles;
* the iterative manifold mean (thesis 5.6.6) drives the weighted tangent mean of the propagated
  sigma points to zero on SO(3) where the plain ukfm mean does not;
* P stays symmetric positive definite over a long, nearly noise-free run;
* ``jax.grad`` of the total log-likelihood w.r.t. noise scales == central finite differences;
* the Gaussian helpers against SciPy.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

import jaxslam  # noqa: F401  (float64)
from jaxslam.filters import gaussian as gs
from jaxslam.filters.ukfm import (
    SigmaWeights,
    UKFMConfig,
    angle_phi_pair,
    euclidean_phi,
    euclidean_phi_inv,
    manifold_mean,
    pytree_euclidean,
    ukfm_filter,
    ukfm_propagate,
    wrap_angle_minus,
)
from jaxslam.kernels._sigma import propagate_points, sigma_offsets
from jaxslam.lie import so3

N_STEPS = 50


# ------------------------------------------------------------------------- linear model + KF


def _linear_problem(seed=0, n=4, q=2, l=2):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    F = np.eye(n) + 0.1 * A / np.max(np.abs(np.linalg.eigvals(A)))
    B = rng.normal(size=(n, 2))
    G = rng.normal(size=(n, q))
    H = rng.normal(size=(l, n))
    Qw = np.diag(rng.uniform(0.1, 0.5, q))
    R = np.diag(rng.uniform(0.2, 1.0, l))
    x0 = rng.normal(size=n)
    M = rng.normal(size=(n, n))
    P0 = M @ M.T / n + 0.5 * np.eye(n)
    us = rng.normal(size=(N_STEPS, 2))
    dts = rng.uniform(0.05, 0.2, N_STEPS)
    xt = x0 + rng.multivariate_normal(np.zeros(n), P0)
    ys = np.zeros((N_STEPS, l))
    for k in range(N_STEPS):
        xt = F @ xt + B @ us[k] * dts[k] + G @ rng.multivariate_normal(np.zeros(q), Qw)
        ys[k] = H @ xt + rng.multivariate_normal(np.zeros(l), R)
    has_y = rng.uniform(size=N_STEPS) < 0.7
    has_y[0] = True
    return dict(F=F, B=B, G=G, H=H, Qw=Qw, R=R, x0=x0, P0=P0, us=us, dts=dts, ys=ys, has_y=has_y)


def _kf(pb, has_y=None):
    """Textbook linear Kalman filter (numpy), same step order as ukfm_filter."""
    F, B, G, H, Qw, R = (pb[k] for k in ("F", "B", "G", "H", "Qw", "R"))
    has_y = pb["has_y"] if has_y is None else has_y
    x, P = pb["x0"].copy(), pb["P0"].copy()
    out = {"x": [], "P": [], "nu": [], "S": [], "ll": []}
    for k in range(N_STEPS):
        x = F @ x + B @ pb["us"][k] * pb["dts"][k]
        P = F @ P @ F.T + G @ Qw @ G.T
        nu = np.zeros(H.shape[0])
        S = np.zeros((H.shape[0],) * 2)
        ll = 0.0
        if has_y[k]:
            nu = pb["ys"][k] - H @ x
            S = H @ P @ H.T + R
            K = P @ H.T @ np.linalg.inv(S)
            x = x + K @ nu
            P = P - K @ S @ K.T
            ll = scipy.stats.multivariate_normal(np.zeros(len(nu)), S).logpdf(nu)
        for key, val in zip(("x", "P", "nu", "S", "ll"), (x, P, nu, S, ll)):
            out[key].append(val)
    return {k: np.array(v) for k, v in out.items()}


@jax.jit
def _linear_filter(cfg, F, B, G, H, x0, P0, us, dts, ys, has_y, Qw, R):
    """One compiled function for every weight set / alpha (weights are traced leaves of cfg)."""
    if cfg.noise == "sigma":
        def f(x, u, w, dt):
            return F @ x + B @ u * dt + G @ w
        Q = Qw
    else:
        def f(x, u, w, dt):
            return F @ x + B @ u * dt
        Q = G @ Qw @ G.T

    def h(x):
        return H @ x

    return ukfm_filter(f, h, euclidean_phi, euclidean_phi_inv, x0, P0, us, dts, ys, has_y, Q, R,
                       cfg)


def _run_linear(pb, cfg, has_y=None):
    has_y = pb["has_y"] if has_y is None else has_y
    args = [pb[k] for k in ("F", "B", "G", "H", "x0", "P0", "us", "dts", "ys")]
    args += [has_y, pb["Qw"], pb["R"]]
    return _linear_filter(cfg, *map(jnp.asarray, args))


def _assert_matches_kf(res, kf, has_y, tol=1e-9):
    np.testing.assert_allclose(res.x, kf["x"], rtol=tol, atol=tol)
    np.testing.assert_allclose(res.P, kf["P"], rtol=tol, atol=tol)
    m = np.asarray(has_y)
    np.testing.assert_allclose(np.asarray(res.diag.nu)[m], kf["nu"][m], rtol=tol, atol=tol)
    np.testing.assert_allclose(np.asarray(res.diag.S)[m], kf["S"][m], rtol=tol, atol=tol)
    np.testing.assert_allclose(np.asarray(res.diag.loglik)[m], kf["ll"][m], rtol=tol, atol=tol)
    np.testing.assert_allclose(float(res.loglik_total), kf["ll"].sum(), rtol=tol)


@pytest.fixture(scope="module")
def linear():
    pb = _linear_problem()
    return pb, _kf(pb)


@pytest.mark.parametrize("alpha", [1e-3, 1e-2, 0.1, 1.0])
@pytest.mark.parametrize("noise", ["sigma", "additive"])
@pytest.mark.parametrize("mean", ["ukfm", "iterative"])
def test_linear_model_equals_kalman_filter(linear, alpha, noise, mean):
    pb, kf = linear
    n, q = pb["P0"].shape[0], pb["Qw"].shape[0]
    # tol = 0: ukfm's TOL jitter (1e-9 I added to P) would otherwise be part of the answer
    cfg = UKFMConfig.from_alpha(n, q, (alpha, alpha, alpha), noise=noise, mean=mean, n_iter=2,
                                tol=0.0)
    # Rounding floor of the unscented mean itself: the predicted measurement averages
    # h(x +- xi_j) - h(x) (each rounded to eps |y|, |y| <= 17 here) with weight 1/(2 n alpha^2),
    # so ybar carries ~ eps |y| / alpha^2 ~ 4e-9 at ukfm's alpha = 1e-3 (measured: innovations
    # 3e-9, means 9e-10, P 1e-12); 1e-9 holds for alpha >= 1e-2 (measured <= 2e-11).
    tol = 1e-8 if alpha < 1e-2 else 1e-9
    _assert_matches_kf(_run_linear(pb, cfg), kf, pb["has_y"], tol=tol)


@pytest.mark.parametrize("noise", ["sigma", "additive"])
def test_symmetric_weights_equal_kalman_filter(linear, noise):
    pb, kf = linear
    n, q = pb["P0"].shape[0], pb["Qw"].shape[0]
    cfg = UKFMConfig.symmetric(n, q, noise=noise, mean="iterative", tol=0.0)
    w = cfg.w_state
    assert float(w.wm0 + 2 * n * w.wmj) == pytest.approx(1.0, abs=1e-15)
    _assert_matches_kf(_run_linear(pb, cfg), kf, pb["has_y"])


def test_gate_rejects_outlier(linear):
    pb, _ = linear
    k_out = int(np.flatnonzero(pb["has_y"])[10])
    pb = dict(pb, ys=pb["ys"].copy())
    pb["ys"][k_out] += 100.0  # ~100 sigma
    n, q, l = pb["P0"].shape[0], pb["Qw"].shape[0], pb["R"].shape[0]
    gate = gs.chi2_threshold(l, 0.9999)
    cfg = UKFMConfig.from_alpha(n, q, noise="sigma", tol=0.0, gate_chi2=gate)
    res = _run_linear(pb, cfg)
    acc = np.asarray(res.diag.accepted)
    assert int(res.n_rejected) == 1
    assert not acc[k_out] and np.asarray(res.diag.nis)[k_out] > gate
    assert np.array_equal(acc, np.asarray(pb["has_y"]) & (np.arange(N_STEPS) != k_out))
    # the rejected step leaves the prior untouched ...
    np.testing.assert_array_equal(np.asarray(res.x)[k_out], np.asarray(res.x_prior)[k_out])
    np.testing.assert_array_equal(np.asarray(res.P)[k_out], np.asarray(res.P_prior)[k_out])
    # ... and the whole run equals the KF that never saw that measurement
    skip = pb["has_y"] & (np.arange(N_STEPS) != k_out)
    kf = _kf(pb, has_y=skip)
    np.testing.assert_allclose(res.x, kf["x"], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(res.P, kf["P"], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(float(res.loglik_total), kf["ll"].sum(), rtol=1e-9)
    # without the gate the outlier is absorbed and changes the estimate a lot
    res_nogate = _run_linear(pb, UKFMConfig.from_alpha(n, q, noise="sigma", tol=0.0))
    assert int(res_nogate.n_rejected) == 0
    assert np.max(np.abs(np.asarray(res_nogate.x)[k_out] - kf["x"][k_out])) > 1.0


def test_pytree_state_and_wrapped_angle_measurement():
    """Heading theta (S^1) + rate, theta measured near +-pi: with ``angle_phi_pair`` and
    ``wrap_angle_minus`` the UKF-M equals the linear KF run on unwrapped angles."""
    rng = np.random.default_rng(5)
    dt, n_steps = 0.1, 60
    Fm = np.array([[1.0, dt], [0.0, 1.0]])
    Qm = np.diag([1e-4, 1e-3])
    Hm = np.array([[1.0, 0.0]])
    Rm = np.array([[0.05**2]])
    th = np.pi - 0.3 + 0.12 * dt * np.arange(1, n_steps + 1)  # crosses pi at ~ step 25
    y_unwrapped = th + 0.05 * rng.normal(size=n_steps)
    y_wrapped = np.arctan2(np.sin(y_unwrapped), np.cos(y_unwrapped))
    x0 = np.array([np.pi - 0.3, 0.1])
    P0 = np.diag([0.1**2, 0.05**2])

    x, P, xs_kf, nus_kf = x0.copy(), P0.copy(), [], []
    for k in range(n_steps):
        x, P = Fm @ x, Fm @ P @ Fm.T + Qm
        S = Hm @ P @ Hm.T + Rm
        nu = y_unwrapped[k] - Hm @ x
        K = P @ Hm.T @ np.linalg.inv(S)
        x, P = x + K @ nu, P - K @ S @ K.T
        xs_kf.append(x)
        nus_kf.append(nu)
    xs_kf = np.array(xs_kf)

    phi, phi_inv = angle_phi_pair([True, False])
    Fj = jnp.asarray(Fm)

    def f(x, u, w, dt):
        return phi(x, Fj @ x - x)  # x' = F x with the angle kept in [-pi, pi]

    def h(x):
        return x[:1]

    cfg = UKFMConfig.from_alpha(2, None, (1e-3, 0, 1e-3), noise="additive", tol=0.0)
    res = jax.jit(lambda ys: ukfm_filter(
        f, h, phi, phi_inv, jnp.asarray(x0), jnp.asarray(P0), jnp.zeros((n_steps, 0)), dt, ys,
        jnp.ones(n_steps, bool), jnp.asarray(Qm), jnp.asarray(Rm), cfg,
        y_minus=wrap_angle_minus([True])))(jnp.asarray(y_wrapped[:, None]))
    th_est = np.asarray(res.x)[:, 0]
    d_th = np.arctan2(np.sin(th_est - xs_kf[:, 0]), np.cos(th_est - xs_kf[:, 0]))
    np.testing.assert_allclose(d_th, 0.0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(res.x)[:, 1], xs_kf[:, 1], atol=1e-9)
    np.testing.assert_allclose(np.asarray(res.diag.nu)[:, 0], np.array(nus_kf)[:, 0], atol=1e-9)
    assert np.max(np.abs(th_est)) <= np.pi

    # pytree_euclidean: same linear filter with the state split in a dict
    phi_t, phi_inv_t = pytree_euclidean({"a": jnp.zeros(1), "b": jnp.zeros(1)})
    xt = phi_t({"a": jnp.array([1.0]), "b": jnp.array([2.0])}, jnp.array([0.5, -1.0]))
    assert float(xt["a"][0]) == 1.5 and float(xt["b"][0]) == 1.0
    np.testing.assert_array_equal(
        phi_inv_t({"a": jnp.array([1.0]), "b": jnp.array([2.0])}, xt), [0.5, -1.0])


# --------------------------------------------------------------------- SO(3) iterative mean


def _so3_phi(R, xi):
    return so3.exp(xi) @ R


def _so3_phi_inv(R, Y):
    return so3.log(Y @ R.T)


_A = so3.exp(jnp.array([0.4, -0.2, 0.9]))
_R0 = so3.exp(jnp.array([0.3, 0.5, -0.7]))
_P_SO3 = jnp.diag(jnp.array([0.3, 0.2, 0.25]) ** 2)


def _f_so3(R, u, w, dt):
    return R @ _A @ R


@jax.jit
def _so3_residual(w, mu):
    """|sum_i w_i phi_inv(mu, X_i)| over the centre and the propagated state sigma points."""
    xis = sigma_offsets(gs.safe_cholesky(_P_SO3, 1e-9), w.scale)
    X = propagate_points(_f_so3, _so3_phi, _R0, None, 0.0, xis, jnp.zeros((0, 0)), jnp.zeros(0))
    pts = jnp.concatenate([_f_so3(_R0, None, None, 0.0)[None], X])
    wts = jnp.concatenate([jnp.stack([w.wm0]), jnp.full(6, w.wmj)])
    return jnp.linalg.norm(wts @ jax.vmap(lambda Y: _so3_phi_inv(mu, Y))(pts))


@functools.partial(jax.jit, static_argnums=(1, 2))
def _so3_prop(w, mean, n_iter):
    return ukfm_propagate(_f_so3, _so3_phi, _so3_phi_inv, _R0, _P_SO3, None, 1e-4 * jnp.eye(3),
                          0.0, w_state=w, noise="additive", mean=mean, n_iter=n_iter)


@pytest.mark.parametrize("weights", ["symmetric", "alpha"])
def test_iterative_mean_converges_on_so3(weights):
    """f(R) = R A R is strongly nonlinear in the tangent space; big P (~0.3 rad).

    The weighted tangent mean of the propagated sigma points, r = sum_i w_i phi_inv(mu, X_i),
    is far from zero at the ukfm mean mu = f(R) and vanishes after the iteration."""
    w = SigmaWeights.symmetric(3) if weights == "symmetric" else SigmaWeights.from_alpha(3, 0.5)
    r = [float(_so3_residual(w, _so3_prop(w, "iterative", k)[0])) for k in (0, 1, 2, 10)]
    print("tangent mean residual by iteration:", r)
    assert r[0] > 1e-2  # the plain ukfm mean is off-centre
    assert r[1] < 0.05 * r[0] and r[2] < 0.05 * r[1]  # linear convergence
    assert r[3] < 1e-12
    # n_iter = 0 is exactly the ukfm mean and covariance
    x_u, P_u = _so3_prop(w, "ukfm", 0)
    x_0, P_0 = _so3_prop(w, "iterative", 0)
    np.testing.assert_allclose(x_0, x_u, atol=1e-15)
    np.testing.assert_allclose(P_0, P_u, rtol=1e-12, atol=1e-15)
    # and the iterated covariance is still SPD, re-centred (differs from the ukfm one)
    x_10, P_10 = _so3_prop(w, "iterative", 10)
    assert np.linalg.eigvalsh(P_10).min() > 0
    assert np.abs(np.asarray(P_10) - np.asarray(P_u)).max() > 1e-6


def test_manifold_mean_geodesic_midpoint():
    pts = jnp.stack([so3.exp(jnp.array([0.5, 0.0, 0.0])), so3.exp(jnp.array([0.0, 0.7, 0.0]))])
    mu, res = jax.jit(manifold_mean, static_argnums=(0, 1, 5))(
        _so3_phi, _so3_phi_inv, pts, jnp.array([0.5, 0.5]), pts[0], 20)
    assert float(jnp.linalg.norm(res)) < 1e-13
    # equal weights: mu is the geodesic midpoint R0 Exp(Log(R0^T R1) / 2)
    mid = pts[0] @ so3.exp(0.5 * so3.log(pts[0].T @ pts[1]))
    np.testing.assert_allclose(mu, mid, atol=1e-12)


# ------------------------------------------------------------------- attitude + gyro bias


def _att_model():
    """State (R, b): R body->nav, gyro bias b. Noise w = (gyro noise, bias random walk)."""
    g = jnp.array([0.0, 0.0, 9.81])
    m = jnp.array([0.4, 0.0, 0.9])

    def f(x, u, w, dt):
        R, b = x
        return R @ so3.exp((u - b + w[:3]) * dt), b + w[3:] * dt

    def h(x):
        R, _ = x
        return jnp.concatenate([R.T @ g, R.T @ m])

    def phi(x, xi):
        return so3.exp(xi[:3]) @ x[0], x[1] + xi[3:]

    def phi_inv(x, y):
        return jnp.concatenate([so3.log(y[0] @ x[0].T), y[1] - x[1]])

    return f, h, phi, phi_inv


def _att_data(n_steps, seed=1):
    rng = np.random.default_rng(seed)
    t = np.arange(n_steps) * 0.01
    gyro = np.stack([0.3 * np.sin(t), 0.2 * np.cos(0.7 * t), 0.1 + 0.05 * t], axis=1)
    return jnp.asarray(gyro + 0.01 * rng.normal(size=gyro.shape)), rng


def test_covariance_stays_spd_long_run():
    """6000 steps, Q ~ 1e-24, near-perfect measurements (R = 1e-10): P is driven to the
    rounding floor in the observed directions. It must stay exactly symmetric, finite and
    positive definite (ukfm's TOL jitter, PSD-safe Cholesky)."""
    f, h, phi, phi_inv = _att_model()
    n_steps = 6000
    gyro, rng = _att_data(n_steps)
    ys = jnp.asarray(np.tile([0.0, 0.0, 9.81, 0.4, 0.0, 0.9], (n_steps, 1))
                     + 1e-5 * rng.normal(size=(n_steps, 6)))
    x0 = (jnp.eye(3), jnp.zeros(3))
    P0 = jnp.diag(jnp.array([0.1, 0.1, 0.1, 0.01, 0.01, 0.01]) ** 2)
    Q = 1e-24 * jnp.eye(6)
    R = 1e-10 * jnp.eye(6)

    @jax.jit
    def run(tol):
        cfg = UKFMConfig.from_alpha(6, 6, noise="sigma", tol=tol)
        return ukfm_filter(f, h, phi, phi_inv, x0, P0, gyro, 0.01, ys, jnp.ones(n_steps, bool),
                           Q, R, cfg, keep_prior=False)

    for tol in (1e-9, 0.0):
        Ps = np.asarray(run(tol).P)
        assert np.all(np.isfinite(Ps))
        assert np.array_equal(Ps, np.swapaxes(Ps, 1, 2))
        eig = np.linalg.eigvalsh(Ps)
        print(f"tol={tol}: min eig {eig.min():.3e}, max eig {eig.max():.3e}")
        if tol > 0:
            assert eig.min() > 0.0
        else:  # no jitter: P - K S K^T may lose a few ulps, never more
            assert eig.min() > -1e-14 * eig.max()


def test_grad_loglik_matches_finite_differences():
    """d(total log-lik)/d(log sigma_gyro, log sigma_meas) by reverse mode through the whole
    scanned filter vs central differences. At ukfm's alpha = 1e-3 the log-likelihood itself
    carries ~1e-9 rounding noise (the 1/alpha^2 weights, see the linear test), which limits the
    difference step to ~1e-3; at alpha = 0.1 a 1e-4 step agrees to ~2e-9."""
    f, h, phi, phi_inv = _att_model()
    n_steps = 200
    gyro, rng = _att_data(n_steps, seed=2)
    ys = jnp.asarray(np.tile([0.0, 0.0, 9.81, 0.4, 0.0, 0.9], (n_steps, 1))
                     + 0.05 * rng.normal(size=(n_steps, 6)))
    has_y = jnp.asarray(np.arange(n_steps) % 5 == 4)
    x0 = (so3.exp(jnp.array([0.05, -0.03, 0.1])), jnp.zeros(3))
    P0 = jnp.diag(jnp.array([0.1, 0.1, 0.2, 0.01, 0.01, 0.01]) ** 2)

    @jax.jit
    def total_ll(log_s, cfg):
        sq, sr = jnp.exp(log_s[0]), jnp.exp(log_s[1])
        Q = jnp.diag(jnp.array([sq, sq, sq, 1e-3, 1e-3, 1e-3]) ** 2)
        R = sr**2 * jnp.eye(6)
        res = ukfm_filter(f, h, phi, phi_inv, x0, P0, gyro, 0.01, ys, has_y, Q, R, cfg,
                          keep_prior=False)
        return res.loglik_total

    grad = jax.jit(jax.grad(total_ll))
    s = jnp.log(jnp.array([0.02, 0.04]))
    for alpha, eps in ((0.1, 1e-4), (1e-3, 1e-3)):
        cfg = UKFMConfig.from_alpha(6, 6, (alpha,) * 3, noise="sigma")
        g = np.asarray(grad(s, cfg))
        fd = np.array([(total_ll(s + eps * e, cfg) - total_ll(s - eps * e, cfg)) / (2 * eps)
                       for e in np.eye(2)])
        print(f"alpha={alpha}: grad {g}, fd {fd}, rel {np.abs(g - fd) / np.abs(fd)}")
        assert np.all(np.isfinite(g))
        np.testing.assert_allclose(g, fd, rtol=1e-6)


# -------------------------------------------------------------------------- Gaussian helpers


def test_gaussian_helpers_against_scipy():
    rng = np.random.default_rng(7)
    M = rng.normal(size=(5, 5))
    S = M @ M.T + 0.1 * np.eye(5)
    nu = rng.normal(size=5)
    ll = scipy.stats.multivariate_normal(np.zeros(5), S).logpdf(nu)
    np.testing.assert_allclose(gs.gaussian_loglik(jnp.asarray(nu), jnp.asarray(S)), ll,
                               rtol=1e-12)
    np.testing.assert_allclose(gs.nis(jnp.asarray(nu), jnp.asarray(S)),
                               nu @ np.linalg.solve(S, nu), rtol=1e-12)
    assert gs.chi2_threshold(3, 0.999) == pytest.approx(16.2662361962381, rel=1e-12)
    # computed from scipy.special (no scipy.stats import): bit-identical to scipy.stats' ppf
    for dof in (1, 2, 3, 6, 15, 600, 12000):
        for q in (0.0005, 0.025, 0.5, 0.95, 0.975, 0.99, 0.9999):
            assert gs.chi2_threshold(dof, q) == float(scipy.stats.chi2.ppf(q, dof)), (dof, q)
    np.testing.assert_allclose(gs.chi2_sf(jnp.asarray(7.81472790325118), 3), 0.05, rtol=1e-10)
    np.testing.assert_allclose(gs.safe_cholesky(jnp.asarray(S)), np.linalg.cholesky(S),
                               rtol=1e-12, atol=1e-14)


def test_safe_cholesky_psd_inputs_never_nan():
    # singular PSD (zero rows, as ukfm's P0), rank-deficient, and a few ulps indefinite
    v = np.array([1.0, 2.0, -1.0, 0.5])
    cases = [np.diag([1.0, 0.0, 0.0, 2.0]), np.outer(v, v),
             np.outer(v, v) - 1e-15 * np.eye(4), np.zeros((4, 4))]
    chol = jax.jit(gs.safe_cholesky)
    grad = jax.jit(jax.grad(lambda A_: jnp.sum(jnp.sin(gs.safe_cholesky(A_)))))
    for A in cases:
        L = chol(jnp.asarray(A))
        assert np.all(np.isfinite(L))
        np.testing.assert_allclose(L @ L.T, A, atol=1e-11 * max(1.0, np.abs(A).max()))
        assert np.all(np.isfinite(grad(jnp.asarray(A))))
    # with jitter, exactly chol(A + jitter I) (ukfm's chol(P + TOL I))
    A = np.diag([1.0, 0.0, 0.0, 2.0])
    np.testing.assert_array_equal(gs.safe_cholesky(jnp.asarray(A), 1e-9),
                                  jnp.linalg.cholesky(jnp.asarray(A) + 1e-9 * jnp.eye(4)))
    # a filter step from a singular P0 and a singular Q (zero bias noise) stays finite
    f, h, phi, phi_inv = _att_model()
    w = SigmaWeights.from_alpha(6, 1e-3)
    prop = jax.jit(ukfm_propagate, static_argnums=(0, 1, 2))
    Q = jnp.diag(jnp.array([1e-4] * 3 + [0.0] * 3))
    x, P = prop(f, phi, phi_inv, (jnp.eye(3), jnp.zeros(3)), jnp.zeros((6, 6)),
                jnp.array([0.1, 0.0, 0.0]), Q, 0.01, w_state=w, w_noise=w, tol=0.0)
    assert np.all(np.isfinite(P)) and np.all(np.isfinite(x[0]))
