"""Loop closures from the side-scan data itself (issue 6, part 5; thesis 8 + 9.2.8).

:mod:`jaxslam.sonar.slam` solves a dead-reckoned survey's pose-landmark graph; this module fills
that graph from the pings instead of from simulated observations:

1. **Poses.** The survey's pings carry the dead-reckoned trajectory (DVL + heading reference, no
   GNSS): :func:`dead_reckoned_ping_poses` builds it from SE(2) keyframes (the true trajectory
   in tests, with the dead-reckoning error of :func:`jaxslam.sonar.slam.simulate_dead_reckoning`
   interpolated between keyframes) together with its covariance, propagated along the keyframes
   (:func:`dead_reckoning_covariance`, first order in SE(2), world-frame error ``[dn, de, dpsi]``).
2. **Maps and detections.** Local maps (:func:`jaxslam.sonar.maps.build_local_maps`) in windows
   of one survey line each (a line's pings are one pass: every detection is then seen from one
   side of one track), objects detected in each (highlight / shadow pairs,
   :func:`jaxslam.sonar.landmarks.detect_objects`) with covariances from the map pose's
   dead-reckoning covariance.
3. **Association.** Map by map, JCBB on the joint covariance of a map's detections (correlated
   through the map pose, so a common dead-reckoning offset of several metres is one hypothesis,
   not many) against the landmarks so far (:func:`jaxslam.sonar.mosaic.associate_map_detections`).
4. **Factors.** Each detection becomes a point-landmark observation from the keyframe nearest to
   the ping whose fan crossed it (the ping of the line with the smallest along-track offset):
   ``z = R_k^T (p_det - t_k)`` with both ``p_det`` and ``X_k`` in the dead-reckoned frame, so the
   dead-reckoning error cancels up to its change between that ping and the keyframe. Its sigma is
   the detection's measurement covariance (rotated into the keyframe) plus ``sigma_floor_m``.

**Why the point-landmark factor of** :mod:`jaxslam.sonar.slam` **is not enough here.** A
detection is where the object's *highlight* lands in a map built on a flat seabed, not where the
object stands: its near face (``rho`` nearer than the centre) and its height ``zeta`` (a point at
height ``zeta`` and ground range ``g`` has slant range ``sqrt(g^2 + (h - zeta)^2)``, which the
flat-seabed conversion puts at ``sqrt(g^2 - 2 h zeta + zeta^2)``, i.e. ``h zeta / g`` nearer:
layover) pull it towards the track, by 0.5-1.5 m for a 1 m object at 8 m altitude. On opposite
passes that bias has opposite signs, so plain point landmarks pull the passes *together* by that
much and leave little of the loop-closure gain. The landmark here is ``[n, e, zeta, rho]``
(:data:`LANDMARK4`) and the observation model (:func:`sidescan_observation`) applies the same
flat-seabed mapping to its highlight point; ``zeta`` and ``rho`` get weak priors
(:func:`build_sidescan_graph`) and are separated by the spread of ground ranges over passes.

Associations are not trusted blindly: the graph uses switchable landmark factors
(:func:`jaxslam.sonar.slam.solve_loop_closures`, ``"switchable"``), so a wrong JCBB match is
switched off rather than bending the trajectory.

Truth is used only to evaluate (``obs_target``: the true target nearest to each detection's true
position, -1 for a detection of no target; ``wrong``: associations whose landmark's majority target
differs); the problem is solved without it.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Optional

import jax.numpy as jnp
import numpy as np

from jaxslam.smoother import robust_factors as rf
from jaxslam.smoother.graph import POSE2, FactorKind, Factors, vector
from jaxslam.smoother.noise import Gaussian
from jaxslam.sonar import slam
from jaxslam.sonar.types import PingPoses, SonarMounting

__all__ = [
    "LANDMARK4",
    "sidescan_observation",
    "SIDESCAN_LANDMARK",
    "switchable_sidescan_kind",
    "build_sidescan_graph",
    "dead_reckoning_covariance",
    "dead_reckoned_ping_poses",
    "line_windows",
    "MapObservations",
    "observations_from_maps",
    "association_quality",
]

_S = np.array([[0.0, -1.0], [1.0, 0.0]])


LANDMARK4 = vector(4)
"""Side-scan landmark ``[north, east, zeta, rho]`` (m): footprint centre, height of its highlight
point above the seabed, and how much nearer the sonar that point is than the centre."""


def sidescan_observation(X, l, h, lever_xy):
    """Where landmark ``l`` (4,) appears in a flat-seabed side-scan map, in keyframe ``X`` (3, 3)
    body coordinates (2,) (m; x forward, y starboard): transducer at ``lever_xy`` (2,) in the body
    and ``h`` (m) above the seabed; across track the highlight point at ground range ``g - rho``
    and height ``zeta`` maps to ``sqrt((g - rho)^2 - 2 h zeta + zeta^2)`` (module notes)."""
    R, t = X[:2, :2], X[:2, 2]
    q = R.T @ (l[:2] - t) - lever_xy
    g = jnp.abs(q[1])
    gg = jnp.maximum((g - l[3]) ** 2 - 2.0 * h * l[2] + l[2] ** 2, 1e-4)
    y = jnp.where(q[1] >= 0.0, 1.0, -1.0) * jnp.sqrt(gg)
    return lever_xy + jnp.stack([q[0], y])


def _ss_res(xs, p):
    """params ``p`` (5,): measured ``z`` (2,), altitude ``h``, transducer lever ``(x, y)``."""
    return sidescan_observation(xs[0], xs[1], p[2], p[3:5]) - p[:2]


SIDESCAN_LANDMARK = FactorKind("sidescan_landmark_pose2", (POSE2, LANDMARK4), 2, _ss_res)
"""Layover-aware landmark factor on ``(POSE2, LANDMARK4)`` (Jacobians by ``jacfwd``); params
``[z_x, z_y, h, lever_x, lever_y]``."""


def _ss_sw_res(psi, xs, p):
    f, _ = rf.switch_function(psi)
    return f(xs[2][0]) * _ss_res(xs[:2], p)


@functools.cache
def switchable_sidescan_kind(psi: rf.PsiName = "linear") -> FactorKind:
    """Switched :data:`SIDESCAN_LANDMARK` on ``(POSE2, LANDMARK4, SWITCH)``."""
    rf.switch_function(psi)
    return FactorKind(f"switchable_sidescan_landmark_{psi}", (POSE2, LANDMARK4, rf.SWITCH), 2, functools.partial(_ss_sw_res, psi))


def _shape_prior_res(xs, mu):
    return xs[0][2:] - mu


LANDMARK_SHAPE_PRIOR = FactorKind("landmark_shape_prior", (LANDMARK4,), 2, _shape_prior_res)
"""Prior on ``[zeta, rho]`` of a :data:`LANDMARK4`; params the mean (2,)."""


def build_sidescan_graph(
    pb: slam.LoopClosureProblem,
    altitude_kf: np.ndarray,
    lever_xy: np.ndarray = np.zeros(2),
    *,
    zeta_prior: tuple = (0.5, 1.0),
    rho_prior: tuple = (0.3, 0.5),
    switch_sigma: float = 0.3,
    psi: rf.PsiName = "linear",
) -> slam.LoopClosureGraph:
    """The graph of :func:`jaxslam.sonar.slam.build_graph` with :data:`SIDESCAN_LANDMARK` factors
    (altitude ``altitude_kf`` (N,) of the transducer above the seabed at each keyframe, m) and
    priors ``zeta ~ N(zeta_prior)``, ``rho ~ N(rho_prior)`` (mean, sigma; m) per landmark, for
    :func:`jaxslam.sonar.slam.solve_loop_closures` (every method)."""
    M = pb.obs_z.shape[0]
    mu = np.array([zeta_prior[0], rho_prior[0]], np.float64)

    def shape_priors(L):
        return [Factors.create(LANDMARK_SHAPE_PRIOR, np.arange(L)[:, None], jnp.broadcast_to(jnp.asarray(mu), (L, 2)),
                               Gaussian.diagonal(jnp.array([zeta_prior[1], rho_prior[1]], jnp.float64)))]

    model = slam.LandmarkModel(
        var_type=LANDMARK4,
        plain=SIDESCAN_LANDMARK,
        switched=switchable_sidescan_kind,
        params=np.concatenate([pb.obs_z, np.asarray(altitude_kf, np.float64)[pb.obs_keyframe, None], np.broadcast_to(lever_xy, (M, 2))], axis=1),
        init=lambda seen: np.concatenate([seen, np.broadcast_to(mu, (seen.shape[0], 2))], axis=1),
        extra=shape_priors,
    )
    return slam.build_graph(pb, switch_sigma, psi, model)


def dead_reckoning_covariance(
    X: np.ndarray,
    t_s: np.ndarray,
    odometry_sigma: np.ndarray,
    sigma0: np.ndarray = np.zeros(3),
    heading_rate_bias_sigma: float = 0.0,
    scale_bias_sigma: float = 0.0,
) -> np.ndarray:
    """(N, 3, 3) covariance of the world-frame error ``[dn, de, dpsi]`` of dead-reckoned keyframes
    ``X`` (N, 3, 3) at times ``t_s`` (N,) (s), from the per-step white odometry sigmas (N-1, 3) (body ``x, y, theta``), the
    first keyframe's sigmas ``sigma0`` (3,) and the sigmas of a constant heading-rate bias (rad/s)
    and scale-factor bias (fraction), carried as two extra states: per step ``k -> k+1`` (distance
    ``d``, time ``dt``, world displacement ``D = t_k+1 - t_k``)

        dp' = dp + S D dpsi + D bs,   dpsi' = dpsi + dt bw,   plus the white noise G Q G^T,

    ``S`` the 90-degree rotation (a heading error swings the next position about the current
    one), ``G = blockdiag(R_k, 1)``. A constant bias makes the error grow like ``t^2`` (heading)
    and ``t`` (scale) instead of ``sqrt(t)``: without those states the covariance would be far too
    small for gating after a few passes."""
    N = X.shape[0]
    C = np.zeros((N, 5, 5))
    C[0] = np.diag(np.r_[np.asarray(sigma0, np.float64) ** 2, heading_rate_bias_sigma**2, scale_bias_sigma**2])
    dt = np.diff(np.asarray(t_s, np.float64))
    for k in range(N - 1):  # host recursion over keyframes (hundreds), once per survey
        D = X[k + 1, :2, 2] - X[k, :2, 2]
        F = np.eye(5)
        F[:2, 2] = _S @ D
        F[:2, 4] = D
        F[2, 3] = dt[k]
        G = np.zeros((5, 3))
        G[:2, :2] = X[k, :2, :2]
        G[2, 2] = 1.0
        C[k + 1] = F @ C[k] @ F.T + G @ np.diag(odometry_sigma[k] ** 2) @ G.T
    return C[:, :3, :3]


def _se2_params(X):
    return X[:, 0, 2], X[:, 1, 2], np.arctan2(X[:, 1, 0], X[:, 0, 0])


def dead_reckoned_ping_poses(
    poses: PingPoses, kf: np.ndarray, X_true: np.ndarray, X_dr: np.ndarray, C_dr: Optional[np.ndarray] = None
) -> PingPoses:
    """The pings' poses in the dead-reckoned frame: the keyframes' world-frame error ``E_k = X_dr_k
    X_true_k^-1`` (translation, rotation angle) interpolated linearly in the ping index between the
    keyframes ``kf`` (N,) and applied to the true 3D poses (height, roll and pitch unchanged:
    the depth sensor and the AHRS observe them); ``C_dr`` (N, 3, 3) (:func:`dead_reckoning_covariance`)
    becomes :attr:`PingPoses.cov` (horizontal position and yaw blocks, interpolated likewise; the
    vertical and roll / pitch variances are set to 1e-4 m^2 / rad^2)."""
    E = X_dr @ np.linalg.inv(X_true)
    en, ee, epsi = _se2_params(E)
    epsi = np.unwrap(epsi)
    P = poses.p_ned.shape[0]
    i = np.arange(P, dtype=np.float64)
    n_, e_, th = (np.interp(i, kf, a) for a in (en, ee, epsi))
    c, s = np.cos(th), np.sin(th)
    Rz = np.zeros((P, 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
    p = np.einsum("pab,pb->pa", Rz, poses.p_ned)
    p[:, 0] += n_
    p[:, 1] += e_
    R = Rz @ poses.R_ned_frd
    cov = None
    if C_dr is not None:
        cov = np.zeros((P, 6, 6))
        idx = [0, 1, 5]
        for a in range(3):
            for b in range(3):
                cov[:, idx[a], idx[b]] = np.interp(i, kf, C_dr[:, a, b])
        cov[:, 2, 2] = cov[:, 3, 3] = cov[:, 4, 4] = 1e-4
    return dataclasses.replace(poses, p_ned=p, R_ned_frd=R, cov=cov)


def line_windows(line: np.ndarray, max_pings: Optional[int] = None) -> list[tuple[int, int]]:
    """``(first, stop)`` ping windows, one per survey line (runs of equal ``line``), each split into
    windows of at most ``max_pings`` overlapping by a third when given."""
    from jaxslam.sonar.maps import window_slices

    line = np.asarray(line)
    cuts = np.r_[0, np.nonzero(np.diff(line))[0] + 1, line.size]
    out = []
    for a, b in zip(cuts[:-1], cuts[1:]):
        if max_pings is None or b - a <= max_pings:
            out.append((int(a), int(b)))
        else:
            out += [(int(a + x), int(a + y)) for x, y in window_slices(int(b - a), int(max_pings))]
    return out


@dataclasses.dataclass(frozen=True)
class MapObservations:
    """Landmark observations from local maps (M detections).

    ping: (M,) ping whose fan crossed the detection; keyframe: (M,) keyframe index (into ``kf``);
    z: (M, 2) position in that keyframe (m, body x forward / y starboard); sigma: (M, 2);
    assoc: (M,) landmark index from JCBB; p_ned: (M, 2) dead-reckoned-frame position; n_maps:
    local maps; associations_accepted: detections matched to an earlier landmark."""

    ping: np.ndarray
    keyframe: np.ndarray
    z: np.ndarray
    sigma: np.ndarray
    assoc: np.ndarray
    p_ned: np.ndarray
    n_maps: int
    associations_accepted: int


def _crossing_ping(p_det, p_s, fwd, a, b):
    """Ping in [a, b) whose fan (through p_s with normal fwd) is nearest to p_det (2,)."""
    d = p_det[None, :] - p_s[a:b, :2]
    u = np.einsum("pa,pa->p", d, fwd[a:b])
    return a + int(np.argmin(np.abs(u)))


def observations_from_maps(
    pings,
    poses: PingPoses,
    mounting: SonarMounting,
    kf: np.ndarray,
    X_kf: np.ndarray,
    windows: list[tuple[int, int]],
    *,
    resolution_m: float = 0.1,
    prob: float = 0.95,
    sigma_floor_m: float = 0.1,
    detector=None,
    noise=None,
    factor_noise=None,
    kf_stamp_ns: Optional[np.ndarray] = None,
    swaths=None,
) -> MapObservations:
    """Steps 2-4 of the module notes: local maps of ``pings`` at ``poses`` (the dead-reckoned
    ones, with covariance) in ``windows``, object detections, JCBB association across maps, and
    each detection as an observation from the keyframe (``kf`` (N,) ping indices, ``X_kf`` (N, 3, 3)
    dead-reckoned SE(2) poses) nearest to its crossing ping.

    noise: the detections' :class:`jaxslam.sonar.landmarks.DetectionNoise` for association
    (default one); factor_noise: the one behind the observations' ``sigma`` (default: ``noise``),
    e.g. without the layover term when the factor models the layover. kf_stamp_ns: (N,) the
    keyframes' stamps; given, a detection's keyframe is the one nearest in *time* to its crossing
    ping (keyframes may be denser than pings), else the nearest in ping index. swaths: the
    pings' :class:`jaxslam.sonar.swath.GroundRangeSwaths` when already computed (default:
    :func:`jaxslam.sonar.swath.process_swaths` at ``resolution_m``)."""
    from jaxslam.sonar import geometry, maps, mosaic, swath
    from jaxslam.sonar import landmarks as lmk

    sw = swaths if swaths is not None else swath.process_swaths(pings, resolution_m)[0]
    layers = maps.build_local_maps(sw, poses, mounting, maps.MapConfig(resolution_m=resolution_m), windows=windows)
    _, per_map, accepted = mosaic.associate_map_detections(layers, detector, noise, prob)
    p_s, R_ns = (np.asarray(a) for a in geometry.transducer_poses(poses.p_ned, poses.R_ned_frd, mounting))
    fwd = R_ns[:, :2, 0]
    fwd = fwd / np.linalg.norm(fwd, axis=1, keepdims=True)
    kf = np.asarray(kf)
    rows = []
    for li, det, ids in per_map:
        a, b = layers[li].ping_range
        for j in range(len(det)):
            i = _crossing_ping(det.p_ned[j], p_s, fwd, a, b)
            if kf_stamp_ns is None:
                k = int(np.argmin(np.abs(kf - i)))
            else:
                k = int(np.argmin(np.abs(np.asarray(kf_stamp_ns, np.int64) - int(pings.stamp_ns[i]))))
            Rk, tk = X_kf[k, :2, :2], X_kf[k, :2, 2]
            z = Rk.T @ (det.p_ned[j] - tk)
            G = det.meas_cov[j]
            if factor_noise is not None:
                G = lmk.landmark_covariances(layers[li].map, det.pixel[j : j + 1], np.full(1, factor_noise.sigma_px), factor_noise.range_fraction, factor_noise.layover_m2)[3][0]
            G = Rk.T @ G @ Rk
            sig = np.sqrt(np.diag(G) + sigma_floor_m**2)
            rows.append((i, k, z, sig, int(ids[j]), det.p_ned[j]))
    if not rows:
        z0 = np.zeros((0, 2))
        return MapObservations(np.zeros(0, np.int64), np.zeros(0, np.int64), z0, z0, np.zeros(0, np.int64), z0, len(layers), 0)
    ping, key, z, sig, assoc, p = (np.array([r[c] for r in rows]) for c in range(6))
    return MapObservations(ping.astype(np.int64), key.astype(np.int64), z, sig, assoc.astype(np.int64), p, len(layers), int(accepted))


def true_targets_of(obs: MapObservations, poses_dr: PingPoses, poses_true: PingPoses, targets_ne: np.ndarray, tol_m: float = 1.5) -> np.ndarray:
    """(M,) the true target of each detection (evaluation only): its dead-reckoned position moved
    back to the true frame by the crossing ping's error, nearest target within ``tol_m``, else -1."""
    Xd = slam.se2_from_ned(poses_dr.p_ned[obs.ping], poses_dr.R_ned_frd[obs.ping])
    Xt = slam.se2_from_ned(poses_true.p_ned[obs.ping], poses_true.R_ned_frd[obs.ping])
    T = Xt @ np.linalg.inv(Xd)
    p = np.einsum("mab,mb->ma", T[:, :2, :2], obs.p_ned) + T[:, :2, 2]
    d = np.linalg.norm(p[:, None, :] - np.asarray(targets_ne)[None, :, :2], axis=2)
    best = d.argmin(axis=1)
    return np.where(d[np.arange(best.size), best] < tol_m, best, -1)


def association_quality(assoc: np.ndarray, target: np.ndarray) -> dict:
    """Pairwise precision / recall of the associations (evaluation): a pair of detections is
    associated when both have the same landmark, truly the same when both have the same true
    target (>= 0).  Also ``wrong`` (M,): detections whose landmark's majority target differs from
    theirs (or who see no target)."""
    M = assoc.size
    same_a = assoc[:, None] == assoc[None, :]
    same_t = (target[:, None] == target[None, :]) & (target[:, None] >= 0)
    iu = np.triu_indices(M, 1)
    tp = int(np.sum(same_a[iu] & same_t[iu]))
    fp = int(np.sum(same_a[iu] & ~same_t[iu]))
    fn = int(np.sum(~same_a[iu] & same_t[iu]))
    wrong = np.zeros(M, bool)
    for a in np.unique(assoc):
        m = assoc == a
        t = target[m]
        good = t[t >= 0]
        maj = np.bincount(good).argmax() if good.size else -1
        wrong[m] = (t != maj) | (t < 0)
    return {
        "precision": tp / max(tp + fp, 1),
        "recall": tp / max(tp + fn, 1),
        "pairs_true_positive": tp,
        "pairs_false_positive": fp,
        "pairs_false_negative": fn,
        "wrong": wrong,
    }
