"""Navigation modes: single antenna with in-motion alignment, position + baseline heading,
Earth rotation, gating of outliers, GNSS stamps between IMU samples, the timeline."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxslam  # noqa: F401
from _mc import errors, nees, noisy_log, truth_run
from jaxslam import pipeline
from jaxslam.config import Config, FilterConfig, GnssConfig, InitialConfig
from jaxslam.filters.timeline import build_timeline
from jaxslam.measurements import MissionLog


@pytest.fixture(scope="module")
def scenario():
    return truth_run(duration_s=60.0, static_s=10.0, seed=2)


def _cfg(**gnss):
    return Config(
        gnss=dataclasses.replace(GnssConfig(), **gnss),
        initial=dataclasses.replace(InitialConfig(), sigma_accel_bias=0.01, sigma_gyro_bias=2e-4),
    )


def _heading_err_deg(sol, truth, skip=0):
    e = errors(sol, truth)
    return np.rad2deg(np.abs(e[skip:, 8]))


def test_dual_antenna_alignment_and_accuracy(scenario):
    sc, res = scenario
    log = noisy_log(sc, res, 11)
    sol = pipeline.run_filter(log, _cfg(), "eskf", progress=False)
    assert sol.extra["alignment"] == "dual_antenna"
    e = errors(sol, log.truth)
    # the first epoch is the alignment itself: heading from the baseline within its sigma
    sig0 = np.sqrt(sol.P[0, 8, 8])
    assert abs(e[0, 8]) < 3 * sig0 and sig0 < np.deg2rad(3)
    horiz_rmse = np.sqrt(np.mean(np.sum(e[100:, 0:2] ** 2, axis=1)))
    assert horiz_rmse < 0.015  # below the 1.5 cm horizontal GNSS noise
    assert np.sqrt(np.mean(e[100:, 8] ** 2)) < np.deg2rad(0.5)


def test_single_antenna_in_motion_alignment_converges_consistently(scenario):
    sc, res = scenario
    full = noisy_log(sc, res, 12)
    log = MissionLog(
        source="single", imu=full.imu, gnss={"primary": full.gnss["primary"]}, origin_lla=full.origin_lla, truth=full.truth
    )
    cfg = _cfg(secondary=None)
    sol = pipeline.run_filter(log, cfg, "ukfm", progress=False)
    assert sol.extra["alignment"] == "gnss_course"
    assert set(sol.sensors) == {"gnss_primary"}
    e = errors(sol, log.truth)
    # heading from the course: the error starts within the declared sigma...
    assert abs(e[0, 8]) < 3 * np.sqrt(sol.P[0, 8, 8])
    # ...the filter stays consistent while it converges (no NEES blow-up at any epoch) ...
    ne = nees(e, sol.P, slice(0, 9))
    assert np.all(ne < 60.0), ne.max()
    # ...and the heading sigma shrinks as the vessel manoeuvres
    assert np.sqrt(sol.P[-1, 8, 8]) < 0.5 * np.sqrt(sol.P[0, 8, 8])


def test_position_heading_mode(scenario):
    sc, res = scenario
    log = noisy_log(sc, res, 13)
    sol = pipeline.run_filter(log, _cfg(mode="position_heading"), "eskf", progress=False)
    assert set(sol.sensors) == {"gnss_primary", "gnss_heading"}
    h = sol.sensors["gnss_heading"]
    assert h.dof == 1 and h.innovation.shape[1] == 1
    assert 0.7 < h.nis.mean() < 1.3
    assert np.sqrt(np.mean(_heading_err_deg(sol, log.truth, 100) ** 2)) < 0.5


def test_gnss_outlier_is_gated_and_counted(scenario):
    sc, res = scenario
    log = noisy_log(sc, res, 14)
    fx = log.gnss["primary"]
    lla = fx.lla.copy()
    bad = np.arange(150, 160)  # 2 s of multipath: 5 m north jump on the primary antenna
    lla[bad, 0] += 5.0 / 111_000.0
    log = dataclasses.replace(log, gnss={**log.gnss, "primary": dataclasses.replace(fx, lla=lla)})
    sol = pipeline.run_filter(log, _cfg(), "eskf", progress=False)
    d = sol.sensors["gnss_primary"]
    rejected = d.stamp_ns[~d.accepted]
    assert set(fx.stamp_ns[bad]) <= set(rejected)
    assert sol.counts[fx.topic]["rejected_gate"] == len(rejected)
    assert len(rejected) <= len(bad) + 2
    e = errors(sol, log.truth)
    assert np.max(np.abs(e[50:, 0:2])) < 0.05  # the jump never enters the solution


def test_earth_rotation_option():
    """Simulated with the Earth rate: dead reckoning the noise-free IMU with the option on
    follows the simulator's truth, with it off the attitude drifts by ~w_ie t; and the filter
    with the option is consistent."""
    from jaxslam import geodesy
    from jaxslam.lie import so3
    from jaxslam.models import ins
    from jaxslam.sim.mission import SimScenario, noise_free, simulate

    sc = SimScenario(duration_s=40.0, static_s=10.0, earth_rotation=True)
    res = simulate(noise_free(sc), seed=3)
    g = geodesy.normal_gravity(sc.origin_lla[0], sc.origin_lla[2])

    def dead_reckon(w_ie):
        z = jnp.zeros(())
        p = ins.InsParams(
            noise=ins.ImuNoise(z, z, z, z, z, z),
            gravity_ned=jnp.array([0.0, 0.0, 1.0]) * g,
            earth_rate_ned=w_ie,
        )
        x0 = ins.NavState(
            R=jnp.asarray(res.R_ned_frd[0]), v=jnp.asarray(res.v_ned[0]), p=jnp.asarray(res.p_ned[0]),
            ba=jnp.zeros(3), bg=jnp.zeros(3),
        )
        dt = jnp.asarray(1.0 / sc.imu.rate_hz)

        def step(x, u):
            x = ins.propagate(x, u[0], u[1], dt, p)
            return x, x.R

        _, Rs = jax.lax.scan(step, x0, (jnp.asarray(res.gyro_mean_frd[1:]), jnp.asarray(res.accel_mean_frd[1:])))
        dth = jax.vmap(lambda a, b: so3.log(a @ b.T))(jnp.asarray(res.R_ned_frd[1:]), Rs)
        return float(jnp.max(jnp.linalg.norm(dth, axis=1)))

    on = dead_reckon(jnp.asarray(res.earth_rate_ned))
    off = dead_reckon(jnp.zeros(3))
    assert on < 1e-7  # rad over 40 s
    assert off > 0.5 * geodesy.OMEGA_EARTH * 40.0  # ~1.5 mrad: the Earth rate is really modelled

    log = noisy_log(sc, res, 15)
    cfg = Config(
        filter=dataclasses.replace(FilterConfig(), earth_rotation=True),
        initial=dataclasses.replace(InitialConfig(), sigma_accel_bias=0.01, sigma_gyro_bias=2e-4),
    )
    sol = pipeline.run_filter(log, cfg, "eskf", progress=False)
    e = errors(sol, log.truth)
    assert np.mean(nees(e, sol.P)[150:]) < 30.0


def test_timeline_applies_fixes_at_their_own_stamps():
    t = np.arange(0, 11) * 10_000_000  # IMU at 100 Hz
    gyro = np.arange(11)[:, None] * np.ones(3)
    acc = -np.arange(11)[:, None] * np.ones(3)
    stamps = np.array([25_000_000, 50_000_000, 300_000_000])  # between, on, and after the span
    y = np.arange(9.0).reshape(3, 3)
    cov = np.full((3, 3, 3), np.nan)
    tl = build_timeline(t, gyro, acc, [(stamps, y, cov)], start_index=0, output_every=5)
    dt = tl.dt.ravel()
    st = tl.slot_stamp_ns.ravel()
    real = st >= 0
    # events: 10 IMU stamps + the fix at 25 ms (the one at 50 ms coincides with an IMU stamp)
    assert real.sum() == 11
    np.testing.assert_allclose(dt[real].sum(), 0.1, atol=1e-15)
    i = np.nonzero(st == 25_000_000)[0][0]
    assert tl.has.reshape(-1, 1)[i, 0]
    np.testing.assert_allclose(dt[i], 0.005)  # propagated to the exact stamp
    np.testing.assert_allclose(tl.gyro.reshape(-1, 3)[i], gyro[3])  # with the covering sample
    j = np.nonzero(st == 30_000_000)[0][0]
    np.testing.assert_allclose(dt[j], 0.005)
    k = np.nonzero(st == 50_000_000)[0][0]
    assert tl.has.reshape(-1, 1)[k, 0] and dt[k] == pytest.approx(0.01)
    assert tl.gnss_used == (2,) and tl.gnss_outside == (1,)
    np.testing.assert_array_equal(tl.block_stamp_ns, [50_000_000, 100_000_000])
