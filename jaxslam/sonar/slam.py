"""Side-scan landmark SLAM for a dead-reckoned (GNSS-denied, AUV-like) survey (thesis 8, 9.2.8).

A lawnmower survey is reduced to SE(2) keyframes in the horizontal NED plane (tangent
``[x, y, theta]``: north, east, yaw; body ``x`` forward, ``y`` starboard), chained by dead-reckoned
odometry, and tied together by re-observations of seabed targets on different passes.  Those
re-observations are *loop closures*: they are point-landmark factors, each with a switch
(switchable constraints, Suenderhauf and Protzel, IROS 2012; `smoother.robust_factors`), so a
wrong data association is switched off instead of bending the trajectory.

Factors (Jacobians w.r.t. the right perturbation ``X Exp(d)``, ``d = [dx, dy, dth]``, and the
landmark's ``l + dl``; checked against central differences in the tests):

* landmark  ``e = R^T (l - t) - z``: the target ``l`` (NE, m) in the keyframe ``X = (R, t)``,
  measured ``z`` (m, body x forward / y starboard).  With ``p = R^T (l - t)``:
  ``de/d[dx, dy] = -I``, ``de/dth = [p_y, -p_x]``, ``de/dl = R^T``
  (``Exp(d)`` moves ``t`` by ``R V(dth) [dx, dy]`` with ``V = I + O(dth)``, so at ``d = 0``
  ``R (dx, dy)``, and rotates ``p`` by ``-dth``).
* switchable landmark ``e = psi(s) (R^T (l - t) - z)`` on ``(POSE2, LANDMARK2, SWITCH)`` with
  ``psi`` from `robust_factors.switch_function`; Jacobian ``psi(s) [..]`` and ``psi'(s) e``;
  each switch has the prior `robust_factors.SWITCH_PRIOR`.

Measurement noise from the sonar geometry: across track the ground range ``g`` comes from the
slant range ``r = sqrt(g^2 + h^2)`` (altitude ``h``) with ``sigma_r = detection_samples x range
resolution``, so ``sigma_y = sigma_r r / g``; along track the horizontal beam width ``phi`` spreads a
point target over ``phi r``, ``sigma_x = phi r`` (Lurton 2010, sec. 8.3, side-scan resolution).

Dead reckoning (DVL + heading reference): per keyframe step the measured relative pose is the
true one with the translation scaled by ``1 + scale_bias`` plus white noise ``sigma_xy sqrt(dist)``
and the heading change plus ``heading_rate_bias dt`` plus ``sigma_yaw sqrt(dt)``; the biases are
not modelled by the factors (as in practice), so the integrated error grows over the passes.

All set-up is host numpy; the factors are JAX and solved by `smoother.solver.solve` (LM).  The
three estimators (`solve_loop_closures`: ``"least_squares"``, ``"switchable"``, ``"inliers"``)
share one `Graph` whose factor data are swapped (unused groups get zero weight), so the solver
compiles once for all of them.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable, Literal, Optional

import jax.numpy as jnp
import numpy as np

from jaxslam.smoother import robust_factors as rf
from jaxslam.smoother import solver as _solver
from jaxslam.smoother.graph import POSE2, FactorData, FactorKind, Factors, Graph, Values, vector
from jaxslam.smoother.noise import Gaussian
from jaxslam.smoother.pose_factors import between_factors

__all__ = [
    "LANDMARK2",
    "LANDMARK_POSE2",
    "landmark_residual",
    "switchable_landmark_kind",
    "DeadReckoningSpec",
    "ObservationSpec",
    "LoopClosureProblem",
    "LoopClosureGraph",
    "LoopClosureResult",
    "LandmarkModel",
    "build_graph",
    "se2_from_ned",
    "keyframes",
    "simulate_dead_reckoning",
    "simulate_observations",
    "inject_wrong_associations",
    "make_problem",
    "problem_from_truth",
    "solve_loop_closures",
    "position_rmse",
]

LANDMARK2 = vector(2)
"""Point landmark: horizontal NED position ``[north, east]`` (m), ``retract = l + d``."""

Method = Literal["least_squares", "switchable", "inliers"]


# ----------------------------------------------------------------------------- factors


def _rt(X):
    return X[:2, :2], X[:2, 2]


def landmark_residual(X, l, z):
    """``R^T (l - t) - z`` (2,): landmark ``l`` (2,) seen from keyframe ``X`` (3, 3), measured ``z``."""
    R, t = _rt(X)
    return R.T @ (l - t) - z


def _lm_jac(X, l, z):
    R, t = _rt(X)
    p = R.T @ (l - t)
    Jx = jnp.concatenate([-jnp.eye(2, dtype=p.dtype), jnp.stack([p[1], -p[0]])[:, None]], axis=1)
    return p - z, Jx, R.T


def _lm_res(xs, z):
    return landmark_residual(xs[0], xs[1], z)


def _lm_linearize(xs, z):
    e, Jx, Jl = _lm_jac(xs[0], xs[1], z)
    return e, jnp.concatenate([Jx, Jl], axis=1)


LANDMARK_POSE2 = FactorKind("landmark_pose2", (POSE2, LANDMARK2), 2, _lm_res, _lm_linearize)
"""Point-landmark factor on ``(POSE2, LANDMARK2)``; params ``z`` (2,) (body x fwd, y stbd, m)."""


def _sw_res(psi, xs, z):
    f, _ = rf.switch_function(psi)
    return f(xs[2][0]) * landmark_residual(xs[0], xs[1], z)


def _sw_linearize(psi, xs, z):
    f, df = rf.switch_function(psi)
    s = xs[2][0]
    e, Jx, Jl = _lm_jac(xs[0], xs[1], z)
    w = f(s)
    return w * e, jnp.concatenate([w * Jx, w * Jl, (df(s) * e)[:, None]], axis=1)


@functools.cache
def switchable_landmark_kind(psi: rf.PsiName = "linear") -> FactorKind:
    """Switched landmark factor on ``(POSE2, LANDMARK2, SWITCH)``; params ``z`` (2,)."""
    rf.switch_function(psi)  # validates the name
    return FactorKind(
        f"switchable_landmark_pose2_{psi}",
        (POSE2, LANDMARK2, rf.SWITCH),
        2,
        functools.partial(_sw_res, psi),
        functools.partial(_sw_linearize, psi),
    )


# ----------------------------------------------------------------------------- simulation


@dataclasses.dataclass(frozen=True)
class DeadReckoningSpec:
    """Odometry errors (module doc): white ``sigma_xy_m_per_sqrt_m`` (m / sqrt(m)) per axis and
    ``sigma_yaw_rad_per_sqrt_s`` (rad / sqrt(s)); unmodelled ``heading_rate_bias_rad_s`` (rad/s)
    and ``scale_bias`` (fraction of distance)."""

    sigma_xy_m_per_sqrt_m: float = 0.01
    sigma_yaw_rad_per_sqrt_s: float = 2e-4
    heading_rate_bias_rad_s: float = math.radians(0.01)
    scale_bias: float = 0.005


@dataclasses.dataclass(frozen=True)
class ObservationSpec:
    """Side-scan target observations from keyframes (module doc).

    range_resolution_m: slant-range sample spacing (``max_range / n_samples``); detection_samples:
    detection error in samples; along_beam_width_rad: horizontal beam width; max_slant_m: maximum
    slant range; min_ground_m: blind zone near nadir (ground range); along_window_m: a target is
    observed from the keyframe whose along-track offset is within +- this (half the keyframe
    spacing: once per pass); sigma_floor_m: added in quadrature to both axes."""

    range_resolution_m: float = 30.0 / 1024
    detection_samples: float = 2.0
    along_beam_width_rad: float = math.radians(0.5)
    max_slant_m: float = 30.0
    min_ground_m: float = 3.0
    along_window_m: float = 1.5
    sigma_floor_m: float = 0.02


def se2_from_ned(p_ned: np.ndarray, R_ned_frd: np.ndarray) -> np.ndarray:
    """(P, 3, 3) SE(2) poses ``[[cos y, -sin y, n], [sin y, cos y, e], [0, 0, 1]]`` (yaw from the
    body x axis projected on the horizontal plane) from (P, 3) positions and (P, 3, 3) attitudes."""
    yaw = np.arctan2(R_ned_frd[:, 1, 0], R_ned_frd[:, 0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    X = np.zeros((yaw.size, 3, 3))
    X[:, 0, 0], X[:, 0, 1], X[:, 1, 0], X[:, 1, 1] = c, -s, s, c
    X[:, :2, 2] = p_ned[:, :2]
    X[:, 2, 2] = 1.0
    return X


def keyframes(n_pings: int, every: int) -> np.ndarray:
    """Ping indices of the keyframes: every ``every``-th ping and the last one."""
    idx = np.arange(0, n_pings, int(every))
    return idx if idx[-1] == n_pings - 1 else np.r_[idx, n_pings - 1]


def _se2(x, y, th):
    c, s = np.cos(th), np.sin(th)
    X = np.zeros(np.shape(th) + (3, 3))
    X[..., 0, 0], X[..., 0, 1], X[..., 1, 0], X[..., 1, 1] = c, -s, s, c
    X[..., 0, 2], X[..., 1, 2], X[..., 2, 2] = x, y, 1.0
    return X


def simulate_dead_reckoning(X: np.ndarray, t_s: np.ndarray, spec: DeadReckoningSpec, rng: np.random.Generator):
    """Odometry between consecutive keyframes ``X`` (N, 3, 3) at times ``t_s`` (N,) (s).

    Returns ``(Z (N-1, 3, 3) measured X_k^-1 X_k+1, sigmas (N-1, 3) for the factors,
    dead-reckoned poses (N, 3, 3) from X[0])``; the factor sigmas add the step's bias magnitude
    (``scale_bias dist``, ``heading_rate_bias dt``) in quadrature to the white sigmas, the usual
    way to keep an unmodelled bias from making the odometry over-confident."""
    rel = np.linalg.inv(X[:-1]) @ X[1:]
    dxy = rel[:, :2, 2]
    dth = np.arctan2(rel[:, 1, 0], rel[:, 0, 0])
    dist = np.linalg.norm(dxy, axis=1)
    dt = np.diff(t_s)
    sxy = spec.sigma_xy_m_per_sqrt_m * np.sqrt(np.maximum(dist, 1e-6))
    syaw = spec.sigma_yaw_rad_per_sqrt_s * np.sqrt(np.maximum(dt, 1e-6))
    mxy = dxy * (1.0 + spec.scale_bias) + sxy[:, None] * rng.standard_normal(dxy.shape)
    mth = dth + spec.heading_rate_bias_rad_s * dt + syaw * rng.standard_normal(dth.shape)
    Z = _se2(mxy[:, 0], mxy[:, 1], mth)
    # factor sigmas: the white part plus the bias bound of this step (bias as unknown, per step)
    fxy = np.hypot(sxy, spec.scale_bias * dist)
    fyaw = np.hypot(syaw, spec.heading_rate_bias_rad_s * dt)
    dr = [X[0]]
    for k in range(Z.shape[0]):  # sequential integration (host, once)
        dr.append(dr[-1] @ Z[k])
    return Z, np.stack([fxy, fxy, fyaw], axis=1), np.stack(dr)


def simulate_observations(
    X: np.ndarray, altitude_m: np.ndarray, targets_ne: np.ndarray, spec: ObservationSpec, rng: np.random.Generator
):
    """Target observations from keyframes ``X`` (N, 3, 3) at altitudes (N,) m of targets (T, 2).

    Returns ``(kf (M,), target (M,), z (M, 2) measured body position (m), sigma (M, 2))``."""
    R, t = X[:, :2, :2], X[:, :2, 2]
    p = np.einsum("nba,ntb->nta", R, targets_ne[None, :, :] - t[:, None, :])  # (N, T, 2) body
    g = np.abs(p[..., 1])
    slant = np.hypot(g, altitude_m[:, None])
    vis = (np.abs(p[..., 0]) <= spec.along_window_m) & (g >= spec.min_ground_m) & (slant <= spec.max_slant_m)
    kf, tid = np.nonzero(vis)
    pv, r, gv = p[kf, tid], slant[kf, tid], g[kf, tid]
    s_across = spec.detection_samples * spec.range_resolution_m * r / gv
    s_along = spec.along_beam_width_rad * r
    sig = np.sqrt(np.stack([s_along, s_across], axis=1) ** 2 + spec.sigma_floor_m**2)
    z = pv + sig * rng.standard_normal(pv.shape)
    return kf, tid, z, sig


def inject_wrong_associations(target: np.ndarray, n_wrong: int, rng: np.random.Generator):
    """Re-label ``n_wrong`` observations to another target (a false data association).

    Only observations whose target keeps >= 2 others, assigned to targets with >= 2 observations,
    so every landmark stays determined by correct ones.  Returns ``(associated (M,), wrong (M,))``."""
    assoc = target.copy()
    wrong = np.zeros(target.size, bool)
    for _ in range(n_wrong):  # a handful: loop over injected errors only
        counts = np.bincount(assoc[~wrong], minlength=target.max() + 1)
        cand = np.nonzero(~wrong & (counts[target] >= 3))[0]
        if cand.size == 0:
            raise ValueError("not enough re-observations to inject a wrong association")
        m = int(rng.choice(cand))
        others = np.nonzero((counts >= 2) & (np.arange(counts.size) != target[m]))[0]
        assoc[m] = int(rng.choice(others))
        wrong[m] = True
    return assoc, wrong


@dataclasses.dataclass(frozen=True)
class LoopClosureProblem:
    """A dead-reckoned survey with landmark re-observations (N keyframes, M observations, T targets).

    truth, dead_reckoned: (N, 3, 3); odometry: (N-1, 3, 3) measured ``X_k^-1 X_k+1`` with white
    sigmas odometry_sigma (N-1, 3); line: (N,) survey line of each keyframe; obs_keyframe,
    obs_target (true), obs_assoc (associated, with the wrong ones): (M,); obs_z, obs_sigma: (M, 2);
    wrong: (M,) bool; targets_ne: (T, 2) true positions."""

    truth: np.ndarray
    dead_reckoned: np.ndarray
    odometry: np.ndarray
    odometry_sigma: np.ndarray
    line: np.ndarray
    obs_keyframe: np.ndarray
    obs_target: np.ndarray
    obs_assoc: np.ndarray
    obs_z: np.ndarray
    obs_sigma: np.ndarray
    wrong: np.ndarray
    targets_ne: np.ndarray


def make_problem(
    X: np.ndarray,
    t_s: np.ndarray,
    altitude_m: np.ndarray,
    line: np.ndarray,
    targets_ne: np.ndarray,
    dr: DeadReckoningSpec = DeadReckoningSpec(),
    obs: ObservationSpec = ObservationSpec(),
    n_wrong: int = 3,
    seed: int = 0,
) -> LoopClosureProblem:
    """Simulate odometry, observations and ``n_wrong`` wrong associations for keyframes ``X``."""
    rng = np.random.default_rng(seed)
    Z, zs, Xdr = simulate_dead_reckoning(X, t_s, dr, rng)
    kf, tid, z, sig = simulate_observations(X, altitude_m, targets_ne, obs, rng)
    assoc, wrong = inject_wrong_associations(tid, n_wrong, rng)
    return LoopClosureProblem(X, Xdr, Z, zs, line, kf, tid, assoc, z, sig, wrong, np.asarray(targets_ne)[:, :2])


def problem_from_truth(truth, every: int = 4, **kw) -> LoopClosureProblem:
    """`make_problem` on the keyframes (every ``every``-th ping) of a `sim.SideScanTruth`."""
    P = truth.poses.p_ned.shape[0]
    k = keyframes(P, every)
    X = se2_from_ned(truth.poses.p_ned[k], truth.poses.R_ned_frd[k])
    t_s = (truth.poses.stamp_ns[k] - truth.poses.stamp_ns[0]) * 1e-9
    return make_problem(X, t_s, truth.altitude_m[k], truth.line[k], truth.target_base_ned[:, :2], **kw)


# ----------------------------------------------------------------------------- solving


@dataclasses.dataclass(frozen=True)
class LoopClosureResult:
    """poses (N, 3, 3); landmarks (L, 2) of the associated ids ``landmark_ids`` (L,); switches
    (M,) ``psi(s)`` (1 for the non-switchable methods); solution: the `solver.Solution`."""

    poses: np.ndarray
    landmarks: np.ndarray
    landmark_ids: np.ndarray
    switches: np.ndarray
    solution: _solver.Solution


def _scaled(d: FactorData, w) -> FactorData:
    w = jnp.asarray(w, jnp.float64)
    return FactorData(d.params, Gaussian(d.noise.sqrt_info * w[:, None, None]), d.robust)


@dataclasses.dataclass(frozen=True)
class LoopClosureGraph:
    """The analysed graph of a problem: odometry, plain landmark, switched landmark and switch
    prior groups (in that order; further groups, e.g. landmark priors, follow and are kept as
    they are by every method); values0 (dead reckoning, landmarks at the median of their
    dead-reckoned observations, switches at their prior); landmark_ids (L,) associated target of
    each landmark variable; psi: the switch function."""

    graph: Graph
    values0: Values
    landmark_ids: np.ndarray
    psi: str
    landmark_type: object = LANDMARK2  # the landmark VarType (jaxslam.sonar.closures: LANDMARK4)


@dataclasses.dataclass(frozen=True)
class LandmarkModel:
    """How a problem's landmark observations enter the graph of :func:`build_graph`.

    var_type: the landmark VarType; plain / switched(psi): the factor kinds on ``(POSE2,
    var_type)`` and ``(POSE2, var_type, SWITCH)``; params: (M, p) per-observation params (None:
    ``pb.obs_z``); init(seen (L, 2)): initial landmark values from the median of the
    dead-reckoned observations; extra(L): further factor groups (e.g. priors on landmark
    shape), appended after the switch priors."""

    var_type: object = LANDMARK2
    plain: FactorKind = LANDMARK_POSE2
    switched: Callable[[str], FactorKind] = switchable_landmark_kind
    params: Optional[np.ndarray] = None
    init: Callable[[np.ndarray], np.ndarray] = lambda seen: seen  # noqa: E731
    extra: Callable[[int], list] = lambda L: []  # noqa: E731


def build_graph(pb: LoopClosureProblem, switch_sigma: float = 0.3, psi: rf.PsiName = "linear",
                model: LandmarkModel = LandmarkModel()) -> LoopClosureGraph:
    """One graph for every method of `solve_loop_closures` (switch prior ``N(1, switch_sigma^2)``
    for the linear ``psi``, ``N(10, ..)`` for the sigmoid); ``model``: the landmark type and its
    factors (default: point landmarks, :data:`LANDMARK_POSE2`).

    ``switch_sigma`` defaults to 0.3, not the paper's 1: starting from dead reckoning metres off,
    correct re-observations begin at tens of sigma, and with ``xi = 1`` (``s = 1 / (1 + d^2)``
    for fixed poses) many of them are switched off before the trajectory has moved."""
    N, M = pb.truth.shape[0], pb.obs_z.shape[0]
    lm_ids, lm_of = np.unique(pb.obs_assoc, return_inverse=True)
    L = lm_ids.size
    odo = between_factors(POSE2, np.arange(N - 1), np.arange(1, N), pb.odometry, Gaussian.diagonal(jnp.asarray(pb.odometry_sigma)))
    prm = jnp.asarray(pb.obs_z if model.params is None else model.params)
    n_obs = Gaussian.diagonal(jnp.asarray(pb.obs_sigma))
    plain = Factors.create(model.plain, np.stack([pb.obs_keyframe, lm_of], axis=1), prm, n_obs)
    sw_ids = np.arange(M)
    sw = Factors.create(model.switched(psi), np.stack([pb.obs_keyframe, lm_of, sw_ids], axis=1), prm, n_obs)
    prior = 1.0 if psi == "linear" else 10.0
    sp = rf.switch_prior_factors(sw_ids, prior, switch_sigma)
    graph = Graph([odo, plain, sw, sp, *model.extra(L)], {POSE2: N, model.var_type: L, rf.SWITCH: M}, fixed={POSE2: [0]})
    # landmarks start at the median of their dead-reckoned observations (robust to a wrong one)
    Xd = pb.dead_reckoned[pb.obs_keyframe]
    seen = np.einsum("mab,mb->ma", Xd[:, :2, :2], pb.obs_z) + Xd[:, :2, 2]
    l0 = model.init(np.stack([np.median(seen[lm_of == k], axis=0) for k in range(L)]))
    v0 = Values.create({POSE2: pb.dead_reckoned, model.var_type: l0, rf.SWITCH: np.full((M, 1), prior)})
    return LoopClosureGraph(graph, v0, lm_ids, psi, model.var_type)


def solve_loop_closures(
    pb: LoopClosureProblem,
    method: Method = "switchable",
    built: Optional[LoopClosureGraph] = None,
    lm: _solver.LevenbergMarquardt = _solver.LevenbergMarquardt(),
) -> LoopClosureResult:
    """Solve the survey's pose-landmark graph with LM from dead reckoning.

    ``"least_squares"``: plain landmark factors for every association (wrong ones included);
    ``"switchable"``: switched landmark factors; ``"inliers"``: plain factors of the correct
    associations only (the oracle reference).  ``built`` (`build_graph` of ``pb``, default one
    with the paper's switch prior) is shared by the methods: one graph, one compilation."""
    built = build_graph(pb) if built is None else built
    graph, v0, lm_ids, psi = built.graph, built.values0, built.landmark_ids, built.psi
    D = graph.data
    M = pb.obs_z.shape[0]
    zero, one = np.zeros(M), np.ones(M)
    if method == "least_squares":
        data = (D[0], D[1], _scaled(D[2], zero), D[3])
    elif method == "inliers":
        data = (D[0], _scaled(D[1], (~pb.wrong).astype(float)), _scaled(D[2], zero), D[3])
    elif method == "switchable":
        data = (D[0], _scaled(D[1], zero), _scaled(D[2], one), D[3])
    else:
        raise ValueError(f"unknown method {method!r}; choose 'least_squares', 'switchable' or 'inliers'")
    sol = _solver.solve(graph, v0, lm, data=data + tuple(D[4:]))
    v = sol.values
    sw = rf.switch_weights(v, psi) if method == "switchable" else np.ones(M)
    return LoopClosureResult(np.asarray(v[POSE2]), np.asarray(v[built.landmark_type]), lm_ids, sw, sol)


def position_rmse(X: np.ndarray, X_true: np.ndarray) -> float:
    """Horizontal position RMSE (m) of (N, 3, 3) poses against truth."""
    d = X[:, :2, 2] - X_true[:, :2, 2]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))
