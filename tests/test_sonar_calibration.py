"""Sonar mounting calibration (jaxslam.sonar.calibration) on the side-scan simulator.

Seven calibration spheres (radius 0.5 m) on a seabed with relief, a 3-line lawnmower flown at two
altitudes (6 m and 10 m; two altitudes separate the along-track lever arm from pitch), a known
mounting (lever arm [0.3, 0.2, 0.4] m, rpy [1, -2, 1.5] deg).  Observations are measured on the
simulator's rendered (noise-free) echo: per ping that sees a sphere, the first sample inside a
+-1 m gate around the expected range whose intensity exceeds 4x the gate's background (the
leading edge of the highlight), minus half a sample, plus N(0, 2 cm) range noise.  The gate (the
association of echoes with targets) comes from the true geometry; the range values do not.

The last two tests use no truth but the trajectory and the bathymetry: the noisy rendered pings
(speckle, additive noise) of the two surveys go through the whole chain of
:func:`jaxslam.sonar.calibration.calibrate_surveys` (local maps with a zero mounting, object
detection, JCBB, merging across surveys, leading edges measured in the raw pings, fit, second
round with the corrected mounting), in the library and through ``jaxslam calibrate --what
sonar-mounting``.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

import jaxslam  # noqa: F401  (float64)
from jaxslam.sonar import calibration as C
from jaxslam.sonar import sim
from jaxslam.sonar.types import PingPoses, SonarMounting

RAD = 0.5
N_SAMPLES, MAX_RANGE = 512, 24.0
TRUE = SonarMounting(np.array([0.3, 0.2, 0.4]), np.radians([1.0, -2.0, 1.5]))
SPHERES = [(5, 6), (10, 12), (16, 8), (20, 14), (7, 26), (14, 31), (19, 28)]


def _observe(altitude, rng):
    survey = sim.SurveySpec(n_lines=3, line_length_m=25.0, line_spacing_m=20.0, altitude_m=altitude)
    targets = tuple(sim.Target("sphere", n, e, (RAD,)) for n, e in SPHERES)
    scenario = sim.SideScanScenario(
        survey=survey, mounting=TRUE, targets=targets, sonar=sim.SonarSpec(n_samples=N_SAMPLES, max_range_m=MAX_RANGE)
    )
    tr = sim.simulate_sidescan(scenario).truth
    P, R = tr.poses.p_ned, tr.poses.R_ned_frd
    centres = tr.target_base_ned - np.array([0.0, 0.0, RAD])
    f = jax.vmap(C.predicted_range, in_axes=(0, 0, None, None, None, None))
    dr = MAX_RANGE / N_SAMPLES
    rr = (np.arange(N_SAMPLES) + 0.5) * dr
    rows, err = [], []
    for t in range(len(targets)):
        rp, u = (np.asarray(a) for a in f(jnp.asarray(P), jnp.asarray(R), jnp.asarray(TRUE.lever_arm_frd), jnp.asarray(TRUE.rpy_rad), jnp.asarray(centres[t]), RAD))
        for i in np.nonzero(np.abs(u) < RAD)[0]:
            side = 1.0 if (tr.R_ned_sonar[i].T @ (centres[t] - tr.p_sonar[i]))[1] > 0 else -1.0
            e = tr.echo_free[1 if side > 0 else 0, i]
            j0, j1 = int((rp[i] - 1.0) / dr), int((rp[i] + 1.0) / dr)
            if j0 < 0 or j1 > N_SAMPLES:
                continue
            bg = np.median(e[j0 : j0 + int(0.5 / dr)])
            hit = np.nonzero(e[j0:j1] > 4.0 * bg)[0]
            if bg <= 0 or hit.size == 0:
                continue
            r = rr[j0 + hit[0]] - 0.5 * dr
            rows.append((i, side, r, t))
            err.append(r - rp[i])
    return tr, np.array(rows), np.array(err)


@pytest.fixture(scope="module")
def problem():
    rng = np.random.default_rng(1)
    runs = [_observe(a, rng) for a in (6.0, 10.0)]
    P = np.concatenate([r[0].poses.p_ned for r in runs])
    R = np.concatenate([r[0].poses.R_ned_frd for r in runs])
    first = runs[0][1].shape[0]
    rows = np.concatenate([runs[0][1], runs[1][1] + np.array([runs[0][0].poses.p_ned.shape[0], 0, 0, 0])])
    sig = float(np.hypot(0.02, (MAX_RANGE / N_SAMPLES) / np.sqrt(12.0)))
    obs = C.TargetObservations(
        rows[:, 0].astype(int), rows[:, 1], rows[:, 2] + 0.02 * rng.standard_normal(rows.shape[0]),
        rows[:, 3].astype(int), np.full(len(SPHERES), RAD), np.full(len(SPHERES), RAD), sig,
    )  # fmt: skip
    tr = runs[0][0]
    poses = PingPoses(np.arange(P.shape[0]), tr.poses.origin_lla, P, R)
    return tr, poses, obs, np.concatenate([runs[0][2], runs[1][2]]), first


def test_leading_edge_matches_closed_form(problem):
    """The detected leading edges agree with eq. (C1) at the true mounting within one sample
    (the model the calibration fits is the simulator's geometry)."""
    _, _, obs, err, _ = problem
    dr = MAX_RANGE / N_SAMPLES
    assert obs.ping.size > 150
    assert np.median(np.abs(err)) < 0.5 * dr
    assert np.mean(np.abs(err) < dr) > 0.9


def test_mounting_recovered_from_zero(problem):
    tr, poses, obs, _, _ = problem
    out = C.calibrate_mounting(poses, obs, tr.seabed.bathymetry, SonarMounting())
    truth = dict(zip(C.MOUNTING_NAMES, np.concatenate([TRUE.lever_arm_frd, TRUE.rpy_rad])))
    assert out["result"] == "converged"
    observable = {k for k, v in out["observable"].items() if v}
    assert observable == {"lever_x", "lever_y", "lever_z", "pitch", "yaw"}
    for k in observable:
        err = out["values"][k] - truth[k]
        tol = 0.05 if k.startswith("lever") else np.radians(0.2)
        assert abs(err) < tol, (k, err)
        assert abs(err) < 3.0 * out["sigma"][k], (k, err, out["sigma"][k])
    # roll turns the fan inside its own plane: no range information, flagged, left at the start
    assert not out["observable"]["roll"]
    assert out["values"]["roll"] == pytest.approx(0.0, abs=1e-9)
    assert out["sigma"]["roll"] == pytest.approx(np.radians(10.0), rel=1e-3)
    assert out["null_directions"].shape == (1, 6)
    assert abs(out["null_directions"][0, 3]) == pytest.approx(1.0, abs=1e-6)
    # targets found at their true footprint centres
    assert np.max(np.abs(out["targets_ne"] - tr.target_base_ned[:, :2])) < 0.05
    assert out["n_rejected"] < 0.03 * out["n_observations"]


# ------------------------------------------------------------- from detections, no truth


@pytest.fixture(scope="module")
def surveys():
    out = []
    for alt in (6.0, 10.0):
        survey = sim.SurveySpec(n_lines=3, line_length_m=25.0, line_spacing_m=20.0, altitude_m=alt, roll_amp_rad=np.radians(2.0))
        targets = tuple(sim.Target("sphere", n, e, (RAD,)) for n, e in SPHERES)
        sonar = sim.SonarSpec(n_samples=N_SAMPLES, max_range_m=MAX_RANGE)
        out.append(sim.simulate_sidescan(sim.SideScanScenario(survey=survey, mounting=TRUE, targets=targets, sonar=sonar, seed=0)))
    return out


def _check_mounting(values, sigma, observable, tol_sigma=3.0):
    """Lever arm within 5 cm, pitch, yaw and roll within 0.2 deg, all within 3 sigma. The roll
    comes from the intensities: on these surveys the outer lines' swaths overlap (lines 20 m apart,
    24 m range) and the two surveys see the same seabed at two altitudes, so cells seen on two
    passes make the roll observable to ~0.05 deg (roll_from_overlap) where the beam-pattern ratio
    alone gave ~1 deg."""
    truth = dict(zip(C.MOUNTING_NAMES, np.concatenate([TRUE.lever_arm_frd, TRUE.rpy_rad])))
    assert {k for k, v in observable.items() if v} == {"lever_x", "lever_y", "lever_z", "roll", "pitch", "yaw"}
    for k in ("lever_x", "lever_y", "lever_z", "roll", "pitch", "yaw"):
        err = values[k] - truth[k]
        assert abs(err) < (0.05 if k.startswith("lever") else np.radians(0.2)), (k, err)
        slack = 0.005 if k.startswith("lever") else np.radians(0.05)  # model error: 5 mm / 0.05 deg
        assert abs(err) < tol_sigma * sigma[k] + slack, (k, err, sigma[k])
    assert np.radians(0.02) < sigma["roll"] < np.radians(0.15)


def test_mounting_recovered_from_detections(surveys):
    """Lever arm within 5 cm and pitch / yaw / roll within 0.2 deg from a zero initial mounting (off
    by 0.3-0.4 m and 1-2 deg), with associations, ranges and intensities found in the data."""
    out = C.calibrate_surveys([(s.pings, s.truth.poses) for s in surveys], surveys[0].truth.seabed.bathymetry, SonarMounting(), radius_m=RAD)
    assert out["result"] == "converged"
    _check_mounting(out["values"], out["sigma"], out["observable"])
    # the roll comes from the intensities (the ranges cannot see it): value and sigma are theirs,
    # the overlap estimate's with the two beam-pattern ones (about 1 deg each) barely weighing
    ri = out["roll_from_intensity"]
    assert ri["observable"] and ri["method"] == "overlap+beam_pattern"
    assert ri["overlap"]["observable"] and ri["overlap"]["n_cells"] > 500 and len(ri["beam_pattern"]) == 2
    assert out["values"]["roll"] == pytest.approx(ri["roll"], abs=np.radians(0.01))
    assert out["sigma"]["roll"] == pytest.approx(ri["sigma"], rel=0.05)
    assert ri["sigma"] == pytest.approx(ri["overlap"]["sigma"], rel=0.1)
    assert all(b["sigma"] > 3.0 * ri["overlap"]["sigma"] for b in ri["beam_pattern"] if b["observable"])
    # the targets used are real spheres, found within 5 cm; at least 5 of the 7 were usable
    assert out["targets_used"] >= 5
    d = np.linalg.norm(out["targets_ne"][:, None, :] - np.array(SPHERES, float)[None], axis=2)
    assert np.max(d.min(axis=1)) < 0.05
    assert np.unique(d.argmin(axis=1)).size == out["targets_used"]  # no sphere fitted twice
    assert out["n_observations"] > 80
    assert out["n_rejected"] < 0.05 * out["n_observations"]
    # the range residuals are what the detector's sigma says (chi2 / dof about 1 or below)
    assert 0.2 < out["chi2"] / out["dof"] < 1.5
    assert out["rms_residual_m"] < 0.04


def test_calibrate_cli_sonar_mounting(surveys, tmp_path):
    """``jaxslam calibrate --what sonar-mounting`` on the surveys written as ROS 2 MCAP with their
    trajectories as estimates.npz and the bathymetry grid: the written configuration loads and
    holds the mounting, the report its 1-sigma and observability."""
    from jaxslam.cli.main import main
    from jaxslam.io.config_file import load_config
    from jaxslam.lie import so3
    from jaxslam.sonar.io_mcap import write_sidescan_mcap

    args = []
    for k, s in enumerate(surveys):
        tr = s.truth.poses
        write_sidescan_mcap(tmp_path / f"pass{k}.mcap", s.pings)
        q = np.stack([np.asarray(so3.to_quat(R)) for R in tr.R_ned_frd])
        np.savez(tmp_path / f"nav{k}.npz", stamp_ns=tr.stamp_ns, origin_lla=tr.origin_lla, p_ned=tr.p_ned, q_ned_frd=q)
        args += ["--nav", str(tmp_path / f"nav{k}.npz")]
    b = surveys[0].truth.seabed.bathymetry
    np.savez(tmp_path / "bathy.npz", depth_m=b.depth_m, origin_ne=b.origin_ne, spacing_m=b.spacing_m)
    (tmp_path / "cfg.yaml").write_text("sonar:\n  resolution_m: 0.05\n  mounting_rpy_deg: [0.5, 0.0, 0.0]\n")
    out = tmp_path / "cal.yaml"
    rc = main(["-q", "calibrate", str(tmp_path / "pass0.mcap"), str(tmp_path / "pass1.mcap"), "--what", "sonar-mounting",
               "-c", str(tmp_path / "cfg.yaml"), "--target-radius", str(RAD), "--bathymetry", str(tmp_path / "bathy.npz"),
               "-o", str(out), *args])  # fmt: skip
    assert rc == 0
    cfg = load_config(out)
    rep = json.loads((tmp_path / "sonar_mounting_report.json").read_text())
    assert rep["result"] == "converged"
    _check_mounting(rep["values"], rep["sigma"], rep["observable"])
    np.testing.assert_allclose(cfg.sonar.lever_arm_frd, TRUE.lever_arm_frd, atol=0.05)
    np.testing.assert_allclose(cfg.sonar.mounting_rpy_deg[1:], np.degrees(TRUE.rpy_rad[1:]), atol=0.2)
    # roll from the intensities (written with its sigma; from 0.5 deg in the given configuration)
    assert cfg.sonar.mounting_rpy_deg[0] == pytest.approx(np.degrees(rep["values"]["roll"]), abs=1e-5)
    assert abs(cfg.sonar.mounting_rpy_deg[0] - np.degrees(TRUE.rpy_rad[0])) < 0.2
    assert rep["roll_from_intensity"]["observable"] and rep["roll_from_intensity"]["overlap"]["observable"]
    head = out.read_text().splitlines()[:8]
    assert any("sonar.roll" in h and "from the intensities: overlap" in h for h in head)
    assert rep["inputs"][str(tmp_path / "pass0.mcap")]["navigation"].endswith("nav0.npz")
    assert len(rep["covariance"]) == 6 and rep["targets_used"] >= 5
    assert yaml.safe_load(out.read_text())["sonar"]["resolution_m"] == 0.05


def test_calibrate_cli_sonar_mounting_bad_input(tmp_path):
    from jaxslam.cli.main import main

    p = tmp_path / "x.mcap"
    p.write_bytes(b"not an mcap")
    cfg = tmp_path / "c.yaml"
    cfg.write_text("sonar:\n  resolution_m: 0.05\n")
    base = ["-q", "calibrate", str(p), "--what", "sonar-mounting", "-c", str(cfg), "-o", str(tmp_path / "o.yaml")]
    assert main(base + ["--nav", "a.npz", "--nav", "b.npz"]) == 2  # two --nav for one file
    assert main(["-q", "calibrate", str(p), "--what", "sonar-mounting,biases", "-o", str(tmp_path / "o.yaml")]) == 2
    assert main(base + ["--seabed-depth", "20", "--bathymetry", "g.npz"]) == 2
    assert main(base) == 2  # unreadable sonar file
    assert not (tmp_path / "o.yaml").exists() and not (tmp_path / "sonar_mounting_report.json").exists()


# ------------------------------------------------------------ roll from the intensities


def _rolling_survey(texture, roll_amp_deg, seed=0, spacing=20.0, n_lines=3, length=60.0):
    survey = sim.SurveySpec(n_lines=n_lines, line_length_m=length, line_spacing_m=spacing, altitude_m=8.0, roll_amp_rad=np.radians(roll_amp_deg))
    seabed = sim.SeabedSpec(texture_contrast=texture)
    sc = sim.SideScanScenario(survey=survey, mounting=TRUE, targets=(), seabed=seabed, sonar=sim.SonarSpec(n_samples=N_SAMPLES, max_range_m=MAX_RANGE), seed=seed)
    return sim.simulate_sidescan(sc)


def test_roll_from_beam_pattern():
    """The mounting roll (1 deg) from the channels' intensity ratio while the vehicle rolls
    (3 deg waves), with an unknown beam pattern, over the relief of a known bathymetry. On a
    uniform seabed the estimator is unbiased to 0.15 deg; on the textured seabed (log-normal,
    contrast 0.4, 1.5 m scale) the texture is the noise: its jackknife 1-sigma covers the error
    and shrinks with the surveyed area (about 1 deg for these 180 m of line; 0.2 deg would need
    about 25 times more). Without roll motion the roll is reported unobservable."""
    # conditioned on the other mounting parameters (calibrate_surveys estimates the roll after a
    # first range fit): an error of 0.4 m in the vertical lever arm biases it by about 0.1 deg
    start = SonarMounting(TRUE.lever_arm_frd, np.array([0.0, TRUE.rpy_rad[1], TRUE.rpy_rad[2]]))
    s = _rolling_survey(0.0, 3.0)
    out = C.roll_from_beam_pattern(s.pings, s.truth.poses, start, s.truth.seabed.bathymetry)
    assert out["observable"] and out["vehicle_roll_std"] > np.radians(1.5)
    assert abs(out["roll"] - TRUE.rpy_rad[0]) < np.radians(0.15), np.degrees(out["roll"])
    assert out["sigma"] < np.radians(0.2)
    s = _rolling_survey(0.4, 3.0)
    out = C.roll_from_beam_pattern(s.pings, s.truth.poses, start, s.truth.seabed.bathymetry)
    err = out["roll"] - TRUE.rpy_rad[0]
    assert out["observable"] and np.radians(0.2) < out["sigma"] < np.radians(2.0)
    assert abs(err) < 3.0 * out["sigma"], (np.degrees(err), np.degrees(out["sigma"]))
    s = _rolling_survey(0.4, 0.0)
    out = C.roll_from_beam_pattern(s.pings, s.truth.poses, start, s.truth.seabed.bathymetry)
    assert not out["observable"] and np.isnan(out["roll"])


def test_roll_from_overlap():
    """The mounting roll (1 deg) from seabed cells seen on two passes, on a plain lawnmower: three
    40 m lines 20 m apart (24 m range, adjacent swaths overlapping), the textured seabed, the
    vehicle *not* rolling (the beam-pattern ratio then sees nothing). The reflectivity cancels cell
    by cell; same-channel pairs of adjacent lines give the beam pattern's shape about -rho
    (starboard) and +rho (port), the outer lines' opposite-channel strip ties them: within 0.2 deg
    and 3 jackknife sigma (about 0.08 deg). One line has no cell seen twice."""
    start = SonarMounting(TRUE.lever_arm_frd, np.array([0.0, TRUE.rpy_rad[1], TRUE.rpy_rad[2]]))
    s = _rolling_survey(0.4, 0.0, length=40.0)
    bathy = s.truth.seabed.bathymetry
    out = C.roll_from_overlap([(s.pings, s.truth.poses)], start, bathy)
    err = out["roll"] - TRUE.rpy_rad[0]
    assert out["observable"] and out["n_cells"] > 4000 and out["n_cells_both_sides"] > 500 and out["n_pairs"] > 100_000
    assert abs(err) < np.radians(0.2), np.degrees(out["roll"])
    assert np.radians(0.02) < out["sigma"] < np.radians(0.15)
    assert abs(err) < 3.0 * out["sigma"], (np.degrees(err), np.degrees(out["sigma"]))
    # the residual is the speckle of bin means (~0.39 in log intensity), not the texture (0.4 more)
    assert 0.3 < out["rms"] < 0.5
    assert not C.roll_from_beam_pattern(s.pings, s.truth.poses, start, bathy)["observable"]
    # calibrate_surveys' combined estimate: here the overlap alone is observable
    comb = C._roll_from_intensity("intensity", [(s.pings, s.truth.poses)], start, bathy, [None])
    assert comb["method"] == "overlap" and comb["roll"] == pytest.approx(out["roll"], abs=1e-12)
    # opposite-channel pairs only: the outer lines' narrow strip, seen from both sides at nearly
    # the same depression, cannot separate the beam pattern from the roll: flagged, not a number
    cross = C.roll_from_overlap([(s.pings, s.truth.poses)], start, bathy, same_side=False)
    assert cross["n_cells_both_sides"] == out["n_cells_both_sides"] and not cross["observable"] and np.isnan(cross["roll"])
    one = _rolling_survey(0.4, 0.0, n_lines=1, length=20.0)
    got = C.roll_from_overlap([(one.pings, one.truth.poses)], start, one.truth.seabed.bathymetry)
    assert not got["observable"] and got["n_cells"] == 0 and np.isnan(got["roll"])


def test_roll_from_overlap_monte_carlo():
    """Five lawnmowers over five seabeds (as above): the estimates' mean within 0.1 deg of the
    truth, none off by 0.2 deg, and their spread not above 1.5x the mean jackknife sigma (10 runs
    measured: mean 0.967 deg, spread 0.052 deg, mean sigma 0.087 deg - the jackknife is
    conservative)."""
    start = SonarMounting(TRUE.lever_arm_frd, np.array([0.0, TRUE.rpy_rad[1], TRUE.rpy_rad[2]]))
    rolls, sigmas = [], []
    for seed in range(1, 6):
        s = _rolling_survey(0.4, 0.0, length=40.0, seed=seed)
        out = C.roll_from_overlap([(s.pings, s.truth.poses)], start, s.truth.seabed.bathymetry)
        rolls.append(out["roll"])
        sigmas.append(out["sigma"])
    err = np.degrees(np.array(rolls) - TRUE.rpy_rad[0])
    assert abs(err.mean()) < 0.1 and np.max(np.abs(err)) < 0.2, err
    assert np.std(err, ddof=1) < 1.5 * np.degrees(np.mean(sigmas)), (err, np.degrees(sigmas))


@pytest.mark.parametrize("seed", range(5))
def test_cell_pair_helpers_match_brute_force(seed):
    """The pair enumerations of roll_from_overlap against double loops: every pair of a cell
    (i != j, far enough apart in time) once when uncapped; capped, only valid pairs, at most the
    cap per cell."""
    rng = np.random.default_rng(seed)
    key = rng.integers(-3, 4, 60) * (1 << 33) + rng.integers(-2, 3, 60)
    t = rng.uniform(0.0, 100.0, 60)
    i, j = C._pairs_within(key, t, 10.0, 10**9, np.random.default_rng(0))
    got = sorted((min(a, b), max(a, b)) for a, b in zip(i, j))
    want = sorted((a, b) for a in range(60) for b in range(a + 1, 60) if key[a] == key[b] and abs(t[a] - t[b]) > 10.0)
    assert got == want
    i, j = C._pairs_within(key, t, 10.0, 3, np.random.default_rng(1))
    assert np.all(key[i] == key[j]) and np.all(i != j) and np.all(np.abs(t[i] - t[j]) > 10.0)
    assert np.max(np.unique(key[i], return_counts=True)[1], initial=0) <= 3
    ks, kp = key[:30], key[30:]
    i, j, n = C._cell_pairs(ks, kp, 10**9, np.random.default_rng(0))
    assert sorted(zip(i, j)) == sorted((a, b) for a in range(30) for b in range(30) if ks[a] == kp[b])
    assert n == np.intersect1d(ks, kp).size
    i, j, _ = C._cell_pairs(ks, kp, 2, np.random.default_rng(1))
    assert np.all(ks[i] == kp[j]) and np.max(np.unique(ks[i], return_counts=True)[1], initial=0) <= 2


def test_calibrate_surveys_rejects_unknown_roll_method():
    with pytest.raises(ValueError, match="roll: one of"):
        C.calibrate_surveys([], 10.0, roll="ratio")
