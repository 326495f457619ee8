"""AHRS yaw aiding (issue 5: "an AHRS orientation or yaw measurement from the IMU message is an
optional aiding measurement"; ``imu.orientation_yaw_*``, :func:`jaxslam.pipeline.ahrs_yaw`).

A simulated single-antenna mission (no baseline heading) whose IMU messages carry an AHRS
orientation: the true attitude turned by a constant yaw offset (3 deg, e.g. the magnetic
declination) plus 1 deg white yaw noise. With the aiding (offset configured) the heading error
must drop well below the unaided filter's, the aiding stream's NIS must be consistent (mean
about 1 for 1 dof), a wrong offset must bias the heading by it, the orientation must survive the MCAP
round trip, and the smoother's keyframes must stay at the GNSS epochs.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxslam.config import Config, GnssConfig, ImuConfig

OFFSET_DEG, SIGMA_DEG = 3.0, 1.0


@pytest.fixture(scope="module")
def mission():
    from _mc import noisy_log, truth_run

    from jaxslam.measurements import ImuSamples

    sc, res = truth_run(duration_s=120.0, static_s=10.0, seed=0)
    log = noisy_log(sc, res, seed=1)
    rng = np.random.default_rng(2)
    dpsi = np.deg2rad(OFFSET_DEG + SIGMA_DEG * rng.standard_normal(log.imu.n))
    R_ahrs = Rotation.from_euler("z", dpsi[:, None]).as_matrix() @ res.R_ned_frd
    q = Rotation.from_matrix(R_ahrs).as_quat()[:, [3, 0, 1, 2]]  # (w, x, y, z)
    imu = ImuSamples(log.imu.stamp_ns, log.imu.gyro_frd, log.imu.accel_frd, topic=log.imu.topic, q_ned_frd=q)
    log = dataclasses.replace(log, imu=imu, gnss={"primary": log.gnss["primary"]})
    return log, res


def _cfg(sigma=None, offset=OFFSET_DEG):
    return Config(
        gnss=dataclasses.replace(GnssConfig(), secondary=None),
        imu=dataclasses.replace(ImuConfig(), orientation_yaw_sigma_deg=sigma, orientation_yaw_offset_deg=offset),
        filter=dataclasses.replace(Config().filter, type="eskf"),
    )


def _heading_error_deg(sol, res):
    j = np.searchsorted(res.log.imu.stamp_ns, sol.stamp_ns)
    R = Rotation.from_quat(np.asarray(sol.q_ned_frd)[:, [1, 2, 3, 0]]).as_matrix()
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    yt = np.arctan2(res.R_ned_frd[j, 1, 0], res.R_ned_frd[j, 0, 0])
    return np.degrees(np.abs(np.arctan2(np.sin(yaw - yt), np.cos(yaw - yt))))


def test_ahrs_yaw_aiding(mission):
    from jaxslam import pipeline

    log, res = mission
    plain = pipeline.run_filter(log, _cfg(None), filter_type="eskf")
    aided = pipeline.run_filter(log, _cfg(SIGMA_DEG), filter_type="eskf")
    e0, e1 = _heading_error_deg(plain, res), _heading_error_deg(aided, res)
    print(f"\nheading error RMS {np.sqrt(np.mean(e0**2)):.2f} -> {np.sqrt(np.mean(e1**2)):.2f} deg; max {e0.max():.2f} -> {e1.max():.2f}")
    assert "imu_yaw" not in plain.sensors
    d = aided.sensors["imu_yaw"]
    span_s = (aided.stamp_ns[-1] - aided.stamp_ns[0]) * 1e-9  # from the (in-motion) alignment on
    assert d.dof == 1 and abs(d.nis.size - 10.0 * span_s) <= 2  # every 10 Hz sample
    print(f"imu_yaw mean NIS {d.nis.mean():.3f} over {d.nis.size}, accepted {d.accepted.mean():.3f}")
    assert 0.85 < d.nis.mean() < 1.15 and d.accepted.mean() > 0.99
    assert np.sqrt(np.mean(e1**2)) < 0.5 * np.sqrt(np.mean(e0**2))
    assert np.sqrt(np.mean(e1[aided.stamp_ns > aided.stamp_ns[0] + 20 * 10**9] ** 2)) < 0.4  # deg
    # the offset is applied: ignoring the 3 deg puts the heading about 3 deg off (a single
    # antenna observes the heading too weakly to overrule a 1 deg AHRS)
    wrong = pipeline.run_filter(log, _cfg(SIGMA_DEG, offset=0.0), filter_type="eskf")
    ew = _heading_error_deg(wrong, res)[wrong.stamp_ns > wrong.stamp_ns[0] + 20 * 10**9]
    assert 2.0 < np.median(ew) < 3.2
    # the GNSS stream is unchanged in kind and count
    assert aided.sensors["gnss_primary"].nis.size == plain.sensors["gnss_primary"].nis.size
    # the UKF-M takes the same stream through the same driver (measured: 0.15 deg, NIS 1.07)
    cu = _cfg(SIGMA_DEG)
    ukf = pipeline.run_filter(log, dataclasses.replace(cu, filter=dataclasses.replace(cu.filter, type="ukfm")), filter_type="ukfm")
    assert np.sqrt(np.mean(_heading_error_deg(ukf, res) ** 2)) < 0.3
    assert 0.85 < ukf.sensors["imu_yaw"].nis.mean() < 1.15


def test_ahrs_yaw_through_mcap_and_smoother(mission, tmp_path):
    from jaxslam import pipeline
    from jaxslam.batch.runner import read_log
    from jaxslam.io.errors import InputError
    from jaxslam.io.mcap_writer import write_mission_mcap
    from jaxslam.smoother.mission import mission_problem

    log, _ = mission
    path = tmp_path / "ahrs.mcap"
    write_mission_mcap(path, log)
    back = read_log(path, _cfg(SIGMA_DEG))
    a, b = pipeline.ahrs_yaw(log, _cfg(SIGMA_DEG), 200.0), pipeline.ahrs_yaw(back, _cfg(SIGMA_DEG), 200.0)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_allclose(a[1], b[1], atol=1e-12)
    assert a[0].size == log.imu.n // 20 + (log.imu.n % 20 > 0)  # 200 Hz -> 10 Hz
    # the smoother's keyframes stay at the GNSS epochs (the yaw stream is not a fix)
    keys = []
    for sig in (None, SIGMA_DEG):
        cfg = _cfg(sig)
        prep = pipeline.prepare(back, cfg)
        sol = pipeline.run_filter(back, cfg, filter_type="eskf")
        fs0 = pipeline.initial_filter_state(prep, np.zeros(3), np.zeros(3))
        keys.append(mission_problem(cfg, prep, sol, fs0).key_stamp)
    np.testing.assert_array_equal(keys[0], keys[1])
    # no orientation in the messages: a clear error naming the topic and field
    no_q = dataclasses.replace(log, imu=dataclasses.replace(log.imu, q_ned_frd=None))
    with pytest.raises(InputError, match="orientation") as ei:
        pipeline.prepare(no_q, _cfg(SIGMA_DEG))
    assert ei.value.topic == log.imu.topic and ei.value.field == "orientation"


def test_ahrs_yaw_with_imu_mounting(mission):
    """A rotated IMU (``imu.mounting_rpy_deg``, here the husky's [90, 0, 90]) reports the
    orientation of its own frame, ``R_ned_imu = R_ned_body R_body_imu``; the yaw measured is the
    body's."""
    from jaxslam import pipeline
    from jaxslam.lie import euler

    log, _ = mission
    rpy = (90.0, 0.0, 90.0)
    M = np.asarray(euler.euler_to_matrix(np.deg2rad(np.array(rpy))))  # R_body_imu
    R_body = Rotation.from_quat(log.imu.q_ned_frd[:, [1, 2, 3, 0]]).as_matrix()
    q_imu = Rotation.from_matrix(R_body @ M).as_quat()[:, [3, 0, 1, 2]]
    mounted = dataclasses.replace(log, imu=dataclasses.replace(log.imu, q_ned_frd=q_imu))
    cfg = _cfg(SIGMA_DEG)
    cfg_m = dataclasses.replace(cfg, imu=dataclasses.replace(cfg.imu, mounting_rpy_deg=rpy))
    a, b = pipeline.ahrs_yaw(log, cfg, 200.0), pipeline.ahrs_yaw(mounted, cfg_m, 200.0)
    np.testing.assert_allclose(np.angle(np.exp(1j * (a[1][:, 0] - b[1][:, 0]))), 0.0, atol=1e-9)
    # the offset is subtracted from the AHRS yaw: the measurement is the truth's yaw + 1 deg noise
    _, res = mission
    d_ahrs = a[1][:, 0] - np.arctan2(R_body[::20, 1, 0], R_body[::20, 0, 0])
    np.testing.assert_allclose(np.degrees(np.angle(np.exp(1j * d_ahrs))), -OFFSET_DEG, atol=1e-9)
    d_true = a[1][:, 0] - np.arctan2(res.R_ned_frd[::20, 1, 0], res.R_ned_frd[::20, 0, 0])
    d_true = np.degrees(np.angle(np.exp(1j * d_true)))
    assert abs(np.median(d_true)) < 0.15 and abs(np.std(d_true) - SIGMA_DEG) < 0.1
