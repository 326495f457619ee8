"""1-sigma of fitted parameters (Laplace / Fisher) and an observability check.

At the optimum ``u*`` of the innovation NLL the curvature ``H_u`` gives ``cov(u) ~= H_u^-1``
(Laplace approximation). ``H_u`` is by default the Fisher information of the innovation
likelihood (Gupta-Mehra form, first derivatives only, from the same forward-mode pass as the
gradient: :func:`jaxslam.tuning.objectives.value_grad_fisher`), or on request the exact Hessian
``d^2 NLL / du^2`` (the observed information). The physical parameters
``x = g(u)`` (the reported coordinates, an elementwise map of ``u``:
:mod:`jaxslam.tuning.params`) get, by the delta method, ``cov(x) = J H_u^-1 J^T`` with
``J = dg/du`` (diagonal). Only meaningful for ``"nll"``.

Observability: the Fisher information in *physical* units, ``F_x = J^-T H_u J^-1``, is scaled
by a resolution ``r_i`` per parameter (what a user would call "determined": 50 % of a scale,
5 cm of a lever arm, 10 ms of latency, 0.01 m/s^2 and 1e-3 rad/s of bias; for the Cholesky
factor of a "cholesky_log" covariance block, half its diagonal entry or, off the diagonal,
half the geometric mean of the two diagonal entries of its row and column):
``F_s = diag(r) F_x diag(r)``. An eigenvalue ``lambda < 1`` of ``F_s`` is a direction the data
do not pin down to within its resolution (``1/sqrt(lambda) > 1``): every parameter with a
component ``|v_i| > 0.3`` in such an eigenvector is named in the warning.
"""

from __future__ import annotations

import dataclasses
import logging

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam.tuning.objectives import Problem, observed_hessian, value_grad_fisher

__all__ = ["Uncertainty", "laplace", "hessian", "fisher", "resolution", "CURVATURES"]

log = logging.getLogger("jaxslam.tuning")


@dataclasses.dataclass
class Uncertainty:
    """labels (n,), physical values and 1-sigma (n,), cov_phys (n, n), hessian H_u (n, n),
    eigenvalues of the scaled Fisher information, names of unobservable entries, warning text."""

    labels: list
    value: np.ndarray
    sigma: np.ndarray
    cov_phys: np.ndarray
    hessian: np.ndarray
    scaled_eigenvalues: np.ndarray
    unobservable: list
    warning: str


def hessian(u, problem: Problem) -> np.ndarray:
    """Exact Hessian ``d^2 objective / du^2`` (n, n) at ``u`` (forward over forward mode)."""
    return np.asarray(observed_hessian(jnp.asarray(u), problem))


def fisher(u, problem: Problem) -> np.ndarray:
    """Fisher information of the innovation likelihood (n, n) at ``u`` (first derivatives
    only; :func:`jaxslam.tuning.objectives.value_grad_fisher`)."""
    return np.asarray(value_grad_fisher(jnp.asarray(u), problem)[2])


def resolution(key: str, value: float, bijector: str) -> float:
    """Physical resolution of one entry (see module docstring)."""
    if bijector == "log":
        return 0.5 * abs(value)
    if "lever_arm" in key:
        return 0.05
    if "time_offset" in key:
        return 0.01
    if "accel_bias" in key:
        return 0.01
    if "gyro_bias" in key:
        return 1e-3
    return 0.1 * max(abs(value), 1.0)


def _cholesky_resolutions(ts, x: np.ndarray, r: np.ndarray) -> None:
    """Off-diagonal Cholesky-factor entries ``L_ij`` of "cholesky_log" blocks: resolution
    ``0.5 sqrt(L_ii L_jj)`` (half the scale of their rows), in place."""
    for s, (a, _) in zip(ts.specs, ts.offsets()):
        if s.bijector != "cholesky_log":
            continue
        rows, cols = np.tril_indices(s.shape[0])
        d = {int(i): x[a + k] for k, (i, j) in enumerate(zip(rows, cols)) if i == j}
        for k, (i, j) in enumerate(zip(rows, cols)):
            if i != j:
                r[a + k] = 0.5 * np.sqrt(abs(d[int(i)] * d[int(j)]))


CURVATURES = ("fisher", "hessian")


def laplace(
    problem: Problem, u, threshold: float = 0.3, curvature: str = "fisher", fisher_matrix=None
) -> Uncertainty:
    """Uncertainty and observability of the parameters of ``problem`` at ``u`` (the optimum).

    ``curvature``: ``"fisher"`` (default) the Fisher information of the innovation likelihood
    from one forward-mode pass, or ``"hessian"`` the exact Hessian of the NLL (forward over
    forward; several times the compile time). At the optimum of a well-specified model the two
    agree asymptotically; the Fisher information is never indefinite. ``fisher_matrix``: that
    Fisher information at ``u`` when the caller has it (``OptResult.fisher`` of Fisher scoring:
    at its optimum, or one final Newton step before it, ~1e-4 relative away): no filter pass then."""
    if curvature not in CURVATURES:
        raise ValueError(f"unknown curvature {curvature!r}: choose one of {CURVATURES}")
    ts = problem.tunable
    problem = dataclasses.replace(problem, scale=1.0)
    u = jnp.asarray(u)
    if curvature == "fisher":
        H = np.asarray(fisher_matrix) if fisher_matrix is not None else fisher(u, problem)
    else:
        H = hessian(u, problem)
    H = 0.5 * (H + H.T)
    x = np.asarray(ts.physical_flat(u))
    J = np.asarray(jax.jacfwd(ts.physical_flat)(u))
    jd = np.diag(J)  # the bijectors are elementwise
    labels = ts.labels()
    bij = ts.entry_bijectors()
    r = np.array([resolution(lab, xi, b) for lab, xi, b in zip(labels, x, bij)])
    _cholesky_resolutions(ts, x, r)
    F_x = H / np.outer(jd, jd)
    F_s = F_x * np.outer(r, r)
    lam, V = np.linalg.eigh(F_s)
    flat = set()
    for i in np.flatnonzero(lam < 1.0):
        flat.update(np.flatnonzero(np.abs(V[:, i]) > threshold).tolist())
    unobs = [labels[i] for i in sorted(flat)]
    # covariance in physical units from the eigen-decomposition of F_s (infinite along
    # non-positive directions)
    with np.errstate(divide="ignore"):
        inv = np.where(lam > 0, 1.0 / np.where(lam > 0, lam, 1.0), np.inf)
    cov_s = (V * inv) @ V.T if np.all(np.isfinite(inv)) else np.full_like(F_s, np.nan)
    if not np.all(np.isfinite(inv)):
        diag = np.array([np.inf if np.any(np.abs(V[i, ~np.isfinite(inv)]) > 1e-12) else 0.0 for i in range(len(r))])
        fin = np.isfinite(inv)
        cov_s = (V[:, fin] * inv[fin]) @ V[:, fin].T + np.diag(diag)
    cov_x = cov_s * np.outer(r, r)
    sigma = np.sqrt(np.diag(cov_x))
    warning = ""
    if unobs:
        warning = (
            "not observable in these logs (the motion does not excite them; Hessian flat to "
            "within the resolution): " + ", ".join(unobs)
        )
        log.warning(warning)
    return Uncertainty(
        labels=labels, value=x, sigma=sigma, cov_phys=cov_x, hessian=H,
        scaled_eigenvalues=lam, unobservable=unobs, warning=warning,
    )
