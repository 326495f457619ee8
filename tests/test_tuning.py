"""Tuning layer (issue 4): objective gradients against finite differences, recovery of GNSS sigmas
started 3-10x off with the NIS inside its 95 % band after tuning, optimiser drivers by name, the
Cholesky-log parameterisation of full covariances."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxslam  # noqa: F401
from _mc import noisy_log
from jaxslam.config import Config
from jaxslam.sim.mission import SimScenario, noise_free, simulate
from jaxslam.sim.sensors import ImuSpec
from jaxslam.sim.vessel import SurveyGeometry
from jaxslam.tuning import objectives as ob
from jaxslam.tuning import optimize
from jaxslam.tuning.params import TunableSet

SIGMA_KEYS = (
    "gnss.primary.sigma_horizontal",
    "gnss.primary.sigma_vertical",
    "gnss.secondary.sigma_horizontal",
    "gnss.secondary.sigma_vertical",
)


@pytest.fixture(scope="module")
def truth():
    # short legs: a turn every ~20 s; the simulated sensors match Config() defaults
    sc = SimScenario(
        duration_s=40.0,
        static_s=4.0,
        survey=SurveyGeometry(leg_length_m=30.0, line_spacing_m=15.0),
        imu=ImuSpec(rate_hz=100.0),
    )
    return sc, simulate(noise_free(sc), seed=0)


def _off(cfg, ph, pv, sh, sv):
    g = cfg.gnss
    return dataclasses.replace(
        cfg,
        gnss=dataclasses.replace(
            g,
            primary=dataclasses.replace(g.primary, sigma_horizontal=ph, sigma_vertical=pv),
            secondary=dataclasses.replace(g.secondary, sigma_horizontal=sh, sigma_vertical=sv),
        ),
    )


def _fd(f, u, i, h):
    e = np.zeros_like(u)
    e[i] = 1.0

    def c(s):
        return (float(f(jnp.asarray(u + s * e))) - float(f(jnp.asarray(u - s * e)))) / (2 * s)

    return (4 * c(h / 2) - c(h)) / 3  # Richardson: O(h^4)


# one block of every bijector: log (scales), identity (lever arm, bias), sigmoid (time offset)
GRAD_KEYS = (
    "imu.accelerometer_noise_density",
    "gnss.primary.sigma_horizontal",
    "gnss.secondary.sigma_vertical",
    "gnss.primary.lever_arm_frd",
    "gnss.time_offset_s",
    "imu.initial_gyro_bias",
)


@pytest.mark.parametrize("kind", ["nll", "nis"])
def test_objective_gradients_match_finite_differences(truth, kind):
    sc, res = truth
    cfg = Config()
    logs = [noisy_log(sc, res, 11), noisy_log(sc, res, 12)]  # sum over two missions
    ts = TunableSet.from_keys(GRAD_KEYS)
    pb = ob.make_problem(logs, cfg, ts, "eskf", kind)
    u = ts.initial(cfg) + np.r_[0.3, -0.4, 0.5, 0.02, -0.03, 0.01, 0.1, 1e-4, -1e-4, 5e-5]
    f = lambda x: ob.objective_jit(x, pb)  # noqa: E731
    v, g = ob.value_and_grad(jnp.asarray(u), pb)
    g = np.asarray(g)
    assert np.isclose(float(v), float(f(jnp.asarray(u))), rtol=1e-12)
    steps = np.array([1e-2] * 3 + [1e-3] * 3 + [1e-2] + [1e-4] * 3)
    scale = np.max(np.abs(g) * steps)
    for i in range(u.size):
        fd = _fd(f, u, i, steps[i])
        # relative error, floored at 1e-4 of the largest step-scaled gradient for components
        # the data barely inform (their finite difference is rounding-limited)
        rel = abs(g[i] - fd) / max(abs(fd), 1e-4 * scale / steps[i])
        assert rel < 1e-6, (kind, ts.labels()[i], g[i], fd, rel)


@pytest.mark.parametrize("kind", ["nll", "nis"])
def test_epoch_engine_objective_equals_the_per_sample_scan(truth, kind):
    """The objectives run the ESKF by the epoch engine (``filter.eskf_engine: epochs``, as
    ``jaxslam reprocess`` does) or by the per-IMU-sample scan (``slots``): same value and same
    gradients (forward mode, and reverse mode through the checkpointed epochs) for a parameter
    of every kind, time offset and lever arm included (they enter through the epoch's update
    slot)."""
    sc, res = truth
    logs = [noisy_log(sc, res, 21)]
    ts = TunableSet.from_keys(GRAD_KEYS)
    out = {}
    for engine in ("epochs", "slots"):
        cfg = Config()
        cfg = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, eskf_engine=engine))
        pb = ob.make_problem(logs, cfg, ts, "eskf", kind)
        assert (pb.missions[0].layout is not None) == (engine == "epochs")
        u = jnp.asarray(ts.initial(cfg) + np.r_[0.3, -0.4, 0.5, 0.02, -0.03, 0.01, 0.1, 1e-4, -1e-4, 5e-5])
        v, g = ob.value_and_grad(u, pb)
        gr = None
        if engine == "epochs" and kind == "nll":  # reverse mode through the checkpointed epochs
            gr = np.asarray(eqx.filter_jit(jax.grad(ob.objective))(u, pb))
        out[engine] = (float(v), np.asarray(g), gr)
    (va, ga, ra), (vb, gb, _) = out["epochs"], out["slots"]
    assert abs(va - vb) <= 1e-9 * abs(vb), (va, vb)
    scale = np.max(np.abs(gb))
    np.testing.assert_allclose(ga, gb, rtol=1e-7, atol=1e-9 * scale)
    if ra is not None:
        np.testing.assert_allclose(ra, ga, rtol=1e-9, atol=1e-11 * scale)  # reverse = forward mode


def test_tune_recovers_gnss_sigmas_and_nis_in_band(truth):
    """Fisher scoring (the default of ``fit`` for the NLL) from 3-10x off recovers the four
    sigmas within 10 % with the NIS in band; optimistix BFGS on the same problem (its gradient by
    the forward-mode custom VJP) reaches the same optimum. On these log-sigmas the two need
    about as many evaluations (measured 24 and 25: far above the optimum a scoring step in
    ``log sigma`` is at most 1/2); on lever arms and latency scoring needs 6 where BFGS needs
    114 (tests/test_calibration.py)."""
    sc, res = truth
    log = noisy_log(sc, res, 3)
    truth_vals = np.array([0.015, 0.03, 0.015, 0.03])
    start = _off(Config(), 0.15, 0.005, 0.0045, 0.3)  # 10x, 1/6, 1/3.3, 10x
    r = optimize.fit([log], start, SIGMA_KEYS, maxiter=100)
    assert r.opt.method == "scoring" and r.opt.converged, r.opt.message
    print("scoring iterations", r.opt.n_iter, "evaluations", r.opt.n_eval)
    assert r.opt.n_iter < 40 and r.opt.history[-1] == min(r.opt.history)  # never ends uphill
    rel = np.abs(r.fitted / truth_vals - 1)
    assert np.all(rel < 0.10), (r.fitted, rel)
    for name, d in r.nis_after.items():
        assert d["in_band"], (name, d)
    assert not all(d["in_band"] for d in r.nis_before.values())
    assert r.objective_after < r.objective_before
    # BFGS from the same start: the same optimum (NLL scaled by the measurement count)
    ts = TunableSet.from_keys(SIGMA_KEYS)
    pb = ob.scaled(ob.make_problem([log], start, ts, "eskf"))
    b = optimize.minimize(ob.objective_fwdgrad, ts.initial(start), pb, "bfgs", maxiter=100, tol=1e-8)
    assert b.converged, b.message
    np.testing.assert_allclose(np.exp(b.x), r.fitted, rtol=2e-3)
    assert b.fun == pytest.approx(r.objective_after * pb.scale, rel=1e-7)
    print("bfgs evaluations", b.n_eval)
    # a derivative pass at r.u finds it within 0.05 standard errors of the optimum (decrement
    # < 0.05^2 / 2 nats): by tol, or by a final Newton step checked by a forward pass (on this
    # 40-s mission the check sees the decrease miss the decrement by > 10 %, the Fisher
    # information being ~10 % off the Hessian, and scoring goes on to tol; 23 iterations)
    print("scoring message", r.opt.message)
    _, g, F = ob.value_grad_fisher(jnp.asarray(r.u), ob.make_problem([log], start, ts, "eskf"))
    g, F = np.asarray(g), np.asarray(F)
    remaining = 0.5 * g @ np.linalg.solve(F, g)
    print("Newton decrement at the result", remaining)
    assert remaining < 0.5 * 0.05**2  # nats
    # fit's 1-sigma uses the scoring's last Fisher information (before a final step, if taken):
    # a new pass at r.u gives the same to well below the sigma's own uncertainty
    from jaxslam.tuning import uncertainty

    np.testing.assert_allclose(r.sigma, uncertainty.laplace(pb, r.u).sigma, rtol=1e-3)
    np.testing.assert_array_equal(r.uncertainty.hessian, 0.5 * (r.opt.fisher + r.opt.fisher.T))  # reused
    # warm start (what fit does, with stages of 120 s and 600 s, on missions over 4 min): scoring on
    # the first 10 s, then 15 s, then on the whole 40 s from there: the whole mission's optimum,
    # with fewer whole-mission evaluations
    w = optimize.fit([log], start, SIGMA_KEYS, maxiter=100, warm_start_s=(15.0, 10.0, 30.0))  # 30: over half
    assert w.opt.converged and [st["stage"] for st in w.opt.stages] == [
        "first 10 s of each mission", "first 15 s of each mission"], (w.opt.message, w.opt.stages)
    assert all(st["converged"] for st in w.opt.stages) and w.opt.stages[0]["evaluations"] >= 3
    print("warm start: stage evaluations", [st["evaluations"] for st in w.opt.stages],
          "whole-mission evaluations", w.opt.n_eval)
    assert w.opt.n_eval < r.opt.n_eval
    np.testing.assert_allclose(w.fitted, r.fitted, rtol=1e-3)  # both within 1e-3 sigma-ish of the optimum
    assert w.objective_after == pytest.approx(r.objective_after, abs=1e-4)  # nats
    np.testing.assert_allclose(w.sigma, r.sigma, rtol=1e-2)


def test_warm_start_worse_on_the_whole_mission_is_not_used(truth, monkeypatch):
    """A stage whose optimum is worse on the whole missions than the configuration (here forced:
    the stage's scoring returns every sigma e^3 times too small) is not used as the start."""
    sc, res = truth
    log = noisy_log(sc, res, 3)
    start = _off(Config(), 0.15, 0.005, 0.0045, 0.3)
    real = optimize.minimize_scoring
    calls = []

    outs = []

    def fake(problem, x0s, **kw):
        calls.append(len(problem.missions))
        out = real(problem, x0s, **kw)
        outs.append((kw.get("start_limit"), out.message, out.n_eval))
        if len(calls) == 1:  # the 10 s stage
            out.x = np.asarray(x0s[0]) - 3.0
        return out

    monkeypatch.setattr(optimize, "minimize_scoring", fake)
    w = optimize.fit([log], start, SIGMA_KEYS, maxiter=100, warm_start_s=10.0, uncertainty=False)
    # the stage, the whole mission from the stage's optimum (given up after its first evaluation,
    # which is above the configuration's objective), the whole mission from the configuration
    assert len(calls) == 3 and w.opt.converged
    assert outs[1] == (w.objective_before, optimize.START_REJECTED, 1) and outs[2][0] is None, outs
    st = w.opt.stages[0]
    assert st["used"] is False and st["objective_whole_missions"] > w.objective_before
    assert np.all(np.abs(w.fitted / np.array([0.015, 0.03, 0.015, 0.03]) - 1) < 0.10), w.fitted


class _QuadraticNLL:
    """A stand-in for ``objectives.value_grad_fisher``: ``f(u) = c0 + (u - m)^T A (u - m) / 2``
    with its exact gradient and Hessian as the Fisher information (scoring = Newton)."""

    def __init__(self, A, m, c0=100.0):
        self.A, self.m, self.c0, self.calls = np.asarray(A), np.asarray(m), c0, 0

    def f(self, u):
        d = np.asarray(u) - self.m
        return self.c0 + 0.5 * d @ self.A @ d

    def __call__(self, u, problem):
        self.calls += 1
        return self.f(u), self.A @ (np.asarray(u) - self.m), self.A


@pytest.mark.parametrize("case", ["checked", "check_fails", "off", "nan_start"])
def test_scoring_final_step_and_start_limit_rules(monkeypatch, case):
    """Fisher scoring's rules on an exact quadratic: a start with a decrement below
    FINAL_STEP_NATS ends after one derivative pass and one forward check; a check that does not
    see the predicted decrease (here: the objective shifted up) goes on with damped steps and
    converges by tol; final_step=0 never checks; a NaN start is rejected by start_limit."""
    A = np.array([[4.0, 1.0], [1.0, 3.0]])
    q = _QuadraticNLL(A, np.array([0.3, -0.2]))
    monkeypatch.setattr(ob, "value_grad_fisher", q)
    checks = []

    def check(u):
        checks.append(np.asarray(u))
        return q.f(u) + (1.0 if case == "check_fails" else 0.0), {"at": np.asarray(u)}

    u0 = q.m + np.array([0.05, 0.05])  # Newton decrement d^T A d / 2 = 0.011 nats
    assert 0.5 * (u0 - q.m) @ A @ (u0 - q.m) < optimize.FINAL_STEP_NATS
    if case == "nan_start":
        q.c0 = np.nan
        out = optimize._scoring_one(None, u0, 50, 1e-10, check=check, start_limit=1e3)
        assert out[4] == optimize.START_REJECTED and q.calls == 1 and not checks
        return
    fs = 0.0 if case == "off" else optimize.FINAL_STEP_NATS
    u, v, ok, it, msg, F, info = optimize._scoring_one(None, u0, 50, 1e-10, final_step=fs, check=check)
    assert ok, msg
    # the exact Newton step lands on the minimum; damped steps stop once the decrement < tol
    np.testing.assert_allclose(u, q.m, atol=1e-12 if case == "checked" else 2e-5)
    if case == "checked":
        assert "final Newton step" in msg and q.calls == 1 and len(checks) == 1
        assert info["at"] is checks[0] and v == pytest.approx(q.c0, abs=1e-12)
    elif case == "check_fails":  # one check, then derivative passes to convergence by tol
        assert len(checks) == 1 and q.calls >= 2 and info is None and "final" not in msg
    else:
        assert not checks and q.calls >= 2 and info is None


def _quadratic(u, args):
    """A badly scaled convex test function with its minimum at ``args``."""
    c = args
    return jnp.sum(jnp.array([1.0, 30.0, 0.3]) * (u - c) ** 2) + 0.1 * jnp.sum((u - c) ** 4)


@pytest.mark.parametrize("method", ["bfgs", "lbfgsb", "adam", "lbfgs", "newton", "nelder-mead"])
def test_drivers_converge_and_flag_non_convergence(method):
    c = jnp.array([0.5, -1.0, 2.0])
    # Adam's fixed learning rate resolves the optimum only to about the gradient tolerance
    kw = {"learning_rate": 0.05, "maxiter": 5000, "tol": 1e-4} if method == "adam" else {"tol": 1e-6}
    r = optimize.minimize_restarts(_quadratic, [np.zeros(3), np.full(3, 3.0)], c, method, **kw)
    assert r.converged, r.message
    np.testing.assert_allclose(r.x, np.asarray(c), atol=1e-3)
    assert len(r.restarts) == 2 and r.n_eval == len(r.history) > 0
    if method != "newton":  # two iterations are not enough: flagged, with a message
        bad = optimize.minimize(_quadratic, np.full(3, 3.0), c, method, tol=1e-12, maxiter=2)
        assert not bad.converged and bad.message


def _rosenbrock(u, args):
    return jnp.array([10.0 * (u[1] - u[0] ** 2), args - u[0]])


def test_levenberg_marquardt_least_squares_driver():
    r = optimize.minimize_least_squares(_rosenbrock, [np.array([-1.2, 1.0]), np.array([3.0, -2.0])], 1.0, tol=1e-12)
    assert r.converged and r.method == "lm", r.message
    np.testing.assert_allclose(r.x, [1.0, 1.0], atol=1e-8)
    assert r.fun < 1e-16 and len(r.restarts) == 2 and r.n_eval == len(r.history) > 0
    bad = optimize.minimize_least_squares(_rosenbrock, [np.array([-1.2, 1.0])], 1.0, tol=1e-14, maxiter=2)
    assert not bad.converged and "unconverged after 2 steps" in bad.message


def test_nis_tuning_by_levenberg_marquardt(truth):
    """The NIS objective in its least-squares form (residuals: log mean NIS - log d and the log
    mean normalised squared innovation per component), fitted by optimistix LM from sigmas
    3x off: the objective drops by more than 100x, every residual is below 0.2 (a mean
    normalised square within ~20 % of its expectation; north and east share one sigma, so not
    all can vanish) and the NIS is inside its band."""
    sc, res = truth
    log = noisy_log(sc, res, 5)
    start = _off(Config(), 0.045, 0.01, 0.005, 0.09)
    r = optimize.fit([log], start, SIGMA_KEYS, objective="nis", method="lm", maxiter=50, uncertainty=False)
    assert r.opt.method == "lm" and r.opt.converged, r.opt.message
    assert r.objective_after < 1e-2 * r.objective_before, (r.objective_before, r.objective_after)
    for name, d in r.nis_after.items():
        assert d["in_band"], (name, d)
    assert not all(d["in_band"] for d in r.nis_before.values())
    # the residual vector is the objective's least-squares form
    ts = TunableSet.from_keys(SIGMA_KEYS)
    pb = ob.make_problem([log], start, ts, "eskf", "nis")
    u = jnp.asarray(r.u)
    resid = np.asarray(ob.nis_residuals(u, pb))
    assert resid.shape == (8,) and np.max(np.abs(resid)) < 0.2, resid  # 2 streams x (1 + 3)
    assert float(np.sum(resid**2)) == pytest.approx(float(ob.objective_jit(u, pb)), rel=1e-12)
    with pytest.raises(ValueError, match="NIS objective"):
        optimize.fit([log], start, SIGMA_KEYS, objective="nll", method="lm")


def test_scoring_needs_a_tuning_problem():
    with pytest.raises(ValueError, match="minimize_scoring"):
        optimize.minimize(_quadratic, np.zeros(3), jnp.zeros(3), "scoring")
    with pytest.raises(ValueError, match="minimize_least_squares"):
        optimize.minimize(_quadratic, np.zeros(3), jnp.zeros(3), "lm")
    with pytest.raises(ValueError, match="unknown optimiser 'simplex'"):
        optimize.minimize(_quadratic, np.zeros(3), jnp.zeros(3), "simplex")


# ---- Cholesky-log parameterisation of full covariances (issue 4, item 1) -------------------
def _gauss_nll(u, args):
    """Gaussian NLL (up to a constant) of zero-mean samples ``(M, n)`` under ``Sigma(u)``."""
    ts, samples = args
    S = ts.physical(u)["cov"]
    L = jnp.linalg.cholesky(S)
    z = jax.scipy.linalg.solve_triangular(L, samples.T, lower=True)
    return 0.5 * jnp.sum(z**2) / samples.shape[0] + jnp.sum(jnp.log(jnp.diagonal(L)))


def test_cholesky_log_round_trip_gradient_and_fit():
    from jaxslam.tuning.params import ParamSpec, forward, inverse

    rng = np.random.default_rng(5)
    spec = ParamSpec("cov", (3, 3), "cholesky_log")
    assert spec.size == 6 and spec.u_shape == (6,)
    # u -> Sigma is SPD and inverts exactly; Sigma -> u -> Sigma too
    for _ in range(5):
        u = rng.normal(scale=2.0, size=6)
        S = np.asarray(forward(spec, jnp.asarray(u)))
        assert np.array_equal(S, S.T) and np.min(np.linalg.eigvalsh(S)) > 0
        np.testing.assert_allclose(inverse(spec, S), u, rtol=0, atol=1e-12)
    A = rng.normal(size=(3, 3))
    S0 = A @ A.T + 0.1 * np.eye(3)
    np.testing.assert_allclose(np.asarray(forward(spec, jnp.asarray(inverse(spec, S0)))), S0, rtol=1e-13)
    # the factor has a positive diagonal: the u of S0 is the numpy Cholesky factor's
    L = np.linalg.cholesky(S0)
    r, c = np.tril_indices(3)
    np.testing.assert_allclose(inverse(spec, S0), np.where(r == c, np.log(L[r, c]), L[r, c]), atol=1e-14)
    with pytest.raises(ValueError, match="positive definite"):
        inverse(spec, np.diag([1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="symmetric"):
        inverse(spec, S0 + np.triu(np.ones((3, 3)), 1))
    # Jacobian of u -> Sigma against central differences (jacfwd == jacrev)
    u = jnp.asarray(rng.normal(size=6))
    Jf = np.asarray(jax.jacfwd(lambda v: forward(spec, v))(u))
    Jr = np.asarray(jax.jacrev(lambda v: forward(spec, v))(u))
    np.testing.assert_allclose(Jf, Jr, rtol=1e-14, atol=1e-14)
    h = 1e-5
    for i in range(6):
        e = np.zeros(6)
        e[i] = h
        fd = (np.asarray(forward(spec, u + e)) - np.asarray(forward(spec, u - e))) / (2 * h)
        np.testing.assert_allclose(Jf[..., i], fd, rtol=1e-8, atol=1e-9)
    # no overflow / NaN gradient from a large off-diagonal entry (double where)
    big = jnp.array([0.0, 800.0, 0.0, 0.0, 0.0, 0.0])
    assert np.all(np.isfinite(np.asarray(jax.jacfwd(lambda v: forward(spec, v))(big))))
    # a TunableSet with a covariance block: labels, reported coordinates (entries of L), and a
    # fit that recovers the closed-form maximum-likelihood covariance (the sample covariance)
    ts = TunableSet.from_keys([], [spec])
    assert ts.labels() == ["cov[L0,0]", "cov[L1,0]", "cov[L1,1]", "cov[L2,0]", "cov[L2,1]", "cov[L2,2]"]
    samples = rng.multivariate_normal(np.zeros(3), S0, size=400)
    S_ml = samples.T @ samples / samples.shape[0]
    r_opt = optimize.minimize(_gauss_nll, np.zeros(6), (ts, jnp.asarray(samples)), "bfgs", tol=1e-10)
    assert r_opt.converged, r_opt.message
    S_fit = np.asarray(ts.physical(jnp.asarray(r_opt.x))["cov"])
    np.testing.assert_allclose(S_fit, S_ml, rtol=1e-5, atol=1e-6 * np.max(np.abs(S_ml)))
    np.testing.assert_allclose(
        np.asarray(ts.physical_flat(jnp.asarray(r_opt.x))), np.linalg.cholesky(S_ml)[r, c], rtol=1e-5, atol=1e-6
    )


# ---- Laplace 1-sigma against the Monte Carlo spread of fitted values ------------------------
MC_KEYS = ("gnss.primary.sigma_horizontal", "gnss.secondary.sigma_horizontal", "gnss.primary.lever_arm_frd")
MC_RUNS = 32


def test_hessian_sigma_matches_monte_carlo_spread():
    """32 simulated missions (one truth, independent sensor noise): fit the two horizontal GNSS
    sigmas and the primary lever arm by maximum likelihood on each, and compare the standard
    deviation of the fitted values over the missions with the Hessian (Laplace) 1-sigma of
    :func:`uncertainty.laplace` (Fisher information): within a factor 1.5 for every parameter
    (the sample std of 32 values is known to ~13 %); the exact Hessian at one optimum agrees
    with the Fisher information. The fits are Fisher-scoring steps started at the truth, a loop
    over the missions through one compiled forward-mode pass (value, gradient, Fisher)."""
    from jaxslam.tuning import uncertainty

    sc = SimScenario(
        duration_s=20.0, static_s=2.0,
        survey=SurveyGeometry(leg_length_m=15.0, line_spacing_m=10.0, speed_ramp_s=4.0),
        imu=ImuSpec(rate_hz=50.0),
    )
    res = simulate(noise_free(sc), seed=0)
    cfg = Config()
    ts = TunableSet.from_keys(MC_KEYS)
    logs = [noisy_log(sc, res, 200 + i) for i in range(MC_RUNS)]
    pb = ob.make_problem(logs, cfg, ts, "eskf")
    single = [dataclasses.replace(pb, missions=(m,)) for m in pb.missions]
    u0 = np.asarray(ts.initial(cfg))  # the truth: the simulated sensors are Config()'s

    def scoring_step(U):  # Fisher scoring on every mission: one compiled pass for g and F
        out = []
        for u, p in zip(U, single):
            _, g, F = ob.value_grad_fisher(jnp.asarray(u), p)
            out.append((np.asarray(g), np.asarray(F)))
        return out

    U = np.tile(u0, (MC_RUNS, 1))
    for _ in range(6):
        U = U - np.stack([np.linalg.solve(F, g) for g, F in scoring_step(U)])
    # converged: the Newton decrement g^T F^-1 g (the NLL left to gain) is negligible
    decrement = np.array([g @ np.linalg.solve(F, g) for g, F in scoring_step(U)])
    assert np.all(decrement < 1e-6), decrement  # i.e. within 1e-3 sigma of each optimum
    X = np.stack([np.asarray(ts.physical_flat(jnp.asarray(u))) for u in U])
    # the library's Laplace 1-sigma, at the optima of four of the missions
    sig = np.stack([uncertainty.laplace(single[k], U[k]).sigma for k in range(4)])
    # the exact Hessian (observed information) at one optimum: the same curvature to ~25 %
    sig_h = uncertainty.laplace(single[0], U[0], curvature="hessian").sigma
    np.testing.assert_allclose(sig_h, sig[0], rtol=0.25)
    assert np.all(np.abs(sig / sig.mean(axis=0) - 1) < 0.2), sig  # it barely varies
    spread = X.std(axis=0, ddof=1)
    ratio = spread / sig.mean(axis=0)
    print("MC std", spread, "Laplace 1-sigma", sig.mean(axis=0), "ratio", ratio)
    assert np.all((ratio > 1 / 1.5) & (ratio < 1.5)), (ts.labels(), ratio)
    # and the fits are unbiased: the mean over the missions within 3 standard errors of truth
    truth = np.asarray(ts.physical_flat(jnp.asarray(u0)))
    assert np.all(np.abs(X.mean(axis=0) - truth) < 3 * spread / np.sqrt(MC_RUNS)), (X.mean(axis=0), truth)
