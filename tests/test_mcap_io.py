"""MCAP writing and reading: round trips, ROS frame conventions checked against scipy, real log."""

from __future__ import annotations

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

from conftest import require_file
from jaxslam.io import mcap_reader, mcap_writer
from jaxslam.io.mcap_reader import read_mission
from jaxslam.io.mcap_writer import write_mission_mcap, write_odometry_mcap
from jaxslam.measurements import GnssFixes, ImuSamples, MissionLog

T0 = 1_700_000_000_123_456_789
# independent statement of the ROS conventions (REP 103): NED <- ENU and FRD <- FLU
T_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
D_FRD_FLU = np.diag([1.0, -1.0, -1.0])


def _R(q_wxyz: np.ndarray) -> np.ndarray:
    """(N, 4) w,x,y,z -> (N, 3, 3) with scipy (scalar-last convention)."""
    return Rotation.from_quat(np.roll(q_wxyz, -1, axis=-1)).as_matrix()


def _decode_all(path):
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, msg in r.iter_decoded_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((schema, channel, message, msg))
    return out


def _synthetic_log(seed: int = 0) -> MissionLog:
    """3 s of 100 Hz IMU with partial AHRS orientation, two antennas at 5 Hz (full, diagonal and
    unknown covariances)."""
    rng = np.random.default_rng(seed)
    n = 300
    st = T0 + np.arange(n, dtype=np.int64) * 10_000_000
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[::7] = np.nan  # samples without orientation
    imu = ImuSamples(
        stamp_ns=st,
        gyro_frd=rng.normal(scale=0.3, size=(n, 3)),
        accel_frd=rng.normal(size=(n, 3)) + np.array([0.0, 0.0, -9.81]),
        q_ned_frd=q,
    )
    gnss = {}
    for k, role in enumerate(["primary", "secondary"]):
        m = 15
        sg = T0 + 3_000_000 * k + np.arange(m, dtype=np.int64) * 200_000_000
        lla = np.stack(
            [
                59.3 + rng.uniform(-1e-4, 1e-4, m),
                18.07 + rng.uniform(-1e-4, 1e-4, m),
                rng.uniform(-5.0, 30.0, m),
            ],
            axis=1,
        )
        A = rng.normal(size=(m, 3, 3))
        cov = A @ np.swapaxes(A, 1, 2) + 0.01 * np.eye(3)
        cov[1::3] = np.diag([0.04, 0.09, 0.25])  # diagonal ones
        cov[2::5] = np.nan  # unknown covariance
        gnss[role] = GnssFixes(sg, lla, cov, f"/gnss/{role}/fix")
    return MissionLog(
        source="synthetic", imu=imu, gnss=gnss, origin_lla=np.array([59.3, 18.07, 12.5])
    )


@pytest.mark.parametrize("fast", [True, False])
def test_mission_round_trip(tmp_path, monkeypatch, fast):
    monkeypatch.setattr(mcap_reader, "_FAST_CDR", fast)
    log = _synthetic_log()
    path = write_mission_mcap(tmp_path / "mission.mcap", log)
    assert not (tmp_path / "mission.mcap.tmp").exists()
    back = read_mission(path)

    np.testing.assert_array_equal(back.imu.stamp_ns, log.imu.stamp_ns)
    np.testing.assert_allclose(back.imu.gyro_frd, log.imu.gyro_frd, rtol=0, atol=1e-12)
    np.testing.assert_allclose(back.imu.accel_frd, log.imu.accel_frd, rtol=0, atol=1e-12)
    q_in, q_out = log.imu.q_ned_frd, back.imu.q_ned_frd
    has = np.isfinite(q_in[:, 0])
    assert np.array_equal(np.isfinite(q_out[:, 0]), has)
    sign = np.sign(np.sum(q_in[has] * q_out[has], axis=1))[:, None]  # q and -q are one rotation
    np.testing.assert_allclose(q_out[has], sign * q_in[has], rtol=0, atol=1e-12)
    assert np.all(q_out[has, 0] >= 0.0)
    for role in ["primary", "secondary"]:
        a, b = log.gnss[role], back.gnss[role]
        np.testing.assert_array_equal(b.stamp_ns, a.stamp_ns)
        np.testing.assert_allclose(b.lla, a.lla, rtol=0, atol=1e-12)
        known = np.all(np.isfinite(a.cov_ned), axis=(1, 2))
        assert np.all(np.isnan(b.cov_ned[~known]))
        np.testing.assert_allclose(b.cov_ned[known], a.cov_ned[known], rtol=0, atol=1e-12)
    np.testing.assert_allclose(back.origin_lla, log.origin_lla, rtol=0, atol=0)
    c = back.counts
    assert c["/imu/data"] == {
        "read": 300, "used": 300, "duplicates_dropped": 0, "reordered": 0,
        "orientation_missing": 43, "orientation_invalid": 0,
    }
    for topic in ["/gnss/primary/fix", "/gnss/secondary/fix"]:
        assert c[topic] == {
            "read": 15, "used": 15, "skipped_no_fix": 0, "duplicates_dropped": 0,
            "reordered": 0, "covariance_unknown": 3,
        }


def test_mission_file_uses_ros_conventions(tmp_path):
    """The written messages themselves, decoded by mcap-ros2-support, against REP 103 (scipy)."""
    log = _synthetic_log(seed=1)
    path = write_mission_mcap(
        tmp_path / "m.mcap", log, topics={"imu": "/ins/imu", "gnss_secondary": "/gps2"}
    )
    msgs = _decode_all(path)
    assert set(msgs) == {"/ins/imu", "/gnss/primary/fix", "/gps2"}
    imu = msgs["/ins/imu"]
    assert imu[0][0].name == "sensor_msgs/msg/Imu" and imu[0][0].encoding == "ros2msg"
    assert imu[0][1].message_encoding == "cdr"
    w = np.array([[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z] for *_, m in imu])
    a = np.array([[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z] for *_, m in imu])
    np.testing.assert_allclose(w, log.imu.gyro_frd @ D_FRD_FLU.T, atol=1e-15)  # FLU
    np.testing.assert_allclose(a, log.imu.accel_frd @ D_FRD_FLU.T, atol=1e-15)
    stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for *_, m in imu])
    np.testing.assert_array_equal(stamps, log.imu.stamp_ns)
    assert all(rec.log_time == s for (_, _, rec, _), s in zip(imu, stamps))
    has = np.isfinite(log.imu.q_ned_frd[:, 0])
    ocov0 = np.array([m.orientation_covariance[0] for *_, m in imu])
    np.testing.assert_array_equal(ocov0 == -1.0, ~has)
    q_ros = np.array([[m.orientation.w, m.orientation.x, m.orientation.y, m.orientation.z] for *_, m in imu])
    R_enu_flu = _R(q_ros[has])
    R_ned_frd = _R(log.imu.q_ned_frd[has])
    np.testing.assert_allclose(T_NED_ENU @ R_enu_flu @ D_FRD_FLU, R_ned_frd, atol=1e-12)

    fixes = msgs["/gps2"]
    src = log.gnss["secondary"]
    assert fixes[0][0].name == "sensor_msgs/msg/NavSatFix"
    for i, (*_, m) in enumerate(fixes):
        assert m.status.status == 0
        np.testing.assert_array_equal([m.latitude, m.longitude, m.altitude], src.lla[i])
        C = np.array(m.position_covariance).reshape(3, 3)
        if np.all(np.isfinite(src.cov_ned[i])):
            np.testing.assert_allclose(T_NED_ENU @ C @ T_NED_ENU.T, src.cov_ned[i], atol=1e-15)
            off = np.any(src.cov_ned[i] - np.diag(np.diag(src.cov_ned[i])))
            assert m.position_covariance_type == (3 if off else 2)
        else:
            assert m.position_covariance_type == 0
    # reading with the non-default topic names
    back = read_mission(path, {"imu": "/ins/imu", "gnss_secondary": "/gps2"}, require_secondary=True)
    assert back.imu.n == log.imu.n and back.gnss["secondary"].n == 15
    with open(path, "rb") as f:
        r = make_reader(f)
        assert r.get_header().profile == "ros2"
        assert {c.compression for c in r.get_summary().chunk_indexes} == {"zstd"}


def test_single_antenna_mission(tmp_path):
    log = _synthetic_log(seed=2)
    single = MissionLog("single", log.imu, {"primary": log.gnss["primary"]})
    path = write_mission_mcap(tmp_path / "s.mcap", single)
    back = read_mission(path)
    assert set(back.gnss) == {"primary"} and back.origin_lla is None
    assert "/gnss/secondary/fix" not in back.counts
    # leaving an antenna out on writing
    path = write_mission_mcap(tmp_path / "s2.mcap", log, topics={"gnss_secondary": None})
    assert set(read_mission(path).gnss) == {"primary"}


def test_write_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "keep.mcap"
    path.write_bytes(b"previous content")
    log = _synthetic_log(seed=3)
    calls = {"n": 0}
    from mcap.writer import Writer as McapWriter

    real = McapWriter.add_message

    def failing(self, *args, **kwargs):  # every message goes through the mcap writer
        calls["n"] += 1
        if calls["n"] > 50:
            raise RuntimeError("disk full (simulated)")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(McapWriter, "add_message", failing)
    with pytest.raises(RuntimeError, match="simulated"):
        write_mission_mcap(path, log)
    assert path.read_bytes() == b"previous content"
    assert not (tmp_path / "keep.mcap.tmp").exists()


def _random_solution(n: int, seed: int = 4):
    rng = np.random.default_rng(seed)
    st = T0 + np.arange(n, dtype=np.int64) * 100_000_000
    p = rng.normal(scale=50.0, size=(n, 3))
    v = rng.normal(scale=2.0, size=(n, 3))
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    A = rng.normal(size=(n, 15, 15))
    P = A @ np.swapaxes(A, 1, 2) * 0.01 + 1e-4 * np.eye(15)
    return st, p, v, q, P


def test_odometry_file_field_by_field(tmp_path):
    import pymap3d as pm

    n = 40
    st, p, v, q, P = _random_solution(n)
    origin = np.array([59.3, 18.07, 12.5])
    lla = np.stack(pm.ned2geodetic(p[:, 0], p[:, 1], p[:, 2], *origin), axis=1)
    path = write_odometry_mcap(tmp_path / "odom.mcap", st, p, v, q, P, origin, lla)
    assert not (tmp_path / "odom.mcap.tmp").exists()
    msgs = _decode_all(path)
    odom, fix = msgs["/jaxslam/odometry"], msgs["/jaxslam/fix"]
    assert len(odom) == n and len(fix) == n
    assert odom[0][0].name == "nav_msgs/msg/Odometry" and odom[0][0].encoding == "ros2msg"
    assert odom[0][1].message_encoding == "cdr"

    # ROS order x, y, z, rot_x, rot_y, rot_z (ENU) -> jaxslam state index and sign
    ros_to_state = [(1, 1.0), (0, 1.0), (2, -1.0), (7, 1.0), (6, 1.0), (8, -1.0)]
    R_ned_frd = _R(q)
    for i, (*_, m) in enumerate(odom):
        assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == st[i]
        assert m.header.frame_id == "map" and m.child_frame_id == "base_link"
        pos = m.pose.pose.position
        np.testing.assert_allclose([pos.x, pos.y, pos.z], T_NED_ENU.T @ p[i], atol=1e-12)
        o = m.pose.pose.orientation
        R_enu_flu = _R(np.array([o.w, o.x, o.y, o.z]))
        np.testing.assert_allclose(T_NED_ENU @ R_enu_flu @ D_FRD_FLU, R_ned_frd[i], atol=1e-12)
        lin = m.twist.twist.linear
        np.testing.assert_allclose(
            [lin.x, lin.y, lin.z], D_FRD_FLU @ R_ned_frd[i].T @ v[i], atol=1e-12
        )
        C = np.array(m.pose.covariance).reshape(6, 6)
        for a, (ia, sa) in enumerate(ros_to_state):
            for b, (ib, sb) in enumerate(ros_to_state):
                assert abs(C[a, b] - sa * sb * P[i, ia, ib]) < 1e-15
        Ct = np.array(m.twist.covariance).reshape(6, 6)
        J = D_FRD_FLU @ R_ned_frd[i].T
        np.testing.assert_allclose(Ct[:3, :3], J @ P[i, 3:6, 3:6] @ J.T, atol=1e-14)
        np.testing.assert_allclose(np.diag(Ct)[3:], 1e6)
    for i, (*_, m) in enumerate(fix):
        np.testing.assert_array_equal([m.latitude, m.longitude, m.altitude], lla[i])
        assert m.position_covariance_type == 3 and m.status.status == 0
        C = np.array(m.position_covariance).reshape(3, 3)
        np.testing.assert_allclose(T_NED_ENU @ C @ T_NED_ENU.T, P[i, :3, :3], atol=1e-15)


def test_odometry_lla_computed_when_omitted(tmp_path):
    import pymap3d as pm

    st, p, v, q, P = _random_solution(5, seed=5)
    origin = np.array([-33.9, 151.2, 40.0])
    path = write_odometry_mcap(tmp_path / "o.mcap", st, p, v, q, P, origin, None)
    fix = _decode_all(path)["/jaxslam/fix"]
    ref = np.stack(pm.ned2geodetic(p[:, 0], p[:, 1], p[:, 2], *origin), axis=1)
    got = np.array([[m.latitude, m.longitude, m.altitude] for *_, m in fix])
    np.testing.assert_allclose(got[:, :2], ref[:, :2], rtol=0, atol=1e-10)
    np.testing.assert_allclose(got[:, 2], ref[:, 2], rtol=0, atol=1e-6)


def test_real_husky_log(shared_data, monkeypatch):
    """robot_localization test1 (PROVENANCE.md): /imu/data 11,865 msgs at 30 Hz, /fix 989 msgs at
    2.5 Hz, lat 42.375799..42.377113, lon -71.147831..-71.147132, position_covariance[0] = 0.81."""
    folder = shared_data / "robot_localization_husky" / "husky_test1_ros2_mcap_zstd"
    path = require_file(folder / "husky_test1_ros2_mcap_zstd.mcap")
    log = read_mission(path, {"imu": "/imu/data", "gnss_primary": "/fix", "gnss_secondary": None})
    ci, cf = log.counts["/imu/data"], log.counts["/fix"]
    assert ci["read"] == ci["used"] == 11865 and ci["orientation_missing"] == 0
    assert cf["read"] == cf["used"] == 989 and cf["skipped_no_fix"] == 0
    assert set(log.gnss) == {"primary"}
    imu, fx = log.imu, log.gnss["primary"]
    rate = 1e9 / np.median(np.diff(imu.stamp_ns))
    assert 29.0 < rate < 31.0
    assert 2.3 < 1e9 / np.median(np.diff(fx.stamp_ns)) < 2.7
    assert abs((imu.stamp_ns[-1] - imu.stamp_ns[0]) / 1e9 - 395.3) < 1.0
    assert np.all(np.diff(imu.stamp_ns) > 0) and np.all(np.diff(fx.stamp_ns) > 0)
    lat, lon = fx.lla[:, 0], fx.lla[:, 1]
    assert 42.3757 < lat.min() and lat.max() < 42.3772
    assert -71.1479 < lon.min() and lon.max() < -71.1471
    # the raw messages, decoded independently: ENU covariance -> NED, lla unchanged
    raw = [m for *_, m in _decode_all(path)["/fix"]]
    assert raw[0].position_covariance[0] == 0.81  # PROVENANCE.md
    C_enu = np.array([m.position_covariance for m in raw]).reshape(-1, 3, 3)
    np.testing.assert_array_equal(fx.cov_ned, T_NED_ENU @ C_enu @ T_NED_ENU.T)
    np.testing.assert_array_equal(fx.lla, [[m.latitude, m.longitude, m.altitude] for m in raw])
    # first raw sample acc ~ (0.54, 9.61, 0.21) in the (rotated) IMU's FLU -> FRD flips y, z
    np.testing.assert_allclose(imu.accel_frd[0], [0.54, -9.61, -0.21], atol=0.01)
    g = np.linalg.norm(imu.accel_frd, axis=1)
    assert 9.5 < np.median(g) < 10.1
    assert imu.q_ned_frd is not None and np.all(np.isfinite(imu.q_ned_frd))
    np.testing.assert_allclose(np.linalg.norm(imu.q_ned_frd, axis=1), 1.0, atol=1e-12)
    # the struct fast path and mcap-ros2-support's generic decoder agree bit for bit
    monkeypatch.setattr(mcap_reader, "_FAST_CDR", False)
    slow = read_mission(path, {"imu": "/imu/data", "gnss_primary": "/fix", "gnss_secondary": None})
    for a, b in [(imu.gyro_frd, slow.imu.gyro_frd), (imu.accel_frd, slow.imu.accel_frd),
                 (imu.q_ned_frd, slow.imu.q_ned_frd), (imu.stamp_ns, slow.imu.stamp_ns),
                 (fx.lla, slow.gnss["primary"].lla), (fx.cov_ned, slow.gnss["primary"].cov_ned)]:
        assert a.tobytes() == b.tobytes()
    assert slow.counts == log.counts
    # the rosbag2 folder itself is accepted
    assert read_mission(folder, {"imu": "/imu/data", "gnss_primary": "/fix"}).imu.n == 11865


@pytest.mark.parametrize("frame_id", ["", "m", "map", "base", "imu_link", "gnss_primary_antenna"])
def test_vectorised_cdr_equals_mcap_ros2(frame_id):
    """jaxslam.io.cdr rows equal mcap-ros2-support's encoder byte for byte, for every string
    length modulo the alignments (Imu, NavSatFix: int8 + uint16 + doubles + uint8, Odometry with
    two strings), on several messages, not only the first one the writers check."""
    from mcap_ros2._dynamic import serialize_dynamic

    from jaxslam.io import cdr, ros_msgs

    rng = np.random.default_rng(len(frame_id))
    n = 4
    st = T0 + rng.integers(0, 10**12, n)
    enc = {k: serialize_dynamic(k, ros_msgs.MSGDEFS[k])[k] for k in (ros_msgs.IMU, ros_msgs.NAVSATFIX, ros_msgs.ODOMETRY)}
    v = rng.normal(size=(n, 60))
    hdr = lambda i: {"stamp": {"sec": int(st[i] // 10**9), "nanosec": int(st[i] % 10**9)}, "frame_id": frame_id}  # noqa: E731
    xyz = lambda a: dict(zip("xyz", map(float, a)))  # noqa: E731
    imu = cdr.encode_rows(cdr.header_fields(st, frame_id) + [("f8", v[:, :4]), ("f8", v[:, 4:13]), ("f8", v[:, 13:16]), ("f8", v[:, 16:25]), ("f8", v[:, 25:28]), ("f8", v[:, 28:37])], n)
    ctype = rng.integers(0, 4, n)
    fix = cdr.encode_rows(cdr.header_fields(st, frame_id) + [("i1", np.full(n, -1)), ("u2", np.full(n, 2)), ("f8", v[:, :3]), ("f8", v[:, 3:12]), ("u1", ctype)], n)
    odo = cdr.encode_rows(cdr.header_fields(st, frame_id) + [("string", frame_id[::-1] + "x"), ("f8", v[:, :3]), ("f8", v[:, 3:7]), ("f8", v[:, 7:43]), ("f8", v[:, 43:46]), ("f8", v[:, 46:49]), ("f8", np.concatenate([v[:, 49:60]] * 4, 1)[:, :36])], n)
    for i in range(n):
        assert imu[i].tobytes() == bytes(enc[ros_msgs.IMU]({
            "header": hdr(i), "orientation": dict(zip("xyzw", map(float, v[i, :4]))), "orientation_covariance": list(v[i, 4:13]),
            "angular_velocity": xyz(v[i, 13:16]), "angular_velocity_covariance": list(v[i, 16:25]),
            "linear_acceleration": xyz(v[i, 25:28]), "linear_acceleration_covariance": list(v[i, 28:37])}))
        assert fix[i].tobytes() == bytes(enc[ros_msgs.NAVSATFIX]({
            "header": hdr(i), "status": {"status": -1, "service": 2}, "latitude": float(v[i, 0]), "longitude": float(v[i, 1]),
            "altitude": float(v[i, 2]), "position_covariance": list(v[i, 3:12]), "position_covariance_type": int(ctype[i])}))
        assert odo[i].tobytes() == bytes(enc[ros_msgs.ODOMETRY]({
            "header": hdr(i), "child_frame_id": frame_id[::-1] + "x",
            "pose": {"pose": {"position": xyz(v[i, :3]), "orientation": dict(zip("xyzw", map(float, v[i, 3:7])))}, "covariance": list(v[i, 7:43])},
            "twist": {"twist": {"linear": xyz(v[i, 43:46]), "angular": xyz(v[i, 46:49])}, "covariance": list(np.concatenate([v[i, 49:60]] * 4)[:36])}}))


def test_cdr_rows_empty_and_stamp_range():
    from jaxslam.io import cdr

    rows = cdr.encode_rows(cdr.header_fields(np.zeros(0, np.int64), "map") + [("f8", np.zeros((0, 3))), ("u1", np.zeros(0))], 0)
    assert rows.shape == (0, 4 + 8 + 8 + 24 + 1)  # header 8 + string 4+4 + 3 doubles + uint8
    with pytest.raises(ValueError, match="int32"):
        cdr.header_fields(np.array([2**31 * 1_000_000_000], np.int64), "map")
