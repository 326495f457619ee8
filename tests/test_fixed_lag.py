"""Fixed-lag (bounded-memory) mission smoothing (issue 3 item 3, issue 5): windows of keyframes,
the old ones marginalised into a Gaussian prior by the chain Schur complement.

On a simulated 40 s mission (196 keyframes at 5 Hz; windows of 60, 30 reported per window) the
fixed-lag estimates are compared with the batch optimum of the same graph, in units of the batch
marginal sigma; the working set is shown by array sizes to depend on the window, not the mission."""

import dataclasses

import numpy as np
import pytest

import jaxslam  # noqa: F401
from _mc import errors, noisy_log, truth_run
from jaxslam import pipeline
from jaxslam.config import Config, InitialConfig
from jaxslam.measurements import GnssFixes, ImuSamples, MissionLog
from jaxslam.smoother import mission

W, S = 60, 30


def _head(log: MissionLog, t_end_ns: int) -> MissionLog:
    """The log up to ``t_end_ns`` (IMU and fixes)."""
    imu = log.imu
    k = imu.stamp_ns <= t_end_ns
    gnss = {}
    for role, f in log.gnss.items():
        m = f.stamp_ns <= t_end_ns
        gnss[role] = GnssFixes(stamp_ns=f.stamp_ns[m], lla=f.lla[m], cov_ned=f.cov_ned[m], topic=f.topic)
    return dataclasses.replace(
        log, imu=ImuSamples(imu.stamp_ns[k], imu.gyro_frd[k], imu.accel_frd[k], topic=imu.topic), gnss=gnss,
        truth=None,
    )


@pytest.fixture(scope="module")
def runs():
    sc, res = truth_run(duration_s=40.0, static_s=10.0, seed=4)
    cfg = Config(initial=dataclasses.replace(InitialConfig(), sigma_accel_bias=0.01, sigma_gyro_bias=2e-4))
    log = noisy_log(sc, res, 300)
    filt = pipeline.run_filter(log, cfg, "eskf", progress=False)
    batch = mission.smooth_log(log, cfg, filt)
    fl = mission.smooth_log(log, cfg, filt, fixed_lag=mission.FixedLag(window=W, step=S))
    return log, cfg, filt, batch, fl


def _sigma_units(batch, fl):
    a, b = batch.solution, fl.solution
    sig = np.sqrt(np.einsum("nii->ni", a.P))
    d = np.concatenate(
        [a.p_ned - b.p_ned, a.v_ned - b.v_ned, a.accel_bias - b.accel_bias, a.gyro_bias - b.gyro_bias], axis=1
    )
    return np.abs(d) / np.concatenate([sig[:, 0:6], sig[:, 9:15]], axis=1)


def test_fixed_lag_matches_batch(runs):
    log, cfg, filt, batch, fl = runs
    n = batch.n_keyframes
    assert fl.n_keyframes == n == 196 and fl.windows["count"] == 6 and fl.result == "converged"
    np.testing.assert_array_equal(fl.solution.stamp_ns, batch.solution.stamp_ns)
    z = _sigma_units(batch, fl)  # (n, 12): |fixed-lag - batch| / batch sigma, p, v, b_a, b_g
    last = slice(n - W, n)  # the last window: all the future is in it, only the prior approximates
    first = slice(0, S)  # reported with 30-59 keyframes (6-12 s) of future data, still static
    rest = slice(S, n - W)
    print("max |d|/sigma: first window", z[first].max(axis=0).round(2), "middle", z[rest].max(axis=0).round(2),
          "last", z[last].max())
    # the marginal prior carries the eliminated keyframes exactly (up to its frozen
    # linearisation point): the last window reproduces the batch optimum
    assert z[last].max() < 1e-2
    # middle windows (moving vessel, >= 30 keyframes = 6 s lag): positions within half a batch
    # sigma, velocities within 0.75 sigma, biases within 2.5 sigma (their information accrues
    # over the whole mission; measured 0.42, 0.52, 1.64)
    assert z[rest][:, 0:3].max() < 0.5
    assert z[rest][:, 3:6].max() < 0.75
    assert z[rest][:, 6:12].max() < 2.5
    # the static start, where the lag misses the first manoeuvres: within 2.5 sigma in position
    # (measured 1.72)
    assert z[first][:, 0:3].max() < 2.5
    # accuracy against the truth: within 15 % of the batch smoother's position RMSE
    rmse = lambda e: np.sqrt(np.mean(np.sum(e[:, 0:3] ** 2, axis=1)))  # noqa: E731
    r_fl, r_b = rmse(errors(fl.solution, log.truth)), rmse(errors(batch.solution, log.truth))
    assert r_fl < 1.15 * r_b, (r_fl, r_b)
    # covariances: the fixed-lag marginals are not smaller than the batch's (less data), up to
    # the difference of linearisation points (measured min ratio 0.9945)
    ratio = np.einsum("nii->ni", fl.solution.P) / np.einsum("nii->ni", batch.solution.P)
    assert ratio.min() > 0.98
    assert np.median(ratio[: n - W]) > 1.0
    assert np.abs(ratio[last] - 1.0).max() < 1e-2


def test_fixed_lag_memory_bounded_by_window(runs):
    log, cfg, filt, batch, fl = runs
    half = _head(log, int(log.imu.stamp_ns[log.imu.stamp_ns.size // 2]))
    fl_half = mission.smooth_log(half, cfg, filt, fixed_lag=mission.FixedLag(window=W, step=S))
    assert fl_half.n_keyframes < 0.6 * fl.n_keyframes and fl_half.windows["count"] < fl.windows["count"]
    # the largest working set is the same for a mission half as long: it depends on the window
    for k in ("max_n", "max_nnz", "max_keyframes", "max_bytes"):
        assert fl_half.windows[k] == fl.windows[k], k
    assert fl.windows["max_n"] == 15 * W and fl.windows["max_keyframes"] == W
    # while the batch graph grows with the mission
    full = mission.window_stats(batch.graph, batch.values)
    # (the batch graph is padded to a keyframe bucket: shared compilations across mission lengths)
    assert full["n"] == 15 * mission.keyframe_bucket(batch.n_keyframes) and full["bytes"] > 2.5 * fl.windows["max_bytes"]


def test_reprocess_smoother_section_selects_fixed_lag(runs, tmp_path):
    """``smoother.mode: fixed_lag`` in the configuration is what ``reprocess`` runs: the same
    estimates as :func:`mission.smooth_log` with that window, recorded in summary.json."""
    import json

    from jaxslam.config import SmootherConfig
    from jaxslam.io.outputs import write_outputs

    log, cfg, filt, batch, fl = runs
    cfg_fl = dataclasses.replace(cfg, smoother=SmootherConfig(mode="fixed_lag", window_keyframes=W, step_keyframes=S))
    got = mission.smooth_log_configured(log, cfg_fl, filt)
    assert got.windows["count"] == fl.windows["count"] == 6
    np.testing.assert_allclose(got.solution.p_ned, fl.solution.p_ned, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.solution.P, fl.solution.P, rtol=1e-9, atol=1e-15)
    got_b = mission.smooth_log_configured(log, cfg, filt)  # the default section: batch
    assert got_b.windows is None
    np.testing.assert_allclose(got_b.solution.p_ned, batch.solution.p_ned, rtol=0, atol=1e-9)
    summary = write_outputs(tmp_path / "run", filt, mission="mc300", config=cfg_fl, report=False, smoothed=got)
    on_disk = json.loads((tmp_path / "run" / "summary.json").read_text())
    for s in (summary, on_disk):
        sm = s["smoother"]
        assert sm["mode"] == "fixed_lag" and sm["windows"]["count"] == 6 and sm["windows"]["window"] == W
        assert sm["keyframes"] == 196
