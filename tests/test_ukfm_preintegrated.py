"""The preintegrated UKF-M propagation (``filter.ukfm_propagation = "preintegrated"``,
``jaxslam.filters.nav_ukfm.PreintPending`` / ``flush_points``) against the per-step UKF-M
("steps") on the same simulated missions.

* interval = one IMU step: the same filter (state 1e-9, covariance 1e-6 relative; the only
  differences are the first-order bias correction of the sigma points, second order in their
  spread, and rounding amplified by the 1/alpha^2 weights); with Earth rotation the neglected
  ``|w_ie| dt`` couplings of the bias and noise Jacobians (see ``flush_points``) leave ~1e-5;
* interval 50 ms: states within 1 cm / 0.01 deg, covariance diagonals within a few percent,
  the same NEES and NIS;
* the centre of the flush equals the mean propagated step by step (1e-9), with Earth rotation;
* the gradient of the log-likelihood w.r.t. a noise density matches finite differences;
* an unknown ``ukfm_propagation`` is a ConfigError.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxslam  # noqa: F401
from _mc import errors, nees, noisy_log, truth_run
from jaxslam import pipeline
from jaxslam.config import Config, ConfigError, FilterConfig, InitialConfig, config_from_dict
from jaxslam.config import resolved_ukfm_propagation
from jaxslam.filters import nav, nav_ukfm
from jaxslam.filters.eskf import FilterState
from jaxslam.kernels import _ins as _kins
from jaxslam.lie import so3
from jaxslam.models import ins

SKIP = 100  # output epochs (10 s) of alignment transient left out of the NEES


@pytest.fixture(scope="module")
def mission():
    sc, res = truth_run(duration_s=20.0, static_s=5.0, seed=1)
    return noisy_log(sc, res, 5)


def _cfg(prop="steps", interval=0.05, earth=False, **kw):
    init = dataclasses.replace(InitialConfig(), sigma_accel_bias=0.01, sigma_gyro_bias=2e-4)
    f = dataclasses.replace(
        FilterConfig(), ukfm_propagation=prop, covariance_interval_s=interval, earth_rotation=earth, **kw
    )
    return Config(initial=init, filter=f)


def _run(log, cfg):
    return pipeline.run_filter(log, cfg, "ukfm", progress=False)


def _att_err_deg(a, b):
    Ra = jax.vmap(so3.from_quat)(jnp.asarray(a.q_ned_frd))
    Rb = jax.vmap(so3.from_quat)(jnp.asarray(b.q_ned_frd))
    d = jax.vmap(lambda x, y: so3.log(x @ y.T))(Ra, Rb)
    return np.rad2deg(np.linalg.norm(np.asarray(d), axis=1))


def _diag_rel(a, b):
    da = np.diagonal(a.P, axis1=1, axis2=2)
    db = np.diagonal(b.P, axis1=1, axis2=2)
    return np.abs(db - da) / da


@pytest.fixture(scope="module")
def steps_runs(mission):
    return {earth: _run(mission, _cfg("steps", earth=earth)) for earth in (False, True)}


@pytest.mark.parametrize("earth", [False, True])
def test_one_step_interval_equals_steps(mission, steps_runs, earth):
    a = steps_runs[earth]
    dt = 1.0 / 200.0
    b = _run(mission, _cfg("preintegrated", interval=0.5 * dt, earth=earth))  # a flush every step
    assert np.array_equal(a.stamp_ns, b.stamp_ns)
    tol_x, tol_P = (1e-9, 1e-6) if not earth else (1e-8, 3e-5)
    dp = np.max(np.abs(a.p_ned - b.p_ned))
    dv = np.max(np.abs(a.v_ned - b.v_ned))
    dth = np.max(np.deg2rad(_att_err_deg(a, b)))
    dba = np.max(np.abs(a.accel_bias - b.accel_bias))
    dbg = np.max(np.abs(a.gyro_bias - b.gyro_bias))
    rel_P = _diag_rel(a, b).max()
    rel_Pfull = np.max(np.abs(a.P - b.P) / np.sqrt(
        np.diagonal(a.P, axis1=1, axis2=2)[:, :, None] * np.diagonal(a.P, axis1=1, axis2=2)[:, None, :]))
    print(f"earth={earth}: |dp| {dp:.1e} m, |dv| {dv:.1e} m/s, |dth| {dth:.1e} rad, |dba| {dba:.1e}, "
          f"|dbg| {dbg:.1e}, P diag rel {rel_P:.1e}, P entries / sqrt(Pii Pjj) {rel_Pfull:.1e}, "
          f"loglik {a.loglik:.9f} vs {b.loglik:.9f}")
    assert dp < tol_x and dv < tol_x and dth < tol_x and dba < tol_x and dbg < tol_x
    assert rel_P < tol_P and rel_Pfull < tol_P
    assert abs(a.loglik - b.loglik) < 1e-6 * abs(a.loglik) * (1 if not earth else 10)


def test_50ms_interval_close_to_steps_and_consistent(mission, steps_runs):
    a = steps_runs[False]
    b = _run(mission, _cfg("preintegrated", interval=0.05))
    dp = np.max(np.linalg.norm(a.p_ned - b.p_ned, axis=1))
    dth = np.max(_att_err_deg(a, b))
    rel = _diag_rel(a, b)
    e_a, e_b = errors(a, mission.truth), errors(b, mission.truth)
    nees_a, nees_b = nees(e_a, a.P)[SKIP:].mean(), nees(e_b, b.P)[SKIP:].mean()
    nis_a = np.mean(np.concatenate([s.nis for s in a.sensors.values()]))
    nis_b = np.mean(np.concatenate([s.nis for s in b.sensors.values()]))
    print(f"50 ms: max |dp| {dp:.2e} m, max att {dth:.2e} deg, P diag rel max {rel.max():.2e} "
          f"median {np.median(rel):.1e}; mean NEES {nees_a:.3f} (steps) {nees_b:.3f} (preint); "
          f"mean NIS {nis_a:.4f} {nis_b:.4f}; loglik {a.loglik:.4f} {b.loglik:.4f}")
    assert dp < 0.01 and dth < 0.01
    assert rel.max() < 0.03
    assert abs(nees_b - nees_a) < 0.02 * nees_a
    assert abs(nis_b - nis_a) < 0.01 * nis_a
    # single-run NEES (15 dof) and NIS (3 dof) of a consistent filter
    assert 7.5 < nees_b < 30.0
    assert 2.0 < nis_b < 4.0
    assert abs(a.loglik - b.loglik) < 1e-3 * abs(a.loglik)


def test_flush_centre_equals_stepwise_mean():
    """Mean propagated step by step vs the centre sigma point of a flush over 40 steps (0.2 s)
    with biases that decay (tau finite) and Earth rotation on."""
    rng = np.random.default_rng(3)
    N, dt = 40, 0.005
    gyro = rng.normal(0.0, 0.3, (N, 3))
    accel = rng.normal(0.0, 0.5, (N, 3)) + np.array([0.0, 0.0, -9.81])
    noise = ins.ImuNoise(*(jnp.asarray(v) for v in (1e-3, 1e-4, 1e-5, 1e-6, 1.0 / 300.0, 1.0 / 600.0)))
    params = ins.InsParams(
        noise=noise, gravity_ned=jnp.array([0.0, 0.0, 9.81]), earth_rate_ned=jnp.array([5e-5, 0.0, -5e-5])
    )
    x0 = ins.NavState(R=so3.exp(jnp.array([0.1, -0.2, 1.0])), v=jnp.array([3.0, -1.0, 0.2]),
                      p=jnp.array([100.0, -50.0, 2.0]), ba=jnp.array([0.02, -0.01, 0.03]),
                      bg=jnp.array([1e-3, -2e-3, 5e-4]))
    P0 = jnp.diag(jnp.array([1.0] * 3 + [0.1] * 3 + [1e-4] * 3 + [1e-4] * 3 + [1e-8] * 3))
    core = nav_ukfm.make_core(propagation="preintegrated", interval_s=1e9)
    w_state = nav_ukfm.ukfm.SigmaWeights.from_alpha(ins.ERROR_DIM, 1e-3)

    @jax.jit
    def run(fs):
        def body(fs, u):
            return core.predict(fs, u[0], u[1], dt, params), None
        fs, _ = jax.lax.scan(body, fs, (jnp.asarray(gyro), jnp.asarray(accel)))
        return fs, nav_ukfm.flush_points(fs.pending, fs.P, params, w_state)

    fs, (x_c, P) = run(core.init(FilterState(x=x0, P=P0)))
    d = np.asarray(ins.local(fs.x, x_c))
    print(f"centre - stepwise mean: {np.abs(d).max():.1e}")
    assert np.abs(d).max() < 1e-9
    assert np.all(np.isfinite(np.asarray(P))) and np.all(np.linalg.eigvalsh(np.asarray(P)) > 0)


def test_loglik_gradient_matches_finite_differences(mission):
    cfg = _cfg("preintegrated", interval=0.05, gating_probability=1.0, ukf_alpha=(0.1, 0.1, 0.1))
    prep = pipeline.prepare(mission, cfg)
    base = pipeline.nav_params(cfg, prep)
    arrays = {k: jnp.asarray(v)[:60] for k, v in prep.timeline.arrays().items()}  # first 6 s
    core = pipeline.make_core("ukfm", cfg)
    fs0 = pipeline.initial_filter_state(prep, jnp.zeros(3), jnp.zeros(3), deferred=True)

    def ll(log_sa):
        noise = dataclasses.replace(base.ins.noise, accel_nd=jnp.exp(log_sa))
        p = dataclasses.replace(base, ins=dataclasses.replace(base.ins, noise=noise))
        return nav.run(core, p, fs0, arrays, checkpoint=True).loglik

    vg = jax.jit(jax.value_and_grad(ll))  # one compilation serves the gradient and the FD values
    x = jnp.log(base.ins.noise.accel_nd)
    g = float(vg(x)[1])
    f = lambda t: float(vg(t)[0])  # noqa: E731
    h = 1e-2
    d1 = (f(x + h) - f(x - h)) / (2 * h)
    d2 = (f(x + h / 2) - f(x - h / 2)) / h
    fd = (4 * d2 - d1) / 3
    print(f"d loglik / d log accel_nd: AD {g:.9e} FD {fd:.9e}")
    assert np.isfinite(g) and abs(g) > 1e-3
    assert abs(g - fd) < 1e-6 * abs(fd)


def test_config_validation():
    with pytest.raises(ConfigError, match="ukfm_propagation"):
        config_from_dict({"filter": {"ukfm_propagation": "sometimes"}})
    cfg = config_from_dict({"filter": {"ukfm_propagation": "preintegrated"}})
    assert cfg.filter.ukfm_propagation == "preintegrated"
    assert FilterConfig().ukfm_propagation == "auto"
    with pytest.raises(ConfigError, match="ukf_mean"):
        pipeline.make_core("ukfm", _cfg("preintegrated", ukf_mean="iterative"))
    # "auto" (the default): preintegrated when the covariance is deferred and the mean is the
    # propagated centre, else per step (interval 0, or the iterative mean, which the
    # preintegrated propagation does not support: no ConfigError for it under "auto")
    for kw, prop in [({}, "preintegrated"), ({"interval": 0.0}, "steps"), ({"ukf_mean": "iterative"}, "steps")]:
        c = _cfg("auto", **kw)
        assert resolved_ukfm_propagation(c.filter) == prop
        core = pipeline.make_core("ukfm", c)
        assert (core.flush is not nav._identity) == (prop == "preintegrated"), kw
        assert (core.epochs is not None) == (prop == "preintegrated"), kw
    assert pipeline.make_core("ukfm", _cfg("steps")).flush is nav._identity
    # explicit preintegrated with interval 0 (a flush every sample): the per-sample scan, not
    # the epoch engine (whose layout needs an interval)
    c0 = _cfg("preintegrated", interval=0.0)
    assert not pipeline.uses_epoch_engine(c0, pipeline.make_core("ukfm", c0))
    c1 = _cfg("preintegrated")
    assert pipeline.uses_epoch_engine(c1, pipeline.make_core("ukfm", c1))


def _increments(f, om, dt):
    """(J_l(phi) f dt, Gamma_2(phi) f dt^2): the INS kernel's step from the identity state."""
    z3 = jnp.zeros(3)
    _, u, q, _, _ = _kins.ins_step(jnp.eye(3), z3, z3, z3, z3, om, f, dt, z3, z3, 0.0, 0.0)
    return u, q


def test_step_jacobians_match_autodiff():
    """The closed-form increment Jacobians against forward-mode AD of the INS kernel's step."""
    rng = np.random.default_rng(0)
    for scale in (1e-3, 0.3, 2.0):  # |om| rad/s; dt 5 ms -> |phi| up to 0.01
        f, om, dt = jnp.asarray(rng.normal(0, 5, 3)), jnp.asarray(rng.normal(0, scale, 3)), 0.005
        u, q, E, Uf, Uw, Qf, Qw = nav_ukfm.step_jacobians(f, om, dt)
        inc = lambda a, b: _increments(a, b, dt)  # noqa: E731
        (Uf_ad, Uw_ad), (Qf_ad, Qw_ad) = jax.jacfwd(inc, argnums=(0, 1))(f, om)
        u_ad, q_ad = inc(f, om)
        for got, want in ((u, u_ad), (q, q_ad), (Uf, Uf_ad), (Uw, Uw_ad), (Qf, Qf_ad), (Qw, Qw_ad)):
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(want))))
        np.testing.assert_allclose(E, so3.exp(om * dt), atol=1e-15)
