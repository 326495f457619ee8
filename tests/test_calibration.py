"""Calibration (issue 4): a straight line (no turns) flags the lever arm as unobservable; the
alignment falls back to the GNSS course when the configured antenna baseline is degenerate (lever
arms set to zero before calibration)."""

import dataclasses
import logging

import numpy as np
import pytest

import jaxslam  # noqa: F401
from _mc import noisy_log
from jaxslam.config import Config
from jaxslam.sim.mission import SimScenario, noise_free, simulate
from jaxslam.sim.sensors import GnssSpec, ImuSpec
from jaxslam.sim.vessel import SurveyGeometry, WaveMotion
from jaxslam.tuning import calibrate, calibration_keys
from jaxslam.tuning import objectives as ob
from jaxslam.tuning import uncertainty
from jaxslam.tuning.params import TunableSet

TOFF = 0.05  # s, fix stamp minus true measurement time


def _scenario(survey, duration=30.0):
    return SimScenario(
        duration_s=duration,
        static_s=4.0,
        survey=survey,
        imu=ImuSpec(rate_hz=200.0),
        gnss=dataclasses.replace(GnssSpec(), time_offset_s=TOFF),
    )


def test_straight_line_flags_lever_arm_unobservable():
    sc = _scenario(SurveyGeometry(leg_length_m=2000.0, n_lines=1), duration=30.0)
    res = simulate(noise_free(sc), seed=0)
    log = noisy_log(sc, res, 8)
    cfg = dataclasses.replace(
        Config(), gnss=dataclasses.replace(Config().gnss, time_offset_s=TOFF)
    )
    keys = calibration_keys(cfg, ("lever-arms",))
    pb = ob.make_problem([log], cfg, TunableSet.from_keys(keys), "eskf")
    un = uncertainty.laplace(pb, TunableSet.from_keys(keys).initial(cfg))
    flagged = set(un.unobservable)
    # along- and cross-track components of both antennas are a constant position offset
    for lab in ("gnss.primary.lever_arm_frd[0]", "gnss.primary.lever_arm_frd[1]"):
        assert lab in flagged, un.unobservable
    assert "lever_arm" in un.warning


def _align_inputs(heading_deg=30.0, speed=2.0, levers=((0.45, -0.35, -0.6), (0.45, 0.35, -0.6))):
    """A level vessel at rest for 2 s, then moving at ``speed`` on a straight course; 100 Hz
    IMU, 5 Hz fixes of two antennas at ``levers`` (the fixes follow the true lever arms)."""
    from jaxslam.lie import euler

    t = np.arange(1, 1001) * 10_000_000  # ns
    accel = np.tile([0.0, 0.0, -9.82], (t.size, 1))
    psi = np.deg2rad(heading_deg)
    R = np.asarray(euler.euler_to_matrix(np.array([0.0, 0.0, psi])))
    tf = np.arange(1, 50) * 200_000_000
    s = np.clip(tf * 1e-9 - 2.0, 0.0, None) * speed
    p = np.stack([s * np.cos(psi), s * np.sin(psi), np.zeros_like(s)], axis=1)
    fixes = [(tf, p + R @ np.asarray(lv)) for lv in levers]
    return t, accel, fixes


_ALIGN_KW = dict(
    window_s=1.0, sigma_position=1.0, sigma_velocity=0.5, sigma_roll_pitch=np.deg2rad(2.0),
    sigma_yaw=np.deg2rad(10.0), sigma_accel_bias=0.05, sigma_gyro_bias=0.002, gravity=9.82,
)


def test_alignment_falls_back_to_course_for_a_degenerate_baseline(caplog):
    from jaxslam.models.alignment import AlignmentError, align
    from jaxslam.lie import euler

    t, accel, fixes = _align_inputs(heading_deg=30.0)
    sig_h = np.array([0.015, 0.015])
    good = align(t, accel, fixes, np.array([[0.45, -0.35, -0.6], [0.45, 0.35, -0.6]]), sig_h, **_ALIGN_KW)
    assert good.method == "dual_antenna"
    with caplog.at_level(logging.WARNING, logger="jaxslam.alignment"):
        al = align(t, accel, fixes, np.zeros((2, 3)), sig_h, **_ALIGN_KW)
    assert al.method == "gnss_course"
    assert any("baseline" in r.getMessage() and "GNSS course" in r.getMessage() for r in caplog.records)
    for a in (good, al):  # both give the true heading (closed form: the course of the track)
        yaw = float(euler.matrix_to_euler(np.asarray(a.R))[2])
        assert abs(np.rad2deg(yaw) - 30.0) < 0.01, (a.method, np.rad2deg(yaw))
    assert al.sigmas[8] >= np.deg2rad(10.0)  # the course alignment's wider heading sigma
    # at rest the whole time: no course either, and the error says why
    t, accel, still = _align_inputs(speed=0.0)
    with pytest.raises(AlignmentError, match="baseline too short"):
        align(t, accel, still, np.zeros((2, 3)), sig_h, **_ALIGN_KW)


def test_calibrate_recovers_lever_arms_and_time_offset_from_zero(caplog):
    """Lever arms of both antennas and the GNSS latency, started from zero lever arms and zero
    latency (the alignment falls back to the GNSS course): lever arms within 1 cm horizontally
    and 3 cm vertically, the latency within 5 ms of the simulated 50 ms.

    Why the excitation matters: on a constant-speed leg the latency term ``-v dt_off`` is the
    body-fixed offset ``-u dt_off e_x``, the same as an along-track lever arm, and in 180-deg turns
    it rotates with the body too. What separates ``l_x`` from ``dt_off`` is the part of the
    velocity that is not ``u e_x``: the speed ramp from rest, the sideslip in turns, the wave
    motion (roll/pitch rates through ``R (w x l) dt_off``, heave velocity). With the default
    waves (3 deg roll) and 1.5 cm GNSS noise a 60 s mission gives Laplace 1-sigma of 1.1-1.6 cm
    on the horizontal lever arms (measured), so the targets cannot be met there; here a
    moderate sea (8 deg roll, 4 deg pitch, 0.3 m heave) and RTK-grade fixes (5 mm / 1 cm)."""
    TRUE_TOFF = 0.05
    ant = lambda a: dataclasses.replace(a, sigma_horizontal=0.005, sigma_vertical=0.01)  # noqa: E731
    gs = GnssSpec()
    sc = dataclasses.replace(
        _scenario(SurveyGeometry(leg_length_m=20.0, line_spacing_m=10.0, speed_ramp_s=20.0), duration=60.0),
        imu=ImuSpec(rate_hz=100.0),
        waves=WaveMotion(roll_amplitude_deg=(8.0, 2.0), pitch_amplitude_deg=(4.0, 1.5), heave_amplitude_m=(0.3, 0.1)),
        gnss=dataclasses.replace(gs, time_offset_s=TRUE_TOFF, primary=ant(gs.primary), secondary=ant(gs.secondary)),
    )
    res = simulate(noise_free(sc), seed=0)
    log = noisy_log(sc, res, 3)
    g = Config().gnss
    zero = (0.0, 0.0, 0.0)
    kw = dict(lever_arm_frd=zero, sigma_horizontal=0.005, sigma_vertical=0.01)
    cfg = dataclasses.replace(
        Config(),
        gnss=dataclasses.replace(
            g, primary=dataclasses.replace(g.primary, **kw), secondary=dataclasses.replace(g.secondary, **kw)
        ),
    )
    with caplog.at_level(logging.WARNING, logger="jaxslam.alignment"):
        r = calibrate([log], cfg, ("lever-arms", "time-offset"))
    assert any("GNSS course" in rec.getMessage() for rec in caplog.records)
    # Fisher scoring (the default): a handful of iterations (measured 5; BFGS needed 114
    # evaluations for the same optimum)
    assert r.opt.method == "scoring" and r.opt.converged, r.opt.message
    assert r.opt.n_iter <= 10, r.opt.n_iter
    fit = dict(zip(r.labels, r.fitted))
    sig = dict(zip(r.labels, r.sigma))
    print("time offset", fit["gnss.time_offset_s"], "1-sigma", sig["gnss.time_offset_s"])
    errs = []
    for a in ("primary", "secondary"):
        truth = np.asarray(getattr(sc.gnss, a).lever_arm_frd)
        est = np.array([fit[f"gnss.{a}.lever_arm_frd[{i}]"] for i in range(3)])
        print(a, "lever arm", est, "error", est - truth,
              "1-sigma", [sig[f"gnss.{a}.lever_arm_frd[{i}]"] for i in range(3)])
        errs.append(est - truth)
    for e in errs:
        assert np.hypot(*e[:2]) < 0.01 and abs(e[2]) < 0.03, errs
    assert abs(fit["gnss.time_offset_s"] - TRUE_TOFF) < 0.005
    assert r.uncertainty.unobservable == []
