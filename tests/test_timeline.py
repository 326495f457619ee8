"""The blocked event timeline (jaxslam.filters.timeline): fixes stored per slot that holds one,
dense views equal to a plain per-fix placement, block ranges equal to slices of the whole."""

import numpy as np
import pytest

from jaxslam.filters.timeline import build_timeline


def _mission(seed=0, n=3000):
    rng = np.random.default_rng(seed)
    t_imu = np.cumsum(rng.integers(4_000_000, 6_000_000, n)).astype(np.int64)
    gyro, acc = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))

    def fixes(m, on_imu):
        st = np.sort(rng.integers(t_imu[0] - 10**8, t_imu[-1] + 10**8, m)).astype(np.int64)
        if on_imu:  # a third of them exactly on IMU stamps (an event shared with the IMU)
            st[::3] = t_imu[rng.integers(0, n, st[::3].size)]
        st = np.unique(st)
        return st, rng.normal(size=(st.size, 3)), rng.normal(size=(st.size, 3, 3))

    g = [fixes(300, True), fixes(250, False)]
    st = g[0][0][::2]  # a third stream sharing stamps with the first, unknown covariances
    g.append((st, rng.normal(size=(st.size, 3)), np.full((st.size, 3, 3), np.nan)))
    return t_imu, gyro, acc, g


@pytest.mark.parametrize("block_size", [None, 40])
def test_fixes_land_in_their_slots(block_size):
    t_imu, gyro, acc, g = _mission()
    start = 5
    tl = build_timeline(t_imu, gyro, acc, g, start, 20, block_size=block_size, block_multiple=8)
    B, K, A = tl.shape
    assert A == 3 and (block_size is None or K == block_size)
    y, cov, has = tl.y, tl.cov, tl.has
    assert y.shape == (B, K, A, 3) and cov.shape == (B, K, A, 3, 3) and has.shape == (B, K, A)
    flat_st = tl.slot_stamp_ns.reshape(-1)
    ref_y = np.zeros((B * K, A, 3))
    ref_cov = np.full((B * K, A, 3, 3), np.nan)
    ref_has = np.zeros((B * K, A), bool)
    for a, (st, ya, ca) in enumerate(g):
        inside = (st > t_imu[start]) & (st <= t_imu[-1])
        assert tl.gnss_used[a] == inside.sum() and tl.gnss_outside[a] == (~inside).sum()
        for s, yy, cc in zip(st[inside], ya[inside], ca[inside]):
            (i,) = np.nonzero(flat_st == s)[0]  # every fix stamp is exactly one event
            ref_y[i, a], ref_cov[i, a], ref_has[i, a] = yy, cc, True
    np.testing.assert_array_equal(has.reshape(-1, A), ref_has)
    np.testing.assert_array_equal(y.reshape(-1, A, 3), ref_y)
    np.testing.assert_array_equal(cov.reshape(-1, A, 3, 3), ref_cov)
    assert tl.fix_slot.size == ref_has.any(axis=1).sum()  # one stored row per slot with a fix
    assert np.all(np.diff(tl.fix_slot) > 0)


def test_block_ranges_are_slices_of_the_whole():
    t_imu, gyro, acc, g = _mission(seed=1)
    tl = build_timeline(t_imu, gyro, acc, g, 0, 20, block_multiple=8)
    whole = tl.arrays()
    assert set(whole) == {"dt", "gyro", "accel", "y", "cov", "has"}
    B = tl.shape[0]
    for s0, s1 in ((0, 7), (3, 50), (B - 4, B + 100), (B, B)):
        part = tl.arrays(s0, s1)
        for k, v in whole.items():
            np.testing.assert_array_equal(part[k], v[s0:s1], err_msg=f"{k} [{s0}:{s1}]")
