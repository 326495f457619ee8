"""Side-scan loop closures inside ``jaxslam reprocess`` (issue 6: "reprocess uses the sonar topic
of a mission when present"; :mod:`jaxslam.sonar.mission`).

One simulated mission carries IMU (200 Hz), two GNSS antennas (5 Hz) and side-scan pings (5 Hz)
of the same motion: the surface-vessel simulator's lawnmower (3 lines reached of 4 planned, 20 m
apart, waves) and
the side-scan simulator rendering its true poses over a 12 m deep seabed with 12 cylinders
between the lines. GNSS is lost for the last line (from 140 s to the end, 50 s: an AUV diving
at the end of its survey): the smoother can only integrate the IMU there, and its error grows to
~10 m. Targets between lines 2 and 3 are seen before the dropout (GNSS-accurate) and during it;
the loop closures on them must pull the dropout's trajectory back (measured: mean error
3.2 -> 0.7 m, max 9.9 -> 1.4 m) without moving the GNSS-aided part, every association must be
of one true target, and the landmarks must sit on the targets (layover-aware model).
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from jaxslam.config import Config

DROP_S = 140.0  # GNSS lost from here (s after the first IMU sample) to the end
CFG = Config(
    sonar=dataclasses.replace(Config().sonar, lever_arm_frd=(0.3, 0.0, 0.5)),
    filter=dataclasses.replace(Config().filter, type="eskf"),
)


def _mission(tmp):
    from jaxslam.io.mcap_writer import write_mission_mcap
    from jaxslam.measurements import GnssFixes
    from jaxslam.sim.mission import SimScenario, simulate
    from jaxslam.sim.sensors import ImuSpec
    from jaxslam.sim.vessel import SurveyGeometry
    from jaxslam.sonar import sim as ssim
    from jaxslam.sonar.io_mcap import write_sidescan_mcap
    from jaxslam.sonar.types import SonarMounting

    imu = ImuSpec(initial_accel_bias=(0.02, -0.015, 0.01), initial_gyro_bias=(3e-4, -2e-4, 1.5e-4))
    sc = SimScenario(duration_s=190.0, seed=3, static_s=30.0, imu=imu,
                     survey=SurveyGeometry(leg_length_m=90.0, line_spacing_m=20.0, n_lines=4, leg_heading_deg=0.0))
    res = simulate(sc)
    stamps = res.log.imu.stamp_ns
    i = np.arange(32 * 200, stamps.size, 40)  # pings at 5 Hz once under way
    rng = np.random.default_rng(1)
    targets = tuple(ssim.Target("cylinder", float(n + rng.uniform(-3, 3)), float(e + rng.uniform(-2, 2)), (0.5, 1.0))
                    for e in (10.0, 30.0, 50.0) for n in np.linspace(15, 75, 4))
    ss = ssim.SideScanScenario(
        seabed=ssim.SeabedSpec(extent_n=(-45.0, 135.0), extent_e=(-45.0, 105.0), base_depth_m=12.0, reflectivity_resolution_m=0.5),
        survey=dataclasses.replace(ssim.SurveySpec(), origin_lla=sc.origin_lla),
        sonar=ssim.SonarSpec(n_samples=512), targets=targets,
        mounting=SonarMounting(np.array(CFG.sonar.lever_arm_frd), np.zeros(3)),
    )
    s = ssim.simulate_sidescan(ss, trajectory=(stamps[i], res.p_ned[i], res.R_ned_frd[i], res.segment[i]))
    t0 = stamps[0]
    gnss = {}
    for role, fx in res.log.gnss.items():
        keep = (fx.stamp_ns - t0) * 1e-9 < DROP_S
        gnss[role] = GnssFixes(fx.stamp_ns[keep], fx.lla[keep], fx.cov_ned[keep], fx.topic)
    path = tmp / "survey_with_sss.mcap"
    write_mission_mcap(path, dataclasses.replace(res.log, gnss=gnss), extra=lambda w: write_sidescan_mcap(w, s.pings))
    return path, stamps, res.p_ned, s.truth.target_base_ned


@pytest.fixture(scope="module")
def mission(tmp_path_factory):
    return _mission(tmp_path_factory.mktemp("sss_mission"))


def _errors(stamp_ns, p_ned, truth_stamps, truth_p):
    j = np.searchsorted(truth_stamps, stamp_ns)
    assert np.all(truth_stamps[j] == stamp_ns)  # keyframes are at IMU stamps
    t = (stamp_ns - truth_stamps[0]) * 1e-9
    return np.linalg.norm(p_ned[:, :2] - truth_p[j, :2], axis=1), t


def test_reprocess_closes_loops_on_sidescan(mission, tmp_path):
    from jaxslam.cli.main import main
    from jaxslam.io.config_file import save_config
    from jaxslam.sonar.mission import mission_has_topic

    path, ts, p_true, targets = mission
    assert mission_has_topic(path, "/sonar/sidescan") and not mission_has_topic(path, "/sonar/other")
    cfg_path = tmp_path / "cfg.yaml"
    save_config(CFG, cfg_path)
    out, plain = tmp_path / "out", tmp_path / "plain"
    assert main(["reprocess", str(path), "-c", str(cfg_path), "-o", str(out), "-q"]) == 0
    # the same mission without the side-scan topic configured: the smoother alone
    save_config(dataclasses.replace(CFG, sonar=dataclasses.replace(CFG.sonar, topic="/not/recorded")), tmp_path / "nosss.yaml")
    assert main(["reprocess", str(path), "-c", str(tmp_path / "nosss.yaml"), "-o", str(plain), "-q"]) == 0

    s = json.loads((out / "summary.json").read_text())
    assert "sonar" not in json.loads((plain / "summary.json").read_text())
    son = s["sonar"]
    print("\n", {k: son[k] for k in ("pings_read", "local_maps", "detections", "associations_accepted", "landmarks_reobserved", "loop_closures", "switched_off")})
    assert son["pings_read"] == 790 and son["pings_outside_navigation"] == 0
    assert son["pings_in_turns"] > 0 and son["local_maps"] >= 6
    assert son["detections"] >= 15 and son["landmarks_reobserved"] >= 3
    assert son["loop_closures"] >= 6 and son["solve"]["result"] == "converged"
    for f in ("mosaic.png", "mosaic.pgw", "mosaic.prj", "coverage.png", "landmarks.geojson"):
        assert (out / "sonar" / f).is_file(), f
    assert son["coverage_m2"] > 8000.0
    from jaxslam.batch.index import record_from_summary

    rec = record_from_summary("m", s, skipped=False)  # the batch index's columns
    assert (rec["sonar_pings"], rec["sonar_loop_closures"]) == (790, son["loop_closures"])
    assert record_from_summary("m", json.loads((plain / "summary.json").read_text()), skipped=False)["sonar_pings"] is None
    assert son["loop_closure_status"] == "applied"
    # the fixed-lag smoother: the pings are mapped and detected, no loop is closed, and it says so
    fl = tmp_path / "fixed_lag"
    save_config(dataclasses.replace(CFG, smoother=dataclasses.replace(CFG.smoother, mode="fixed_lag")), tmp_path / "fl.yaml")
    # in a fresh process: in a CI worker that had compiled many programs before, XLA crashed
    # (segfault / abort inside backend_compile) compiling this run's fixed-lag window in-process;
    # standalone it runs fine, so the crash is XLA's process state, not this code path
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "jaxslam.cli.main", "reprocess", str(path), "-c", str(tmp_path / "fl.yaml"),
                        "-o", str(fl), "-q"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    sf = json.loads((fl / "summary.json").read_text())["sonar"]
    assert sf["loop_closures"] == 0 and sf["loop_closure_status"].startswith("none: fixed-lag")
    assert sf["detections"] >= 15 and (fl / "sonar" / "mosaic.png").is_file() and "error" not in sf

    def smoothed(folder):
        with np.load(folder / "estimates_smoothed.npz") as z:
            return z["stamp_ns"], z["p_ned"], z["P"]

    st_c, p_c, P_c = smoothed(out)
    st_p, p_p, _ = smoothed(plain)
    np.testing.assert_array_equal(st_c, st_p)
    e_c, t = _errors(st_c, p_c, ts, p_true)
    e_p, _ = _errors(st_p, p_p, ts, p_true)
    gap = t >= DROP_S
    # keyframes cover the dropout (one per fix interval) through the end of the log
    assert gap.sum() >= 0.9 * 5 * (t[-1] - DROP_S) and t[-1] > 189.0
    print(f"dropout error mean {e_p[gap].mean():.2f} -> {e_c[gap].mean():.2f} m, max {e_p[gap].max():.2f} -> {e_c[gap].max():.2f} m")
    assert e_p[gap].max() > 5.0  # the dropout hurts without the sonar
    assert e_c[gap].mean() < 0.4 * e_p[gap].mean()  # 3.2 -> 0.7 m
    assert e_c[gap].max() < 0.3 * e_p[gap].max()  # 9.9 -> 1.4 m
    # the GNSS-aided part stays where GNSS put it (mm)
    assert np.max(np.abs(e_c[~gap] - e_p[~gap])) < 0.01 and e_c[~gap].mean() < 0.02
    # covariances stay conservative: no 3-sigma excursion in the dropout
    sd = np.sqrt(P_c[:, 0, 0] + P_c[:, 1, 1])
    assert np.all(e_c[gap] < 3.0 * sd[gap])

    gj = json.loads((out / "sonar" / "landmarks.geojson").read_text())
    ne = np.array([[f["properties"]["north_m"], f["properties"]["east_m"]] for f in gj["features"]])
    d = np.linalg.norm(ne[:, None, :] - targets[None, :, :2], axis=2).min(axis=1)
    print("landmark to nearest target (m):", d.round(2))
    assert len(gj["features"]) == son["landmarks_reobserved"]
    assert np.all(d < 0.8) and np.median(d) < 0.4  # on the targets, not at their layover (~1-2 m)
    sig = np.array([f["properties"]["sigma_major_m"] for f in gj["features"]])
    # marginal covariances: tight for landmarks seen under GNSS, honest for the dropout's
    assert np.all(np.isfinite(sig)) and sig.min() < 0.2 and np.all(d < 3.0 * sig + 0.1)


def test_pass_windows_and_keyframe_gaps():
    from jaxslam.smoother.mission import fill_keyframe_gaps
    from jaxslam.sonar.mission import pass_windows
    from scipy.spatial.transform import Rotation

    # north 150 pings, a 30-ping turn, south 90 pings
    yaw = np.r_[np.zeros(150), np.linspace(0, np.pi, 30), np.full(90, np.pi)]
    R = Rotation.from_euler("z", yaw[:, None]).as_matrix()
    win, left = pass_windows(R, max_pings=100, turn_deg=25.0, min_pings=20)
    # the first pass runs until the heading is 25 deg off (5 pings of 6 deg into the turn)
    assert win[0][0] == 0 and win[0][1] == win[1][0] and win[1][1] == 155 and abs(win[0][1] - 77) <= 1
    assert win[-1][1] == 270 and win[-1][1] - win[-1][0] >= 80
    assert sum(b - a for a, b in win) + left == 270 and 0 < left < 30
    assert all(b - a <= 100 for a, b in win)
    # keyframes: fixes every 0.2 s, a 3 s gap and a 2 s tail; events at 200 Hz
    st = np.arange(2000) * 5_000_000
    fixes = np.r_[np.arange(39, 800, 40), np.arange(1399, 1600, 40)]
    k = fill_keyframe_gaps(st, fixes, -5_000_000, 1.0)
    assert set(fixes) <= set(k.tolist()) and k[-1] == 1999
    d = np.diff(np.r_[-5_000_000, st[k]]) * 1e-9
    assert d.max() <= 0.2 + 1e-9 and d.min() >= 0.15
    np.testing.assert_array_equal(fill_keyframe_gaps(st[:800], fixes[fixes < 800], -5_000_000, 1.0), fixes[fixes < 800])
    # 1 Hz fixes with +-2 ms stamp jitter: intervals just over max_gap_s are not gaps
    rng = np.random.default_rng(0)
    f1 = np.arange(199, 2000, 200)  # a fix every 1 s
    st1 = st.copy()
    st1[f1] += rng.integers(-2_000_000, 2_000_001, f1.size)
    np.testing.assert_array_equal(fill_keyframe_gaps(st1, f1, -5_000_000, 1.0), f1)
    # slow regular fixes (every 3 s) are the typical interval, not gaps
    f3 = np.arange(599, 2000, 600)
    np.testing.assert_array_equal(fill_keyframe_gaps(st, f3, -5_000_000, 1.0)[: f3.size], f3)
    # a gap before the first fix (alignment long before GNSS) is filled too
    k0 = fill_keyframe_gaps(st, np.array([999, 1039, 1079]), -5_000_000, 1.0)
    assert k0[-1] == 1999 and np.diff(np.r_[-5_000_000, st[k0]]).max() <= 200_000_000 + 1


def test_sidescan_pose3_factor_jacobian():
    """The factor on (POSE3, LANDMARK4, SWITCH) equals the SE(2) model on the pose's horizontal
    part, and its Jacobians (jacfwd through the graph's retractions) match central differences."""
    import jax.numpy as jnp

    from jaxslam.lie import se3
    from jaxslam.smoother.graph import POSE3
    from jaxslam.sonar import closures, slam
    from jaxslam.sonar.mission import sidescan_pose3_kind

    from scipy.spatial.transform import Rotation

    R = jnp.asarray(Rotation.from_euler("ZYX", [0.7, 0.05, -0.08]).as_matrix())
    T = se3.from_rt(R, jnp.array([3.0, -2.0, 0.4]))
    lm = jnp.array([8.0, 4.0, 0.6, 0.2])
    sw = jnp.array([0.8])
    prm = jnp.array([0.3, 7.5, 11.0, 0.3, 0.0])
    kind = sidescan_pose3_kind("linear")
    X = slam.se2_from_ned(np.asarray(T[:3, 3])[None], np.asarray(R)[None])[0]
    ref = 0.8 * (closures.sidescan_observation(jnp.asarray(X), lm, 11.0, jnp.array([0.3, 0.0])) - prm[:2])
    np.testing.assert_allclose(kind.residual((T, lm, sw), prm), ref, rtol=1e-12, atol=1e-12)
    assert np.linalg.norm(ref) > 0.1  # a non-trivial point

    def r(d):
        return kind.residual((POSE3.retract(T, d[:6]), lm + d[6:10], sw + d[10:]), prm)

    _, J = kind.linearize((T, lm, sw), prm)  # what the optimiser uses
    eps = 1e-6
    Jfd = np.stack([(r(eps * e) - r(-eps * e)) / (2 * eps) for e in jnp.eye(11)], axis=1)
    np.testing.assert_allclose(J, Jfd, rtol=1e-6, atol=1e-8)
    # the landmark's footprint and the switch act; the pose's vertical position does not
    assert np.abs(J[:, 6:8]).max() > 0.1 and np.abs(J[:, 10]).max() > 0.1


def test_simulate_writes_sidescan_and_outage(tmp_path):
    """``jaxslam simulate`` of the side-scan example: pings of the same motion on the configured
    topic (5 Hz from ``start_s``), no GNSS fix inside the outage, targets midway between lines
    in the truth file, and the pings' geometry is the vessel's (first bottom return at the
    transducer's altitude above the seabed)."""
    from pathlib import Path

    from jaxslam.cli.main import main
    from jaxslam.io.mcap_reader import read_mission
    from jaxslam.sonar.io_mcap import read_sidescan_mcap
    from jaxslam.sonar.swath import track_bottom

    ex = Path(__file__).resolve().parents[1] / "examples" / "survey_sss.yaml"
    out, truth = tmp_path / "sss.mcap", tmp_path / "truth.npz"
    assert main(["simulate", str(ex), "-o", str(out), "--truth", str(truth), "--duration", "150", "-q"]) == 0
    pings = read_sidescan_mcap(out, topic="/sonar/sidescan")
    t0 = 1_700_000_000_000_000_000
    t = (pings.stamp_ns - t0) * 1e-9
    assert pings.n_pings == 591 and abs(t[0] - 32.0) < 0.01 and np.allclose(np.diff(t), 0.2)
    log = read_mission(str(out), {"imu": "/imu/data", "gnss_primary": "/gnss/primary/fix", "gnss_secondary": "/gnss/secondary/fix"})
    tf = (log.gnss["primary"].stamp_ns - t0) * 1e-9
    assert tf.max() < 140.0 and tf.max() > 139.5 and log.gnss["primary"].n == log.gnss["secondary"].n
    with np.load(truth) as z:
        tb = z["sidescan_target_base_ned"]
    # 3 gaps between the 4 lines (0, 20, 40, 60 m east), 4 targets each, within the 2 m jitter
    assert tb.shape == (12, 3)
    np.testing.assert_allclose(np.sort(np.unique(np.round(tb[:, 1] / 20.0 - 0.5))), [0, 1, 2])
    assert np.all(np.abs(tb[:, 1] - (20.0 * np.floor(tb[:, 1] / 20.0) + 10.0)) <= 2.0)
    # the bottom under a 0.5 m deep transducer on a 12 m seabed (+- relief and heave)
    alt = track_bottom(pings).altitude_m
    assert abs(np.median(alt) - 11.5) < 0.5
