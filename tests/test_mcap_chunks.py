"""The MCAP reader's own chunk walker (jaxslam.io.mcap_reader._chunk_records): every chunk
compression gives the same samples, messages outside chunks are read too, and a damaged record
inside a chunk without CRC is a clear InputError naming the file (never a raw exception)."""

import struct
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType
from mcap_ros2.writer import Writer as Ros2Writer

from jaxslam.io import ros_msgs
from jaxslam.io.errors import InputError
from jaxslam.io.mcap_reader import read_mission

TOPICS = {"imu": "/imu/data", "gnss_primary": "/gnss/primary/fix", "gnss_secondary": None}
T0 = 1_700_000_000 * 10**9


def _stamp(ns):
    s, n = divmod(int(ns), 10**9)
    return {"sec": s, "nanosec": n}


def _write(path: Path, compression, *, chunk_size=4096, crcs=True, n_imu=400) -> Path:
    rng = np.random.default_rng(3)
    g, a = rng.normal(size=(n_imu, 3)), rng.normal(size=(n_imu, 3)) + [0, 0, 9.8]
    with open(path, "wb") as f:
        w = Ros2Writer(f, chunk_size=chunk_size, compression=compression, enable_crcs=crcs)
        s_imu = w.register_msgdef(ros_msgs.IMU, ros_msgs.MSGDEFS[ros_msgs.IMU])
        s_fix = w.register_msgdef(ros_msgs.NAVSATFIX, ros_msgs.MSGDEFS[ros_msgs.NAVSATFIX])
        for i in range(n_imu):
            t = T0 + i * 5_000_000
            w.write_message("/imu/data", s_imu, {
                "header": {"stamp": _stamp(t), "frame_id": "imu"},
                "orientation_covariance": [-1.0] + [0.0] * 8,
                "angular_velocity": dict(zip("xyz", map(float, g[i]))),
                "linear_acceleration": dict(zip("xyz", map(float, a[i]))),
            }, log_time=t, publish_time=t)
            if i % 40 == 7:
                w.write_message("/gnss/primary/fix", s_fix, {
                    "header": {"stamp": _stamp(t + 1_000_000), "frame_id": "gnss"},
                    "status": {"status": 0, "service": 1},
                    "latitude": 63.44 + i * 1e-7, "longitude": 10.40, "altitude": 1.0,
                    "position_covariance": [1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 4e-4],
                    "position_covariance_type": 2,
                }, log_time=t + 1_000_000, publish_time=t + 1_000_000)
        w.finish()
    return path, g, a


@pytest.mark.parametrize("compression", [CompressionType.NONE, CompressionType.LZ4, CompressionType.ZSTD])
def test_every_chunk_compression_reads_the_same_samples(tmp_path, compression):
    path, g, a = _write(tmp_path / "m.mcap", compression)
    with open(path, "rb") as f:
        assert len(make_reader(f).get_summary().chunk_indexes) > 5  # several chunks
    log = read_mission(path, TOPICS)
    assert log.imu.n == 400 and log.gnss["primary"].n == 10
    np.testing.assert_array_equal(log.imu.gyro_frd, g * [1, -1, -1])  # FLU -> FRD, exact
    np.testing.assert_array_equal(log.imu.accel_frd, a * [1, -1, -1])
    np.testing.assert_array_equal(log.imu.stamp_ns, T0 + np.arange(400) * 5_000_000)
    np.testing.assert_allclose(log.gnss["primary"].lla[:, 0], 63.44 + np.arange(7, 400, 40) * 1e-7, rtol=0, atol=1e-12)


def test_messages_outside_chunks_are_read(tmp_path):
    """The same messages copied into a file without chunks (``mcap`` Writer, use_chunking=False)
    read the same as the chunked original."""
    from mcap.writer import Writer

    path = tmp_path / "flat.mcap"
    ref, _, _ = _write(tmp_path / "ref.mcap", CompressionType.ZSTD)
    with open(ref, "rb") as f, open(path, "wb") as out:
        r = make_reader(f)
        w = Writer(out, use_chunking=False)
        w.start(profile="ros2", library="test")
        ids = {}
        for schema, channel, message in r.iter_messages():
            if channel.topic not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.topic] = w.register_channel(channel.topic, channel.message_encoding, sid)
            w.add_message(ids[channel.topic], message.log_time, message.data, message.publish_time)
        w.finish()
    with open(path, "rb") as f:
        assert make_reader(f).get_summary().chunk_indexes == []
    a, b = read_mission(path, TOPICS), read_mission(ref, TOPICS)
    np.testing.assert_array_equal(a.imu.gyro_frd, b.imu.gyro_frd)
    np.testing.assert_array_equal(a.gnss["primary"].lla, b.gnss["primary"].lla)
    assert a.counts == b.counts


def test_damaged_record_inside_a_chunk_without_crc_is_a_clear_error(tmp_path):
    path, _, _ = _write(tmp_path / "nocrc.mcap", CompressionType.NONE, crcs=False)
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    c = chunks[len(chunks) // 2]
    buf = bytearray(path.read_bytes())
    # chunk record: opcode, length, start, end, uncompressed size (u64 each), crc (u32),
    # compression string (u32 length 0 + ""), records length (u64), then the records
    first = c.chunk_start_offset + 1 + 8 + 8 + 8 + 8 + 4 + 4 + 8
    struct.pack_into("<Q", buf, first + 1, 2**40)  # the first inner record's length
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(buf))
    with pytest.raises(InputError) as e:
        read_mission(bad, TOPICS)
    msg = str(e.value)
    assert "bad.mcap" in msg and "runs past the end of its chunk" in msg and "last good header stamp" in msg
