"""From a :class:`MissionLog` and a :class:`Config` to a :class:`NavSolution` (no file I/O).

Steps: GNSS fixes to NED at the mission origin -> initial alignment -> blocked timeline ->
filter (ESKF or UKF-M) run in fixed-size chunks of blocks (one compilation serves every chunk
and every mission with the same block size; a progress bar advances per chunk) -> products.

The same pieces are exposed for the tuning layer: :func:`prepare` builds everything that does
not depend on tunable parameters once, and :func:`nav_params` / :func:`initial_filter_state`
turn a :class:`Config` into the pytrees the differentiable :func:`jaxslam.filters.nav.run`
consumes.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam import exported, geodesy, runtime
from jaxslam.config import Config
from jaxslam.filters import nav
from jaxslam.filters.eskf import FilterState, PendingCov
from jaxslam.filters.gaussian import chi2_threshold
from jaxslam.filters.timeline import Timeline, build_timeline
from jaxslam.lie import euler, so3
from jaxslam.measurements import MissionLog
from jaxslam.models import alignment as _alignment
from jaxslam.models import ins
from jaxslam.shapes import device_array, rowwise
from jaxslam.solution import NavSolution, SensorDiagnostics

__all__ = [
    "Prepared",
    "prepare",
    "align_log",
    "Aligned",
    "nav_params",
    "initial_filter_state",
    "make_core",
    "mounted_imu",
    "run_filter",
    "filter_timeline",
    "uses_epoch_engine",
    "CHUNK_BLOCKS",
]

CHUNK_BLOCKS = 1024  # blocks per compiled chunk (~100 s at 10 Hz output)
EPOCH_MULTIPLE = 64  # GNSS epochs per chunk of the ESKF epoch engine: a multiple of this
RECORDS_MIN = 4  # output records per GNSS epoch of the epoch engine: at least this, a power of two
_K_QUANTUM = 8  # block length is padded to a multiple of this, so missions share compilations

_ROLES = ("gnss_primary", "gnss_secondary")


@dataclasses.dataclass(frozen=True)
class Prepared:
    """Everything derived from the log that tunable parameters do not change."""

    origin_lla: np.ndarray
    roles: tuple[str, ...]  # antenna roles used, in antenna order
    topics: tuple[str, ...]
    alignment: _alignment.Alignment
    timeline: Timeline
    imu_rate_hz: float
    yaw_stream: bool = False  # the timeline's last stream is AHRS yaw (imu.orientation_yaw_*)


def _antenna_roles(log: MissionLog, cfg: Config) -> tuple[str, ...]:
    roles = ["gnss_primary"]
    sec = log.gnss.get("secondary")
    if cfg.gnss.secondary is not None and sec is not None and sec.n > 0:
        roles.append("gnss_secondary")
    return tuple(roles)


# row-wise products, kept in `jaxslam.exported`'s store with the compilation cache
_lla_to_ned = exported.jit(jax.vmap(geodesy.lla_to_ned, in_axes=(0, None)), "rows_lla_to_ned")
_ned_to_lla = exported.jit(jax.vmap(geodesy.ned_to_lla, in_axes=(0, None)), "rows_ned_to_lla")
_to_quat = exported.jit(jax.vmap(so3.to_quat), "rows_to_quat")
_from_quat = jax.jit(jax.vmap(so3.from_quat))


def _fixes_ned(log: MissionLog, origin: np.ndarray, role: str):
    fx = log.gnss[role.split("_", 1)[1]]
    y = rowwise(_lla_to_ned, fx.lla, shared=(device_array(origin),)) if fx.n else np.zeros((0, 3))
    return fx.stamp_ns, y, fx.cov_ned


def mounted_imu(log: MissionLog, cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """IMU samples in body FRD: ``R_body_imu @ sample`` with ``imu.mounting_rpy_deg``."""
    rpy = np.deg2rad(np.asarray(cfg.imu.mounting_rpy_deg, dtype=float))
    if not np.any(rpy):
        return log.imu.gyro_frd, log.imu.accel_frd
    R = np.asarray(euler.euler_to_matrix_jit(device_array(rpy)))
    return log.imu.gyro_frd @ R.T, log.imu.accel_frd @ R.T


def ahrs_yaw(log: MissionLog, cfg: Config, rate_hz: float, first: int = 0,
             required: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """AHRS yaw measurements from the IMU messages' orientation (``imu.orientation_yaw_*``):
    ``(stamp_ns (M,), y (M, 3) = [yaw, 0, 0] rad, cov (M, 3, 3) NaN)``, the yaw of the body x axis
    (the IMU orientation composed with ``imu.mounting_rpy_deg``) minus the configured offset, at
    most ``orientation_yaw_rate_hz`` (every m-th sample with a valid orientation, starting with
    the ``first``-th: a later segment of a mission continues the decimation). Raises InputError
    naming the topic when the messages carry no orientation (``required``; else: none)."""
    q = log.imu.q_ned_frd
    ok = orientation_valid(log)
    if not ok.any() and required:
        raise no_orientation_error(log.source, log.imu.topic)
    idx = np.nonzero(ok)[0]
    idx = idx[int(first) :: ahrs_yaw_every(cfg, rate_hz)]
    if idx.size == 0:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3))
    R = np.asarray(_from_quat(device_array(np.asarray(q, np.float64)[idx])))
    rpy = np.deg2rad(np.asarray(cfg.imu.mounting_rpy_deg, dtype=float))
    if np.any(rpy):  # R_ned_body = R_ned_imu R_imu_body, R_imu_body = R_body_imu^T
        R = R @ np.asarray(euler.euler_to_matrix_jit(device_array(rpy))).T
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0]) - np.deg2rad(cfg.imu.orientation_yaw_offset_deg)
    yaw = np.arctan2(np.sin(yaw), np.cos(yaw))
    y = np.zeros((idx.size, 3))
    y[:, 0] = yaw
    return np.asarray(log.imu.stamp_ns)[idx], y, np.full((idx.size, 3, 3), np.nan)


def orientation_valid(log: MissionLog) -> np.ndarray:
    """(N,) bool: the IMU samples whose message carries an orientation (the AHRS yaw source)."""
    q = log.imu.q_ned_frd
    return np.zeros(log.imu.n, bool) if q is None else np.all(np.isfinite(np.asarray(q)), axis=1)


def no_orientation_error(source, topic):
    """The InputError of AHRS yaw aiding configured on a log without any IMU orientation."""
    from jaxslam.io.errors import InputError

    return InputError(
        "imu.orientation_yaw_sigma_deg is set but no IMU message carries an orientation "
        "(orientation_covariance[0] = -1 in every message)", file=source, topic=topic,
        field="orientation", kind="schema")


def ahrs_yaw_every(cfg: Config, rate_hz: float) -> int:
    """AHRS yaw decimation: every m-th sample with a valid orientation (:func:`ahrs_yaw`)."""
    return max(1, int(round(rate_hz / cfg.imu.orientation_yaw_rate_hz)))


@dataclasses.dataclass(frozen=True)
class Aligned:
    """What :func:`prepare` derives from a log before the timeline: the filter's inputs in its
    frames (IMU mounted to body FRD, fixes in NED at ``origin_lla``, AHRS yaw) and the alignment."""

    origin_lla: np.ndarray
    roles: tuple[str, ...]
    topics: tuple[str, ...]
    alignment: _alignment.Alignment
    imu_rate_hz: float
    output_every: int  # IMU samples per output block
    yaw_stream: bool
    stamp_ns: np.ndarray  # (N,) IMU
    gyro: np.ndarray  # (N, 3) body FRD
    accel: np.ndarray  # (N, 3)
    streams: list  # per antenna (and AHRS yaw) (stamp_ns (M,), y (M, 3), cov (M, 3, 3))


def align_log(log: MissionLog, cfg: Config, yaw_required: bool = True) -> Aligned:
    """Origin, antenna roles, inputs in the filter's frames and the initial alignment of ``log``
    (yaw_required: see :func:`ahrs_yaw`'s ``required``)."""
    if "primary" not in log.gnss or log.gnss["primary"].n == 0:
        raise _alignment.AlignmentError(f"{log.source}: no primary GNSS fixes")
    origin = (
        np.asarray(log.origin_lla, dtype=float)
        if log.origin_lla is not None
        else np.asarray(log.gnss["primary"].lla[0], dtype=float)
    )
    roles = _antenna_roles(log, cfg)
    if cfg.gnss.mode == "position_heading" and len(roles) < 2:
        raise _alignment.AlignmentError(
            f"{log.source}: gnss.mode position_heading needs the secondary antenna's fixes"
        )
    fixes = [_fixes_ned(log, origin, r) for r in roles]
    ants = [cfg.gnss.primary, cfg.gnss.secondary][: len(roles)]
    levers = np.array([a.lever_arm_frd for a in ants], dtype=float)
    sig_h = np.array([a.sigma_horizontal for a in ants], dtype=float)
    g = float(geodesy.normal_gravity_jit(origin[0], origin[2]))
    ini = cfg.initial
    gyro, accel = mounted_imu(log, cfg)
    al = _alignment.align(
        log.imu.stamp_ns,
        accel,
        [(f[0], f[1]) for f in fixes],
        levers,
        sig_h,
        window_s=ini.alignment_window_s,
        sigma_position=ini.sigma_position_m,
        sigma_velocity=ini.sigma_velocity_mps,
        sigma_roll_pitch=np.deg2rad(ini.sigma_roll_pitch_deg),
        sigma_yaw=np.deg2rad(ini.sigma_yaw_deg),
        sigma_accel_bias=ini.sigma_accel_bias,
        sigma_gyro_bias=ini.sigma_gyro_bias,
        gravity=g,
    )
    dt_imu = np.median(np.diff(log.imu.stamp_ns)) * 1e-9
    rate = 1.0 / dt_imu
    every = max(1, int(round(rate / cfg.output.rate_hz)))
    yaw_stream = cfg.imu.orientation_yaw_sigma_deg is not None
    streams = fixes + ([ahrs_yaw(log, cfg, rate, required=yaw_required)] if yaw_stream else [])
    topics = tuple(log.gnss[r.split("_", 1)[1]].topic for r in roles)
    return Aligned(
        origin_lla=origin, roles=roles, topics=topics, alignment=al, imu_rate_hz=rate, output_every=every,
        yaw_stream=yaw_stream, stamp_ns=np.asarray(log.imu.stamp_ns), gyro=gyro, accel=accel, streams=streams,
    )


def prepare(log: MissionLog, cfg: Config, block_size: Optional[int] = None) -> Prepared:
    """Origin, alignment and timeline for ``log`` under ``cfg``."""
    a = align_log(log, cfg)
    tl = build_timeline(
        a.stamp_ns,
        a.gyro,
        a.accel,
        a.streams,
        start_index=a.alignment.start_index,
        output_every=a.output_every,
        block_size=block_size,
        block_multiple=_K_QUANTUM,
    )
    return prepared(a, tl)


def prepared(a: Aligned, tl: Timeline, alignment: Optional[_alignment.Alignment] = None) -> Prepared:
    """The :class:`Prepared` of ``a`` with timeline ``tl`` (alignment: default ``a``'s)."""
    return Prepared(
        origin_lla=a.origin_lla, roles=a.roles, topics=a.topics,
        alignment=a.alignment if alignment is None else alignment, timeline=tl, imu_rate_hz=a.imu_rate_hz,
        yaw_stream=a.yaw_stream,
    )


def _inv_tau(tau: float) -> float:
    return 0.0 if np.isinf(tau) else 1.0 / tau


def nav_params(cfg: Config, prep: Prepared) -> nav.NavFilterParams:
    """Filter parameters (pytree of float64 arrays) from the configuration."""
    imu = cfg.imu
    origin = prep.origin_lla
    noise = ins.ImuNoise(
        accel_nd=device_array(imu.accelerometer_noise_density),
        gyro_nd=device_array(imu.gyroscope_noise_density),
        accel_rw=device_array(imu.accelerometer_random_walk),
        gyro_rw=device_array(imu.gyroscope_random_walk),
        inv_tau_a=device_array(_inv_tau(imu.accelerometer_bias_tau_s)),
        inv_tau_g=device_array(_inv_tau(imu.gyroscope_bias_tau_s)),
    )
    g = float(geodesy.normal_gravity_jit(origin[0], origin[2]))
    w_ie = geodesy.earth_rate_ned(origin[0]) if cfg.filter.earth_rotation else device_array(np.zeros(3))
    insp = ins.InsParams(noise=noise, gravity_ned=device_array(np.array([0.0, 0.0, g])), earth_rate_ned=w_ie)
    ants = [cfg.gnss.primary, cfg.gnss.secondary][: len(prep.roles)]
    levers = device_array(np.array([a.lever_arm_frd for a in ants], dtype=np.float64))
    sh = device_array(np.array([a.sigma_horizontal for a in ants], dtype=np.float64))
    sv = device_array(np.array([a.sigma_vertical for a in ants], dtype=np.float64))
    if cfg.gnss.sigma_heading_deg is not None:
        s_psi = np.deg2rad(cfg.gnss.sigma_heading_deg)
    elif len(ants) > 1 and cfg.gnss.mode == "position_heading":
        # derived from the baseline only where the heading is measured; in mode "positions" it is
        # unused (and the baseline may be zero, e.g. lever arms zeroed before calibration)
        base = np.asarray(ants[1].lever_arm_frd) - np.asarray(ants[0].lever_arm_frd)
        s_psi = float(np.hypot(ants[0].sigma_horizontal, ants[1].sigma_horizontal) / np.linalg.norm(base[:2]))
    else:
        s_psi = 1.0
    p = cfg.filter.gating_probability
    gate3 = np.inf if p >= 1.0 else chi2_threshold(3, p)
    gate1 = np.inf if p >= 1.0 else chi2_threshold(1, p)
    gp = nav.GnssParams(
        lever_arm_frd=levers,
        sigma_h=sh,
        sigma_v=sv,
        time_offset_s=device_array(cfg.gnss.time_offset_s),
        sigma_heading=device_array(s_psi),
    )
    return nav.NavFilterParams(
        ins=insp,
        gnss=gp,
        gate_pos=device_array(gate3),
        gate_heading=device_array(gate1),
        mode=cfg.gnss.mode,
        use_message_covariance=cfg.gnss.use_message_covariance,
        yaw_aiding=prep.yaw_stream,
        sigma_yaw_aid=device_array(np.deg2rad(cfg.imu.orientation_yaw_sigma_deg or 1.0)),
    )


def initial_filter_state(
    prep: Prepared,
    accel_bias: jnp.ndarray,
    gyro_bias: jnp.ndarray,
    sigmas: Optional[jnp.ndarray] = None,
    deferred: bool = False,
) -> FilterState:
    """Initial nominal state from the alignment, biases as given (tunable), diagonal P0."""
    al = prep.alignment
    pending = PendingCov.zeros() if deferred else None
    x0 = ins.NavState(
        R=device_array(al.R), v=device_array(al.v), p=device_array(al.p), ba=accel_bias, bg=gyro_bias
    )
    if sigmas is None:  # the alignment's host sigmas: P on the host (an eager jnp.diag compiles in every process)
        P = device_array(np.diag(np.asarray(al.sigmas) ** 2))
    else:
        P = jnp.diag(sigmas**2)
    return FilterState(x=x0, P=P, pending=pending)


def make_core(filter_type: str, cfg: Config) -> nav.FilterCore:
    """The filter core by name: "eskf" or "ukfm" (cached, so jit caches are reused).

    UKF-M with ``filter.ukfm_propagation = "preintegrated"``: sigma points propagated once per
    ``filter.covariance_interval_s`` (and before every update) through the IMU preintegration
    (`jaxslam.filters.nav_ukfm.PreintPending`); needs ``filter.ukf_mean = "ukfm"``
    (ConfigError otherwise)."""
    from jaxslam.config import resolved_ukfm_propagation

    prop = resolved_ukfm_propagation(cfg.filter)
    if filter_type == "ukfm" and prop == "preintegrated" and cfg.filter.ukf_mean != "ukfm":
        from jaxslam.config import ConfigError

        raise ConfigError(
            "filter.ukfm_propagation: 'preintegrated' needs filter.ukf_mean 'ukfm', "
            f"got {cfg.filter.ukf_mean!r}"
        )
    return _core(
        filter_type,
        tuple(cfg.filter.ukf_alpha),
        cfg.filter.ukf_weights,
        cfg.filter.covariance_interval_s,
        cfg.filter.ukf_mean,
        prop,
    )


@functools.lru_cache(maxsize=None)
def _core(
    filter_type: str, alpha: tuple, weights: str, cov_interval: float, mean: str = "ukfm",
    propagation: str = "steps",
) -> nav.FilterCore:
    if filter_type == "eskf":
        from jaxslam.filters import eskf

        if cov_interval <= 0.0:
            return nav.FilterCore(predict=eskf.predict, update=eskf.update, name="eskf")
        from jaxslam.filters import nav_epochs

        return nav.FilterCore(
            predict=functools.partial(eskf.predict_deferred, interval_s=cov_interval),
            update=eskf.update,
            name="eskf",
            flush=eskf.flush,
            epochs=nav_epochs.ESKF_STAGE,
        )
    if filter_type == "ukfm":
        from jaxslam.filters import nav_ukfm

        return nav_ukfm.make_core(alpha, weights, mean, propagation, cov_interval)
    raise ValueError(f"unknown filter {filter_type!r}: choose 'ukfm' or 'eskf'")


@jax.jit
def _run_chunk(core, params, fs0, arrays):
    return nav.run(core, params, fs0, arrays, checkpoint=False)


# row i of every leaf: one executable for the carried state (eager indexing compiled two ops per
# leaf shape in every new process)
_tree_row = exported.jit(lambda tree, i: jax.tree_util.tree_map(lambda a: a[i], tree), "tree_row")


def _epochs_chunk(core, params, fs0, layout):
    from jaxslam.filters import nav_epochs

    # per-epoch diagnostics (the one update slot of each epoch, ``layout.diag_slot``): the
    # dense (B, K) slot arrays would be ~0.2 GB per hour for the attempted updates read here
    return nav_epochs.run_epochs(params, fs0, layout, core=core, slot_diag=False)


# kept traced in `jaxslam.exported`'s store when the compilation cache is on (a batch worker's
# first mission then skips tracing and lowering the engine: ~2 s)
_run_epochs_chunk = exported.jit(_epochs_chunk, "filter_epochs")
# the UKF-M's sigma-point products without XLA:CPU's YNNPACK fusions (`runtime.NO_YNN_FUSIONS`):
# interleaved in one process, 300 s mission, run_filter 0.415 -> 0.337 s (ESKF: 0.171 / 0.175)
_run_epochs_chunk_ukfm = exported.jit(_epochs_chunk, "filter_epochs_ukfm", compiler_options=runtime.NO_YNN_FUSIONS)


def uses_epoch_engine(cfg: Config, core: nav.FilterCore) -> bool:
    """Whether ``core`` runs by the epoch engine of :mod:`jaxslam.filters.nav_epochs` (in
    :func:`run_filter` and the tuning objectives): a core with an epoch stage (the
    deferred-covariance ESKF, the preintegrated UKF-M) whose engine key
    (``filter.eskf_engine`` / ``filter.ukfm_engine``) is "epochs"."""
    engine = cfg.filter.eskf_engine if core.name == "eskf" else cfg.filter.ukfm_engine
    # the layout needs a flush interval: a preintegrated UKF-M with covariance_interval_s = 0
    # (a flush at every sample) runs by the per-sample scan
    return core.epochs is not None and engine == "epochs" and cfg.filter.covariance_interval_s > 0.0


def _epoch_runner(cfg: Config, core: nav.FilterCore, params: nav.NavFilterParams, tl: Timeline, C: int,
                  floor: Optional[dict] = None):
    """``run(fs, chunk) -> RunOutput`` over :mod:`jaxslam.filters.nav_epochs` (equal to
    ``_run_chunk`` with ``core``, the deferred ESKF or the preintegrated UKF-M): epoch length, flush rows and records per epoch are
    the largest any of the mission's chunks needs (a first pass over the chunks' layouts, one
    chunk at a time), and so are the epochs per chunk (rounded up to a multiple of
    ``EPOCH_MULTIPLE``): every chunk of a mission, the short last one included, runs one
    compiled shape, and missions logged at the same rates share it. (Padding to a power of two
    instead, as before, traced and compiled the engine twice per mission - 2-3 s each - and ran
    a full chunk, 513 epochs at 5 Hz, as 1024.)"""
    from jaxslam.filters import nav_epochs

    kw = dict(interval_s=cfg.filter.covariance_interval_s, mode=params.mode, yaw_aiding=params.yaw_aiding)
    shape = dict(epoch_len=1, n_segments=1, n_records=1, n_epochs=1) if floor is None else dict(floor)
    for s in range(0, tl.shape[0], C):
        lay = nav_epochs.build_epoch_layout(_pad_blocks(tl.arrays(s, s + C), C), **kw)
        shape = dict(epoch_len=max(shape["epoch_len"], int(lay.dt.shape[1])),
                     n_segments=max(shape["n_segments"], lay.n_segments),
                     n_records=max(shape["n_records"], int(lay.rec_x.shape[1])),
                     n_epochs=max(shape["n_epochs"], int(lay.dt.shape[0])))
        del lay
    shape["n_epochs"] = -(-shape["n_epochs"] // EPOCH_MULTIPLE) * EPOCH_MULTIPLE
    # output blocks per epoch: 2 at 10 Hz output / 5 Hz GNSS, more where an epoch spans a gap
    # or the tail after the last fix - data, not rates: a power of two >= RECORDS_MIN, so that
    # missions logged at the same rates share the compilation (records are gathers: cheap)
    shape["n_records"] = max(RECORDS_MIN, 1 << (shape["n_records"] - 1).bit_length())
    if floor is not None:  # the caller's running maximum (jaxslam.streaming: one shape for all parts)
        floor.update(shape)
    engine = _run_epochs_chunk_ukfm if core.name == "ukfm" else _run_epochs_chunk

    def run(fs, chunk):
        """-> (RunOutput with per-epoch ``diag``, flat slot ``b * K + k`` of each epoch's update)."""
        lay = nav_epochs.build_epoch_layout(_pad_blocks(chunk, C), **kw, **shape)
        return engine(core, params, fs, lay), np.asarray(lay.diag_slot)

    run.shape = shape
    return run


def _pad_blocks(arrays: dict, n: int) -> dict:
    out = {}
    for k, a in arrays.items():
        pad = n - a.shape[0]
        if pad:
            fill = False if a.dtype == bool else (np.nan if k == "cov" else 0.0)
            a = np.concatenate([a, np.full((pad,) + a.shape[1:], fill, dtype=a.dtype)])
        out[k] = a
    return out


def run_filter(
    log: MissionLog,
    cfg: Config,
    filter_type: Optional[str] = None,
    progress: bool = True,
    chunk_blocks: int = CHUNK_BLOCKS,
    prep: Optional[Prepared] = None,
) -> NavSolution:
    """Filter a whole mission; returns the solution at the output rate with diagnostics.

    prep: :func:`prepare` of ``(log, cfg)`` when the caller has it (the smoother needs it too);
    default: prepared here."""
    t_start = time.perf_counter()
    ftype = filter_type or cfg.filter.type
    prep = prepare(log, cfg) if prep is None else prep
    params = nav_params(cfg, prep)
    core = make_core(ftype, cfg)
    fs0 = core.init(initial_filter_state(
        prep,
        device_array(np.asarray(cfg.imu.initial_accel_bias, dtype=np.float64)),
        device_array(np.asarray(cfg.imu.initial_gyro_bias, dtype=np.float64)),
        deferred=core.flush is not nav._identity,
    ))  # core.init: the same pending structure in every chunk (one compilation)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(
            total=prep.timeline.shape[0], desc=f"{ftype} {log.source}", unit="epoch", leave=False, disable=None
        )
    x_blocks, P_blocks, streams, _ = filter_timeline(cfg, core, params, prep.timeline, fs0, chunk_blocks, bar)
    if bar is not None:
        bar.close()
    return _solution(log, cfg, prep, params, fs0, x_blocks, P_blocks, streams, ftype, time.perf_counter() - t_start)


def filter_timeline(cfg: Config, core: nav.FilterCore, params: nav.NavFilterParams, tl: Timeline, fs0,
                    chunk_blocks: int = CHUNK_BLOCKS, bar=None, epoch_shape: Optional[dict] = None):
    """Run the filter from ``fs0`` (the state at ``tl.t0_ns``) over every block of ``tl``.

    Returns ``(x_blocks, P_blocks, streams, fs)``: the block-end states and covariances (host
    arrays, leading axis B), per stream the attempted updates (:func:`_attempted_updates`) and
    the filter state after the last block (device arrays; a later timeline that starts at
    that block's end continues from it: :mod:`jaxslam.streaming`). bar: a tqdm bar advanced per chunk.
    epoch_shape: a dict, the epoch engine's compiled shape at least this large and updated to the
    one used (parts of one mission share it); empty or None: this timeline's own."""
    fs = fs0
    n_blocks = tl.shape[0]
    # chunk length: a power of two up to chunk_blocks, so missions of any length reuse a
    # handful of compiled shapes (the last chunk is padded with no-op blocks)
    C = min(chunk_blocks, 1 << max(n_blocks - 1, 0).bit_length())
    # kept per chunk on the host: the block-end (x, P) and, per stream, the diagnostics of the
    # slots where an update was attempted only (a slot array per stream would cost ~0.2 GB per
    # hour of 200 Hz IMU for the few slots in 40 that hold a fix)
    xs, Ps = [], []
    diags: list[list[dict]] = []
    run_epochs = _epoch_runner(cfg, core, params, tl, C, epoch_shape or None) if uses_epoch_engine(cfg, core) else None
    if epoch_shape is not None and run_epochs is not None and not epoch_shape:
        epoch_shape.update(run_epochs.shape)

    def collect(out, slot, s: int, m: int) -> None:  # host copies of one chunk's results
        diags.append([_attempted_updates(d, tl.slot_stamp_ns[s : s + m], m, slot) for d in out.diag])
        # host arrays first, then the slice: a device slice of the last chunk's length m would
        # compile per mission length
        xs.append(jax.tree_util.tree_map(lambda a: np.asarray(a)[:m], out.states.x))
        Ps.append(np.asarray(out.states.P)[:m])
        if bar is not None:
            bar.update(m)

    # one chunk in flight: chunk k + 1 is dispatched (JAX runs it asynchronously, from the
    # device-side final state of chunk k) before chunk k's results are copied to the host, so
    # the host work (the next layout, the copies) overlaps the filter instead of following it
    in_flight = None
    for s in range(0, n_blocks, C):
        chunk = tl.arrays(s, s + C)  # dense for this chunk only
        m = chunk["dt"].shape[0]
        if run_epochs is not None:
            out, slot = run_epochs(fs, chunk)
        else:
            out, slot = _run_chunk(core, params, fs, _pad_blocks(chunk, C)), None
        fs = _tree_row(out.states, m - 1)
        if in_flight is not None:
            collect(*in_flight)
        in_flight = (out, slot, s, m)
        del out
    collect(*in_flight)
    del in_flight
    cat = lambda *xs: np.concatenate(xs)  # noqa: E731
    x_blocks = jax.tree_util.tree_map(cat, *xs)
    P_blocks = np.concatenate(Ps)
    streams = [{k: np.concatenate([c[j][k] for c in diags]) for k in diags[0][j]} for j in range(len(diags[0]))]
    return x_blocks, P_blocks, streams, fs


def _attempted_updates(d, slot_stamp_ns: np.ndarray, m: int, slot: np.ndarray | None = None) -> dict:
    """The diagnostics ``d`` of the slots where the update was attempted, with their stamps:
    ``{stamp_ns, innovation, S, nis, accepted, loglik}`` (host arrays, slot order).
    ``slot`` None: ``d`` has leading axes ``(B, K)`` (``nav.run``), the first ``m`` blocks
    real; else ``d`` is per epoch (``run_epochs(slot_diag=False)``) and ``slot`` (E,) the flat
    slot ``b * K + k`` of each epoch's update (``layout.diag_slot``; epochs are in time order)."""
    if slot is None:
        mask = np.asarray(d.attempted[:m])
        stamps = slot_stamp_ns[mask]
        take = lambda a: np.asarray(a[:m])[mask]  # noqa: E731
    else:
        mask = np.asarray(d.attempted)
        stamps = slot_stamp_ns.reshape(-1)[slot[mask]]
        take = lambda a: np.asarray(a)[mask]  # noqa: E731
    out = {"stamp_ns": stamps}
    for k in ("innovation", "S", "nis", "accepted", "loglik"):
        out[k] = take(getattr(d, k))
    return out


def _solution(log, cfg, prep, params, fs0, x_blocks, P_blocks, streams, ftype, seconds) -> NavSolution:
    """The NavSolution of a run from the initial state ``fs0``, the block-end states
    ``x_blocks`` / covariances ``P_blocks`` (leading axis B) and, per stream, the attempted
    updates (:func:`_attempted_updates`)."""
    al = prep.alignment
    tl = prep.timeline
    x = jax.tree_util.tree_map(lambda a, b: np.concatenate([np.asarray(a)[None], b]), fs0.x, x_blocks)
    allst = FilterState(x=x, P=np.concatenate([np.asarray(fs0.P)[None], P_blocks]))
    stamps = np.concatenate([[tl.t0_ns], tl.block_stamp_ns]).astype(np.int64)
    R = allst.x.R
    q = rowwise(_to_quat, R)
    lla = rowwise(_ned_to_lla, allst.x.p, shared=(device_array(prep.origin_lla),))
    # diagnostics per stream
    names = list(prep.roles)
    dofs = [3] * len(names)
    topics = list(prep.topics)
    if params.mode == "position_heading":
        names = [names[0], "gnss_heading"]
        topics = [topics[0], f"{topics[0]} + {topics[1]}"]
        dofs = [3, 1]
    if prep.yaw_stream:
        names, topics, dofs = names + ["imu_yaw"], topics + [f"{log.imu.topic} (orientation)"], dofs + [1]
    sensors = {}
    for j, name in enumerate(names):
        d = streams[j]
        sensors[name] = SensorDiagnostics(
            stamp_ns=d["stamp_ns"],
            innovation=d["innovation"],
            S=d["S"],
            nis=d["nis"],
            accepted=d["accepted"],
            loglik=d["loglik"],
            dof=dofs[j],
            topic=topics[j],
        )
    counts = {k: dict(v) for k, v in log.counts.items()}
    imu_c = counts.setdefault(log.imu.topic, {})
    imu_c["used"] = tl.imu_used
    imu_c["before_alignment"] = int(al.start_index)
    for a, role in enumerate(prep.roles):
        topic = prep.topics[a]
        c = counts.setdefault(topic, {})
        c["outside_imu_span"] = int(tl.gnss_outside[a])
        diag = sensors.get(role)
        if diag is not None:
            c["used"] = int(diag.accepted.sum())
            c["rejected_gate"] = int((~diag.accepted).sum())
    ll = float(sum(s.loglik[s.accepted].sum() for s in sensors.values()))
    return NavSolution(
        stamp_ns=stamps,
        origin_lla=prep.origin_lla,
        lla=lla,
        p_ned=allst.x.p,
        v_ned=allst.x.v,
        q_ned_frd=q,
        accel_bias=allst.x.ba,
        gyro_bias=allst.x.bg,
        P=allst.P,
        sensors=sensors,
        loglik=ll,
        counts=counts,
        estimator=ftype,
        extra={"alignment": al.method, "seconds": seconds, "imu_rate_hz": prep.imu_rate_hz},
    )
