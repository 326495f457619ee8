"""Sonar mounting calibration from re-observed targets (issue 6, part 6; thesis 7.2 + 9).

The mounting (lever arm ``l`` in body FRD and ZYX angles ``rpy`` of ``R_frd_sonar``,
:class:`~jaxslam.sonar.types.SonarMounting`) is fitted jointly with the horizontal positions of
targets seen on several passes, by Levenberg-Marquardt (dense, on the host around a jit-compiled residual and ``jacfwd``) on
whitened range residuals, with 1-sigma from ``(J^T J)^-1`` (Laplace / Cramer-Rao at the optimum).

Observation model
-----------------

An observation is ``(ping i, side sigma, slant range r, target t)``: the leading edge of target
``t``'s highlight on ping ``i``.  A target is a sphere of known radius ``rho_t`` (calibration
spheres are deployed with known size; ``rho_t = 0`` is a point reflector) whose centre stands
``height_t`` above the seabed:

    c_t = [n_t, e_t, D(n_t, e_t) - height_t],       D the seabed depth (NED z; bathymetry grid or flat).

The beam is the thin fan in the sonar ``y-z`` plane (:mod:`jaxslam.sonar.types`), so ping ``i``
sees the slice of the sphere by the plane through the acoustic centre ``p_s`` with normal
``n_x = R_ned_sonar e_x`` (both from :func:`jaxslam.sonar.geometry.transducer_pose`, i.e. from the
trajectory and the mounting).  With ``d = c_t - p_s``, ``u = n_x . d`` (along-track offset of the
centre from the plane) the slice is a circle of radius ``sqrt(rho^2 - u^2)`` about the projected
centre, and the nearest return (the leading edge) is at

    r_pred = sqrt(|d|^2 - u^2) - sqrt(max(rho^2 - u^2, 0)).                                   (C1)

(For a sphere on a heightfield, as in :mod:`jaxslam.sonar.sim`, the nearest point is on the upper
hemisphere whenever the transducer is above the centre, so (C1) is exact.)  The residual is
``(r - r_pred) / sigma_r``; with ``along_sigma_m`` given (point targets, one detection per pass at
the highlight's centre ping) each observation adds ``u / sigma_along``.

Unknowns and observability
--------------------------

``x = [l (3), rpy (3), n_1, e_1, ..., n_T, e_T]``.  Target depths come from the seabed, so the
vertical lever arm is observable (a known bathymetry; with only the sonar's own altimeter the
transducer altitude, not ``l_z``, would be measured).  From range observations on opposite passes:

* ``l_y`` (across track) and ``l_z``: across-track shifts of opposite sign on opposite passes;
  ``l_z`` acts through ``dg/dh = h/g`` and so is separated from ``l_y`` by the spread of ground
  ranges.
* yaw: turns the fan, an along-track shift ``g tan(yaw)`` growing with ground range ``g``.
* ``l_x`` and pitch: ``l_x`` shifts every return along track, pitch by ``h tan(pitch)``; only
  ``l_x + h pitch`` is observable at one altitude ``h``, both with passes at two altitudes.
* roll is **never** observable from ranges: it turns the fan inside its own plane, which moves
  no return (only the beam pattern, i.e. intensities: :func:`roll_from_overlap`, the same seabed
  seen on several passes, and :func:`roll_from_beam_pattern`, the two channels of each ping).

The fit carries a weak Gaussian prior on the mounting (``prior_sigma``, default 1 m and 10 deg
about the initial guess) so that unobservable directions stay put; a component is reported
``observable`` when the data shrink its sigma below ``observable_ratio`` (0.1) of the prior's.
``null_directions`` lists the near-null eigenvectors of the prior-free Schur-complement
information of the mounting (targets marginalised): the combinations the data cannot see.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Optional, Union

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam.sonar import geometry
from jaxslam.sonar.geometry import Bathymetry
from jaxslam.sonar.types import PingPoses, SonarMounting

__all__ = [
    "MOUNTING_NAMES",
    "TargetObservations",
    "predicted_range",
    "calibrate_mounting",
    "EdgeDetector",
    "observe_targets",
    "merge_landmarks",
    "calibrate_surveys",
    "roll_from_beam_pattern",
    "roll_from_overlap",
]

MOUNTING_NAMES = ("lever_x", "lever_y", "lever_z", "roll", "pitch", "yaw")
"""Order of the six mounting parameters (m, m, m, rad, rad, rad)."""


@dataclasses.dataclass(frozen=True)
class TargetObservations:
    """Re-observed targets (N observations of T targets).

    ping: (N,) int, index into the :class:`~jaxslam.sonar.types.PingPoses` given with them.
    side: (N,) float, +1 starboard, -1 port.
    slant_range_m: (N,) m, slant range of the target's leading edge.
    target: (N,) int in ``[0, T)``, the association (which target).
    radius_m: (T,) m, sphere radius (0 for a point reflector).
    height_m: (T,) m, height of the sphere centre above the seabed.
    sigma_m: range noise (m), scalar or (N,).
    """

    ping: np.ndarray
    side: np.ndarray
    slant_range_m: np.ndarray
    target: np.ndarray
    radius_m: np.ndarray
    height_m: np.ndarray
    sigma_m: Union[float, np.ndarray] = 0.02

    def __post_init__(self):
        n = np.shape(self.ping)[0]
        for k in ("side", "slant_range_m", "target"):
            if np.shape(getattr(self, k)) != (n,):
                raise ValueError(f"target observations: {k} must have shape ({n},), got {np.shape(getattr(self, k))}")
        if np.shape(self.radius_m) != np.shape(self.height_m):
            raise ValueError("target observations: radius_m and height_m must have one entry per target")

    @property
    def n_targets(self) -> int:
        return int(np.shape(self.radius_m)[0])


def _seabed_jax(seabed):
    """A :class:`Bathymetry` of float64 JAX arrays, or the flat depth as a float64 scalar."""
    if isinstance(seabed, Bathymetry):
        return Bathymetry(*(jnp.asarray(a, jnp.float64) for a in seabed))
    return jnp.float64(seabed)


def _depth(seabed, ne):
    if isinstance(seabed, Bathymetry):
        return geometry.seabed_depth(seabed, ne)[0]
    return jnp.asarray(seabed, jnp.float64)


def predicted_range(p_ned, R_ned_frd, lever, rpy, centre_ned, radius):
    """Eq. (C1) for one ping and one sphere: ``(r_pred, u)`` (m): leading-edge slant range and
    along-track offset of the centre from the fan plane.  Differentiable in every argument."""
    p_s, R_ns = geometry.transducer_pose(p_ned, R_ned_frd, lever, rpy)
    d = centre_ned - p_s
    u = jnp.dot(R_ns[:, 0], d)
    din2 = jnp.maximum(jnp.dot(d, d) - u * u, 1e-12)
    q = radius * radius - u * u
    pos = q > 0.0
    slice_r = jnp.where(pos, jnp.sqrt(jnp.where(pos, q, 1.0)), 0.0)
    return jnp.sqrt(din2) - slice_r, u


_SIGMA_ALONG = 0.02  # m, along-track uncertainty of a ping's fan position (pose jitter, beam width)


def _residuals(x, args):
    p, R, ping, tgt, r_obs, w_r, radius, height, seabed, w_u, prior_mean, prior_w, u_off = args
    lever, rpy = x[:3], x[3:6]
    ne = x[6:].reshape(-1, 2)
    depth = jax.vmap(lambda q: _depth(seabed, q))(ne)
    centres = jnp.concatenate([ne, (depth - height)[:, None]], axis=1)
    rp, u = jax.vmap(predicted_range, in_axes=(0, 0, None, None, 0, 0))(p[ping], R[ping], lever, rpy, centres[tgt], radius[tgt])
    # errors in variables: the ping's along-track position is uncertain by _SIGMA_ALONG, which
    # adds (dr/du)^2 sigma_u^2 to the range variance; dr/du = u / sqrt(rho^2 - u^2) grows without
    # bound at the slice's edge, so this also keeps the whitened Jacobian bounded there
    rad = radius[tgt]
    q = jnp.maximum(rad * rad - u * u, 1e-6 * rad * rad + 1e-12)
    slope2 = jax.lax.stop_gradient(jnp.where(rad > 0, u * u / q, 0.0))
    w_eff = 1.0 / jnp.sqrt(1.0 / (w_r * w_r) + slope2 * _SIGMA_ALONG**2)
    res = [(r_obs - rp) * w_eff, (u + u_off) * w_u, (x[:6] - prior_mean) * prior_w]
    return jnp.concatenate(res)


@jax.jit
def _res_jac(x, args):
    return _residuals(x, args), jax.jacfwd(_residuals)(x, args)


def _levenberg_marquardt(x, args, max_steps: int, tol: float = 1e-10):
    """Levenberg-Marquardt (Marquardt's diagonal scaling, lambda x10 / x0.1) on the host around
    the jit-compiled residual + Jacobian; returns ``(x, steps, converged)``."""
    r, J = (np.asarray(a) for a in _res_jac(jnp.asarray(x), args))
    cost, lam = float(r @ r), 1e-3
    for step in range(1, max_steps + 1):
        H, g = J.T @ J, J.T @ r
        D = np.diag(np.maximum(np.diag(H), 1e-12))
        retries = 0
        while True:
            dx = -np.linalg.solve(H + lam * D, g)
            r1, J1 = (np.asarray(a) for a in _res_jac(jnp.asarray(x + dx), args))
            c1 = float(r1 @ r1)
            if c1 <= cost:
                break
            lam *= 10.0
            retries += 1
            if lam > 1e12:
                return x, step, False
        x, r, J, lam = x + dx, r1, J1, max(lam * 0.1, 1e-12)
        # converged when a plain (not lambda-inflated) step no longer lowers the cost
        done = (retries == 0 and cost - c1 <= tol * max(cost, 1e-300)) or np.max(np.abs(dx)) < 1e-12
        cost = c1
        if done:
            return x, step, True
    return x, max_steps, False


def calibrate_mounting(
    poses: PingPoses,
    observations: TargetObservations,
    seabed: Union[float, Bathymetry],
    initial: SonarMounting = SonarMounting(),
    *,
    initial_targets_ne: Optional[np.ndarray] = None,
    along_sigma_m: Optional[float] = None,
    prior_sigma: tuple = (1.0, 1.0, 1.0, np.radians(10.0), np.radians(10.0), np.radians(10.0)),
    observable_ratio: float = 0.1,
    reject_sigma: float = 4.0,
    max_steps: int = 200,
) -> dict:
    """Fit the sonar mounting (and the targets' horizontal positions) to re-observed targets.

    poses: vehicle poses of the pings the observations index (the trajectory, taken as exact);
    seabed: flat NED seabed depth (m) or a :class:`~jaxslam.sonar.geometry.Bathymetry`;
    initial: initial mounting (also the prior mean); initial_targets_ne: (T, 2) initial target
    positions (default: each target reprojected on the flat seabed from its first observation
    with the initial mounting).

    Returns a dict (the shape ``jaxslam calibrate --what sonar-mounting`` reports):
    ``mounting`` (:class:`SonarMounting`), ``values`` / ``sigma`` / ``observable`` (dicts keyed by
    :data:`MOUNTING_NAMES`; m and rad), ``covariance`` (6, 6), ``targets_ne`` (T, 2) and
    ``targets_sigma`` (T, 2), ``null_directions`` (k, 6), ``chi2`` / ``dof`` of the range
    residuals, ``rms_residual_m``, ``n_observations`` / ``n_rejected`` (range residuals beyond
    ``reject_sigma`` after the first fit, dropped and refitted), ``iterations`` and ``result``.
    """
    obs = observations
    P = np.asarray(poses.p_ned, np.float64)
    R = np.asarray(poses.R_ned_frd, np.float64)
    ping = np.asarray(obs.ping, np.int64)
    tgt = np.asarray(obs.target, np.int64)
    n_obs, T = ping.size, obs.n_targets
    if n_obs == 0 or ping.min() < 0 or ping.max() >= P.shape[0]:
        raise ValueError(f"target observations: ping indices must lie in [0, {P.shape[0]}), {n_obs} observations")
    if tgt.min() < 0 or tgt.max() >= T or np.unique(tgt).size != T:
        raise ValueError(f"target observations: every target in [0, {T}) needs at least one observation")
    sig = np.broadcast_to(np.asarray(obs.sigma_m, np.float64), (n_obs,))
    lever0 = np.asarray(initial.lever_arm_frd, np.float64)
    rpy0 = np.asarray(initial.rpy_rad, np.float64)
    prior_mean = np.concatenate([lever0, rpy0])
    prior_w = 1.0 / np.asarray(prior_sigma, np.float64)
    if initial_targets_ne is None:
        initial_targets_ne = _initial_targets(P, R, ping, tgt, obs, lever0, rpy0, seabed, T)
    x0 = np.concatenate([prior_mean, np.asarray(initial_targets_ne, np.float64).reshape(-1)])
    seabed_j = _seabed_jax(seabed)
    w_u = np.zeros(n_obs) if along_sigma_m is None else np.full(n_obs, 1.0 / float(along_sigma_m))
    args = (jnp.asarray(P), jnp.asarray(R), jnp.asarray(ping), jnp.asarray(tgt), jnp.asarray(obs.slant_range_m, jnp.float64),
            jnp.asarray(1.0 / sig), jnp.asarray(obs.radius_m, jnp.float64), jnp.asarray(obs.height_m, jnp.float64),
            seabed_j, jnp.asarray(w_u), jnp.asarray(prior_mean), jnp.asarray(prior_w), jnp.zeros(n_obs))  # fmt: skip
    # stage 1: along-track pseudo-observations pull every target into its fan slices: on each
    # pass (a run of pings seeing one target) the leading-edge range is ~ a parabola in the ping
    # index with its vertex where the fan passes the centre (u = 0), so the pseudo-residual
    # ``u_k + (i_k - i_vertex) ds_k`` (ds the ping spacing) is ~0.  Without them a target
    # initialised more than rho away along track sits on the flat part of (C1).
    u_w, u_off = _vertex_pseudo_observations(P, ping, tgt, np.asarray(obs.slant_range_m, np.float64), along_sigma_m)
    args1 = args[:9] + (jnp.asarray(u_w),) + args[10:]
    x, steps0, _ = _levenberg_marquardt(x0, _with_u_offset(args1, u_off), max_steps)
    # stage 2: the model itself (plus the along-track term for point targets when asked)
    x, steps, ok = _levenberg_marquardt(x, args, max_steps)
    # stage 3: observations with a whitened range residual beyond ``reject_sigma`` (detector
    # outliers: an early trigger on bright seabed) get zero weight (counted), then refit
    r = np.asarray(_res_jac(jnp.asarray(x), args)[0])[:n_obs]
    bad = np.abs(r) > reject_sigma
    if bad.any():
        args = args[:5] + (jnp.asarray(np.where(bad, 0.0, 1.0 / sig)),) + args[6:]
        x, s3, ok = _levenberg_marquardt(x, args, max_steps)
        steps += s3
    r, J = (np.asarray(a) for a in _res_jac(jnp.asarray(x), args))
    keep = np.concatenate([~bad, np.ones(r.size - n_obs, bool)])
    r, J = r[keep], J[keep]
    H = J.T @ J
    cov = np.linalg.inv(H)
    sigma = np.sqrt(np.diag(cov))
    m_sigma = sigma[:6]
    # prior-free information of the mounting with the targets marginalised (Schur complement)
    Jd = J[: -6]
    Hd = Jd.T @ Jd
    Hmm, Hmt, Htt = Hd[:6, :6], Hd[:6, 6:], Hd[6:, 6:]
    S = Hmm - Hmt @ np.linalg.solve(Htt, Hmt.T)
    scale = np.asarray(prior_sigma, np.float64)  # compare in units of the prior's spread
    ev, evec = np.linalg.eigh(scale[:, None] * S * scale[None, :])
    null = evec[:, ev < 1.0 / observable_ratio**2].T
    null = null / scale[None, :]
    null = null / np.linalg.norm(null, axis=1, keepdims=True) if null.size else null.reshape(0, 6)
    n_used = int(np.sum(~bad))
    r_range = r[:n_used]
    observable = m_sigma < observable_ratio * np.asarray(prior_sigma, np.float64)
    return {
        "mounting": SonarMounting(x[:3].copy(), x[3:6].copy()),
        "values": dict(zip(MOUNTING_NAMES, map(float, x[:6]))),
        "sigma": dict(zip(MOUNTING_NAMES, map(float, m_sigma))),
        "observable": dict(zip(MOUNTING_NAMES, map(bool, observable))),
        "covariance": cov[:6, :6],
        "targets_ne": x[6:].reshape(T, 2),
        "targets_sigma": sigma[6:].reshape(T, 2),
        "null_directions": null,
        "chi2": float(np.sum(r[: -6] ** 2)),
        "dof": int(r.size - 6 - x.size),
        "rms_residual_m": float(np.sqrt(np.mean((r_range * sig[~bad]) ** 2))),
        "n_observations": n_obs,
        "n_rejected": int(bad.sum()),
        "iterations": int(steps0 + steps),
        "result": "converged" if ok else "max_iterations",
    }


def _with_u_offset(args, u_off):
    return args[:12] + (jnp.asarray(u_off),)


def _vertex_pseudo_observations(P, ping, tgt, r, along_sigma_m, sigma_u: float = 0.1, max_gap: int = 3):
    """Stage-1 along-track weights (N,) and offsets (N,) (``(i_k - i_vertex) ds_k``, m) from a
    parabola fitted to the ranges of each pass; passes of fewer than 3 pings, or without a
    minimum, fall back to the pass's middle ping."""
    w = np.zeros(ping.size)
    off = np.zeros(ping.size)
    ds_all = np.linalg.norm(np.diff(P, axis=0), axis=1)
    ds_all = np.append(ds_all, ds_all[-1] if ds_all.size else 0.0)
    for t in np.unique(tgt):  # loops over targets and passes (tens), not pings
        k = np.nonzero(tgt == t)[0]
        k = k[np.argsort(ping[k])]
        runs = np.split(k, np.nonzero(np.diff(ping[k]) > max_gap)[0] + 1)
        for run in runs:
            i = ping[run].astype(np.float64)
            iv = 0.5 * (i.min() + i.max())
            if run.size >= 3:
                c2, c1, _ = np.polyfit(i - iv, r[run], 2)
                if c2 > 0 and abs(-c1 / (2 * c2)) <= 0.5 * (i.max() - i.min()):
                    iv = iv - c1 / (2 * c2)
            off[run] = (i - iv) * ds_all[ping[run]]
            w[run] = 1.0 / sigma_u
    if along_sigma_m is not None:  # point targets: one detection per pass, at its centre ping
        w = np.full(ping.size, 1.0 / float(along_sigma_m))
        off = np.zeros(ping.size)
    return w, off


@jax.jit
def _reproject_flat(p, R, lever, rpy, r, side, height, seabed):
    def one(p, R, r, side, height):
        p_s, R_ns = geometry.transducer_pose(p, R, lever, rpy)
        ret = geometry.flat_return(r, p_s, R_ns, side, _depth(seabed, p_s[:2]) - height)
        return ret.points_ned[:2]

    return jax.vmap(one)(p, R, r, side, height)


def _initial_targets(P, R, ping, tgt, obs, lever, rpy, seabed, T):
    """(T, 2) flat-seabed reprojection (eq. G2, seabed depth under the transducer) of each
    target's shortest-range observation, range to the centre ``r + rho``."""
    r_obs = np.asarray(obs.slant_range_m, np.float64)
    k = np.array([np.nonzero(tgt == t)[0][np.argmin(r_obs[tgt == t])] for t in range(T)])
    seabed_j = _seabed_jax(seabed)
    ne = _reproject_flat(
        jnp.asarray(P[ping[k]]), jnp.asarray(R[ping[k]]), jnp.asarray(lever), jnp.asarray(rpy),
        jnp.asarray(r_obs[k] + np.asarray(obs.radius_m, np.float64)), jnp.asarray(np.asarray(obs.side, np.float64)[k]),
        jnp.asarray(np.asarray(obs.height_m, np.float64)), seabed_j,
    )  # fmt: skip
    return np.asarray(ne)


# ----------------------------------------------------------- observations from the pings


@dataclasses.dataclass(frozen=True)
class EdgeDetector:
    """Leading-edge detection of a target's highlight in the raw pings (:func:`observe_targets`).

    For a target predicted (eq. C1, initial mounting, landmark position) at slant range ``r_p``
    and along-track offset ``u`` on a ping, the ping is searched when ``|u| < rho + gate_along_m``;
    the gate is ``r_p +- gate_range_m`` on the side the target is on.  The background is the
    median of the ``background_m`` of samples just before the gate and the gate itself (the
highlight and shadow are a small part of it); the leading edge is the first
    sample of the gate that starts a run of ``consecutive`` samples above ``threshold`` times the
    background, taken at that sample's near edge (``j dr``).  The observation's range sigma is
    ``hypot(range_sigma_m, dr / sqrt(12))`` (detector jitter and quantisation)."""

    gate_range_m: float = 1.0
    gate_along_m: float = 1.0
    background_m: float = 1.0
    threshold: float = 4.0
    consecutive: int = 2
    range_sigma_m: float = 0.02


_predict_grid = jax.jit(
    jax.vmap(jax.vmap(predicted_range, in_axes=(0, 0, None, None, None, None)), in_axes=(None, None, None, None, 0, 0))
)


def _target_centres(targets_ne, height_m, seabed) -> np.ndarray:
    seabed_j = _seabed_jax(seabed)
    ne = jnp.asarray(targets_ne, jnp.float64).reshape(-1, 2)
    depth = jax.vmap(lambda q: _depth(seabed_j, q))(ne)
    return np.asarray(jnp.concatenate([ne, (depth - jnp.asarray(height_m, jnp.float64))[:, None]], axis=1))


def observe_targets(
    pings,
    poses: PingPoses,
    targets_ne: np.ndarray,
    radius_m: np.ndarray,
    height_m: np.ndarray,
    seabed: Union[float, Bathymetry],
    mounting: SonarMounting = SonarMounting(),
    detector: EdgeDetector = EdgeDetector(),
    first_return_m: Optional[np.ndarray] = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Leading edges of T targets in the raw pings (:class:`EdgeDetector`), gated with the
    geometry predicted from the initial ``mounting`` and the approximate ``targets_ne`` (T, 2)
    (e.g. landmark positions from the local maps).  Only the association comes from the
    prediction; the range is measured on the echo.

    pings: :class:`~jaxslam.sonar.types.SideScanPings` (P pings) with ``poses`` at their stamps;
    first_return_m: (P, 2) first bottom return per channel (default: bottom tracking of the
    pings, :func:`jaxslam.sonar.swath.track_bottom`); gates whose background window would reach
    into the water column are skipped.  Returns ``(ping, side, slant_range_m, target, sigma_m)`` arrays of the N observations."""
    P = np.asarray(poses.p_ned, np.float64)
    R = np.asarray(poses.R_ned_frd, np.float64)
    if P.shape[0] != pings.n_pings:
        raise ValueError(f"{pings.source or 'pings'}: {pings.n_pings} pings but {P.shape[0]} poses")
    radius = np.asarray(radius_m, np.float64).reshape(-1)
    centres = _target_centres(targets_ne, height_m, seabed)
    lever = jnp.asarray(mounting.lever_arm_frd, jnp.float64)
    rpy = jnp.asarray(mounting.rpy_rad, jnp.float64)
    rp, u = (np.asarray(a) for a in _predict_grid(jnp.asarray(P), jnp.asarray(R), lever, rpy, jnp.asarray(centres), jnp.asarray(radius)))
    p_s, R_ns = (np.asarray(a) for a in geometry.transducer_poses(P, R, (lever, rpy)))
    # side: sign of the centre's sonar-frame y (T, P)
    y_s = np.einsum("pj,tpj->tp", R_ns[:, :, 1], centres[:, None, :] - p_s[None])
    S = pings.port.shape[1]
    dr = np.asarray(pings.slant_range_m, np.float64) / S  # (P,) sample spacing
    if first_return_m is None:
        from jaxslam.sonar.swath import track_bottom

        first_return_m = track_bottom(pings).first_return_m
    first = np.asarray(first_return_m, np.float64)
    det = detector
    rows = []
    for t, i in zip(*np.nonzero(np.abs(u) < radius[:, None] + det.gate_along_m)):
        side = 1.0 if y_s[t, i] > 0 else -1.0
        e = np.asarray(pings.starboard[i] if side > 0 else pings.port[i], np.float64)
        j0 = int(np.floor((rp[t, i] - det.gate_range_m) / dr[i]))
        j1 = int(np.ceil((rp[t, i] + det.gate_range_m) / dr[i]))
        b0 = j0 - max(1, int(round(det.background_m / dr[i])))
        # the background window must be seabed: a gate reaching into the water column (a target
        # near nadir) would compare the highlight with the dark water and trigger on the bottom
        fr = first[i, 1 if side > 0 else 0]
        if not np.isfinite(fr) or b0 * dr[i] < fr or j1 + det.consecutive > S:
            continue
        bg = float(np.median(e[b0:j1]))
        if not (bg > 0.0 and np.isfinite(bg)):
            continue
        above = e[j0 : j1 + det.consecutive] > det.threshold * bg
        run = np.ones(j1 - j0, bool)
        for k in range(det.consecutive):
            run &= above[k : k + j1 - j0]
        hit = np.nonzero(run)[0]
        if hit.size == 0:
            continue
        rows.append((i, side, (j0 + hit[0]) * dr[i], t, float(np.hypot(det.range_sigma_m, dr[i] / np.sqrt(12.0)))))
    if not rows:
        z = np.zeros(0)
        return z.astype(np.int64), z, z, z.astype(np.int64), z
    a = np.array(rows)
    return a[:, 0].astype(np.int64), a[:, 1], a[:, 2], a[:, 3].astype(np.int64), a[:, 4]


def merge_landmarks(positions: list[np.ndarray], merge_radius_m: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """Greedy clustering of landmark positions of several surveys (each (K_s, 2) north, east):
    a position within ``merge_radius_m`` of a cluster's mean joins it.  Returns ``(centres (C, 2),
    counts (C,))`` (how many landmarks each cluster holds)."""
    centres: list[np.ndarray] = []
    members: list[list[np.ndarray]] = []
    for pos in positions:
        for p in np.asarray(pos, np.float64).reshape(-1, 2):
            if centres:
                d = np.linalg.norm(np.stack(centres) - p, axis=1)
                k = int(d.argmin())
                if d[k] < merge_radius_m:
                    members[k].append(p)
                    centres[k] = np.mean(members[k], axis=0)
                    continue
            centres.append(p.copy())
            members.append([p])
    if not centres:
        return np.zeros((0, 2)), np.zeros(0, np.int64)
    return np.stack(centres), np.array([len(m) for m in members], np.int64)


ROLL_METHODS = ("intensity", "overlap", "beam_pattern", "keep")


def _roll_from_intensity(method: str, surveys, mounting, seabed, bottoms) -> dict:
    """The roll estimate :func:`calibrate_surveys` puts in its prior: ``"overlap"``
    (:func:`roll_from_overlap` over all surveys), ``"beam_pattern"`` (:func:`roll_from_beam_pattern`
    per survey) or ``"intensity"``: every observable one of these, combined by inverse variance
    (their noises are nearly independent: speckle in the overlap, the seabed texture in the
    beam-pattern ratio; where the passes overlap the overlap estimate carries almost all the
    weight). Returns ``{"method", "roll", "sigma", "observable", "overlap", "beam_pattern"}``
    (``overlap``: its result or None; ``beam_pattern``: the per-survey results or None)."""
    info = {"overlap": None, "beam_pattern": None}
    est = []
    if method in ("intensity", "overlap"):
        info["overlap"] = roll_from_overlap(surveys, mounting, seabed, bottoms)
        est.append(("overlap", info["overlap"]))
    if method in ("intensity", "beam_pattern"):
        info["beam_pattern"] = [roll_from_beam_pattern(pg, po, mounting, seabed, bt) for (pg, po), bt in zip(surveys, bottoms)]
        est += [("beam_pattern", e) for e in info["beam_pattern"]]
    good = [(m, e) for m, e in est if e["observable"] and np.isfinite(e["sigma"]) and e["sigma"] > 0]
    if not good:
        return {**info, "method": method, "roll": float("nan"), "sigma": float("nan"), "observable": False}
    w = np.array([1.0 / e["sigma"] ** 2 for _, e in good])
    r_hat = float(np.sum(w * np.array([e["roll"] for _, e in good])) / w.sum())
    used = "+".join(dict.fromkeys(m for m, _ in good))
    return {**info, "method": used, "roll": r_hat, "sigma": float(1.0 / np.sqrt(w.sum())), "observable": True}


def calibrate_surveys(
    surveys: list,
    seabed: Union[float, Bathymetry],
    initial: SonarMounting = SonarMounting(),
    *,
    radius_m: float = 0.0,
    height_m: Optional[float] = None,
    resolution_m: float = 0.05,
    window_pings: int = 120,
    detector: EdgeDetector = EdgeDetector(),
    merge_radius_m: float = 1.5,
    min_observations: int = 8,
    min_passes: int = 2,
    target_chi2_ratio: float = 4.0,
    rounds: int = 2,
    roll: str = "intensity",
    progress=None,
    **calibrate_kw,
) -> dict:
    """Sonar mounting from the surveys alone (issue 6, part 6): detections -> associations ->
    re-observations -> :func:`calibrate_mounting`, in ``rounds`` rounds.

    Each round, with the current mounting (``initial`` in the first):

    1. every survey ``(pings, poses)`` is turned into local maps
       (:func:`jaxslam.sonar.swath.process_swaths`, :func:`jaxslam.sonar.maps.build_local_maps`)
       and its object landmarks detected and associated across its maps (JCBB,
       :func:`jaxslam.sonar.mosaic.collect_landmarks`);
    2. the landmarks of all surveys are merged (:func:`merge_landmarks`): one target per cluster;
    3. each target's leading edges are measured in the raw pings (:func:`observe_targets`, gated
       by the current mounting); targets with fewer than ``min_observations`` observations or
       seen on fewer than ``min_passes`` passes (runs of consecutive pings) are dropped;
    4. the mounting and the target positions are fitted; while the worst target's mean squared
       whitened range residual exceeds ``target_chi2_ratio`` (not a compact object of radius
       ``radius_m``: a seabed patch, two objects merged, a wrong association) it is dropped and
       the fit repeated.

    The first round's mounting can be off by what the initial error does to the gates and the
    landmark positions; the second round re-detects with the corrected mounting (sharper maps,
    landmarks where the objects are, gates around the right ranges) and refits from there.  The
    fit's prior stays centred on ``initial`` (:func:`calibrate_mounting`), so the roll, which the
    ranges cannot see, keeps its initial value unless the intensities give it (``roll``, one of
    :data:`ROLL_METHODS`: ``"intensity"`` (default) combines :func:`roll_from_overlap`, the same
    seabed seen on different passes, with :func:`roll_from_beam_pattern` per
    survey, by inverse variance; ``"overlap"`` / ``"beam_pattern"`` use one; ``"keep"`` none),
    estimated at the start of the last round with the lever arm, pitch and yaw of the round
    before: then the roll's prior is that estimate with its 1-sigma (reported under
    ``roll_from_intensity``; ``observable["roll"]`` when that sigma is below ``observable_ratio`` x
    10 deg).

    Targets are spheres of ``radius_m`` (calibration spheres; 0: point reflectors) whose centre
    stands ``height_m`` (default ``radius_m``) above the seabed.  ``progress`` (optional) is
    called with a short message per stage.  Returns the dict of :func:`calibrate_mounting` plus
    ``targets_used``, ``targets_dropped`` (position -> reason), ``landmarks_per_survey``,
    ``target_mean_sq_residual``, ``rounds`` and ``roll_from_intensity`` (:func:`_roll_from_intensity`;
    None with ``roll="keep"``)."""
    from jaxslam.sonar import maps as maps_mod
    from jaxslam.sonar import mosaic, swath

    if roll not in ROLL_METHODS:
        raise ValueError(f"roll: one of {ROLL_METHODS}, got {roll!r}")
    if not surveys:
        raise ValueError("sonar mounting calibration: no survey given")
    height = float(radius_m if height_m is None else height_m)
    swaths, bottoms = [], []
    for pings, _ in surveys:
        sw, bt = swath.process_swaths(pings, resolution_m)
        swaths.append(sw)
        bottoms.append(bt.first_return_m)
    first = surveys[0][1]
    offsets = np.cumsum([0] + [pg.n_pings for pg, _ in surveys])
    poses_all = PingPoses(
        np.arange(offsets[-1]), first.origin_lla,
        np.concatenate([np.asarray(p.p_ned, np.float64) for _, p in surveys]),
        np.concatenate([np.asarray(p.R_ned_frd, np.float64) for _, p in surveys]),
    )  # fmt: skip
    prior = dict(calibrate_kw)
    current = initial
    say = progress or (lambda msg: None)
    roll_info = None
    for rnd in range(rounds):
        if roll != "keep" and rnd == rounds - 1:
            # with the lever arm, pitch and yaw of the previous round (the depressions depend on them)
            roll_info = _roll_from_intensity(roll, surveys, current, seabed, bottoms)
            if roll_info["observable"]:
                r_hat, r_sig = roll_info["roll"], roll_info["sigma"]
                ps = list(prior.get("prior_sigma", (1.0, 1.0, 1.0, np.radians(10.0), np.radians(10.0), np.radians(10.0))))
                ps[3] = min(ps[3], r_sig)
                prior["prior_sigma"] = tuple(ps)
                rpy = np.asarray(initial.rpy_rad, np.float64).copy()
                rpy[0] = r_hat
                initial = SonarMounting(np.asarray(initial.lever_arm_frd, np.float64), rpy)
                current = SonarMounting(np.asarray(current.lever_arm_frd, np.float64), np.r_[r_hat, np.asarray(current.rpy_rad)[1:]])
                say(f"roll from the intensities ({roll_info['method']}): {np.degrees(r_hat):.3f} deg (1-sigma {np.degrees(r_sig):.3f})")
        per_survey, landmark_pos = [], []
        for sw, (pings, poses) in zip(swaths, surveys):
            layers = maps_mod.build_local_maps(sw, poses, current, maps_mod.MapConfig(resolution_m=resolution_m, window_pings=window_pings))
            found, _ = mosaic.collect_landmarks(layers)
            landmark_pos.append(np.array([f.p_ned for f in found]).reshape(-1, 2))
            per_survey.append(len(found))
        centres, _ = merge_landmarks(landmark_pos, merge_radius_m)
        say(f"round {rnd + 1}: {sum(per_survey)} landmarks, {centres.shape[0]} targets")
        if centres.shape[0] == 0:
            raise ValueError("sonar mounting calibration: no landmark was detected in the surveys")
        T = centres.shape[0]
        cols = [[] for _ in range(5)]
        for k, (pings, poses) in enumerate(surveys):
            got = observe_targets(pings, poses, centres, np.full(T, radius_m), np.full(T, height), seabed, current, detector, bottoms[k])
            got = (got[0] + offsets[k],) + got[1:]
            for c, v in zip(cols, got):
                c.append(v)
        ping, side, r, tgt, sig = (np.concatenate(c) for c in cols)
        dropped, keep_t = {}, []
        for t in range(T):
            pt = np.sort(ping[tgt == t])
            passes = 0 if pt.size == 0 else 1 + int(np.sum(np.diff(pt) > 3))
            if pt.size < min_observations:
                dropped[t] = f"{pt.size} observations (< {min_observations})"
            elif passes < min_passes:
                dropped[t] = f"seen on {passes} pass(es) (< {min_passes})"
            else:
                keep_t.append(t)
        if not keep_t:
            raise ValueError(f"sonar mounting calibration: no target was re-observed well enough ({dropped})")

        def fit(targets):
            sel = np.isin(tgt, targets)
            index = {t: k for k, t in enumerate(targets)}
            obs = TargetObservations(
                ping[sel], side[sel], r[sel], np.array([index[t] for t in tgt[sel]], np.int64),
                np.full(len(targets), radius_m), np.full(len(targets), height), sig[sel],
            )  # fmt: skip
            o = calibrate_mounting(poses_all, obs, seabed, initial, initial_targets_ne=centres[targets], **prior)
            return o, _target_residuals(poses_all, obs, seabed, o)

        out, msr = fit(keep_t)
        while len(keep_t) > 2 and msr.max() > target_chi2_ratio:
            worst = int(np.argmax(msr))
            dropped[keep_t[worst]] = f"mean squared whitened residual {msr[worst]:.1f} (> {target_chi2_ratio})"
            keep_t = keep_t[:worst] + keep_t[worst + 1 :]
            out, msr = fit(keep_t)
        current = out["mounting"]
        say(f"round {rnd + 1}: {len(keep_t)} targets used, {out['n_observations']} observations")
    out = dict(out)
    out["targets_used"] = len(keep_t)
    out["targets_dropped"] = {f"{centres[t][0]:.2f},{centres[t][1]:.2f}": why for t, why in dropped.items()}
    out["landmarks_per_survey"] = per_survey
    out["target_mean_sq_residual"] = [float(m) for m in msr]
    out["rounds"] = int(rounds)
    out["roll_from_intensity"] = roll_info
    if roll_info is not None and roll_info["observable"]:
        ratio = calibrate_kw.get("observable_ratio", 0.1)
        out["observable"] = {**out["observable"], "roll": bool(roll_info["sigma"] < ratio * np.radians(10.0))}
    return out


def _target_residuals(poses, obs, seabed, out) -> np.ndarray:
    """(T,) mean squared whitened range residual of each target at the fitted mounting."""
    m = out["mounting"]
    T = obs.n_targets
    centres = _target_centres(out["targets_ne"], obs.height_m, seabed)
    P = jnp.asarray(np.asarray(poses.p_ned, np.float64)[obs.ping])
    R = jnp.asarray(np.asarray(poses.R_ned_frd, np.float64)[obs.ping])
    f = jax.vmap(predicted_range, in_axes=(0, 0, None, None, 0, 0))
    rp, _ = f(P, R, jnp.asarray(m.lever_arm_frd), jnp.asarray(m.rpy_rad), jnp.asarray(centres[obs.target]), jnp.asarray(np.asarray(obs.radius_m)[obs.target]))
    w = (np.asarray(obs.slant_range_m) - np.asarray(rp)) / np.broadcast_to(np.asarray(obs.sigma_m, np.float64), obs.ping.shape)
    w = np.minimum(w * w, 25.0)  # outliers the fit rejected count as 5 sigma, not more
    return np.array([np.mean(w[obs.target == t]) for t in range(T)])


# ------------------------------------------------------------ roll from the intensities


def _channel_bins(pings, poses: PingPoses, mounting: SonarMounting, seabed, first_return_m, n_bins: int):
    """Each ping's channels averaged in ``n_bins`` slant-range bins, the same ranges on both sides,
    from just beyond the later first return to the maximum range; every bin georeferenced on
    ``seabed`` (a :class:`~jaxslam.sonar.geometry.Bathymetry`, a flat NED depth, or None: flat at
    the first-return altitude under each ping) with the mounting's lever arm, pitch and yaw and
    *zero* roll (the roll is what the callers estimate).

    Returns ``(bins, phi)``: ``bins[side]`` for ``"starboard"`` / ``"port"`` holds (P, n_bins)
    arrays ``I`` (mean linear intensity), ``cnt`` (samples averaged), ``a`` (sonar-frame
    depression, rad, NaN where the bin has no seabed return), ``cos_psi`` (Lambert incidence on
    the seabed's profile in the beam plane), ``r`` (bin-centre slant range, m) and ``points``
    (P, n_bins, 3) NED; ``phi`` (P,) is the sonar ``y`` axis below horizontal (rad)."""
    from jaxslam.sonar.swath import _check_pings, track_bottom

    _check_pings(pings)  # positive finite slant ranges, finite intensities (else InputError)
    P = np.asarray(poses.p_ned, np.float64)
    R = np.asarray(poses.R_ned_frd, np.float64)
    if first_return_m is None:
        first_return_m = track_bottom(pings).first_return_m
    fr = np.asarray(first_return_m, np.float64)
    rpy0 = np.array([0.0, mounting.rpy_rad[1], mounting.rpy_rad[2]], np.float64)
    p_s, R_ns = (np.asarray(a) for a in geometry.transducer_poses(P, R, (jnp.asarray(mounting.lever_arm_frd, jnp.float64), jnp.asarray(rpy0))))
    phi = np.arcsin(np.clip(R_ns[:, 2, 1], -1.0, 1.0))
    Pn, S = pings.port.shape
    rmax = np.asarray(pings.slant_range_m, np.float64)
    fr_max = np.nanmax(fr, axis=1)
    f = (np.arange(n_bins) + 0.5) / n_bins
    r0 = np.where(np.isfinite(fr_max), 1.05 * fr_max, rmax)
    rb = r0[:, None] + f[None, :] * (rmax - r0)[:, None]  # (P, n_bins) bin centres
    half = (0.5 * (rmax - r0) / n_bins)[:, None]
    # bin b holds the samples j with |(j + 0.5) dr - rb| <= half: a contiguous run [j0, j1], so
    # its sum is a difference of the channel's cumulative sums
    dr = (rmax / S)[:, None]
    j0 = np.clip(np.ceil((rb - half) / dr - 0.5), 0, S).astype(np.int64)
    j1 = np.clip(np.floor((rb + half) / dr - 0.5), -1, S - 1).astype(np.int64)
    cnt = np.maximum(j1 - j0 + 1, 0)
    rows = np.arange(Pn)[:, None]
    flat = not isinstance(seabed, Bathymetry)
    if seabed is None:  # flat at the first-return altitude under each ping
        depth = p_s[:, 2] + np.nanmean(fr, axis=1)
    elif flat:
        depth = np.full(Pn, float(seabed))
    else:
        bathy = _seabed_jax(seabed)
    bins = {}
    for name, sg in (("starboard", 1.0), ("port", -1.0)):
        cs = np.concatenate([np.zeros((Pn, 1)), np.cumsum(np.asarray(getattr(pings, name), np.float64), axis=1)], axis=1)
        I = np.where(cnt > 0, cs[rows, np.maximum(j1 + 1, j0)] - cs[rows, j0], 0.0) / np.maximum(cnt, 1)
        if flat:
            a, _ = jax.vmap(jax.vmap(geometry.flat_depression, in_axes=(0, None, None, None, None)), in_axes=(0, 0, 0, None, 0))(
                jnp.asarray(rb), jnp.asarray(p_s), jnp.asarray(R_ns), sg, jnp.asarray(depth))
            a = np.asarray(a)
            # flat seabed: the incidence is the NED depression of the ray
            ray = np.asarray(jax.vmap(jax.vmap(geometry.beam_vector, in_axes=(None, None, 0)), in_axes=(0, None, 0))(jnp.asarray(R_ns), sg, jnp.asarray(a)))
            cos_psi = np.abs(ray[..., 2])
            pts = p_s[:, None, :] + rb[..., None] * ray
        else:
            ret = geometry.returns_vmapped(jnp.asarray(p_s), jnp.asarray(R_ns), jnp.asarray(rb), sg, bathy)
            a = np.where(np.asarray(ret.valid), np.asarray(ret.depression_rad), np.nan)
            pts = np.asarray(ret.points_ned)
            ray = pts - p_s[:, None, :]
            ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
            _, grad, _ = jax.vmap(jax.vmap(geometry._bilinear_grad, in_axes=(None, 0)), in_axes=(None, 0))(
                bathy, jnp.asarray(pts[..., :2]))
            # Lambert's law on the seabed's profile in the beam plane (its across-track slope;
            # the along-track slope tilts the surface out of the fan and is left out, the usual
            # 2-D approximation, as in jaxslam.sonar.sim)
            dh = R_ns[:, :2, 1] / np.linalg.norm(R_ns[:, :2, 1], axis=1, keepdims=True)  # (P, 2)
            grad = np.einsum("pbk,pk->pb", np.asarray(grad), dh)[..., None] * dh[:, None, :]
            nrm = np.concatenate([-grad, np.ones(grad.shape[:-1] + (1,))], axis=-1)
            nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
            cos_psi = np.abs(np.einsum("pbk,pbk->pb", nrm, ray))
        bins[name] = {"I": I, "cnt": cnt, "a": a, "cos_psi": cos_psi, "r": rb, "points": pts}
    return bins, phi


_ROLL_SEARCH = math.radians(15.0)  # |rho| searched by _fit_roll
_JACKKNIFE_SEARCH = math.radians(3.0)  # each jackknife replicate: rho of the full fit +- this


def _fit_roll(y, a_s, a_p, extra, block, *, degree: int, lo: float, hi: float, n_blocks: int, s1=1.0, s2=-1.0) -> dict:
    """``rho`` in ``y = b0 (s1 - s2) / 2 + extra @ k + L(a_s - s1 rho) - L(a_p - s2 rho)`` (``s1``,
    ``s2``: +1 starboard, -1 port, per row or scalars; default a starboard-port ratio) with ``L`` a
    polynomial of ``degree`` on ``[lo, hi]`` (no constant: it cancels) by variable projection: linear least
    squares in ``b0``, ``k`` and ``L``'s coefficients for each ``rho`` (normal equations of the
    column-scaled design), bounded 1-D minimisation over ``rho``; two rounds of a 3-MAD trim
    (targets, shadows). 1-sigma: delete-a-block jackknife over the ``block`` labels (the
    residuals are correlated within a block; per-sample least-squares errors would be too
    small); each replicate searches ``rho +- 3 deg`` about the full fit. A fit or a replicate on
    its search bound (``rho`` not determined: ``L`` absorbs it) gives sigma NaN. Returns ``{"roll", "sigma", "rms", "n_used"}`` (rad)."""
    from scipy.optimize import minimize_scalar

    mid, sc = 0.5 * (lo + hi), 0.5 * (hi - lo)
    extra = np.zeros((y.size, 0)) if extra is None else np.asarray(extra, np.float64).reshape(y.size, -1)
    s1 = np.broadcast_to(np.asarray(s1, np.float64), y.shape)
    s2 = np.broadcast_to(np.asarray(s2, np.float64), y.shape)
    gain = 0.5 * (s1 - s2)  # the channels' gain ratio enters starboard-port pairs only
    ne = extra.shape[1]

    def sse(rho, d):
        """Residual sum of squares and residuals at ``rho`` on the rows ``d`` (:func:`rows`)."""
        s_, p_, ex, ys, g1, g2, gn = d
        us, up = (s_ - g1 * rho - mid) / sc, (p_ - g2 * rho - mid) / sc
        A = np.empty((us.size, 1 + ne + degree))
        A[:, 0] = gn
        A[:, 1 : 1 + ne] = ex
        ps, pp = us.copy(), up.copy()
        for k in range(degree):  # u^(k+1) by products (an integer power calls pow())
            A[:, 1 + ne + k] = ps - pp
            ps *= us
            pp *= up
        G = A.T @ A
        s = np.sqrt(np.diag(G))
        s = np.where(s > 0, s, 1.0)
        c, *_ = np.linalg.lstsq(G / np.outer(s, s), (A.T @ ys) / s, rcond=None)
        res = ys - A @ (c / s)
        return float(res @ res), res

    def rows(sel):
        return a_s[sel], a_p[sel], extra[sel], y[sel], s1[sel], s2[sel], gain[sel]

    def solve(sel, around=None):
        c, h = (0.0, _ROLL_SEARCH) if around is None else (around, _JACKKNIFE_SEARCH)
        lo_b, hi_b = c - h, c + h
        d = rows(sel)
        return float(minimize_scalar(lambda q: sse(q, d)[0], bounds=(lo_b, hi_b), method="bounded", options={"xatol": 1e-7}).x)

    every = np.ones(y.size, bool)
    sel = every
    rho = solve(sel)
    for _ in range(2):  # trim outliers (targets, shadows) and refit
        _, res_all = sse(rho, rows(every))
        mad = 1.4826 * np.median(np.abs(res_all - np.median(res_all)))
        sel = np.abs(res_all) < 3.0 * mad
        rho = solve(sel)
    jk = np.array([solve(sel & (block != k), rho) for k in range(n_blocks) if np.any(sel & (block == k))])
    nb = jk.size
    sigma = float(np.sqrt((nb - 1) / nb * np.sum((jk - jk.mean()) ** 2))) if nb > 1 else float("nan")
    if abs(rho) > _ROLL_SEARCH - 1e-4 or np.any(np.abs(jk - rho) > _JACKKNIFE_SEARCH - 1e-4):
        sigma = float("nan")  # a minimum on a search bound: rho is not determined by these data
    _, res = sse(rho, rows(sel))
    return {"roll": rho, "sigma": sigma, "rms": float(np.sqrt(np.mean(res**2))), "n_used": int(sel.sum())}


def roll_from_beam_pattern(
    pings,
    poses: PingPoses,
    mounting: SonarMounting = SonarMounting(),
    seabed: Union[None, float, Bathymetry] = None,
    first_return_m: Optional[np.ndarray] = None,
    *,
    degree: int = 4,
    depression_deg: tuple = (10.0, 80.0),
    n_bins: int = 48,
    blocks: int = 16,
    min_vehicle_roll_std_deg: float = 0.3,
) -> dict:
    """The mounting roll from the port / starboard intensities of the same pings (the range
    residuals cannot see it: module notes). :func:`roll_from_overlap` (the same seabed seen on
    different passes) is far more precise where passes overlap.

    Each ping's channels are averaged in ``n_bins`` slant-range bins (the same ranges on both
    sides, so range loss and TVG cancel in their ratio) and georeferenced with zero roll
    (:func:`_channel_bins`), giving the sonar-frame depressions ``a_s``, ``a_p`` (they include
    the vehicle's roll) and Lambert incidences ``psi_s``, ``psi_p`` on the seabed. With the
    mounting roll ``rho`` turning the fan's ``y`` axis down, the beam sees the starboard return at
    ``a_s - rho`` and the port one at ``a_p + rho``, so

        y = log I_stbd - log I_port = b0 + L(a_s - rho) - L(a_p + rho)
            + log cos^2 psi_s - log cos^2 psi_p + (reflectivity ratio),

    ``L = log B`` the beam pattern (unknown: a polynomial of ``degree``, no datasheet needed) and
    ``b0`` a gain mismatch. The vehicle's roll motion and the relief make ``a_s != a_p``, which is
    what separates ``L`` from ``rho``. Fitted by :func:`_fit_roll`, jackknifed over ``blocks``
    blocks of consecutive pings (texture and speckle are correlated along track). The two sides
    of a ping see different seabed, so the reflectivity texture does not cancel: it is this
    estimator's noise (about 1 deg 1-sigma for 180 m of line over a log-normal texture of
    contrast 0.4).

    Assumptions: both channels have the same beam pattern up to a gain; the seabed's
    reflectivity has no preferred side on average. Without roll motion (``std(phi) <
    min_vehicle_roll_std_deg``, ``phi`` the sonar ``y`` axis below horizontal with zero mounting
    roll) ``a_s`` and ``a_p`` differ only through the relief (over a flat seabed they are equal)
    and ``rho`` is barely or not at all separable from ``L``: ``observable`` is then False and
    ``roll`` NaN.

    Returns ``{"roll": rad, "sigma": rad, "observable": bool, "vehicle_roll_std": rad, "n_bins":
    bins used, "rms": residual}``."""
    bins, phi = _channel_bins(pings, poses, mounting, seabed, first_return_m, n_bins)
    out = {"vehicle_roll_std": float(np.std(phi))}
    st, po = bins["starboard"], bins["port"]
    lo, hi = np.radians(depression_deg[0]), np.radians(depression_deg[1])
    with np.errstate(divide="ignore", invalid="ignore"):
        y = np.log(st["I"]) - np.log(po["I"]) - 2.0 * (np.log(st["cos_psi"]) - np.log(po["cos_psi"]))
    a_s, a_p = st["a"], po["a"]
    ok = (st["cnt"] >= 2) & np.isfinite(y) & np.isfinite(a_s) & np.isfinite(a_p) & (np.minimum(a_s, a_p) >= lo) & (np.maximum(a_s, a_p) <= hi)
    out["n_bins"] = int(ok.sum())
    if np.std(phi) < np.radians(min_vehicle_roll_std_deg) or ok.sum() < 10 * (degree + 2):
        return {**out, "roll": float("nan"), "sigma": float("nan"), "observable": False, "rms": float("nan")}
    ping_b = np.nonzero(ok)[0]
    Pn = pings.port.shape[0]
    blk = np.minimum((ping_b * blocks) // max(Pn, 1), blocks - 1)
    fit = _fit_roll(y[ok], a_s[ok], a_p[ok], None, blk, degree=degree, lo=lo, hi=hi, n_blocks=blocks)
    return {**out, "roll": fit["roll"], "sigma": fit["sigma"], "observable": True, "rms": fit["rms"]}


def _cell_pairs(key_s: np.ndarray, key_p: np.ndarray, max_per_cell: int, rng: np.random.Generator):
    """Index pairs ``(i, j)`` with ``key_s[i] == key_p[j]`` (every starboard observation of a cell
    with every port one, at most ``max_per_cell`` pairs per cell, drawn at random with
    replacement beyond that)."""
    os_, op = np.argsort(key_s, kind="stable"), np.argsort(key_p, kind="stable")
    ks, kp = key_s[os_], key_p[op]
    cells = np.intersect1d(ks, kp)
    s0, s1 = np.searchsorted(ks, cells), np.searchsorted(ks, cells, "right")
    p0, p1 = np.searchsorted(kp, cells), np.searchsorted(kp, cells, "right")
    ns, npp = s1 - s0, p1 - p0
    total = ns * npp
    take = np.minimum(total, max_per_cell)
    cid = np.repeat(np.arange(cells.size), take)
    start = np.repeat(np.cumsum(take) - take, take)
    k = np.arange(take.sum()) - start  # 0..take-1 within the cell
    big = total[cid] > take[cid]
    # beyond max_per_cell: a random subset of the cell's ns x np combinations (with replacement)
    k = np.where(big, (rng.random(k.size) * total[cid]).astype(np.int64), k)
    i = os_[s0[cid] + k // npp[cid]]
    j = op[p0[cid] + k % npp[cid]]
    return i, j, cells.size


def _pairs_within(key: np.ndarray, apart: np.ndarray, min_apart: float, max_per_cell: int, rng: np.random.Generator):
    """Index pairs ``(i, j)``, ``i != j``, with ``key[i] == key[j]`` and ``|apart[i] - apart[j]| >
    min_apart``: of each cell's ``n (n - 1) / 2`` pairs all, or ``max_per_cell`` drawn at random
    (with replacement) and then filtered by ``min_apart``, so a crowded cell keeps fewer."""
    o = np.argsort(key, kind="stable")
    ks = key[o]
    cells, start, n = np.unique(ks, return_index=True, return_counts=True)
    total = n * (n - 1) // 2
    take = np.minimum(total, max_per_cell)
    cid = np.repeat(np.arange(cells.size), take)
    k = np.arange(take.sum()) - np.repeat(np.cumsum(take) - take, take)
    big = total[cid] > take[cid]
    k = np.where(big, (rng.random(k.size) * total[cid]).astype(np.int64), k)
    # the k-th pair (a < b) of n items: b = floor((1 + sqrt(1 + 8 k)) / 2), a = k - b (b - 1) / 2
    b = np.floor((1.0 + np.sqrt(1.0 + 8.0 * k)) / 2.0).astype(np.int64)
    b = np.where(b * (b - 1) // 2 > k, b - 1, b)
    a = k - b * (b - 1) // 2
    i, j = o[start[cid] + a], o[start[cid] + b]
    keep = np.abs(apart[i] - apart[j]) > min_apart
    return i[keep], j[keep]


def roll_from_overlap(
    surveys: list,
    mounting: SonarMounting = SonarMounting(),
    seabed: Union[None, float, Bathymetry] = None,
    first_returns: Optional[list] = None,
    *,
    cell_m: float = 0.5,
    degree: int = 4,
    depression_deg: tuple = (5.0, 80.0),
    n_bins: int = 96,
    blocks: int = 16,
    min_cells: int = 200,
    max_pairs_per_cell: int = 64,
    same_side: bool = True,
    min_apart_s: float = 10.0,
) -> dict:
    """The mounting roll from seabed cells seen on several passes (the side-scan analogue of the
    multibeam patch test, where the roll is read from the same seabed seen from different lines).

    ``surveys``: ``[(pings, poses), ...]`` (one or several surveys on one NED origin: cells are
    matched across all of them; bins of different surveys always count as different passes);
    ``first_returns``: their first returns (:func:`jaxslam.sonar.swath.track_bottom`),
    default tracked here. Each ping's channels are binned and georeferenced with zero roll
    (:func:`_channel_bins`); every bin falls in a ``cell_m`` NED grid cell. A bin of channel
    ``s`` (+1 starboard, -1 port) sees its cell at beam angle ``a - s rho`` (the mounting roll
    ``rho`` turns the starboard beam down and the port beam up), so for two bins of the same
    cell, ``1`` and ``2``,

        y = log I_1 - log I_2 - 2 (log cos psi_1 - log cos psi_2)
          = b0 (s_1 - s_2) / 2 + L(a_1 - s_1 rho) - L(a_2 - s_2 rho) + k1 (log r_1 - log r_2) + k2 (r_1 - r_2),

    with ``L`` the unknown beam pattern (a polynomial of ``degree``), ``b0`` the channels' gain
    ratio, ``k1``, ``k2`` spreading and absorption (the two ranges differ; TVG applied or not,
    these columns take it). The cell's reflectivity is in both terms and **cancels** (the texture
    that limits :func:`roll_from_beam_pattern` is gone); what remains is speckle. Pairs of the
    same channel (adjacent lines of a lawnmower see their overlap with the same channel, a second
    survey at another altitude sees it again) give ``L``'s shape about ``-rho`` for starboard and
    ``+rho`` for port; pairs of opposite channels tie the two directly; the different depressions
    at which the passes see a cell separate ``L`` from ``rho`` without any roll motion. Only bins
    more than ``min_apart_s`` apart in time are paired (other passes; the same pass sees a cell at
    nearly the same angle), at most ``max_pairs_per_cell`` per cell (drawn at random beyond);
    ``same_side=False`` pairs opposite channels only. Fitted by :func:`_fit_roll`, jackknifed over
    ``blocks`` spatial blocks (quantiles of the pairs' cells along the overlap's principal axis). The
    misregistration ``cell_m`` allows (and any navigation error) leaves texture in ``y``, small
    against the speckle for texture scales above ~1 m.

    Assumptions: both channels have the same beam pattern up to a gain, and tilts mirrored about
    the vertical (the mounting roll adds to one and subtracts from the other); Lambert's
    ``cos^2`` backscatter; the trajectory and the other mounting parameters known (run it after
    the range fit). ``observable``: at least ``min_cells`` cells seen on two passes and a finite
    jackknife sigma; a single line has none (``observable`` False, ``roll`` NaN).

    On the simulator (seabed texture of contrast 0.4, vehicle not rolling, truth 1 deg), one
    3-line lawnmower of 40 m lines with adjacent swaths overlapping: 1-sigma ~0.08 deg; the test
    surveys of ``calibrate_surveys`` (two altitudes): ~0.05 deg.

    Returns ``{"roll": rad, "sigma": rad, "observable": bool, "n_cells", "n_cells_both_sides",
    "n_pairs", "rms"}`` (``n_cells_both_sides``: cells in a pair of opposite channels)."""
    lo, hi = np.radians(depression_deg[0]), np.radians(depression_deg[1])
    cols = {"starboard": [], "port": []}
    for k, (pings, poses) in enumerate(surveys):
        fr = None if first_returns is None else first_returns[k]  # (P, 2) or None
        bins, _ = _channel_bins(pings, poses, mounting, seabed, fr, n_bins)
        stamps = np.asarray(pings.stamp_ns, np.int64)
        for side, d in bins.items():
            with np.errstate(divide="ignore", invalid="ignore"):
                ok = (d["cnt"] >= 2) & (d["I"] > 0) & np.isfinite(d["a"]) & (d["a"] >= lo) & (d["a"] <= hi) & (d["cos_psi"] > 0)
            pi, bi = np.nonzero(ok)
            pts = d["points"][pi, bi]
            cols[side].append(np.stack([
                pts[:, 0], pts[:, 1], np.log(d["I"][pi, bi]), d["a"][pi, bi], np.log(d["cos_psi"][pi, bi]),
                np.log(d["r"][pi, bi]), d["r"][pi, bi], 1e6 * k + 1e-9 * (stamps[pi] - stamps[0])], axis=1))  # fmt: skip
    S, Q = (np.concatenate(cols[s]) if cols[s] else np.zeros((0, 8)) for s in ("starboard", "port"))

    def key(X):
        c = np.floor(X[:, :2] / cell_m).astype(np.int64)
        return (c[:, 0] << 32) + (c[:, 1] & 0xFFFFFFFF)

    rng = np.random.default_rng(0)
    if same_side:
        X = np.concatenate([S, Q])
        kx = key(X)
        sg = np.r_[np.ones(S.shape[0]), -np.ones(Q.shape[0])]
        i, j = _pairs_within(kx, X[:, 7], min_apart_s, max_pairs_per_cell, rng)
        A, B, s1, s2 = X[i], X[j], sg[i], sg[j]
        n_cells = np.unique(kx[i]).size
        n_cross = int(np.unique(kx[i][s1 != s2]).size)
    else:
        ks = key(S)
        i, j, _ = _cell_pairs(ks, key(Q), max_pairs_per_cell, rng)
        keep = np.abs(S[i, 7] - Q[j, 7]) > min_apart_s
        i, j = i[keep], j[keep]
        A, B, s1, s2 = S[i], Q[j], 1.0, -1.0
        n_cells = n_cross = np.unique(ks[i]).size
    out = {"n_cells": int(n_cells), "n_cells_both_sides": n_cross, "n_pairs": int(i.size)}
    if n_cells < min_cells:
        return {**out, "roll": float("nan"), "sigma": float("nan"), "observable": False, "rms": float("nan")}
    y = A[:, 2] - B[:, 2] - 2.0 * (A[:, 4] - B[:, 4])
    extra = np.stack([A[:, 5] - B[:, 5], A[:, 6] - B[:, 6]], axis=1)
    ne = 0.5 * (A[:, :2] + B[:, :2])
    c = ne - ne.mean(axis=0)
    axis = np.linalg.svd(c, full_matrices=False)[2][0]  # the overlap's principal direction
    t = c @ axis
    blk = np.searchsorted(np.quantile(t, np.linspace(0.0, 1.0, blocks + 1)[1:-1]), t)
    fit = _fit_roll(y, A[:, 3], B[:, 3], extra, blk, degree=degree, lo=lo, hi=hi, n_blocks=blocks, s1=s1, s2=s2)
    good = bool(np.isfinite(fit["sigma"]) and fit["sigma"] > 0)
    return {**out, "roll": fit["roll"] if good else float("nan"), "sigma": fit["sigma"] if good else float("nan"),
            "observable": good, "rms": fit["rms"]}
