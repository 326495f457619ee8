"""Vectorised ROS 2 CDR encoding of fixed-layout messages (many messages at once, numpy).

mcap-ros2-support encodes a message field by field in Python (tens of microseconds per
message); a mission's IMU stream or an hour of 10 Hz odometry is 10^5-10^6 messages. Every
message of one stream here has the same layout (the same frame-id strings, fixed-size arrays),
so the byte offsets are computed once and the values of all messages written column by column
into one ``(n, size)`` byte array.

Encoding: XCDR1 little endian (encapsulation header ``00 01 00 00``), primitives aligned to
their size relative to the end of the encapsulation header, strings as ``uint32`` length
(including the terminating NUL) + bytes + NUL. Writers check the first message of every stream
against mcap-ros2-support's own encoder (:func:`checked_rows`), so a layout mistake cannot pass
silently.
"""

from __future__ import annotations

from typing import Callable, Sequence, Union

import numpy as np

__all__ = ["encode_rows", "checked_rows", "header_fields"]

_ENCAPSULATION = np.array([0, 1, 0, 0], np.uint8)
Field = tuple[str, Union[str, np.ndarray]]


def header_fields(stamps_ns: np.ndarray, frame_id: str) -> list[Field]:
    """``std_msgs/Header`` fields (stamp sec / nanosec, frame_id) for :func:`encode_rows`."""
    sec, nsec = np.divmod(np.asarray(stamps_ns, np.int64), 1_000_000_000)
    if sec.size and (sec.min() < -(2**31) or sec.max() >= 2**31):
        raise ValueError(f"stamp outside the int32 seconds of builtin_interfaces/Time: {int(sec.max())} s")
    return [("i4", sec), ("u4", nsec), ("string", frame_id)]


def encode_rows(fields: Sequence[Field], n: int) -> np.ndarray:
    """(n, size) uint8: ``n`` CDR messages of the fields in order. A field is ``("string",
    text)`` (the same for every message) or ``(dtype, values)`` with ``dtype`` one of ``i1 u1
    u2 i4 u4 f4 f8`` and ``values`` (n,) or (n, k) (a fixed-size array of k)."""
    plan, off = [], 0
    for kind, val in fields:
        if kind == "string":
            b = np.frombuffer(str(val).encode() + b"\0", np.uint8)
            off += (-off) % 4
            plan.append((off, np.full((n, 1), b.size, "<u4").view(np.uint8)))
            off += 4
            plan.append((off, np.broadcast_to(b, (n, b.size))))
            off += b.size
            continue
        dt = np.dtype("<" + kind)
        width = int(np.prod(np.shape(val)[1:], dtype=np.int64))  # 1 for (n,) values
        arr = np.ascontiguousarray(np.asarray(val).astype(dt, casting="unsafe").reshape(n, width))
        off += (-off) % dt.itemsize
        raw = arr.view(np.uint8).reshape(n, width * dt.itemsize)
        plan.append((off, raw))
        off += raw.shape[1]
    out = np.zeros((n, 4 + off), np.uint8)
    out[:, :4] = _ENCAPSULATION
    for o, raw in plan:
        out[:, 4 + o : 4 + o + raw.shape[1]] = raw
    return out


def checked_rows(rows: np.ndarray, reference: Callable[[], bytes], what: str) -> np.ndarray:
    """``rows`` after comparing its first message with ``reference()`` (mcap-ros2-support's
    encoding of the same message); raises AssertionError naming ``what`` if they differ."""
    if rows.shape[0] and rows[0].tobytes() != bytes(reference()):  # pragma: no cover - a layout bug
        raise AssertionError(f"{what}: vectorised CDR encoding disagrees with mcap_ros2's")
    return rows
