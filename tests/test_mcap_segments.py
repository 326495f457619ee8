"""The segmented MCAP reader (:func:`jaxslam.io.mcap_reader.read_mission_segments`).

Reading a log one time segment at a time (memory bounded by a segment) must give what the
whole-file reader gives: the segments' samples and fixes concatenated equal to
:func:`read_mission`'s arrays bit for bit, their counts adding up to its counts, also with every
repairable fault (duplicates, re-ordered messages across a segment boundary, NO_FIX, unknown
covariances, gaps), and every corruption of ``test_fuzz_reader`` raising the same kind of
InputError. Its own failure mode (a message arriving more than ``grace_s`` of stamps after its
segment was handed over) is a clear error, not a drop.
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from jaxslam.io.errors import InputError
from jaxslam.io.mcap_reader import add_counts, read_mission, read_mission_segments
from test_fuzz_reader import FIX1, FIX2, IMU, ORIGIN, _corruptions, _idx, _messages, _repaired, _write

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def base():
    from jaxslam.sim import load_scenario, simulate_mission

    sc = load_scenario(ROOT / "examples" / "survey_sim.yaml")
    log = simulate_mission(dataclasses.replace(sc, duration_s=50.0, static_s=15.0), 11)
    return _messages(log)


def _stamp_of(msg) -> int:
    st = msg[2]["header"]["stamp"]
    return st["sec"] * 10**9 + st["nanosec"]


def _assert_same_as_whole(path, segment_s: float, grace_s: float = 1.0) -> list:
    whole = read_mission(path)
    segs = list(read_mission_segments(path, segment_s=segment_s, grace_s=grace_s))
    assert len(segs) >= 3
    imu_cat = lambda f: np.concatenate([getattr(s.imu, f) for s in segs])  # noqa: E731
    for f in ("stamp_ns", "gyro_frd", "accel_frd"):
        np.testing.assert_array_equal(imu_cat(f), getattr(whole.imu, f))
    for role, fx in whole.gnss.items():
        parts = [s.gnss[role] for s in segs if role in s.gnss]
        for f in ("stamp_ns", "lla", "cov_ned"):
            np.testing.assert_array_equal(np.concatenate([getattr(p, f) for p in parts]), getattr(fx, f))
    total = {}
    for s in segs:
        total = add_counts(total, s.counts)
        assert np.array_equal(s.origin_lla, ORIGIN)
        # each segment is in time order and within its own span
        assert np.all(np.diff(s.imu.stamp_ns) > 0)
    assert total == whole.counts
    return segs


def test_segments_equal_the_whole_read_with_every_repair(base, tmp_path):
    rep, expect = _repaired(base, tmp_path)
    # a boundary exactly at the stamp of an IMU message swapped with its predecessor: the late
    # one arrives after a message of the next segment and must still land in its own segment
    imu = _idx(base, IMU)
    t0 = _stamp_of(base[imu[0]])
    moved = base[imu[7000] + 1]  # _repaired swaps it with imu[7000]
    assert moved[0] == IMU
    t_b = _stamp_of(moved)
    k = next(k for k in range(3, 50) if (t_b - t0) % k == 0)
    segs = _assert_same_as_whole(rep, segment_s=(t_b - t0) / k / 1e9)  # boundary k at t_b
    assert any(int(s.imu.stamp_ns[0]) == t_b for s in segs)
    whole = read_mission(rep)
    assert whole.counts[IMU]["reordered"] == expect["reordered"] == 3
    assert whole.counts[IMU]["duplicates_dropped"] == expect["duplicates_dropped"] == 5
    assert whole.counts[FIX1]["skipped_no_fix"] == expect["no_fix"] == 10


@pytest.mark.parametrize("segment_s", [0.37, 4.0, 11.0])
def test_segment_lengths(base, tmp_path, segment_s):
    path = _write(tmp_path / "good.mcap", base)
    segs = _assert_same_as_whole(path, segment_s)
    spans = [int(s.imu.stamp_ns[-1] - s.imu.stamp_ns[0]) for s in segs]
    assert max(spans) < segment_s * 1e9  # each segment within one segment length


def test_every_corruption_fails_as_the_whole_read(base, tmp_path):
    files = _corruptions(base, tmp_path)
    for name, path in files.items():
        try:
            whole = read_mission(path)
        except InputError as e:
            with pytest.raises(InputError) as seg_err:
                for _ in read_mission_segments(path, segment_s=4.0, grace_s=1.0):
                    pass
            assert seg_err.value.kind == e.kind, (name, seg_err.value, e)
            assert str(path) in str(seg_err.value)
        else:  # read fine (a clock jump is caught downstream): the segments equal it
            assert name == "clock_jump", name
            assert whole.imu.n > 0
            _assert_same_as_whole(path, 4.0)


def test_message_later_than_the_grace_is_a_clear_error(base, tmp_path):
    # the GNSS messages written 3 s late in the file (a recorder that buffers them): each topic
    # is in order, so the whole-file read accepts it; segments handed over 1 s after their end
    # have lost fixes that arrive later -> an error naming the topic; with 5 s of grace: equal
    late = sorted(copy.deepcopy(base), key=lambda m: _stamp_of(m) + (3 * 10**9 if m[0] != IMU else 0))
    path = _write(tmp_path / "late.mcap", late)
    read_mission(path)
    with pytest.raises(InputError) as err:
        for _ in read_mission_segments(path, segment_s=4.0, grace_s=1.0):
            pass
    assert err.value.kind == "time"
    assert err.value.topic in (FIX1, FIX2)
    assert "handed over" in str(err.value) and "grace" in str(err.value)
    _assert_same_as_whole(path, 4.0, grace_s=5.0)


def test_bad_arguments(base, tmp_path):
    path = _write(tmp_path / "good.mcap", base)
    with pytest.raises(ValueError, match="segment_s"):
        next(read_mission_segments(path, segment_s=0.0))


def test_no_fix_with_a_wild_stamp_does_not_hand_segments_over_early(base, tmp_path):
    # a NO_FIX fix stamped 100 s ahead (never order-checked by the whole-file read, just
    # skipped and counted) must not move the segments' hand-over
    msgs = copy.deepcopy(base)
    fix1 = _idx(msgs, FIX1)
    m = msgs[fix1[40]][2]
    m["status"]["status"] = -1
    st = m["header"]["stamp"]
    m["header"]["stamp"] = {"sec": st["sec"] + 100, "nanosec": st["nanosec"]}
    path = _write(tmp_path / "wild_no_fix.mcap", msgs)
    segs = _assert_same_as_whole(path, 4.0)
    assert sum(s.counts[FIX1]["skipped_no_fix"] for s in segs) == 1


def test_origin_metadata_after_the_first_segment_is_an_error(base, tmp_path):
    import json

    from mcap_ros2.writer import Writer as Ros2Writer

    from jaxslam.io import ros_msgs

    path = tmp_path / "late_metadata.mcap"
    with open(path, "wb") as f:
        w = Ros2Writer(f, chunk_size=64 * 1024)
        schemas = {}
        for topic, name, msg in base:
            if name not in schemas:
                schemas[name] = w.register_msgdef(name, ros_msgs.MSGDEFS[name])
            t = _stamp_of((topic, name, msg))
            w.write_message(topic, schemas[name], msg, log_time=t, publish_time=t)
        w.add_metadata(ros_msgs.MISSION_METADATA, {"origin_lla": json.dumps(ORIGIN)})
        w.finish()
    assert np.array_equal(read_mission(path).origin_lla, ORIGIN)
    with pytest.raises(InputError, match="after the first segment"):
        for _ in read_mission_segments(path, segment_s=4.0, grace_s=1.0):
            pass
