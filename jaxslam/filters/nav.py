"""INS/GNSS navigation filter driver: one ``lax.scan`` over the blocked timeline, for any filter
core (ESKF or UKF-M) given as a pair of pure functions ``predict`` / ``update``.

``run`` is a pure, jit-able, differentiable function of :class:`NavFilterParams` (noise
densities, GNSS sigmas, lever arms, time offset) and the initial :class:`FilterState`. Reverse
mode goes through the scan with ``jax.checkpoint`` on each block, so the memory of ``jax.grad``
grows with the number of blocks (output epochs), not with the number of IMU steps.

GNSS per event (sequential updates; exact for independent antenna noises):
* mode "positions": each available antenna's position through its lever arm (eq. 6, 3-D each);
* mode "position_heading": the primary position, then the baseline heading
  ``atan2(dE, dN)`` of the two antenna fixes (eq. 6 second row) when both are present;
* AHRS yaw aiding (``yaw_aiding``): the timeline's last stream, a yaw measurement of the body x
  axis (``y[0]``, rad), 1 dof, after the GNSS updates of the event.
"""

from __future__ import annotations

from typing import Callable, Optional

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Float

from jaxslam.filters.eskf import FilterState, UpdateResult
from jaxslam.models import gnss as gnss_model
from jaxslam.models import ins  # noqa: F401 (annotations)

__all__ = ["GnssParams", "NavFilterParams", "EpochStage", "FilterCore", "step", "run", "RunOutput"]


class GnssParams(eqx.Module):
    """GNSS model parameters for A antennas (index 0 = primary).

    lever_arm_frd (A, 3) m; sigma_h, sigma_v (A,) m; time_offset_s () s;
    sigma_heading (): rad, baseline-heading noise (mode "position_heading").
    """

    lever_arm_frd: Float[Array, "A 3"]
    sigma_h: Float[Array, " A"]
    sigma_v: Float[Array, " A"]
    time_offset_s: Float[Array, ""]
    sigma_heading: Float[Array, ""]


class NavFilterParams(eqx.Module):
    ins: ins.InsParams
    gnss: GnssParams
    gate_pos: Float[Array, ""]  # chi-square threshold, 3 dof (inf: no gating)
    gate_heading: Float[Array, ""]  # chi-square threshold, 1 dof
    mode: str = eqx.field(static=True, default="positions")
    use_message_covariance: bool = eqx.field(static=True, default=False)
    # AHRS yaw aiding: the timeline's last stream carries yaw measurements (y[0], rad) with
    # 1-sigma ``sigma_yaw_aid`` (rad), gated with ``gate_heading``
    yaw_aiding: bool = eqx.field(static=True, default=False)
    sigma_yaw_aid: Float[Array, ""] = eqx.field(default_factory=lambda: jnp.asarray(1.0))


def _identity(fs, params=None):
    return fs


class EpochStage(eqx.Module):
    """What the epoch engine (:func:`jaxslam.filters.nav_epochs.run_epochs`) needs of a core
    that defers its covariance propagation: the covariance flushes of one epoch and the
    ``pending`` record of a freshly flushed state.

    ``covariance(fs, ep, xs, ins_params, S) -> (hist, P, pending)``: ``fs`` the state at the
    epoch start, ``ep`` the epoch's slots (``dt`` (M,), ``gyro``, ``accel`` (M, 3), ``seg``
    (M,) flush segment of each slot, ``n_flush``), ``xs`` the M + 1 nominal states (leading
    axis); returns ``P`` at the epoch start and after each of the ``S`` flush rows ((S + 1, 15, 15),
    rows ``>= n_flush`` repeat the last), ``P`` after the epoch's flushes and the pending
    record carried out (the segment after the last flush). ``empty_pending(x)``: the pending
    record right after a flush at the states ``x`` (leading axis B)."""

    covariance: Callable = eqx.field(static=True)
    empty_pending: Callable = eqx.field(static=True)


class FilterCore(eqx.Module):
    """A filter as pure functions (ESKF or UKF-M): ``predict``, ``update``,
    ``flush(state, ins_params)`` (makes ``P`` current; identity unless the core defers
    covariance propagation) and ``init(state)`` (gives the initial state the ``pending`` record
    the core needs, e.g. the preintegrated UKF-M's; identity for the others, applied by
    :func:`run`); ``epochs``: the core's :class:`EpochStage` when it can run by the epoch
    engine (the deferred ESKF, the preintegrated UKF-M), else None."""

    predict: Callable = eqx.field(static=True)
    update: Callable = eqx.field(static=True)
    name: str = eqx.field(static=True)
    flush: Callable = eqx.field(static=True, default=_identity)
    init: Callable = eqx.field(static=True, default=_identity)
    epochs: Optional[EpochStage] = eqx.field(static=True, default=None)


class RunOutput(eqx.Module):
    """Filter run: state and covariance at the end of each block, per-slot diagnostics
    (``diag[j]`` for measurement stream j: antennas in order, then the heading in mode
    "position_heading"), total log-likelihood of the accepted updates, final state."""

    states: FilterState  # leading axis B
    diag: tuple[UpdateResult, ...]  # leading axes (B, K)
    loglik: Float[Array, ""]
    final: FilterState


def _antenna_R(p: NavFilterParams, a: int, cov: Array, use_msg: bool) -> Array:
    R = jnp.diag(jnp.stack([p.gnss.sigma_h[a] ** 2, p.gnss.sigma_h[a] ** 2, p.gnss.sigma_v[a] ** 2]))
    if use_msg:
        valid = jnp.all(jnp.isfinite(cov))
        R = jnp.where(valid, jnp.nan_to_num(cov), R)
    return R


def _cond_update(core, p_ins, fs, h, y, R, available, gate, residual=None):
    """``core.update`` only where a measurement is present (``lax.cond``: the update is not
    evaluated on the many IMU-only slots; under ``vmap`` it becomes a select)."""

    def do(fs):
        return core.update(
            core.flush(fs, p_ins), h, y, R, available=True, gate=gate, residual=residual
        )

    shapes = jax.eval_shape(do, fs)

    def skip(fs):
        empty = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes[1])
        return fs, empty

    return jax.lax.cond(available, do, skip, fs)


def _slot_step(core: FilterCore, p: NavFilterParams, n_ant: int):
    n_gnss = n_ant - 1 if p.yaw_aiding else n_ant

    def updates(fs: FilterState, s: dict) -> tuple[FilterState, tuple[UpdateResult, ...]]:
        diags = []
        n_pos = 1 if p.mode == "position_heading" else n_gnss
        for a in range(n_pos):
            lever = p.gnss.lever_arm_frd[a]

            def h(x, lever=lever):
                return gnss_model.antenna_position(x, lever, s["gyro"] - x.bg, p.gnss.time_offset_s)

            R = _antenna_R(p, a, s["cov"][a], p.use_message_covariance)
            fs, d = _cond_update(core, p.ins, fs, h, s["y"][a], R, s["has"][a], p.gate_pos)
            diags.append(d)
        if p.mode == "position_heading":
            base = p.gnss.lever_arm_frd[1] - p.gnss.lever_arm_frd[0]
            dy = s["y"][1] - s["y"][0]
            psi = jnp.arctan2(dy[1], dy[0])[None]
            R = (p.gnss.sigma_heading**2)[None, None]
            both = jnp.logical_and(s["has"][0], s["has"][1])
            fs, d = _cond_update(
                core,
                p.ins,
                fs,
                lambda x: gnss_model.baseline_heading(x, base)[None],
                psi,
                R,
                both,
                p.gate_heading,
                residual=lambda y, yh: gnss_model.wrap_angle(y - yh),
            )
            diags.append(d)
        if p.yaw_aiding:  # yaw of the body x axis (ZYX yaw) from the AHRS orientation
            fs, d = _cond_update(
                core,
                p.ins,
                fs,
                lambda x: gnss_model.baseline_heading(x, jnp.array([1.0, 0.0, 0.0]))[None],
                s["y"][-1][:1],
                (p.sigma_yaw_aid**2)[None, None],
                s["has"][-1],
                p.gate_heading,
                residual=lambda y, yh: gnss_model.wrap_angle(y - yh),
            )
            diags.append(d)
        return fs, tuple(diags)

    def step(fs: FilterState, s: dict) -> tuple[FilterState, tuple[UpdateResult, ...]]:
        fs = core.predict(fs, s["gyro"], s["accel"], s["dt"], p.ins)
        # one cond per slot around all the updates (fixes are on a few slots only), its
        # operand the state flattened to one vector: the skip branch then costs one copy
        # instead of one per state array and per stream
        flat, unravel = ravel_pytree(fs)
        dshape = jax.eval_shape(lambda f: updates(unravel(f), s)[1], flat)

        def do(flat):
            fs2, d = updates(unravel(flat), s)
            return ravel_pytree(fs2)[0], _pack_diag(d)

        def skip(flat):
            empty = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), dshape)
            return flat, _pack_diag(empty)

        flat, pd = jax.lax.cond(jnp.any(s["has"]), do, skip, flat)
        dims = tuple(d.innovation.shape[0] for d in dshape)
        return unravel(flat), _unpack_diag(pd, dims)

    return step


def step(
    core: FilterCore, params: NavFilterParams, fs: FilterState, slot: dict[str, Array]
) -> tuple[FilterState, tuple[UpdateResult, ...]]:
    """One timeline event: ``step(params, state, measurement) -> (state, diagnostics)``.

    ``slot`` holds one event of :meth:`Timeline.arrays` (``dt``, ``gyro``, ``accel``, ``y``,
    ``cov``, ``has``): propagate by ``dt`` with the IMU sample, then apply the fixes present."""
    return _slot_step(core, params, slot["y"].shape[0])(fs, slot)


def _pack_inputs(arrays: dict[str, Array], use_cov: bool) -> Array:
    """All per-slot inputs as one float array (B, K, F): one slice per scan step instead of
    one per input (``dt``, ``gyro``, ``accel``, ``y``, [``cov``], ``has`` as 0/1)."""
    B, K, A = arrays["has"].shape
    parts = [
        arrays["dt"][..., None],
        arrays["gyro"],
        arrays["accel"],
        arrays["y"].reshape(B, K, 3 * A),
    ]
    if use_cov:
        parts.append(arrays["cov"].reshape(B, K, 9 * A))
    parts.append(arrays["has"].astype(arrays["dt"].dtype))
    return jnp.concatenate([jnp.asarray(a) for a in parts], axis=-1)


def _unpack_slot(row: Array, n_ant: int, use_cov: bool) -> dict[str, Array]:
    """Inverse of :func:`_pack_inputs` for one slot (static slices)."""
    A = n_ant
    out = {"dt": row[0], "gyro": row[1:4], "accel": row[4:7], "y": row[7 : 7 + 3 * A].reshape(A, 3)}
    i = 7 + 3 * A
    if use_cov:
        out["cov"] = row[i : i + 9 * A].reshape(A, 3, 3)
        i += 9 * A
    else:
        out["cov"] = jnp.full((A, 3, 3), jnp.nan, row.dtype)
    out["has"] = row[i : i + A] > 0.5
    return out


def _pack_diag(diags: tuple[UpdateResult, ...]) -> Array:
    """Per-slot diagnostics of every stream as one vector (one output write per scan step)."""
    parts = []
    for d in diags:
        parts += [d.innovation, d.S.reshape(-1), jnp.stack([d.nis, d.loglik]),
                  jnp.stack([d.accepted, d.attempted]).astype(d.nis.dtype)]
    return jnp.concatenate(parts)


def _stream_dims(params: NavFilterParams, n_ant: int) -> tuple[int, ...]:
    """Innovation dimension of each measurement stream, in the order of ``RunOutput.diag``:
    3 per antenna (the first only in mode "position_heading", then the heading's 1), and 1 for
    AHRS yaw aiding (the last input column, not an antenna)."""
    yaw = bool(getattr(params, "yaw_aiding", False))
    n_gnss = n_ant - 1 if yaw else n_ant
    dims = (3,) * (1 if params.mode == "position_heading" else n_gnss)
    if params.mode == "position_heading":
        dims = dims + (1,)
    if yaw:
        dims = dims + (1,)
    return dims


def _unpack_diag(packed: Array, dims: tuple[int, ...]) -> tuple[UpdateResult, ...]:
    out, i = [], 0
    lead = packed.shape[:-1]
    for d in dims:
        nu = packed[..., i : i + d]
        S = packed[..., i + d : i + d + d * d].reshape(lead + (d, d))
        j = i + d + d * d
        out.append(UpdateResult(
            innovation=nu, S=S, nis=packed[..., j], loglik=packed[..., j + 1],
            accepted=packed[..., j + 2] > 0.5, attempted=packed[..., j + 3] > 0.5,
        ))
        i = j + 4
    return tuple(out)


def run(
    core: FilterCore,
    params: NavFilterParams,
    fs0: FilterState,
    arrays: dict[str, Array],
    checkpoint: bool = True,
    unroll: int = 1,
) -> RunOutput:
    """Run the filter over ``arrays`` (from :meth:`Timeline.arrays`, leading axes (B, K)).

    unroll: slots per iteration of the inner (per-block) scan (``lax.scan(unroll=)``).

    Layout for XLA: the per-slot inputs are packed into one array and the per-slot diagnostics
    of all streams into one output vector (one slice and one write per scan step), unpacked
    after the scan; the result is the same as scanning :func:`step` over the slots."""
    n_ant = arrays["y"].shape[2]
    use_cov = params.use_message_covariance
    step = _slot_step(core, params, n_ant)
    dims = _stream_dims(params, n_ant)

    def slot(fs, row):
        fs, diags = step(fs, _unpack_slot(row, n_ant, use_cov))
        return fs, _pack_diag(diags)

    def block(fs, blk):
        fs, diags = jax.lax.scan(slot, fs, blk, unroll=unroll)
        fs = core.flush(fs, params.ins)
        return fs, (fs, diags)

    if checkpoint:
        block = jax.checkpoint(block)
    fs0 = core.init(fs0)
    packed = _pack_inputs(arrays, use_cov)
    final, (states, pdiag) = jax.lax.scan(block, fs0, packed)
    diags = _unpack_diag(pdiag, dims)
    ll = sum(jnp.sum(jnp.where(d.accepted, d.loglik, 0.0)) for d in diags)
    return RunOutput(states=states, diag=diags, loglik=ll, final=final)
