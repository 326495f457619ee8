"""Filter benchmarks (issue 2): jaxslam's ESKF and UKF-M against filterpy and dynamax on the same
15-state INS/GNSS problem and the same data, in the same run, printed as ratios.

Usage::

    python benchmarks/bench_filters.py --smoke     # ~52 s of data, 10 s peer slice (CI, ~1.5 min)
    python benchmarks/bench_filters.py             # one hour of data, 60 s peer slice
    python benchmarks/bench_filters.py --profile   # plus where jaxslam's time goes

Problem and data
----------------
One simulated survey (``jaxslam.sim``: 10 s at rest, then a lawnmower survey with wave motion),
200 Hz IMU and two 5 Hz GNSS antennas, simulated *with* its noise (one simulation costs the same
with or without noise; the noise-free-truth-plus-injection trick of ``tests/_mc.py`` pays off only
for many runs). The full run simulates the hour itself (about 30 s, 1.5 GB peak), so the hour
numbers are measured, not extrapolated. ``--smoke`` simulates 60 s and trims the log to 512 output
blocks (~52 s; see ``make_problem``: then ``run_filter``'s power-of-two chunk has the bare scan's
shape and one compilation serves both), and extrapolates the hour from it, saying so.
The filter configuration is ``jaxslam.config.Config()`` (the simulator's noise densities and
lever arms; ESKF covariance interval 50 ms; UKF-M alpha 1e-3, noise as sigma points), with initial
bias sigmas matched to the simulator's initial-bias spread.

What is timed
-------------
Everything is compiled and warmed first (compile times measured on their own, see ``_common``);
then all contenders run in ``k`` interleaved rounds (each round runs every contender once, the
sub-second ones twice), and the best time of each is reported, so that the load of the shared
machine drifts over all of them alike and the printed ratios compare like with like. Each run
also records this process's CPU time: on a loaded machine a long run (the hour, filterpy) cannot
dodge the load the way a sub-second run can, so wall-time ratios between runs of different
length are biased; CPU-time ratios are not (all contenders are single-threaded here: CPU time
equals wall time on the short runs), and the CPU seconds of the hour are the better guide to
what it would take on an idle machine. Ratios are printed for both.

* ``nav.run`` (bare): the jitted scan the pipeline runs (``pipeline._run_chunk``, i.e.
  ``jax.jit(nav.run(..., checkpoint=False))``) over the whole timeline in one call, inputs
  already on the device. Per IMU step = seconds / IMU samples propagated (padding slots of the
  blocked timeline and the GNSS updates are included in the cost).
* ``nav_epochs`` (ESKF and preintegrated UKF-M, bare): ``jaxslam.filters.nav_epochs.run_epochs``,
  the same filter as the
  ``nav.run`` row (checked: largest difference of the block states and covariances printed) with
  one scan step per GNSS epoch (parallel-in-time strapdown, batched covariance flushes) instead
  of one per IMU sample; its host-side layout (``build_epoch_layout``) is timed separately and
  not included, like ``prepare()`` is not in the bare row. Its diagnostics are per epoch
  (``slot_diag=False``, what ``run_filter`` reads: the update of each epoch with its slot
  index) instead of ``nav.run``'s dense (B, K) slot arrays, ~0.2 GB per hour that are empty
  but for one slot in ~40. Printed next to ``nav.run`` with the ratio of the two (same run).
* ``ukfm_preint`` rows: the same two paths for the UKF-M with
  ``filter.ukfm_propagation = "preintegrated"`` (mean at every IMU step, sigma points once per
  ``covariance_interval_s`` = 50 ms and before every update, through the IMU preintegration;
  ``jaxslam.filters.nav_ukfm.PreintPending``), with its largest position difference from the
  per-step UKF-M over the log and the ratios "ukfm steps / preintegrated" (same run).
* ``run_filter``: ``pipeline.run_filter(log, cfg)`` end to end from an in-memory ``MissionLog``
  (no file reading): GNSS to NED, alignment, timeline, chunked scans, host copies, NavSolution.
  Its "compile" column is first call minus best warm call. Its chunks are padded to a power of
  two of blocks (at most 1024): in the full run it compiles its own scan shape, and a mission
  that is not a power of two long also pays for padding blocks (the last chunk of the hour is
  160 real + 864 no-op blocks; an untrimmed 60 s log would run 589 blocks as one 1024 chunk).
* ``--profile``: per-piece CPU time of the scans (predict, update, sigma points, Cholesky, the
  XLA CPU thunk count from one ``jax.profiler`` trace) and run_filter's host overhead.
* Peers, on the last ``--peer-seconds`` of the same timeline (vessel under way), started from
  jaxslam's UKF-M estimate and covariance at the start of the slice:

  - filterpy ``UnscentedKalmanFilter`` with ``MerweScaledSigmaPoints``;
  - dynamax ``unscented_kalman_filter`` (jitted; compile timed separately).

  Both peers run the same formulation, the usual one for a plain UKF: an additive-noise UKF on a
  16-dim vector ``[p, v, q (w,x,y,z), b_a, b_g]``, the quaternion normalised inside ``f`` and
  ``h``. ``f`` is the INS step of ``jaxslam.models.ins.propagate`` (the same closed-form
  discretisation jaxslam's filters use; for dynamax literally that JAX function, for filterpy its
  numpy transcription, checked equal to 1e-10 at start-up), the quaternion advanced by
  ``q (x) Exp(w dt)``. ``h`` stacks both antenna positions ``p + R(q) l_i`` (6-dim, one update
  per fix epoch). Process noise is additive per step: velocity ``s_a^2 dt`` (with the matching
  ``dt^3/3``, ``dt^2/2`` position terms), quaternion ``s_g^2 dt / 4 * I_4`` (isotropic gyro noise
  mapped to the quaternion; the ``I_4`` rather than the tangent projector keeps ``P`` definite in
  the norm direction, which ``f`` removes again), biases ``s_rw^2 dt``. Sigma points: alpha = 0.1,
  beta = 2, kappa = 0 for both (timing does not depend on the spread; 0.1 avoids the 1e6-weight
  cancellation of alpha = 1e-3 in filterpy's plain weighted sums). Each peer propagates
  2*16+1 = 33 points per step; jaxslam's UKF-M propagates 2*15+2*6+1 = 43 (sample noise as
  sigma points, the bias random walk in closed form, equal to ukfm's full 55-point set to 1e-9,
  see ``nav_ukfm.propagate_reduced``) and updates the antennas sequentially (two 3-D updates), so the peers do *less* model
  work per step.
  dynamax conditions on one emission every step and cannot mask: it gets the merged 200 Hz
  timeline with ``R = 1e12 m^2`` (and the last fix held as the emission) on steps without a fix,
  so it pays an update on every step; that is the cost of using it on this problem. filterpy
  updates only at fix epochs.

Sanity columns: position RMSE against the simulator's truth at the 10 Hz output epochs, and for
the peers the largest distance from jaxslam's UKF-M position, so every timed filter is shown to
solve the problem.

Ratios printed: UKF-M vs filterpy per step (target >= 30x), UKF-M vs dynamax (target > 1), both
on the same slice (jaxslam's scan also runs the peers' slice from the same state) and against the
whole-log runs; ESKF vs UKF-M; and the hour through each filter against its target (ESKF < 3 s,
UKF-M < 10 s).
The machine is shared: read the ratios, not the absolute seconds alone.
"""

from __future__ import annotations

import argparse
import functools
import dataclasses
import math
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

import jaxslam  # noqa: F401  (float64)
from jaxslam import pipeline
from jaxslam.config import Config, FilterConfig, InitialConfig
from jaxslam.filters import nav, nav_epochs
from jaxslam.lie import so3
from jaxslam.measurements import GnssFixes, ImuSamples, MissionLog
from jaxslam.models import ins
from jaxslam.sim.mission import SimScenario, simulate

from _common import CompileCounter, aot_compile, emit, fmt_s, machine_info, table, wall, wall_cpu

BENCH = "filters"
HOUR_IMU_STEPS = 3600 * 200
TARGET_HOUR_S = {"eskf": 3.0, "ukfm": 10.0, "ukfm_preint": 10.0}
# rows: "ukfm_preint" is the UKF-M with filter.ukfm_propagation = "preintegrated" (sigma points
# once per covariance_interval_s and before each update, through the IMU preintegration)
FILTERS = ("eskf", "ukfm", "ukfm_preint")
TARGET_VS_FILTERPY = 30.0
PEER_ALPHA, PEER_BETA, PEER_KAPPA = 0.1, 2.0, 0.0
R_NO_FIX = 1e12  # m^2, dynamax emission covariance on steps without a fix
DYNAMAX_PRECISION = "float32"  # what ``import dynamax`` sets globally
SKIP_S = 15.0  # alignment transient left out of the RMSE (s)


@dataclasses.dataclass
class Contender:
    """One timed thing: ``run()`` executes it once (compiled, warm). ``row`` holds everything
    but the run time; :func:`run_rounds` fills ``times``."""

    name: str
    run: Callable[[], Any]
    n_steps: int
    row: dict
    reps: int = 1  # runs per round (more for cheap runs)
    max_rounds: int = 1_000_000
    times: list = dataclasses.field(default_factory=list)
    cpu_times: list = dataclasses.field(default_factory=list)

    def finish(self) -> dict:
        best = min(self.times)
        cpu = min(self.cpu_times) if self.cpu_times else float("nan")
        return dict(self.row, run_s=best, runs_s=self.times, us_per_step=best / self.n_steps * 1e6,
                    cpu_s=cpu, cpu_us_per_step=cpu / self.n_steps * 1e6)


def run_rounds(contenders: list[Contender], rounds: int) -> None:
    """Interleaved timing: in every round each contender runs ``reps`` times in turn, so that a
    change of the machine's load hits all of them alike; the best time of each is reported."""
    for r in range(rounds):
        for c in contenders:
            if r >= c.max_rounds:
                continue
            for _ in range(c.reps):
                _, w, cpu = wall_cpu(c.run)
                c.times.append(w)
                c.cpu_times.append(cpu)


def _reps(n_steps: int) -> int:
    """Runs per round: more for runs that take well under a second (the noise of a shared
    machine is one-sided, so more samples of a cheap run sharpen its best time)."""
    return 2 if n_steps <= 200_000 else 1


# ============================================================================================
# Data
# ============================================================================================
@dataclasses.dataclass
class Problem:
    log: Any
    cfg: Config
    prep: pipeline.Prepared
    params: nav.NavFilterParams
    sim_s: float

    @property
    def n_imu(self) -> int:
        return self.prep.timeline.imu_used

    @property
    def n_fix_epochs(self) -> int:
        return int(np.any(self.prep.timeline.has, axis=-1).sum())


def _trim_log(log: MissionLog, n_imu: int) -> MissionLog:
    """The first ``n_imu`` IMU samples and the fixes stamped up to the last of them."""
    imu = log.imu
    t_end = imu.stamp_ns[n_imu - 1]
    gnss = {}
    for role, fx in log.gnss.items():
        m = fx.stamp_ns <= t_end
        gnss[role] = GnssFixes(stamp_ns=fx.stamp_ns[m], lla=fx.lla[m], cov_ned=fx.cov_ned[m], topic=fx.topic)
    imu = ImuSamples(stamp_ns=imu.stamp_ns[:n_imu], gyro_frd=imu.gyro_frd[:n_imu],
                     accel_frd=imu.accel_frd[:n_imu], topic=imu.topic)
    return dataclasses.replace(log, imu=imu, gnss=gnss)


def make_problem(duration_s: float, seed: int, pow2_blocks: bool = False) -> Problem:
    """Simulate the survey; with ``pow2_blocks`` trim it to the largest power-of-two number of
    output blocks, so that ``run_filter``'s chunk (a power of two of blocks) has the bare scan's
    shape and one compilation serves both (keeps ``--smoke`` short)."""
    sc = SimScenario(duration_s=duration_s, static_s=10.0, name="bench_survey")
    res, sim_s = wall(simulate, sc, seed)
    init = dataclasses.replace(
        InitialConfig(),
        sigma_accel_bias=sc.imu.initial_accel_bias_sigma,
        sigma_gyro_bias=sc.imu.initial_gyro_bias_sigma,
    )
    cfg = Config(initial=init, filter=FilterConfig())
    if cfg.filter.earth_rotation:  # the peers' f below has no Earth rate
        raise SystemExit("bench_filters assumes filter.earth_rotation = false")
    log = res.log
    prep = pipeline.prepare(log, cfg)
    B = prep.timeline.shape[0]
    if pow2_blocks and B & (B - 1):
        nb = 1 << (B.bit_length() - 1)
        every = int(round(prep.imu_rate_hz / cfg.output.rate_hz))
        log = _trim_log(log, prep.alignment.start_index + 1 + nb * every)
        prep = pipeline.prepare(log, cfg)
    return Problem(log=log, cfg=cfg, prep=prep, params=pipeline.nav_params(cfg, prep), sim_s=sim_s)


def position_rmse(stamp_ns: np.ndarray, p: np.ndarray, truth, t_skip_ns: int) -> float:
    idx = np.searchsorted(truth.stamp_ns, stamp_ns)
    ok = (stamp_ns >= t_skip_ns) & (idx < truth.stamp_ns.size)
    idx = np.minimum(idx, truth.stamp_ns.size - 1)
    e = p[ok] - truth.p_ned[idx[ok]]
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1)))) if ok.any() else float("nan")


# ============================================================================================
# jaxslam
# ============================================================================================
def _fs0(pb: Problem, ftype: str, core=None):
    deferred = ftype == "eskf" and pb.cfg.filter.covariance_interval_s > 0.0
    fs = pipeline.initial_filter_state(
        pb.prep,
        jnp.asarray(pb.cfg.imu.initial_accel_bias),
        jnp.asarray(pb.cfg.imu.initial_gyro_bias),
        deferred=deferred,
    )
    return fs if core is None else core.init(fs)


def _filter_cfg(pb: Problem, ftype: str) -> tuple[str, Config]:
    """(filter type for pipeline, config) of a benchmark row's filter name."""
    if ftype in ("ukfm", "ukfm_preint"):  # explicit: the default ("auto") is preintegrated
        prop = "preintegrated" if ftype == "ukfm_preint" else "steps"
        f = dataclasses.replace(pb.cfg.filter, ukfm_propagation=prop)
        return "ukfm", dataclasses.replace(pb.cfg, filter=f)
    return ftype, pb.cfg


def setup_jaxslam(pb: Problem, ftype: str, data_label: str, rounds: int) -> tuple[list[Contender], dict]:
    """Compile and warm the bare scan and run_filter for one filter; returns their contenders
    and what the profile and the peers need (the UKF-M solution starts the peers)."""
    ptype, cfg = _filter_cfg(pb, ftype)
    core = pipeline.make_core(ptype, cfg)
    fs0 = _fs0(pb, ftype, core)
    arrays = jax.device_put(pb.prep.timeline.arrays())
    scan = pipeline._run_chunk  # jax.jit(nav.run(core, params, fs0, arrays, checkpoint=False))
    _, lower_s, compile_s = aot_compile(scan, core, pb.params, fs0, arrays)
    out, _ = wall(scan, core, pb.params, fs0, arrays)
    n = pb.n_imu
    bare = dict(
        bench=BENCH, name=f"jaxslam.{ftype}.nav_run", filter=ftype, path="nav.run (bare scan)",
        data=data_label, compile_s=lower_s + compile_s, trace_lower_s=lower_s,
        xla_compile_s=compile_s, imu_steps=n, fix_epochs=pb.n_fix_epochs,
        finite=bool(np.all(np.isfinite(np.asarray(out.final.P)))),
    )
    with CompileCounter() as cc_first:
        _, first_s = wall(pipeline.run_filter, pb.log, cfg, ptype, progress=False)
    with CompileCounter() as cc_warm:  # this warm call also counts as the first timing round
        sol, warm_s, warm_cpu = wall_cpu(pipeline.run_filter, pb.log, cfg, ptype, progress=False)
    t_skip = int(pb.prep.timeline.t0_ns + SKIP_S * 1e9)
    rmse = position_rmse(sol.stamp_ns, sol.p_ned, pb.log.truth, t_skip)
    bare["pos_rmse_m"] = rmse
    rf = dict(
        bench=BENCH, name=f"jaxslam.{ftype}.run_filter", filter=ftype, path="pipeline.run_filter",
        data=data_label, first_call_s=first_s, first_warm_call_s=warm_s,
        compiles_first_call=cc_first.count, compiles_per_warm_call=cc_warm.count,
        compile_s_per_warm_call=cc_warm.seconds, imu_steps=n, pos_rmse_m=rmse,
    )
    cs = [
        Contender(bare["name"], lambda: scan(core, pb.params, fs0, arrays), n, bare, reps=_reps(n)),
        Contender(rf["name"], lambda: pipeline.run_filter(pb.log, cfg, ptype, progress=False), n, rf,
                  max_rounds=rounds - 1, times=[warm_s], cpu_times=[warm_cpu]),
    ]
    ex = dict(core=core, fs0=fs0, arrays=arrays, sol=sol, scan=scan)
    if core.epochs is not None and pb.cfg.filter.covariance_interval_s > 0.0:
        c, ex["epochs"] = setup_epochs(pb, ftype, core, fs0, out, data_label, rmse)
        cs.insert(1, c)
    return cs, ex


# per-epoch diagnostics (``slot_diag=False``), as ``pipeline.run_filter`` runs it: the dense (B, K)
# slot arrays of ``nav.run``'s contract would add ~0.2 GB of mostly-empty output per hour
_run_epochs = jax.jit(nav_epochs.run_epochs, static_argnames=("core", "slot_diag"))


def _max_rel_diff(a, b, diag_slot=None) -> float:
    """Largest difference relative to the field's largest magnitude, over the block states,
    covariances and per-slot innovations of two ``RunOutput``; ``diag_slot``: ``a``'s
    diagnostics are per epoch (``run_epochs(slot_diag=False)``), at these flat slots of ``b``'s."""
    pairs = [(a.states.x.R, b.states.x.R), (a.states.x.v, b.states.x.v), (a.states.x.p, b.states.x.p),
             (a.states.x.ba, b.states.x.ba), (a.states.x.bg, b.states.x.bg), (a.states.P, b.states.P)]

    def slots(da, db, name):
        x, y = np.asarray(getattr(da, name)), np.asarray(getattr(db, name))
        if diag_slot is None:
            return x, y
        real = np.asarray(da.attempted)
        return x[real], y.reshape((-1,) + x.shape[1:])[np.asarray(diag_slot)[real]]

    pairs += [slots(da, db, n) for da, db in zip(a.diag, b.diag) for n in ("innovation", "nis")]
    out = 0.0
    for x, y in pairs:
        x, y = np.asarray(x), np.asarray(y)
        out = max(out, float(np.max(np.abs(x - y)) / max(float(np.max(np.abs(y))), 1e-300)))
    return out


def setup_epochs(pb: Problem, ftype: str, core, fs0, ref_out, data_label: str, rmse: float
                 ) -> tuple[Contender, dict]:
    """The filter (deferred ESKF or preintegrated UKF-M) through ``nav_epochs.run_epochs`` on
    the same timeline: host layout (timed), compile, equality with the bare ``nav.run``
    output, contender."""
    arrays_np = pb.prep.timeline.arrays()
    lay, layout_s = wall(nav_epochs.build_epoch_layout, arrays_np, pb.cfg.filter.covariance_interval_s,
                         pb.params.mode)
    lay = jax.device_put(lay)
    fn = functools.partial(_run_epochs, core=core, slot_diag=False)
    _, lower_s, compile_s = aot_compile(_run_epochs, pb.params, fs0, lay, core=core, slot_diag=False)
    out, _ = wall(fn, pb.params, fs0, lay)
    n = pb.n_imu
    E, M = lay.dt.shape
    row = dict(
        bench=BENCH, name=f"jaxslam.{ftype}.nav_epochs", filter=ftype, path="nav_epochs (bare scan)",
        data=data_label, compile_s=lower_s + compile_s, trace_lower_s=lower_s, xla_compile_s=compile_s,
        imu_steps=n, fix_epochs=pb.n_fix_epochs, epochs=E, epoch_len=M, layout_host_s=layout_s,
        max_rel_diff_vs_nav_run=_max_rel_diff(out, ref_out, lay.diag_slot), pos_rmse_m=rmse,
        finite=bool(np.all(np.isfinite(np.asarray(out.final.P)))),
    )
    print(f"# {ftype} nav_epochs: {E} epochs x {M} slots, layout {layout_s:.2f} s (host), largest "
          f"difference from nav.run {row['max_rel_diff_vs_nav_run']:.1e} of the field scale")
    c = Contender(row["name"], lambda: fn(pb.params, fs0, lay), n, row, reps=_reps(n))
    return c, dict(layout=lay, fn=fn, core=core)


# ============================================================================================
# Peers: 16-dim additive-noise UKF [p, v, q, b_a, b_g]
# ============================================================================================
@dataclasses.dataclass
class PeerData:
    """The peers' slice of the merged timeline: E events (slots with dt > 0 or a fix)."""

    dt: np.ndarray  # (E,)
    u: np.ndarray  # (E, 7) gyro, accel, dt
    has: np.ndarray  # (E, A) bool
    y: np.ndarray  # (E, 6) antenna positions (NED, m), stacked
    block_last: np.ndarray  # (nb,) index of the last event of each block
    block_stamp_ns: np.ndarray  # (nb,)
    x0: np.ndarray  # (16,)
    P0: np.ndarray  # (16, 16)
    n_imu: int
    b0: int


def _q_left_jacobian(q: np.ndarray) -> np.ndarray:
    """d q / d dtheta for ``q_true = Exp(dtheta) (x) q`` at 0: ``0.5 [0; dtheta] (x) q`` (4, 3)."""
    w, x, y, z = q
    # [0, a] (x) q = Rq(q) [0; a], right-multiplication matrix of q, columns 1..3
    return 0.5 * np.array([[-x, -y, -z], [w, z, -y], [-z, w, x], [y, -x, w]])


def peer_slice(pb: Problem, sol, peer_s: float) -> PeerData:
    tl = pb.prep.timeline
    B, K, A = tl.shape
    per_s = B / max((tl.block_stamp_ns[-1] - tl.t0_ns) * 1e-9, 1e-9)
    nb = min(B, max(1, int(round(peer_s * per_s))))
    b0 = B - nb
    sl = slice(b0, B)
    dt = tl.dt[sl].reshape(-1)
    has = tl.has[sl].reshape(-1, A)
    keep = (dt > 0.0) | has.any(axis=1)
    idx = np.flatnonzero(keep)
    blk = np.repeat(np.arange(nb), K)[idx]
    block_last = np.array([np.flatnonzero(blk == j)[-1] for j in range(nb)])
    u = np.concatenate(
        [tl.gyro[sl].reshape(-1, 3)[idx], tl.accel[sl].reshape(-1, 3)[idx], dt[idx, None]], axis=1
    )
    y = tl.y[sl].reshape(-1, A, 3)[idx].reshape(len(idx), 3 * A)
    # initial state: jaxslam UKF-M's estimate at the start of block b0 (row b0 of the solution)
    q = sol.q_ned_frd[b0]
    x0 = np.concatenate([sol.p_ned[b0], sol.v_ned[b0], q, sol.accel_bias[b0], sol.gyro_bias[b0]])
    J = np.zeros((16, 15))
    J[0:3, 0:3] = np.eye(3)
    J[3:6, 3:6] = np.eye(3)
    J[6:10, 6:9] = _q_left_jacobian(q)
    J[10:16, 9:15] = np.eye(6)
    P0 = J @ sol.P[b0] @ J.T
    P0[6:10, 6:10] += 1e-12 * np.outer(q, q)  # tiny variance along the quaternion's norm direction
    n_imu = int(np.sum(tl.dt[sl] > 0.0))  # fixes coincide with IMU stamps here
    return PeerData(
        dt=dt[idx], u=u, has=has[idx], y=y, block_last=block_last,
        block_stamp_ns=tl.block_stamp_ns[sl], x0=x0, P0=0.5 * (P0 + P0.T), n_imu=n_imu, b0=b0,
    )


def peer_Q(pb: Problem, dt: np.ndarray) -> np.ndarray:
    """(E, 16, 16) additive process noise per event (see module docstring)."""
    imu = pb.cfg.imu
    sa2, sg2 = imu.accelerometer_noise_density**2, imu.gyroscope_noise_density**2
    swa2, swg2 = imu.accelerometer_random_walk**2, imu.gyroscope_random_walk**2
    E = dt.shape[0]
    Q = np.zeros((E, 16, 16))
    i3 = np.arange(3)
    Q[:, i3, i3] = sa2 * dt[:, None] ** 3 / 3.0
    Q[:, 3 + i3, 3 + i3] = sa2 * dt[:, None]
    Q[:, i3, 3 + i3] = Q[:, 3 + i3, i3] = sa2 * dt[:, None] ** 2 / 2.0
    i4 = np.arange(4)
    Q[:, 6 + i4, 6 + i4] = 0.25 * sg2 * dt[:, None]
    Q[:, 10 + i3, 10 + i3] = swa2 * dt[:, None]
    Q[:, 13 + i3, 13 + i3] = swg2 * dt[:, None]
    return Q


def peer_R(pb: Problem, has: np.ndarray) -> np.ndarray:
    """(E, 6, 6) emission covariance per event; 1e12 m^2 on antennas without a fix."""
    g = pb.params.gnss
    sig2 = np.stack([np.asarray(g.sigma_h) ** 2, np.asarray(g.sigma_h) ** 2, np.asarray(g.sigma_v) ** 2], 1)
    d = np.where(has[:, :, None], sig2[None], R_NO_FIX).reshape(has.shape[0], -1)
    E, m = d.shape
    R = np.zeros((E, m, m))
    R[:, np.arange(m), np.arange(m)] = d
    return R


# ---------------------------------------------------------------- JAX model (dynamax)
def jax_model(pb: Problem) -> tuple[Callable, Callable]:
    insp = pb.params.ins
    levers = jnp.asarray(pb.params.gnss.lever_arm_frd)

    def f(x, u):
        p, v, q, ba, bg = x[0:3], x[3:6], x[6:10], x[10:13], x[13:16]
        qn = q / jnp.linalg.norm(q)
        st = ins.NavState(R=so3.from_quat(qn), v=v, p=p, ba=ba, bg=bg)
        dt = u[6]
        nx = ins.propagate(st, u[0:3], u[3:6], dt, insp)
        q_new = so3.quat_mul(qn, so3.quat_exp((u[0:3] - bg) * dt))
        q_new = q_new / jnp.linalg.norm(q_new)
        return jnp.concatenate([nx.p, nx.v, q_new, nx.ba, nx.bg])

    def h(x, u=None):
        q = x[6:10] / jnp.linalg.norm(x[6:10])
        R = so3.from_quat(q)
        return jnp.concatenate([x[0:3] + R @ levers[a] for a in range(levers.shape[0])])

    return f, h


# ---------------------------------------------------------------- numpy model (filterpy)
def _np_hat(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _np_quat_R(q):
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _np_quat_mul(p, q):
    pw, pv, qw, qv = p[0], p[1:], q[0], q[1:]
    return np.concatenate([[pw * qw - pv @ qv], pw * qv + qw * pv + np.cross(pv, qv)])


def numpy_model(pb: Problem) -> tuple[Callable, Callable]:
    """numpy transcription of :func:`jax_model` (``ins.propagate`` without Earth rate)."""
    g = np.asarray(pb.params.ins.gravity_ned, dtype=float)
    levers = np.asarray(pb.params.gnss.lever_arm_frd, dtype=float)
    ita, itg = float(pb.params.ins.noise.inv_tau_a), float(pb.params.ins.noise.inv_tau_g)
    I3 = np.eye(3)

    def fx(x, dt, u):
        p, v, q, ba, bg = x[0:3], x[3:6], x[6:10], x[10:13], x[13:16]
        dt = u[6]
        qn = q / np.sqrt(q @ q)
        R = _np_quat_R(qn)
        f = u[3:6] - ba
        phi = (u[0:3] - bg) * dt
        t2 = phi @ phi
        if t2 < 1e-6:  # series (as jaxslam's small-angle branches)
            b = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
            c = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0
            d = 1.0 / 24.0 - t2 / 720.0 + t2 * t2 / 40320.0
            hs = 0.5 - t2 / 48.0 + t2 * t2 / 3840.0
            hc = 1.0 - t2 / 8.0 + t2 * t2 / 384.0
        else:
            t = math.sqrt(t2)
            b = (1.0 - math.cos(t)) / t2
            c = (t - math.sin(t)) / (t2 * t)
            d = (t2 + 2.0 * math.cos(t) - 2.0) / (2.0 * t2 * t2)
            hs = math.sin(0.5 * t) / t
            hc = math.cos(0.5 * t)
        W = _np_hat(phi)
        W2 = W @ W
        Jl = I3 + b * W + c * W2
        G2 = 0.5 * I3 + c * W + d * W2
        dv = R @ (Jl @ f) * dt
        dp = R @ (G2 @ f) * dt * dt
        qn = _np_quat_mul(qn, np.concatenate([[hc], hs * phi]))
        qn /= np.sqrt(qn @ qn)
        out = np.empty(16)
        out[0:3] = p + v * dt + dp + 0.5 * g * dt * dt
        out[3:6] = v + dv + g * dt
        out[6:10] = qn
        out[10:13] = math.exp(-ita * dt) * ba
        out[13:16] = math.exp(-itg * dt) * bg
        return out

    def hx(x):
        q = x[6:10] / np.sqrt(x[6:10] @ x[6:10])
        R = _np_quat_R(q)
        return np.concatenate([x[0:3] + R @ la for la in levers])

    return fx, hx


def check_models_agree(pb: Problem, pd: PeerData) -> float:
    """Largest |f_numpy - f_jax| and |h_numpy - h_jax| over a few events (must be ~1e-15)."""
    fj, hj = jax.jit(jax_model(pb)[0]), jax.jit(jax_model(pb)[1])
    fn, hn = numpy_model(pb)
    err = 0.0
    x = pd.x0.copy()
    for i in range(min(20, pd.dt.shape[0])):
        a = fn(x, pd.dt[i], pd.u[i])
        b = np.asarray(fj(jnp.asarray(x), jnp.asarray(pd.u[i])))
        dh = hn(a) - np.asarray(hj(jnp.asarray(a)))
        err = max(err, float(np.max(np.abs(a - b))), float(np.max(np.abs(dh))))
        x = a
    if not err < 1e-10:
        raise SystemExit(f"numpy and JAX peer models disagree by {err:g}")
    return err


def _peer_sanity(pb: Problem, pd: PeerData, means: np.ndarray, sol) -> dict:
    p_end = means[pd.block_last, 0:3]
    p_ukfm = sol.p_ned[pd.b0 + 1 : pd.b0 + 1 + p_end.shape[0]]
    rmse = position_rmse(pd.block_stamp_ns, p_end, pb.log.truth, int(pd.block_stamp_ns[0]))
    finite = bool(np.all(np.isfinite(means)))
    dmax = float(np.max(np.linalg.norm(p_end - p_ukfm, axis=1))) if finite else float("nan")
    return dict(pos_rmse_m=rmse, max_dp_vs_ukfm_m=dmax, finite=finite)


def setup_jaxslam_slice(pb: Problem, ex: dict, pd: PeerData, sol, data_label: str) -> Contender:
    """jaxslam's bare scan on exactly the peers' slice, from the same initial state, so that the
    peer ratios compare runs of the same data and the same length (a long run cannot dodge the
    load of a shared machine the way a sub-second run can)."""
    from jaxslam.filters.eskf import FilterState

    core, scan = ex["core"], ex["scan"]
    arrays = jax.device_put({kk: v[pd.b0 :] for kk, v in pb.prep.timeline.arrays().items()})
    b0 = pd.b0
    x0 = ins.NavState(
        R=so3.from_quat(jnp.asarray(sol.q_ned_frd[b0])), v=jnp.asarray(sol.v_ned[b0]),
        p=jnp.asarray(sol.p_ned[b0]), ba=jnp.asarray(sol.accel_bias[b0]), bg=jnp.asarray(sol.gyro_bias[b0]),
    )
    fs = FilterState(x=x0, P=jnp.asarray(sol.P[b0]))
    _, lower_s, compile_s = aot_compile(scan, core, pb.params, fs, arrays)
    out, _ = wall(scan, core, pb.params, fs, arrays)
    means = np.zeros((pd.dt.shape[0], 16))
    means[pd.block_last, 0:3] = np.asarray(out.states.x.p)
    row = dict(
        bench=BENCH, name=f"jaxslam.{core.name}.nav_run_slice", filter=core.name,
        path="nav.run (bare scan)", data=data_label, compile_s=lower_s + compile_s,
        imu_steps=pd.n_imu, fix_epochs=int(pd.has.any(axis=1).sum()), **_peer_sanity(pb, pd, means, sol),
    )
    return Contender(row["name"], lambda: scan(core, pb.params, fs, arrays), pd.n_imu, row,
                     reps=_reps(pd.n_imu))


def setup_filterpy(pb: Problem, pd: PeerData, sol, data_label: str, rounds: int) -> Contender:
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    fx, hx = numpy_model(pb)
    Qs, Rs = peer_Q(pb, pd.dt), peer_R(pb, pd.has)
    has_any = pd.has.any(axis=1)

    def run(n=None):
        n = pd.dt.shape[0] if n is None else n
        pts = MerweScaledSigmaPoints(16, alpha=PEER_ALPHA, beta=PEER_BETA, kappa=PEER_KAPPA)
        ukf = UnscentedKalmanFilter(dim_x=16, dim_z=6, dt=float(np.median(pd.dt)), hx=hx, fx=fx, points=pts)
        ukf.x = pd.x0.copy()
        ukf.P = pd.P0.copy()
        means = np.empty((n, 16))
        for i in range(n):
            ukf.Q = Qs[i]
            ukf.predict(dt=pd.dt[i], u=pd.u[i])
            if has_any[i]:
                ukf.update(pd.y[i], R=Rs[i])
            means[i] = ukf.x
        return means

    run(50)  # warm-up (first calls)
    row = dict(
        bench=BENCH, name="filterpy.ukf", filter="filterpy UKF", path="UnscentedKalmanFilter (numpy)",
        data=data_label, compile_s=None, imu_steps=pd.n_imu, fix_epochs=int(has_any.sum()),
    )
    try:
        means, s, cpu = wall_cpu(run)
        row.update(_peer_sanity(pb, pd, means, sol))
        c = Contender(row["name"], run, pd.n_imu, row, max_rounds=max(0, rounds - 1))
        c.times.append(s)  # the sanity run counts as the first round
        c.cpu_times.append(cpu)
        return c
    except np.linalg.LinAlgError as e:  # pragma: no cover - reported, not hidden
        row["error"] = f"LinAlgError: {e}"
        return Contender(row["name"], lambda: None, pd.n_imu, row, max_rounds=0, times=[float("nan")])


def setup_dynamax(pb: Problem, pd: PeerData, sol, data_label: str) -> Contender:
    from dynamax.nonlinear_gaussian_ssm import ParamsNLGSSM, UKFHyperParams, unscented_kalman_filter

    f, h = jax_model(pb)
    _, hx = numpy_model(pb)
    E = pd.dt.shape[0]
    # dynamax step t: condition on emissions[t], then predict with inputs[t + 1] (Q[t + 1]).
    # Index 0 is the initial state (dummy emission); index i + 1 is event i.
    has_any = pd.has.any(axis=1)
    y = np.empty((E + 1, 6))
    y[0] = hx(pd.x0)
    last = y[0]
    for i in range(E):  # steps without a fix hold the last fix (R = 1e12 there)
        last = pd.y[i] if has_any[i] else last
        y[i + 1] = np.where(np.repeat(pd.has[i], 3), pd.y[i], last)
    R = np.concatenate([np.eye(6)[None] * R_NO_FIX, peer_R(pb, pd.has)])
    Qe = peer_Q(pb, pd.dt)
    Q = np.concatenate([Qe[:1], Qe])
    u = np.concatenate([pd.u[:1], pd.u])
    hyper = UKFHyperParams(alpha=PEER_ALPHA, beta=PEER_BETA, kappa=PEER_KAPPA)

    @jax.jit
    def run(m0, S0, emissions, inputs, Q, R):
        params = ParamsNLGSSM(
            initial_mean=m0, initial_covariance=S0, dynamics_function=f, dynamics_covariance=Q,
            emission_function=h, emission_covariance=R,
        )
        post = unscented_kalman_filter(params, emissions, hyper, inputs, output_fields=["filtered_means"])
        return post.filtered_means, post.marginal_loglik

    args = jax.device_put((pd.x0, pd.P0, y, u, Q, R))
    # dynamax sets jax_default_matmul_precision = "float32" on import (for TPU/GPU); it runs
    # under that setting here and jaxslam under the default (see import_peers)

    def call():
        with jax.default_matmul_precision(DYNAMAX_PRECISION):
            return jax.block_until_ready(run(*args))

    with jax.default_matmul_precision(DYNAMAX_PRECISION):
        _, lower_s, compile_s = aot_compile(run, *args)
    out, _ = wall(call)
    means = np.asarray(out[0])[1:]  # after event i
    row = dict(
        bench=BENCH, name="dynamax.ukf", filter="dynamax UKF", path="unscented_kalman_filter (jit)",
        data=data_label, compile_s=lower_s + compile_s, trace_lower_s=lower_s, xla_compile_s=compile_s,
        imu_steps=pd.n_imu, fix_epochs=int(has_any.sum()), **_peer_sanity(pb, pd, means, sol),
    )
    return Contender(row["name"], call, pd.n_imu, row, reps=_reps(pd.n_imu))


def import_peers() -> None:
    """Import filterpy and dynamax up front, undoing dynamax's global side effect.

    ``import dynamax`` runs ``jax.config.update("jax_default_matmul_precision", "float32")``. The
    setting is part of every jit cache key, so importing dynamax in the middle of a process makes
    every already compiled jaxslam function compile again on its next call. Importing first and
    restoring the default keeps jaxslam's runs under the default configuration; dynamax's own
    runs are wrapped in its setting (``bench_dynamax``)."""
    prev = jax.config.jax_default_matmul_precision
    import dynamax.nonlinear_gaussian_ssm  # noqa: F401
    import filterpy.kalman  # noqa: F401

    jax.config.update("jax_default_matmul_precision", prev)


# ============================================================================================
# Profile: where jaxslam's time goes
# ============================================================================================
def _scan_per_step(step: Callable, carry0, xs, k: int) -> tuple[float, float]:
    """(CPU seconds per scan step, best of k + 2; compile seconds) of ``lax.scan(step)``."""
    fn = jax.jit(lambda c, xs: jax.lax.scan(step, c, xs)[0])
    _, lo, co = aot_compile(fn, carry0, xs)
    wall(fn, carry0, xs)
    cpu = min(wall_cpu(fn, carry0, xs)[2] for _ in range(k + 2))
    n = jax.tree_util.tree_leaves(xs)[0].shape[0]
    return cpu / n, lo + co


def _trace_thunks(fn: Callable, args: tuple, n_steps: int, top: int = 6) -> dict:
    """Run ``fn(*args)`` (already compiled) once under ``jax.profiler.trace`` and count the XLA
    CPU thunks (fusions, dots, custom calls: the units the CPU runtime executes one by one) per
    IMU step, with the most expensive kinds. Durations are under the tracer (inflated)."""
    import collections
    import glob
    import gzip
    import json
    import re
    import shutil
    import tempfile

    d = tempfile.mkdtemp(prefix="bench_filters_trace_")
    try:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            _, traced_s = wall(fn, *args)
        path = glob.glob(f"{d}/**/perfetto_trace.json.gz", recursive=True)[0]
        with gzip.open(path) as f:
            tr = json.load(f)
    finally:
        shutil.rmtree(d, ignore_errors=True)
    events = tr["traceEvents"] if isinstance(tr, dict) else tr
    skip = re.compile(r"^(end: |ThunkExecutor|while|cond|\$|PjitFunction|.*block_until_ready)")
    n, dur = 0, 0.0
    kinds: collections.Counter = collections.Counter()
    counts: collections.Counter = collections.Counter()
    for e in events:
        name = e.get("name", "")
        if e.get("ph") != "X" or skip.match(name):
            continue
        n += 1
        dur += e.get("dur", 0.0)
        kd = re.sub(r"(\.\d+)+(\.clone)?$", "", name)
        kinds[kd] += e.get("dur", 0.0)
        counts[kd] += 1
    return dict(
        thunks_per_step=n / n_steps, thunk_us_per_step=dur / n_steps, traced_s=traced_s,
        top=[(kd, t / n_steps) for kd, t in kinds.most_common(top)],
        top_count=[(kd, c / n_steps) for kd, c in counts.most_common(top)],
    )


def profile_jaxslam(pb: Problem, ftype: str, ex: dict, bare_us_row: float, rf_s: float, k: int) -> list[dict]:
    """Split one filter's time per IMU step: predict vs GNSS update, pieces of the predict
    (separate small scans over the same IMU samples), the XLA thunk count of the scan (one traced
    run), and run_filter's host-side overhead (with the XLA compilations of a warm call)."""
    from jaxslam.filters import eskf, nav_ukfm, ukfm
    from jaxslam.filters.gaussian import safe_cholesky
    from jaxslam.kernels._sigma import fused_propagate, sigma_offsets, spread_covariance
    from jaxslam.models import gnss as gnss_model

    rows = []
    n = pb.n_imu
    n_fix = pb.n_fix_epochs
    scan, core, fs0, arrays = ex["scan"], ex["core"], ex["fs0"], ex["arrays"]
    params = pb.params
    p = params.ins

    def add(piece, us, note="", compile_s=None):
        rows.append(dict(bench=BENCH, name=f"profile.{ftype}.{piece.strip()}", filter=ftype,
                         piece=piece, us_per_step=us, share_of_bare=us / bare_us if bare_us else None,
                         note=note, compile_s=compile_s))

    tl = pb.prep.timeline
    B, K, A = tl.shape
    # the whole scan, the same executable with every fix masked out (predict + scan overhead),
    # and the same scan without the per-slot diagnostics outputs (nav.run writes innovation, S,
    # NIS, ... of every stream at every slot), timed in interleaved rounds
    no_fix = dict(arrays, has=jnp.zeros_like(arrays["has"]))
    step = nav._slot_step(core, params, A)

    def no_diag(fs, blk):
        fs, _ = jax.lax.scan(lambda f, s: (step(f, s)[0], None), fs, blk)
        return core.flush(fs, params.ins), fs.P

    nd = jax.jit(lambda fs, arr: jax.lax.scan(no_diag, fs, arr))
    _, lo, co = aot_compile(nd, fs0, arrays)
    cs = [
        Contender("whole", lambda: scan(core, params, fs0, arrays), n, {}, reps=_reps(n)),
        Contender("masked", lambda: scan(core, params, fs0, no_fix), n, {}, reps=_reps(n)),
        Contender("nodiag", lambda: nd(fs0, arrays), n, {}, reps=_reps(n)),
    ]
    for c in cs:
        wall(c.run)
    run_rounds(cs, k)
    whole, masked, nodiag = (c.finish()["cpu_us_per_step"] for c in cs)
    bare_us = whole  # shares below are of this interleaved measurement
    add("whole scan (nav.run, re-timed here)", whole, f"bare row above: {bare_us_row:.1f} CPU us")
    add("same scan, fixes masked (predict + scan overhead)", masked,
        "same executable, has = False; includes the dt=0 padding slots")
    add("same scan, no per-slot diagnostics output", nodiag,
        "nav._slot_step scanned, only P per block kept", lo + co)

    # GNSS update per fix epoch (A sequential antenna updates, as nav.run does them)
    ep = np.flatnonzero(tl.has.reshape(-1, A).any(axis=1))
    reps = int(np.ceil(2000 / max(len(ep), 1)))
    ep = np.tile(ep, reps)
    uxs = dict(y=jnp.asarray(tl.y.reshape(-1, A, 3)[ep]), gyro=jnp.asarray(tl.gyro.reshape(-1, 3)[ep]))

    def epoch(fs, s):
        for a in range(A):
            lever = params.gnss.lever_arm_frd[a]

            def h(x, lever=lever):
                return gnss_model.antenna_position(x, lever, s["gyro"] - x.bg, params.gnss.time_offset_s)

            R = jnp.diag(jnp.stack([params.gnss.sigma_h[a] ** 2] * 2 + [params.gnss.sigma_v[a] ** 2]))
            fs, _ = core.update(core.flush(fs, params.ins), h, s["y"][a], R, available=True, gate=params.gate_pos)
        return fs, None

    s_ep, c = _scan_per_step(epoch, fs0, uxs, k)
    add(f"GNSS update ({A} antennas), amortised", s_ep * n_fix / n * 1e6,
        f"{s_ep * 1e6:.0f} us per fix epoch x {n_fix} epochs / {n} IMU steps", c)

    # predict pieces over the IMU samples (first 12000 or all)
    m = min(n, 12000)
    sel = np.flatnonzero(tl.dt.reshape(-1) > 0)[:m]
    xs = dict(
        gyro=jnp.asarray(tl.gyro.reshape(-1, 3)[sel]), accel=jnp.asarray(tl.accel.reshape(-1, 3)[sel]),
        dt=jnp.asarray(tl.dt.reshape(-1)[sel]),
    )
    x0 = fs0.x

    def predict_only(fs, s):
        return core.predict(fs, s["gyro"], s["accel"], s["dt"], p), None

    s_, c = _scan_per_step(predict_only, fs0, xs, k)
    add("core.predict alone (IMU samples only)", s_ * 1e6, "no padding slots, no update conds", c)

    def nominal(x, s):
        return ins.propagate(x, s["gyro"], s["accel"], s["dt"], p), None

    s_, c = _scan_per_step(nominal, x0, xs, k)
    add("  of which: nominal ins.propagate", s_ * 1e6, "one INS step, no covariance", c)

    if ftype == "eskf":
        def per_step_cov(fs, s):
            return eskf.predict(fs, s["gyro"], s["accel"], s["dt"], p), None

        s_, c = _scan_per_step(per_step_cov, eskf.FilterState(x=fs0.x, P=fs0.P), xs, k)
        add("  (alternative) eskf.predict, P every step", s_ * 1e6,
            "covariance_interval_s = 0: Van Loan series + F P F^T each step", c)

    else:
        alpha = pb.cfg.filter.ukf_alpha
        w_s = jax.tree_util.tree_map(float, ukfm.SigmaWeights.from_alpha(ins.ERROR_DIM, alpha[0]))
        w_q = jax.tree_util.tree_map(float, ukfm.SigmaWeights.from_alpha(ins.NOISE_DIM, alpha[1]))
        Qn = nav_ukfm.process_noise_cov(p.noise, jnp.median(xs["dt"]))
        xis = sigma_offsets(jnp.linalg.cholesky(fs0.P), w_s.scale)
        ws = sigma_offsets(jnp.linalg.cholesky(Qn), w_q.scale)
        wz = jnp.zeros(ins.NOISE_DIM)

        def fmodel(x, u, w, dt_):
            return ins.propagate(x, u[0], u[1], dt_, p, noise=w)

        def sigma_prop(c, s):
            x, acc = c
            x_c, Es, En = fused_propagate(fmodel, nav_ukfm._phi, nav_ukfm._phi_inv, x,
                                          (s["gyro"], s["accel"]), s["dt"], xis, ws, wz)
            e0 = jnp.zeros(ins.ERROR_DIM)
            P = spread_covariance(e0, Es, w_s.wm0, w_s.wmj, w_s.wc0, w_s.wcj)
            P = P + spread_covariance(e0, En, w_q.wm0, w_q.wmj, w_q.wc0, w_q.wcj)
            return (x_c, 0.5 * acc + P), None

        s_, c = _scan_per_step(sigma_prop, (x0, fs0.P), xs, k)
        add("  of which: 55 points (full noise set) phi/f/phi_inv + 2 covariances", s_ * 1e6,
            "fused_propagate + spread_covariance with fixed offsets (no Cholesky)", c)

        def chols(P, s):
            L = safe_cholesky(P, 0.0)
            Lq = safe_cholesky(nav_ukfm.process_noise_cov(p.noise, s["dt"]))
            return L @ L.T + 1e-30 * Lq[0, 0] * jnp.eye(ins.ERROR_DIM), None

        s_, c = _scan_per_step(chols, fs0.P, xs, k)
        add("  of which: safe_cholesky(P) + safe_cholesky(Q)", s_ * 1e6,
            "each = Cholesky + finiteness check + cond + Cholesky; Q is diagonal", c)

        def plain_chol(P, s):
            L = jnp.linalg.cholesky(P)
            return L @ L.T + 1e-30 * s["dt"] * jnp.eye(ins.ERROR_DIM), None

        s_, c = _scan_per_step(plain_chol, fs0.P, xs, k)
        add("    reference: one plain jnp.linalg.cholesky(P) + L L^T", s_ * 1e6, "", c)

    # XLA thunks per step (one traced run of the scan on the first 64 blocks)
    nb = min(B, 64)
    sub = {kk: v[:nb] for kk, v in arrays.items()}
    n_sub = int(np.sum(tl.dt[:nb] > 0))
    aot_compile(scan, core, params, fs0, sub)
    wall(scan, core, params, fs0, sub)
    best_sub = min(wall_cpu(scan, core, params, fs0, sub)[2] for _ in range(k + 2))
    tr = _trace_thunks(scan, (core, params, fs0, sub), n_sub)
    top = ", ".join(f"{kd} {t:.0f}" for kd, t in tr["top"])
    topc = ", ".join(f"{kd} {c:.0f}" for kd, c in tr["top_count"])
    add("XLA CPU thunks executed per IMU step (traced)", best_sub / n_sub * 1e6,
        f"{tr['thunks_per_step']:.0f} thunks/step = {best_sub / n_sub * 1e6 / tr['thunks_per_step']:.2f}"
        f" CPU us each untraced; most per step: {topc}; most time (traced, run x"
        f"{tr['traced_s'] / best_sub:.0f}): {top}")

    if "epochs" in ex:  # the epoch layout on the same 64 blocks
        sub_np = {kk: v[:nb] for kk, v in tl.arrays().items()}
        lay = nav_epochs.build_epoch_layout(sub_np, pb.cfg.filter.covariance_interval_s, params.mode)
        fn = ex["epochs"]["fn"]
        aot_compile(_run_epochs, params, fs0, lay, core=ex["epochs"]["core"], slot_diag=False)
        wall(fn, params, fs0, lay)
        best_e = min(wall_cpu(fn, params, fs0, lay)[2] for _ in range(k + 2))
        tr = _trace_thunks(fn, (params, fs0, lay), n_sub)
        topc = ", ".join(f"{kd} {c:.1f}" for kd, c in tr["top_count"])
        E_sub = lay.dt.shape[0]
        add("nav_epochs: XLA CPU thunks per IMU step (traced)", best_e / n_sub * 1e6,
            f"{tr['thunks_per_step']:.1f} thunks/step ({tr['thunks_per_step'] * n_sub / E_sub:.0f} per epoch) = "
            f"{best_e / n_sub * 1e6 / tr['thunks_per_step']:.2f} CPU us each untraced; most per step: {topc}")

    # run_filter overhead (host side)
    _, prep_s = wall(pipeline.prepare, pb.log, pb.cfg)
    ptype, fcfg = _filter_cfg(pb, ftype)
    with CompileCounter() as cc:
        _, rf1 = wall(pipeline.run_filter, pb.log, fcfg, ptype, progress=False)
    add("run_filter minus bare scan", (rf_s - bare_us_row * n * 1e-6) / n * 1e6,
        f"prepare() {prep_s:.2f} s; this warm call compiled {cc.count} XLA programs "
        f"({cc.seconds:.2f} s) of {rf1:.2f} s")
    return rows


# ============================================================================================
# Main
# ============================================================================================
COLUMNS = [
    ("filter", "filter"),
    ("path", "path"),
    ("data", "data"),
    ("compile_s", "compile s"),
    ("run_s", "run s (best)"),
    ("imu_steps", "IMU steps"),
    ("us_per_step", "us/step"),
    ("cpu_us_per_step", "CPU us/step"),
    ("pos_rmse_m", "pos RMSE m"),
    ("max_dp_vs_ukfm_m", "max|p-p_ukfm| m"),
]


def _ratio(a, b):
    return a / b if (a is not None and b is not None and b == b and b > 0 and a == a) else float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--smoke", action="store_true",
                    help="60 s simulated, trimmed to 512 output blocks (~52 s); 10 s peer slice (CI size)")
    ap.add_argument("--duration", type=float, default=None, help="simulated seconds (default 3600; smoke 60)")
    ap.add_argument("--peer-seconds", type=float, default=None, help="peer slice (default 60; smoke 10)")
    ap.add_argument("--repeats", type=int, default=None,
                    help="interleaved timing rounds (default 3; full hour 2); cheap runs go twice per round")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--profile", action="store_true", help="also split jaxslam's time into pieces")
    ap.add_argument("--no-peers", action="store_true")
    ap.add_argument("--json", default=None, help="also append the JSON lines to this file")
    a = ap.parse_args(argv)
    duration = a.duration or (60.0 if a.smoke else 3600.0)
    peer_s = a.peer_seconds or (10.0 if a.smoke else 60.0)
    k = a.repeats or (3 if duration <= 600 else 2)  # interleaved rounds
    mode = "smoke" if a.smoke else "full"
    t_all = time.perf_counter()

    info = machine_info()
    print(f"# bench_filters ({mode}): {duration:g} s simulated, 200 Hz IMU + 5 Hz dual GNSS, peers on the "
          f"last {peer_s:g} s, best of {k} interleaved rounds")
    print(f"# {info['cpu']}, {info['cores']} cores, load {info['loadavg_1_5_15']}, jax {info['jax']} "
          f"({info['backend']}), OPENBLAS_CORETYPE={info['OPENBLAS_CORETYPE']}")
    emit(dict(bench=BENCH, name="machine", mode=mode, **info), a.json)

    if not a.no_peers:
        import_peers()
    pb = make_problem(duration, a.seed, pow2_blocks=a.smoke)
    duration = (pb.log.imu.stamp_ns[-1] - pb.log.imu.stamp_ns[0]) * 1e-9 + 1.0 / pb.prep.imu_rate_hz
    label = f"{duration:.1f} s"
    print(f"# simulated {duration:g} s (sim {pb.sim_s:.1f} s): {pb.n_imu} IMU steps after alignment, "
          f"{pb.n_fix_epochs} fix epochs, timeline {pb.prep.timeline.shape}")
    emit(dict(bench=BENCH, name="data", mode=mode, duration_s=duration, sim_s=pb.sim_s,
              imu_steps=pb.n_imu, fix_epochs=pb.n_fix_epochs, timeline=list(pb.prep.timeline.shape)), a.json)

    # ---- set-up: compile and warm everything (compile times measured here)
    contenders, extras = [], {}
    for ftype in FILTERS:
        cs, ex = setup_jaxslam(pb, ftype, label, k)
        contenders += cs
        extras[ftype] = ex
    # the preintegrated UKF-M against the per-step one (same data): largest position difference
    s_u, s_p = extras["ukfm"]["sol"], extras["ukfm_preint"]["sol"]
    dmax_pre = float(np.max(np.linalg.norm(s_p.p_ned - s_u.p_ned, axis=1)))
    for c in contenders:
        if c.name.startswith("jaxslam.ukfm_preint."):
            c.row["max_dp_vs_ukfm_m"] = dmax_pre
    print(f"# ukfm preintegrated vs steps: max |p - p_ukfm| {dmax_pre:.2e} m over the log")
    if not a.no_peers:
        sol = extras["ukfm"]["sol"]
        pd = peer_slice(pb, sol, peer_s)
        err = check_models_agree(pb, pd)
        plabel = f"last {peer_s:g} s"
        print(f"# peer model check: numpy f/h vs JAX f/h max |diff| {err:.1e}")
        contenders.append(setup_jaxslam_slice(pb, extras["ukfm"], pd, sol, plabel))
        contenders.append(setup_dynamax(pb, pd, sol, plabel))
        contenders.append(setup_filterpy(pb, pd, sol, plabel, rounds=min(k, 2)))
    # ---- interleaved timing rounds
    run_rounds(contenders, k)
    by = {}
    for c in contenders:
        r = c.finish()
        if r["name"].endswith("run_filter"):
            r["compile_s"] = max(r["first_call_s"] - r["run_s"], 0.0)
        by[r["name"]] = r
        emit(dict(r, mode=mode), a.json)
    rows = [by[f"jaxslam.{f}.{p}"] for f in FILTERS for p in ("nav_run", "nav_epochs", "run_filter")
            if f"jaxslam.{f}.{p}" in by]
    peers = [by[n] for n in ("jaxslam.ukfm.nav_run_slice", "filterpy.ukf", "dynamax.ukf") if n in by]

    print()
    table(rows + peers, COLUMNS, title=f"Per-IMU-step time ({mode}; compile measured separately)")
    print("  run_filter 'compile s' = first call - best warm call (it compiles the scan again: "
          "run_filter pads to power-of-two chunks of blocks, the bare row runs the exact timeline).")

    # ---- hour
    hour_rows = []
    for ftype in FILTERS:
        for path in ("nav_run", "nav_epochs", "run_filter"):
            if f"jaxslam.{ftype}.{path}" not in by:
                continue
            r = by[f"jaxslam.{ftype}.{path}"]
            measured = duration >= 3600.0 - 1e-6
            scale = 1.0 if measured else HOUR_IMU_STEPS / r["imu_steps"]
            s = r["run_s"] * scale
            hr = dict(bench=BENCH, name=f"hour.{ftype}.{path}", filter=ftype, path=r["path"],
                      hour_s=s, hour_cpu_s=r["cpu_s"] * scale,
                      how="measured" if measured else f"extrapolated from {label}",
                      target_s=TARGET_HOUR_S[ftype], ratio_to_target=s / TARGET_HOUR_S[ftype],
                      meets=bool(s < TARGET_HOUR_S[ftype]),
                      ratio_to_target_cpu=r["cpu_s"] * scale / TARGET_HOUR_S[ftype],
                      meets_cpu=bool(r["cpu_s"] * scale < TARGET_HOUR_S[ftype]), compile_s=r["compile_s"],
                      mode=mode)
            hour_rows.append(hr)
            emit(hr, a.json)
    print()
    table(hour_rows, [("filter", "filter"), ("path", "path"), ("how", "how"), ("hour_s", "1 h s"),
                      ("hour_cpu_s", "1 h CPU s"),
                      ("target_s", "target s"), ("ratio_to_target", "wall / target"), ("meets", "meets"),
                      ("ratio_to_target_cpu", "CPU / target"), ("meets_cpu", "meets (CPU)"),
                      ("compile_s", "compile s")],
          title="One hour of 200 Hz IMU + 5 Hz dual GNSS (after compilation)")
    print("  '1 h CPU s' = this process's CPU time for the same run: what the run would take with a "
          "core to itself if the work is single-threaded (the machine is shared).")

    # ---- ratios (wall time, and process CPU time, which a loaded machine inflates far less)
    def us(name, cpu=False):
        return by[name]["cpu_us_per_step" if cpu else "us_per_step"]

    ratios = []

    def ratio(what, num, den, target):
        v, vc = _ratio(us(num), us(den)), _ratio(us(num, True), us(den, True))
        known = target == target
        rr = dict(bench=BENCH, name=f"ratio.{what}", num=num, den=den, ratio=v, ratio_cpu=vc,
                  target=target if known else None, meets=bool(v >= target) if known else None,
                  meets_cpu=bool(vc >= target) if known else None, mode=mode)
        ratios.append(dict(rr, what=what))
        emit(rr, a.json)

    U, E = "jaxslam.ukfm", "jaxslam.eskf"
    nan = float("nan")
    if peers:
        ratio("filterpy / ukfm, same slice", "filterpy.ukf", f"{U}.nav_run_slice", TARGET_VS_FILTERPY)
        ratio("dynamax / ukfm, same slice", "dynamax.ukf", f"{U}.nav_run_slice", 1.0)
        ratio("filterpy / ukfm bare scan, whole log", "filterpy.ukf", f"{U}.nav_run", TARGET_VS_FILTERPY)
        ratio("dynamax / ukfm bare scan, whole log", "dynamax.ukf", f"{U}.nav_run", 1.0)
        ratio("filterpy / ukfm run_filter", "filterpy.ukf", f"{U}.run_filter", TARGET_VS_FILTERPY)
        ratio("dynamax / ukfm run_filter", "dynamax.ukf", f"{U}.run_filter", 1.0)
    if f"{E}.nav_epochs" in by:
        ratio("eskf nav.run / nav_epochs, bare scans", f"{E}.nav_run", f"{E}.nav_epochs", nan)
    if f"{U}_preint.nav_epochs" in by:
        ratio("ukfm preintegrated nav.run / nav_epochs, bare scans", f"{U}_preint.nav_run",
              f"{U}_preint.nav_epochs", nan)
    ratio("ukfm / eskf, bare scan", f"{U}.nav_run", f"{E}.nav_run", nan)
    ratio("ukfm steps / preintegrated, bare scan", f"{U}.nav_run", f"{U}_preint.nav_run", nan)
    ratio("ukfm steps / preintegrated, run_filter", f"{U}.run_filter", f"{U}_preint.run_filter", nan)
    ratio("ukfm / eskf, run_filter", f"{U}.run_filter", f"{E}.run_filter", nan)
    ratio("run_filter / bare scan, eskf", f"{E}.run_filter", f"{E}.nav_run", nan)
    ratio("run_filter / bare scan, ukfm", f"{U}.run_filter", f"{U}.nav_run", nan)
    if peers:
        print()
        c_dx, c_u, c_e = (by[n]["compile_s"] for n in ("dynamax.ukf", f"{U}.nav_run", f"{E}.nav_run"))
        print(f"  compile: dynamax {fmt_s(c_dx)} s, jaxslam UKF-M scan {fmt_s(c_u)} s, "
              f"ESKF scan {fmt_s(c_e)} s")
    print()

    def yes(b):
        return "-" if b is None else ("yes" if b else "NO")

    table([dict(what=r["what"], ratio=fmt_s(r["ratio"], 2), ratio_cpu=fmt_s(r["ratio_cpu"], 2),
                target="-" if r["target"] is None else f">= {r['target']:g}",
                meets=yes(r["meets"]), meets_cpu=yes(r["meets_cpu"])) for r in ratios],
          [("what", "ratio of per-step times (same run)"), ("ratio", "wall"), ("ratio_cpu", "CPU"),
           ("target", "target"), ("meets", "meets (wall)"), ("meets_cpu", "meets (CPU)")],
          title="Ratios: how many times faster the second is than the first")

    if a.profile:
        prof = []
        for ftype in ("eskf", "ukfm"):
            prof += profile_jaxslam(pb, ftype, extras[ftype],
                                    by[f"jaxslam.{ftype}.nav_run"]["cpu_us_per_step"],
                                    by[f"jaxslam.{ftype}.run_filter"]["cpu_s"], k)
        for r in prof:
            emit(dict(r, mode=mode), a.json)
        print()
        table(prof, [("filter", "filter"), ("piece", "piece"), ("us_per_step", "CPU us/IMU step"),
                     ("share_of_bare", "/ bare"), ("compile_s", "compile s"), ("note", "note")],
              title="Where jaxslam's time goes (process CPU time per IMU step, best of k + 2; "
                    "pieces are separate scans over the same IMU samples)")

    total = time.perf_counter() - t_all
    info_end = machine_info()["loadavg_1_5_15"]
    emit(dict(bench=BENCH, name="total", mode=mode, seconds=total, loadavg_end=info_end), a.json)
    print(f"\n# total {total:.1f} s; load average at the end {info_end}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
