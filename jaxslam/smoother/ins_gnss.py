"""Loosely coupled INS/GNSS factor graph from raw arrays: GTSAM's ``ImuFactorsExample`` problem.

The graph of GTSAM's ``examples/ImuFactorsExample.cpp`` (data ``imuAndGPSdata.csv``), built in
batch: keyframe 0 is the initial state, keyframe ``m`` (1..M) the ``m``-th GPS fix; between
consecutive keyframes

* an ``ImuFactor`` (`imu_factors.IMU_FACTOR`, GTSAM 4.3 tangent preintegration of the IMU
  samples read between the two fixes, each of length ``dt``, with the bias estimate
  ``bias_hat``),
* a ``BetweenFactor<imuBias::ConstantBias>`` with zero measurement (`imu_factors.BIAS_BETWEEN_FACTOR`);

at every keyframe ``m >= 1`` a ``GPSFactor`` ``p_m - y_m`` (`GPS_FACTOR`, position only, no lever
arm) and at keyframe 0 the three priors ``PriorFactor<Pose3>`` (``Log(T0^-1 T)``),
``PriorFactor<Vector3>`` and ``PriorFactor<imuBias::ConstantBias>`` (`VECTOR_PRIOR_3`,
`VECTOR_PRIOR_6`).  Noise values default to the example's (`ExampleNoise`).

Two differences from the example, both deliberate: the graph is solved once in batch (the example
re-solves after every fix and re-integrates each interval with the latest bias estimate), so every
interval is preintegrated with the same ``bias_hat`` (zero, the prior bias); and the initial values
are the dead-reckoned prediction from the prior state (`dead_reckoning`), the example's
``prop_state`` without its intermediate re-solves.

Frames follow the data: navigation frame N-E-D with ``n_gravity = (0, 0, g)`` (the example uses
``g = 0``: its IMU rows are specific force with gravity already removed), body F-R-D.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam import runtime
from jaxslam.lie import se3
from jaxslam.smoother import imu_factors
from jaxslam.smoother.graph import POSE3, FactorData, FactorKind, Factors, Graph, Values, vector
from jaxslam.smoother.noise import Gaussian
from jaxslam.smoother.pose_factors import prior_factors
from jaxslam.smoother.preintegration import (
    NavState,
    PreintegrationParams,
    TangentPreintegration,
    integrate_intervals,
    predict,
)

__all__ = [
    "ImuGpsLog",
    "ExampleNoise",
    "GPS_FACTOR",
    "VECTOR_PRIOR_3",
    "VECTOR_PRIOR_6",
    "VEL",
    "BIAS",
    "parse_imu_gps_rows",
    "preintegrate",
    "dead_reckoning",
    "ins_gnss_graph",
    "gtsam_graph",
    "to_gtsam_values",
    "from_gtsam_values",
]

VEL = vector(3)
BIAS = vector(6)


@dataclasses.dataclass(frozen=True)
class ImuGpsLog:
    """IMU samples and GPS fixes in file order.

    acc, gyro: (N, 3) body-frame specific force (m/s^2) and rate (rad/s), each held for ``dt`` s;
    fix_count: (M,) number of IMU samples read before fix ``m`` (non-decreasing);
    gps: (M, 3) fix positions (m, navigation frame); gps_quat: (M, 4) ``(w, x, y, z)`` attitude
    given with the fixes (ground truth in the example, not used by the graph);
    R0 (3, 3), p0 (3,), v0 (3,): the initial state."""

    acc: np.ndarray
    gyro: np.ndarray
    dt: float
    fix_count: np.ndarray
    gps: np.ndarray
    gps_quat: np.ndarray
    R0: np.ndarray
    p0: np.ndarray
    v0: np.ndarray

    @property
    def n_fixes(self) -> int:
        return int(self.gps.shape[0])

    def prefix(self, n_fixes: int) -> "ImuGpsLog":
        """The first ``n_fixes`` fixes and the IMU samples before the last of them."""
        n_imu = int(self.fix_count[n_fixes - 1])
        return dataclasses.replace(
            self,
            acc=self.acc[:n_imu],
            gyro=self.gyro[:n_imu],
            fix_count=self.fix_count[:n_fixes],
            gps=self.gps[:n_fixes],
            gps_quat=self.gps_quat[:n_fixes],
        )


def parse_imu_gps_rows(lines: Iterable[str], dt: float = 0.005) -> ImuGpsLog:
    """Parse the rows of GTSAM's ``imuAndGPSdata.csv`` (``ImuFactorsExample``'s reader, exactly).

    ``i,N,E,D,qx,qy,qz,qw,vN,vE,vD`` initial state (the example reads the rotation as
    ``Rot3::Quaternion(qw, qx, qy, qz)`` without normalising: the file's first row has an all-zero
    quaternion, which GTSAM turns into the identity, and velocity ``(0, 0, 1)``, taken as is);
    ``0,ax,ay,az,gx,gy,gz`` an IMU sample; ``1,N,E,D,qx,qy,qz,qw`` a GPS fix.  ``dt`` is the
    example's fixed sample length (200 Hz).  Raises ``ValueError`` naming the line of a bad row."""
    acc, gyro, gps, quat, counts = [], [], [], [], []
    init = None
    for ln, line in enumerate(lines, 1):
        line = line.strip()
        if not line:
            continue
        parts = line.split(",")
        tag, vals = parts[0], parts[1:]
        try:
            x = np.array([float(v) for v in vals])
        except ValueError:
            raise ValueError(f"line {ln}: non-numeric field in {line[:60]!r}") from None
        if tag == "i" and x.size == 10:
            init = x
        elif tag == "0" and x.size == 6:
            acc.append(x[:3])
            gyro.append(x[3:])
        elif tag == "1" and x.size == 7:
            gps.append(x[:3])
            quat.append(np.array([x[6], x[3], x[4], x[5]]))
            counts.append(len(acc))
        else:
            raise ValueError(f"line {ln}: unexpected row tag {tag!r} with {x.size} values")
    if init is None:
        raise ValueError("no initial-state row ('i') found")
    if not gps:
        raise ValueError("no GPS rows ('1') found")
    qw, qx, qy, qz = init[6], init[3], init[4], init[5]
    # Eigen's toRotationMatrix of an unnormalised quaternion (what Rot3::Quaternion builds);
    # the zero quaternion gives the identity
    R0 = np.eye(3) + 2.0 * np.array(
        [
            [-(qy * qy + qz * qz), qx * qy - qz * qw, qx * qz + qy * qw],
            [qx * qy + qz * qw, -(qx * qx + qz * qz), qy * qz - qx * qw],
            [qx * qz - qy * qw, qy * qz + qx * qw, -(qx * qx + qy * qy)],
        ]
    )
    return ImuGpsLog(
        acc=np.asarray(acc).reshape(-1, 3),
        gyro=np.asarray(gyro).reshape(-1, 3),
        dt=float(dt),
        fix_count=np.asarray(counts, dtype=np.int64),
        gps=np.asarray(gps),
        gps_quat=np.asarray(quat),
        R0=R0,
        p0=init[:3].copy(),
        v0=init[7:10].copy(),
    )


@dataclasses.dataclass(frozen=True)
class ExampleNoise:
    """Noise values of GTSAM's ``ImuFactorsExample`` (``imuParams()`` and ``main``).

    Continuous-time IMU densities (GTSAM convention, discretised as ``sigma^2 / dt`` per sample):
    accelerometer / gyroscope white noise ``accel_sigma`` (m/s^2/sqrt(Hz)), ``gyro_sigma``
    (rad/s/sqrt(Hz)); ``integration_cov`` (m^2/s^2/Hz, times I_3).  Priors on keyframe 0:
    ``prior_pose_sigmas`` ``[rot (rad) x3, pos (m) x3]``, ``prior_vel_sigma`` (m/s),
    ``prior_bias_sigma``; ``bias_between_sigma`` per keyframe interval (isotropic 6, the example
    reuses its bias prior model); ``gps_sigma`` (m, isotropic 3); ``gravity`` (m/s^2, down)."""

    accel_sigma: float = 0.0003924
    gyro_sigma: float = 0.000205689024915
    integration_cov: float = 1e-8
    prior_pose_sigmas: tuple[float, ...] = (0.01, 0.01, 0.01, 0.5, 0.5, 0.5)
    prior_vel_sigma: float = 0.1
    prior_bias_sigma: float = 1e-3
    bias_between_sigma: float = 1e-3
    gps_sigma: float = 1.0
    gravity: float = 0.0

    def preintegration_params(self) -> PreintegrationParams:
        return PreintegrationParams.make_shared_d(
            self.gravity,
            accelerometer_covariance=np.eye(3) * self.accel_sigma**2,
            gyroscope_covariance=np.eye(3) * self.gyro_sigma**2,
            integration_covariance=np.eye(3) * self.integration_cov,
        )


def _gps_residual(xs, y):
    return xs[0][:3, 3] - y


GPS_FACTOR = FactorKind("gps", (POSE3,), 3, _gps_residual)
"""GTSAM ``GPSFactor(key, nT)``: ``t - nT`` (position of the pose, nav frame)."""


def _vector_prior_residual(xs, z):
    return xs[0] - z


VECTOR_PRIOR_3 = FactorKind("prior_r3", (VEL,), 3, _vector_prior_residual)
"""GTSAM ``PriorFactor<Vector3>``: ``x - z``."""

VECTOR_PRIOR_6 = FactorKind("prior_r6", (BIAS,), 6, _vector_prior_residual)
"""GTSAM ``PriorFactor<imuBias::ConstantBias>``: ``b - z`` (order ``[b_a, b_g]``)."""


@jax.jit(compiler_options=runtime.LEGACY_FUSION_EMITTERS)  # see jaxslam.runtime
def _integrate(pparams, bias_hat, acc, gyro, dt, mask):
    return integrate_intervals(TangentPreintegration.integrate, pparams, bias_hat, acc, gyro, dt, mask)


@jax.jit
def _imu_noise(pims) -> Gaussian:
    return jax.vmap(imu_factors.imu_factor_noise)(pims)


def _pad_intervals(fix_count: np.ndarray, multiple: int = 16):
    """Index / mask arrays ``(K, N)`` of the samples of each keyframe interval (``N`` padded)."""
    starts = np.concatenate([[0], fix_count[:-1]])
    lengths = fix_count - starts
    N = max(multiple, int(np.ceil(lengths.max() / multiple) * multiple))
    idx = starts[:, None] + np.arange(N)[None, :]
    mask = np.arange(N)[None, :] < lengths[:, None]
    return np.where(mask, idx, 0), mask


def preintegrate(log: ImuGpsLog, noise: ExampleNoise = ExampleNoise(), bias_hat=None):
    """Preintegrated measurements of every keyframe interval, a record with leading axis ``M``
    (``params`` broadcast along it too, as the graph's ``vmap`` over factor params needs).

    bias_hat: (M, 6) or (6,) bias estimates ``[b_a, b_g]`` (default zero)."""
    pparams = noise.preintegration_params()
    M = log.n_fixes
    idx, mask = _pad_intervals(log.fix_count)
    bh = np.zeros((M, 6)) if bias_hat is None else np.broadcast_to(np.asarray(bias_hat, float), (M, 6))
    pims = _integrate(
        pparams,
        jnp.asarray(bh),
        jnp.asarray(log.acc[idx]),
        jnp.asarray(log.gyro[idx]),
        jnp.asarray(np.where(mask, log.dt, 0.0)),
        jnp.asarray(mask),
    )
    return type(pims)(
        jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (M,) + jnp.shape(a)), pims.params),
        pims.preint,
        pims.covariance,
    )


@jax.jit
def dead_reckoning(pims, R0, p0, v0, bias) -> Values:
    """Keyframe values ``0..M`` from the prior state predicted through every interval with the
    fixed ``bias`` (GTSAM ``preintegrated->predict(prev_state, prev_bias)`` chained)."""
    bias = jnp.asarray(bias, dtype=jnp.float64)

    def step(state, pim):
        nxt = predict(pim, state, bias)
        return nxt, (nxt.R, nxt.p, nxt.v)

    x0 = NavState(jnp.asarray(R0, jnp.float64), jnp.asarray(p0, jnp.float64), jnp.asarray(v0, jnp.float64))
    _, (R, p, v) = jax.lax.scan(step, x0, pims)
    R = jnp.concatenate([x0.R[None], R])
    p = jnp.concatenate([x0.p[None], p])
    v = jnp.concatenate([x0.v[None], v])
    T = jax.vmap(se3.from_rt)(R, p)
    M1 = R.shape[0]
    return Values.create({POSE3: T, VEL: v, BIAS: jnp.broadcast_to(bias, (M1, 6))})


def ins_gnss_graph(log: ImuGpsLog, noise: ExampleNoise = ExampleNoise(), pims=None) -> tuple[Graph, Values]:
    """The batch graph of the module docstring and its dead-reckoned initial values."""
    if pims is None:
        pims = preintegrate(log, noise)
    M = log.n_fixes
    k = np.arange(M)
    imu_f = Factors(
        imu_factors.IMU_FACTOR,
        np.stack([k, k, k + 1, k + 1, k], 1),
        FactorData(pims, _imu_noise(pims)),
    )
    bias_f = Factors.create(
        imu_factors.BIAS_BETWEEN_FACTOR,
        np.stack([k, k + 1], 1),
        jnp.zeros((M, 6)),
        Gaussian.isotropic(noise.bias_between_sigma, 6),
    )
    gps_f = Factors.create(GPS_FACTOR, (k + 1)[:, None], jnp.asarray(log.gps), Gaussian.isotropic(noise.gps_sigma, 3))
    T0 = np.asarray(se3.from_rt(jnp.asarray(log.R0), jnp.asarray(log.p0)))
    prior_pose = prior_factors(POSE3, np.array([0]), T0[None], Gaussian.diagonal(jnp.asarray(noise.prior_pose_sigmas)))
    prior_vel = Factors.create(VECTOR_PRIOR_3, np.array([[0]]), jnp.asarray(log.v0)[None], Gaussian.isotropic(noise.prior_vel_sigma, 3))
    prior_bias = Factors.create(VECTOR_PRIOR_6, np.array([[0]]), jnp.zeros((1, 6)), Gaussian.isotropic(noise.prior_bias_sigma, 6))
    graph = Graph(
        [prior_pose, prior_vel, prior_bias, imu_f, bias_f, gps_f],
        {POSE3: M + 1, VEL: M + 1, BIAS: M + 1},
    )
    values = dead_reckoning(pims, log.R0, log.p0, log.v0, np.zeros(6))
    return graph, values


# ----------------------------------------------------------------------------- GTSAM interop
# The same problem written with GTSAM 4.3's own factors, for the equality test and the benchmark
# (gtsam is an optional test/bench dependency: imported only when these are called).


def gtsam_graph(log: ImuGpsLog, noise: ExampleNoise = ExampleNoise()):
    """GTSAM's ``NonlinearFactorGraph`` of ``ImuFactorsExample`` for ``log`` (keys X/V/B(m)):
    the three priors, then per fix a ``PreintegratedImuMeasurements`` + ``ImuFactor``, a zero
    ``BetweenFactorConstantBias`` and a ``GPSFactor``; equal to `ins_gnss_graph`."""
    import gtsam
    from gtsam.symbol_shorthand import B, V, X

    p = gtsam.PreintegrationParams.MakeSharedD(noise.gravity)
    p.setAccelerometerCovariance(np.eye(3) * noise.accel_sigma**2)
    p.setGyroscopeCovariance(np.eye(3) * noise.gyro_sigma**2)
    p.setIntegrationCovariance(np.eye(3) * noise.integration_cov)
    zero = gtsam.imuBias.ConstantBias()
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(gtsam.Rot3(log.R0), log.p0),
                                 gtsam.noiseModel.Diagonal.Sigmas(np.array(noise.prior_pose_sigmas))))
    g.add(gtsam.PriorFactorVector(V(0), log.v0, gtsam.noiseModel.Isotropic.Sigma(3, noise.prior_vel_sigma)))
    g.add(gtsam.PriorFactorConstantBias(B(0), zero, gtsam.noiseModel.Isotropic.Sigma(6, noise.prior_bias_sigma)))
    bias_noise = gtsam.noiseModel.Isotropic.Sigma(6, noise.bias_between_sigma)
    gps_noise = gtsam.noiseModel.Isotropic.Sigma(3, noise.gps_sigma)
    start = 0
    for m in range(log.n_fixes):
        pim = gtsam.PreintegratedImuMeasurements(p, zero)
        for k in range(start, int(log.fix_count[m])):
            pim.integrateMeasurement(log.acc[k], log.gyro[k], log.dt)
        start = int(log.fix_count[m])
        g.add(gtsam.ImuFactor(X(m), V(m), X(m + 1), V(m + 1), B(m), pim))
        g.add(gtsam.BetweenFactorConstantBias(B(m), B(m + 1), zero, bias_noise))
        g.add(gtsam.GPSFactor(X(m + 1), log.gps[m], gps_noise))
    return g


def to_gtsam_values(values: Values):
    """Our `Values` (POSE3, VEL, BIAS) -> ``gtsam.Values`` keyed X/V/B(i)."""
    import gtsam
    from gtsam.symbol_shorthand import B, V, X

    T, v, b = (np.asarray(values[k]) for k in (POSE3, VEL, BIAS))
    out = gtsam.Values()
    for i in range(T.shape[0]):
        out.insert(X(i), gtsam.Pose3(T[i]))
        out.insert(V(i), v[i])
        out.insert(B(i), gtsam.imuBias.ConstantBias(b[i, :3], b[i, 3:]))
    return out


def from_gtsam_values(res, like: Values) -> Values:
    """``gtsam.Values`` keyed X/V/B(i) -> `Values` shaped like ``like``."""
    from gtsam.symbol_shorthand import B, V, X

    n = np.asarray(like[POSE3]).shape[0]
    T = np.stack([res.atPose3(X(i)).matrix() for i in range(n)])
    v = np.stack([res.atVector(V(i)) for i in range(n)])
    b = np.stack([res.atConstantBias(B(i)).vector() for i in range(n)])
    return like.set(POSE3, T).set(VEL, v).set(BIAS, b)
