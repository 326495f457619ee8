"""Initial alignment from the log alone (host-side, numpy).

* Roll and pitch from the mean specific force over a short window (levelling): at rest or in
  periodic wave motion the mean body specific force is ``f = -R^T g``, so
  ``roll = atan2(-f_y, -f_z)``, ``pitch = atan2(f_x, sqrt(f_y^2 + f_z^2))`` (Groves 2013, 5.6.2).
* Heading from the dual-antenna baseline: the fixed body baseline ``b = l_2 - l_1`` is levelled
  with roll/pitch and compared with the NED baseline of the two fixes.
* Single antenna: in-motion alignment from the GNSS course once the vehicle has moved far
  enough between two fixes (heading = course, i.e. sideslip assumed small; the yaw sigma is at
  least ``min_course_sigma_deg`` to cover sideslip/crab so the filter stays consistent while it
  converges).
* Two antennas whose configured body baseline is degenerate (horizontal length below
  ``min_baseline_m``, e.g. lever arms set to zero before ``jaxslam calibrate``): the baseline
  cannot give a heading, so the GNSS-course alignment of the primary antenna is used instead
  and a warning says so (``method = "gnss_course"``).

The initial covariance combines the configured sigmas with what the data support: the levelling
error from the accelerometer bias uncertainty (``sigma_ba / g``) and the spread of the
specific force in the window, the baseline heading error from the antenna sigmas.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from jaxslam.lie import euler as _euler

__all__ = ["Alignment", "AlignmentError", "level", "align"]

log = logging.getLogger("jaxslam.alignment")


class AlignmentError(ValueError):
    """The log does not allow an initial alignment (too short, no fix, never moves, ...)."""


@dataclasses.dataclass(frozen=True)
class Alignment:
    start_index: int  # IMU index of the initial state
    R: np.ndarray  # (3, 3) body FRD -> NED
    v: np.ndarray  # (3,) m/s
    p: np.ndarray  # (3,) m NED
    sigmas: np.ndarray  # (15,) 1-sigma of the initial error state
    method: str  # "dual_antenna" or "gnss_course"


def level(accel_frd: np.ndarray) -> tuple[float, float, float]:
    """``(roll, pitch, spread)`` from specific-force samples (M, 3); spread is the rms
    deviation angle of the samples from their mean direction (rad), a levelling-noise proxy."""
    f = accel_frd.mean(axis=0)
    roll = float(np.arctan2(-f[1], -f[2]))
    pitch = float(np.arctan2(f[0], np.hypot(f[1], f[2])))
    g = np.linalg.norm(f)
    dev = accel_frd - f
    spread = float(np.sqrt(np.mean(np.sum(dev[:, :2] ** 2, axis=1))) / max(g, 1e-9))
    return roll, pitch, spread / np.sqrt(max(len(accel_frd), 1))


def align(
    imu_stamp_ns: np.ndarray,
    accel_frd: np.ndarray,
    fixes: list[tuple[np.ndarray, np.ndarray]],
    lever_arms: np.ndarray,
    sigma_h: np.ndarray,
    *,
    window_s: float,
    sigma_position: float,
    sigma_velocity: float,
    sigma_roll_pitch: float,
    sigma_yaw: float,
    sigma_accel_bias: float,
    sigma_gyro_bias: float,
    gravity: float,
    min_move_m: float = 5.0,
    min_course_sigma_deg: float = 10.0,
    min_baseline_m: float = 0.05,
) -> Alignment:
    """Align from IMU (stamps (N,), specific force (N, 3) FRD) and GNSS fixes per antenna
    ``(stamp_ns (M,), y_ned (M, 3))`` (antenna 0 = primary), lever arms (A, 3) FRD.

    Angles in rad, distances in m. A body baseline ``l_2 - l_1`` shorter than ``min_baseline_m``
    horizontally falls back to the GNSS course (logged). Raises :class:`AlignmentError` with the
    reason."""
    t = np.asarray(imu_stamp_ns, dtype=np.int64)
    if t.size < 3:
        raise AlignmentError("fewer than 3 IMU samples")
    t1, y1 = fixes[0]
    if t1.size == 0:
        raise AlignmentError("no usable GNSS fix on the primary antenna")
    win_ns = int(window_s * 1e9)
    earliest = t[0] + win_ns
    method = "gnss_course"
    k_fix = None
    yaw = None
    sig_yaw = max(sigma_yaw, np.deg2rad(min_course_sigma_deg))  # course alignment
    v0 = np.zeros(3)

    two = len(fixes) > 1 and fixes[1][0].size > 0
    if two:
        base_cfg = np.asarray(lever_arms[1], float) - np.asarray(lever_arms[0], float)
        if np.hypot(base_cfg[0], base_cfg[1]) < min_baseline_m:
            log.warning(
                "the configured antenna baseline (secondary minus primary lever arm) is %.3f m "
                "horizontally, below %.3f m: no dual-antenna heading; aligning the heading from "
                "the GNSS course of the primary antenna instead",
                float(np.hypot(base_cfg[0], base_cfg[1])), min_baseline_m,
            )
            two = False
    if two:
        t2, y2 = fixes[1]
        common, i1, i2 = np.intersect1d(t1, t2, return_indices=True)
        ok = (common > earliest) & (common < t[-1])
        if ok.any():
            j = int(np.argmax(ok))
            k_fix = (int(i1[j]), int(i2[j]))
            method = "dual_antenna"
    if method == "gnss_course":
        ok = np.nonzero((t1 > earliest) & (t1 < t[-1]))[0]
        found = None
        for a in ok:
            later = ok[(ok > a) & (t1[ok] - t1[a] < 10_000_000_000)]
            if later.size == 0:
                continue
            d = np.linalg.norm(y1[later, :2] - y1[a, :2], axis=1)
            hit = np.nonzero(d >= min_move_m)[0]
            if hit.size:
                found = (int(a), int(later[hit[0]]))
                break
        if found is None:
            why = "single-antenna" if len(fixes) < 2 else "course (antenna baseline too short)"
            raise AlignmentError(
                f"{why} in-motion alignment needs the vehicle to move "
                f"{min_move_m} m within 10 s; it never did"
            )
        a, b = found
        dn = y1[b] - y1[a]
        dt = (t1[b] - t1[a]) * 1e-9
        yaw = float(np.arctan2(dn[1], dn[0]))
        v0 = dn / dt
        k_fix = (b,)
    t_fix = int(t1[k_fix[0]])
    start = int(np.searchsorted(t, t_fix, side="left")) - 1
    w0 = int(np.searchsorted(t, t[start] - win_ns, side="left"))
    roll, pitch, spread = level(np.asarray(accel_frd)[max(w0, 0) : start + 1])
    lev = _euler.euler_to_matrix_jit(np.array([roll, pitch, 0.0]))
    lev = np.asarray(lev)
    if method == "dual_antenna":
        y2f = fixes[1][1][k_fix[1]]
        y1f = y1[k_fix[0]]
        base_b = lever_arms[1] - lever_arms[0]
        base_level = lev @ base_b
        d = y2f - y1f
        yaw = float(np.arctan2(d[1], d[0]) - np.arctan2(base_level[1], base_level[0]))
        blen = np.linalg.norm(base_level[:2])
        if blen < 0.05:
            raise AlignmentError(f"antenna baseline is {blen:.3f} m horizontally: too short for heading")
        # 1.5x the single-epoch baseline-heading sigma (margin for the levelling coupling)
        sig_yaw = max(1.5 * float(np.hypot(sigma_h[0], sigma_h[1])) / blen, np.deg2rad(0.5))
        # velocity from the primary fixes around the alignment epoch
        i = k_fix[0]
        if i + 1 < t1.size:
            v0 = (y1[i + 1] - y1[i]) / ((t1[i + 1] - t1[i]) * 1e-9)
    R = np.asarray(_euler.euler_to_matrix_jit(np.array([roll, pitch, yaw])))
    p0 = y1[k_fix[0]] - R @ lever_arms[0]
    sig_rp = float(np.hypot(max(sigma_roll_pitch, 3.0 * spread), sigma_accel_bias / gravity))
    sig_v = sigma_velocity
    sigmas = np.concatenate(
        [
            np.full(3, sigma_position),
            np.full(3, sig_v),
            np.array([sig_rp, sig_rp, sig_yaw]),
            np.full(3, sigma_accel_bias),
            np.full(3, sigma_gyro_bias),
        ]
    )
    return Alignment(start_index=start, R=R, v=np.asarray(v0, float), p=p0, sigmas=sigmas, method=method)
