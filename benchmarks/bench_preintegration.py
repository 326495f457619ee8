"""Preintegration of 10^5 IMU samples: jaxslam vs GTSAM 4.3's Python loop, same data, same run.

    python benchmarks/bench_preintegration.py            # 10^5 samples
    python benchmarks/bench_preintegration.py --smoke    # 10^4 samples

For each backend (GTSAM's default tangent form and the manifold form) it times

* GTSAM: a Python loop calling ``integrateMeasurement`` (``PreintegratedImuMeasurements[Tangent]`` /
  ``PreintegratedImuMeasurementsManifold``), covariance included;
* jaxslam, jitted with the library's compile options for preintegration
  (`jaxslam.runtime.LEGACY_FUSION_EMITTERS`), after compilation (compile time reported
  separately): one interval holding all samples, and the same samples as 200-sample intervals
  in one vmapped call (a smoother's workload: 1 s keyframes at 200 Hz), for the ``factored``
  (default) and ``stepwise`` algorithms;

and prints seconds, ratios (GTSAM time / jaxslam time) and the relative difference of the results
(deltas and covariance) as a sanity check.  Timings are the median of ``--repeat`` runs.
"""

from __future__ import annotations

import argparse
import time

import gtsam
import jax
import jax.numpy as jnp
import numpy as np

import jaxslam  # noqa: F401  (float64)
from jaxslam import runtime
from jaxslam.smoother.preintegration import (
    ManifoldPreintegration,
    PreintegrationParams,
    TangentPreintegration,
    integrate_intervals,
)

DT = 0.005
# the library's compile options for its preintegration executables (`jaxslam.runtime`)
OPTIONS = runtime.LEGACY_FUSION_EMITTERS
SIG_A, SIG_G, SIG_I = (0.01**2) * np.eye(3), (1e-3) ** 2 * np.eye(3), (1e-4) ** 2 * np.eye(3)


def _median_time(fn, repeat: int) -> float:
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def _rel(a, b) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="10^4 samples instead of 10^5")
    ap.add_argument("--repeat", type=int, default=3, help="timing repetitions (median)")
    args = ap.parse_args()
    n = 10_000 if args.smoke else 100_000
    interval = 200

    rng = np.random.default_rng(0)
    acc = np.array([0.0, 0.0, 9.81]) + rng.normal(size=(n, 3))
    gyro = 0.5 * rng.normal(size=(n, 3))
    bias = np.array([0.05, -0.02, 0.1, 0.003, -0.002, 0.001])
    dt = np.full(n, DT)
    params = PreintegrationParams.make_shared_u(
        9.81, accelerometer_covariance=SIG_A, gyroscope_covariance=SIG_G, integration_covariance=SIG_I
    )
    gp = gtsam.PreintegrationParams.MakeSharedU(9.81)
    gp.setAccelerometerCovariance(SIG_A)
    gp.setGyroscopeCovariance(SIG_G)
    gp.setIntegrationCovariance(SIG_I)
    gbias = gtsam.imuBias.ConstantBias(bias[:3], bias[3:])

    k = n // interval
    acc_b, gyro_b, dt_b = (x[: k * interval].reshape((k, interval) + x.shape[1:]) for x in (acc, gyro, dt))
    mask_b = np.ones((k, interval), bool)
    biases = np.tile(bias, (k, 1))

    print(f"preintegration of {n} samples ({n * DT:.0f} s at {1 / DT:.0f} Hz); {k} intervals of {interval} for the"
          f" batched runs; jax {jax.__version__}, gtsam 4.3.0, devices {jax.devices()}")  # fmt: skip
    for name, cls, gcls in [
        ("tangent", TangentPreintegration, gtsam.PreintegratedImuMeasurementsTangent),
        ("manifold", ManifoldPreintegration, gtsam.PreintegratedImuMeasurementsManifold),
    ]:

        def gtsam_run():
            pim = gcls(gp, gbias)
            for i in range(n):
                pim.integrateMeasurement(acc[i], gyro[i], DT)
            return pim

        g = gtsam_run()
        t_gtsam = _median_time(lambda: (gtsam_run(), np.zeros(1))[1], args.repeat)
        print(f"\n[{name}] GTSAM Python loop: {t_gtsam:.3f} s ({t_gtsam / n * 1e6:.2f} us/sample)")

        for algorithm in ("factored", "stepwise"):
            single = jax.jit(lambda a, w, h, alg=algorithm: cls.integrate(params, bias, a, w, h, algorithm=alg),
                             compiler_options=OPTIONS)
            t0 = time.perf_counter()
            out = jax.block_until_ready(single(acc, gyro, dt))
            t_compile = time.perf_counter() - t0
            t_run = _median_time(lambda: single(acc, gyro, dt), args.repeat)
            err = max(_rel(out.delta_R, g.deltaRij().matrix()), _rel(out.delta_p, g.deltaPij()),
                      _rel(out.delta_v, g.deltaVij()), _rel(out.covariance, g.preintMeasCov()))  # fmt: skip
            print(f"  jaxslam {algorithm:8s} one interval:  {t_run:.4f} s (compile {t_compile:.1f} s)  "
                  f"GTSAM/jaxslam = {t_gtsam / t_run:6.1f}x   max rel. diff {err:.1e}")  # fmt: skip

            run = lambda p, b, a, w, h, m, alg=algorithm: cls.integrate(p, b, a, w, h, m, algorithm=alg)  # noqa: E731
            batched = jax.jit(lambda a, w, h, m: integrate_intervals(run, params, jnp.asarray(biases), a, w, h, m),
                              compiler_options=OPTIONS)
            t0 = time.perf_counter()
            jax.block_until_ready(batched(acc_b, gyro_b, dt_b, mask_b))
            t_compile = time.perf_counter() - t0
            t_run = _median_time(lambda: batched(acc_b, gyro_b, dt_b, mask_b), args.repeat)
            print(f"  jaxslam {algorithm:8s} {k} intervals: {t_run:.4f} s (compile {t_compile:.1f} s)  "
                  f"GTSAM/jaxslam = {t_gtsam / t_run:6.1f}x")


if __name__ == "__main__":
    main()
