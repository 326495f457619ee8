"""Sensor data as the estimators see it: numpy containers, already in the internal frames.

Everything here is produced by a reader (``jaxslam.io``) or the simulator (``jaxslam.sim``) and
consumed by the estimators; it never refers to ROS, files or message types. Frames are the
internal ones: body FRD, navigation NED. Times are int64 nanoseconds on the IMU clock.

IMU sample semantics (as a real IMU delivers them): the sample stamped ``t_k`` holds the *average*
angular rate and specific force over ``(t_{k-1}, t_k]``; the estimators therefore use sample ``k``
to propagate from ``t_{k-1}`` to ``t_k``.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

__all__ = ["ImuSamples", "GnssFixes", "MissionLog", "Truth"]


@dataclasses.dataclass(frozen=True)
class ImuSamples:
    """IMU samples in body FRD.

    stamp_ns: (N,) int64, strictly increasing.
    gyro_frd: (N, 3) rad/s, mean angular rate over the interval ending at the stamp.
    accel_frd: (N, 3) m/s^2, mean specific force over that interval.
    q_ned_frd: optional (N, 4) w,x,y,z AHRS orientation carried by the message (NaN rows where
        the message had none), for optional aiding.
    topic: where the samples came from (for error messages and summaries).
    """

    stamp_ns: np.ndarray
    gyro_frd: np.ndarray
    accel_frd: np.ndarray
    q_ned_frd: Optional[np.ndarray] = None
    topic: str = "/imu/data"

    def __post_init__(self):
        n = self.stamp_ns.shape[0]
        if self.gyro_frd.shape != (n, 3) or self.accel_frd.shape != (n, 3):
            raise ValueError(
                f"IMU arrays disagree in shape: stamp {self.stamp_ns.shape}, "
                f"gyro {self.gyro_frd.shape}, accel {self.accel_frd.shape}"
            )

    @property
    def n(self) -> int:
        return int(self.stamp_ns.shape[0])


@dataclasses.dataclass(frozen=True)
class GnssFixes:
    """Position fixes of one GNSS antenna.

    stamp_ns: (M,) int64, strictly increasing (receiver time stamps on the IMU clock).
    lla: (M, 3) geodetic latitude (deg), longitude (deg), ellipsoidal height (m), WGS84.
    cov_ned: (M, 3, 3) m^2 position covariance in NED as carried by the message, NaN where the
        message's covariance is unknown (then the configuration's sigmas are used).
    topic: source topic name.
    """

    stamp_ns: np.ndarray
    lla: np.ndarray
    cov_ned: np.ndarray
    topic: str

    def __post_init__(self):
        m = self.stamp_ns.shape[0]
        if self.lla.shape != (m, 3) or self.cov_ned.shape != (m, 3, 3):
            raise ValueError(
                f"GNSS arrays of {self.topic} disagree in shape: stamp {self.stamp_ns.shape}, "
                f"lla {self.lla.shape}, cov {self.cov_ned.shape}"
            )

    @property
    def n(self) -> int:
        return int(self.stamp_ns.shape[0])


@dataclasses.dataclass(frozen=True)
class Truth:
    """Simulated truth at the IMU stamps (tests, examples): body origin in NED w.r.t. origin_lla."""

    stamp_ns: np.ndarray  # (N,)
    p_ned: np.ndarray  # (N, 3) m
    v_ned: np.ndarray  # (N, 3) m/s
    R_ned_frd: np.ndarray  # (N, 3, 3)
    accel_bias: np.ndarray  # (N, 3) m/s^2
    gyro_bias: np.ndarray  # (N, 3) rad/s


@dataclasses.dataclass(frozen=True)
class MissionLog:
    """One mission: IMU, GNSS antennas by role ("primary", "secondary"), and bookkeeping.

    counts: per topic, how many messages were read, skipped (and why, e.g. ``no_fix``) and
        repaired (e.g. ``duplicate_dropped``, ``reordered``); reported in ``summary.json``.
    origin_lla: optional local-frame origin; when None the estimators use the first fix.
    """

    source: str
    imu: ImuSamples
    gnss: dict[str, GnssFixes]
    counts: dict[str, dict[str, int]] = dataclasses.field(default_factory=dict)
    origin_lla: Optional[np.ndarray] = None
    truth: Optional[Truth] = None

    def head(self, seconds: float) -> "MissionLog":
        """The first ``seconds`` of the mission (IMU samples, fixes and truth stamped within
        ``seconds`` of the first IMU stamp; the same ``origin_lla`` and counts), e.g. for a
        cheap first fit of long missions (:func:`jaxslam.tuning.optimize.fit`)."""
        if self.imu.n == 0:
            return self
        end = int(self.imu.stamp_ns[0]) + int(round(seconds * 1e9))

        def cut(obj, stamp):
            k = int(np.searchsorted(stamp, end, side="right"))
            fields = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
            return dataclasses.replace(
                obj, **{n: v[:k] for n, v in fields.items() if isinstance(v, np.ndarray) and v.shape[:1] == stamp.shape}
            )

        return dataclasses.replace(
            self,
            imu=cut(self.imu, self.imu.stamp_ns),
            gnss={r: cut(f, f.stamp_ns) for r, f in self.gnss.items()},
            truth=None if self.truth is None else cut(self.truth, self.truth.stamp_ns),
        )

    @property
    def duration_s(self) -> float:
        """Seconds from the first to the last IMU sample (0 without samples)."""
        if self.imu.n < 2:
            return 0.0
        return float(self.imu.stamp_ns[-1] - self.imu.stamp_ns[0]) * 1e-9
