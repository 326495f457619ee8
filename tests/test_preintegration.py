"""IMU preintegration against GTSAM 4.3.0 (``gtsam`` package) and ``preint_reference.npz``.

References (independent of our code):

* the ``gtsam`` wheel, integrating the same samples with ``integrateMeasurement``:
  ``PreintegratedImuMeasurementsTangent`` (= ``gtsam.PreintegratedImuMeasurements``, the default),
  ``PreintegratedImuMeasurementsManifold``, ``PreintegratedCombinedMeasurements`` (tangent) and
  ``PreintegratedCombinedMeasurementsManifold``; its ``predict`` for the bias correction (the
  wrapper exposes no ``biasCorrectedDelta`` / bias-Jacobian getters, so those are read off
  ``predict``, which is exactly linear in them, see `_gtsam_bias_jacobians`);
* ``shared/data/gtsam/preint_reference.npz`` (generated with gtsam 4.3.0, PROVENANCE.md), which also
  holds an independent numpy implementation of Forster's recursion and finite differences.

Tolerance: 1e-9 relative (``max |ours - ref| / max |ref|`` per array) unless stated.
"""

from __future__ import annotations

import gtsam
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxslam  # noqa: F401  (float64)
from conftest import require_file
from jaxslam.lie import so3
from jaxslam.smoother.preintegration import (
    ManifoldPreintegration,
    NavState,
    PreintegrationParams,
    TangentPreintegration,
    bias_corrected_delta,
    integrate_intervals,
    predict,
    predict_jacobians,
    residual_covariance,
)

RTOL = 1e-9
BACKENDS = {"tangent": TangentPreintegration, "manifold": ManifoldPreintegration}
GTSAM_CLASSES = {
    ("tangent", False): gtsam.PreintegratedImuMeasurementsTangent,
    ("manifold", False): gtsam.PreintegratedImuMeasurementsManifold,
    ("tangent", True): gtsam.PreintegratedCombinedMeasurements,
    ("manifold", True): gtsam.PreintegratedCombinedMeasurementsManifold,
}


def rel(a, b) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


# ----------------------------------------------------------------------------- scenarios

SIG_A = np.array([[2.0, 0.3, 0.1], [0.3, 1.0, 0.2], [0.1, 0.2, 3.0]]) * 1e-4  # full, not isotropic
SIG_G = np.diag([1.0, 2.0, 3.0]) * 1e-6
SIG_I = np.array([[1.0, 0.5, 0.0], [0.5, 2.0, 0.0], [0.0, 0.0, 1.0]]) * 1e-8
SIG_BA = np.diag([1.0, 2.0, 0.5]) * 1e-6
SIG_BG = np.diag([3.0, 1.0, 2.0]) * 1e-8
BODY_P_SENSOR = (gtsam.Rot3.RzRyRx(0.1, -0.2, 0.3).matrix(), np.array([0.2, -0.1, 0.05]))

SCENARIOS = {
    # name: (n samples, z-up gravity?, omega_coriolis, body_P_sensor, seed); a one-sample interval
    # is among the vmapped intervals of `test_vmap_intervals_with_mask`
    "up-300": (300, True, None, None, 1),
    "down-120-coriolis-sensor": (120, False, np.array([1e-2, -2e-2, 5e-2]), BODY_P_SENSOR, 3),
}


def _sequence(n: int, up: bool, seed: int):
    rng = np.random.default_rng(seed)
    g = np.array([0.0, 0.0, 9.81 if up else -9.81])  # a static IMU measures -g_nav
    acc = g + rng.normal(size=(n, 3))
    gyro = 0.5 * rng.normal(size=(n, 3))
    dt = 0.005 * (1.0 + 0.2 * rng.uniform(size=n))
    bias = np.concatenate([0.1 * rng.normal(size=3), 0.02 * rng.normal(size=3)])
    return acc, gyro, dt, bias


def _gtsam_params(up, coriolis, sensor, combined):
    cls = gtsam.PreintegrationCombinedParams if combined else gtsam.PreintegrationParams
    p = cls.MakeSharedU(9.81) if up else cls.MakeSharedD(9.81)
    p.setAccelerometerCovariance(SIG_A)
    p.setGyroscopeCovariance(SIG_G)
    p.setIntegrationCovariance(SIG_I)
    if combined:
        p.setBiasAccCovariance(SIG_BA)
        p.setBiasOmegaCovariance(SIG_BG)
    if coriolis is not None:
        p.setOmegaCoriolis(coriolis)
    if sensor is not None:
        p.setBodyPSensor(gtsam.Pose3(gtsam.Rot3(sensor[0]), sensor[1]))
    return p


def _jax_params(up, coriolis, sensor):
    make = PreintegrationParams.make_shared_u if up else PreintegrationParams.make_shared_d
    return make(
        9.81,
        accelerometer_covariance=SIG_A,
        gyroscope_covariance=SIG_G,
        integration_covariance=SIG_I,
        bias_acc_covariance=SIG_BA,
        bias_omega_covariance=SIG_BG,
        omega_coriolis=coriolis,
        body_P_sensor=sensor,
    )


def _gtsam_integrate(backend, combined, params, bias, acc, gyro, dt):
    pim = GTSAM_CLASSES[(backend, combined)](params, gtsam.imuBias.ConstantBias(bias[:3], bias[3:]))
    for k in range(len(dt)):
        pim.integrateMeasurement(acc[k], gyro[k], dt[k])
    return pim


def _integrate(backend, combined, params, bias, acc, gyro, dt, algorithm, mask=None):
    cls = BACKENDS[backend]
    f = cls.integrate_combined if combined else cls.integrate
    return f(params, bias, acc, gyro, dt, mask, algorithm=algorithm)


def _state0():
    return gtsam.NavState(gtsam.Rot3.Ypr(0.3, -0.2, 0.5), np.array([100.0, 200.0, -30.0]), np.array([4.0, -1.0, 0.2]))


def _jnav(x: gtsam.NavState) -> NavState:
    return NavState(jnp.asarray(x.attitude().matrix()), jnp.asarray(x.position()), jnp.asarray(x.velocity()))


def _gtsam_bias_jacobians(g, backend: str, bias, grav, h: float = 0.1) -> np.ndarray:
    """GTSAM's bias Jacobians (9, 6) read off ``predict`` from the identity state (no Coriolis).

    ``predict(identity, b) = (Exp(theta*), g T^2/2 + dP*, g T + dV*)`` with
    ``[theta*, dP*, dV*] = biasCorrectedDelta(b)``; the tangent form's correction is linear in
    ``b``, the manifold's is linear in ``(Log(dR^T Exp(theta*)), dP*, dV*)``, so one-sided
    differences with a finite step ``h`` are exact up to rounding (no truncation error)."""
    x0 = gtsam.NavState(gtsam.Rot3(), np.zeros(3), np.zeros(3))
    T = g.deltaTij()

    def delta(b):
        s = g.predict(x0, gtsam.imuBias.ConstantBias(b[:3], b[3:]))
        R = s.attitude().matrix()
        rot = gtsam.Rot3.Logmap(gtsam.Rot3(R)) if backend == "tangent" else gtsam.Rot3.Logmap(
            gtsam.Rot3(g.deltaRij().matrix().T @ R)
        )
        return np.concatenate([rot, s.position() - 0.5 * grav * T * T, s.velocity() - grav * T])

    base = delta(bias)
    return np.stack([(delta(bias + h * e) - base) / h for e in np.eye(6)], axis=1)


def _our_bias_jacobians(pim) -> np.ndarray:
    b = pim.preint
    if isinstance(b, TangentPreintegration):
        return np.concatenate([np.asarray(b.preintegrated_H_biasAcc), np.asarray(b.preintegrated_H_biasOmega)], 1)
    Z = np.zeros((3, 3))
    return np.block(
        [[Z, np.asarray(b.delRdelBiasOmega)],
         [np.asarray(b.delPdelBiasAcc), np.asarray(b.delPdelBiasOmega)],
         [np.asarray(b.delVdelBiasAcc), np.asarray(b.delVdelBiasOmega)]]
    )  # fmt: skip


# ----------------------------------------------------------------------------- vs the gtsam wheel


def test_wheel_default_is_tangent():
    """``gtsam.PreintegratedImuMeasurements`` in the 4.3.0 wheel is the tangent backend."""
    assert gtsam.PreintegratedImuMeasurements is gtsam.PreintegratedImuMeasurementsTangent
    assert gtsam.PreintegrationParams.MakeSharedU(9.81).getImuFactorErrorMode() == gtsam.ImuFactorErrorMode.Logmap


@pytest.mark.parametrize("algorithm", ["factored", "stepwise"])
@pytest.mark.parametrize("combined", [False, True], ids=["imu", "combined"])
@pytest.mark.parametrize("backend", ["tangent", "manifold"])
@pytest.mark.parametrize("scenario", list(SCENARIOS))
def test_equals_gtsam(scenario, backend, combined, algorithm):
    n, up, coriolis, sensor, seed = SCENARIOS[scenario]
    acc, gyro, dt, bias = _sequence(n, up, seed)
    g = _gtsam_integrate(backend, combined, _gtsam_params(up, coriolis, sensor, combined), bias, acc, gyro, dt)
    pim = _integrate(backend, combined, _jax_params(up, coriolis, sensor), bias, acc, gyro, dt, algorithm)

    assert rel(pim.delta_R, g.deltaRij().matrix()) < RTOL
    assert rel(pim.delta_p, g.deltaPij()) < RTOL
    assert rel(pim.delta_v, g.deltaVij()) < RTOL
    assert abs(float(pim.delta_t) - g.deltaTij()) < 1e-15
    assert pim.covariance.shape == ((15, 15) if combined else (9, 9))
    assert rel(pim.covariance, g.preintMeasCov()) < RTOL
    assert rel(residual_covariance(pim), g.residualCovariance()) < RTOL
    if backend == "tangent" and hasattr(g, "preintegrated"):
        assert rel(pim.preint.preintegrated, g.preintegrated()) < RTOL

    # predict() with the integration bias and with changed biases (first-order bias correction)
    x0 = _state0()
    rng = np.random.default_rng(seed + 100)
    for db in [np.zeros(6), *0.05 * rng.normal(size=(3, 6))]:
        b = bias + db
        xg = g.predict(x0, gtsam.imuBias.ConstantBias(b[:3], b[3:]))
        xj = predict(pim, _jnav(x0), b)
        assert rel(xj.R, xg.attitude().matrix()) < RTOL
        assert rel(xj.p, xg.position()) < RTOL
        assert rel(xj.v, xg.velocity()) < RTOL

    if coriolis is None and n > 1:
        # bias Jacobians (GTSAM names) and biasCorrectedDelta
        grav = np.asarray(pim.params.n_gravity)
        J_ref = _gtsam_bias_jacobians(g, backend, bias, grav)
        assert rel(_our_bias_jacobians(pim), J_ref) < RTOL
        b2 = bias + np.array([0.01, -0.02, 0.03, -0.003, 0.002, 0.001])
        d2 = np.asarray(bias_corrected_delta(pim, b2))
        xg = g.predict(gtsam.NavState(), gtsam.imuBias.ConstantBias(b2[:3], b2[3:]))
        T = g.deltaTij()
        assert rel(d2[3:6], xg.position() - 0.5 * grav * T * T) < RTOL
        assert rel(d2[6:9], xg.velocity() - grav * T) < RTOL
        assert rel(so3.exp(d2[:3]), xg.attitude().matrix()) < RTOL


@pytest.mark.parametrize("backend", ["tangent", "manifold"])
def test_factored_chunks_equal_gtsam(backend, chunk=7):
    """The factored algorithm cut into chunks (composed with the chunk transitions) equals GTSAM,
    with a sensor pose, Coriolis, variable dt, plain and combined, and a masked tail."""
    n, up, coriolis, sensor, seed = SCENARIOS["down-120-coriolis-sensor"]
    acc, gyro, dt, bias = _sequence(n, up, seed)
    mask = np.concatenate([np.ones(n, bool), np.zeros(9, bool)])
    pad = lambda x: np.concatenate([x, np.full((9,) + x.shape[1:], np.nan)])  # noqa: E731
    params = _jax_params(up, coriolis, sensor)
    cls = BACKENDS[backend]
    for combined in (False, True):
        g = _gtsam_integrate(backend, combined, _gtsam_params(up, coriolis, sensor, combined), bias, acc, gyro, dt)
        f = cls.integrate_combined if combined else cls.integrate
        pim = f(params, bias, pad(acc), pad(gyro), np.concatenate([dt, np.zeros(9)]), mask, chunk=chunk)
        assert rel(pim.delta_R, g.deltaRij().matrix()) < RTOL
        assert rel(pim.delta_p, g.deltaPij()) < RTOL
        assert rel(pim.delta_v, g.deltaVij()) < RTOL
        assert rel(pim.covariance, g.preintMeasCov()) < RTOL
        x0 = _state0()
        b = bias + 0.03
        xg = g.predict(x0, gtsam.imuBias.ConstantBias(b[:3], b[3:]))
        xj = predict(pim, _jnav(x0), b)
        assert max(rel(xj.R, xg.attitude().matrix()), rel(xj.p, xg.position()), rel(xj.v, xg.velocity())) < RTOL


# ----------------------------------------------------------------------------- vs preint_reference.npz


@pytest.fixture(scope="module")
def ref(shared_data):
    return np.load(require_file(shared_data / "gtsam" / "preint_reference.npz"))


def _ref_params(d):
    return PreintegrationParams(
        d["n_gravity"],
        accelerometer_covariance=d["accelerometer_covariance"],
        gyroscope_covariance=d["gyroscope_covariance"],
        integration_covariance=d["integration_covariance"],
        bias_acc_covariance=d["combined_bias_acc_rw_covariance"],
        bias_omega_covariance=d["combined_bias_gyro_rw_covariance"],
    )


@pytest.mark.parametrize("algorithm", ["factored", "stepwise"])
def test_reference_synthetic(ref, algorithm):
    d = ref
    assert str(d["gtsam_version"]) == "4.3.0"
    params = _ref_params(d)
    bias = d["bias_vector_gtsam_order"]
    args = (params, bias, d["acc"], d["gyro"], np.full(int(d["n_samples"]), float(d["dt"])))
    tan = TangentPreintegration.integrate(*args, algorithm=algorithm)
    man = ManifoldPreintegration.integrate(*args, algorithm=algorithm)
    com = TangentPreintegration.integrate_combined(*args, algorithm=algorithm)
    for pim, pre in [(tan, ""), (man, "manifold_"), (com, "combined_")]:
        assert rel(pim.delta_R, d[pre + "deltaRij"]) < RTOL
        assert rel(pim.delta_p, d[pre + "deltaPij"]) < RTOL
        assert rel(pim.delta_v, d[pre + "deltaVij"]) < RTOL
        assert rel(pim.covariance, d[pre + "preintMeasCov"]) < RTOL
    assert rel(tan.preint.preintegrated, d["preintegrated_theta_p_v"]) < RTOL
    assert rel(tan.bias_hat, d["biasHat"]) < 1e-15
    assert abs(float(com.delta_t) - float(d["combined_deltaTij"])) < 1e-12

    # Independent numpy implementation of Forster's recursion (PROVENANCE: numpy_forster_*):
    # manifold deltas and bias Jacobians; covariance in Forster's [phi, v, p] chart with p and v
    # rotated into frame i.
    b = man.preint
    assert rel(b.deltaRij, d["numpy_forster_dR"]) < RTOL
    assert rel(b.deltaPij, d["numpy_forster_dP"]) < RTOL
    assert rel(b.deltaVij, d["numpy_forster_dV"]) < RTOL
    for ours, key in [(b.delRdelBiasOmega, "dRdbg"), (b.delVdelBiasAcc, "dVdba"), (b.delVdelBiasOmega, "dVdbg"),
                      (b.delPdelBiasAcc, "dPdba"), (b.delPdelBiasOmega, "dPdbg")]:  # fmt: skip
        assert rel(ours, d["numpy_forster_" + key]) < RTOL, key

    # Finite differences of GTSAM's own integration (eps 1e-6: truncation/rounding ~1e-9
    # absolute, hence the looser tolerance).  Their rotation part is Log(dR(b0)^T dR(b)); for the
    # tangent form that is J_r(theta) d theta/d b.
    for pim, pre in [(man, "manifold_fd_"), (tan, "fd_")]:
        J = _our_bias_jacobians(pim)
        if pre == "fd_":
            J[0:3] = np.asarray(so3.jac_right(pim.preint.theta)) @ J[0:3]
        assert np.max(np.abs(J[0:3, :3] - d[pre + "delRdelBiasAcc"])) < 1e-7
        for rows, name in [(slice(0, 3), "delR"), (slice(3, 6), "delP"), (slice(6, 9), "delV")]:
            assert rel(J[rows, 3:], d[pre + name + "delBiasOmega"]) < 1e-6, name
            if name != "delR":
                assert rel(J[rows, :3], d[pre + name + "delBiasAcc"]) < 1e-6, name

    # predict, bias-corrected predict, and predict's Jacobians
    x0 = NavState(d["x0_R"], d["x0_p"], d["x0_v"])
    bias2 = np.concatenate([d["bias2_acc"], d["bias2_gyro"]])
    for pim, pre in [(tan, ""), (man, "manifold_")]:
        for bb, key in [(bias, pre + "predict_"), (bias2, pre + "bias2_predict_")]:
            x = predict(pim, x0, bb)
            assert rel(x.R, d[key + "R"]) < RTOL
            assert rel(x.p, d[key + "p"]) < RTOL
            assert rel(x.v, d[key + "v"]) < RTOL
    for bb, key in [(bias, "predict_"), (bias2, "bias2_predict_")]:
        H1, H2 = predict_jacobians(tan, x0, bb)
        assert rel(H1, d[key + "H1_state"]) < RTOL
        assert rel(H2, d[key + "H2_bias"]) < RTOL


def test_reference_trajectory_and_csv(ref):
    """Per-sample trajectories (``integrate_steps``) and the imuAndGPSdata.csv intervals."""
    d = ref
    params = _ref_params(d)
    bias = d["bias_vector_gtsam_order"]
    args = (params, bias, d["acc"], d["gyro"], np.full(int(d["n_samples"]), float(d["dt"])))
    for cls, pre in [(TangentPreintegration, ""), (ManifoldPreintegration, "manifold_")]:
        steps = cls.integrate_steps(*args)
        assert rel(jax.vmap(lambda p: p.delta_R)(steps.preint), d[pre + "traj_deltaRij"]) < RTOL
        assert rel(jax.vmap(lambda p: p.delta_p)(steps.preint), d[pre + "traj_deltaPij"]) < RTOL
        assert rel(jax.vmap(lambda p: p.delta_v)(steps.preint), d[pre + "traj_deltaVij"]) < RTOL
    assert rel(steps.covariance[-1], d["manifold_preintMeasCov"]) < RTOL
    steps_t = TangentPreintegration.integrate_steps(*args)
    assert rel(steps_t.covariance, d["traj_preintMeasCov"]) < RTOL

    # random sequence (plain and combined)
    rargs = (params, bias, d["rand_acc"], d["rand_gyro"], np.full(len(d["rand_acc"]), float(d["rand_dt"])))
    for pim, pre in [(TangentPreintegration.integrate(*rargs), "rand_"),
                     (TangentPreintegration.integrate_combined(*rargs), "rand_combined_")]:  # fmt: skip
        assert rel(pim.delta_R, d[pre + "deltaRij"]) < RTOL
        assert rel(pim.delta_p, d[pre + "deltaPij"]) < RTOL
        assert rel(pim.delta_v, d[pre + "deltaVij"]) < RTOL
        assert rel(pim.covariance, d[pre + "preintMeasCov"]) < RTOL

    # imuAndGPSdata.csv: NED, zero gravity, zero bias, ImuFactorsExample noise
    csv_params = PreintegrationParams(
        d["csv_n_gravity"],
        accelerometer_covariance=0.0003924**2 * np.eye(3),
        gyroscope_covariance=0.000205689024915**2 * np.eye(3),
        integration_covariance=1e-8 * np.eye(3),
    )
    for k in range(int(d["csv_n_blocks"])):
        imu = d[f"csv{k}_imu"]
        pim = TangentPreintegration.integrate(csv_params, np.zeros(6), imu[:, :3], imu[:, 3:], float(d["csv_dt"]))
        assert rel(pim.delta_R, d[f"csv{k}_deltaRij"]) < RTOL
        assert rel(pim.delta_p, d[f"csv{k}_deltaPij"]) < RTOL
        assert rel(pim.delta_v, d[f"csv{k}_deltaVij"]) < RTOL
        assert abs(float(pim.delta_t) - float(d[f"csv{k}_deltaTij"])) < 1e-12
        assert rel(pim.covariance, d[f"csv{k}_preintMeasCov"]) < RTOL


# ----------------------------------------------------------------------------- batching and masks


@pytest.mark.parametrize("backend", ["tangent", "manifold"])
def test_vmap_intervals_with_mask(backend):
    """K intervals of different lengths, padded with NaN samples and masked, in one vmapped call
    (one compilation) equal per-interval runs: GTSAM for every interval, our own unpadded runs
    for two of them (both algorithms, plain and combined)."""
    rng = np.random.default_rng(7)
    lengths = [1, 13, 40, 27]
    N = max(lengths)
    up, coriolis, sensor = False, None, BODY_P_SENSOR
    params = _jax_params(up, coriolis, sensor)
    acc = np.full((len(lengths), N, 3), np.nan)
    gyro = np.full((len(lengths), N, 3), np.nan)
    dt = np.zeros((len(lengths), N))
    mask = np.zeros((len(lengths), N), bool)
    biases = 0.05 * rng.normal(size=(len(lengths), 6))
    singles = []
    for k, n in enumerate(lengths):
        a, g, h, _ = _sequence(n, up, 10 + k)
        acc[k, :n], gyro[k, :n], dt[k, :n], mask[k, :n] = a, g, h, True
        singles.append((a, g, h))
    cls = BACKENDS[backend]
    cases = [(False, "factored"), (True, "factored"), (False, "stepwise")]  # combined x algorithm
    for combined, algorithm in cases:
        integrate = cls.integrate_combined if combined else cls.integrate
        gparams = _gtsam_params(up, coriolis, sensor, combined)
        refs = [_gtsam_integrate(backend, combined, gparams, biases[k], *singles[k]) for k in range(len(lengths))]
        run = lambda p, b, a, g, h, m, alg=algorithm, f=integrate: f(p, b, a, g, h, m, algorithm=alg)  # noqa: E731
        # factored: batch_size 3 of K = 4, i.e. lax.map over batches plus a remainder
        bs = 3 if algorithm == "factored" else None
        batched = lambda a, g, h, m: integrate_intervals(run, params, biases, a, g, h, m, batch_size=bs)  # noqa: E731
        batch = jax.jit(batched)(acc, gyro, dt, mask)
        dR = jax.vmap(lambda p: p.delta_R)(batch.preint)
        for k, g in enumerate(refs):
            assert rel(batch.preint.delta_t[k], g.deltaTij()) < 1e-14
            assert rel(batch.covariance[k], g.preintMeasCov()) < RTOL
            assert rel(dR[k], g.deltaRij().matrix()) < RTOL
        if not combined:
            one = integrate(params, biases[1], *singles[1], algorithm=algorithm)
            for x, y in zip(jax.tree_util.tree_leaves(batch.preint), jax.tree_util.tree_leaves(one.preint)):
                assert rel(x[1], y) < 1e-12
            assert rel(batch.covariance[1], one.covariance) < 1e-12


def test_smoother_jit_options_and_kept_intermediates():
    """The smoothers' preintegration jit (`ins_gnss._integrate`, the same as `mission._integrate`)
    is compiled with `runtime.LEGACY_FUSION_EMITTERS`: this jaxlib accepts the option and the
    results are bit-identical to XLA's default emitters.  The tangent chunk's kept intermediates
    (`_preint_factored._keep`) survive XLA's simplifier as array divisions under ``vmap`` too (a
    divisor broadcast from a scalar was rewritten into a multiply, the barrier gone)."""
    import re

    from jaxslam import runtime
    from jaxslam.smoother import ins_gnss

    rng = np.random.default_rng(11)
    K, N = 6, 50
    params = _jax_params(False, None, None)
    acc = np.array([0.0, 0.0, -9.81]) + rng.normal(size=(K, N, 3))
    gyro = 0.5 * rng.normal(size=(K, N, 3))
    dt = np.full((K, N), 0.005)
    mask = np.ones((K, N), bool)
    mask[2, 30:] = False
    biases = 0.02 * rng.normal(size=(K, 6))

    def f(a, g, h, m):
        return integrate_intervals(TangentPreintegration.integrate, params, biases, a, g, h, m).covariance

    plain = jax.jit(f).lower(acc, gyro, dt, mask).compile()
    legacy = jax.jit(f, compiler_options=runtime.LEGACY_FUSION_EMITTERS).lower(acc, gyro, dt, mask).compile()
    P = np.asarray(plain(acc, gyro, dt, mask))
    np.testing.assert_array_equal(np.asarray(legacy(acc, gyro, dt, mask)), P)
    ours = ins_gnss._integrate(params, jnp.asarray(biases), acc, gyro, dt, mask)
    np.testing.assert_array_equal(np.asarray(ours.covariance), P)
    big_divides = re.findall(r"= f64\[\d+(?:,\d+){2,}\]\{[^}]*\} divide\(", legacy.as_text())
    assert len(big_divides) >= 5  # R, Jr, Jri, A00, A20, Z, ... kept (none survived before the fix)


def test_gradients_finite_and_correct():
    """Gradients through both algorithms (with NaN padding masked out) are finite and equal
    central differences; the two algorithms give the same gradient."""
    acc, gyro, dt, bias = _sequence(20, False, 21)
    acc = np.concatenate([acc, np.full((4, 3), np.nan)])
    gyro = np.concatenate([gyro, np.full((4, 3), np.nan)])
    dt = np.concatenate([dt, np.zeros(4)])
    mask = np.arange(24) < 20

    def loss(theta, algorithm):
        sig_a, b = theta[0], theta[1:]
        p = PreintegrationParams.make_shared_d(9.81, accelerometer_covariance=sig_a * SIG_A,
                                               gyroscope_covariance=SIG_G, integration_covariance=SIG_I)  # fmt: skip
        pim = TangentPreintegration.integrate(p, b, acc, gyro, dt, mask, algorithm=algorithm)
        return jnp.trace(pim.covariance) * 1e3 + jnp.sum(pim.delta_p**2) + jnp.sum(pim.preint.preintegrated[:3])

    theta = jnp.concatenate([jnp.ones(1), jnp.asarray(bias)])
    grads = {}
    for algorithm in ["factored", "stepwise"]:
        f = jax.jit(lambda t, a=algorithm: loss(t, a))
        g = np.asarray(jax.grad(f)(theta))
        assert np.all(np.isfinite(g))
        h = 1e-6
        idx = [0, 1, 4, 6]  # accelerometer-noise scale, an accelerometer and two gyro biases
        fd = np.array([(f(theta + h * e) - f(theta - h * e)) / (2 * h) for e in np.eye(7)[idx]])
        np.testing.assert_allclose(g[idx], fd, rtol=1e-6, atol=1e-8)
        grads[algorithm] = g
    np.testing.assert_allclose(grads["factored"], grads["stepwise"], rtol=1e-10, atol=1e-14)
