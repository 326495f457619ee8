"""Write ROS 2 MCAP files: sensor missions (IMU + NavSatFix) and fused solutions (Odometry + fix).

Files are standard ROS 2 MCAP (profile ``ros2``, ``ros2msg`` schemas from
:mod:`jaxslam.io.ros_msgs`, ``cdr`` messages, zstd-compressed chunks with CRCs), so they open in
Foxglove and ``ros2 bag``. Frames are converted to the ROS conventions here and only here:
body FRD -> FLU, navigation NED -> ENU (see :mod:`jaxslam.io.ros_msgs`).

Writes are atomic: the file is written to ``<path>.tmp`` in the same folder, flushed and fsynced,
then ``os.replace``d onto ``path``; on any error the temporary file is removed and ``path`` is left
as it was. Message log times are the header stamps; messages of all topics are interleaved in
stamp order.
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Callable, Iterator, Mapping, Optional

import jax
import numpy as np
from mcap.writer import CompressionType
from mcap_ros2.writer import Writer as Ros2Writer

from jaxslam import geodesy
from jaxslam.io import cdr, ros_msgs
from jaxslam.measurements import MissionLog

__all__ = [
    "DEFAULT_TOPICS",
    "MISSION_METADATA",
    "write_mission_mcap",
    "write_odometry_mcap",
    "OdometryMcapWriter",
    "pose_covariance_ros",
]

DEFAULT_TOPICS = ros_msgs.DEFAULT_TOPICS
#: name of the MCAP metadata record holding ``origin_lla`` and ``source`` (read back by the reader)
MISSION_METADATA = ros_msgs.MISSION_METADATA

_NS = 1_000_000_000


@contextlib.contextmanager
def _atomic_mcap(path: os.PathLike | str, chunk_size: int) -> Iterator[Ros2Writer]:
    """Yield an mcap-ros2 writer on ``<path>.tmp``; on success fsync and replace ``path``."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    f = open(tmp, "wb")
    try:
        writer = Ros2Writer(f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        yield writer
        writer.finish()
        f.flush()
        os.fsync(f.fileno())
        f.close()
        os.replace(tmp, path)
    except BaseException:
        f.close()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _stamp(ns: int) -> dict:
    sec, nsec = divmod(int(ns), _NS)
    return {"sec": sec, "nanosec": nsec}


def _xyz(v) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _quat_msg(q_wxyz) -> dict:
    w, x, y, z = (float(c) for c in q_wxyz)
    return {"x": x, "y": y, "z": z, "w": w}


def _merged_order(stamp_lists: list[np.ndarray]) -> list[tuple[int, int]]:
    """(stream, index) pairs of all streams interleaved by stamp (ties keep stream order)."""
    if not stamp_lists:
        return []
    stamps = np.concatenate(stamp_lists)
    which = np.concatenate([np.full(len(s), k) for k, s in enumerate(stamp_lists)])
    idx = np.concatenate([np.arange(len(s)) for s in stamp_lists])
    order = np.lexsort((which, stamps))
    return list(zip(which[order].tolist(), idx[order].tolist()))


def _fix_covariances(cov_ned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3, 3) NED (m^2, NaN = unknown) -> ((M, 9) ROS ENU row-major, (M,) covariance type)."""
    cov_ned = np.asarray(cov_ned, dtype=np.float64)
    known = np.all(np.isfinite(cov_ned), axis=(1, 2))
    c = np.asarray(geodesy.cov_ned_to_enu(np.where(known[:, None, None], cov_ned, 0.0)))
    diagonal = ~np.any(c * (1.0 - np.eye(3)) != 0.0, axis=(1, 2))
    kind = np.where(
        known,
        np.where(
            diagonal, ros_msgs.COVARIANCE_TYPE_DIAGONAL_KNOWN, ros_msgs.COVARIANCE_TYPE_KNOWN
        ),
        ros_msgs.COVARIANCE_TYPE_UNKNOWN,
    )
    return c.reshape(-1, 9), kind


def _raw_channel(w: Ros2Writer, topic: str, schema) -> int:
    """Channel of ``topic`` with ``schema`` on the mcap writer under ``w`` (registered once, also
    for ``w.write_message``)."""
    if topic not in w._channel_ids:  # mcap-ros2-support 0.6 (pinned) keeps its channels there
        w._channel_ids[topic] = w._writer.register_channel(topic=topic, message_encoding="cdr", schema_id=schema.id)
    return w._channel_ids[topic]


def _reference(schema, message: dict) -> Callable[[], bytes]:
    """mcap-ros2-support's encoding of ``message`` (for :func:`jaxslam.io.cdr.checked_rows`)."""
    from mcap_ros2._dynamic import serialize_dynamic

    return lambda: serialize_dynamic(schema.name, schema.data.decode())[schema.name](message)


def _navsatfix_rows(schema, stamps, frame_id: str, lla, cov9, ctype) -> np.ndarray:
    """``sensor_msgs/NavSatFix`` (STATUS_FIX, SERVICE_GPS) rows for ``n`` fixes."""
    n = stamps.shape[0]
    rows = cdr.encode_rows(cdr.header_fields(stamps, frame_id) + [
        ("i1", np.full(n, ros_msgs.STATUS_FIX)), ("u2", np.full(n, ros_msgs.SERVICE_GPS)),
        ("f8", lla), ("f8", np.asarray(cov9).reshape(n, 9)), ("u1", np.asarray(ctype)),
    ], n)
    if n == 0:
        return rows
    ref = {
        "header": {"stamp": _stamp(int(stamps[0])), "frame_id": frame_id},
        "status": {"status": ros_msgs.STATUS_FIX, "service": ros_msgs.SERVICE_GPS},
        "latitude": float(lla[0, 0]), "longitude": float(lla[0, 1]), "altitude": float(lla[0, 2]),
        "position_covariance": [float(x) for x in np.asarray(cov9)[0].reshape(9)],
        "position_covariance_type": int(np.asarray(ctype)[0]),
    }
    return cdr.checked_rows(rows, _reference(schema, ref), ros_msgs.NAVSATFIX)


def write_mission_mcap(
    path: os.PathLike | str,
    log: MissionLog,
    topics: Optional[Mapping[str, Optional[str]]] = None,
    origin_lla: Optional[np.ndarray] = None,
    *,
    imu_frame_id: str = "imu_link",
    gnss_frame_ids: Optional[Mapping[str, str]] = None,
    chunk_size: int = 1024 * 1024,
    extra=None,
) -> Path:
    """Write a :class:`MissionLog` as ROS 2 ``sensor_msgs/msg/Imu`` + ``sensor_msgs/msg/NavSatFix``.

    Args:
        path: output ``.mcap`` (written atomically).
        log: the mission; IMU in FRD, GNSS lla and NED covariances.
        topics: ``imu``, ``gnss_primary``, ``gnss_secondary`` topic names (defaults
            :data:`DEFAULT_TOPICS`; missing keys take the default). GNSS roles of ``log.gnss``
            other than primary/secondary use the key ``gnss_<role>`` (default ``/gnss/<role>/fix``);
            a key set to None leaves that antenna out.
        extra: optional callable, called with the open ``mcap_ros2`` writer after the IMU and
            GNSS messages, to add further streams to the same file (e.g. side-scan pings:
            ``lambda w: jaxslam.sonar.io_mcap.write_sidescan_mcap(w, pings)``).
        origin_lla: (3,) local-frame origin stored in the metadata record
            :data:`MISSION_METADATA` (default ``log.origin_lla``; omitted when both are None).

    IMU: ``angular_velocity = D gyro_frd``, ``linear_acceleration = D accel_frd`` (FLU), with
    ``D = diag(1, -1, -1)``; ``orientation = q_enu_flu`` from ``log.imu.q_ned_frd`` where finite
    (``orientation_covariance`` all zero = "known orientation, covariance unknown"), otherwise
    ``orientation_covariance[0] = -1`` (no orientation). The rate/acceleration covariances are zero
    ("unknown"), as the measurement model's sigmas live in the configuration.
    NavSatFix: ``status = STATUS_FIX``, ``service = SERVICE_GPS``; covariance ``T C_ned T^T`` (ENU),
    type ``DIAGONAL_KNOWN`` when the ENU matrix is diagonal, ``KNOWN`` otherwise, ``UNKNOWN``
    (zeros) where ``cov_ned`` is NaN.

    Returns the path written.
    """
    path = Path(path)
    t = dict(DEFAULT_TOPICS)
    if topics:
        t.update(topics)
    frames = {role: f"gnss_{role}" for role in log.gnss}
    if gnss_frame_ids:
        frames.update(gnss_frame_ids)
    if origin_lla is None:
        origin_lla = log.origin_lla

    imu = log.imu
    imu_stamps = np.asarray(imu.stamp_ns, dtype=np.int64)
    gyro = ros_msgs.frd_to_flu(np.asarray(imu.gyro_frd))
    accel = ros_msgs.frd_to_flu(np.asarray(imu.accel_frd))
    q = None
    if imu.q_ned_frd is not None:
        q_in = np.asarray(imu.q_ned_frd, dtype=np.float64)
        q = np.full((imu.n, 4), np.nan)
        ok = np.all(np.isfinite(q_in), axis=1)
        if np.any(ok):
            q[ok] = ros_msgs.q_ned_frd_to_q_enu_flu(q_in[ok])

    # roles with fixes and a topic (``topics={"gnss_secondary": None}`` leaves that antenna out)
    roles = [r for r in log.gnss if log.gnss[r].n > 0 and t.get(f"gnss_{r}", "") is not None]
    fix_cov = {r: _fix_covariances(log.gnss[r].cov_ned) for r in roles}
    fix_stamps = {r: np.asarray(log.gnss[r].stamp_ns, dtype=np.int64) for r in roles}
    fix_lla = {r: np.asarray(log.gnss[r].lla, dtype=np.float64) for r in roles}
    gnss_topics = {}
    for r in roles:
        key = f"gnss_{r}"
        gnss_topics[r] = t.get(key) or f"/gnss/{r}/fix"
    names = [t["imu"], *gnss_topics.values()]
    if len(set(names)) != len(names):
        raise ValueError(f"topic names must be distinct, got {names}")

    with _atomic_mcap(path, chunk_size) as w:
        s_imu = w.register_msgdef(ros_msgs.IMU, ros_msgs.MSGDEFS[ros_msgs.IMU])
        s_fix = w.register_msgdef(ros_msgs.NAVSATFIX, ros_msgs.MSGDEFS[ros_msgs.NAVSATFIX])
        meta = {"source": str(log.source), "writer": "jaxslam.io.mcap_writer.write_mission_mcap"}
        if origin_lla is not None:
            meta["origin_lla"] = json.dumps([float(x) for x in np.asarray(origin_lla)])
        w.add_metadata(MISSION_METADATA, meta)
        n_imu = imu_stamps.shape[0]
        has_q = np.zeros(n_imu, bool) if q is None else np.isfinite(q[:, 0])
        q_msg = np.tile([0.0, 0.0, 0.0, 1.0], (n_imu, 1))
        if q is not None:
            q_msg[has_q] = q[has_q][:, [1, 2, 3, 0]]  # (w, x, y, z) -> message order x, y, z, w
        q_cov = np.zeros((n_imu, 9))
        q_cov[~has_q, 0] = -1.0  # "no orientation"
        z9 = np.zeros((n_imu, 9))
        imu_rows = cdr.encode_rows(cdr.header_fields(imu_stamps, imu_frame_id) + [
            ("f8", q_msg), ("f8", q_cov), ("f8", gyro), ("f8", z9), ("f8", accel), ("f8", z9),
        ], n_imu)
        if n_imu:
            ref = {
                "header": {"stamp": _stamp(int(imu_stamps[0])), "frame_id": imu_frame_id},
                "orientation": dict(zip("xyzw", map(float, q_msg[0]))),
                "orientation_covariance": [float(x) for x in q_cov[0]],
                "angular_velocity": _xyz(gyro[0]), "angular_velocity_covariance": [0.0] * 9,
                "linear_acceleration": _xyz(accel[0]), "linear_acceleration_covariance": [0.0] * 9,
            }
            cdr.checked_rows(imu_rows, _reference(s_imu, ref), ros_msgs.IMU)
        rows = [imu_rows] + [
            _navsatfix_rows(s_fix, fix_stamps[r], frames[r], fix_lla[r], fix_cov[r][0], fix_cov[r][1]) for r in roles
        ]
        channels = [_raw_channel(w, t["imu"], s_imu)] + [_raw_channel(w, gnss_topics[r], s_fix) for r in roles]
        streams = [imu_stamps] + [fix_stamps[r] for r in roles]
        mw = w._writer
        for k, i in _merged_order(streams):
            stamp = int(streams[k][i])
            mw.add_message(channel_id=channels[k], log_time=stamp, publish_time=stamp, sequence=0, data=rows[k][i].tobytes())
        if extra is not None:
            extra(w)
    return path


def pose_covariance_ros(
    P15: np.ndarray, R_ned_frd: Optional[np.ndarray] = None
) -> tuple[np.ndarray, np.ndarray]:
    """Map the 15-state error covariance to ROS 6x6 pose and twist covariances.

    Args:
        P15: (..., 15, 15) covariance of ``[dp_ned, dv_ned, dtheta_ned, dba, dbg]``
            (ARCHITECTURE.md).
        R_ned_frd: (..., 3, 3) attitudes, needed for the twist (body-frame velocity) covariance.

    Pose (ROS order ``x, y, z, rot_x, rot_y, rot_z``, all in the parent ENU frame):
    ``C_pose = B [[P_pp, P_pt], [P_tp, P_tt]] B^T`` with ``B = blockdiag(T, T)``: the position
    error is a world-frame vector and the attitude error ``dtheta`` (``R_true = Exp(dtheta) R``) is
    a world-frame small rotation vector, so both rotate from NED to ENU with ``T``; its components
    are the small rotations about the fixed ENU x, y, z axes that ROS calls roll, pitch, yaw.
    Twist linear part (body FLU, as ROS puts the twist in ``child_frame_id``):
    ``C_v = J P_vv J^T`` with ``J = D R_ned_frd^T`` (attitude-error coupling neglected);
    the angular part is unknown and carries ``1e6 rad^2/s^2`` on its diagonal.
    Returns ``(C_pose (..., 6, 6), C_twist (..., 6, 6))``.
    """
    P15 = np.asarray(P15, dtype=np.float64)
    T = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    idx = np.r_[0:3, 6:9]
    Ppose = P15[..., idx[:, None], idx[None, :]]
    B = np.zeros((6, 6))
    B[:3, :3] = T
    B[3:, 3:] = T
    C_pose = B @ Ppose @ B.T
    C_twist = np.zeros(P15.shape[:-2] + (6, 6))
    C_twist[..., 3, 3] = C_twist[..., 4, 4] = C_twist[..., 5, 5] = 1e6
    if R_ned_frd is not None:
        J = np.diag([1.0, -1.0, -1.0]) @ np.swapaxes(np.asarray(R_ned_frd), -1, -2)
        C_twist[..., :3, :3] = J @ P15[..., 3:6, 3:6] @ np.swapaxes(J, -1, -2)
    return C_pose, C_twist


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(N, 4) w,x,y,z unit quaternions -> (N, 3, 3) rotation matrices (numpy)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


class OdometryMcapWriter:
    """:func:`write_odometry_mcap` in batches: ``add(...)`` appends epochs (in time order) to the
    file, written atomically when the ``with`` block ends without an error (a failed run leaves
    no file); the messages equal those of one :func:`write_odometry_mcap` call with all epochs."""

    def __init__(self, path: os.PathLike | str, origin_lla: np.ndarray, *, odom_topic: str = "/jaxslam/odometry",
                 fix_topic: str = "/jaxslam/fix", frame_id: str = "map", child_frame_id: str = "base_link",
                 fix_frame_id: str = "base_link", chunk_size: int = 1024 * 1024):
        if odom_topic == fix_topic:
            raise ValueError("odom_topic and fix_topic must differ")
        self.path = Path(path)
        self.origin_lla = np.asarray(origin_lla, dtype=np.float64).reshape(3)
        self.topics = (odom_topic, fix_topic)
        self.frames = (frame_id, child_frame_id, fix_frame_id)
        self._cm = _atomic_mcap(self.path, chunk_size)
        self._checked = False

    def __enter__(self) -> "OdometryMcapWriter":
        w = self._w = self._cm.__enter__()
        self._s_odom = w.register_msgdef(ros_msgs.ODOMETRY, ros_msgs.MSGDEFS[ros_msgs.ODOMETRY])
        self._s_fix = w.register_msgdef(ros_msgs.NAVSATFIX, ros_msgs.MSGDEFS[ros_msgs.NAVSATFIX])
        w.add_metadata(
            MISSION_METADATA,
            {
                "origin_lla": json.dumps([float(x) for x in self.origin_lla]),
                "writer": "jaxslam.io.mcap_writer.write_odometry_mcap",
                "frame_id": self.frames[0],
            },
        )
        self._ch_odom = _raw_channel(w, self.topics[0], self._s_odom)
        self._ch_fix = _raw_channel(w, self.topics[1], self._s_fix)
        return self

    def __exit__(self, *exc) -> bool:
        return bool(self._cm.__exit__(*exc))

    def add(self, stamps_ns, p_ned, v_ned, q_ned_frd, P15, lla=None) -> None:
        """Append epochs: stamps (N,) int64, p_ned / v_ned (N, 3), q_ned_frd (N, 4), P15
        (N, 15, 15), lla (N, 3) (from p_ned when None)."""
        frame_id, child_frame_id, fix_frame_id = self.frames
        stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
        n = stamps_ns.shape[0]
        p_ned = np.asarray(p_ned, dtype=np.float64).reshape(n, 3)
        v_ned = np.asarray(v_ned, dtype=np.float64).reshape(n, 3)
        q_ned_frd = np.asarray(q_ned_frd, dtype=np.float64).reshape(n, 4)
        P15 = np.asarray(P15, dtype=np.float64).reshape(n, 15, 15)
        if lla is None:
            lla = np.asarray(jax.vmap(geodesy.ned_to_lla, in_axes=(0, None))(p_ned, self.origin_lla))
        lla = np.asarray(lla, dtype=np.float64).reshape(n, 3)
        R = _quat_to_matrix(q_ned_frd)
        p_enu = np.asarray(geodesy.ned_to_enu(p_ned))
        q_enu_flu = ros_msgs.q_ned_frd_to_q_enu_flu(q_ned_frd)
        v_flu = ros_msgs.frd_to_flu(np.einsum("nji,nj->ni", R, v_ned))
        C_pose, C_twist = pose_covariance_ros(P15, R)
        C_fix = np.asarray(geodesy.cov_ned_to_enu(P15[:, 0:3, 0:3]))
        q_xyzw = np.asarray(q_enu_flu)[:, [1, 2, 3, 0]]
        odo_rows = cdr.encode_rows(cdr.header_fields(stamps_ns, frame_id) + [
            ("string", child_frame_id), ("f8", p_enu), ("f8", q_xyzw), ("f8", C_pose.reshape(n, 36)),
            ("f8", v_flu), ("f8", np.zeros((n, 3))), ("f8", C_twist.reshape(n, 36)),
        ], n)
        if n and not self._checked:  # the vectorised encoding against mcap-ros2's, once per file
            ref = {
                "header": {"stamp": _stamp(int(stamps_ns[0])), "frame_id": frame_id},
                "child_frame_id": child_frame_id,
                "pose": {"pose": {"position": _xyz(p_enu[0]), "orientation": _quat_msg(q_enu_flu[0])},
                         "covariance": [float(x) for x in C_pose[0].reshape(36)]},
                "twist": {"twist": {"linear": _xyz(v_flu[0]), "angular": _xyz((0.0, 0.0, 0.0))},
                          "covariance": [float(x) for x in C_twist[0].reshape(36)]},
            }
            cdr.checked_rows(odo_rows, _reference(self._s_odom, ref), ros_msgs.ODOMETRY)
            self._checked = True
        fix_rows = _navsatfix_rows(self._s_fix, stamps_ns, fix_frame_id, lla, C_fix,
                                   np.full(n, ros_msgs.COVARIANCE_TYPE_KNOWN))
        mw = self._w._writer
        for i in range(n):
            stamp = int(stamps_ns[i])
            mw.add_message(channel_id=self._ch_odom, log_time=stamp, publish_time=stamp, sequence=0, data=odo_rows[i].tobytes())
            mw.add_message(channel_id=self._ch_fix, log_time=stamp, publish_time=stamp, sequence=0, data=fix_rows[i].tobytes())


def write_odometry_mcap(
    path: os.PathLike | str,
    stamps_ns: np.ndarray,
    p_ned: np.ndarray,
    v_ned: np.ndarray,
    q_ned_frd: np.ndarray,
    P15: np.ndarray,
    origin_lla: np.ndarray,
    lla: Optional[np.ndarray] = None,
    *,
    odom_topic: str = "/jaxslam/odometry",
    fix_topic: str = "/jaxslam/fix",
    frame_id: str = "map",
    child_frame_id: str = "base_link",
    fix_frame_id: str = "base_link",
    chunk_size: int = 1024 * 1024,
) -> Path:
    """Write a fused solution as ``nav_msgs/msg/Odometry`` and ``sensor_msgs/msg/NavSatFix``.

    Args:
        stamps_ns: (N,) int64 stamps.
        p_ned, v_ned: (N, 3) position (m, w.r.t. ``origin_lla``) and velocity (m/s) in NED.
        q_ned_frd: (N, 4) attitude quaternions (w, x, y, z).
        P15: (N, 15, 15) error-state covariance (ARCHITECTURE.md order).
        origin_lla: (3,) origin of the local frame (deg, deg, m); stored in the metadata record.
        lla: (N, 3) geodetic positions for the NavSatFix; computed from ``p_ned`` when None.

    Odometry (ROS conventions): ``header.frame_id`` (default ``map``) = the local ENU tangent
    frame at ``origin_lla``, pose position ``T p_ned``, orientation ``q_enu_flu``; twist in
    ``child_frame_id`` (body FLU): ``D R_ned_frd^T v_ned``, angular part zero (not estimated);
    covariances from :func:`pose_covariance_ros`. NavSatFix: ``lla`` with the position block of
    ``P15`` in ENU, type ``KNOWN``, ``status = STATUS_FIX``.
    """
    with OdometryMcapWriter(path, origin_lla, odom_topic=odom_topic, fix_topic=fix_topic, frame_id=frame_id,
                            child_frame_id=child_frame_id, fix_frame_id=fix_frame_id, chunk_size=chunk_size) as w:
        w.add(stamps_ns, p_ned, v_ned, q_ned_frd, P15, lla)
    return Path(path)
