"""INS process model, error dynamics and discretisation against independent references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxslam  # noqa: F401  (float64)
from jaxslam.lie import so3
from jaxslam.models import discretize, ins


def _params(inv_tau=(0.0, 0.0), earth=False):
    noise = ins.ImuNoise(
        accel_nd=jnp.asarray(6e-4),
        gyro_nd=jnp.asarray(1.2e-4),
        accel_rw=jnp.asarray(2e-5),
        gyro_rw=jnp.asarray(2e-6),
        inv_tau_a=jnp.asarray(inv_tau[0]),
        inv_tau_g=jnp.asarray(inv_tau[1]),
    )
    w = jnp.array([3.26e-5, 0.0, -6.53e-5]) if earth else jnp.zeros(3)
    return ins.InsParams(noise=noise, gravity_ned=jnp.array([0.0, 0.0, 9.82]), earth_rate_ned=w)


def _state(rng):
    return ins.NavState(
        R=so3.exp(jnp.asarray(rng.normal(size=3))),
        v=jnp.asarray(rng.normal(size=3)),
        p=jnp.asarray(rng.normal(size=3) * 10),
        ba=jnp.asarray(rng.normal(size=3) * 0.01),
        bg=jnp.asarray(rng.normal(size=3) * 1e-3),
    )


def test_propagate_exact_for_constant_body_rate_and_force():
    """One closed-form step equals a fine RK-free substep integration (dense limit)."""
    rng = np.random.default_rng(1)
    p = _params()
    x = _state(rng)
    gyro = jnp.array([0.3, -0.2, 0.5])
    acc = jnp.array([0.4, 0.1, -9.7])
    dt = 0.5
    one = ins.propagate(x, gyro, acc, jnp.asarray(dt), p)
    n = 20000

    def body(x, _):
        return ins.propagate(x, gyro, acc, jnp.asarray(dt / n), p), None

    fine, _ = jax.lax.scan(body, x, None, length=n)
    # the substep scheme is itself exact for constant inputs, so both agree to rounding
    np.testing.assert_allclose(one.R, fine.R, atol=1e-11)
    np.testing.assert_allclose(one.v, fine.v, atol=1e-9)
    np.testing.assert_allclose(one.p, fine.p, atol=1e-9)


def test_propagate_matches_ode_integration():
    """Closed form vs an independent RK4 integration of the continuous ODE (eq. 11)."""
    rng = np.random.default_rng(2)
    p = _params(inv_tau=(1 / 300.0, 1 / 100.0), earth=True)
    x = _state(rng)
    gyro = np.array([0.3, -0.2, 0.5])
    acc = np.array([0.4, 0.1, -9.7])
    dt, n = 0.2, 4000
    h = dt / n
    w = np.asarray(p.earth_rate_ned)
    g = np.asarray(p.gravity_ned)
    R, v, pp = np.asarray(x.R), np.asarray(x.v), np.asarray(x.p)
    ba, bg = np.asarray(x.ba), np.asarray(x.bg)

    def hat(a):
        return np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])

    def f(s):
        R, v, pp, ba, bg = s
        om = gyro - bg
        Rdot = R @ hat(om) - hat(w) @ R
        vdot = R @ (acc - ba) + g - 2 * np.cross(w, v)
        return (Rdot, vdot, v, -ba / 300.0, -bg / 100.0)

    s = (R, v, pp, ba, bg)
    for _ in range(n):
        k1 = f(s)
        k2 = f(tuple(a + 0.5 * h * b for a, b in zip(s, k1)))
        k3 = f(tuple(a + 0.5 * h * b for a, b in zip(s, k2)))
        k4 = f(tuple(a + h * b for a, b in zip(s, k3)))
        s = tuple(a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4))
    out = ins.propagate(x, jnp.asarray(gyro), jnp.asarray(acc), jnp.asarray(dt), p)
    # bias decays during the step in the ODE but is held in the closed form: O(dt^2/tau)
    np.testing.assert_allclose(out.R, s[0], atol=2e-6)
    np.testing.assert_allclose(out.v, s[1], atol=2e-6)
    np.testing.assert_allclose(out.p, s[2], atol=2e-7)
    np.testing.assert_allclose(out.ba, s[3], rtol=1e-10)
    np.testing.assert_allclose(out.bg, s[4], rtol=1e-10)


@pytest.mark.parametrize("earth", [False, True])
def test_error_dynamics_matches_linearised_propagation(earth):
    """expm(A dt) equals the Jacobian of the discrete map in error coordinates (to O(dt^2))."""
    rng = np.random.default_rng(3)
    p = _params(inv_tau=(1 / 200.0, 1 / 50.0), earth=earth)
    x = _state(rng)
    gyro = jnp.array([0.1, -0.05, 0.2])
    acc = jnp.array([0.3, -0.2, -9.8])
    for dt in (1e-3, 1e-4):
        x1 = ins.propagate(x, gyro, acc, jnp.asarray(dt), p)
        F_ad = jax.jacfwd(
            lambda d: ins.local(x1, ins.propagate(ins.retract(x, d), gyro, acc, jnp.asarray(dt), p))
        )(jnp.zeros(15))
        A = ins.error_dynamics(x, gyro, acc, p)
        F_vl, _ = discretize.van_loan(A, jnp.zeros((15, 15)), jnp.asarray(dt))
        err = np.abs(np.asarray(F_ad - F_vl)).max()
        assert err < 5.0 * dt**2 * 10, (dt, err)


def test_noise_input_matrix_matches_noise_jacobian():
    """d(error)/d(noise) of one step equals G dt to first order."""
    rng = np.random.default_rng(4)
    p = _params()
    x = _state(rng)
    gyro = jnp.array([0.1, -0.05, 0.2])
    acc = jnp.array([0.3, -0.2, -9.8])
    dt = 1e-4
    x1 = ins.propagate(x, gyro, acc, jnp.asarray(dt), p)
    J = jax.jacfwd(lambda w: ins.local(x1, ins.propagate(x, gyro, acc, jnp.asarray(dt), p, noise=w)))(
        jnp.zeros(12)
    )
    # noise enters the samples (n_a, n_g) integrated over dt, the biases (w_a, w_g) directly
    G = np.asarray(ins.noise_input_matrix(x))
    G_expected = G.copy()
    G_expected[:, :6] *= dt
    np.testing.assert_allclose(np.asarray(J)[3:], G_expected[3:], atol=5e-8)


@pytest.mark.parametrize("dt,tol", [(1 / 200, 1e-12), (1 / 30, 1e-9)])
def test_van_loan_series_equals_expm(dt, tol):
    rng = np.random.default_rng(5)
    p = _params(inv_tau=(1 / 300.0, 1 / 100.0), earth=True)
    x = _state(rng)
    A = ins.error_dynamics(x, jnp.zeros(3), jnp.array([0.5, 0.2, -9.8]), p)
    G = ins.noise_input_matrix(x)
    Q = G @ ins.continuous_noise_cov(p.noise) @ G.T
    F0, Q0 = discretize.van_loan(A, Q, jnp.asarray(dt))
    F1, Q1 = discretize.van_loan_series(A, Q, jnp.asarray(dt), order=6, squarings=1)
    rel = lambda a, b: float(np.abs(a - b).max() / np.abs(b).max())  # noqa: E731
    assert rel(F1, F0) < tol
    assert rel(Q1, Q0) < tol
    # order 3, the filter default at IMU rates: still far below the modelling error
    F3, Q3 = discretize.van_loan_series(A, Q, jnp.asarray(1 / 200), order=3)
    F0, Q0 = discretize.van_loan(A, Q, jnp.asarray(1 / 200))
    assert rel(F3, F0) < 1e-7 and rel(Q3, Q0) < 1e-6


def test_van_loan_against_brute_force_integral():
    """Qd = int_0^dt e^{As} Q e^{A^T s} ds by dense quadrature."""
    from scipy.integrate import quad_vec
    from scipy.linalg import expm

    rng = np.random.default_rng(6)
    A = rng.normal(size=(4, 4))
    B = rng.normal(size=(4, 4))
    Q = B @ B.T
    dt = 0.3
    ref, _ = quad_vec(lambda s: expm(A * s) @ Q @ expm(A * s).T, 0.0, dt, epsabs=1e-14, epsrel=1e-13)
    F, Qd = discretize.van_loan(jnp.asarray(A), jnp.asarray(Q), jnp.asarray(dt))
    np.testing.assert_allclose(F, expm(A * dt), rtol=1e-12)
    np.testing.assert_allclose(Qd, ref, rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize("tau", [50.0, 1e4, np.inf])
def test_gauss_markov_discrete_variance(tau):
    s, dt = 3e-3, 0.01
    inv = 0.0 if np.isinf(tau) else 1.0 / tau
    v = float(discretize.discrete_gauss_markov_var(jnp.asarray(s), jnp.asarray(inv), jnp.asarray(dt)))
    _, Qd = discretize.van_loan(jnp.array([[-inv]]), jnp.array([[s**2]]), jnp.asarray(dt))
    np.testing.assert_allclose(v, float(Qd[0, 0]), rtol=1e-12)
    # random-walk limit and gradient finite
    g = jax.grad(lambda t: discretize.discrete_gauss_markov_var(jnp.asarray(s), t, jnp.asarray(dt)))(
        jnp.asarray(inv)
    )
    assert np.isfinite(g)


def test_gamma2_series_and_closed_form_agree():
    for th in (1e-5, 1e-3, 0.2, 2.0):
        phi = jnp.array([0.3, -0.5, 0.81]) / np.linalg.norm([0.3, -0.5, 0.81]) * th
        # numerical double integral of Exp(u phi)
        us = np.linspace(0, 1, 2001)
        E = np.asarray(jax.vmap(so3.exp)(jnp.asarray(us[:, None] * np.asarray(phi)[None])))
        inner = np.cumsum((E[1:] + E[:-1]) / 2 * (us[1] - us[0]), axis=0)
        inner = np.concatenate([np.zeros((1, 3, 3)), inner])
        ref = np.trapezoid(inner, us, axis=0)
        np.testing.assert_allclose(ins.gamma2(phi), ref, atol=1e-6)


@pytest.mark.parametrize("dt", [1 / 400, 1 / 20, 0.5, 5.0])
def test_van_loan_auto_is_exact_for_short_and_long_steps(dt):
    """IMU steps use the series, long gaps the Pade exponential; both equal expm."""
    rng = np.random.default_rng(8)
    p = _params(inv_tau=(1 / 300.0, 1 / 100.0), earth=True)
    x = _state(rng)
    A = ins.error_dynamics(x, jnp.zeros(3), jnp.array([0.5, 0.2, -9.8]), p)
    G = ins.noise_input_matrix(x)
    Q = G @ ins.continuous_noise_cov(p.noise) @ G.T
    F0, Q0 = discretize.van_loan(A, Q, jnp.asarray(dt))
    F1, Q1 = jax.jit(discretize.van_loan_auto)(A, Q, jnp.asarray(dt))
    assert float(np.abs(F1 - F0).max() / np.abs(F0).max()) < 1e-11
    assert float(np.abs(Q1 - Q0).max() / np.abs(Q0).max()) < 1e-11


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-3, 0.3, 2.5])
def test_eskf_reset_jacobian_closed_form_equals_autodiff(scale):
    """``eskf.reset_jacobian`` (identity with ``J_l(dtheta)`` on the attitude block) equals the
    forward-mode Jacobian of ``local(x (+) dx, x (+) d)`` at ``d = dx`` that ``eskf.update`` used
    before, to 1e-13, from a zero correction to 2.5 rad; and a central difference of the
    same map to 1e-7."""
    from jaxslam.filters import eskf

    rng = np.random.default_rng(int(scale * 1e3) + 3)
    x = _state(rng)
    dx = jnp.asarray(rng.normal(size=15))
    dx = dx.at[6:9].set(dx[6:9] / jnp.linalg.norm(dx[6:9]) * scale)
    x_plus = ins.retract(x, dx)
    f = lambda d: ins.local(x_plus, ins.retract(x, d))  # noqa: E731
    ad = np.asarray(jax.jacfwd(f)(dx))
    G = np.asarray(eskf.reset_jacobian(dx))
    np.testing.assert_allclose(G, ad, rtol=0, atol=1e-13)
    h = 1e-6
    fd = np.stack([(np.asarray(f(dx + h * e)) - np.asarray(f(dx - h * e))) / (2 * h) for e in np.eye(15)], 1)
    np.testing.assert_allclose(G, fd, rtol=0, atol=1e-7)
    assert np.abs(G - np.eye(15)).max() >= (0.3 * scale if scale < 1 else 0.1)  # not the identity


def _textbook_update(fs, h, y, R):
    """Reference ESKF update (dense matrices, LAPACK Cholesky): ``K = P H^T S^-1``, the Joseph
    form ``(I - K H) P (I - K H)^T + K R K^T``, the reset ``G P G^T`` with the full
    ``eskf.reset_jacobian``."""
    from jaxslam.filters import eskf

    x, P = fs.x, np.asarray(fs.P)
    H = np.asarray(jax.jacfwd(lambda d: h(ins.retract(x, d)))(jnp.zeros(15)))
    R = np.asarray(R)
    nu = np.asarray(y - h(x))
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    IKH = np.eye(15) - K @ H
    dx = K @ nu
    G = np.asarray(eskf.reset_jacobian(jnp.asarray(dx)))
    P_plus = G @ (IKH @ P @ IKH.T + K @ R @ K.T) @ G.T
    nis = float(nu @ np.linalg.solve(S, nu))
    ll = -0.5 * (nis + np.linalg.slogdet(S)[1] + nu.size * np.log(2 * np.pi))
    return ins.retract(x, jnp.asarray(dx)), P_plus, S, nis, ll


@pytest.mark.parametrize("dim", [1, 3, 6])
def test_eskf_update_equals_textbook_joseph_form(dim):
    """``eskf.update`` (the Joseph form expanded into rank-d products, the reset on the attitude
    rows and columns only, a closed-form Cholesky of S for d <= 3 and LAPACK's for larger d)
    equals the dense textbook update to 1e-12 of the scale of P, state, NIS and
    log-likelihood, on a random 15-state P and a nonlinear measurement (antenna positions
    through lever arms, or a heading)."""
    from jaxslam.filters import eskf
    from jaxslam.models import gnss as gnss_model

    rng = np.random.default_rng(dim)
    x = _state(rng)
    Araw = rng.normal(size=(15, 15)) * np.r_[np.full(3, 2.0), np.full(3, 0.3), np.full(3, 0.05), np.full(6, 0.01)]
    P0 = jnp.asarray(Araw @ Araw.T + 1e-6 * np.eye(15))
    levers = jnp.asarray(rng.normal(size=(2, 3)))
    if dim == 1:
        def h(s):
            return gnss_model.baseline_heading(s, levers[1] - levers[0])[None]
    else:
        def h(s):
            return jnp.concatenate([gnss_model.antenna_position(s, levers[a], jnp.array([0.01, -0.02, 0.1]), 0.02)
                                    for a in range(dim // 3)])
    y = h(x) + jnp.asarray(rng.normal(size=dim)) * 0.5
    Rm = jnp.asarray(np.diag(rng.uniform(0.1, 1.0, size=dim)))
    fs = eskf.FilterState(x=x, P=P0)
    out, d = eskf.update(fs, h, y, Rm)
    x_ref, P_ref, S_ref, nis_ref, ll_ref = _textbook_update(fs, h, y, Rm)
    sc = float(np.abs(P_ref).max())
    np.testing.assert_allclose(np.asarray(out.P), P_ref, rtol=0, atol=1e-12 * sc)
    np.testing.assert_array_equal(np.asarray(out.P), np.asarray(out.P).T)
    np.testing.assert_allclose(np.asarray(d.S), S_ref, rtol=1e-12, atol=0)
    for name in ("R", "v", "p", "ba", "bg"):
        np.testing.assert_allclose(np.asarray(getattr(out.x, name)), np.asarray(getattr(x_ref, name)), rtol=0, atol=1e-12)
    assert abs(float(d.nis) - nis_ref) <= 1e-12 * nis_ref and abs(float(d.loglik) - ll_ref) <= 1e-11 * abs(ll_ref)
    assert bool(d.accepted) and float(np.abs(np.asarray(out.P) - np.asarray(P0)).max()) > 1e-3 * sc  # it updated


def test_eskf_small_cholesky_and_semidefinite_innovation():
    """The closed-form Cholesky of the update (``d <= 3``) equals LAPACK's to 1e-14 on random
    SPD matrices and reports failure (a pivot not positive) as ``jnp.linalg.cholesky`` does;
    an update whose S is singular (exact measurement R = 0 of a direction P does not know)
    takes the repaired factorisation: finite state, P, NIS and gradient."""
    from jaxslam.filters import eskf

    rng = np.random.default_rng(11)
    for d in (1, 2, 3):
        for _ in range(5):
            a = rng.normal(size=(d, d))
            M = jnp.asarray(a @ a.T + 0.1 * np.eye(d))
            L, ok = eskf._chol_small(M)
            assert bool(ok)
            np.testing.assert_allclose(np.asarray(L), np.linalg.cholesky(np.asarray(M)), rtol=0, atol=1e-14 * float(M.max()))
    bad = jnp.asarray(np.diag([1.0, -1e-3, 2.0]))
    assert not bool(eskf._chol_small(bad)[1]) and not bool(eskf._chol_small(jnp.diag(jnp.array([1.0, 0.0, 1.0])))[1])
    assert not bool(eskf._chol_small(jnp.full((3, 3), jnp.nan))[1])
    x = _state(rng)
    P0 = jnp.diag(jnp.r_[jnp.zeros(3), jnp.ones(12)])  # position known exactly
    fs = eskf.FilterState(x=x, P=P0)

    def h(s):
        return s.p

    def loss(y):
        out, d = eskf.update(fs, h, y, jnp.zeros((3, 3)))
        return jnp.sum(out.P) + d.nis + jnp.sum(out.x.p)

    y = x.p + 1e-3
    out, d = eskf.update(fs, h, y, jnp.zeros((3, 3)))
    assert np.all(np.isfinite(np.asarray(out.P))) and np.isfinite(float(d.nis)) and float(d.nis) > 1e6
    # the same as the LAPACK path with the repaired factor (gaussian.safe_cholesky of S)
    from jaxslam.filters.gaussian import cho_solve, safe_cholesky

    H = np.asarray(jax.jacfwd(lambda dd: h(ins.retract(x, dd)))(jnp.zeros(15)))
    Pn = np.asarray(P0)
    S = H @ Pn @ H.T
    L = safe_cholesky(jnp.asarray(S))
    KT = np.asarray(cho_solve(L, jnp.asarray(H @ Pn)))
    nu = np.asarray(y - x.p)
    z = np.linalg.solve(np.asarray(L), nu)
    dx = KT.T @ nu
    IKH = np.eye(15) - KT.T @ H
    G = np.asarray(eskf.reset_jacobian(jnp.asarray(dx)))
    P_ref = G @ (IKH @ Pn @ IKH.T) @ G.T
    assert abs(float(d.nis) - float(z @ z)) <= 1e-9 * float(z @ z)
    np.testing.assert_allclose(np.asarray(out.P), P_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(out.x.p), np.asarray(ins.retract(x, jnp.asarray(dx)).p), rtol=0, atol=1e-12)
    g = jax.grad(loss)(y)
    assert np.all(np.isfinite(np.asarray(g)))
    # batched over R (the cond becomes a select: both branches differentiated), a singular and
    # a healthy S: the gradient in y stays finite, the healthy one equals the unbatched gradient
    Rs = jnp.stack([jnp.zeros((3, 3)), 0.5 * jnp.eye(3)])

    def loss_yR(yy, R):
        out, dd = eskf.update(fs, h, yy, R)
        return jnp.sum(out.P) + dd.nis + jnp.sum(out.x.p)

    gb = jax.vmap(jax.grad(loss_yR), in_axes=(None, 0))(y, Rs)
    assert np.all(np.isfinite(np.asarray(gb)))
    np.testing.assert_allclose(np.asarray(gb[1]), np.asarray(jax.grad(loss_yR)(y, Rs[1])), rtol=1e-12, atol=1e-14)
    # a tiny first pivot next to large off-diagonals: the factor stays finite when it fails
    Mt = jnp.asarray([[1e-300, 1e150, 1e150], [1e150, 1.0, 0.0], [1e150, 0.0, 1.0]])
    Lt, okt = eskf._chol_small(Mt)
    assert not bool(okt) and np.all(np.isfinite(np.asarray(Lt)))
