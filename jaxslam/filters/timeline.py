"""Merge IMU and GNSS onto one time axis, in fixed-shape blocks for ``lax.scan`` (host, numpy).

Every IMU stamp and every GNSS stamp becomes an *event*: propagate from the previous event time
to the event time with the IMU sample whose interval ``(t_{k-1}, t_k]`` contains it (so a GNSS
fix is applied at its own stamp, not at the nearest IMU sample), then apply the fixes stamped
there. Events are grouped in blocks that end at the output stamps (every ``m``-th IMU sample);
blocks are padded to a common length ``K`` with ``dt = 0`` no-op slots, so one compiled scan
serves any mission and the estimator state is recorded once per block.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

__all__ = ["Timeline", "build_timeline"]


@dataclasses.dataclass(frozen=True)
class Timeline:
    """Fixed-shape event blocks. B blocks of K slots, A antennas.

    dt (B, K) s; gyro, accel (B, K, 3) the covering IMU sample (FRD); slot_stamp_ns (B, K)
    event stamps (-1 for padding); block_stamp_ns (B,) stamp at the end of each block (output
    stamps); t0_ns the stamp of the initial state; imu_used: number of IMU samples propagated;
    gnss_used per antenna; gnss_outside: fixes outside the IMU span (counted, not used).

    The fixes are stored per slot that holds one (a few slots in 40 at 200 Hz IMU and 5 Hz
    GNSS): fix_slot (F,) flat slot ``b * K + k`` (increasing), fix_y (F, A, 3) antenna positions
    NED (m), fix_cov (F, A, 3, 3) message covariance NED (m^2; NaN when unknown), fix_has (F, A).
    The dense per-slot views the scan consumes, y (B, K, A, 3), cov (B, K, A, 3, 3) and has
    (B, K, A), are built on demand (:attr:`y`, :attr:`cov`, :attr:`has`, :meth:`arrays` for a
    range of blocks): dense for a whole hour they would take ~170 MB.
    """

    dt: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    slot_stamp_ns: np.ndarray
    block_stamp_ns: np.ndarray
    t0_ns: int
    imu_used: int
    gnss_used: tuple[int, ...]
    gnss_outside: tuple[int, ...]
    fix_slot: np.ndarray
    fix_y: np.ndarray
    fix_cov: np.ndarray
    fix_has: np.ndarray

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.dt.shape + (self.fix_has.shape[1],)  # (B, K, A)

    def _dense(self, values: np.ndarray, fill, start: int, stop: int) -> np.ndarray:
        B, K, A = self.shape
        n = stop - start
        out = np.full((n * K,) + values.shape[1:], fill, dtype=values.dtype)
        lo, hi = np.searchsorted(self.fix_slot, [start * K, stop * K])
        out[self.fix_slot[lo:hi] - start * K] = values[lo:hi]
        return out.reshape((n, K) + values.shape[1:])

    def _range(self, start: int, stop: Optional[int]) -> tuple[int, int]:
        B = self.dt.shape[0]
        stop = B if stop is None else min(int(stop), B)
        start = min(max(int(start), 0), stop)
        return start, stop

    @property
    def y(self) -> np.ndarray:
        """(B, K, A, 3) antenna positions per slot (0 where none); a new dense array."""
        return self._dense(self.fix_y, 0.0, 0, self.dt.shape[0])

    @property
    def cov(self) -> np.ndarray:
        """(B, K, A, 3, 3) message covariances per slot (NaN where none); a new dense array."""
        return self._dense(self.fix_cov, np.nan, 0, self.dt.shape[0])

    @property
    def has(self) -> np.ndarray:
        """(B, K, A) whether the slot holds antenna a's fix; a new dense array."""
        return self._dense(self.fix_has, False, 0, self.dt.shape[0])

    def arrays(self, start: int = 0, stop: Optional[int] = None) -> dict[str, np.ndarray]:
        """The arrays the scan consumes for blocks ``start:stop`` (default all), leading axes
        (blocks, K): dt, gyro, accel, y, cov, has (the last three built dense for the range)."""
        start, stop = self._range(start, stop)
        return {
            "dt": self.dt[start:stop],
            "gyro": self.gyro[start:stop],
            "accel": self.accel[start:stop],
            "y": self._dense(self.fix_y, 0.0, start, stop),
            "cov": self._dense(self.fix_cov, np.nan, start, stop),
            "has": self._dense(self.fix_has, False, start, stop),
        }


def _sorted_unique(a: np.ndarray) -> np.ndarray:
    """``np.unique`` of a 1-D integer array by sorting (numpy 2's default hash-based unique
    takes ~0.7 s on the 0.7 M stamps of an hour of 200 Hz IMU, sorting ~0.03 s)."""
    a = np.sort(a, kind="stable")
    if a.size == 0:
        return a
    return a[np.concatenate([[True], a[1:] != a[:-1]])]


def build_timeline(
    imu_stamp_ns: np.ndarray,
    gyro: np.ndarray,
    accel: np.ndarray,
    gnss: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    start_index: int,
    output_every: int,
    block_size: int | None = None,
    block_multiple: int = 1,
) -> Timeline:
    """Build the blocked event timeline.

    imu_stamp_ns (N,), gyro/accel (N, 3); gnss: per antenna ``(stamp_ns (M,), y_ned (M, 3),
    cov_ned (M, 3, 3))``; start_index: IMU index of the initial state (alignment epoch);
    output_every: IMU samples per output block; block_size: pad K to this value (must be large
    enough) so that missions share a compiled scan; None = the smallest K that fits, rounded
    up to a multiple of ``block_multiple``.
    """
    t_imu = np.asarray(imu_stamp_ns, dtype=np.int64)
    n = t_imu.shape[0]
    if not 0 <= start_index < n - 1:
        raise ValueError(f"start index {start_index} leaves no IMU sample to propagate (N={n})")
    t0 = int(t_imu[start_index])
    t_end = int(t_imu[-1])
    n_ant = len(gnss)

    # --- event times: IMU stamps after t0, GNSS stamps inside (t0, t_end]
    times = [t_imu[start_index + 1 :]]
    used, outside = [], []
    for stamps, _, _ in gnss:
        stamps = np.asarray(stamps, dtype=np.int64)
        inside = (stamps > t0) & (stamps <= t_end)
        used.append(int(inside.sum()))
        outside.append(int((~inside).sum()))
        times.append(stamps[inside])
    ev_t = _sorted_unique(np.concatenate(times))
    n_ev = ev_t.shape[0]
    sample = np.searchsorted(t_imu, ev_t, side="left")  # t_{k-1} < t <= t_k
    prev_t = np.concatenate([[t0], ev_t[:-1]])
    ev_dt = (ev_t - prev_t).astype(np.float64) * 1e-9

    # fixes per event that holds one (not a dense per-event array: few events hold a fix)
    ev_of = []  # per antenna: event index of each fix inside the IMU span
    for stamps, _, _ in gnss:
        stamps = np.asarray(stamps, dtype=np.int64)
        ev_of.append(np.searchsorted(ev_t, stamps[(stamps > t0) & (stamps <= t_end)]))
    fix_ev = _sorted_unique(np.concatenate([np.zeros(0, np.int64)] + ev_of))
    n_fix = fix_ev.shape[0]
    fix_y = np.zeros((n_fix, n_ant, 3))
    fix_cov = np.full((n_fix, n_ant, 3, 3), np.nan)
    fix_has = np.zeros((n_fix, n_ant), dtype=bool)
    for a, (stamps, y, cov) in enumerate(gnss):
        stamps = np.asarray(stamps, dtype=np.int64)
        inside = (stamps > t0) & (stamps <= t_end)
        idx = np.searchsorted(fix_ev, ev_of[a])
        fix_y[idx, a] = np.asarray(y)[inside]
        fix_cov[idx, a] = np.asarray(cov)[inside]
        fix_has[idx, a] = True

    # --- blocks ending at every output_every-th IMU stamp (and at the last one)
    out_idx = np.arange(start_index + output_every, n, output_every)
    if out_idx.size == 0 or out_idx[-1] != n - 1:
        out_idx = np.concatenate([out_idx, [n - 1]])
    block_end = t_imu[out_idx]
    block_of = np.searchsorted(block_end, ev_t, side="left")  # end_{b-1} < t <= end_b
    n_blocks = block_end.shape[0]
    counts = np.bincount(block_of, minlength=n_blocks)
    k_need = int(counts.max())
    K = -(-k_need // block_multiple) * block_multiple if block_size is None else int(block_size)
    if K < k_need:
        raise ValueError(f"block size {K} is smaller than the {k_need} events one block needs")
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(n_ev) - first[block_of]

    def blockify(values, fill, dtype=None):
        arr = np.full((n_blocks, K) + values.shape[1:], fill, dtype=dtype or values.dtype)
        arr[block_of, slot] = values
        return arr

    return Timeline(
        dt=blockify(ev_dt, 0.0),
        gyro=blockify(np.asarray(gyro, dtype=np.float64)[sample], 0.0),
        accel=blockify(np.asarray(accel, dtype=np.float64)[sample], 0.0),
        slot_stamp_ns=blockify(ev_t, -1, np.int64),
        block_stamp_ns=block_end.astype(np.int64),
        t0_ns=t0,
        imu_used=int(n - 1 - start_index),
        gnss_used=tuple(used),
        gnss_outside=tuple(outside),
        fix_slot=(block_of[fix_ev] * K + slot[fix_ev]).astype(np.int64),
        fix_y=fix_y,
        fix_cov=fix_cov,
        fix_has=fix_has,
    )
