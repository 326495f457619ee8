"""Data association for side-scan landmarks (thesis ch. 8 and 9.2.8).

* **Gating** (thesis 9.2.8): a pairing of observation ``z_i`` with predicted landmark ``h_j`` has
  innovation ``nu = z_i - h_j`` and covariance ``S_ij = C[z_i, z_i] + C[h_j, h_j] - C[z_i, h_j] -
  C[h_j, z_i]``; it is *individually compatible* when ``d^2 = nu^T S^-1 nu <= chi2_{d, p}``
  (`chi2_threshold`, probability ``p`` of keeping a true pairing).  `nearest_neighbour` takes, per
  observation, the compatible landmark of smallest ``d^2`` (each landmark used once).
* **Joint compatibility branch and bound** (`jcbb`; Neira and Tardos, IEEE T-RA 17(6), 2001): a
  hypothesis ``H = {(i, j_i)}`` is *jointly compatible* when the stacked innovation ``nu_H`` with
  its full covariance ``S_H`` (cross terms included: landmarks of one map share that map's pose
  error) satisfies ``nu_H^T S_H^-1 nu_H <= chi2_{d |H|, p}``.  The interpretation tree is searched
  depth first over the observations; a node extends its parent by one individually compatible
  pairing (or leaves the observation unpaired) and is kept only if jointly compatible.  The result
  is the node with the most pairings, ties broken by the smallest joint ``d^2``; branches that
  cannot beat it are cut (``|H| + remaining < best``, or equal and ``d^2_H >= d^2_best``, since
  ``d^2`` never decreases down the tree).  ``S_H = L L^T`` is grown by a block Cholesky update
  (``L_new = [[L, 0], [M, L_2]]``, ``M = (L^-1 b)^T`` with ``b = Cov(nu_H, nu_ij)``,
  ``L_2 = chol(S_ij - M M^T)``, ``d^2_new = d^2 + ||L_2^-1 (nu_ij - M L^-1 nu_H)||^2``), keeping
  ``L^-1`` so a node costs ``O(|H|^2)`` matrix products and no triangular solve.
* **RANSAC on descriptor matches** (`ransac_se2`): the SE(2) transform ``T_ab`` with
  ``q_a = R q_b + t`` between the grid coordinates of matched keypoints of two local maps, from
  2-point minimal samples (adaptive number of draws for the chosen confidence), then refined by
  weighted Gauss-Newton on the inliers (`refine_se2`), whose inverse normal matrix is the
  covariance of ``T_ab`` in the SE(2) right tangent ``[x, y, theta]`` (GTSAM Pose2): the noise of
  a loop-closure between factor on the two map poses (``T_ab = T_a^-1 T_b``).
* **Evaluation**: `precision_recall` of associations, `match_points` of detections to truth.

Host-side numpy / scipy / OpenCV (variable-size combinatorial search does not fit ``jit``).
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import cv2
import numpy as np
import scipy.linalg
import scipy.optimize

from jaxslam.sonar.landmarks import Landmarks, LocalMap

__all__ = [
    "chi2_threshold",
    "AssociationProblem",
    "individual_compatibility",
    "nearest_neighbour",
    "JCBBResult",
    "jcbb",
    "joint_d2",
    "match_descriptors",
    "se2_matrix",
    "se2_xytheta",
    "fit_se2",
    "refine_se2",
    "RansacSE2",
    "ransac_se2",
    "relative_map_pose",
    "precision_recall",
    "PointMatch",
    "match_points",
]


def chi2_threshold(dof: int, prob: float = 0.95) -> float:
    """``chi2_{dof, prob}``: the gate that keeps a true ``dof``-dimensional innovation with
    probability ``prob`` (``scipy.stats.chi2.ppf``, computed as `jaxslam.filters.gaussian.chi2_threshold`)."""
    from jaxslam.filters import gaussian

    return gaussian.chi2_threshold(dof, prob)


# ----------------------------------------------------------------------------- problem


@dataclasses.dataclass(frozen=True)
class AssociationProblem:
    """Observations and predicted landmarks with the joint covariance of both.

    z: (m, d) observations; h: (n, d) predicted landmark positions (same frame and units).
    cov: ((m + n) d, (m + n) d) covariance of the stacked vector ``[z_1, ..., z_m, h_1, ..., h_n]``
        (observations of one map are correlated through its pose, and so are the predictions).
    """

    z: np.ndarray
    h: np.ndarray
    cov: np.ndarray

    def __post_init__(self):
        z = np.asarray(self.z, np.float64)
        h = np.asarray(self.h, np.float64)
        if z.ndim != 2 or h.ndim != 2 or z.shape[1] != h.shape[1]:
            raise ValueError(f"z (m, d) and h (n, d) must share d, got {z.shape}, {h.shape}")
        N = (z.shape[0] + h.shape[0]) * z.shape[1]
        cov = np.asarray(self.cov, np.float64)
        if cov.shape != (N, N):
            raise ValueError(f"cov must be ({N}, {N}), got {cov.shape}")
        object.__setattr__(self, "z", z)
        object.__setattr__(self, "h", h)
        object.__setattr__(self, "cov", 0.5 * (cov + cov.T))

    @property
    def m(self) -> int:
        return int(self.z.shape[0])

    @property
    def n(self) -> int:
        return int(self.h.shape[0])

    @property
    def d(self) -> int:
        return int(self.z.shape[1])

    @staticmethod
    def from_blocks(z, z_cov, h, h_cov, cross: Optional[np.ndarray] = None) -> "AssociationProblem":
        """From observation / prediction covariances, each ``(k, d, d)`` (independent) or
        ``(k d, k d)`` (joint); ``cross`` (m d, n d) ``Cov(z, h)``, zero by default."""
        z = np.asarray(z, np.float64)
        h = np.asarray(h, np.float64)
        m, d = z.shape
        n = h.shape[0]

        def full(c, k):
            c = np.asarray(c, np.float64)
            if c.shape == (k, d, d):
                return scipy.linalg.block_diag(*c) if k else np.zeros((0, 0))
            return c.reshape(k * d, k * d)

        C = np.zeros(((m + n) * d, (m + n) * d))
        C[: m * d, : m * d] = full(z_cov, m)
        C[m * d :, m * d :] = full(h_cov, n)
        if cross is not None:
            C[: m * d, m * d :] = cross
            C[m * d :, : m * d] = np.asarray(cross).T
        return AssociationProblem(z, h, C)

    @staticmethod
    def from_landmarks(observed: Landmarks, predicted: Landmarks) -> "AssociationProblem":
        """Landmark positions of two different maps (independent errors); each map's landmarks
        correlated through its pose (`Landmarks.joint_covariance`)."""
        return AssociationProblem.from_blocks(
            observed.p_ned, observed.joint_covariance(), predicted.p_ned, predicted.joint_covariance()
        )

    def _blocks(self) -> np.ndarray:
        M = self.m + self.n
        return self.cov.reshape(M, self.d, M, self.d)

    def innovation(self, I: np.ndarray, J: np.ndarray) -> np.ndarray:
        """(k d,) stacked innovations ``z_I - h_J`` of pairings ``(I[k], J[k])``."""
        return (self.z[np.asarray(I, int)] - self.h[np.asarray(J, int)]).reshape(-1)

    def innovation_cov(self, I: np.ndarray, J: np.ndarray, I2=None, J2=None) -> np.ndarray:
        """``Cov(nu_(I,J), nu_(I2,J2))`` (k d, k2 d); ``S_H`` when the second set is omitted."""
        I = np.asarray(I, int)
        J = np.asarray(J, int) + self.m
        I2 = I if I2 is None else np.asarray(I2, int)
        J2 = J if J2 is None else np.asarray(J2, int) + self.m
        Cb = self._blocks()

        def blk(A, B):
            return Cb[A][:, :, B]

        S = blk(I, I2) - blk(I, J2) - blk(J, I2) + blk(J, J2)
        return S.reshape(I.size * self.d, I2.size * self.d)


def individual_compatibility(problem: AssociationProblem, prob: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """``(d2 (m, n), compatible (m, n) bool)``: squared Mahalanobis distance of every pairing and
    whether it passes the ``chi2_{d, prob}`` gate."""
    m, n, d = problem.m, problem.n, problem.d
    Cb = problem._blocks()
    ar = np.arange(m + n)
    diag = Cb[ar, :, ar, :]  # (m + n, d, d)
    Czh = np.transpose(Cb[:m, :, m:, :], (0, 2, 1, 3))  # (m, n, d, d)
    S = diag[:m, None] + diag[None, m:] - Czh - np.swapaxes(Czh, -1, -2)
    nu = problem.z[:, None, :] - problem.h[None, :, :]
    d2 = np.einsum("mni,mni->mn", nu, np.linalg.solve(S, nu[..., None])[..., 0])
    return d2, d2 <= chi2_threshold(d, prob)


def nearest_neighbour(problem: AssociationProblem, prob: float = 0.95, unique: bool = True) -> np.ndarray:
    """(m,) landmark index per observation (-1: none) by gated nearest neighbour.

    Each observation takes its individually compatible landmark of smallest ``d^2``; with
    ``unique`` the pairings are taken in increasing ``d^2`` and each landmark used at most once."""
    d2, ok = individual_compatibility(problem, prob)
    out = np.full(problem.m, -1, dtype=np.int64)
    if not unique:
        d2m = np.where(ok, d2, np.inf)
        j = np.argmin(d2m, axis=1) if problem.n else np.zeros(problem.m, int)
        has = np.isfinite(d2m[np.arange(problem.m), j]) if problem.n else np.zeros(problem.m, bool)
        out[has] = j[has]
        return out
    ii, jj = np.nonzero(ok)
    used = np.zeros(problem.n, bool)
    for k in np.argsort(d2[ii, jj], kind="stable"):
        i, j = ii[k], jj[k]
        if out[i] < 0 and not used[j]:
            out[i] = j
            used[j] = True
    return out


def joint_d2(problem: AssociationProblem, assignment: np.ndarray) -> float:
    """Joint squared Mahalanobis distance ``nu_H^T S_H^-1 nu_H`` of an assignment (m,)."""
    a = np.asarray(assignment)
    I = np.nonzero(a >= 0)[0]
    if I.size == 0:
        return 0.0
    J = a[I]
    nu = problem.innovation(I, J)
    return float(nu @ np.linalg.solve(problem.innovation_cov(I, J), nu))


# ----------------------------------------------------------------------------- JCBB


@dataclasses.dataclass(frozen=True)
class JCBBResult:
    """assignment: (m,) landmark per observation (-1: unpaired); n_pairings; d2: joint squared
    Mahalanobis distance of the hypothesis; nodes: interpretation-tree nodes visited; complete:
    False when ``max_nodes`` stopped the search (the result is then the best found so far)."""

    assignment: np.ndarray
    n_pairings: int
    d2: float
    nodes: int
    complete: bool


def jcbb(problem: AssociationProblem, prob: float = 0.95, max_nodes: int = 200_000) -> JCBBResult:
    """Joint compatibility branch and bound (Neira and Tardos 2001; module docstring).

    Maximises the number of pairings, then minimises the joint ``d^2``, over the hypotheses whose
    pairings are individually compatible and whose every prefix (in observation order) is jointly
    compatible at probability ``prob``."""
    m, d = problem.m, problem.d
    d2_ic, ok = individual_compatibility(problem, prob)
    cand = [np.nonzero(ok[i])[0][np.argsort(d2_ic[i, ok[i]], kind="stable")] for i in range(m)]
    gates = [chi2_threshold(d * k, prob) if k else 0.0 for k in range(m + 1)]
    best = {"a": np.full(m, -1, np.int64), "k": 0, "d2": 0.0}
    nodes = 0
    complete = True
    assign = np.full(m, -1, np.int64)
    used = np.zeros(problem.n, bool)

    def better(k, d2):
        return k > best["k"] or (k == best["k"] and d2 < best["d2"])

    def can_beat(k_max, d2):
        return k_max > best["k"] or (k_max == best["k"] and d2 < best["d2"])

    def recurse(i, I, J, Li, w, d2):
        # Li: inverse of the Cholesky factor L of S_H (lower triangular), w = L^-1 nu_H
        nonlocal nodes, complete
        if nodes >= max_nodes:
            complete = False
            return
        nodes += 1
        if i == m:
            if better(len(I), d2):
                best["a"], best["k"], best["d2"] = assign.copy(), len(I), d2
            return
        k = len(I)
        rem = m - i - 1
        if can_beat(k + 1 + rem, d2):
            for j in cand[i]:
                if used[j]:
                    continue
                nu = problem.z[i] - problem.h[j]
                c = problem.innovation_cov([i], [j])
                if k:
                    b = problem.innovation_cov(I, J, [i], [j])  # (k d, d)
                    Mt = Li @ b  # M^T = L^-1 b
                    S22 = c - Mt.T @ Mt
                    r = nu - Mt.T @ w
                else:
                    Mt = np.zeros((0, d))
                    S22, r = c, nu
                try:
                    L2 = np.linalg.cholesky(S22)
                except np.linalg.LinAlgError:
                    continue
                L2i = np.linalg.inv(L2)
                w2 = L2i @ r
                d2n = d2 + float(w2 @ w2)
                if d2n > gates[k + 1] or not can_beat(k + 1 + rem, d2n):
                    continue
                # inverse of [[L, 0], [M, L2]] is [[L^-1, 0], [-L2^-1 M L^-1, L2^-1]]
                Lin = np.zeros(((k + 1) * d, (k + 1) * d))
                Lin[: k * d, : k * d] = Li
                Lin[k * d :, : k * d] = -L2i @ Mt.T @ Li
                Lin[k * d :, k * d :] = L2i
                assign[i] = j
                used[j] = True
                recurse(i + 1, I + [i], J + [int(j)], Lin, np.concatenate([w, w2]), d2n)
                assign[i] = -1
                used[j] = False
        if can_beat(k + rem, d2):
            recurse(i + 1, I, J, Li, w, d2)

    recurse(0, [], [], np.zeros((0, 0)), np.zeros(0), 0.0)
    return JCBBResult(best["a"], int(best["k"]), float(best["d2"]), nodes, complete)


# ----------------------------------------------------------------------------- descriptors


def match_descriptors(a: Landmarks, b: Landmarks, ratio: float = 0.8, cross_check: bool = True) -> np.ndarray:
    """(K, 2) index pairs ``(i in a, j in b)`` of descriptor matches: Lowe's ratio test on the two
    nearest neighbours (``cv2.BFMatcher``, Hamming for binary descriptors, else L2) and, with
    ``cross_check``, only mutual nearest neighbours."""
    if a.descriptors is None or b.descriptors is None:
        raise ValueError("both landmark sets need descriptors (detect_keypoints)")
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), np.int64)
    norm = cv2.NORM_HAMMING if a.binary else cv2.NORM_L2
    bf = cv2.BFMatcher(norm)
    fwd = bf.knnMatch(a.descriptors, b.descriptors, k=2)
    pairs = []
    best_b = {}
    if cross_check:
        for mt in bf.match(b.descriptors, a.descriptors):
            best_b[mt.queryIdx] = mt.trainIdx
    for mm in fwd:
        if len(mm) < 2:
            continue
        m1, m2 = mm
        if m1.distance < ratio * m2.distance and (not cross_check or best_b.get(m1.trainIdx) == m1.queryIdx):
            pairs.append((m1.queryIdx, m1.trainIdx))
    return np.asarray(pairs, np.int64).reshape(-1, 2)


# ----------------------------------------------------------------------------- SE(2)

_S = np.array([[0.0, -1.0], [1.0, 0.0]])


def se2_matrix(x: float, y: float, theta: float) -> np.ndarray:
    """(3, 3) homogeneous ``[[R(theta), (x, y)], [0, 1]]``."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def se2_xytheta(T: np.ndarray) -> np.ndarray:
    """(3,) ``[x, y, theta]`` of a homogeneous SE(2) matrix (translation, not the Lie log)."""
    return np.array([T[0, 2], T[1, 2], np.arctan2(T[1, 0], T[0, 0])])


def _se2_exp(xi: np.ndarray) -> np.ndarray:
    th = float(xi[2])
    if abs(th) < 1e-9:
        V = np.eye(2) + 0.5 * th * _S
    else:
        V = (np.sin(th) / th) * np.eye(2) + ((1.0 - np.cos(th)) / th) * _S
    T = se2_matrix(0.0, 0.0, th)
    T[:2, 2] = V @ xi[:2]
    return T


def fit_se2(qa: np.ndarray, qb: np.ndarray, weights: Optional[np.ndarray] = None) -> np.ndarray:
    """(3, 3) least-squares rigid transform with ``qa ~ R qb + t`` (weighted 2-D Procrustes:
    ``theta = atan2(sum w (b x a), sum w (b . a))`` on centred points, ``t = a_bar - R b_bar``)."""
    qa = np.asarray(qa, np.float64).reshape(-1, 2)
    qb = np.asarray(qb, np.float64).reshape(-1, 2)
    w = np.ones(qa.shape[0]) if weights is None else np.asarray(weights, np.float64)
    ca = (w[:, None] * qa).sum(0) / w.sum()
    cb = (w[:, None] * qb).sum(0) / w.sum()
    A, B = qa - ca, qb - cb
    s = np.sum(w * (B[:, 0] * A[:, 1] - B[:, 1] * A[:, 0]))
    c = np.sum(w * (B[:, 0] * A[:, 0] + B[:, 1] * A[:, 1]))
    th = np.arctan2(s, c)
    T = se2_matrix(0.0, 0.0, th)
    T[:2, 2] = ca - T[:2, :2] @ cb
    return T


def refine_se2(
    qa: np.ndarray,
    qb: np.ndarray,
    T0: np.ndarray,
    cov_a: Optional[np.ndarray] = None,
    cov_b: Optional[np.ndarray] = None,
    sigma: Optional[float] = None,
    iterations: int = 10,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Weighted Gauss-Newton for ``T`` minimising ``sum_k r_k^T C_k^-1 r_k``, ``r_k = T qb_k - qa_k``.

    Point covariances ``cov_a``, ``cov_b`` (K, 2, 2) give ``C_k = cov_a + R cov_b R^T``; without
    them ``C_k = sigma^2 I``, ``sigma`` estimated from the residuals when not given
    (``s^2 = sum ||r||^2 / (2K - 3)``).  Steps are right perturbations ``T <- T Exp(delta)``,
    ``dr_k / d delta = R [I, S qb_k]``.  Returns ``(T (3, 3), cov (3, 3), chi2)``: the covariance
    ``(sum J^T C^-1 J)^-1`` of ``T`` in the right tangent ``[x, y, theta]`` (GTSAM Pose2's) and the
    final weighted residual sum."""
    qa = np.asarray(qa, np.float64).reshape(-1, 2)
    qb = np.asarray(qb, np.float64).reshape(-1, 2)
    K = qa.shape[0]
    if K < 2:
        raise ValueError(f"refine_se2 needs at least 2 matches, got {K}")
    T = np.asarray(T0, np.float64).copy()
    have_cov = cov_a is not None or cov_b is not None
    ca = np.zeros((K, 2, 2)) if cov_a is None else np.asarray(cov_a, np.float64)
    cb = np.zeros((K, 2, 2)) if cov_b is None else np.asarray(cov_b, np.float64)

    def system(T):
        R = T[:2, :2]
        r = qb @ R.T + T[:2, 2] - qa
        J = np.zeros((K, 2, 3))
        J[:, :, :2] = R[None]
        J[:, :, 2] = (qb @ _S.T) @ R.T
        if have_cov:
            W = np.linalg.inv(ca + np.einsum("ij,kjl,ml->kim", R, cb, R))
        else:
            W = np.broadcast_to(np.eye(2), (K, 2, 2))
        Hm = np.einsum("kai,kab,kbj->ij", J, W, J)
        g = np.einsum("kai,kab,kb->i", J, W, r)
        chi2 = float(np.einsum("ka,kab,kb->", r, W, r))
        return Hm, g, chi2

    for _ in range(iterations):
        Hm, g, _ = system(T)
        delta = -np.linalg.solve(Hm, g)
        T = T @ _se2_exp(delta)
        if np.max(np.abs(delta)) < 1e-12:
            break
    Hm, _, chi2 = system(T)
    cov = np.linalg.inv(Hm)
    if not have_cov:
        s2 = sigma**2 if sigma is not None else chi2 / max(2 * K - 3, 1)
        cov = cov * s2
        chi2 = chi2 / s2 if s2 > 0 else chi2
    return T, 0.5 * (cov + cov.T), chi2


@dataclasses.dataclass(frozen=True)
class RansacSE2:
    """T: (3, 3) ``T_ab`` (``q_a = R q_b + t``); xytheta: its ``[x, y, theta]``; cov: (3, 3) right
    tangent covariance (`refine_se2`); inliers: (K,) bool; iterations: samples drawn; rms: RMS
    inlier residual (m); success: at least ``min_inliers`` inliers."""

    T: np.ndarray
    xytheta: np.ndarray
    cov: np.ndarray
    inliers: np.ndarray
    iterations: int
    rms: float
    success: bool


def ransac_se2(
    qa: np.ndarray,
    qb: np.ndarray,
    threshold: float,
    confidence: float = 0.999,
    max_iterations: int = 2000,
    min_inliers: int = 4,
    cov_a: Optional[np.ndarray] = None,
    cov_b: Optional[np.ndarray] = None,
    rng: Optional[np.random.Generator] = None,
) -> RansacSE2:
    """RANSAC for the rigid transform ``q_a = R q_b + t`` from putative matches (K, 2) each.

    Minimal samples of 2 matches (pairs whose lengths ``|qa1 - qa2|`` and ``|qb1 - qb2|`` differ by
    more than ``2 threshold`` are rejected before fitting, as no rigid motion explains them);
    inliers are matches with ``||T qb - qa|| < threshold`` (m); the number of draws adapts to
    ``log(1 - confidence) / log(1 - w^2)`` with the best inlier fraction ``w`` so far.  The best
    consensus is refitted (`fit_se2`, then `refine_se2` with ``cov_a``/``cov_b`` when given),
    inliers recomputed, and refitted once more."""
    qa = np.asarray(qa, np.float64).reshape(-1, 2)
    qb = np.asarray(qb, np.float64).reshape(-1, 2)
    K = qa.shape[0]
    rng = np.random.default_rng(0) if rng is None else rng
    fail = RansacSE2(np.eye(3), np.zeros(3), np.full((3, 3), np.inf), np.zeros(K, bool), 0, np.inf, False)
    if K < 2:
        return fail
    best_in = np.zeros(K, bool)
    best_n, n_needed, it = 0, max_iterations, 0
    while it < min(n_needed, max_iterations):
        it += 1
        i, j = rng.choice(K, size=2, replace=False)
        la = np.linalg.norm(qa[i] - qa[j])
        lb = np.linalg.norm(qb[i] - qb[j])
        if lb < 2 * threshold or abs(la - lb) > 2 * threshold:
            continue
        T = fit_se2(qa[[i, j]], qb[[i, j]])
        err = np.linalg.norm(qb @ T[:2, :2].T + T[:2, 2] - qa, axis=1)
        inl = err < threshold
        n_in = int(inl.sum())
        if n_in > best_n:
            best_n, best_in = n_in, inl
            w = n_in / K
            p_fail = 1.0 - w * w
            n_needed = 0 if p_fail <= 0 else int(np.ceil(np.log(1 - confidence) / np.log(max(p_fail, 1e-300))))
    if best_n < max(min_inliers, 2):
        return dataclasses.replace(fail, iterations=it)
    inl = best_in
    T = fit_se2(qa[inl], qb[inl])
    for _ in range(2):
        sub_a = None if cov_a is None else np.asarray(cov_a)[inl]
        sub_b = None if cov_b is None else np.asarray(cov_b)[inl]
        T, cov, _ = refine_se2(qa[inl], qb[inl], T, sub_a, sub_b)
        err = np.linalg.norm(qb @ T[:2, :2].T + T[:2, 2] - qa, axis=1)
        new = err < threshold
        if new.sum() < max(min_inliers, 2) or np.array_equal(new, inl):
            break
        inl = new
    err = np.linalg.norm(qb @ T[:2, :2].T + T[:2, 2] - qa, axis=1)
    rms = float(np.sqrt(np.mean(err[inl] ** 2)))
    return RansacSE2(T, se2_xytheta(T), cov, inl, it, rms, bool(inl.sum() >= min_inliers))


def relative_map_pose(
    map_a: LocalMap,
    lm_a: Landmarks,
    map_b: LocalMap,
    lm_b: Landmarks,
    matches: np.ndarray,
    threshold_m: float,
    use_covariances: bool = True,
    **ransac_kw,
) -> RansacSE2:
    """``T_ab = T_a^-1 T_b`` between the grid frames of two local maps (the loop-closure
    measurement of a between factor on the map poses) from descriptor matches (K, 2) by
    `ransac_se2` on the grid coordinates ``res * (row, col)``; with ``use_covariances`` the
    refinement weights each match by its keypoints' measurement covariances (``meas_cov``,
    rotated from NED into each map's grid frame)."""
    matches = np.asarray(matches, np.int64).reshape(-1, 2)
    qa = map_a.grid_coords(lm_a.pixel[matches[:, 0]])
    qb = map_b.grid_coords(lm_b.pixel[matches[:, 1]])
    ca = cb = None
    if use_covariances:
        Ra, Rb = map_a.R, map_b.R
        ca = np.einsum("ji,kjl,lm->kim", Ra, lm_a.meas_cov[matches[:, 0]], Ra)
        cb = np.einsum("ji,kjl,lm->kim", Rb, lm_b.meas_cov[matches[:, 1]], Rb)
    return ransac_se2(qa, qb, threshold_m, cov_a=ca, cov_b=cb, **ransac_kw)


# ----------------------------------------------------------------------------- evaluation


def precision_recall(assignment: np.ndarray, truth: np.ndarray) -> dict:
    """Precision and recall of an association (m,) against the true one (m,) (-1: clutter).

    ``tp``: pairings equal to the truth; ``fp``: pairings that differ from it (wrong landmark or
    clutter paired); ``fn``: true pairings not made.  ``precision = tp / (tp + fp)`` (1 without
    pairings), ``recall = tp / (tp + fn)`` (1 without true pairings)."""
    a = np.asarray(assignment)
    t = np.asarray(truth)
    tp = int(np.sum((a >= 0) & (a == t)))
    fp = int(np.sum((a >= 0) & (a != t)))
    fn = int(np.sum((t >= 0) & (a != t)))
    return {
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "precision": tp / (tp + fp) if tp + fp else 1.0,
        "recall": tp / (tp + fn) if tp + fn else 1.0,
    }


@dataclasses.dataclass(frozen=True)
class PointMatch:
    """pairs: (K, 2) ``(detected, true)`` index pairs within tolerance; distance: (K,) their
    distances; tp / fp / fn counts (unmatched detections are false positives)."""

    pairs: np.ndarray
    distance: np.ndarray
    tp: int
    fp: int
    fn: int


def match_points(detected: np.ndarray, truth: np.ndarray, tol: float) -> PointMatch:
    """One-to-one assignment of detections (N, 2) to true positions (M, 2) minimising the total
    distance (``scipy.optimize.linear_sum_assignment``), pairs farther than ``tol`` dropped."""
    P = np.asarray(detected, np.float64).reshape(-1, 2)
    Q = np.asarray(truth, np.float64).reshape(-1, 2)
    if P.shape[0] == 0 or Q.shape[0] == 0:
        return PointMatch(np.zeros((0, 2), np.int64), np.zeros(0), 0, P.shape[0], Q.shape[0])
    D = np.linalg.norm(P[:, None, :] - Q[None, :, :], axis=-1)
    r, c = scipy.optimize.linear_sum_assignment(np.where(D <= tol, D, 1e6))
    keep = D[r, c] <= tol
    pairs = np.stack([r[keep], c[keep]], axis=1)
    tp = int(keep.sum())
    return PointMatch(pairs, D[r[keep], c[keep]], tp, P.shape[0] - tp, Q.shape[0] - tp)
