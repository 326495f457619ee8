"""Read a ROS 2 MCAP log (``sensor_msgs/msg/Imu``, ``sensor_msgs/msg/NavSatFix``) into a MissionLog.

What the reader produces (see :mod:`jaxslam.measurements`): IMU samples in body FRD, GNSS fixes as
WGS84 lla with NED covariances, all stamped with the messages' *header* stamps (int64 ns).

Conversions at this boundary (:mod:`jaxslam.io.ros_msgs`): ROS FLU -> FRD (``x, -y, -z``) for
angular velocity and linear acceleration; ``orientation`` (ROS ``q_enu_flu``) -> ``q_ned_frd`` when
the message has one (``orientation_covariance[0] != -1``), NaN rows otherwise;
``position_covariance`` (ENU, row-major) -> NED (``T C T^T``); ``position_covariance_type == 0``
(unknown) -> NaN covariance, so the filter falls back to the configured sigmas.

Streaming: the file is read once, linearly, record by record (``mcap.stream_reader.StreamReader``
with data CRC validation for the top-level records; the records inside each chunk are split here,
after the chunk's CRC check, without building a ``Message`` object per message), and only the used numbers of each message are appended to
growing numpy buffers; no message objects are kept. Payloads are decoded with
``mcap_ros2.decoder.DecoderFactory``; for channels whose schema has the standard field list the
reader then switches to a ``struct`` fast path (about 3x faster on the whole read) once the
channel's first message decoded bit-identically both ways. (``mcap.reader.make_reader`` picks the
seeking reader, which needs an intact footer and summary; it is used only for a fast up-front
check of topics and schemas and to size the buffers. Only the linear pass can tell how far a
truncated file is good.)

Bad input -> :class:`jaxslam.io.errors.InputError` (never a raw library exception), naming the file
and, where known, topic, field and header stamp:

* missing file / not an MCAP file / truncated or damaged file (record, chunk CRC, decompression or
  CDR decoding errors; the message gives the last header stamp read successfully);
* a requested topic absent (the message lists the topics present with their schemas); the IMU and
  primary GNSS topics are required, the secondary only with ``require_secondary=True``;
* a topic with an unexpected schema or encoding (the schema found is named);
* NaN or Inf in a used field: angular velocity, linear acceleration (always), orientation (when
  present), latitude / longitude / altitude (unless the fix is skipped as NO_FIX),
  position covariance (unless its type is UNKNOWN);
* out-of-range values: latitude outside [-90, 90], longitude outside [-180, 180],
  unknown covariance type, negative variance, ``nanosec >= 1e9``, a zero or negative stamp;
* header stamps going backwards by more than ``reorder_tolerance_s`` (default
  :data:`REORDER_TOLERANCE_S` = 0.5 s) relative to the latest stamp seen so far on that topic;
* two messages of one topic with the same stamp and different values.

Safe repairs, each counted in ``MissionLog.counts[topic]`` (nothing is dropped silently):

* ``skipped_no_fix``: NavSatFix with ``status.status == STATUS_NO_FIX`` (-1) are skipped;
* ``duplicates_dropped``: exact duplicates (same stamp, equal used values, NaN equal to NaN) are
  dropped, the first copy in file order is kept;
* ``reordered``: messages whose stamp is earlier than the latest one seen before them (by at most
  the tolerance) are put back in stamp order (stable sort);
* ``orientation_invalid``: an IMU orientation flagged present but of zero norm becomes a NaN row
  (the orientation is optional aiding; the sample itself is kept).

Other counts: ``read`` (messages on the topic), ``used`` (= read - skipped_no_fix -
duplicates_dropped), IMU ``orientation_missing`` (``orientation_covariance[0] == -1``), GNSS
``covariance_unknown`` (type 0). A topic with no usable messages is an error when required; an
optional secondary topic without usable fixes is left out of ``MissionLog.gnss`` (counts kept).

A metadata record ``jaxslam.mission`` with ``origin_lla`` (written by
:func:`jaxslam.io.mcap_writer.write_mission_mcap`) becomes ``MissionLog.origin_lla``.
"""

from __future__ import annotations

import json
import math
import os
import struct
from io import BytesIO
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Optional

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, InvalidMagic, McapError, RecordLengthLimitExceeded
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, get_chunk_data_stream
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap_ros2.decoder import DecoderFactory

from jaxslam import geodesy
from jaxslam.io import ros_msgs
from jaxslam.io.errors import InputError, format_stamp
from jaxslam.measurements import GnssFixes, ImuSamples, MissionLog

__all__ = [
    "DEFAULT_TOPICS", "REORDER_TOLERANCE_S", "SEGMENT_GRACE_S", "add_counts", "read_mission",
    "read_mission_segments", "resolve_mcap_path",
]

DEFAULT_TOPICS = ros_msgs.DEFAULT_TOPICS
REORDER_TOLERANCE_S = 0.5
MISSION_METADATA = ros_msgs.MISSION_METADATA

_ROLES = {
    "imu": ros_msgs.IMU,
    "gnss_primary": ros_msgs.NAVSATFIX,
    "gnss_secondary": ros_msgs.NAVSATFIX,
}
_NS = 1_000_000_000
_MAGIC_SIZE = 8
#: decode the standard Imu / NavSatFix layouts with struct (verified per channel, see _Channel)
_FAST_CDR = True


# --- growing column buffers ----------------------------------------------------------------------


class _Sink:
    """Header stamps (int64) and the used numbers (float64 columns) of one topic, in file order."""

    columns: tuple[str, ...] = ()

    def __init__(self, topic: str, capacity: int = 4096):
        self.topic = topic
        cap = max(int(capacity), 16)
        self.stamps = np.empty(cap, dtype=np.int64)
        self.values = np.empty((cap, len(self.columns)), dtype=np.float64)
        self.n = 0

    def push(self, stamp: int, row: tuple) -> None:
        if self.n == self.stamps.shape[0]:
            cap = 2 * self.n
            self.stamps = np.resize(self.stamps, cap)
            v = np.empty((cap, self.values.shape[1]))
            v[: self.n] = self.values[: self.n]
            self.values = v
        self.stamps[self.n] = stamp
        self.values[self.n] = row
        self.n += 1

    @staticmethod
    def row_of(m: Any) -> tuple[int, int, tuple]:  # pragma: no cover - abstract
        """(sec, nanosec, row) from a message decoded by mcap_ros2."""
        raise NotImplementedError

    @staticmethod
    def fast_row(data: bytes) -> Optional[tuple[int, int, tuple]]:  # pragma: no cover - abstract
        """(sec, nanosec, row) straight from little-endian CDR bytes (None: not CDR_LE)."""
        raise NotImplementedError


# Fast path: ROS 2 CDR (XCDR1, little endian) of the standard Imu / NavSatFix layouts, read with
# struct. Alignment is relative to the end of the 4-byte encapsulation header. The fast path is
# used only for channels whose schema has the standard field list, and only after the first
# message of the channel decoded identically by both paths; otherwise mcap_ros2 decodes.
_HDR = struct.Struct("<iII")  # stamp.sec, stamp.nanosec, frame_id length (incl. NUL)
# orientation 4, its cov 9, angular_velocity 3, cov 9, linear_acceleration 3, cov 9
_IMU_DOUBLES = struct.Struct("<37d")
_FIX_DOUBLES = struct.Struct("<12d")  # latitude, longitude, altitude, position_covariance 9
_INT8 = struct.Struct("<b")


def _cdr_le(data: bytes) -> bool:
    return len(data) >= 16 and data[0] == 0 and data[1] == 1


class _ImuSink(_Sink):
    columns = (
        "angular_velocity.x",
        "angular_velocity.y",
        "angular_velocity.z",
        "linear_acceleration.x",
        "linear_acceleration.y",
        "linear_acceleration.z",
        "orientation.w",
        "orientation.x",
        "orientation.y",
        "orientation.z",
        "orientation_covariance[0]",
    )

    @staticmethod
    def row_of(m: Any) -> tuple[int, int, tuple]:
        w, a, q, st = m.angular_velocity, m.linear_acceleration, m.orientation, m.header.stamp
        row = (w.x, w.y, w.z, a.x, a.y, a.z, q.w, q.x, q.y, q.z, m.orientation_covariance[0])
        return int(st.sec), int(st.nanosec), row

    @staticmethod
    def fast_row(data: bytes) -> Optional[tuple[int, int, tuple]]:
        if not _cdr_le(data):
            return None
        sec, nsec, n = _HDR.unpack_from(data, 4)
        p = (12 + n + 7) & ~7
        d = _IMU_DOUBLES.unpack_from(data, 4 + p)
        return sec, nsec, (d[13], d[14], d[15], d[25], d[26], d[27], d[3], d[0], d[1], d[2], d[4])


class _FixSink(_Sink):
    columns = (
        "status.status",
        "latitude",
        "longitude",
        "altitude",
        *[f"position_covariance[{i}]" for i in range(9)],
        "position_covariance_type",
    )

    @staticmethod
    def row_of(m: Any) -> tuple[int, int, tuple]:
        c, st = m.position_covariance, m.header.stamp
        row = (
            m.status.status, m.latitude, m.longitude, m.altitude, *c[:9],
            m.position_covariance_type,
        )
        return int(st.sec), int(st.nanosec), row

    @staticmethod
    def fast_row(data: bytes) -> Optional[tuple[int, int, tuple]]:
        if not _cdr_le(data):
            return None
        sec, nsec, n = _HDR.unpack_from(data, 4)
        p = 12 + n
        (status,) = _INT8.unpack_from(data, 4 + p)
        p = (((p + 1 + 1) & ~1) + 2 + 7) & ~7  # uint16 service (align 2), then float64 (align 8)
        d = _FIX_DOUBLES.unpack_from(data, 4 + p)
        ctype = data[4 + p + 96]
        return sec, nsec, (status, *d, ctype)


def _main_fields(text: str) -> list[tuple[str, str]]:
    """(type, name) of the top-level fields of a ros2msg definition (no comments, constants or
    defaults; ``pkg/msg/T`` written as ``pkg/T``)."""
    out = []
    for line in text.splitlines():
        if line.startswith("==="):
            break
        line = line.split("#", 1)[0].strip()
        parts = line.split()
        if len(parts) < 2 or "=" in "".join(parts[1:3]):  # blank, or a constant NAME=value
            continue
        out.append((parts[0].replace("/msg/", "/"), parts[1]))
    return out


_STANDARD_FIELDS = {name: _main_fields(text) for name, text in ros_msgs.MSGDEFS.items()}


class _Channel:
    """Per-channel decoding state: which sink, the mcap_ros2 decoder, and the fast-path mode."""

    __slots__ = ("sink", "decode", "fast")

    def __init__(self, sink: _Sink, decode: Callable[[bytes], Any], fast_ok: bool):
        self.sink = sink
        self.decode = decode
        self.fast = None if fast_ok else False  # None: verify on the first message

    def row(self, data: bytes) -> tuple[int, int, tuple]:
        if self.fast:
            r = self.sink.fast_row(data)
            if r is not None:
                return r
            return self.sink.row_of(self.decode(data))
        if self.fast is None:
            slow = self.sink.row_of(self.decode(data))
            try:
                quick = self.sink.fast_row(data)
            except Exception:  # noqa: BLE001 - any disagreement just disables the fast path
                quick = None
            self.fast = quick is not None and _same_row(quick, slow)
            return slow
        return self.sink.row_of(self.decode(data))


def _same_row(a: tuple, b: tuple) -> bool:
    x = np.array([a[0], a[1], *a[2]], dtype=np.float64)
    y = np.array([b[0], b[1], *b[2]], dtype=np.float64)
    return bool(np.array_equal(x, y, equal_nan=True) and x.tobytes() == y.tobytes())


# --- checks and repairs (vectorised, after the pass) ---------------------------------------------


def _err(reason, ctx, sink, *, field=None, stamp=None, kind="value") -> InputError:
    return InputError(reason, file=ctx, topic=sink.topic, field=field, stamp_ns=stamp, kind=kind)


def _check_finite(path, sink: _Sink, stamps, values, used: np.ndarray) -> None:
    """Raise for the first (file order) non-finite value among the ``used`` (n, k) entries."""
    bad = used & ~np.isfinite(values)
    if np.any(bad):
        i, j = np.argwhere(bad)[0]
        v = values[i, j]
        what = "NaN" if math.isnan(v) else ("+Inf" if v > 0 else "-Inf")
        raise _err(f"value is {what}", path, sink, field=sink.columns[j], stamp=stamps[i],
                   kind="nonfinite")


def _check_stamps_positive(path, sink: _Sink, stamps) -> None:
    bad = np.flatnonzero(stamps <= 0)
    if bad.size:
        i = bad[0]
        raise _err("header stamp is zero or negative (unset?)", path, sink, field="header.stamp",
                   stamp=stamps[i], kind="time")


def _late(path, sink: _Sink, stamps, tol_ns: int, latest_prior: Optional[int] = None) -> np.ndarray:
    """(n,) bool: the message arrived after a later stamp of its topic (file order), raising for
    a backward step beyond ``tol_ns``; ``latest_prior``: the latest stamp before ``stamps[0]``
    (messages read earlier), None when there were none."""
    n = stamps.shape[0]
    latest_before = np.empty(n, dtype=np.int64)
    latest_before[0] = stamps[0] if latest_prior is None else max(int(latest_prior), int(stamps[0]))
    np.maximum.accumulate(stamps[:-1], out=latest_before[1:])
    if latest_prior is not None:
        np.maximum(latest_before, latest_prior, out=latest_before)
    back = latest_before - stamps  # > 0: arrived after a later stamp
    too_far = np.flatnonzero(back > tol_ns)
    if too_far.size:
        i = too_far[0]
        raise _err(
            f"header stamp goes backwards by {back[i] / 1e9:.9f} s (latest stamp before it "
            f"{format_stamp(latest_before[i])} s; re-sort tolerance {tol_ns / 1e9:g} s)",
            path, sink, field="header.stamp", stamp=stamps[i], kind="time",
        )
    return back > 0


def _order_and_dedupe(path, sink: _Sink, stamps, values, tol_ns: int, counts: dict, late=None):
    """Stable re-sort by stamp within ``tol_ns``, drop exact duplicates; returns the kept arrays.
    late: the rows' :func:`_late` flags when already known (checked against the messages read
    before them), else computed here from these rows alone."""
    n = stamps.shape[0]
    if n == 0:
        counts["duplicates_dropped"] = counts["reordered"] = 0
        return stamps, values
    _check_stamps_positive(path, sink, stamps)
    if late is None:
        late = _late(path, sink, stamps, tol_ns)
    if late.any():
        order = np.argsort(stamps, kind="stable")
        s, v = stamps[order], values[order]
    else:  # in order (the common case): no sorted copies of a whole topic
        order = np.arange(n)
        s, v = stamps, values
    same = s[1:] == s[:-1]
    if np.any(same):
        a, b = v[:-1][same], v[1:][same]
        equal = (a == b) | (np.isnan(a) & np.isnan(b))
        rows_equal = np.all(equal, axis=1)
        if not np.all(rows_equal):
            k = np.flatnonzero(~rows_equal)[0]
            j = np.flatnonzero(~equal[k])[0]
            raise _err(
                f"two messages with the same header stamp carry different values "
                f"({float(a[k, j])!r} and {float(b[k, j])!r})",
                path, sink, field=sink.columns[j], stamp=s[1:][same][k], kind="duplicate",
            )
    keep = np.ones(n, dtype=bool)
    keep[1:] = ~same
    counts["duplicates_dropped"] = int(n - keep.sum())
    counts["reordered"] = int(late[order[keep]].sum())
    if counts["duplicates_dropped"] == 0:
        return s, v
    return s[keep], v[keep]


def _finish_imu(path, sink: _ImuSink, tol_ns: int, rows=None) -> tuple[ImuSamples, dict]:
    """rows: ``(stamps, values, late)`` of a segment (:func:`read_mission_segments`; ``values``
    a copy, changed in place); default the whole sink."""
    n = sink.n
    st, v, late = (sink.stamps[:n], sink.values[:n], None) if rows is None else rows
    n = st.shape[0]
    counts = {"read": n}
    has_q = v[:, 10] != -1.0
    used = np.zeros(v.shape, dtype=bool)
    used[:, 0:6] = True
    used[:, 10] = True
    used[:, 6:10] = has_q[:, None]
    _check_finite(path, sink, st, v, used)
    del used
    v[~has_q, 6:10] = np.nan  # unused entries must not tell duplicates apart (in place: the
    # sink's own storage, dropped after this; a copy would cost ~90 MB per hour of 200 Hz IMU)
    st, v = _order_and_dedupe(path, sink, st, v, tol_ns, counts, late)
    has_q = v[:, 10] != -1.0
    qn = np.linalg.norm(v[:, 6:10], axis=1)
    invalid = has_q & (qn == 0.0)
    ok = has_q & ~invalid
    q = np.full((st.shape[0], 4), np.nan)
    if np.any(ok):
        q[ok] = ros_msgs.q_enu_flu_to_q_ned_frd(v[ok, 6:10])
    counts["used"] = int(st.shape[0])
    counts["orientation_missing"] = int((~has_q).sum())
    counts["orientation_invalid"] = int(invalid.sum())
    imu = ImuSamples(
        stamp_ns=st.copy(),
        gyro_frd=ros_msgs.flu_to_frd(v[:, 0:3]),
        accel_frd=ros_msgs.flu_to_frd(v[:, 3:6]),
        q_ned_frd=q if np.any(ok) else None,
        topic=sink.topic,
    )
    return imu, counts


def _finish_fix(path, sink: _FixSink, tol_ns: int, rows=None) -> tuple[GnssFixes, dict]:
    """rows: ``(stamps, values, late)`` of a segment (late: flags of the fixes that are not
    NO_FIX, in order); default the whole sink."""
    n = sink.n
    st, v, late = (sink.stamps[:n], sink.values[:n], None) if rows is None else rows
    n = st.shape[0]
    counts = {"read": n}
    fix = v[:, 0] != ros_msgs.STATUS_NO_FIX
    counts["skipped_no_fix"] = int((~fix).sum())
    st, v = st[fix], v[fix]
    late = None if late is None else late[fix]
    ctype = v[:, 13]
    used = np.zeros(v.shape, dtype=bool)
    used[:, 0:4] = True
    used[:, 13] = True
    used[:, 4:13] = (ctype != ros_msgs.COVARIANCE_TYPE_UNKNOWN)[:, None]
    _check_finite(path, sink, st, v, used)
    v = np.where(used, v, np.nan)  # unused entries must not tell duplicates apart
    for col, lo, hi in ((1, -90.0, 90.0), (2, -180.0, 180.0)):
        bad = np.flatnonzero((v[:, col] < lo) | (v[:, col] > hi))
        if bad.size:
            i = bad[0]
            raise _err(f"value {v[i, col]!r} outside [{lo:g}, {hi:g}] deg", path, sink,
                       field=sink.columns[col], stamp=st[i])
    bad = np.flatnonzero(~np.isin(ctype, (0, 1, 2, 3)))
    if bad.size:
        i = bad[0]
        raise _err(f"unknown covariance type {int(ctype[i])}", path, sink,
                   field="position_covariance_type", stamp=st[i])
    diag = v[:, [4, 8, 12]]
    bad = np.argwhere((ctype[:, None] != 0) & (diag < 0.0))
    if bad.size:
        i, j = bad[0]
        raise _err(f"negative variance {diag[i, j]!r}", path, sink,
                   field=sink.columns[4 + 4 * j], stamp=st[i])
    st, v = _order_and_dedupe(path, sink, st, v, tol_ns, counts, late)
    unknown = v[:, 13] == ros_msgs.COVARIANCE_TYPE_UNKNOWN
    cov_enu = v[:, 4:13].reshape(-1, 3, 3)
    cov_ned = np.asarray(geodesy.cov_enu_to_ned(cov_enu)) if len(st) else np.zeros((0, 3, 3))
    cov_ned = np.where(unknown[:, None, None], np.nan, cov_ned)
    counts["used"] = int(st.shape[0])
    counts["covariance_unknown"] = int(unknown.sum())
    fixes = GnssFixes(stamp_ns=st.copy(), lla=v[:, 1:4].copy(), cov_ned=cov_ned, topic=sink.topic)
    return fixes, counts


# --- the pass over the file ----------------------------------------------------------------------


def resolve_mcap_path(path: os.PathLike | str) -> Path:
    """``path`` itself, or the single ``*.mcap`` inside a rosbag2 folder; InputError otherwise."""
    p = Path(path)
    if p.is_dir():
        found = sorted(p.glob("*.mcap"))
        if len(found) != 1:
            raise InputError(
                f"folder holds {len(found)} .mcap files (expected exactly one)", file=p,
                kind="missing_file",
            )
        return found[0]
    if not p.exists():
        raise InputError("no such file", file=p, kind="missing_file")
    if not p.is_file():
        raise InputError("not a regular file", file=p, kind="missing_file")
    return p


def _describe(exc: BaseException, pos: int, size: int) -> tuple[str, str]:
    """(reason, kind) for a library exception met while reading at file offset ``pos``
    (``pos >= size``: the whole file had been consumed, i.e. it is cut short)."""
    at_eof = pos >= size
    if isinstance(exc, InvalidMagic):
        if pos <= _MAGIC_SIZE:
            return "not an MCAP file (bad magic bytes)", "not_mcap"
        return "damaged MCAP data (bad closing magic bytes)", "corrupt"
    if isinstance(exc, EndOfFile) or at_eof:
        return "file ends unexpectedly (truncated MCAP)", "corrupt"
    if isinstance(exc, CRCValidationError):
        return "checksum mismatch (damaged MCAP data)", "corrupt"
    if isinstance(exc, RecordLengthLimitExceeded):
        return "damaged MCAP data (a record claims more bytes than the file holds)", "corrupt"
    name = type(exc).__name__
    if "zstd" in name.lower() or "lz4" in name.lower() or "decompress" in str(exc).lower():
        return "chunk does not decompress (damaged MCAP data)", "corrupt"
    detail = " ".join(str(exc).split())[:160]
    return f"damaged MCAP record ({detail or 'unreadable data'})", "corrupt"


def _schema_problem(schema: Optional[Schema], channel: Channel, expected: str) -> Optional[str]:
    if schema is None:
        return f"expected schema {expected}, found a channel without schema"
    if not ros_msgs.schema_matches(schema.name, expected):
        enc = schema.encoding or "no encoding"
        return f"expected schema {expected}, found {schema.name} ({enc})"
    if schema.encoding != SchemaEncoding.ROS2:
        return f"schema {schema.name} has encoding {schema.encoding!r}, expected 'ros2msg'"
    if channel.message_encoding != MessageEncoding.CDR:
        return f"message encoding {channel.message_encoding!r}, expected 'cdr'"
    return None


def _presized_from_summary(
    path: Path, wanted: dict[str, str], required: list[str]
) -> dict[str, int]:
    """Fast check from the summary section (if intact): wrong schemas and missing required topics
    raise at once; returns message counts per wanted topic for sizing the buffers. Failing to
    read the summary is ignored here: the linear pass reports damage precisely."""
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 - best effort; the linear pass reports the real problem
        return {}
    if summary is None:
        return {}
    sizes: dict[str, int] = {}
    stats = summary.statistics.channel_message_counts if summary.statistics else {}
    for cid, ch in summary.channels.items():
        role = wanted.get(ch.topic)
        if role is None:
            continue
        problem = _schema_problem(summary.schemas.get(ch.schema_id), ch, _ROLES[role])
        if problem:
            raise InputError(problem, file=path, topic=ch.topic, kind="schema")
        sizes[ch.topic] = sizes.get(ch.topic, 0) + int(stats.get(cid, 0))
    _require_topics(path, required, summary.channels, summary.schemas)
    return sizes


def _require_topics(path, required, channels, schemas) -> None:
    present = {ch.topic for ch in channels.values()}
    for name in required:
        if name not in present:
            raise InputError(f"topic not in file; {_topics_present(channels, schemas)}",
                             file=path, topic=name, kind="missing_topic")


def _topics_present(channels: Mapping[int, Channel], schemas: Mapping[int, Schema]) -> str:
    seen = {}
    for ch in channels.values():
        sc = schemas.get(ch.schema_id)
        seen.setdefault(ch.topic, sc.name if sc is not None else "no schema")
    if not seen:
        return "the file has no topics"
    return "topics present: " + ", ".join(f"{t} ({s})" for t, s in sorted(seen.items()))


_U64 = struct.Struct("<Q")
_MSG_HEAD = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time (22 bytes)


def _chunk_records(chunk: Chunk):
    """The records of a chunk, in order: ``(channel_id, payload)`` for messages (no
    :class:`Message` objects: on a 200 Hz log the per-record parsing of ``mcap``'s stream reader
    took ~70% of the read), :class:`Schema` / :class:`Channel` records parsed by ``mcap``;
    other opcodes skipped (as ``mcap`` does). A record running past the chunk end raises."""
    stream, end = get_chunk_data_stream(chunk, validate_crc=True)  # mcap's decompression and CRC
    data = stream.read(end)
    pos = 0
    while pos < end:
        if end - pos < 9:
            raise McapError(f"truncated record header inside a chunk ({end - pos} bytes left)")
        op = data[pos]
        (length,) = _U64.unpack_from(data, pos + 1)
        pos += 9
        if length > end - pos:
            raise McapError(f"record of {length} bytes runs past the end of its chunk ({end - pos} left)")
        if op == Opcode.MESSAGE:
            if length < _MSG_HEAD.size:
                raise McapError(f"message record of {length} bytes inside a chunk (at least 22)")
            yield _MSG_HEAD.unpack_from(data, pos)[0], data[pos + 22 : pos + length]
        elif op == Opcode.SCHEMA or op == Opcode.CHANNEL:
            stream = ReadDataStream(BytesIO(data[pos : pos + length]))
            yield (Schema if op == Opcode.SCHEMA else Channel).read(stream)
        pos += length


class _LinearReader(StreamReader):
    """``mcap``'s stream reader that skips Message Index records unparsed (the linear pass never
    uses them; parsing their entries one by one was a third of the read). Their bytes still go
    through the data-section CRC."""

    def _read_record(self, opcode: int, length: int):
        if opcode == Opcode.MESSAGE_INDEX:
            self._stream.read(length)
            return None
        return super()._read_record(opcode, length)


class _PassState:
    """What the linear pass has seen so far besides the messages (filled as it goes)."""

    def __init__(self) -> None:
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.origin_lla: Optional[np.ndarray] = None
        self.last_good: Optional[int] = None


def _linear_records(path: Path, wanted: dict[str, str], sinks: dict[str, _Sink], st: _PassState):
    """Read every record once, filling ``sinks`` and ``st``; a generator that yields (None) after
    each top-level record (a whole chunk), so that a caller can take finished rows out of the
    sinks while the pass goes on (:func:`read_mission_segments`)."""
    schemas, channels = st.schemas, st.channels
    handlers: dict[int, _Channel] = {}
    factory = DecoderFactory()
    last_good: Optional[int] = None
    current_topic: Optional[str] = None
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if size < _MAGIC_SIZE:
            raise InputError(
                "file is empty" if size == 0 else f"file too short ({size} bytes) to be MCAP",
                file=path, kind="not_mcap",
            )
        try:
            reader = _LinearReader(f, validate_crcs=True, record_size_limit=max(size, 1024), emit_chunks=True)
            for top in reader.records:
                for rec in (_chunk_records(top) if isinstance(top, Chunk) else (top,)):
                    if isinstance(rec, (tuple, Message)):
                        # a message: (channel_id, payload) from a chunk, or a Message outside chunks
                        channel_id, payload = rec if isinstance(rec, tuple) else (rec.channel_id, rec.data)
                        h = handlers.get(channel_id)
                        if h is None:
                            if channel_id not in channels:
                                raise McapError(f"message on unknown channel id {channel_id}")
                            continue
                        sink = h.sink
                        current_topic = sink.topic
                        sec, nsec, row = h.row(payload)
                        if not 0 <= nsec < _NS:
                            raise InputError(
                                f"nanoseconds {nsec} not in [0, 1e9)", file=path, topic=sink.topic,
                                field="header.stamp.nanosec", stamp_ns=sec * _NS, kind="time",
                            )
                        stamp = sec * _NS + nsec
                        sink.push(stamp, row)
                        last_good = st.last_good = stamp
                        current_topic = None  # errors from here on are not this message's
                    elif isinstance(rec, Schema):
                        schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        channels[rec.id] = rec
                        role = wanted.get(rec.topic)
                        if role is None or rec.id in handlers:  # channels repeat in the summary
                            continue
                        sc = schemas.get(rec.schema_id) if rec.schema_id else None
                        if rec.schema_id and sc is None:
                            raise McapError(
                                f"channel {rec.topic} refers to unknown schema id {rec.schema_id}"
                            )
                        problem = _schema_problem(sc, rec, _ROLES[role])
                        if problem:
                            raise InputError(problem, file=path, topic=rec.topic, kind="schema")
                        current_topic = rec.topic
                        decode = factory.decoder_for(rec.message_encoding, sc)
                        if decode is None:  # pragma: no cover - _schema_problem rules this out
                            raise InputError("no ROS 2 decoder for this channel", file=path,
                                             topic=rec.topic, kind="schema")
                        standard = _STANDARD_FIELDS[_ROLES[role]]
                        fast_ok = _FAST_CDR and _main_fields(sc.data.decode()) == standard
                        handlers[rec.id] = _Channel(sinks[rec.topic], decode, fast_ok)
                        current_topic = None
                    elif isinstance(rec, Metadata) and rec.name == MISSION_METADATA:
                        if "origin_lla" in rec.metadata:
                            st.origin_lla = _parse_origin(path, rec.metadata["origin_lla"])
                yield None
        except InputError:
            raise
        except Exception as exc:  # noqa: BLE001 - every library failure becomes an InputError
            reason, kind = _describe(exc, f.tell(), size)
            if last_good is not None:
                reason += f"; last good header stamp {format_stamp(last_good)} s"
            raise InputError(reason, file=path, topic=current_topic, kind=kind) from exc


def _linear_pass(path: Path, wanted: dict[str, str], sinks: dict[str, _Sink]):
    """Read every record once; fill ``sinks``. Returns (channels, schemas, origin_lla)."""
    st = _PassState()
    for _ in _linear_records(path, wanted, sinks, st):
        pass
    return st.channels, st.schemas, st.origin_lla


def _topics_and_tolerance(topics, require_secondary: bool, reorder_tolerance_s: float):
    """The read options checked: (topic per role, role per wanted topic, tolerance ns, required topics)."""
    t = dict(DEFAULT_TOPICS)
    if topics:
        unknown = set(topics) - set(DEFAULT_TOPICS)
        if unknown:
            raise ValueError(f"unknown topic roles {sorted(unknown)}; use {sorted(DEFAULT_TOPICS)}")
        t.update(topics)
    if not t.get("imu") or not t.get("gnss_primary"):
        raise ValueError("the imu and gnss_primary topics are required")
    if require_secondary and not t.get("gnss_secondary"):
        raise ValueError("require_secondary=True needs a gnss_secondary topic")
    wanted = {name: role for role, name in t.items() if name}
    if len(wanted) != sum(1 for name in t.values() if name):
        raise ValueError(f"topic names must be distinct, got {t}")
    tol_ns = int(round(float(reorder_tolerance_s) * 1e9))
    required = [t["imu"], t["gnss_primary"]] + ([t["gnss_secondary"]] if require_secondary else [])
    return t, wanted, tol_ns, required


def read_mission(
    path: os.PathLike | str,
    topics: Optional[Mapping[str, Optional[str]]] = None,
    *,
    require_secondary: bool = False,
    reorder_tolerance_s: float = REORDER_TOLERANCE_S,
) -> MissionLog:
    """Read IMU and GNSS (primary, optional secondary antenna) messages from a ROS 2 MCAP file.

    Args:
        path: ``.mcap`` file, or a rosbag2 folder holding exactly one.
        topics: ``imu``, ``gnss_primary``, ``gnss_secondary`` topic names; missing keys take
            :data:`DEFAULT_TOPICS`, ``gnss_secondary=None`` disables the secondary antenna.
        require_secondary: make an absent or empty secondary topic an error.
        reorder_tolerance_s: largest backward step of header stamps (relative to the latest stamp
            so far on the topic) that is repaired by re-sorting; larger steps are an error.

    Returns a :class:`MissionLog` with ``gnss["primary"]`` (and ``gnss["secondary"]`` when present)
    and ``counts[topic]`` as described in the module docstring. Raises :class:`InputError`.
    """
    t, wanted, tol_ns, required = _topics_and_tolerance(topics, require_secondary, reorder_tolerance_s)
    path = resolve_mcap_path(path)
    sizes = _presized_from_summary(path, wanted, required)
    sinks: dict[str, _Sink] = {
        name: (_ImuSink if role == "imu" else _FixSink)(name, sizes.get(name, 4096))
        for name, role in wanted.items()
    }
    channels, schemas, origin_lla = _linear_pass(path, wanted, sinks)

    _require_topics(path, required, channels, schemas)
    present = {ch.topic for ch in channels.values()}

    counts: dict[str, dict[str, int]] = {}
    imu, counts[t["imu"]] = _finish_imu(path, sinks[t["imu"]], tol_ns)
    if imu.n == 0:
        raise InputError("topic has no messages", file=path, topic=t["imu"], kind="empty")
    gnss: dict[str, GnssFixes] = {}
    for role_key, role in (("gnss_primary", "primary"), ("gnss_secondary", "secondary")):
        name = t.get(role_key)
        if not name or name not in present:
            continue
        fixes, counts[name] = _finish_fix(path, sinks[name], tol_ns)
        if fixes.n == 0:
            if role == "primary" or require_secondary:
                c = counts[name]
                raise InputError(
                    f"topic has no usable fixes ({c['read']} read, {c['skipped_no_fix']} NO_FIX)",
                    file=path, topic=name, kind="empty",
                )
            continue
        gnss[role] = fixes
    return MissionLog(source=str(path), imu=imu, gnss=gnss, counts=counts, origin_lla=origin_lla)


#: how far past a segment's end (header-stamp seconds, the latest stamp read on any topic) the
#: segmented reader reads before it hands the segment over; a message of a segment arriving
#: later than that is an error (:func:`read_mission_segments`)
SEGMENT_GRACE_S = 30.0


class _SegmentRows:
    """Per topic: the rows of a sink already checked for order (their ``late`` flags) and the
    latest stamp of every message taken out of the sink before (for the order check)."""

    def __init__(self) -> None:
        self.checked = 0
        self.late = np.zeros(0, dtype=bool)
        self.latest: Optional[int] = None


def _used_rows(sink: _Sink, values: np.ndarray) -> np.ndarray:
    """Rows that take part in the order and duplicate checks (GNSS: not NO_FIX)."""
    if isinstance(sink, _FixSink):
        return values[:, 0] != ros_msgs.STATUS_NO_FIX
    return np.ones(values.shape[0], dtype=bool)


def _take_segment(path, sink: _Sink, rows: _SegmentRows, end: Optional[int], start: Optional[int], tol_ns: int,
                  grace_s: float = SEGMENT_GRACE_S):
    """Take the rows stamped before ``end`` (all when None) out of ``sink``: returns
    ``(stamps, values, late)`` copies. The rows read since the last call are first checked
    for order against every message of the topic read before them (:func:`_late`: the whole-
    file reader's rule); a row stamped before ``start`` (a segment already handed over) raises."""
    n = sink.n
    st_all, v_all = sink.stamps[:n], sink.values[:n]
    new = slice(rows.checked, n)
    late_new = np.zeros(n - rows.checked, dtype=bool)
    used = _used_rows(sink, v_all[new])
    if used.any():
        s_used = st_all[new][used]
        _check_stamps_positive(path, sink, s_used)
        late_new[used] = _late(path, sink, s_used, tol_ns, rows.latest)
        m = int(s_used.max())
        rows.latest = m if rows.latest is None else max(rows.latest, m)
    late = np.concatenate([rows.late, late_new])
    take = np.ones(n, dtype=bool) if end is None else st_all < end
    if start is not None:
        early = np.flatnonzero(take & (st_all < start) & _used_rows(sink, v_all))
        if early.size:
            i = early[0]
            raise _err(
                f"message arrived after its segment (ending {format_stamp(start)} s) was handed over: "
                f"the segmented reader reads {grace_s:g} s of stamps past a segment's end; "
                "read the file whole (read_mission) or give a larger grace_s",
                path, sink, field="header.stamp", stamp=st_all[i], kind="time",
            )
    out = (st_all[take].copy(), v_all[take].copy(), late[take])
    keep = ~take
    k = int(keep.sum())
    if k:
        sink.stamps[:k] = st_all[keep]
        sink.values[:k] = v_all[keep]
    sink.n = k
    rows.checked, rows.late = k, late[keep]
    return out


def add_counts(a: Mapping[str, Mapping[str, int]], b: Mapping[str, Mapping[str, int]]) -> dict:
    """Per-topic counts of two segments added (every count is additive)."""
    out = {topic: dict(c) for topic, c in a.items()}
    for topic, c in b.items():
        o = out.setdefault(topic, {})
        for k, v in c.items():
            o[k] = o.get(k, 0) + int(v)
    return out


def _holds_messages(log: MissionLog) -> bool:
    """A segment that read any message (skipped ones too: their counts must reach the caller)."""
    return any(c.get("read", 0) for c in log.counts.values())


def _late_origin(path) -> InputError:
    return InputError(
        f"the metadata record {MISSION_METADATA} with origin_lla comes after the first segment was "
        "handed over (the first fix was taken as the origin): read the file whole (read_mission)",
        file=path, field=f"metadata {MISSION_METADATA}.origin_lla", kind="value")


def read_mission_segments(
    path: os.PathLike | str,
    topics: Optional[Mapping[str, Optional[str]]] = None,
    *,
    segment_s: float,
    require_secondary: bool = False,
    reorder_tolerance_s: float = REORDER_TOLERANCE_S,
    grace_s: float = SEGMENT_GRACE_S,
) -> Iterator[MissionLog]:
    """:func:`read_mission` one time segment at a time, in one linear pass: memory bounded by a
    segment (plus ``grace_s`` of log), not by the mission.

    Yields a :class:`MissionLog` per segment of header stamps ``[t0 + k segment_s,
    t0 + (k + 1) segment_s)`` that holds messages (``t0``: the first IMU stamp in file order;
    the first segment also takes anything stamped before it, the last anything after), in
    time order. A segment is handed over once a stamp ``grace_s`` past its end has been read
    on any topic. Each segment's arrays and counts are what :func:`read_mission` gives for
    those stamps: concatenated, the segments' samples and fixes equal the whole-file read
    (tested), and their counts add up to its counts (:func:`add_counts`; the order check of
    every message runs against all messages of its topic before it, as in the whole-file
    read). Differences: a message arriving after its segment was handed over raises
    (InputError, kind ``time``); a segment may lack the IMU (an IMU gap longer than a
    segment) or a GNSS role; the checks for a file without IMU messages or without usable
    primary fixes, and for missing required channels in a file without an intact summary,
    run at the end of the pass (after the segments before). ``origin_lla`` is that of the
    file's metadata record when it precedes the first segment's end (the writer puts it first).
    """
    if not float(segment_s) > 0.0:
        raise ValueError(f"segment_s must be > 0, got {segment_s}")
    t, wanted, tol_ns, required = _topics_and_tolerance(topics, require_secondary, reorder_tolerance_s)
    grace_ns = max(int(round(float(grace_s) * 1e9)), tol_ns)
    seg_ns = int(round(float(segment_s) * 1e9))
    path = resolve_mcap_path(path)
    _presized_from_summary(path, wanted, required)  # fast schema / topic checks (sizes unused)
    sinks: dict[str, _Sink] = {
        name: (_ImuSink if role == "imu" else _FixSink)(name) for name, role in wanted.items()
    }
    rows = {name: _SegmentRows() for name in sinks}
    imu_topic = t["imu"]
    totals: dict[str, dict[str, int]] = {}
    st = _PassState()

    def segment(start: Optional[int], end: Optional[int]) -> MissionLog:
        nonlocal totals
        present = {ch.topic for ch in st.channels.values()}
        counts: dict[str, dict[str, int]] = {}
        imu, counts[imu_topic] = _finish_imu(
            path, sinks[imu_topic], tol_ns, _take_segment(path, sinks[imu_topic], rows[imu_topic], end, start, tol_ns, grace_s))
        gnss: dict[str, GnssFixes] = {}
        for role_key, role in (("gnss_primary", "primary"), ("gnss_secondary", "secondary")):
            name = t.get(role_key)
            if not name or name not in present:
                continue
            fixes, counts[name] = _finish_fix(
                path, sinks[name], tol_ns, _take_segment(path, sinks[name], rows[name], end, start, tol_ns, grace_s))
            if fixes.n:
                gnss[role] = fixes
        totals = add_counts(totals, counts)
        return MissionLog(source=str(path), imu=imu, gnss=gnss, counts=counts, origin_lla=st.origin_lla)

    t0: Optional[int] = None
    start: Optional[int] = None  # the current segment: [start, end) (start None: from -inf)
    end: Optional[int] = None
    latest: Optional[int] = None  # latest stamp read on any topic
    seen = {name: 0 for name in sinks}

    def cut():
        """Hand over the segment [start, end) (if it holds messages) and move to the next one
        that does (a clock jump or a gap longer than a segment skips the empty ones)."""
        nonlocal start, end, handed, origin_first
        log = segment(start, end)
        start = end
        nxt = [int(s.stamps[: s.n].min()) for s in sinks.values() if s.n]
        first = min(nxt) if nxt else end
        end = end + seg_ns * max(1, (first - end) // seg_ns + 1)
        if _holds_messages(log):
            if not handed:
                origin_first = st.origin_lla
            handed = True
            yield log

    handed, origin_first = False, None
    for _ in _linear_records(path, wanted, sinks, st):
        for name, sink in sinks.items():
            if sink.n > seen[name]:
                new = sink.stamps[seen[name] : sink.n][_used_rows(sink, sink.values[seen[name] : sink.n])]
                if new.size:  # (NO_FIX fixes, never order-checked, do not move the hand-over)
                    m = int(new.max())
                    latest = m if latest is None else max(latest, m)
                if t0 is None and name == imu_topic:
                    t0 = int(sink.stamps[0])
                    end = t0 + seg_ns
        while end is not None and latest is not None and latest >= end + grace_ns:
            if handed and st.origin_lla is not None and origin_first is None:
                raise _late_origin(path)
            yield from cut()
        seen = {name: sink.n for name, sink in sinks.items()}
    _require_topics(path, required, st.channels, st.schemas)
    if handed and st.origin_lla is not None and origin_first is None:
        raise _late_origin(path)
    while end is not None and any(s.n and int(s.stamps[: s.n].max()) >= end for s in sinks.values()):
        yield from cut()  # the end of the file: the whole segments left
    log = segment(start, None)
    if _holds_messages(log):
        yield log
    if totals.get(imu_topic, {}).get("used", 0) == 0:
        raise InputError("topic has no messages", file=path, topic=imu_topic, kind="empty")
    for role_key, role in (("gnss_primary", "primary"), ("gnss_secondary", "secondary")):
        name = t.get(role_key)
        if not name or (role == "secondary" and not require_secondary):
            continue
        c = totals.get(name, {"read": 0, "skipped_no_fix": 0, "used": 0})
        if c.get("used", 0) == 0:
            raise InputError(
                f"topic has no usable fixes ({c.get('read', 0)} read, {c.get('skipped_no_fix', 0)} NO_FIX)",
                file=path, topic=name, kind="empty",
            )


def _parse_origin(path: Path, text: str) -> np.ndarray:
    try:
        o = np.asarray(json.loads(text), dtype=np.float64).reshape(3)
    except (ValueError, TypeError) as exc:
        raise InputError(f"metadata origin_lla {text[:60]!r} is not three numbers", file=path,
                         field=f"metadata {MISSION_METADATA}.origin_lla", kind="value") from exc
    if not np.all(np.isfinite(o)) or abs(o[0]) > 90.0:
        raise InputError(f"metadata origin_lla {o.tolist()} is not a valid position", file=path,
                         field=f"metadata {MISSION_METADATA}.origin_lla", kind="value")
    return o
