"""Deferred-covariance filters over GNSS epochs: the result of :func:`jaxslam.filters.nav.run` with
the deferred-covariance ESKF core (or the preintegrated UKF-M's, below), with one scan step per
GNSS epoch instead of one per IMU sample.

The driver is generic over a core's :class:`jaxslam.filters.nav.EpochStage` (step 2 below): the
ESKF's is :data:`ESKF_STAGE`; the UKF-M with ``ukfm_propagation: preintegrated`` has the same
three properties (the mean does not read ``P``, its flushes happen on the same schedule, a flush
depends only on its segment's IMU samples, the mean and ``P``), and its stage
(:func:`jaxslam.filters.nav_ukfm.make_epoch_stage`) computes the IMU preintegration of every
flush segment at once (:func:`jaxslam.filters.nav_ukfm.epoch_segments`), then propagates the
sigma points through each segment in order. The text below describes the ESKF.

Why it is the same filter
-------------------------
In ``nav.run`` every slot (event of the blocked timeline) does ``eskf.predict_deferred``
(nominal strapdown step; ``R_k dt``, ``R_k f_k dt``, ``dt`` added to the pending sums; a flush
of the covariance when the pending time reaches ``interval_s``), then the GNSS updates present
(each flushes first), and every block ends with a flush. Three facts make the slots of one
epoch (the slots up to and including the next slot with an update) independent of ``P``:

* the nominal state between two updates depends only on the state after the first one and on
  the IMU samples: the strapdown step does not read ``P``;
* *when* a flush happens depends only on the inputs: the pending time is a sum of the slots'
  ``dt`` reset at every flush, flushes happen at ``T >= interval_s``, at slots with an update
  and at block ends. :func:`build_epoch_layout` replays that schedule on the host with the same
  float64 additions in the same order, so every flush decision is bit-identical;
* what a flush does depends only on the sums of its segment (``eskf.PendingCov``) and on ``P``.

Padding slots (``dt = 0``, no update) are exact no-ops of ``predict_deferred`` (``Exp(0) = I``
in the kernel, zero increments) and are dropped; a block-end flush that fell on padding is
moved to the last real slot before it (where the pending time is the same).

Layout
------
Epoch ``e`` holds ``M`` slots (real slots, then ``dt = 0`` padding): the slots after the previous
update up to and including the next update slot; longer stretches without a fix (dropouts, the
tail) are split into several epochs whose last slot has no update. Per epoch, in one scan step:

1. the nominal states before/after every slot, parallel in time (:func:`nominal_prefix`):
   biases ``exp(-t_k / tau) b_0``, attitude as a prefix product of the pairs
   ``(Exp(-w_ie dt_k), Exp(phi_k))`` (``R_{k+1} = Exp(-w_ie dt_k) R_k Exp(phi_k)``), velocity
   and position as the prefix composition of the affine maps ``(v, p) -> (A_k v + c_k,
   p + B_k v + d_k)`` of the strapdown step (Coriolis term included); each prefix is a
   Hillis-Steele scan of ``ceil(log2 M)`` elementwise levels;
2. the pending sums of every flush segment at once (a one-hot ``(S + 1, M)`` matrix product of
   the per-slot ``[R_k dt_k, R_k f_k dt_k, dt_k]``; row 0 also gets the pending sums carried in,
   row ``n_flush`` is carried out), their ``(F, Qd)`` batched over the S segments (the Van Loan
   series of ``van_loan_auto``, order 6 with two squarings, evaluated with the block sparsity of
   the error dynamics; its Pade branch only under a ``cond`` when some segment needs it), then
   ``P <- sym(F P F^T + Qd)`` for the segment rows in order (the ``P`` history is kept for the
   block-end records);
3. the epoch's updates by ``nav.step`` itself (with a predict that does nothing; the pending
   sums are already flushed, so its ``flush`` is the identity), so gating, the modes, message covariances and the diagnostics are
   literally those of ``nav.run``.

The block-end states are picked from the per-epoch prefix states and ``P`` history (host
indices), the per-slot diagnostics are scattered back to the ``(B, K)`` slots. The result is a
:class:`jaxslam.filters.nav.RunOutput` equal to ``nav.run``'s up to the rounding of the
summation orders (prefix products, segment sums), ~1e-13 relative on a state and far below the
filter's noise after an hour (``tests/test_nav_epochs.py``).

Cost: per epoch a fixed number of XLA thunks (~280 for 40 IMU slots and two antennas, of which
~135 are the two updates and ~65 the covariance flushes) instead of ~80 per IMU slot. Small
matrix products inside the prefix levels are spelled as broadcast multiply-adds (:func:`_bmm`,
:func:`jaxslam.kernels._ins.mm_terms`) so that XLA fuses each level into a few loops rather than emitting a
library call per product. ``run_filter`` asks for per-epoch diagnostics (``slot_diag=False``):
scattering them into ``nav.run``'s dense (B, K) slot arrays cost 8-14% of the run
(interleaved runs of 10 min and 1 h).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from jaxslam.filters import eskf, nav
from jaxslam.filters.eskf import FilterState, PendingCov
from jaxslam.filters.gaussian import symmetrize
from jaxslam.kernels import _ins as _kins
from jaxslam.models import ins
from jaxslam.models.discretize import van_loan

__all__ = [
    "EpochLayout",
    "build_epoch_layout",
    "nominal_prefix",
    "nominal_sequential",
    "run_epochs",
    "ESKF_STAGE",
]


class EpochLayout(eqx.Module):
    """Timeline slots regrouped into E epochs of M slots (host-built, :func:`build_epoch_layout`).

    dt (E, M) s; gyro, accel (E, M, 3) the covering IMU samples (FRD); seg (E, M) int flush
    segment of each slot (0..S; padding in segment ``n_flush``); n_flush (E,) flushes in the
    epoch; fix_gyro (E, 3), fix_y (E, A, 3) m, fix_cov (E, A, 3, 3) m^2, fix_has (E, A) the
    inputs of the epoch's last slot for the updates (``has`` all False: no update);
    rec_x (E, J) index of the prefix state of each record (state after slot ``rec_x - 1``),
    rec_p (E, J) index into the epoch's ``P`` history (0 = at epoch start, r + 1 = after flush
    row r), rec_post (E, J) record the post-update state; block_rec (B,) record of each block
    (``e * J + j``, ``-1`` = the initial state); diag_slot (E,) flat slot ``b * K + k`` of the
    epoch's update (``B * K`` when none). Static: B, K, interval_s, mode.
    """

    dt: Float[Array, "E M"]
    gyro: Float[Array, "E M 3"]
    accel: Float[Array, "E M 3"]
    seg: Int[Array, "E M"]
    n_flush: Int[Array, " E"]
    fix_gyro: Float[Array, "E 3"]
    fix_y: Float[Array, "E A 3"]
    fix_cov: Float[Array, "E A 3 3"]
    fix_has: Bool[Array, "E A"]
    rec_x: Int[Array, "E J"]
    rec_p: Int[Array, "E J"]
    rec_post: Bool[Array, "E J"]
    block_rec: Int[Array, " B"]
    diag_slot: Int[Array, " E"]
    B: int = eqx.field(static=True)
    K: int = eqx.field(static=True)
    n_segments: int = eqx.field(static=True)
    interval_s: float = eqx.field(static=True)
    mode: str = eqx.field(static=True)
    yaw_aiding: bool = eqx.field(static=True, default=False)


def _round_up(n: int, m: int) -> int:
    return -(-max(n, 1) // m) * m


def _update_slots(has: np.ndarray, mode: str, yaw_aiding: bool = False) -> np.ndarray:
    """(..., A) -> (...) slots where ``nav.step`` applies an update (and flushes): any antenna in
    mode "positions"; the primary in "position_heading" (the heading needs both, after it); with
    ``yaw_aiding`` also the slots of the last stream (AHRS yaw)."""
    gnss = has[..., :-1] if yaw_aiding else has
    upd = gnss[..., 0] if mode == "position_heading" else gnss.any(axis=-1)
    return (upd | has[..., -1]) if yaw_aiding else upd


def _flush_schedule(dt: np.ndarray, upd: np.ndarray, interval_s: float, pending_t0: float) -> np.ndarray:
    """(B, K) bool: a flush that changes ``P`` happens after the slot, replaying ``nav.run``:
    ``T += dt``; flush if ``T >= interval_s`` (``predict_deferred``), or ``T > 0`` at an update
    slot (``core.flush`` before the update) or at the block's last slot. Vectorised over blocks
    (every block starts with ``T = 0``: the previous one ended with a flush), same float64
    additions in the same order as the scan."""
    B, K = dt.shape
    T = np.zeros(B)
    T[0] = pending_t0
    out = np.zeros((B, K), dtype=bool)
    for k in range(K):
        T = T + dt[:, k]
        f = (T >= interval_s) | ((upd[:, k] | (k == K - 1)) & (T > 0.0))
        out[:, k] = f
        T = np.where(f, 0.0, T)
    return out


def build_epoch_layout(
    arrays: dict[str, np.ndarray],
    interval_s: float,
    mode: str = "positions",
    epoch_len: int | None = None,
    epoch_multiple: int = 8,
    n_epochs: int | None = None,
    pending_t0: float = 0.0,
    yaw_aiding: bool = False,
    n_segments: int | None = None,
    n_records: int | None = None,
) -> EpochLayout:
    """Regroup :meth:`Timeline.arrays` (leading axes (B, K)) into GNSS epochs (host, numpy).

    interval_s: the ESKF's ``covariance_interval_s`` (> 0); mode: ``NavFilterParams.mode``;
    epoch_len: slots per epoch M (None: the 99th percentile of the distances between update
    slots, rounded up to ``epoch_multiple``; longer stretches are split); n_epochs: pad E to
    this (must be enough) so that missions share a compiled scan; pending_t0: ``fs0.pending.T``
    of the initial state the layout will be run from (0 for ``initial_filter_state`` and for
    every block-end state); yaw_aiding: ``NavFilterParams.yaw_aiding`` (the last stream is AHRS
    yaw); n_segments, n_records: at least this many flush rows S and block records J per epoch
    (their shapes, so that chunks of one mission share a compilation).
    """
    if not interval_s > 0.0:
        raise ValueError("the epoch layout needs the deferred-covariance ESKF (interval_s > 0)")
    dt = np.asarray(arrays["dt"], dtype=np.float64)
    has = np.asarray(arrays["has"], dtype=bool)
    B, K, A = has.shape
    upd = _update_slots(has, mode, yaw_aiding)
    flush = _flush_schedule(dt, upd, interval_s, pending_t0)

    # --- real slots (flat order); a flush on a padding slot moves to the last real slot before
    dtf, updf, flf = dt.reshape(-1), upd.reshape(-1), flush.reshape(-1)
    keep = (dtf != 0.0) | updf
    idx = np.arange(B * K)
    last_kept = np.maximum.accumulate(np.where(keep, idx, -1))
    moved = flf & ~keep
    if np.any(moved & (last_kept < 0)):
        raise ValueError("a flush of the initial pending sums before any slot: flush fs0 first")
    flf = flf & keep
    flf[last_kept[moved]] = True
    real = np.flatnonzero(keep)
    n_real = real.size
    if n_real == 0:
        real = np.array([0])  # one no-op epoch (all padding); states are fs0
    upd_r, fl_r = updf[real], flf[real]
    upd_r = upd_r & keep[real]

    # --- epochs: cut after every update slot, split stretches longer than M
    ends = np.flatnonzero(upd_r)
    starts = np.concatenate([[0], ends + 1])
    stops = np.concatenate([ends + 1, [real.size]])
    ok = stops > starts
    starts, stops = starts[ok], stops[ok]
    lengths = stops - starts
    M = int(epoch_len) if epoch_len else _round_up(int(np.ceil(np.percentile(lengths, 99))), epoch_multiple)
    # pieces of M slots at most per stretch, the short one first (the update slot ends a full one)
    n_chunks = -(-lengths // M)
    first = lengths - (n_chunks - 1) * M
    st = np.repeat(np.arange(lengths.size), n_chunks)  # stretch of each piece
    j = np.arange(st.size) - np.repeat(np.cumsum(n_chunks) - n_chunks, n_chunks)  # piece in stretch
    p0 = starts[st] + np.where(j == 0, 0, first[st] + (j - 1) * M)
    p1 = np.where(j == n_chunks[st] - 1, stops[st], starts[st] + first[st] + j * M)
    E_need = st.size
    E = E_need if n_epochs is None else int(n_epochs)
    if E < E_need:
        raise ValueError(f"n_epochs {E} is smaller than the {E_need} epochs the timeline needs")

    # --- slot table (E, M) of positions in ``real`` (-1 padding)
    pos = np.full((E, M), -1, dtype=np.int64)
    m_idx = np.arange(M)[None, :]
    pos[:E_need] = np.where(m_idx < (p1 - p0)[:, None], p0[:, None] + m_idx, -1)
    valid = pos >= 0
    src = np.where(valid, real[np.maximum(pos, 0)], 0)  # flat slot index
    fl_e = np.where(valid, fl_r[np.maximum(pos, 0)], False)
    if n_real == 0:
        valid[:] = False
        fl_e[:] = False
    n_flush = fl_e.sum(axis=1)
    before = np.cumsum(fl_e, axis=1) - fl_e  # flushes strictly before the slot
    seg = np.where(valid, before, n_flush[:, None])
    S = max(int(n_flush.max()), 1, int(n_segments or 1))

    def take(a, fill):
        flat = np.asarray(a).reshape((B * K,) + np.asarray(a).shape[2:])
        out = flat[src]
        mask = valid.reshape(valid.shape + (1,) * (out.ndim - 2))
        return np.where(mask, out, fill)

    dt_e = take(dt, 0.0)
    gyro_e = take(arrays["gyro"], 0.0)
    accel_e = take(arrays["accel"], 0.0)

    # --- the epoch's last slot: its inputs for the updates
    n_in = valid.sum(axis=1)
    last = np.where(n_in > 0, src[np.arange(E), np.maximum(n_in - 1, 0)], 0)
    last_upd = (n_in > 0) & updf[last] & keep[last]
    flat = lambda a: np.asarray(a).reshape((B * K,) + np.asarray(a).shape[2:])  # noqa: E731
    fix_has = np.where(last_upd[:, None], flat(has)[last], False)
    fix_gyro = flat(arrays["gyro"])[last]
    fix_y = np.where(last_upd[:, None, None], flat(arrays["y"])[last], 0.0)
    fix_cov = flat(arrays["cov"])[last]
    diag_slot = np.where(last_upd, last, B * K)

    # --- block records: the state after the last real slot at or before each block's end
    slot_epoch = np.full(B * K, -1)
    slot_m = np.full(B * K, -1)
    slot_epoch[src[valid]] = np.nonzero(valid)[0]
    slot_m[src[valid]] = np.nonzero(valid)[1]
    block_last = np.arange(B) * K + (K - 1)
    rec_slot = last_kept[block_last] if n_real else np.full(B, -1)
    rec_e = np.where(rec_slot >= 0, slot_epoch[np.maximum(rec_slot, 0)], -1)
    rec_m = np.where(rec_slot >= 0, slot_m[np.maximum(rec_slot, 0)], -1)
    # distinct (epoch, slot) records in time order; j = rank of a record within its epoch
    has_rec = rec_e >= 0
    keys = np.unique(rec_e[has_rec] * M + rec_m[has_rec])
    u_e, u_m = keys // M, keys % M
    u_j = np.arange(keys.size) - np.searchsorted(u_e, u_e, side="left")
    J = max(int(u_j.max()) + 1 if keys.size else 1, int(n_records or 1))
    rec_x = np.zeros((E, J), dtype=np.int64)
    rec_p = np.zeros((E, J), dtype=np.int64)
    rec_post = np.zeros((E, J), dtype=bool)
    cumfl = np.cumsum(fl_e, axis=1)  # flushes at or before the slot
    rec_x[u_e, u_j] = u_m + 1
    rec_p[u_e, u_j] = cumfl[u_e, u_m]
    rec_post[u_e, u_j] = last_upd[u_e] & (u_m == n_in[u_e] - 1)
    block_rec = np.full(B, -1, dtype=np.int64)
    if keys.size:
        k = np.searchsorted(keys, rec_e[has_rec] * M + rec_m[has_rec])
        block_rec[has_rec] = u_e[k] * J + u_j[k]
    return EpochLayout(
        dt=dt_e, gyro=gyro_e, accel=accel_e, seg=seg.astype(np.int32), n_flush=n_flush.astype(np.int32),
        fix_gyro=fix_gyro, fix_y=fix_y, fix_cov=fix_cov, fix_has=fix_has,
        rec_x=rec_x.astype(np.int32), rec_p=rec_p.astype(np.int32), rec_post=rec_post,
        block_rec=block_rec.astype(np.int32), diag_slot=diag_slot.astype(np.int32),
        B=B, K=K, n_segments=S, interval_s=float(interval_s), mode=mode, yaw_aiding=bool(yaw_aiding),
    )


# ============================================================================================
# Nominal propagation over an epoch
# ============================================================================================
def _bmm(a: Array, b: Array) -> Array:
    """Batched small matrix product ``a @ b`` (..., n, k) x (..., k, m) as one broadcast
    multiply-reduce: XLA fuses it with its neighbours into one loop (a ``dot`` per level would
    be a separate, slower thunk for these 3 x 3 / 4 x 4 matrices)."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def _prefix(combine, elems: Array, ident: Array) -> Array:
    """Inclusive Hillis-Steele scan over the leading axis (n) of one packed array under an
    associative ``combine(earlier, later)``: ``ceil(log2 n)`` levels, each one elementwise pass
    over the epoch (the shifted copy is padded with the identity, which ``combine`` leaves
    exact)."""
    n = elems.shape[0]
    o = 1
    while o < n:
        shifted = jnp.concatenate([jnp.broadcast_to(ident, (o,) + elems.shape[1:]), elems[:-o]], axis=0)
        elems = combine(shifted, elems)
        o *= 2
    return elems


def _compose_rot(a: Array, b: Array) -> Array:
    """Pairs ``[L, Q^T]`` (..., 2, 3, 3) of the map ``R -> L R Q``; ``b`` after ``a``:
    ``(L_b L_a, (Q_a Q_b)^T = Q_b^T Q_a^T)``, both "later times earlier"."""
    return _bmm(b, a)


def _compose_affine(a: Array, b: Array) -> Array:
    """``[G; H]`` (..., 7, 4) of the map ``(v, p) -> (A v + c, p + Bm v + d)`` with
    ``G = [[A, c], [0, 1]]``, ``H = [Bm, d]``; ``b`` after ``a``:
    ``[G_b G_a; H_a + H_b G_a] = [G_b; H_b] G_a + [0; H_a]``."""
    Ga = a[..., :4, :]
    return _kins.mm_terms(b, Ga) + jnp.concatenate([jnp.zeros_like(Ga), a[..., 4:, :]], axis=-2)


def nominal_prefix(
    x0: ins.NavState,
    gyro: Float[Array, "M 3"],
    accel: Float[Array, "M 3"],
    dt: Float[Array, " M"],
    params: ins.InsParams,
) -> ins.NavState:
    """The M + 1 nominal states ``x_0 .. x_M`` of ``M`` strapdown steps (``ins.propagate``, same
    equations), parallel in time; leading axis M + 1 on every field.

    Biases ``b_k = exp(-inv_tau t_k) b_0`` (``t_k`` the time before slot k); with them every
    step's ``phi_k``, ``J_l(phi_k) f_k``, ``Gamma_2(phi_k) f_k`` and ``Exp(phi_k)`` are known, the
    attitude is ``R_k = L_k R_0 Q_k`` with the prefix products ``L_k = Exp(-w dt_{k-1}) ..
    Exp(-w dt_0)``, ``Q_k = Exp(phi_0) .. Exp(phi_{k-1})``; then the step
    ``v+ = (I - 2 dt [w]x) v + dv + u dt``, ``p+ = p + (dt I - dt^2 [w]x) v + dp + u dt^2 / 2``
    with ``u = g - w x (dv + g dt)`` (``ins_step`` rewritten as affine in ``v``) is composed by
    a prefix scan. Equal to :func:`nominal_sequential` up to the rounding of the association
    order (tests: 1e-13)."""
    M = dt.shape[0]
    dtype = dt.dtype
    n = params.noise
    w = params.earth_rate_ned
    g = params.gravity_ned
    # exclusive prefix time t_k = sum_{j<k} dt_j (strictly lower-triangular ones)
    tri = jnp.tril(jnp.ones((M + 1, M), dtype), -1)
    t_all = tri @ dt  # (M + 1,): t_0 = 0 .. t_M
    ba_all = jnp.exp(-n.inv_tau_a * t_all)[:, None] * x0.ba
    bg_all = jnp.exp(-n.inv_tau_g * t_all)[:, None] * x0.bg
    f = accel - ba_all[:-1]
    om = gyro - bg_all[:-1]
    dt_ = dt[:, None]
    phi = om * dt_
    _, a, b, c, d = _kins.rot_coeffs(phi)
    pxf = _kins.cross(phi, f)
    ppxf = _kins.cross(phi, pxf)
    jl_f = f + b[:, None] * pxf + c[:, None] * ppxf
    g2_f = 0.5 * f + c[:, None] * pxf + d[:, None] * ppxf
    theta2 = jnp.sum(phi * phi, axis=-1)
    E = _kins._rodrigues(phi, theta2, a, b)
    R_e = _kins._small_exp(-w * dt_)
    R_h = _kins._small_exp(-0.5 * w * dt_)
    eye = jnp.eye(3, dtype=dtype)
    LQ = _prefix(_compose_rot, jnp.stack([R_e, jnp.swapaxes(E, -1, -2)], axis=1), jnp.stack([eye, eye]))
    R_after = _bmm(_bmm(LQ[:, 0], x0.R[None]), jnp.swapaxes(LQ[:, 1], -1, -2))
    R_all = jnp.concatenate([x0.R[None], R_after], axis=0)
    R_mid = _bmm(R_h, R_all[:-1])
    dv = _bmm(R_mid, jl_f[:, :, None])[..., 0] * dt_
    dp = _bmm(R_mid, g2_f[:, :, None])[..., 0] * dt_ * dt_
    W = jnp.broadcast_to(w, dv.shape)
    u = g - _kins.cross(W, dv + g * dt_)
    Wm = _hat(W)
    dt3 = dt[:, None, None]
    Av = eye - 2.0 * dt3 * Wm
    Bv = dt3 * eye - dt3 * dt3 * Wm
    cv = dv + u * dt_
    dpv = dp + 0.5 * u * dt_ * dt_
    last = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype), (M, 1, 4))
    GH = jnp.concatenate(
        [jnp.concatenate([Av, cv[:, :, None]], axis=2), last, jnp.concatenate([Bv, dpv[:, :, None]], axis=2)],
        axis=1,
    )
    ident = jnp.concatenate([jnp.eye(4, dtype=dtype), jnp.zeros((3, 4), dtype)])
    pre = _prefix(_compose_affine, GH, ident)
    v1 = jnp.concatenate([x0.v, jnp.ones((1,), dtype)])
    vp = jnp.sum(pre * v1, axis=-1)  # (M, 7): [A v0 + c, 1, Bm v0 + d]
    v_all = jnp.concatenate([x0.v[None], vp[:, 0:3]], axis=0)
    p_all = jnp.concatenate([x0.p[None], x0.p + vp[:, 4:7]], axis=0)
    return ins.NavState(R=R_all, v=v_all, p=p_all, ba=ba_all, bg=bg_all)


def nominal_sequential(
    x0: ins.NavState,
    gyro: Float[Array, "M 3"],
    accel: Float[Array, "M 3"],
    dt: Float[Array, " M"],
    params: ins.InsParams,
) -> ins.NavState:
    """Reference for :func:`nominal_prefix`: ``ins.propagate`` step by step (``lax.scan``), the
    M + 1 states stacked."""

    def step(x, u):
        x = ins.propagate(x, u[0], u[1], u[2], params)
        return x, x

    _, xs = jax.lax.scan(step, x0, (gyro, accel, dt))
    return jax.tree_util.tree_map(lambda a0, a: jnp.concatenate([a0[None], a]), x0, xs)


# ============================================================================================
# Covariance: the flush segments of an epoch
# ============================================================================================
def _error_dynamics_apply(Rm: Array, Rfm: Array, params: ins.InsParams):
    """``X -> A X`` for the mean error dynamics ``A`` of S segments (``eskf.pending_dynamics``:
    blocks ``I``, ``-2 W``, ``-[R f]x``, ``-R``, ``-W``, ``-R``, ``-I / tau``), X (S, 15, c), using
    the block sparsity of ``A``: two small products (3 x 9 and 3 x 6 blocks, fused multiply-reduce)
    instead of a dense 15 x 15 one."""
    W = _hat(params.earth_rate_ned)
    S = Rm.shape[0]
    Wb = jnp.broadcast_to(W, (S, 3, 3))
    C1 = jnp.concatenate([-2.0 * Wb, -_hat(Rfm), -Rm], axis=-1)  # (S, 3, 9) on rows 3..12
    C2 = jnp.concatenate([-Wb, -Rm], axis=-1)  # (S, 3, 6) on rows 6..9, 12..15
    ia, ig = params.noise.inv_tau_a, params.noise.inv_tau_g

    def apply(X):
        r1 = _kins.mm_terms(C1, X[:, 3:12])
        r2 = _kins.mm_terms(C2, jnp.concatenate([X[:, 6:9], X[:, 12:15]], axis=1))
        return jnp.concatenate([X[:, 3:6], r1, r2, -ia * X[:, 9:12], -ig * X[:, 12:15]], axis=1)

    return apply


def _hat(w: Array) -> Array:
    """``[w]x`` for w (..., 3) -> (..., 3, 3)."""
    z = jnp.zeros_like(w[..., 0])
    x, y, zz = w[..., 0], w[..., 1], w[..., 2]
    return jnp.stack(
        [jnp.stack([z, -zz, y], -1), jnp.stack([zz, z, -x], -1), jnp.stack([-y, x, z], -1)], -2
    )


def _series_batched(apply_A, GQG: Array, T: Array, order: int = 6, squarings: int = 2):
    """``van_loan_series(A, GQG, T, order, squarings)`` for S segments (``apply_A(X) = A X``,
    X (S, n, c); T (S,)): the same Horner / Lyapunov series with fewer matrix products: the F
    and T recursions run in lockstep on one product ``A [F | T_k]`` (``T_k`` is symmetric, so
    ``T_k A^T`` is the transpose of ``A T_k``), and each squaring is ``F [Qd | F]`` then
    ``(F Qd) F^T``."""
    n = GQG.shape[-1]
    S = T.shape[0]
    h = (T / (2.0**squarings))[:, None, None]
    eye = jnp.eye(n, dtype=GQG.dtype)
    F = jnp.broadcast_to(eye, (S, n, n))
    Tk = GQG[None] * h
    Qd = Tk
    for i in range(order):
        kF = order - i  # Horner index of F
        kT = i + 1  # series index of T
        X = apply_A(jnp.concatenate([F, Tk], axis=-1))
        F = eye + (X[..., :n] * h) / kF
        AT = X[..., n:]
        Tk = (AT + jnp.swapaxes(AT, -1, -2)) * (h / (kT + 1))
        Qd = Qd + Tk
    for _ in range(squarings):
        Y = jnp.einsum("sij,sjk->sik", F, jnp.concatenate([Qd, F], axis=-1))
        Qd = jnp.einsum("sij,skj->sik", Y[..., :n], F) + Qd
        F = Y[..., n:]
    return F, 0.5 * (Qd + jnp.swapaxes(Qd, -1, -2))


def _segment_flushes(SR, SRf, T, params: ins.InsParams):
    """``(F, Qd)`` (S, 15, 15) of S pending segments, as ``eskf.flush`` (``van_loan_auto``):
    the series with two squarings where ``|A|_1 T <= 1``, else the Pade exponential (computed
    only when some segment needs it)."""
    GQG = eskf.constant_noise_cov(params.noise)
    A = jax.vmap(lambda a, b, c: eskf.pending_dynamics(PendingCov(SR=a, SRf=b, T=c), params))(SR, SRf, T)
    small = jnp.max(jnp.sum(jnp.abs(A), axis=1), axis=-1) * T <= 1.0
    Ts = jnp.where(T > 0.0, T, 1.0)[:, None]
    apply_A = _error_dynamics_apply(SR / Ts[..., None], SRf / Ts, params)
    F, Qd = _series_batched(apply_A, GQG, T)

    def pade(FQ):  # one segment at a time (``lax.map``: one compiled body, not S)
        Fp, Qp = jax.lax.map(lambda at: van_loan(at[0], GQG, at[1]), (A, T))
        sel = small[:, None, None]
        return jnp.where(sel, FQ[0], Fp), jnp.where(sel, FQ[1], Qp)

    return jax.lax.cond(jnp.all(small), lambda FQ: FQ, pade, (F, Qd))


def _eskf_covariance(fs: FilterState, ep: dict, xs: ins.NavState, p_ins: ins.InsParams, S: int):
    """The deferred ESKF's :class:`jaxslam.filters.nav.EpochStage` covariance: the pending sums of
    every flush segment at once (one-hot product; row 0 also gets the sums carried in), their
    ``(F, Qd)`` batched, then ``P <- sym(F P F^T + Qd)`` for the rows in order."""
    dt = ep["dt"]
    R = xs.R[:-1]
    Rf = _kins.mv(R, ep["accel"] - xs.ba[:-1])
    contrib = jnp.concatenate([R.reshape(-1, 9) * dt[:, None], Rf * dt[:, None], dt[:, None]], axis=1)
    onehot = (ep["seg"][None, :] == jnp.arange(S + 1)[:, None]).astype(dt.dtype)
    pend = fs.pending
    carry_in = jnp.concatenate([pend.SR.reshape(9), pend.SRf, pend.T[None]])
    sums = onehot @ contrib + jnp.zeros((S + 1, 13), dt.dtype).at[0].set(carry_in)  # (S + 1, 13)
    SR, SRf, T = sums[:S, :9].reshape(S, 3, 3), sums[:S, 9:12], sums[:S, 12]
    F, Qd = _segment_flushes(SR, SRf, T, p_ins)
    P = fs.P
    hist = [P]
    for r in range(S):
        Pn = symmetrize(F[r] @ P @ F[r].T + Qd[r])
        P = jnp.where(r < ep["n_flush"], Pn, P)
        hist.append(P)
    out_row = sums[ep["n_flush"]]
    pend_out = PendingCov(SR=out_row[:9].reshape(3, 3), SRf=out_row[9:12], T=out_row[12])
    return jnp.stack(hist), P, pend_out


def _eskf_empty_pending(x: ins.NavState) -> PendingCov:
    B = x.v.shape[0]
    return jax.tree_util.tree_map(lambda z: jnp.broadcast_to(z, (B,) + z.shape), PendingCov.zeros(x.v.dtype))


ESKF_STAGE = nav.EpochStage(covariance=_eskf_covariance, empty_pending=_eskf_empty_pending)


def _no_predict(fs, gyro, accel, dt, params):
    return fs


def _pack_epochs(lay: EpochLayout) -> tuple[Array, Array]:
    """The per-epoch inputs as one float array (E, F) and one int array (E, G): one slice of
    each per scan step (``dt, gyro, accel, fix_gyro, fix_y, fix_cov, fix_has`` and
    ``seg, n_flush, rec_x, rec_p, rec_post``)."""
    E = lay.dt.shape[0]
    dtype = jnp.asarray(lay.dt).dtype
    fl = jnp.concatenate(
        [jnp.asarray(a, dtype).reshape(E, -1) for a in
         (lay.dt, lay.gyro, lay.accel, lay.fix_gyro, lay.fix_y, lay.fix_cov, lay.fix_has)], axis=1)
    it = jnp.concatenate(
        [jnp.asarray(a, jnp.int32).reshape(E, -1) for a in
         (lay.seg, lay.n_flush, lay.rec_x, lay.rec_p, lay.rec_post)], axis=1)
    return fl, it


def _unpack_epoch(rows: tuple[Array, Array], M: int, A: int, J: int) -> dict[str, Array]:
    """Inverse of :func:`_pack_epochs` for one epoch (static slices)."""
    fl, it = rows
    i = 0

    def take(n, shape):
        nonlocal i
        out = fl[i : i + n].reshape(shape)
        i += n
        return out

    ep = {"dt": take(M, (M,)), "gyro": take(3 * M, (M, 3)), "accel": take(3 * M, (M, 3)),
          "fix_gyro": take(3, (3,)), "fix_y": take(3 * A, (A, 3)), "fix_cov": take(9 * A, (A, 3, 3))}
    ep["fix_has"] = take(A, (A,)) > 0.5
    ep["seg"] = it[0:M]
    ep["n_flush"] = it[M]
    ep["rec_x"] = it[M + 1 : M + 1 + J]
    ep["rec_p"] = it[M + 1 + J : M + 1 + 2 * J]
    ep["rec_post"] = it[M + 1 + 2 * J : M + 1 + 3 * J] > 0
    return ep


def run_epochs(
    params: nav.NavFilterParams,
    fs0: FilterState,
    layout: EpochLayout,
    unroll: int = 1,
    checkpoint: bool = False,
    records: bool = True,
    core: nav.FilterCore | None = None,
    slot_diag: bool = True,
) -> nav.RunOutput:
    """A deferred-covariance filter over an :class:`EpochLayout`: equal to
    ``nav.run(core, params, fs0, arrays)`` for ``core = pipeline.make_core(..., cfg)`` with
    ``covariance_interval_s = layout.interval_s`` (pure, jit-able; ``fs0.pending`` must hold
    ``pending_t0`` of the layout). core: a core with an :class:`~jaxslam.filters.nav.EpochStage`
    (``core.epochs``; ``core.init`` is applied to ``fs0`` as ``nav.run`` does); None: the
    deferred ESKF (:data:`ESKF_STAGE`), the preintegrated UKF-M's is
    :func:`jaxslam.filters.nav_ukfm.make_core`'s. unroll: epochs per iteration of the scan; checkpoint:
    rematerialise each epoch in reverse mode (``jax.checkpoint`` of the scan body: reverse-mode
    memory is then the carried state per epoch, ~2 kB, instead of every intermediate).
    records: False for the objectives of tuning, which read only the updates: then no block-end
    states are kept (``states`` is None, ``final`` the state after the last epoch) and ``diag``
    has one entry per epoch (leading axis E; epochs without an update have ``attempted``
    False) instead of being scattered to the (B, K) slots; values equal the full run's.
    slot_diag: False keeps the block-end records but returns ``diag`` per epoch as well (the
    update of epoch ``e`` is at flat slot ``layout.diag_slot[e]``, ``b * K + k``): what
    ``pipeline.run_filter`` reads. The (B, K) slot arrays of ``nav.run``'s contract are ~0.2 GB
    per hour of 200 Hz IMU for the one slot in ~40 that holds a fix; filling them cost 8-14 %
    of the run."""
    yaw = bool(getattr(params, "yaw_aiding", False))
    if params.mode != layout.mode or yaw != layout.yaw_aiding:
        raise ValueError(f"layout built for mode {layout.mode!r} (yaw aiding {layout.yaw_aiding}), "
                         f"params have {params.mode!r} (yaw aiding {yaw})")
    if core is None:
        core = nav.FilterCore(predict=_no_predict, update=eskf.update, name="eskf", epochs=ESKF_STAGE)
    if core.epochs is None:
        raise ValueError(f"core {core.name!r} has no epoch stage (nav.FilterCore.epochs)")
    stage = core.epochs
    fs0 = core.init(fs0)
    if fs0.pending is None:
        raise ValueError("fs0 needs pending sums (deferred-covariance ESKF state)")
    p_ins = params.ins
    S = layout.n_segments
    n_ant = layout.fix_has.shape[1]
    # the update slot's flush is already in the segment rows (its pending record is empty when
    # the updates run, so the core's flush there would be the identity): no flush in the update core
    upd_core = nav.FilterCore(predict=_no_predict, update=core.update, name=core.name)
    upd_step = nav._slot_step(upd_core, params, n_ant)
    J = layout.rec_x.shape[1]

    M = layout.dt.shape[1]

    def epoch(fs: FilterState, rows: tuple[Array, Array]):
        ep = _unpack_epoch(rows, M, n_ant, J)
        xs = nominal_prefix(fs.x, ep["gyro"], ep["accel"], ep["dt"], p_ins)
        hist, P, pend_out = stage.covariance(fs, ep, xs, p_ins, S)
        x_end = jax.tree_util.tree_map(lambda a: a[-1], xs)
        fs_pre = FilterState(x=x_end, P=P, pending=pend_out)
        dtype = ep["dt"].dtype
        slot = {"dt": jnp.zeros((), dtype), "gyro": ep["fix_gyro"], "accel": jnp.zeros(3, dtype),
                "y": ep["fix_y"], "cov": ep["fix_cov"], "has": ep["fix_has"]}
        fs_post, diags = upd_step(fs_pre, slot)
        if not records:
            return fs_post, nav._pack_diag(diags)
        # records: [R (9), v, p, ba, bg, P (225)] per block ending in this epoch
        xflat = jnp.concatenate([xs.R.reshape(-1, 9), xs.v, xs.p, xs.ba, xs.bg], axis=1)
        post_flat = jnp.concatenate([fs_post.x.R.reshape(9), fs_post.x.v, fs_post.x.p, fs_post.x.ba,
                                     fs_post.x.bg, fs_post.P.reshape(-1)])
        pre = jnp.concatenate([xflat[ep["rec_x"]], hist.reshape(S + 1, -1)[ep["rec_p"]]], axis=1)
        rec = jnp.where(ep["rec_post"][:, None], post_flat[None], pre)
        return fs_post, jnp.concatenate([rec.reshape(-1), nav._pack_diag(diags)])

    body = jax.checkpoint(epoch) if checkpoint else epoch
    fs_end, out = jax.lax.scan(body, fs0, _pack_epochs(layout), unroll=unroll)
    dims = nav._stream_dims(params, n_ant)
    if not records:
        diags = nav._unpack_diag(out, dims)
        ll = sum(jnp.sum(jnp.where(d.accepted, d.loglik, 0.0)) for d in diags)
        return nav.RunOutput(states=None, diag=diags, loglik=ll, final=fs_end)
    n_rec = 21 + 225
    rec = out[:, : J * n_rec].reshape(-1, n_rec)
    pdiag = out[:, J * n_rec :]
    x0 = fs0.x
    first = jnp.concatenate([x0.R.reshape(9), x0.v, x0.p, x0.ba, x0.bg, fs0.P.reshape(-1)])
    rec = jnp.concatenate([first[None], rec])[layout.block_rec + 1]  # (B, n_rec)
    st_x = ins.NavState(R=rec[:, 0:9].reshape(-1, 3, 3), v=rec[:, 9:12], p=rec[:, 12:15],
                        ba=rec[:, 15:18], bg=rec[:, 18:21])
    all_P = rec[:, 21:].reshape(-1, 15, 15)

    empty = stage.empty_pending(st_x)
    before_any = layout.block_rec < 0  # blocks before any slot keep fs0's pending record

    def pend_of(z, a):
        return jnp.where(before_any.reshape((-1,) + (1,) * (z.ndim - 1)), a[None], z)

    pend0 = jax.tree_util.tree_map(pend_of, empty, fs0.pending)
    states = FilterState(x=st_x, P=all_P, pending=pend0)
    final = jax.tree_util.tree_map(lambda a: a[-1], states)
    if slot_diag:  # scattered to the (B, K) slots
        BK = layout.B * layout.K
        pdiag = jnp.zeros((BK + 1, pdiag.shape[-1]), pdiag.dtype).at[layout.diag_slot].set(pdiag, mode="drop")
        pdiag = pdiag[:BK].reshape(layout.B, layout.K, -1)
    diags = nav._unpack_diag(pdiag, dims)
    ll = sum(jnp.sum(jnp.where(d.accepted, d.loglik, 0.0)) for d in diags)
    return nav.RunOutput(states=states, diag=diags, loglik=ll, final=final)
