"""Side-scan loop closures on a dead-reckoned survey (`jaxslam.sonar.slam`, issue 6).

* Jacobians of the new point-landmark factor and of its switchable variant (linear and sigmoid
  switch) against central finite differences through the retraction (`_fd`); the residual
  against a closed-form rotation of ``l - t`` by ``-yaw``.
* Observation noise from the sonar geometry against the closed form (``sigma_along = phi r``,
  ``sigma_across = sigma_r r / g``), and the visibility gates (blind zone, range, window).
* A simulated AUV lawnmower (`sonar.sim.simulate_sidescan`: 5 lines x 60 m, 20 targets between
  the lines, each seen on 2-3 passes) dead-reckoned with an unmodelled 0.03 deg/s heading-rate
  bias and 1 % scale bias (about 3 m RMS, 7 m at the end), 53 target observations of which 4 are
  re-labelled to a wrong target.  Solved with LM on one shared graph:
  switchable constraints bring the trajectory RMSE below a third of dead reckoning's (4.4x here)
  and within 0.1 m of the oracle inliers-only solution; every wrong association is switched off
  (< 0.1; about 1e-4 here) and every correct one kept (> 0.5); plain least squares with the wrong
  associations is worse than dead reckoning itself (about 8.5 m RMS).
* The same survey pinged at 5 Hz and closed from the data itself (`jaxslam.sonar.closures`):
  rendered pings -> local maps on the dead-reckoned trajectory -> object detections -> JCBB
  across maps -> layover-aware landmark factors -> switchable LM. Associations are scored
  against truth (pairwise precision / recall), and the trajectory error against dead reckoning
  and against the plain point-landmark model on the same detections.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from _fd import assert_jacobian_matches
from jaxslam.smoother import robust_factors as rf
from jaxslam.sonar import closures as CL
from jaxslam.sonar import sim, slam


def _pose(x, y, th):
    c, s = math.cos(th), math.sin(th)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def test_landmark_factor_jacobians_and_residual():
    rng = np.random.default_rng(0)
    kinds = [slam.LANDMARK_POSE2, slam.switchable_landmark_kind("linear"), slam.switchable_landmark_kind("sigmoid")]
    for k in range(6):
        (x, y), th = rng.normal(size=2) * 20.0, rng.uniform(-np.pi, np.pi)
        X = _pose(x, y, th)
        l = np.array([x, y]) + rng.normal(size=2) * 15.0
        z = rng.normal(size=2) * 10.0
        # closed form: l - t rotated by -yaw
        c, s = math.cos(th), math.sin(th)
        d = l - np.array([x, y])
        ref = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]]) - z
        np.testing.assert_allclose(np.asarray(slam.landmark_residual(jnp.asarray(X), jnp.asarray(l), jnp.asarray(z))), ref, atol=1e-12)
        xs2 = (jnp.asarray(X), jnp.asarray(l))
        assert_jacobian_matches(kinds[0], xs2, jnp.asarray(z), atol=1e-7)
        sw = jnp.asarray([rng.uniform(-1.0, 2.0)])
        for kind in kinds[1:]:
            assert_jacobian_matches(kind, xs2 + (sw,), jnp.asarray(z), atol=1e-7)
    f, _ = rf.switch_function("sigmoid")
    r = slam.switchable_landmark_kind("sigmoid").residual((jnp.asarray(X), jnp.asarray(l), sw), jnp.asarray(z))
    np.testing.assert_allclose(np.asarray(r), float(f(sw[0])) * ref, atol=1e-12)


def test_observation_noise_from_sonar_geometry():
    spec = slam.ObservationSpec(range_resolution_m=0.05, detection_samples=2.0, along_beam_width_rad=0.01,
                                max_slant_m=30.0, min_ground_m=3.0, along_window_m=1.5, sigma_floor_m=0.0)
    X = np.stack([_pose(0.0, 0.0, 0.0), _pose(100.0, 0.0, math.pi / 2)])
    alt = np.array([8.0, 8.0])
    # seen: (1, 10) starboard and (-0.5, -20) port of pose 0; (88, 0.5) from pose 1 (heading
    # east, body y points south) 0.5 m ahead, 12 m to starboard.  Not seen: (0, 2) in the blind
    # zone, (0, 29.5) beyond 30 m slant range, (3, 10) outside the along-track window
    T = np.array([[1.0, 10.0], [-0.5, -20.0], [0.0, 2.0], [0.0, 29.5], [3.0, 10.0], [88.0, 0.5]])
    kf, tid, z, sig = slam.simulate_observations(X, alt, T, spec, np.random.default_rng(1))
    order = np.lexsort((tid, kf))
    kf, tid, z, sig = kf[order], tid[order], z[order], sig[order]
    np.testing.assert_array_equal(kf, [0, 0, 1])
    np.testing.assert_array_equal(tid, [0, 1, 5])
    g = np.array([10.0, 20.0, 12.0])
    r = np.hypot(g, 8.0)
    np.testing.assert_allclose(sig[:, 0], 0.01 * r, rtol=1e-12)
    np.testing.assert_allclose(sig[:, 1], 0.1 * r / g, rtol=1e-12)
    truth = np.array([[1.0, 10.0], [-0.5, -20.0], [0.5, 12.0]])
    assert np.all(np.abs(z - truth) < 5 * sig)


@pytest.fixture(scope="module")
def survey():
    rng = np.random.default_rng(5)
    ne = [(n, 20.0 * k + e) for k in range(4) for n, e in zip(np.linspace(5, 55, 5) + rng.uniform(-3, 3, 5), rng.uniform(4, 16, 5))]
    targets = tuple(sim.Target("cylinder", float(n), float(e), (0.5, 1.0)) for n, e in ne)
    sonar = sim.SonarSpec(n_samples=512)
    scenario = sim.SideScanScenario(
        seabed=sim.SeabedSpec(extent_n=(-35.0, 95.0), extent_e=(-35.0, 115.0), reflectivity_resolution_m=0.5),
        survey=sim.SurveySpec(n_lines=5, line_length_m=60.0, line_spacing_m=20.0, ping_rate_hz=2.0),
        sonar=sonar,
        targets=targets,
    )
    truth = sim.simulate_sidescan(scenario).truth
    obs = slam.ObservationSpec(range_resolution_m=sonar.max_range_m / sonar.n_samples, detection_samples=1.0,
                               max_slant_m=sonar.max_range_m)
    dr = slam.DeadReckoningSpec(heading_rate_bias_rad_s=math.radians(0.03), scale_bias=0.01)
    return slam.problem_from_truth(truth, every=4, dr=dr, obs=obs, n_wrong=4, seed=0)


def test_loop_closures_reduce_dead_reckoning_error(survey):
    pb = survey
    n_lines = int(pb.line.max()) + 1
    # every target re-observed on >= 2 passes (lines)
    for t in range(pb.targets_ne.shape[0]):
        assert np.unique(pb.line[pb.obs_keyframe[pb.obs_target == t]]).size >= 2
    assert pb.wrong.sum() == 4 and np.all(pb.obs_assoc[pb.wrong] != pb.obs_target[pb.wrong])

    err_dr = np.linalg.norm(pb.dead_reckoned[:, :2, 2] - pb.truth[:, :2, 2], axis=1)
    per_line = [err_dr[pb.line == k].mean() for k in range(n_lines)]
    rmse_dr = slam.position_rmse(pb.dead_reckoned, pb.truth)

    built = slam.build_graph(pb)
    res = {m: slam.solve_loop_closures(pb, m, built) for m in ("inliers", "least_squares", "switchable")}
    rmse = {m: slam.position_rmse(r.poses, pb.truth) for m, r in res.items()}
    sw = res["switchable"].switches
    lm = res["switchable"]
    lm_err = np.linalg.norm(lm.landmarks - pb.targets_ne[lm.landmark_ids], axis=1)
    dpos = slam.position_rmse(res["switchable"].poses, res["inliers"].poses)
    print(f"\ndead reckoning RMSE {rmse_dr:.2f} m (per line {np.round(per_line, 2)})")
    for m, v in rmse.items():
        print(f"{m:14s} RMSE {v:.3f} m  ({res[m].solution.result}, {res[m].solution.iterations} it)")
    print(f"switchable vs inliers-only {dpos:.3f} m RMS; landmarks {np.sqrt(np.mean(lm_err**2)):.2f} m RMS")
    print("wrong switches", np.round(sw[pb.wrong], 5), "correct min", round(float(sw[~pb.wrong].min()), 3))

    for m, r in res.items():
        assert r.solution.result == "converged", m
    # the drift is real and grows over the passes
    assert rmse_dr > 2.0
    assert per_line[-1] > 5.0 * per_line[0]
    # loop closures: >= 3x lower trajectory error than dead reckoning, close to the oracle
    assert rmse["switchable"] < rmse_dr / 3.0
    assert rmse["inliers"] < rmse_dr / 3.0
    assert dpos < 0.1
    # the wrong associations are switched off, the correct ones kept
    assert np.all(sw[pb.wrong] < 0.1)
    assert np.all(sw[~pb.wrong] > 0.5)
    # plain least squares with the wrong associations is worse than switchable and than DR
    assert rmse["least_squares"] > 3.0 * rmse["switchable"]
    assert rmse["least_squares"] > rmse_dr


# --------------------------------------------------------- loop closures from detections


def test_sidescan_landmark_factor_geometry_and_jacobians():
    """The layover-aware observation against the 3D slant-range geometry, its rho = zeta = 0
    limit against the point landmark, and the Jacobians (jacfwd) against central differences."""
    rng = np.random.default_rng(3)
    lever = np.array([0.3, -0.1])
    for k in range(6):
        (x, y), th = rng.normal(size=2) * 20.0, rng.uniform(-np.pi, np.pi)
        X = _pose(x, y, th)
        side = 1.0 if k % 2 else -1.0
        q_true = np.array([rng.normal() * 2.0, side * rng.uniform(5.0, 25.0)])  # centre, from the transducer
        zeta, rho, h = rng.uniform(0.2, 1.5), rng.uniform(0.0, 0.6), rng.uniform(5.0, 12.0)
        R = X[:2, :2]
        l = np.r_[R @ (q_true + lever) + np.array([x, y]), zeta, rho]
        # the highlight point: rho nearer across track, zeta up; its slant range mapped flat
        g_hl = abs(q_true[1]) - rho
        r = math.hypot(g_hl, h - zeta)
        want = lever + np.array([q_true[0], side * math.sqrt(r * r - h * h)])
        got = np.asarray(CL.sidescan_observation(jnp.asarray(X), jnp.asarray(l), h, jnp.asarray(lever)))
        np.testing.assert_allclose(got, want, atol=1e-10)
        l0 = l.copy()
        l0[2:] = 0.0
        z = rng.normal(size=2)
        flat = np.asarray(CL.SIDESCAN_LANDMARK.residual((jnp.asarray(X), jnp.asarray(l0)), jnp.asarray(np.r_[z, h, 0.0, 0.0])))
        np.testing.assert_allclose(flat, np.asarray(slam.landmark_residual(jnp.asarray(X), jnp.asarray(l0[:2]), jnp.asarray(z))), atol=1e-10)
        params = jnp.asarray(np.r_[z, h, lever])
        assert_jacobian_matches(CL.SIDESCAN_LANDMARK, (jnp.asarray(X), jnp.asarray(l)), params, atol=1e-6)
        sw = jnp.asarray([rng.uniform(0.0, 1.5)])
        assert_jacobian_matches(CL.switchable_sidescan_kind("linear"), (jnp.asarray(X), jnp.asarray(l), sw), params, atol=1e-6)


def test_dead_reckoning_covariance_matches_monte_carlo():
    """The propagated dead-reckoning covariance (white odometry noise + constant heading-rate and
    scale biases) against the spread of 400 simulated dead-reckoned runs of one trajectory."""
    t = np.arange(0.0, 120.0, 2.0)
    X = np.stack([_pose(1.5 * ti, 3.0 * math.sin(ti / 30.0), 0.05 * math.cos(ti / 30.0)) for ti in t])
    rng = np.random.default_rng(11)
    ends = []
    for _ in range(400):
        spec = slam.DeadReckoningSpec(heading_rate_bias_rad_s=float(rng.normal() * math.radians(0.02)), scale_bias=float(rng.normal() * 0.01))
        _, _, Xd = slam.simulate_dead_reckoning(X, t, spec, rng)
        e = Xd[-1] @ np.linalg.inv(X[-1])  # rotation part: the heading error
        dp = Xd[-1, :2, 2] - X[-1, :2, 2]  # position error (the covariance's dn, de)
        ends.append([dp[0], dp[1], math.atan2(e[1, 0], e[0, 0])])
    ends = np.array(ends)
    spec0 = slam.DeadReckoningSpec(heading_rate_bias_rad_s=0.0, scale_bias=0.0)
    _, zs, _ = slam.simulate_dead_reckoning(X, t, spec0, rng)
    C = CL.dead_reckoning_covariance(X, t, zs, heading_rate_bias_sigma=math.radians(0.02), scale_bias_sigma=0.01)[-1]
    mc = np.cov(ends.T)
    # 400 runs: sample standard deviations within ~10 %; the model is first order
    np.testing.assert_allclose(np.sqrt(np.diag(C)), np.sqrt(np.diag(mc)), rtol=0.2)
    assert abs(C[1, 2] / np.sqrt(C[1, 1] * C[2, 2]) - mc[1, 2] / np.sqrt(mc[1, 1] * mc[2, 2])) < 0.15


@pytest.fixture(scope="module")
def detected():
    rng = np.random.default_rng(5)
    ne = [(n, 20.0 * k + e) for k in range(4) for n, e in zip(np.linspace(5, 55, 5) + rng.uniform(-3, 3, 5), rng.uniform(4, 16, 5))]
    targets = tuple(sim.Target("cylinder", float(n), float(e), (0.5, 1.0)) for n, e in ne)
    scenario = sim.SideScanScenario(
        seabed=sim.SeabedSpec(extent_n=(-35.0, 95.0), extent_e=(-35.0, 115.0), reflectivity_resolution_m=0.5),
        survey=sim.SurveySpec(n_lines=5, line_length_m=60.0, line_spacing_m=20.0, ping_rate_hz=5.0),
        sonar=sim.SonarSpec(n_samples=512),
        targets=targets,
    )
    s = sim.simulate_sidescan(scenario)
    tr = s.truth
    kf = slam.keyframes(tr.poses.p_ned.shape[0], 10)
    X = slam.se2_from_ned(tr.poses.p_ned[kf], tr.poses.R_ned_frd[kf])
    t_s = (tr.poses.stamp_ns[kf] - tr.poses.stamp_ns[0]) * 1e-9
    spec = slam.DeadReckoningSpec(heading_rate_bias_rad_s=math.radians(0.03), scale_bias=0.01)
    Z, zs, Xdr = slam.simulate_dead_reckoning(X, t_s, spec, np.random.default_rng(0))
    C = CL.dead_reckoning_covariance(Xdr, t_s, zs, heading_rate_bias_sigma=math.radians(0.03), scale_bias_sigma=0.01)
    pdr = CL.dead_reckoned_ping_poses(tr.poses, kf, X, Xdr, C)
    obs = CL.observations_from_maps(s.pings, pdr, tr.mounting, kf, Xdr, CL.line_windows(tr.line))
    tgt = CL.true_targets_of(obs, pdr, tr.poses, tr.target_base_ned)  # evaluation only
    q = CL.association_quality(obs.assoc, tgt)
    pb = slam.LoopClosureProblem(X, Xdr, Z, zs, tr.line[kf], obs.keyframe, tgt, obs.assoc, obs.z, obs.sigma, q["wrong"], tr.target_base_ned[:, :2])
    return tr, kf, pb, obs, tgt, q


def test_loop_closures_from_detections(detected):
    tr, kf, pb, obs, tgt, q = detected
    n_t = tr.target_base_ned.shape[0]
    print(f"\n{obs.z.shape[0]} detections in {obs.n_maps} maps, {obs.associations_accepted} associations; "
          f"precision {q['precision']:.2f} recall {q['recall']:.2f}; {int((tgt < 0).sum())} of no target")
    # detections: most are of real targets, most targets found, most re-observations associated
    assert obs.n_maps == 5
    assert np.mean(tgt >= 0) > 0.9
    assert np.unique(tgt[tgt >= 0]).size >= 0.8 * n_t
    assert q["precision"] > 0.85 and q["recall"] > 0.8
    assert obs.associations_accepted >= 15
    rmse_dr = slam.position_rmse(pb.dead_reckoned, pb.truth)
    layover = CL.build_sidescan_graph(pb, tr.altitude_m[kf], tr.mounting.lever_arm_frd[:2])
    res = slam.solve_loop_closures(pb, "switchable", layover)
    point = slam.solve_loop_closures(pb, "switchable", slam.build_graph(pb))
    rmse, rmse_point = slam.position_rmse(res.poses, pb.truth), slam.position_rmse(point.poses, pb.truth)
    last = pb.line == pb.line.max()
    end_dr = np.linalg.norm(pb.dead_reckoned[last, :2, 2] - pb.truth[last, :2, 2], axis=1).mean()
    end = np.linalg.norm(res.poses[last, :2, 2] - pb.truth[last, :2, 2], axis=1).mean()
    print(f"RMSE dead reckoning {rmse_dr:.2f} m, layover-aware {rmse:.2f} m, point landmarks {rmse_point:.2f} m; last line {end_dr:.2f} -> {end:.2f} m")
    assert res.solution.result == "converged"
    assert rmse_dr > 2.5
    assert rmse < 0.7 * rmse_dr  # 3.35 -> 1.99 m here
    assert end < 0.65 * end_dr  # 6.0 -> 3.3 m
    # the layover bias matters: plain point landmarks on the same detections gain far less
    assert rmse < 0.8 * rmse_point
    # landmark footprints where the targets are (the associated real ones)
    ok = np.array([np.sum(pb.obs_assoc == a) >= 2 and np.all(tgt[pb.obs_assoc == a] >= 0) for a in res.landmark_ids])
    t_of = np.array([np.bincount(tgt[pb.obs_assoc == a][tgt[pb.obs_assoc == a] >= 0]).argmax() if np.any(tgt[pb.obs_assoc == a] >= 0) else -1 for a in res.landmark_ids])
    err = np.linalg.norm(res.landmarks[ok, :2] - tr.target_base_ned[t_of[ok], :2], axis=1)
    assert ok.sum() >= 10 and np.median(err) < 1.5 * rmse
