"""Mission smoothing (issue 3, item 6): IMU preintegration + GNSS lever-arm factors solved by
sparse LM, initialised from the filter; keyframe marginals by the chain recursion."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

import jaxslam  # noqa: F401
from _mc import errors, nees, noisy_log, truth_run
from jaxslam import pipeline
from jaxslam.config import Config, InitialConfig
from jaxslam.smoother import mission
from jaxslam.smoother.marginals import Marginals


@pytest.fixture(scope="module")
def setup():
    sc, res = truth_run(duration_s=40.0, static_s=10.0, seed=4)
    cfg = Config(initial=dataclasses.replace(InitialConfig(), sigma_accel_bias=0.01, sigma_gyro_bias=2e-4))
    return sc, res, cfg


def test_smoother_beats_filter_and_is_consistent(setup):
    sc, res, cfg = setup
    ratios, ne = [], []
    for r in range(6):
        log = noisy_log(sc, res, 300 + r)
        filt = pipeline.run_filter(log, cfg, "eskf", progress=False)
        sm = mission.smooth_log(log, cfg, filt)
        assert sm.result == "converged" and sm.cost < sm.initial_cost
        ef = errors(filt, log.truth)
        es = errors(sm.solution, log.truth)
        # compare at the keyframes (filter interpolated there would favour neither)
        rmse = lambda e: np.sqrt(np.mean(np.sum(e[:, 0:3] ** 2, axis=1)))  # noqa: E731
        ratios.append(rmse(es) / rmse(ef))
        ne.append(nees(es, sm.solution.P).mean())
        # attitude too
        assert np.sqrt(np.mean(es[:, 6:9] ** 2)) < np.sqrt(np.mean(ef[:, 6:9] ** 2))
    print("smoother/filter position RMSE ratios", np.round(ratios, 3), "mean NEES", np.round(ne, 2))
    assert max(ratios) < 0.8
    # 15-dof NEES averaged over keyframes and runs: consistent to within the model mismatch of
    # the simulator's wave motion (filter: 15.0 on the same data)
    assert 11.0 < np.mean(ne) < 20.0


def test_chain_marginals_equal_sparse_solve_marginals(setup):
    sc, res, cfg = setup
    log = noisy_log(sc, res, 310)
    filt = pipeline.run_filter(log, cfg, "eskf", progress=False)
    prep = pipeline.prepare(log, cfg)
    fs0 = pipeline.initial_filter_state(prep, jnp.zeros(3), jnp.zeros(3))
    sm = mission.smooth_mission(cfg, prep, filt, fs0)
    g, v = sm.graph, sm.values
    chain = mission.chain_marginals(g, v)
    m = Marginals(g, v)
    n = sm.n_keyframes  # the graph is padded to a keyframe bucket with decoupled unit-prior keyframes
    assert chain.shape[0] == mission.keyframe_bucket(n) >= n
    np.testing.assert_allclose(chain[n:], np.broadcast_to(np.eye(15), chain[n:].shape), atol=1e-12)
    assert sm.solution.stamp_ns.shape[0] == n
    for k in (0, 1, n // 2, n - 1):
        ref = m.joint_covariance([(mission.POSE3, k), (mission.VEL, k), (mission.BIAS, k)])
        scale = np.sqrt(np.outer(np.diag(ref), np.diag(ref)))  # correlation-scaled tolerance
        assert np.all(np.abs(chain[k] - ref) <= 1e-6 * scale)


def test_batch_graph_is_padded_to_a_bucket_without_changing_the_optimum(setup):
    """`smooth_mission` pads the graph to `keyframe_bucket` keyframes (decoupled, unit priors,
    zero-weight IMU / bias / GNSS factors): the optimum, cost, iterations and marginals equal the
    unpadded graph's, and a mission of another length in the same bucket compiles nothing."""
    import jax

    sc, res, cfg = setup
    log = noisy_log(sc, res, 330)
    short = log.head(39.6)  # 40 s: 196 keyframes, 39.6 s: 194; both padded to 224 (193..224)
    runs = []
    for lg in (log, short):
        filt = pipeline.run_filter(lg, cfg, "eskf", progress=False)
        prep = pipeline.prepare(lg, cfg)
        runs.append((filt, prep, pipeline.initial_filter_state(prep, jnp.zeros(3), jnp.zeros(3))))
    sm = mission.smooth_mission(cfg, runs[0][1], runs[0][0], runs[0][2])
    n = sm.n_keyframes
    assert mission.keyframe_bucket(n) > n and sm.graph.counts[mission.POSE3.name] == mission.keyframe_bucket(n)
    # the unpadded graph of the same problem
    prob = mission.mission_problem(cfg, runs[0][1], runs[0][0], runs[0][2])
    g0, v0 = mission._window_graph(prob, 0, prob.n_key, prob.prior)
    ref = mission.solve(g0, v0, mission.LevenbergMarquardt(max_iterations=30))
    assert sm.iterations == ref.iterations
    assert sm.cost == pytest.approx(float(ref.cost), rel=1e-9)
    assert sm.initial_cost == pytest.approx(float(ref.initial_cost), rel=1e-12)
    for vt in (mission.POSE3, mission.VEL, mission.BIAS):
        np.testing.assert_allclose(np.asarray(sm.values[vt])[:n], np.asarray(ref.values[vt]), rtol=0, atol=1e-9)
    chain_ref = mission.chain_marginals(g0, ref.values)
    chain = mission.chain_marginals(sm.graph, sm.values)
    d = np.einsum("kii->ki", chain_ref)
    scale = np.sqrt(d[:, :, None] * d[:, None, :])  # correlation-scaled, as against `Marginals`
    assert np.all(np.abs(chain[:n] - chain_ref) <= 1e-6 * scale)
    # the other length: same bucket, no compilation at all
    events = []

    def listener(event, duration, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            events.append(duration)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        sm2 = mission.smooth_mission(cfg, runs[1][1], runs[1][0], runs[1][2])
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert sm2.n_keyframes < n and mission.keyframe_bucket(sm2.n_keyframes) == mission.keyframe_bucket(n)
    assert len(events) == 0, f"{len(events)} compilations for a mission of another length in the same bucket"
    assert sm2.solution.stamp_ns.shape[0] == sm2.n_keyframes == sm2.solution.P.shape[0]
