"""The filter over a log read in segments (:mod:`jaxslam.streaming`) equals the whole-mission filter.

A simulated 300 s dual-antenna mission (with an 80 s gap of the secondary antenna that empties
one segment of it) is written to MCAP, read by :func:`read_mission_segments` in 60-70 s
segments and filtered part by part from the carried state. The parts concatenated must equal
:func:`jaxslam.pipeline.run_filter` of the whole log: the same output stamps, states and
covariances (ESKF to 1e-9 m; the UKF-M to 1e-6 m, the size of the change its own chunking
makes: its covariance intervals restart at every chunk of blocks, checked here too), the same
updates attempted and accepted, the same counts. Also: AHRS yaw aiding (the decimation of the
yaw measurements continued across segments), and a first segment too short to align (merged
with the next).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxslam import pipeline, streaming
from jaxslam.config import Config, GnssConfig, ImuConfig, InitialConfig
from jaxslam.io.mcap_reader import read_mission, read_mission_segments
from jaxslam.io.mcap_writer import write_mission_mcap
from jaxslam.measurements import GnssFixes, ImuSamples

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def mission(tmp_path_factory):
    from jaxslam.sim import load_scenario, simulate_mission

    sc = load_scenario(ROOT / "examples" / "survey_sim.yaml")
    log = simulate_mission(dataclasses.replace(sc, duration_s=300.0), 3)
    sec = log.gnss["secondary"]
    t = (sec.stamp_ns - sec.stamp_ns[0]) * 1e-9
    keep = (t < 100.0) | (t > 180.0)  # the segment [120, 180) s has no secondary fix
    log = dataclasses.replace(log, gnss={
        "primary": log.gnss["primary"],
        "secondary": GnssFixes(sec.stamp_ns[keep], sec.lla[keep], sec.cov_ned[keep], sec.topic),
    })
    path = tmp_path_factory.mktemp("streaming") / "mission.mcap"
    write_mission_mcap(path, log)
    return path, log


def _compare(whole, parts, tol_p: float, tol_nis: float):
    assert len(parts) >= 4
    for a, b in zip(parts[:-1], parts[1:]):
        assert b.stamp_ns[0] > a.stamp_ns[-1]
    seg = streaming.concat_solutions(parts)
    np.testing.assert_array_equal(seg.stamp_ns, whole.stamp_ns)
    np.testing.assert_allclose(seg.p_ned, whole.p_ned, rtol=0, atol=tol_p)
    np.testing.assert_allclose(seg.v_ned, whole.v_ned, rtol=0, atol=tol_p)
    np.testing.assert_allclose(seg.q_ned_frd, whole.q_ned_frd, rtol=0, atol=tol_p)
    np.testing.assert_allclose(seg.accel_bias, whole.accel_bias, rtol=0, atol=tol_p)
    np.testing.assert_allclose(seg.P, whole.P, rtol=1e-6, atol=1e-12 * np.abs(whole.P).max())
    assert seg.sensors.keys() == whole.sensors.keys()
    for name, s in whole.sensors.items():
        t = seg.sensors[name]
        np.testing.assert_array_equal(t.stamp_ns, s.stamp_ns)
        np.testing.assert_array_equal(t.accepted, s.accepted)
        np.testing.assert_allclose(t.nis, s.nis, rtol=0, atol=tol_nis)
        assert t.n > 0
    assert seg.counts == whole.counts
    assert seg.loglik == pytest.approx(whole.loglik, rel=1e-9)
    return seg


@pytest.mark.parametrize("ftype, tol_p, tol_nis", [("eskf", 1e-9, 1e-8), ("ukfm", 1e-6, 1e-4)])
def test_segmented_filter_equals_the_whole_mission(mission, ftype, tol_p, tol_nis):
    path, _ = mission
    cfg = Config()
    whole = pipeline.run_filter(read_mission(path), cfg, filter_type=ftype, progress=False)
    parts = list(streaming.filter_segments(read_mission_segments(path, segment_s=60.0, grace_s=2.0), cfg, ftype))
    seg = _compare(whole, parts, tol_p, tol_nis)
    assert seg.counts["/gnss/secondary/fix"]["used"] > 0
    if ftype == "ukfm":  # the tolerance is the size of the filter's own chunking effect
        other = pipeline.run_filter(read_mission(path), cfg, filter_type=ftype, progress=False, chunk_blocks=256)
        d_chunk = np.abs(other.p_ned - whole.p_ned).max()
        d_seg = np.abs(seg.p_ned - whole.p_ned).max()
        assert 0.0 < d_chunk < tol_p and d_seg < max(10.0 * d_chunk, 1e-12)


def test_yaw_aiding_and_a_first_segment_too_short_to_align(mission, tmp_path, caplog):
    log = mission[1].head(120.0)
    truth = log.truth
    q = Rotation.from_matrix(truth.R_ned_frd).as_quat()[:, [3, 0, 1, 2]]
    q[::7] = np.nan  # samples without orientation: the yaw decimation counts valid ones only
    imu = ImuSamples(log.imu.stamp_ns, log.imu.gyro_frd, log.imu.accel_frd, q_ned_frd=q, topic=log.imu.topic)
    path = tmp_path / "yaw.mcap"
    write_mission_mcap(path, dataclasses.replace(log, imu=imu))
    cfg = Config(
        gnss=dataclasses.replace(GnssConfig()),
        imu=dataclasses.replace(ImuConfig(), orientation_yaw_sigma_deg=2.0, orientation_yaw_rate_hz=3.0),
        initial=dataclasses.replace(InitialConfig(), alignment_window_s=8.0),
    )
    whole = pipeline.run_filter(read_mission(path), cfg, filter_type="eskf", progress=False)
    assert whole.sensors["imu_yaw"].n > 250  # ~2.6 Hz: every 67th of the 6 in 7 valid samples
    # 5 s segments: the first cannot hold the 8 s alignment window and is merged with the next
    with caplog.at_level("INFO", logger="jaxslam.streaming"):
        parts = list(streaming.filter_segments(read_mission_segments(path, segment_s=5.0, grace_s=1.0), cfg, "eskf"))
    assert "alignment not possible on the first 5 s" in caplog.text
    assert len(parts) > 15
    _compare(whole, parts, 1e-9, 1e-8)


def test_fixed_lag_smoother_over_parts_equals_the_whole_mission(mission):
    """`smooth_parts_fixed_lag` over the filter's parts (keeping only the keyframes not yet
    reported) against `smooth_mission_fixed_lag` of the whole mission with the same window:
    the same keyframes, windows and optimum (to the 1e-13 m the filter parts differ by, grown by
    the LM iterations of 49 windows: 1e-7 m here)."""
    from jaxslam.smoother import mission as sm

    path, _ = mission
    cfg = Config()
    log = read_mission(path)
    prep = pipeline.prepare(log, cfg)
    filt = pipeline.run_filter(log, cfg, filter_type="eskf", progress=False, prep=prep)
    opts = sm.FixedLag(window=60, step=30)
    whole = sm.smooth_log(log, cfg, filt, opts, prep=prep)
    state, summary = {}, {}
    gen = streaming.filter_parts(read_mission_segments(path, segment_s=60.0, grace_s=2.0), cfg, "eskf", state=state)
    first = next(gen)

    def parts():
        yield first
        yield from gen

    out = list(sm.smooth_parts_fixed_lag(cfg, parts(), state["fs0"], opts, summary))
    assert len(out) >= 4  # reported as the parts come in, not at the end
    seg, w = streaming.concat_solutions(out), whole.solution
    np.testing.assert_array_equal(seg.stamp_ns, w.stamp_ns)
    np.testing.assert_allclose(seg.p_ned, w.p_ned, rtol=0, atol=1e-7)
    np.testing.assert_allclose(seg.v_ned, w.v_ned, rtol=0, atol=1e-7)
    np.testing.assert_allclose(seg.accel_bias, w.accel_bias, rtol=0, atol=1e-7)
    np.testing.assert_allclose(seg.P, w.P, rtol=1e-5, atol=1e-9 * np.abs(w.P).max())
    assert summary["n_keyframes"] == whole.n_keyframes == seg.stamp_ns.size
    assert summary["windows"] == whole.windows
    assert summary["cost"] == pytest.approx(whole.cost, rel=1e-9)
    assert summary["result"] == "converged"


def _assert_same_estimates(whole: Path, other: Path) -> None:
    """estimates.npz and estimates_smoothed.npz of two output folders: the same entries, floats
    to the filters' rounding (1e-6 relative, 1e-7 absolute), the rest exactly."""
    for name in ("estimates.npz", "estimates_smoothed.npz"):
        with np.load(whole / name) as a, np.load(other / name) as b:
            assert list(a.keys()) == list(b.keys())
            for k in a.keys():
                if a[k].dtype.kind == "f":
                    np.testing.assert_allclose(b[k], a[k], rtol=1e-6, atol=1e-7, err_msg=f"{name}:{k}")
                else:
                    np.testing.assert_array_equal(b[k], a[k], err_msg=f"{name}:{k}")


def test_segmented_reprocess_writes_what_the_whole_log_path_writes(mission, tmp_path):
    """``jaxslam reprocess --segment-minutes 1`` against the whole-log path on the same mission
    (ESKF, fixed-lag smoother of the same window): the same files, npz entries and values (to
    1e-7), CSV rows, Odometry messages and summary counts; a truncated log fails mid-stream
    and leaves no output folder."""
    from mcap.reader import make_reader

    from jaxslam.batch.runner import reprocess_mission
    from jaxslam.cli.main import main
    from jaxslam.io.config_file import save_config

    path, _ = mission
    base = Config()
    cfg = dataclasses.replace(
        base, filter=dataclasses.replace(base.filter, type="eskf"),
        smoother=dataclasses.replace(base.smoother, mode="fixed_lag", window_keyframes=60, step_keyframes=30))
    whole = reprocess_mission(path, tmp_path / "whole", cfg, share=True)
    assert "segmented" not in whole  # a short log is read whole by default
    save_config(cfg, tmp_path / "cfg.yaml")
    rc = main(["reprocess", str(path), "-o", str(tmp_path / "seg"), "-c", str(tmp_path / "cfg.yaml"),
               "--share", "--segment-minutes", "1", "--quiet"])
    assert rc == 0
    import json

    seg = json.loads((tmp_path / "seg" / "summary.json").read_text())
    files = sorted(p.name for p in (tmp_path / "whole").iterdir())
    assert files == sorted(p.name for p in (tmp_path / "seg").iterdir())
    _assert_same_estimates(tmp_path / "whole", tmp_path / "seg")
    for name in ("trajectory.csv", "trajectory_smoothed.csv"):
        la = (tmp_path / "whole" / name).read_text().splitlines()
        lb = (tmp_path / "seg" / name).read_text().splitlines()
        assert len(la) == len(lb) and la[0] == lb[0]
        assert [r.split(",")[1] for r in la] == [r.split(",")[1] for r in lb]  # the stamps

    def n_messages(folder):
        with open(folder / "odometry.mcap", "rb") as f:
            return sum(1 for _ in make_reader(f).iter_messages())

    assert n_messages(tmp_path / "seg") == n_messages(tmp_path / "whole") == 2 * whole["epochs"]
    assert seg["epochs"] == whole["epochs"] and seg["topics"] == whole["topics"]
    assert seg["smoother"]["keyframes"] == whole["smoother"]["keyframes"]
    assert seg["smoother"]["windows"] == whole["smoother"]["windows"]
    for role, s in whole["sensors"].items():
        assert seg["sensors"][role]["updates_used"] == s["updates_used"]
        assert seg["sensors"][role]["mean_nis"] == pytest.approx(s["mean_nis"], rel=1e-9)
    assert seg["position_sigma_m"]["horizontal"]["p95"] == pytest.approx(whole["position_sigma_m"]["horizontal"]["p95"], rel=1e-9)
    assert seg["segmented"]["segment_s"] == 60.0

    bad = tmp_path / "truncated.mcap"
    data = Path(path).read_bytes()
    bad.write_bytes(data[: int(len(data) * 0.7)])
    with pytest.raises(Exception) as err:
        reprocess_mission(bad, tmp_path / "bad", cfg, share=True, segment_s=60.0)
    assert "truncated" in str(err.value).lower() or "damaged" in str(err.value).lower()
    assert not (tmp_path / "bad").exists()
    assert not any(p.name.startswith(".bad") or p.name.startswith("bad") for p in tmp_path.iterdir())


def test_long_logs_are_segmented_automatically_when_the_results_are_the_same(mission, tmp_path, monkeypatch):
    """``reprocess_mission``'s default ``segment_s=None``: segments of ``AUTO_SEGMENT_S`` for a
    log longer than ``AUTO_SEGMENT_AFTER_S`` (from the MCAP summary) with the fixed-lag smoother
    (or none) and no side-scan topic; the whole log with the batch smoother, with a side-scan
    topic, for a short log, or when asked (``WHOLE_LOG``). Thresholds lowered for a 300 s log;
    the automatic run writes what the whole-log run writes (npz entries to 1e-7)."""
    from jaxslam.batch import runner
    from jaxslam.io.mcap_reader import DEFAULT_TOPICS

    path, log = mission
    dur = runner.log_duration_s(path)
    span = (int(log.imu.stamp_ns[-1]) - int(log.imu.stamp_ns[0])) * 1e-9
    assert dur == pytest.approx(span, abs=1.0)
    assert runner.log_duration_s(tmp_path / "missing.mcap") is None
    base = Config()
    fixed = dataclasses.replace(
        base, filter=dataclasses.replace(base.filter, type="eskf"),
        smoother=dataclasses.replace(base.smoother, mode="fixed_lag", window_keyframes=60, step_keyframes=30))
    batch = dataclasses.replace(fixed, smoother=dataclasses.replace(fixed.smoother, mode="batch"))
    with_sonar = dataclasses.replace(fixed, sonar=dataclasses.replace(fixed.sonar, topic=DEFAULT_TOPICS["imu"]))
    assert runner.auto_segment_s(path, fixed) is None  # 300 s < 2 h
    monkeypatch.setattr(runner, "AUTO_SEGMENT_AFTER_S", 200.0)
    monkeypatch.setattr(runner, "AUTO_SEGMENT_S", 60.0)
    assert runner.auto_segment_s(path, fixed) == 60.0
    assert runner.auto_segment_s(path, batch) is None
    assert runner.auto_segment_s(path, batch, smooth=False) == 60.0
    assert runner.auto_segment_s(path, with_sonar) is None

    auto = runner.reprocess_mission(path, tmp_path / "auto", fixed)
    whole = runner.reprocess_mission(path, tmp_path / "whole", fixed, segment_s=runner.WHOLE_LOG)
    assert auto["segmented"] == {"segment_s": 60.0, "report_epoch_spacing_s": 2.0, "automatic": True}
    assert "segmented" not in whole
    _assert_same_estimates(tmp_path / "whole", tmp_path / "auto")
