"""The epoch-layout ESKF (``nav_epochs.run_epochs``) against the per-slot scan ``nav.run`` with the
deferred-covariance ESKF core on the same inputs: states, covariances, pending sums, per-slot
innovations / S / NIS / log-likelihood / accepted / attempted, total log-likelihood.

Tolerance (``_close``): ``|a - b| <= 1e-9 |b| + 1e-9 max|b|`` per field (the second term is the
absolute tolerance for entries that are ~0, scaled to the field, so that it is not vacuous for
covariances of 1e-8 m^2); booleans exactly. Measured differences are ~1e-13 of the field scale
(rounding of the different summation orders only)."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxslam  # noqa: F401
from _mc import noisy_log, truth_run
from jaxslam import pipeline
from jaxslam.config import Config, FilterConfig, GnssConfig, InitialConfig
from jaxslam.filters import eskf, nav, nav_epochs, nav_ukfm
from jaxslam.filters.eskf import FilterState, PendingCov
from jaxslam.lie import so3
from jaxslam.models import ins
from jaxslam.models.discretize import van_loan_auto

RTOL = 1e-9
ATOL_REL = 1e-9  # absolute tolerance as a fraction of the field's largest magnitude
# The preintegrated UKF-M is compared at 1e-7: its sigma points (alpha = 1e-3) sit ~1e-5 m
# from the mean, so rounding of the state (1e-13 m at 1 km) is amplified into P and the gains.
# Its own noise floor, measured on this scenario: nav.run from an initial position changed by
# 1e-15 relative moves the gyro bias by 8e-9, P by 1.1e-10 of their scales - the same size as
# the epoch engine's differences (bg 6.8e-9, P 1.1e-10).
TOL = {"eskf": 1e-9, "ukfm": 1e-7}


@pytest.fixture(scope="module")
def scenario():
    return truth_run(duration_s=25.0, static_s=10.0, seed=4)


def _close_tol(a, b, what, tol=RTOL):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape, what
    if a.dtype == bool:
        np.testing.assert_array_equal(a, b, err_msg=what)
        return
    scale = float(np.max(np.abs(b))) if b.size else 0.0
    np.testing.assert_allclose(a, b, rtol=tol, atol=tol / RTOL * ATOL_REL * scale + 1e-300, err_msg=what)


_close = _close_tol


def _assert_same(fast: nav.RunOutput, ref: nav.RunOutput, tol=RTOL):
    _close = functools.partial(_close_tol, tol=tol)
    for name in ("R", "v", "p", "ba", "bg"):
        _close(getattr(fast.states.x, name), getattr(ref.states.x, name), f"states.x.{name}")
        _close(getattr(fast.final.x, name), getattr(ref.final.x, name), f"final.x.{name}")
    _close(fast.states.P, ref.states.P, "states.P")
    _close(fast.final.P, ref.final.P, "final.P")
    if isinstance(ref.states.pending, PendingCov):
        for name in ("SR", "SRf", "T"):
            _close(getattr(fast.states.pending, name), getattr(ref.states.pending, name), f"pending.{name}")
    else:  # the preintegrated UKF-M's record (x0 and increments), field by field
        for name, _ in nav_ukfm.PreintPending._LAYOUT:
            _close(fast.states.pending._get(name), ref.states.pending._get(name), f"pending.{name}")
            _close(fast.final.pending._get(name), ref.final.pending._get(name), f"final.pending.{name}")
    assert len(fast.diag) == len(ref.diag)
    for j, (d1, d2) in enumerate(zip(fast.diag, ref.diag)):
        for name in ("innovation", "S", "nis", "loglik", "accepted", "attempted"):
            _close(getattr(d1, name), getattr(d2, name), f"diag[{j}].{name}")
    _close(fast.loglik, ref.loglik, "loglik")


def _drop(fx, t0_ns, t1_ns):
    keep = (fx.stamp_ns < t0_ns) | (fx.stamp_ns > t1_ns)
    return dataclasses.replace(fx, stamp_ns=fx.stamp_ns[keep], lla=fx.lla[keep], cov_ned=fx.cov_ned[keep])


def _add_yaw_stream(arrays, slot_stamp_ns, truth, every=7, sigma=0.01, seed=0):
    """A third stream of AHRS yaw measurements (``y[..., 2, 0]``, rad, from the truth plus noise)
    on every ``every``-th real slot, as ``nav.run``'s yaw aiding reads it (the last stream)."""
    rng = np.random.default_rng(seed)
    st = slot_stamp_ns.reshape(-1)
    on = np.zeros(st.shape, bool)
    real = np.flatnonzero(st >= 0)
    on[real[::every]] = True
    idx = np.clip(np.searchsorted(truth.stamp_ns, st), 0, truth.stamp_ns.size - 1)
    R = truth.R_ned_frd[idx]
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0]) + rng.normal(0.0, sigma, st.shape)
    B, K = slot_stamp_ns.shape
    y3 = np.zeros((B * K, 1, 3))
    y3[:, 0, 0] = np.where(on, np.arctan2(np.sin(yaw), np.cos(yaw)), 0.0)
    out = dict(arrays)
    out["y"] = np.concatenate([arrays["y"], y3.reshape(B, K, 1, 3)], axis=2)
    out["cov"] = np.concatenate([arrays["cov"], np.full((B, K, 1, 3, 3), np.nan)], axis=2)
    out["has"] = np.concatenate([arrays["has"], on.reshape(B, K, 1)], axis=2)
    return out


def _run_both(log, cfg, pad_blocks=0, epoch_len=None, yaw=False, filter_type="eskf"):
    """``nav.run`` and ``run_epochs`` of the same deferred core (the ESKF, or the UKF-M with
    ``ukfm_propagation: preintegrated``) on ``log``."""
    if filter_type == "ukfm":
        cfg = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, ukfm_propagation="preintegrated"))
    prep = pipeline.prepare(log, cfg)
    params = pipeline.nav_params(cfg, prep)
    core = pipeline.make_core(filter_type, cfg)
    fs0 = pipeline.initial_filter_state(
        prep, jnp.asarray(cfg.imu.initial_accel_bias), jnp.asarray(cfg.imu.initial_gyro_bias), deferred=True
    )
    arrays = prep.timeline.arrays()
    if yaw:  # AHRS yaw aiding (nav.NavFilterParams.yaw_aiding): the last stream
        arrays = _add_yaw_stream(arrays, prep.timeline.slot_stamp_ns, log.truth)
        params = dataclasses.replace(params, yaw_aiding=True, sigma_yaw_aid=jnp.asarray(0.01))
    if pad_blocks:  # run_filter's no-op padding blocks
        arrays = pipeline._pad_blocks(arrays, arrays["dt"].shape[0] + pad_blocks)
    ref = pipeline._run_chunk(core, params, fs0, arrays)
    kw = dict(epoch_len=epoch_len, yaw_aiding=yaw)
    lay = nav_epochs.build_epoch_layout(arrays, cfg.filter.covariance_interval_s, params.mode, **kw)
    # padded to more epochs than needed (as a shared compiled shape would be): no-op epochs
    lay = nav_epochs.build_epoch_layout(
        arrays, cfg.filter.covariance_interval_s, params.mode, n_epochs=lay.dt.shape[0] + 3, **kw
    )
    fast = jax.jit(nav_epochs.run_epochs, static_argnames="core")(params, fs0, lay, core=core)
    _assert_diagnostics_only_run(params, fs0, lay, fast, core)
    return fast, ref, lay, arrays


def _assert_diagnostics_only_run(params, fs0, lay, full: nav.RunOutput, core=None):
    """``run_epochs(records=False)`` (what the tuning objectives run): per epoch the diagnostics
    of the full run's update slot (zeros and ``attempted`` False for epochs without one), the
    same total log-likelihood and final state, no block states. ``run_epochs(slot_diag=False)``
    (what ``run_filter`` runs): the same per-epoch diagnostics and the full run's block states."""
    _close = functools.partial(_close_tol, tol=TOL[core.name if core is not None else "eskf"])
    run = jax.jit(nav_epochs.run_epochs, static_argnames=("records", "core", "slot_diag"))
    lean = run(params, fs0, lay, records=False, core=core)
    assert lean.states is None
    per_epoch = run(params, fs0, lay, core=core, slot_diag=False)
    for name in ("R", "v", "p", "ba", "bg"):
        _close(getattr(per_epoch.states.x, name), getattr(full.states.x, name), f"per-epoch states.x.{name}")
    _close(per_epoch.states.P, full.states.P, "per-epoch states.P")
    _close(per_epoch.loglik, full.loglik, "per-epoch loglik")  # summed in another order
    for dl, dp in zip(lean.diag, per_epoch.diag):
        for name in ("innovation", "S", "nis", "loglik", "accepted", "attempted"):
            _close(getattr(dp, name), getattr(dl, name), f"per-epoch diag.{name}")
    slot = np.asarray(lay.diag_slot)
    real = slot < lay.B * lay.K
    assert real.sum() > 10 and (~real).any()  # both kinds of epochs occur
    for j, (dl, df) in enumerate(zip(lean.diag, full.diag)):
        for name in ("innovation", "S", "nis", "loglik", "accepted", "attempted"):
            a = np.asarray(getattr(dl, name))
            b = np.asarray(getattr(df, name)).reshape((lay.B * lay.K,) + a.shape[1:])
            _close(a[real], b[slot[real]], f"lean diag[{j}].{name} at update epochs")
            if a.dtype == bool:
                assert not a[~real].any(), f"lean diag[{j}].{name} set on an epoch without update"
        assert int(np.sum(np.asarray(dl.attempted))) == int(np.sum(np.asarray(df.attempted)))
    _close(lean.loglik, full.loglik, "lean loglik")
    for name in ("R", "v", "p", "ba", "bg"):
        _close(getattr(lean.final.x, name), getattr(full.final.x, name), f"lean final.x.{name}")
    _close(lean.final.P, full.final.P, "lean final.P")


@pytest.mark.parametrize("filter_type", ["eskf", "ukfm"])
def test_positions_dropout_offset_stamps_gating_padding(scenario, filter_type):
    """Mode "positions", two antennas, Earth rotation on, message covariances; the secondary
    antenna stamped 2.5 ms after the IMU samples (GNSS-only slots, single-antenna update slots);
    a 4 s dropout of both (epochs without a fix); 5 m outliers on the primary (gated); 7 no-op
    padding blocks at the end; a short epoch length (long stretches split)."""
    sc, res = scenario
    log = noisy_log(sc, res, 21)
    t0 = int(log.imu.stamp_ns[0])
    prim = log.gnss["primary"]
    lla = prim.lla.copy()
    bad = np.arange(80, 84)
    lla[bad, 0] += 5.0 / 111_000.0
    prim = dataclasses.replace(prim, lla=lla)
    sec = log.gnss["secondary"]
    sec = dataclasses.replace(sec, stamp_ns=sec.stamp_ns + 2_500_000)
    gap = (t0 + 17_000_000_000, t0 + 21_000_000_000)
    log = dataclasses.replace(log, gnss={"primary": _drop(prim, *gap), "secondary": _drop(sec, *gap)})
    cfg = Config(
        gnss=dataclasses.replace(GnssConfig(), use_message_covariance=True),
        filter=dataclasses.replace(FilterConfig(), earth_rotation=True),
        initial=dataclasses.replace(InitialConfig(), sigma_accel_bias=0.01, sigma_gyro_bias=2e-4),
    )
    fast, ref, lay, arrays = _run_both(log, cfg, pad_blocks=7, epoch_len=24, filter_type=filter_type)
    d = ref.diag[0]
    assert np.any(np.asarray(d.attempted) & ~np.asarray(d.accepted))  # the outliers were gated
    assert np.any(~np.asarray(lay.fix_has).any(axis=1))  # epochs without a fix (the dropout)
    one = arrays["has"].sum(-1) == 1
    assert one.any()  # single-antenna update slots
    _assert_same(fast, ref, TOL[filter_type])


@pytest.mark.skipif(not hasattr(nav.NavFilterParams, "yaw_aiding"), reason="no yaw aiding in nav")
@pytest.mark.parametrize("filter_type", ["eskf", "ukfm"])
def test_position_heading_with_secondary_dropout_and_yaw_aiding(scenario, filter_type):
    """Mode "position_heading": primary position + baseline heading; the secondary drops out
    for 3 s (primary-only updates, no heading), the primary for 2 s later (secondary-only slots:
    no GNSS update in this mode); AHRS yaw aiding on every 7th slot (updates between fixes,
    epochs that end at a yaw-only slot)."""
    sc, res = scenario
    log = noisy_log(sc, res, 22)
    t0 = int(log.imu.stamp_ns[0])
    prim = _drop(log.gnss["primary"], t0 + 20_000_000_000, t0 + 22_000_000_000)
    sec = _drop(log.gnss["secondary"], t0 + 14_000_000_000, t0 + 17_000_000_000)
    log = dataclasses.replace(log, gnss={"primary": prim, "secondary": sec})
    cfg = Config(
        gnss=dataclasses.replace(GnssConfig(), mode="position_heading"),
        initial=dataclasses.replace(InitialConfig(), sigma_accel_bias=0.01, sigma_gyro_bias=2e-4),
    )
    fast, ref, lay, arrays = _run_both(log, cfg, yaw=True, filter_type=filter_type)
    assert len(ref.diag) == 3 and ref.diag[1].innovation.shape[-1] == 1
    assert np.asarray(ref.diag[2].accepted).sum() > 100  # yaw updates applied
    has = arrays["has"]
    assert np.any(has[..., 0] & ~has[..., 1]) and np.any(~has[..., 0] & has[..., 1])
    _assert_same(fast, ref, TOL[filter_type])


def test_nominal_prefix_equals_sequential_steps():
    """The parallel-in-time strapdown over an epoch equals ``ins.propagate`` step by step
    (Earth rate, Gauss-Markov biases, a split step, dt = 0 padding) to 1e-13."""
    rng = np.random.default_rng(0)
    M = 40
    noise = ins.ImuNoise(*[jnp.asarray(v) for v in (0.0, 0.0, 0.0, 0.0, 1 / 300.0, 1 / 700.0)])
    p = ins.InsParams(noise=noise, gravity_ned=jnp.array([0.0, 0.0, 9.81]),
                      earth_rate_ned=jnp.array([5.2e-5, 0.0, -5.1e-5]))
    x0 = ins.NavState(R=so3.exp(jnp.array([0.1, -0.2, 2.0])), v=jnp.array([2.0, -1.0, 0.1]),
                      p=jnp.array([1200.0, -800.0, 3.0]), ba=jnp.array([0.01, -0.02, 0.005]),
                      bg=jnp.array([1e-4, -2e-4, 3e-4]))
    gyro = jnp.asarray(rng.normal(0, 0.3, (M, 3)))
    acc = jnp.asarray(rng.normal(0, 1, (M, 3)) + np.array([0.0, 0.0, -9.81]))
    dt = jnp.asarray(np.r_[np.full(M - 5, 0.005), 0.0025, 0.0025, 0.0, 0.0, 0.0])
    a = jax.jit(nav_epochs.nominal_prefix)(x0, gyro, acc, dt, p)
    b = jax.jit(nav_epochs.nominal_sequential)(x0, gyro, acc, dt, p)
    for name in ("R", "v", "p", "ba", "bg"):
        A, B = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        np.testing.assert_allclose(A, B, rtol=0, atol=1e-13 * np.abs(B).max(), err_msg=name)


def test_segment_flushes_equal_van_loan_auto():
    """The batched, block-sparse Van Loan series equals ``eskf.flush``'s ``van_loan_auto`` on
    each segment, including an empty one (T = 0) and one long enough for the Pade branch."""
    rng = np.random.default_rng(1)
    noise = ins.ImuNoise(*[jnp.asarray(v) for v in (2e-3, 1e-4, 3e-4, 2e-6, 1 / 300.0, 1 / 500.0)])
    p = ins.InsParams(noise=noise, gravity_ned=jnp.array([0.0, 0.0, 9.81]),
                      earth_rate_ned=jnp.array([5e-5, 0.0, -5e-5]))
    R = jnp.stack([so3.exp(jnp.asarray(rng.normal(size=3))) for _ in range(4)])
    T = jnp.array([0.05, 2.0, 0.0, 0.03])  # 2 s: |A|_1 T > 1, the Pade branch
    SR = R * T[:, None, None]
    SRf = jnp.einsum("sij,j->si", R, jnp.array([0.3, -0.2, -9.8])) * T[:, None]
    F, Qd = jax.jit(nav_epochs._segment_flushes)(SR, SRf, T, p)

    @jax.jit
    def ref(sr, srf, t):
        pend = PendingCov(SR=sr, SRf=srf, T=t)
        return van_loan_auto(eskf.pending_dynamics(pend, p), eskf.constant_noise_cov(noise), t)

    for i in range(4):
        F2, Q2 = ref(SR[i], SRf[i], T[i])
        np.testing.assert_allclose(F[i], F2, rtol=0, atol=1e-13 * float(jnp.abs(F2).max()))
        np.testing.assert_allclose(Qd[i], Q2, rtol=0, atol=1e-13 * float(jnp.abs(Q2).max()) + 1e-300)


def test_layout_rejects_non_deferred_and_mode_mismatch(scenario):
    sc, res = scenario
    log = noisy_log(sc, res, 23)
    cfg = Config()
    prep = pipeline.prepare(log, cfg)
    with pytest.raises(ValueError, match="deferred"):
        nav_epochs.build_epoch_layout(prep.timeline.arrays(), 0.0)
    lay = nav_epochs.build_epoch_layout(prep.timeline.arrays(), 0.05, "position_heading")
    params = pipeline.nav_params(cfg, prep)
    fs0 = pipeline.initial_filter_state(prep, jnp.zeros(3), jnp.zeros(3), deferred=True)
    with pytest.raises(ValueError, match="mode"):
        nav_epochs.run_epochs(params, fs0, lay)


@pytest.mark.parametrize("filter_type", ["eskf", "ukfm"])
def test_run_filter_engines_agree(filter_type, monkeypatch):
    """``pipeline.run_filter`` with ``filter.eskf_engine`` (ESKF) or ``filter.ukfm_engine``
    (UKF-M with ``ukfm_propagation: preintegrated``) "epochs" (the default) and "slots" on a
    40 s mission with a GNSS dropout, in several chunks (so the carried state, the per-chunk
    layouts with the mission's fixed epoch shape and the padded last chunk are exercised):
    the solutions agree field by field, and the chunks share one compilation."""
    sc, res = truth_run(duration_s=40.0, static_s=10.0, seed=5)
    log = noisy_log(sc, res, seed=6)
    t0 = log.imu.stamp_ns[0]
    g = {}
    for role, fx in log.gnss.items():
        keep = ~(((fx.stamp_ns - t0) * 1e-9 > 22.0) & ((fx.stamp_ns - t0) * 1e-9 < 27.0))
        g[role] = dataclasses.replace(fx, stamp_ns=fx.stamp_ns[keep], lla=fx.lla[keep], cov_ned=fx.cov_ned[keep])
    log = dataclasses.replace(log, gnss=g)
    base = Config(filter=dataclasses.replace(FilterConfig(), type=filter_type, ukfm_propagation="preintegrated"))
    key = f"{filter_type}_engine"
    tol = TOL[filter_type]
    _close = functools.partial(_close_tol, tol=tol)
    sols = {}
    # the UKF-M's engine is compiled without YNNPACK fusions (runtime.NO_YNN_FUSIONS), the ESKF's not
    engine_fn = pipeline._run_epochs_chunk_ukfm if filter_type == "ukfm" else pipeline._run_epochs_chunk
    other_fn = pipeline._run_epochs_chunk if filter_type == "ukfm" else pipeline._run_epochs_chunk_ukfm
    engine_fn.clear_cache()
    other_fn.clear_cache()
    seen = []
    if filter_type == "ukfm":  # keep the engine's arguments to compile it again below
        monkeypatch.setattr(pipeline, "_run_epochs_chunk_ukfm", lambda *a: seen.append(a) or engine_fn(*a))
    for engine in ("epochs", "slots"):
        cfg = dataclasses.replace(base, filter=dataclasses.replace(base.filter, **{key: engine}))
        sols[engine] = pipeline.run_filter(log, cfg, filter_type=filter_type, progress=False, chunk_blocks=64)
    a, b = sols["epochs"], sols["slots"]
    assert a.stamp_ns.size > 3 * 64  # several chunks
    assert a.stamp_ns.size % 64 != 1  # the last chunk is short
    # every chunk, the short last one included, runs one compiled shape (epochs per chunk: the
    # mission's largest, rounded up to EPOCH_MULTIPLE; a power of two per chunk compiled twice)
    assert engine_fn._cache_size() == 1 and other_fn._cache_size() == 0
    if filter_type == "ukfm":  # compiled without YNNPACK fusions; the ESKF's jit would have some
        n_ynn = [f.lower(*seen[0]).compile().as_text().count('"kind":"__ynn_fusion"') for f in (engine_fn, other_fn)]
        assert n_ynn[0] == 0 and n_ynn[1] > 0, n_ynn
    np.testing.assert_array_equal(a.stamp_ns, b.stamp_ns)
    for name in ("p_ned", "v_ned", "q_ned_frd", "accel_bias", "gyro_bias", "P"):
        _close(getattr(a, name), getattr(b, name), name)
    for s in b.sensors:
        np.testing.assert_array_equal(a.sensors[s].stamp_ns, b.sensors[s].stamp_ns)
        for name in ("innovation", "nis", "accepted"):
            _close(getattr(a.sensors[s], name), getattr(b.sensors[s], name), f"{s}.{name}")
    assert abs(a.loglik - b.loglik) <= tol * abs(b.loglik)


def test_ukfm_epoch_segments_equal_sequential_preintegration():
    """``nav_ukfm.epoch_segments`` (every flush segment of an epoch parallel in time: prefix
    product, closed-form error transitions, one-hot sums) equals ``preint_step`` slot by slot
    with a restart at each flush, field by field to 1e-12 of the field's scale: a segment that
    continues a carried-in record (7 samples before the epoch), segments of 11, 11 and 14
    slots, a split step, ``dt = 0`` padding in the tail, an unused row; Earth rate and
    Gauss-Markov biases on."""
    rng = np.random.default_rng(0)
    M, S = 40, 4
    noise = ins.ImuNoise(*[jnp.asarray(v) for v in (2e-3, 1e-4, 3e-4, 2e-6, 1 / 300.0, 1 / 700.0)])
    p = ins.InsParams(noise=noise, gravity_ned=jnp.array([0.0, 0.0, 9.81]),
                      earth_rate_ned=jnp.array([5.2e-5, 0.0, -5.1e-5]))
    x = ins.NavState(R=so3.exp(jnp.array([0.1, -0.2, 2.0])), v=jnp.array([2.0, -1.0, 0.1]),
                     p=jnp.array([1200.0, -800.0, 3.0]), ba=jnp.array([0.01, -0.02, 0.005]),
                     bg=jnp.array([1e-4, -2e-4, 3e-4]))
    g_acc = np.array([0.0, 0.0, -9.81])
    pend = nav_ukfm.PreintPending.start(x)
    for _ in range(7):  # the record carried into the epoch
        g, a = jnp.asarray(rng.normal(0, 0.3, 3)), jnp.asarray(rng.normal(0, 1, 3) + g_acc)
        pend = nav_ukfm.preint_step(pend, x, g, a, 0.005, p)
        x = ins.propagate(x, g, a, 0.005, p)
    fs = FilterState(x=x, P=jnp.eye(15) * 1e-4, pending=pend)
    gyro = jnp.asarray(rng.normal(0, 0.3, (M, 3)))
    acc = jnp.asarray(rng.normal(0, 1, (M, 3)) + g_acc)
    dt = np.r_[np.full(M - 5, 0.005), 0.0025, 0.0025, 0.0, 0.0, 0.0]
    fl = np.zeros(M, bool)
    fl[[10, 21, 35]] = True
    seg = np.cumsum(fl) - fl
    seg[M - 3:] = fl.sum()
    ep = dict(dt=jnp.asarray(dt), gyro=gyro, accel=acc, seg=jnp.asarray(seg), n_flush=jnp.asarray(fl.sum()))
    xs = nav_epochs.nominal_prefix(fs.x, gyro, acc, jnp.asarray(dt), p)
    packed = jax.jit(nav_ukfm.epoch_segments, static_argnums=4)(fs, ep, xs, p, S)
    refs, pd, xk = [], pend, fs.x
    for k in range(M):
        pd = nav_ukfm.preint_step(pd, xk, gyro[k], acc[k], dt[k], p)
        xk = ins.propagate(xk, gyro[k], acc[k], dt[k], p) if dt[k] > 0 else xk
        if fl[k]:
            refs.append(pd)
            pd = nav_ukfm.PreintPending.start(xk)
    refs.append(pd)
    assert len(refs) == S  # 3 flushed segments and the tail; row S is unused
    for r, ref in enumerate(refs):
        got = nav_ukfm.PreintPending(packed[r])
        assert float(ref.T) > 0.0
        for name, _ in nav_ukfm.PreintPending._LAYOUT:
            a, b = np.asarray(got._get(name)), np.asarray(ref._get(name))
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.abs(b).max() + 1e-300,
                                       err_msg=f"row {r} {name}")
    assert float(nav_ukfm.PreintPending(packed[S]).T) == 0.0


def test_epoch_layout_invariants_on_random_timelines():
    """``build_epoch_layout`` on 200 random timelines (padding slots, GNSS-only slots, dropouts,
    split stretches, one or two antennas, both modes, padded shapes): the epochs' slots are the
    kept slots (``dt > 0`` or an update) in time order, each once; an update slot only ends an
    epoch, with its fixes and flat slot index; epochs hold at most M slots; flush segments
    are non-decreasing and within ``n_flush``; every block's record is the epoch entry of the
    last kept slot at or before its end (``-1`` before any)."""
    rng = np.random.default_rng(0)
    checked = 0
    for trial in range(200):
        B, K, A = int(rng.integers(1, 25)), int(rng.integers(1, 25)), int(rng.integers(1, 3))
        dt = np.where(rng.random((B, K)) < 0.8, 0.005, 0.0)
        has = rng.random((B, K, A)) < rng.choice([0.0, 0.02, 0.1, 0.5])
        if trial % 5 == 0:
            has[B // 3 : 2 * B // 3] = False  # dropout
        gyro = rng.normal(size=(B, K, 3)) + 10.0  # nonzero marker of every slot
        arrays = dict(dt=dt, gyro=gyro, accel=rng.normal(size=(B, K, 3)), y=rng.normal(size=(B, K, A, 3)),
                      cov=rng.normal(size=(B, K, A, 3, 3)), has=has)
        mode = "position_heading" if A == 2 and trial % 2 else "positions"
        kw = dict(epoch_len=[None, 4, 8][trial % 3])
        if trial % 4 == 0:
            kw.update(n_segments=9, n_records=5)
        lay = nav_epochs.build_epoch_layout(arrays, float(rng.choice([0.01, 0.02, 0.05])), mode, **kw)
        if trial % 4 == 1:
            lay = nav_epochs.build_epoch_layout(arrays, lay.interval_s, mode, n_epochs=lay.dt.shape[0] + 2, **kw)
        upd = nav_epochs._update_slots(has, mode).reshape(-1)
        keep = (dt.reshape(-1) != 0.0) | upd
        g_flat = gyro.reshape(-1, 3)
        E, M = lay.dt.shape
        valid = np.asarray(lay.gyro)[..., 0] != 0.0
        if not keep.any():
            assert not valid.any()
            continue
        # kept slots in order, each once; epochs are filled from their first entry
        np.testing.assert_array_equal(np.asarray(lay.gyro)[valid], g_flat[keep])
        n_in = valid.sum(axis=1)
        assert np.all(valid == (np.arange(M)[None] < n_in[:, None]))
        src = np.flatnonzero(keep)
        pos = np.cumsum(n_in) - n_in  # first kept-slot index of each epoch
        for e in range(E):
            sl = src[pos[e] : pos[e] + n_in[e]]
            assert not upd[sl[:-1]].any(), "an update inside an epoch"
            ends_upd = n_in[e] > 0 and upd[sl[-1]]
            assert bool(np.asarray(lay.fix_has)[e].any()) == bool(ends_upd and has.reshape(-1, A)[sl[-1]].any())
            assert int(lay.diag_slot[e]) == (int(sl[-1]) if ends_upd else B * K)
            seg = np.asarray(lay.seg)[e, : n_in[e]]
            assert np.all(np.diff(seg) >= 0) and np.all(seg <= int(lay.n_flush[e]))
        # block records
        J = lay.rec_x.shape[1]
        last_kept = np.maximum.accumulate(np.where(keep, np.arange(B * K), -1))
        for b in range(B):
            r = int(lay.block_rec[b])
            lk = last_kept[b * K + K - 1]
            if lk < 0:
                assert r == -1
                continue
            e, j = divmod(r, J)
            m = int(lay.rec_x[e, j]) - 1
            np.testing.assert_array_equal(np.asarray(lay.gyro)[e, m], g_flat[lk])
        checked += 1
    assert checked > 150
