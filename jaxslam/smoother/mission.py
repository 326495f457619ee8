"""Mission smoothing: the INS/GNSS factor graph of a whole mission (thesis ch. 6, 9.3).

Keyframes at every GNSS epoch the filter used (plus its initial epoch) and, in GNSS gaps longer
than ``smoother.max_keyframe_gap_s`` (and a tail after the last fix), about one fix interval
apart (`fill_keyframe_gaps`). Variables per
keyframe: pose ``T_ned_body`` (POSE3, 4x4; GTSAM's right retraction ``T Exp([phi; rho])``),
velocity NED (3) and IMU bias ``[b_a, b_g]`` (6). Factors:

* an IMU factor (GTSAM ``ImuFactor``, tangent preintegration equal to GTSAM 4.3, see
  ``jaxslam.smoother.preintegration``) between consecutive keyframes, over exactly the IMU
  events of the filter's timeline (fixes between IMU samples split the sample, as in the filter);
* a bias between factor (random walk ``sigma_rw^2 dt``; Gauss-Markov biases use their exact
  discrete variance and the decay as the measured change);
* a GNSS factor per fix, ``p + R l_a - (v + R (w x l_a)) dt_off - y`` (eq. 6, the filter's model);
* a prior on the first keyframe from the filter's initial state and covariance
  (`MARGINAL_PRIOR` with zero offset).

Solved by the sparse Levenberg-Marquardt of ``jaxslam.smoother.solver``, initialised from the
filter. The covariance of each keyframe is its joint marginal (``Marginals``) mapped from GTSAM's
tangent ``[phi_body, rho_body, v, b_a, b_g]`` to the repository's error state
``[dp, dv, dtheta_ned, d b_a, d b_g]`` (``dtheta = R phi``, ``dp = R rho`` to first order).
The products are at the keyframe stamps (GNSS rate, gaps filled).

Keyframe spacing is the GNSS epoch spacing (5 Hz for the default receivers): it is a
configuration choice of the data, not of the smoother; a one-hour mission at 5 Hz has 18 001
keyframes (270 015 unknowns), which `smooth_mission` handles in one batch (see
``benchmarks/bench_mission_smoother.py``).

Two modes:

* `smooth_mission`: the whole mission in one graph (memory ``O(mission)``).
* `smooth_mission_fixed_lag`: bounded memory (`FixedLag`). Windows of ``W`` keyframes are solved
  one after another; after each window the first ``S`` keyframes (``S = step``) are reported and
  *marginalised*: the factors touching them (the window's prior, their IMU / bias factors and
  GNSS fixes) are linearised at the window's optimum and their keyframes eliminated from that
  information matrix by the chain Schur complement (forward block elimination)::

      S_0 = D_0, y_0 = g_0;   S_k = D_k - B_{k-1}^T S_{k-1}^-1 B_{k-1},
                              y_k = g_k - B_{k-1}^T S_{k-1}^-1 y_{k-1}        (k = 1..S)

  which leaves the Gaussian ``1/2 d^T S_S d + y_S^T d`` on keyframe ``S`` (``d`` its tangent
  at the window's estimate ``x_bar``), the next window's prior: the `MARGINAL_PRIOR` residual
  ``R (local(x_bar, x) - d_0)`` with ``R^T R = S_S``, ``d_0 = -S_S^-1 y_S`` (GTSAM's
  ``LinearContainerFactor`` / a fixed-lag smoother's marginal factor, linearisation point frozen).
  Every window has the same shapes (``W - 1`` IMU intervals of the mission's longest, the GNSS
  factors padded with zero-weight ones, the last window aligned to the mission end), so one
  compilation and one symbolic factorisation serve the whole mission, and the smoother's
  working set is that of one window, independent of the mission length (`window_stats`).
  A keyframe reported from a window has at least ``W - S`` keyframes of future data in it; the
  result approaches the batch optimum as ``W - S`` grows (tested against `smooth_mission`).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam import exported, geodesy, runtime
from jaxslam.config import Config
from jaxslam.filters.eskf import FilterState
from jaxslam.lie import se3, slerp, so3
from jaxslam.models.discretize import discrete_gauss_markov_var
from jaxslam.pipeline import Prepared  # noqa: F401  (type of `prep`)
from jaxslam.shapes import bucket, device_array, pad_rows, rowwise
from jaxslam.smoother import imu_factors, noise
from jaxslam.smoother.graph import POSE3, FactorData, FactorKind, Factors, Graph, Values
from jaxslam.smoother.preintegration import PreintegrationParams, TangentPreintegration, integrate_intervals
from jaxslam.smoother.solver import LevenbergMarquardt, solve
from jaxslam.solution import EPOCH_FIELDS, NavSolution

__all__ = [
    "SmootherResult",
    "FixedLag",
    "MissionProblem",
    "smooth_mission",
    "smooth_mission_fixed_lag",
    "smooth_parts_fixed_lag",
    "smooth_log_configured",
    "mission_problem",
    "chain_marginals",
    "window_stats",
    "GNSS_FACTOR",
    "NAV_PRIOR",
    "MARGINAL_PRIOR",
]

VEL = imu_factors.IMU_FACTOR.var_types[1]  # vector(3), shared with the IMU factor
BIAS = imu_factors.IMU_FACTOR.var_types[4]  # vector(6)


def _gnss_residual(xs, prm):
    T, v = xs
    R, p = T[:3, :3], T[:3, 3]
    lever, y, omega, dt_off = prm["lever"], prm["y"], prm["omega"], prm["dt_off"]
    vel = v + R @ jnp.cross(omega, lever)
    return p + R @ lever - vel * dt_off - y


GNSS_FACTOR = FactorKind("gnss_lever_arm", (POSE3, VEL), 3, _gnss_residual)
"""GNSS antenna position through its lever arm (thesis eq. 6, with the latency term)."""


def _nav_local(prm, T, v, b):
    return jnp.concatenate([se3.log(se3.inverse(prm["T"]) @ T), v - prm["v"], b - prm["b"]])


def _prior_residual(xs, prm):
    return _nav_local(prm, *xs)


NAV_PRIOR = FactorKind("nav_prior", (POSE3, VEL, BIAS), 15, _prior_residual)
"""Joint prior on pose, velocity and bias (15, GTSAM tangent order)."""


def _marginal_residual(xs, prm):
    return _nav_local(prm, *xs) - prm["d0"]


MARGINAL_PRIOR = FactorKind("marginal_prior", (POSE3, VEL, BIAS), 15, _marginal_residual)
"""Gaussian on one keyframe in the tangent at ``(T, v, b)``: ``local(x_bar, x) - d0`` (15),
with its square-root information as the noise; ``d0 = 0`` is `NAV_PRIOR`."""


@exported.persistent("mission_preintegration", compiler_options=runtime.LEGACY_FUSION_EMITTERS)  # see jaxslam.runtime
def _integrate(pparams, bias_hat, acc, gyro, dt, mask):
    return integrate_intervals(TangentPreintegration.integrate, pparams, bias_hat, acc, gyro, dt, mask)


_gm_var = exported.jit(jax.vmap(discrete_gauss_markov_var, in_axes=(None, None, 0)), "bias_gm_var")


@exported.persistent("imu_factor_noise")
def _imu_noise(pims) -> noise.Gaussian:
    return jax.vmap(imu_factors.imu_factor_noise)(pims)


@dataclasses.dataclass(frozen=True)
class SmootherResult:
    """solution: keyframe states and covariances; cost / initial_cost / iterations / result of
    the batch solve (fixed-lag: sums over the windows, ``result`` the worst); graph / values: the
    mission graph and its optimum (fixed-lag: the last window's; batch: padded to
    `keyframe_bucket` keyframes, the first ``n_keyframes`` being the mission's, see
    `_window_graph`); windows: fixed-lag statistics (`window_stats` of the windows, their
    count), ``None`` for the batch."""

    solution: NavSolution
    cost: float
    initial_cost: float
    iterations: int
    result: str
    seconds: float
    n_keyframes: int
    graph: Graph
    values: Values
    windows: Optional[dict] = None
    timings: Optional[dict] = None


@dataclasses.dataclass(frozen=True)
class FixedLag:
    """Fixed-lag (bounded-memory) options: ``window`` keyframes per solve, the first ``step`` of
    them reported and marginalised after each (``1 <= step < window``); every reported keyframe
    has at least ``window - step`` keyframes of future data in its window."""

    window: int = 200
    step: int = 100
    solver: LevenbergMarquardt = LevenbergMarquardt(max_iterations=30)

    def __post_init__(self):
        if not (1 <= self.step < self.window):
            raise ValueError(f"FixedLag needs 1 <= step < window, got step={self.step}, window={self.window}")


@dataclasses.dataclass(frozen=True)
class MissionProblem:
    """Host-side inputs of the mission graph (numpy), built once by `mission_problem`.

    key_stamp (n_key,) ns; per interval k (between keyframes k and k+1): ``starts``/``lengths``
    into the event arrays ``acc``, ``gyro`` (E, 3), ``dt`` (E,), padded length ``N``; ``bias_sd``
    (K, 6) bias-between sigmas; initial values ``R, p, v, bias`` per keyframe (the filter's);
    GNSS factors ``gnss_key`` (G,) keyframe and their params / sqrt information (sorted by
    keyframe); the first keyframe's prior ``prior`` (mean ``T, v, b`` and ``sqrt_info`` (15, 15));
    ``n_antennas``."""

    key_stamp: np.ndarray
    starts: np.ndarray
    lengths: np.ndarray
    N: int
    acc: np.ndarray
    gyro: np.ndarray
    dt: np.ndarray
    pparams: PreintegrationParams
    bias_sd: np.ndarray
    R: np.ndarray
    p: np.ndarray
    v: np.ndarray
    bias: np.ndarray
    gnss_key: np.ndarray
    gnss_prm: dict
    gnss_L: np.ndarray
    prior: dict
    n_antennas: int
    origin_lla: np.ndarray

    @property
    def n_key(self) -> int:
        return int(self.key_stamp.size)


def _to_gtsam_tangent(R: np.ndarray) -> np.ndarray:
    """(15, 15) map from ``[dp, dv, dtheta_ned, dba, dbg]`` to ``[phi_b, rho_b, v, ba, bg]``."""
    J = np.zeros((15, 15))
    J[0:3, 6:9] = R.T
    J[3:6, 0:3] = R.T
    J[6:9, 3:6] = np.eye(3)
    J[9:15, 9:15] = np.eye(6)
    return J


def _from_gtsam_tangent_cov(R: np.ndarray, C: np.ndarray) -> np.ndarray:
    """``J^-1 C J^-T`` for every keyframe, ``J = _to_gtsam_tangent(R)``: R (n, 3, 3), C (n, 15, 15).

    ``J^-1`` maps ``[phi, rho, v, b]`` to ``[R rho, v, R phi, b]``, i.e. a block permutation
    with rotations, applied here without forming or inverting ``J``."""
    n = R.shape[0]
    Jinv = np.zeros((n, 15, 15))
    Jinv[:, 0:3, 3:6] = R
    Jinv[:, 3:6, 6:9] = np.eye(3)
    Jinv[:, 6:9, 0:3] = R
    Jinv[:, 9:15, 9:15] = np.eye(6)
    return np.einsum("nij,njk,nlk->nil", Jinv, C, Jinv, optimize=True)


def keyframe_bucket(n: int) -> int:
    """The keyframe count ``>= n`` a batch mission graph is padded to (`jaxslam.shapes.bucket`:
    4 sizes per octave, at most 25 % padding). Missions of different lengths then share the
    compilations of the graph's linearisation, retraction, solver steps and products
    (`smooth_mission`) instead of paying ~10 s each (issue 5: a survey season's missions differ
    in length)."""
    return bucket(n)


@exported.persistent("keyframe_slerp")
def _slerp_rotations(q0, q1, w):
    return jax.vmap(lambda a, b, t: so3.from_quat(slerp(a, b, t)))(q0, q1, w)


def _interp_states(sol: NavSolution, stamps: np.ndarray):
    """Filter states at ``stamps`` (linear in p, v, biases; slerp in attitude; the slerp on
    :func:`keyframe_bucket` rows, one compilation for missions of similar length)."""
    t = sol.stamp_ns
    j = np.clip(np.searchsorted(t, stamps, side="right") - 1, 0, t.size - 2)
    w = ((stamps - t[j]) / (t[j + 1] - t[j])).astype(float)
    lin = lambda a: a[j] + w[:, None] * (a[j + 1] - a[j])  # noqa: E731
    q = np.asarray(sol.q_ned_frd)
    R = rowwise(_slerp_rotations, q[j], q[j + 1], w)
    return R, lin(sol.p_ned), lin(sol.v_ned), lin(sol.accel_bias), lin(sol.gyro_bias)


def fill_keyframe_gaps(stamps: np.ndarray, key_ev: np.ndarray, t0_ns: int, max_gap_s: float) -> np.ndarray:
    """Keyframe events: ``key_ev`` (events with a fix, increasing) plus events inserted in every
    interval (from ``t0_ns`` through the last event ``stamps[-1]``) longer than ``max_gap_s`` and
    than 1.5 median intervals: a GNSS gap, or the tail after the last fix, is cut into equal
    pieces about as long as the median fix interval (``max_gap_s`` if every interval is long;
    the padded preintegration length stays that of the fixes), each at the first event at or
    after its time. The IMU keeps the smoother going through a gap; without keyframes there it
    would neither report the gap nor let other factors (side-scan landmarks) act on it."""
    stamps = np.asarray(stamps, np.int64)
    key_ev = np.asarray(key_ev, np.int64)
    gap = max_gap_s * 1e9
    ends = np.concatenate([key_ev, [stamps.size - 1]])
    t_prev = np.concatenate([[t0_ns], stamps[ends[:-1]]])
    span = stamps[ends] - t_prev
    typical = float(np.median(span))  # the fix interval (most intervals)
    long = span > max(gap, 1.5 * typical)  # stamp jitter around max_gap_s is not a gap
    if not np.any(long):
        return key_ev
    piece = float(np.median(span[~long])) if np.any(~long) else gap
    piece = max(piece, 1e6)  # >= 1 ms
    out = [key_ev]
    for k in np.nonzero(long)[0]:  # the long intervals only (dropouts: few)
        n = int(np.ceil(span[k] / piece))
        want = t_prev[k] + span[k] * np.arange(1, n) / n
        lo = ends[k - 1] + 1 if k else 0
        j = lo + np.searchsorted(stamps[lo : ends[k]], want)
        out.append(j[(j >= lo) & (j < ends[k])])
    if long[-1]:  # the tail: a keyframe on the last event too
        out.append(ends[-1:])
    return np.unique(np.concatenate(out))


@dataclasses.dataclass(frozen=True)
class Events:
    """The timeline's real events in time order (the padding slots left out): stamps (E,) ns,
    dt (E,) s, gyro / acc (E, 3) the covering IMU sample, GNSS ``has`` (E, A) and antenna
    positions ``y`` (E, A, 3) NED; ``t0_ns``: the stamp of the state before the first event."""

    stamp_ns: np.ndarray
    dt: np.ndarray
    gyro: np.ndarray
    acc: np.ndarray
    has: np.ndarray
    y: np.ndarray
    t0_ns: int
    # the event at t0_ns when it is one (a buffer that starts at a keyframe, `after`): its GNSS
    # fixes belong to the first keyframe; has0 (A,), y0 (A, 3), gyro0 (3,)
    has0: Optional[np.ndarray] = None
    y0: Optional[np.ndarray] = None
    gyro0: Optional[np.ndarray] = None

    @classmethod
    def of(cls, prep: Prepared) -> "Events":
        tl = prep.timeline
        flat = lambda a: a.reshape((-1,) + a.shape[2:])  # noqa: E731
        st, dt, gyro, acc = flat(tl.slot_stamp_ns), flat(tl.dt), flat(tl.gyro), flat(tl.accel)
        has, y = flat(tl.has), flat(tl.y)
        real = st >= 0
        A = len(prep.roles)  # GNSS only (not AHRS yaw)
        return cls(st[real], dt[real], gyro[real], acc[real], has[real][:, :A], y[real][:, :A], int(tl.t0_ns))

    def after(self, i: int) -> "Events":
        """The events after event ``i`` (the state at event i starts them)."""
        return Events(self.stamp_ns[i + 1 :], self.dt[i + 1 :], self.gyro[i + 1 :], self.acc[i + 1 :],
                      self.has[i + 1 :], self.y[i + 1 :], int(self.stamp_ns[i]),
                      self.has[i].copy(), self.y[i].copy(), self.gyro[i].copy())

    def upto(self, i: int) -> "Events":
        """Events ``0..i``."""
        return dataclasses.replace(
            self, stamp_ns=self.stamp_ns[: i + 1], dt=self.dt[: i + 1], gyro=self.gyro[: i + 1],
            acc=self.acc[: i + 1], has=self.has[: i + 1], y=self.y[: i + 1])

    def append(self, other: "Events") -> "Events":
        cat = np.concatenate
        return dataclasses.replace(
            self, stamp_ns=cat([self.stamp_ns, other.stamp_ns]), dt=cat([self.dt, other.dt]),
            gyro=cat([self.gyro, other.gyro]), acc=cat([self.acc, other.acc]), has=cat([self.has, other.has]),
            y=cat([self.y, other.y]))


def filter_prior(fs0: FilterState) -> dict:
    """The first keyframe's prior: the filter's initial state and covariance."""
    Rf0 = np.asarray(fs0.x.R)
    J = _to_gtsam_tangent(Rf0)
    P0 = J @ np.asarray(fs0.P) @ J.T
    return {
        "T": np.asarray(_from_rt_one(device_array(Rf0), device_array(fs0.x.p))),
        "v": np.asarray(fs0.x.v),
        "b": np.concatenate([np.asarray(fs0.x.ba), np.asarray(fs0.x.bg)]),
        "d0": np.zeros(15),
        "sqrt_info": np.asarray(_sqrt_info_of_covariance(device_array(P0))),
    }


def mission_problem(cfg: Config, prep: Prepared, filt: NavSolution, fs0: FilterState) -> MissionProblem:
    """Keyframes, interval sample ranges, factor inputs and initial values of a mission."""
    ev = Events.of(prep)
    key_ev = fill_keyframe_gaps(ev.stamp_ns, np.nonzero(ev.has.any(axis=1))[0], ev.t0_ns, cfg.smoother.max_keyframe_gap_s)
    return events_problem(cfg, np.asarray(prep.origin_lla), ev, key_ev, filt, filter_prior(fs0))


def events_problem(cfg: Config, origin_lla: np.ndarray, ev: Events, key_ev: np.ndarray, filt: NavSolution,
                   prior: dict) -> MissionProblem:
    """The :class:`MissionProblem` of the events ``ev`` with keyframes at ``ev.t0_ns`` and at the
    events ``key_ev``, initial values from ``filt`` and ``prior`` on the first keyframe."""
    st, dt, gyro, acc, has, y = ev.stamp_ns, ev.dt, ev.gyro, ev.acc, ev.has, ev.y
    key_stamp = np.concatenate([[ev.t0_ns], st[key_ev]]).astype(np.int64)
    # events of interval k: (key_ev[k-1], key_ev[k]]  (interval 0 starts at the initial state)
    bounds = np.concatenate([[-1], key_ev])
    lengths = np.diff(bounds)
    N = int(np.ceil(lengths.max() / 16) * 16)  # shared padded length (a multiple of 16)

    imu = cfg.imu
    g = float(geodesy.normal_gravity_jit(origin_lla[0], origin_lla[2]))
    pparams = PreintegrationParams.make_shared_d(
        g,
        accelerometer_covariance=np.eye(3) * imu.accelerometer_noise_density**2,
        gyroscope_covariance=np.eye(3) * imu.gyroscope_noise_density**2,
        integration_covariance=np.eye(3) * 1e-10,
        omega_coriolis=np.asarray(geodesy.earth_rate_ned(origin_lla[0])) if cfg.filter.earth_rotation else None,
    )
    R0, p0, v0, ba0, bg0 = _interp_states(filt, key_stamp)
    bias0 = np.concatenate([ba0, bg0], axis=1)
    # bias random walk / Gauss-Markov between consecutive keyframes
    T_int = np.diff(key_stamp) * 1e-9
    inv_ta = 0.0 if np.isinf(imu.accelerometer_bias_tau_s) else 1.0 / imu.accelerometer_bias_tau_s
    inv_tg = 0.0 if np.isinf(imu.gyroscope_bias_tau_s) else 1.0 / imu.gyroscope_bias_tau_s
    # one row per keyframe (the last a dummy): the bucket of the keyframe count, as the graph's
    T_key = np.append(T_int, 0.0)
    va = rowwise(lambda t: _gm_var(imu.accelerometer_random_walk, inv_ta, t), T_key)[:-1]
    vg = rowwise(lambda t: _gm_var(imu.gyroscope_random_walk, inv_tg, t), T_key)[:-1]
    bias_sd = np.concatenate([np.repeat(np.sqrt(va)[:, None], 3, 1), np.repeat(np.sqrt(vg)[:, None], 3, 1)], 1)
    # GNSS factors at the keyframes
    ants = [cfg.gnss.primary, cfg.gnss.secondary][: has.shape[1]]
    g_key, g_prm, g_L = [], {"lever": [], "y": [], "omega": [], "dt_off": []}, []
    for a, ant in enumerate(ants):
        sel = np.nonzero(has[key_ev, a])[0]
        keys, ys, ws = sel + 1, y[key_ev[sel], a], gyro[key_ev[sel]]
        if ev.has0 is not None and ev.has0[a]:  # the first keyframe's own fix
            keys = np.concatenate([[0], keys])
            ys, ws = np.concatenate([ev.y0[a][None], ys]), np.concatenate([ev.gyro0[None], ws])
        if keys.size == 0:
            continue
        g_key.append(keys)
        g_prm["lever"].append(np.broadcast_to(np.asarray(ant.lever_arm_frd, float), (keys.size, 3)))
        g_prm["y"].append(ys)
        g_prm["omega"].append(ws - bg0[keys])
        g_prm["dt_off"].append(np.full(keys.size, cfg.gnss.time_offset_s))
        sig = np.array([ant.sigma_horizontal, ant.sigma_horizontal, ant.sigma_vertical])
        g_L.append(np.broadcast_to(np.diag(1.0 / sig), (keys.size, 3, 3)))
    if not g_key:  # no GNSS factor (a stretch without fixes): empty arrays
        g_key, g_L = [np.zeros(0, np.int64)], [np.zeros((0, 3, 3))]
        g_prm = {"lever": [np.zeros((0, 3))], "y": [np.zeros((0, 3))], "omega": [np.zeros((0, 3))],
                 "dt_off": [np.zeros(0)]}
    g_key = np.concatenate(g_key)
    order = np.argsort(g_key, kind="stable")
    return MissionProblem(
        key_stamp=key_stamp,
        starts=bounds[:-1] + 1,
        lengths=lengths,
        N=N,
        acc=acc,
        gyro=gyro,
        dt=dt,
        pparams=pparams,
        bias_sd=bias_sd,
        R=R0,
        p=p0,
        v=v0,
        bias=bias0,
        gnss_key=g_key[order],
        gnss_prm={k: np.concatenate(v)[order] for k, v in g_prm.items()},
        gnss_L=np.concatenate(g_L)[order],
        prior=prior,
        n_antennas=len(ants),
        origin_lla=np.asarray(origin_lla),
    )


def _window_graph(
    prob: MissionProblem,
    k0: int,
    k1: int,
    prior: dict,
    init: Optional[dict] = None,
    pad: bool = False,
    bucketed: bool = False,
) -> tuple[Graph, Values]:
    """Graph of keyframes ``k0 .. k1-1`` (local indices ``0 .. W-1``) with ``prior`` on the first.

    ``init``: initial values ``{"T", "v", "b"}`` of the leading keyframes (e.g. the previous
    window's estimates), the filter's for the rest.  ``pad``: GNSS factors padded to
    ``n_antennas * W`` with zero-weight factors on keyframe 0 and the preintegration to exactly
    ``W - 1`` intervals, so all windows of one size share their compilation; otherwise (batch)
    the interval count is padded to a power of two for preintegration only.

    ``bucketed`` (the batch graph): the graph has ``Wb = keyframe_bucket(W)`` keyframes, the
    ``Wb - W`` after the mission's last decoupled from it: copies of the last keyframe, joined
    to it by zero-weight IMU and bias factors (zero-length intervals), each with a unit prior at
    its initial value, and the GNSS factors padded as with ``pad``. Their residuals and
    steps are zero and their Hessian blocks do not touch the mission's, so the mission's optimum,
    cost, iterations and marginals are those of the unpadded graph (to rounding), while missions
    whose keyframe counts share a bucket share every compilation of the solve."""
    W = k1 - k0
    Wb = keyframe_bucket(W) if bucketed else W
    pad = pad or bucketed
    K = W - 1
    Kb = Wb - 1
    Kp = Kb if pad else 1 << max(K - 1, 0).bit_length()
    ints = np.arange(k0, k1 - 1)
    lengths = np.concatenate([prob.lengths[ints], np.zeros(Kp - K, np.int64)])
    starts = np.concatenate([prob.starts[ints], np.zeros(Kp - K, np.int64)])
    idx = starts[:, None] + np.arange(prob.N)[None, :]
    mask = np.arange(prob.N)[None, :] < lengths[:, None]
    idx = np.where(mask, idx, 0)
    bias_hat = np.concatenate([prob.bias[k0 : k1 - 1], np.zeros((Kp - K, 6))])
    if init is not None:  # integrate with the best bias estimate available
        m = min(init["b"].shape[0], K)
        bias_hat[:m] = init["b"][:m]
    pims = _integrate(
        prob.pparams,
        device_array(bias_hat),
        device_array(prob.acc[idx]),
        device_array(prob.gyro[idx]),
        device_array(np.where(mask, prob.dt[idx], 0.0)),
        device_array(mask),
    )
    if Kp != Kb:
        pims = jax.tree_util.tree_map(lambda a: a[:Kb], pims)
    # the graph vmaps over every leaf of a factor's params: give the shared
    # PreintegrationParams a leading axis too
    pims = type(pims)(
        jax.tree_util.tree_map(lambda a: device_array(np.broadcast_to(np.asarray(a), (Kb,) + np.shape(a))), prob.pparams),
        pims.preint,
        pims.covariance,
    )
    kk = np.arange(Kb)
    imu_noise = _imu_noise(pims)
    inv_sd = 1.0 / prob.bias_sd[ints]
    if Kb != K:  # zero-length padding intervals: zero weight (their covariance is zero)
        live = np.arange(Kb) < K
        imu_noise = noise.Gaussian(device_array(np.where(live[:, None, None], np.asarray(imu_noise.sqrt_info), 0.0)))
        inv_sd = pad_rows(inv_sd, Kb, 0.0)
    imu_f = Factors(
        imu_factors.IMU_FACTOR, np.stack([kk, kk, kk + 1, kk + 1, kk], 1), FactorData(pims, imu_noise)
    )
    bias_f = Factors.create(
        imu_factors.BIAS_BETWEEN_FACTOR,
        np.stack([kk, kk + 1], 1),
        device_array(np.zeros((Kb, 6))),
        noise.Gaussian(device_array(np.einsum("ki,ij->kij", inv_sd, np.eye(6)))),
    )
    lo, hi = np.searchsorted(prob.gnss_key, [k0, k1])
    gk = prob.gnss_key[lo:hi] - k0
    gp = {k: v[lo:hi] for k, v in prob.gnss_prm.items()}
    gL = prob.gnss_L[lo:hi]
    if pad:
        n_pad = prob.n_antennas * Wb - gk.size
        gk = np.concatenate([gk, np.zeros(n_pad, np.int64)])
        gp = {k: np.concatenate([v, np.zeros((n_pad,) + v.shape[1:])]) for k, v in gp.items()}
        gL = np.concatenate([gL, np.zeros((n_pad, 3, 3))])  # zero weight: no cost, no information
    gnss_f = Factors.create(
        GNSS_FACTOR, np.stack([gk, gk], 1), {k: device_array(v) for k, v in gp.items()}, noise.Gaussian(device_array(gL))
    )
    prior_f = Factors.create(
        MARGINAL_PRIOR,
        np.array([[0, 0, 0]]),
        {k: device_array(np.asarray(prior[k])[None]) for k in ("T", "v", "b", "d0")},
        noise.Gaussian(device_array(np.asarray(prior["sqrt_info"])[None])),
    )
    factors = [prior_f, imu_f, bias_f, gnss_f]
    # padding keyframes start as copies of the last one: every padding residual is exactly zero
    T = np.array(_from_rt(device_array(pad_rows(prob.R[k0:k1], Wb, prob.R[k1 - 1])),
                          device_array(pad_rows(prob.p[k0:k1], Wb, prob.p[k1 - 1]))))
    v = pad_rows(prob.v[k0:k1], Wb, prob.v[k1 - 1])
    b = pad_rows(prob.bias[k0:k1], Wb, prob.bias[k1 - 1])
    if init is not None:
        m = init["T"].shape[0]
        T[:m], v[:m], b[:m] = init["T"], init["v"], init["b"]
    if bucketed:  # unit priors on the padding keyframes at their initial values (zero weight on the others)
        kb = np.arange(Wb)
        factors.append(Factors.create(
            MARGINAL_PRIOR,
            np.stack([kb, kb, kb], 1),
            {"T": device_array(T), "v": device_array(v), "b": device_array(b), "d0": device_array(np.zeros((Wb, 15)))},
            noise.Gaussian(device_array(np.einsum("k,ij->kij", (kb >= W).astype(float), np.eye(15)))),
        ))
    graph = Graph(factors, {POSE3: Wb, VEL: Wb, BIAS: Wb})
    return graph, Values.create({POSE3: T, VEL: v, BIAS: b})


@jax.jit
def _from_rt(R, p):
    return jax.vmap(se3.from_rt)(R, p)


# host-side calls, jitted: run eagerly, each of their operations would be compiled separately
# in every process
_from_rt_one = jax.jit(se3.from_rt)


@jax.jit
def _sqrt_info_of_covariance(P):
    return noise.Gaussian.covariance(P).sqrt_info


@exported.persistent("keyframe_solution_arrays")
def _solution_arrays(T, origin):
    R = T[:, :3, :3]
    q = jax.vmap(so3.to_quat)(R)
    lla = jax.vmap(geodesy.ned_to_lla, in_axes=(0, None))(T[:, :3, 3], origin)
    return q, lla


def keyframe_fields(T, v, b, covs, origin_lla) -> dict:
    """The per-epoch `NavSolution` fields but ``stamp_ns`` of keyframe states: poses ``T``
    (n, 4, 4), velocities ``v`` (n, 3), biases ``b`` (n, 6) and joint marginals ``covs``
    (n, 15, 15) in GTSAM's tangent, mapped to the error state (symmetrised)."""
    T = np.asarray(T)
    P = _from_gtsam_tangent_cov(T[:, :3, :3], covs)
    q, lla = rowwise(_solution_arrays, T, shared=(device_array(origin_lla),))
    b = np.asarray(b)
    return {"lla": lla, "p_ned": T[:, :3, 3], "v_ned": np.asarray(v), "q_ned_frd": q, "accel_bias": b[:, :3],
            "gyro_bias": b[:, 3:], "P": 0.5 * (P + np.swapaxes(P, 1, 2))}


def _nav_solution(prob: MissionProblem, stamps, T, v, b, covs, filt: NavSolution, extra: dict) -> NavSolution:
    return NavSolution(
        stamp_ns=np.asarray(stamps),
        origin_lla=prob.origin_lla,
        **keyframe_fields(T, v, b, covs, prob.origin_lla),
        sensors={},
        loglik=float("nan"),
        counts=filt.counts,
        estimator="smoother",
        extra=extra,
    )


def window_stats(graph: Graph, values: Values) -> dict:
    """Sizes of one solve's working set: unknowns ``n``, Hessian nonzeros ``nnz`` (lower
    triangle), keyframes, and ``bytes`` of the factor data, values and Hessian arrays."""
    leaves = jax.tree_util.tree_leaves((graph.data, values))
    nbytes = sum(int(np.asarray(a).nbytes) for a in leaves if hasattr(a, "shape"))
    return {
        "n": int(graph.n),
        "nnz": int(graph.nnz),
        "keyframes": int(graph.counts[POSE3.name]),
        "bytes": nbytes + 8 * int(graph.nnz) + 16 * int(graph.n),
    }


def smooth_mission(
    cfg: Config,
    prep: Prepared,
    filt: NavSolution,
    fs0: FilterState,
    solver: LevenbergMarquardt = LevenbergMarquardt(max_iterations=30),
) -> SmootherResult:
    """Smooth a mission given its prepared timeline, the filter's solution and initial state."""
    t_start = time.perf_counter()
    timings = {}
    prob = mission_problem(cfg, prep, filt, fs0)
    timings["problem_s"] = time.perf_counter() - t_start
    t = time.perf_counter()
    n = prob.n_key
    graph, values = _window_graph(prob, 0, n, prob.prior, bucketed=True)
    jax.block_until_ready(values)
    timings["preintegrate_build_s"] = time.perf_counter() - t
    t = time.perf_counter()
    sol = solve(graph, values, solver)
    timings["solve_s"] = time.perf_counter() - t
    t = time.perf_counter()
    covs = chain_marginals(graph, sol.values)[:n]
    timings["marginals_s"] = time.perf_counter() - t
    t = time.perf_counter()
    out = _nav_solution(
        prob, prob.key_stamp, *(np.asarray(sol.values[vt])[:n] for vt in (POSE3, VEL, BIAS)), covs, filt,
        {"cost": sol.cost, "initial_cost": sol.initial_cost, "iterations": sol.iterations},
    )
    timings["products_s"] = time.perf_counter() - t
    return SmootherResult(
        solution=out,
        cost=float(sol.cost),
        initial_cost=float(sol.initial_cost),
        iterations=int(sol.iterations),
        result=sol.result,
        seconds=time.perf_counter() - t_start,
        n_keyframes=prob.n_key,
        graph=graph,
        values=sol.values,
        timings=timings,
    )


# ----------------------------------------------------------------------------- fixed lag


def _mask_data(graph: Graph, keep_below: int) -> tuple:
    """The graph's factor data with every factor not touching a keyframe ``< keep_below``
    given zero weight (its sqrt information times 0)."""
    out = []
    for f, d in zip(graph.factors, graph.data):
        m = (f.ids.min(axis=1) < keep_below).astype(float)
        out.append(FactorData(d.params, noise.Gaussian(d.noise.sqrt_info * jnp.asarray(m)[:, None, None]), d.robust))
    return tuple(out)


def _marginal_prior(graph: Graph, values: Values, S: int) -> dict:
    """Marginalise local keyframes ``0..S-1`` of a window solved at ``values`` into a Gaussian
    on keyframe ``S`` (module docstring): the `MARGINAL_PRIOR` parameters and sqrt information."""
    H_data, grad, _, _ = graph.linearize(values, _mask_data(graph, S))
    D, B, g = _chain_blocks(graph, H_data, grad, S + 1)
    Sk, yk = D[0], g[0]
    for k in range(1, S + 1):
        Gt = np.linalg.solve(Sk, B[k - 1]).T  # B^T S^-1 (S symmetric)
        Sk = D[k] - Gt @ B[k - 1]
        yk = g[k] - Gt @ yk
    Sk = 0.5 * (Sk + Sk.T)
    L = np.linalg.cholesky(Sk)
    T = np.asarray(values[POSE3])[S]
    return {
        "T": T,
        "v": np.asarray(values[VEL])[S],
        "b": np.asarray(values[BIAS])[S],
        "d0": -np.linalg.solve(Sk, yk),
        "sqrt_info": L.T,
    }


def smooth_mission_fixed_lag(
    cfg: Config,
    prep: Prepared,
    filt: NavSolution,
    fs0: FilterState,
    options: FixedLag = FixedLag(),
) -> SmootherResult:
    """Bounded-memory smoothing by overlapping windows with marginalisation (module docstring).

    Falls back to `smooth_mission` when the mission has at most ``options.window`` keyframes.
    ``result.windows`` holds ``count`` and the largest `window_stats` over the windows."""
    t_start = time.perf_counter()
    prob = mission_problem(cfg, prep, filt, fs0)
    W, S = options.window, options.step
    n_key = prob.n_key
    if n_key <= W:
        return smooth_mission(cfg, prep, filt, fs0, options.solver)
    T_out = np.zeros((n_key, 4, 4))
    v_out, b_out, C_out = np.zeros((n_key, 3)), np.zeros((n_key, 6)), np.zeros((n_key, 15, 15))
    prior, init = prob.prior, None
    s, count, cost, cost0, its, worst = 0, 0, 0.0, 0.0, 0, "converged"
    stats = {"n": 0, "nnz": 0, "keyframes": 0, "bytes": 0}
    while True:
        graph, values = _window_graph(prob, s, s + W, prior, init, pad=True)
        sol = solve(graph, values, options.solver)
        st = window_stats(graph, values)
        stats = {k: max(stats[k], st[k]) for k in stats}
        count += 1
        cost, cost0, its = cost + sol.cost, cost0 + sol.initial_cost, its + sol.iterations
        if sol.result != "converged":
            worst = sol.result
        covs = chain_marginals(graph, sol.values)
        T, v, b = (np.asarray(sol.values[k]) for k in (POSE3, VEL, BIAS))
        # report the first `step` keyframes (all of the last window); the last step is shortened
        # so that the last window ends exactly at the mission end
        step = W if s + W >= n_key else min(S, n_key - W - s)
        sl = slice(s, s + step)
        T_out[sl], v_out[sl], b_out[sl], C_out[sl] = T[:step], v[:step], b[:step], covs[:step]
        if s + W >= n_key:
            break
        prior = _marginal_prior(graph, sol.values, step)
        init = {"T": T[step:], "v": v[step:], "b": b[step:]}
        s += step
    windows = {"count": count, "window": W, "step": S, **{f"max_{k}": v for k, v in stats.items()}}
    out = _nav_solution(
        prob, prob.key_stamp, T_out, v_out, b_out, C_out, filt,
        {"cost": cost, "initial_cost": cost0, "iterations": its, "windows": windows},
    )
    return SmootherResult(
        solution=out,
        cost=cost,
        initial_cost=cost0,
        iterations=its,
        result=worst,
        seconds=time.perf_counter() - t_start,
        n_keyframes=n_key,
        graph=graph,
        values=sol.values,
        windows=windows,
    )


def _filter_from(filt: NavSolution, t0_ns: int) -> NavSolution:
    """The epochs of ``filt`` from the last one at or before ``t0_ns`` on (initial values)."""
    j = max(int(np.searchsorted(filt.stamp_ns, t0_ns, side="right")) - 1, 0)
    return _slice_solution(filt, slice(j, None))




def _slice_solution(sol: NavSolution, sl: slice) -> NavSolution:
    return dataclasses.replace(sol, **{f: getattr(sol, f)[sl] for f in EPOCH_FIELDS})


def _append_solution(a: NavSolution, b: NavSolution) -> NavSolution:
    return dataclasses.replace(a, **{f: np.concatenate([getattr(a, f), getattr(b, f)]) for f in EPOCH_FIELDS})


def smooth_parts_fixed_lag(
    cfg: Config,
    parts,
    fs0: FilterState,
    options: FixedLag = FixedLag(),
    summary: Optional[dict] = None,
):
    """`smooth_mission_fixed_lag` of a mission given in parts: ``parts`` yields ``(prep, filt)``
    per part of the filter (:mod:`jaxslam.streaming`: consecutive timelines, each starting at
    the previous one's end, and the filter's solution over each); ``fs0`` the filter's initial
    state (or a function returning it, called when the first part has come). Yields the smoothed solution in parts (the keyframes reported so far), in time order.

    Only the keyframes not yet reported are kept (their events and filter epochs): a window of
    ``W`` keyframes runs once ``W + S`` keyframes are known (so that its step is ``S``, as in
    the whole-mission loop), the keyframes of the events after the last fix wait for more data,
    and at the end the loop finishes as `smooth_mission_fixed_lag` does (the last window ends at
    the mission end; a mission of at most ``W`` keyframes is solved in one batch). With the
    same keyframes the windows are those of `smooth_mission_fixed_lag` on the whole mission
    (tested); keyframes filled into GNSS gaps are spaced by the median fix interval of the
    keyframes in memory rather than of the whole mission. Memory: the events and filter epochs
    since the oldest unreported keyframe; a GNSS outage holds them until the fixes return (its
    keyframes are placed when the gap has ended: ~150 MB per hour of outage at 200 Hz IMU).
    ``summary`` (a dict) receives the
    totals of `SmootherResult` (cost, initial_cost, iterations, result, n_keyframes, windows)."""
    W, S = options.window, options.step
    gap = cfg.smoother.max_keyframe_gap_s
    tot = {"cost": 0.0, "initial_cost": 0.0, "iterations": 0, "result": "converged", "n_keyframes": 0,
           "count": 0, "stats": {"n": 0, "nnz": 0, "keyframes": 0, "bytes": 0}}
    st = {"buf": None, "filt": None, "prior": None, "init": None, "origin": None}

    def solve_window(prob, k0, k1, pad):
        graph, values = _window_graph(prob, k0, k1, st["prior"], st["init"], pad=pad)
        sol = solve(graph, values, options.solver)
        w = window_stats(graph, values)
        tot["stats"] = {k: max(tot["stats"][k], w[k]) for k in tot["stats"]}
        tot["count"] += 1
        tot["cost"] += float(sol.cost)
        tot["initial_cost"] += float(sol.initial_cost)
        tot["iterations"] += int(sol.iterations)
        if sol.result != "converged":
            tot["result"] = sol.result
        return graph, sol

    def run(final: bool):
        buf = st["buf"]
        fixes = np.nonzero(buf.has.any(axis=1))[0]
        if not final:
            if fixes.size == 0:
                return
            buf = buf.upto(int(fixes[-1]))  # the tail after the last fix waits for more data
        if final:
            key_ev = fill_keyframe_gaps(buf.stamp_ns, fixes, buf.t0_ns, gap)
        else:  # the buffer ends at its last fix: the intervals up to it, that fix a keyframe
            key_ev = np.union1d(fill_keyframe_gaps(buf.stamp_ns, fixes[:-1], buf.t0_ns, gap), fixes[-1:])
        n_key = key_ev.size + 1
        if not final and n_key < W + S:
            return
        prob = events_problem(cfg, st["origin"], buf, key_ev, st["filt"], st["prior"])
        out = []
        s = 0
        if final and tot["count"] == 0 and n_key <= W:  # a short mission: one batch
            graph, sol = solve_window(prob, 0, n_key, False)
            out.append((slice(0, n_key), sol.values, chain_marginals(graph, sol.values), n_key))
            s = n_key
        while s < n_key:
            if not final and s + W + S > n_key:
                break
            if s + W > n_key:  # (at the end, if the gap filling left fewer than W keyframes)
                graph, sol = solve_window(prob, s, n_key, False)
                out.append((slice(s, n_key), sol.values, chain_marginals(graph, sol.values), n_key - s))
                s = n_key
                break
            graph, sol = solve_window(prob, s, s + W, True)
            step = W if s + W >= n_key else min(S, n_key - W - s)
            out.append((slice(s, s + step), sol.values, chain_marginals(graph, sol.values), step))
            if s + W >= n_key:
                s = n_key
                break
            st["prior"] = _marginal_prior(graph, sol.values, step)
            T, v, b = (np.asarray(sol.values[k]) for k in (POSE3, VEL, BIAS))
            st["init"] = {"T": T[step:], "v": v[step:], "b": b[step:]}
            s += step
        if out:
            stamps = np.concatenate([prob.key_stamp[sl] for sl, *_ in out])
            T = np.concatenate([np.asarray(vals[POSE3])[:m] for _, vals, _, m in out])
            v = np.concatenate([np.asarray(vals[VEL])[:m] for _, vals, _, m in out])
            b = np.concatenate([np.asarray(vals[BIAS])[:m] for _, vals, _, m in out])
            C = np.concatenate([c[:m] for _, _, c, m in out])
            tot["n_keyframes"] += stamps.size
            part = _nav_solution(prob, stamps, T, v, b, C, st["filt"], {})
            yield dataclasses.replace(part, counts={})
        if not final and s > 0:  # forget what is reported: events and filter epochs up to keyframe s
            st["buf"] = st["buf"].after(int(key_ev[s - 1]))
            st["filt"] = _filter_from(st["filt"], st["buf"].t0_ns)

    for prep, filt in parts:
        ev = Events.of(prep)
        if st["buf"] is None:
            st.update(buf=ev, filt=filt, prior=filter_prior(fs0() if callable(fs0) else fs0),
                      origin=np.asarray(prep.origin_lla))
        else:
            if ev.t0_ns != int(st["buf"].stamp_ns[-1]):
                raise ValueError(f"part starts at {ev.t0_ns} ns, not at the previous part's end {int(st['buf'].stamp_ns[-1])} ns")
            st["buf"] = st["buf"].append(ev)
            st["filt"] = _append_solution(st["filt"], filt)
        yield from run(final=False)
    if st["buf"] is not None:
        yield from run(final=True)
    if summary is not None:
        stats = tot.pop("stats")
        windows = {"count": tot.pop("count"), "window": W, "step": S, **{f"max_{k}": v for k, v in stats.items()}}
        summary.update(tot, windows=windows)


# ----------------------------------------------------------------------------- marginals


def _keyframe_offsets(graph: Graph) -> np.ndarray:
    """(n_key, 15) tangent rows of (pose, velocity, bias) of every keyframe."""
    return np.concatenate(
        [graph.offsets[POSE3.name], graph.offsets[VEL.name], graph.offsets[BIAS.name]], axis=1
    )


def _chain_blocks(graph: Graph, H_data: np.ndarray, grad: np.ndarray, n_first: Optional[int] = None):
    """Block-tridiagonal form of the mission information matrix in keyframe order.

    Returns ``D`` (n, 15, 15) diagonal blocks, ``B`` (n-1, 15, 15) with ``B[k]`` the block
    (keyframe k, keyframe k+1), and the gradient ``g`` (n, 15), for the first ``n_first``
    keyframes (all by default).  Raises if a factor links non-consecutive keyframes."""
    import scipy.sparse as sp

    off = _keyframe_offsets(graph)
    n_key = off.shape[0] if n_first is None else int(n_first)
    off = off[:n_key]
    perm = off.reshape(-1)
    L = sp.csc_matrix((H_data, graph.indices, graph.indptr), shape=(graph.n, graph.n))
    # lower triangle, permuted to keyframe order: symmetric blocks from L and L^T
    Lp = L[perm][:, perm].tocoo()
    r, c, val = Lp.row, Lp.col, Lp.data
    rb, cb = r // 15, c // 15
    if np.any(np.abs(rb - cb) > 1):
        raise ValueError("the mission graph is not a chain (a factor links non-consecutive keyframes)")
    D = np.zeros((n_key, 15, 15))
    B = np.zeros((max(n_key - 1, 0), 15, 15))
    # an entry (r, c) of L is H[r, c] = H[c, r]; place both orientations, the diagonal once
    # (CSC entries are unique, so plain assignment suffices)
    same = rb == cb
    D[rb[same], r[same] % 15, c[same] % 15] = val[same]
    D[rb[same], c[same] % 15, r[same] % 15] = val[same]
    lo = rb < cb  # H[r, c] with r in block k, c in block k+1: B[k][r, c]
    B[rb[lo], r[lo] % 15, c[lo] % 15] = val[lo]
    hi = rb > cb  # H[r, c] with r in block k+1, c in block k: B[k][c, r]
    B[cb[hi], c[hi] % 15, r[hi] % 15] = val[hi]
    return D, B, np.asarray(grad)[perm].reshape(n_key, 15)


def chain_marginals(graph: Graph, values: Values) -> np.ndarray:
    """(n_key, 15, 15) joint marginals of (pose, velocity, bias) of every keyframe.

    Every factor of the mission graph links at most two consecutive keyframes, so the
    information matrix in keyframe order is block tridiagonal; the diagonal blocks of its
    inverse follow from one forward elimination and one backward recursion (the RTS / selected-
    inversion recursion), O(n_key 15^3) instead of a sparse solve per column:
    ``S_0 = D_0, S_k = D_k - B_{k-1}^T S_{k-1}^-1 B_{k-1}``;
    ``Sigma_N = S_N^-1, Sigma_k = S_k^-1 + G_k Sigma_{k+1} G_k^T`` with ``G_k = S_k^-1 B_k``.
    Tested against the sparse-solve `Marginals`."""
    H_data, grad, _, _ = graph.linearize(values)
    D, B, _ = _chain_blocks(graph, H_data, grad)
    n_key = D.shape[0]
    S_inv = np.zeros_like(D)
    S = D[0]
    for k in range(n_key):
        if k:
            S = D[k] - B[k - 1].T @ (S_inv[k - 1] @ B[k - 1])
        S_inv[k] = np.linalg.inv(S)
    out = np.zeros_like(D)
    out[-1] = S_inv[-1]
    for k in range(n_key - 2, -1, -1):
        G = S_inv[k] @ B[k]
        out[k] = S_inv[k] + G @ out[k + 1] @ G.T
    return 0.5 * (out + np.swapaxes(out, 1, 2))


def smooth_log(log, cfg: Config, filt: NavSolution, fixed_lag: Optional[FixedLag] = None,
               prep: Optional[Prepared] = None, **kwargs) -> SmootherResult:
    """Smooth ``log`` given the filter's solution ``filt`` of it (same configuration); with
    ``fixed_lag`` in bounded memory (`smooth_mission_fixed_lag`). prep: ``pipeline.prepare(log,
    cfg)`` when the caller has it (the filter's), else prepared here."""
    from jaxslam import pipeline

    prep = pipeline.prepare(log, cfg) if prep is None else prep
    fs0 = pipeline.initial_filter_state(
        prep, device_array(np.asarray(cfg.imu.initial_accel_bias, dtype=np.float64)),
        device_array(np.asarray(cfg.imu.initial_gyro_bias, dtype=np.float64)),
    )
    if fixed_lag is not None:
        return smooth_mission_fixed_lag(cfg, prep, filt, fs0, fixed_lag)
    return smooth_mission(cfg, prep, filt, fs0, **kwargs)


def smooth_log_configured(log, cfg: Config, filt: NavSolution, prep: Optional[Prepared] = None) -> SmootherResult:
    """:func:`smooth_log` as the ``smoother`` section of ``cfg`` says (``mode`` "batch" or
    "fixed_lag" with its window and step; LM iterations per solve)."""
    sm = cfg.smoother
    solver = LevenbergMarquardt(max_iterations=sm.max_iterations)
    if sm.mode == "fixed_lag":
        return smooth_log(log, cfg, filt, FixedLag(sm.window_keyframes, sm.step_keyframes, solver), prep=prep)
    return smooth_log(log, cfg, filt, prep=prep, solver=solver)
