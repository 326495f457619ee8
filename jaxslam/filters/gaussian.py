"""Gaussian helpers shared by the filters (thesis 5.7): symmetrisation, PSD-safe Cholesky,
quadratic forms (NIS / NEES), Gaussian log-likelihood and chi-square gate thresholds.

Every function is pure, shape-static and ``jit`` / ``vmap`` / ``grad`` friendly, except
`chi2_threshold` (host-side, SciPy: a gate threshold is a constant of the filter set-up).

Numerics: `safe_cholesky` never returns NaN for a finite positive *semi*-definite input (e.g. a
``P0`` with zero rows, or a covariance a few ulps indefinite after ``P - K S K^T``): it factors
the matrix as given when it can, else a minimally repaired one (eigenvalues floored). The repair
is decided and computed on ``stop_gradient`` data, so reverse-mode gradients stay finite too.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jaxtyping import Array, Float

__all__ = [
    "symmetrize",
    "safe_cholesky",
    "cho_solve",
    "mahalanobis_sq",
    "nis",
    "nees",
    "gaussian_loglik",
    "nis_and_loglik",
    "chi2_threshold",
    "chi2_sf",
]

def symmetrize(A: Float[Array, "n n"]) -> Float[Array, "n n"]:
    """``(A + A^T) / 2`` (exactly symmetric result)."""
    return 0.5 * (A + A.T)


def _psd_floor(M: Float[Array, "n n"]) -> Float[Array, "n n"]:
    """``V max(lambda, floor) V^T`` with ``floor = 1e-12 max|lambda|`` (nearest PD matrix up to
    the floor); factors by Cholesky for any finite symmetric ``M``."""
    lam, V = jnp.linalg.eigh(M)
    floor = jnp.maximum(1e-12 * jnp.max(jnp.abs(lam)), 1e-300)
    return symmetrize((V * jnp.maximum(lam, floor)[None, :]) @ V.T)


def safe_cholesky(A: Float[Array, "n n"], jitter: float | Array = 0.0) -> Float[Array, "n n"]:
    """Lower Cholesky factor ``L`` of ``sym(A) + jitter I``, robust to semi-definite input.

    If ``M = sym(A) + jitter I`` factors (the normal case) the result is exactly ``chol(M)``, as
    ``ukfm`` computes ``chol(P + TOL I)``. Otherwise (singular or a few ulps indefinite ``M``)
    its eigenvalues are raised to ``1e-12 max|lambda|`` (`_psd_floor`, only the offending
    directions move) and that matrix is factored. The repair is computed on ``stop_gradient``
    data and added as a constant, so ``dL/dA`` is the Cholesky derivative at the repaired matrix:
    finite, never through ``eigh`` (whose derivative is NaN for repeated eigenvalues) nor through
    a failed factorisation. For finite input the output is always finite.

    Args:
        A: (n, n) symmetric (up to rounding) positive semi-definite matrix.
        jitter: diagonal added before factorising (``ukfm``'s ``TOL``), may be traced.
    Returns:
        (n, n) lower-triangular ``L``.
    """
    n = A.shape[-1]
    M = symmetrize(A) + jitter * jnp.eye(n, dtype=A.dtype)
    return _chol_repaired(M)


@jax.custom_jvp
def _chol_repaired(M: Float[Array, "n n"]) -> Float[Array, "n n"]:
    """``chol(M)``, or ``chol(_psd_floor(M))`` when that fails: one factorisation in the normal
    case (the repair and its second factorisation run inside the cond only on failure)."""
    L = jnp.linalg.cholesky(M, symmetrize_input=False)
    ok = jnp.all(jnp.isfinite(L))
    return jax.lax.cond(
        ok, lambda M: L, lambda M: jnp.linalg.cholesky(_psd_floor(M), symmetrize_input=False), M
    )


@_chol_repaired.defjvp
def _chol_repaired_jvp(primals, tangents):
    """Cholesky derivative at the (possibly repaired) factor ``L``:
    ``dL = L Phi(L^-1 dM L^-T)``, ``Phi`` = lower triangle with the diagonal halved."""
    (M,), (dM,) = primals, tangents
    L = _chol_repaired(M)
    X = jsl.solve_triangular(L, symmetrize(dM), lower=True)
    Y = jsl.solve_triangular(L, X.T, lower=True)  # L^-1 dM L^-T (symmetric)
    Phi = jnp.tril(Y) - 0.5 * jnp.diag(jnp.diagonal(Y))
    return L, L @ Phi


def cho_solve(L: Float[Array, "n n"], b: Float[Array, "n ..."]) -> Float[Array, "n ..."]:
    """``(L L^T)^-1 b`` for a lower Cholesky factor ``L``."""
    return jsl.cho_solve((L, True), b)


def mahalanobis_sq(e: Float[Array, " n"], S: Float[Array, "n n"]) -> Float[Array, ""]:
    """``e^T S^-1 e`` (via `safe_cholesky`)."""
    L = safe_cholesky(S)
    z = jsl.solve_triangular(L, e, lower=True)
    return z @ z


def nis(nu: Float[Array, " l"], S: Float[Array, "l l"]) -> Float[Array, ""]:
    """Normalised innovation squared ``nu^T S^-1 nu`` (thesis 5.7.2); chi2(l) if consistent."""
    return mahalanobis_sq(nu, S)


def nees(e: Float[Array, " d"], P: Float[Array, "d d"]) -> Float[Array, ""]:
    """Normalised estimation error squared ``e^T P^-1 e`` (thesis 5.7.2); chi2(d) if consistent."""
    return mahalanobis_sq(e, P)


def nis_and_loglik(
    nu: Float[Array, " l"], S: Float[Array, "l l"], L: Float[Array, "l l"] | None = None
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """``(nis, log N(nu; 0, S))`` from one Cholesky factor (``L`` if given, else of ``S``).

    ``log N = -(nu^T S^-1 nu + log det S + l log 2 pi) / 2``.
    """
    if L is None:
        L = safe_cholesky(S)
    z = jsl.solve_triangular(L, nu, lower=True)
    q = z @ z
    logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(L)))
    return q, -0.5 * (q + logdet + nu.shape[0] * math.log(2.0 * math.pi))


def gaussian_loglik(nu: Float[Array, " l"], S: Float[Array, "l l"]) -> Float[Array, ""]:
    """Gaussian log-density ``log N(nu; 0, S)`` of an innovation ``nu`` (nats)."""
    return nis_and_loglik(nu, S)[1]


def chi2_threshold(dof: int, prob: float = 0.99) -> float:
    """Host-side gate threshold: the ``prob`` quantile of chi2(``dof``).

    JAX has no chi-square quantile; thresholds are set-up constants, so this runs once on the host
    (e.g. ``chi2_threshold(3, 0.999) = 16.27``). Computed as ``scipy.stats.chi2.ppf`` computes it,
    ``2 * gammaincinv(dof / 2, prob)`` (bit-identical, ``tests/test_ukfm_generic.py``), from
    ``scipy.special``: importing ``scipy.stats`` costs every worker process ~0.7 s more."""
    from scipy.special import gammaincinv  # local import: SciPy is only needed for set-up

    return float(2.0 * gammaincinv(dof / 2.0, prob))


def chi2_sf(x: Float[Array, "..."], dof: int | Array) -> Float[Array, "..."]:
    """Upper tail ``P(chi2(dof) > x)`` (p-value of a NIS / NEES), traced (``jax.scipy``)."""
    return jax.scipy.stats.chi2.sf(x, dof)
