"""Error-state Kalman filter for the INS (thesis 5.5; Sola 2017, Brekke 2020).

Pure functions on a :class:`FilterState` (nominal state + 15x15 error covariance):

* :func:`predict`: nominal propagation (``jaxslam.models.ins.propagate``) and
  ``P <- F P F^T + Qd`` with ``(F, Qd)`` from the Van Loan discretisation (5.5.4) of the error
  dynamics ``A``, ``G`` linearised at the start of the step.
* :func:`update`: for any measurement function ``h(x)`` the Jacobian w.r.t. the error state is
  ``H = d h(x (+) dx) / d dx`` at 0 (the thesis' ``H_x X_dx`` composed in one step by forward-mode
  AD), Kalman gain, chi-square gate, injection ``x <- x (+) dx`` and reset
  ``P <- G P G^T`` with the exact reset Jacobian ``G = d local(x+, x (+) d) / d d`` at ``d = dx``
  (``J_l(dtheta)`` on the attitude block for the NED error used here; the thesis' 5.5.6
  ``I - [dtheta/2]x`` is the first-order form of the body-frame error).
  The covariance update uses the Joseph form, so ``P`` stays symmetric positive definite.
"""

from __future__ import annotations

import math
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from jaxslam.filters.gaussian import cho_solve, nis_and_loglik, safe_cholesky, symmetrize
from jaxslam.kernels import _ins as _kins
from jaxslam.lie import so3
from jaxslam.models import ins
from jaxslam.models.discretize import van_loan, van_loan_auto, van_loan_series
from jaxslam.shapes import device_array

__all__ = [
    "FilterState",
    "PendingCov",
    "UpdateResult",
    "predict",
    "predict_deferred",
    "flush",
    "update",
    "reset_jacobian",
    "discrete_process_noise",
    "constant_noise_cov",
    "pending_dynamics",
]


class PendingCov(eqx.Module):
    """Error dynamics accumulated since the covariance was last propagated (deferred mode).

    ``A_k`` (`jaxslam.models.ins.error_dynamics`) depends on the state only through ``R_k`` and
    ``R_k f_k`` (``f = accel - b_a``), and ``G Qc G^T`` is constant (isotropic densities:
    ``R (s^2 I) R^T = s^2 I``), so ``sum A_k dt_k`` is kept as ``SR = sum R_k dt_k`` (3, 3),
    ``SRf = sum R_k f_k dt_k`` (3,) and ``T = sum dt_k`` (s); see :func:`pending_dynamics`."""

    SR: Float[Array, "3 3"]
    SRf: Float[Array, "3"]
    T: Float[Array, ""]

    @staticmethod
    def zeros(dtype=jnp.float64) -> "PendingCov":
        return PendingCov(
            # host zeros transferred: eager jnp.zeros compile in every process (`device_array`)
            SR=device_array(np.zeros((3, 3), dtype)), SRf=device_array(np.zeros(3, dtype)),
            T=device_array(np.zeros((), dtype)),
        )


def constant_noise_cov(noise: ins.ImuNoise) -> Float[Array, "15 15"]:
    """``G Qc G^T`` (15, 15) in the error state: ``diag(0, s_a^2 I, s_g^2 I, s_wa^2 I, s_wg^2 I)``
    (the rotation blocks ``R s^2 I R^T`` of `ins.noise_input_matrix` are ``s^2 I``)."""
    z = jnp.zeros((), noise.accel_nd.dtype)
    d = jnp.stack([z, noise.accel_nd**2, noise.gyro_nd**2, noise.accel_rw**2, noise.gyro_rw**2])
    return jnp.diag(jnp.repeat(d, 3, total_repeat_length=15))


def pending_dynamics(pend: PendingCov, params: ins.InsParams) -> Float[Array, "15 15"]:
    """Mean error dynamics ``A_bar = sum A_k dt_k / T`` from the accumulated sums (the blocks of
    `ins.error_dynamics` with ``R -> SR / T``, ``R f -> SRf / T``)."""
    T = jnp.where(pend.T > 0.0, pend.T, 1.0)
    Rm, Rfm = pend.SR / T, pend.SRf / T
    W = so3.hat(params.earth_rate_ned)
    I3, Z = jnp.eye(3), jnp.zeros((3, 3))
    return jnp.block(
        [
            [Z, I3, Z, Z, Z],
            [Z, -2.0 * W, -so3.hat(Rfm), -Rm, Z],
            [Z, Z, -W, Z, -Rm],
            [Z, Z, Z, -params.noise.inv_tau_a * I3, Z],
            [Z, Z, Z, Z, -params.noise.inv_tau_g * I3],
        ]
    )


class FilterState(eqx.Module):
    """Nominal state and error covariance (15 x 15, ERROR_STATE order); ``pending`` holds the
    not yet applied error dynamics in the ESKF's deferred-covariance mode (:class:`PendingCov`),
    the IMU preintegration of the preintegrated UKF-M
    (:class:`jaxslam.filters.nav_ukfm.PreintPending`), else None."""

    x: ins.NavState
    P: Float[Array, "15 15"]
    pending: PendingCov | None = None


class UpdateResult(eqx.Module):
    """Diagnostics of one measurement update (thesis 5.7.2)."""

    innovation: Float[Array, " d"]
    S: Float[Array, "d d"]
    nis: Float[Array, ""]
    loglik: Float[Array, ""]
    accepted: Bool[Array, ""]
    attempted: Bool[Array, ""]


def discrete_process_noise(
    x: ins.NavState,
    gyro: Array,
    accel: Array,
    dt: Array,
    params: ins.InsParams,
    method: str = "series",
) -> tuple[Array, Array]:
    """``(F, Qd)`` of one IMU step of length ``dt``.

    method "series" (default; Taylor order 6 of the Van Loan block, equal to "expm" to ~1e-13 at
    IMU rates, see tests) or "expm" (Pade)."""
    A = ins.error_dynamics(x, gyro, accel, params)
    G = ins.noise_input_matrix(x)
    Qc = ins.continuous_noise_cov(params.noise)
    GQGt = G @ Qc @ G.T
    if method == "expm":
        return van_loan(A, GQGt, dt)
    if method == "series":
        # order 3 is exact to ~1e-7 for |A| dt ~ 0.05 (200 Hz); a long step (IMU gap) goes to
        # the Pade exponential
        small = jnp.max(jnp.sum(jnp.abs(A), axis=0)) * dt <= 0.1
        return jax.lax.cond(
            small, lambda: van_loan_series(A, GQGt, dt, order=3), lambda: van_loan(A, GQGt, dt)
        )
    raise ValueError(f"unknown discretisation method {method!r}")


def predict(
    fs: FilterState,
    gyro: Float[Array, "3"],
    accel: Float[Array, "3"],
    dt: Float[Array, ""],
    params: ins.InsParams,
    method: str = "series",
) -> FilterState:
    """Propagate over ``dt`` (s) with one mean-rate IMU sample. ``dt = 0`` is an exact no-op."""
    F, Qd = discrete_process_noise(fs.x, gyro, accel, dt, params, method)
    x = ins.propagate(fs.x, gyro, accel, dt, params)
    P = symmetrize(F @ fs.P @ F.T + Qd)
    return FilterState(x=x, P=P, pending=fs.pending)


def predict_deferred(
    fs: FilterState,
    gyro: Float[Array, "3"],
    accel: Float[Array, "3"],
    dt: Float[Array, ""],
    params: ins.InsParams,
    interval_s: float = 0.05,
) -> FilterState:
    """Nominal propagation every IMU step; covariance propagated every ``interval_s``.

    The error dynamics of the steps in between are averaged, ``A = sum A_k dt_k / T`` and the
    same for ``G Qc G^T``, and discretised once over ``T = sum dt_k`` by the Van Loan series
    (with squaring). This is the lower-rate covariance propagation of Groves (2013, 14.2.5):
    ``A`` varies slowly over tens of milliseconds, the error is second order in that variation
    (tests bound it against per-step propagation), and it makes the ESKF several times faster.
    :func:`flush` must be called before an update and wherever ``P`` is read."""
    pend = fs.pending if fs.pending is not None else PendingCov.zeros(fs.P.dtype)
    R = fs.x.R
    Rf = _kins.mv(R, accel - fs.x.ba)
    pend = PendingCov(SR=pend.SR + R * dt, SRf=pend.SRf + Rf * dt, T=pend.T + dt)
    fs = FilterState(x=ins.propagate(fs.x, gyro, accel, dt, params), P=fs.P, pending=pend)
    return jax.lax.cond(pend.T >= interval_s, lambda f: flush(f, params), lambda f: f, fs)


def flush(fs: FilterState, params: ins.InsParams) -> FilterState:
    """Apply the pending error dynamics to ``P`` (no-op when nothing is pending):
    ``(F, Qd) = VanLoan(A_bar, G Qc G^T, T)``, ``P <- F P F^T + Qd``."""
    pend = fs.pending
    if pend is None:
        return fs

    def do(fs):
        T = pend.T
        F, Qd = van_loan_auto(pending_dynamics(pend, params), constant_noise_cov(params.noise), T)
        P = symmetrize(F @ fs.P @ F.T + Qd)
        return FilterState(x=fs.x, P=P, pending=PendingCov.zeros(fs.P.dtype))

    return jax.lax.cond(pend.T > 0.0, do, lambda f: f, fs)


def reset_jacobian(dx: Float[Array, "15"]) -> Float[Array, "15 15"]:
    """``G = d local(x (+) dx, x (+) d) / d d`` at ``d = dx``: the identity except the attitude
    block ``J_l(dtheta)`` (``Exp(dtheta + e) Exp(-dtheta) = Exp(J_l(dtheta) e)`` to first order,
    left perturbation; the other components are additive). Closed form of the forward-mode
    Jacobian of :func:`jaxslam.models.ins.local` after :func:`~jaxslam.models.ins.retract`
    (tests: equal to it to 1e-13), which costs 15 tangent copies of an SO(3) exp and log per
    update. :func:`update` applies it to the attitude rows and columns of ``P`` only."""
    G = jnp.eye(ins.ERROR_DIM, dtype=dx.dtype)
    return G.at[6:9, 6:9].set(so3.jac_left(dx[6:9]))


def _chol_small(M: Float[Array, "d d"]) -> tuple[Float[Array, "d d"], Bool[Array, ""]]:
    """Lower Cholesky factor of a symmetric ``d x d`` matrix, ``d <= 3``, in closed form (the
    unblocked ``potf2`` recurrence, elementwise ops only: XLA fuses it with its neighbours
    instead of a LAPACK call per update), and whether ``M`` factored (every pivot ``> 0``, as
    ``jnp.linalg.cholesky``). From the first pivot that is not positive on, the pivots are
    replaced by 1 and the other entries by 0: the factor is then finite garbage (``ok`` False)
    and its derivative is never ``0 * inf`` (under ``vmap`` the caller's ``cond`` is a select,
    so both branches are differentiated)."""
    d = M.shape[0]
    L = [[None] * d for _ in range(d)]
    ok = jnp.all(jnp.isfinite(M))
    for j in range(d):
        piv = M[j, j]
        for k in range(j):
            piv = piv - L[j][k] * L[j][k]
        ok = jnp.logical_and(ok, piv > 0.0)
        L[j][j] = jnp.sqrt(jnp.where(ok, piv, 1.0))
        for i in range(j + 1, d):
            a = M[i, j]
            for k in range(j):
                a = a - L[i][k] * L[j][k]
            L[i][j] = jnp.where(ok, a, 0.0) / L[j][j]
    z = jnp.zeros((), M.dtype)
    rows = [jnp.stack([L[i][j] if j <= i else z for j in range(d)]) for i in range(d)]
    return jnp.stack(rows), ok


def _fwd_small(L: Float[Array, "d d"], b: Float[Array, "d ..."]) -> Float[Array, "d ..."]:
    """``L^-1 b`` by forward substitution (elementwise, ``d <= 3``)."""
    z = []
    for i in range(L.shape[0]):
        r = b[i]
        for k in range(i):
            r = r - L[i, k] * z[k]
        z.append(r / L[i, i])
    return jnp.stack(z)


def _bwd_small(L: Float[Array, "d d"], b: Float[Array, "d ..."]) -> Float[Array, "d ..."]:
    """``L^-T b`` by back substitution (elementwise, ``d <= 3``)."""
    d = L.shape[0]
    z = [None] * d
    for i in reversed(range(d)):
        r = b[i]
        for k in range(i + 1, d):
            r = r - L[k, i] * z[k]
        z[i] = r / L[i, i]
    return jnp.stack(z)


def _factor_small(S: Float[Array, "d d"]) -> Float[Array, "d d"]:
    """``safe_cholesky(S)`` for ``d <= 3``: the closed form, and the repaired factorisation
    (eigenvalue floor, ``gaussian.safe_cholesky``) under a ``cond`` only when it fails. Under
    ``vmap`` with a batched ``S`` (tuning over candidate parameters) the ``cond`` is a select
    and both branches run: no faster than LAPACK there, and still finite."""
    L, ok = _chol_small(S)
    return jax.lax.cond(ok, lambda S: L, safe_cholesky, S)


def update(
    fs: FilterState,
    h: Callable[[ins.NavState], Array],
    y: Float[Array, " d"],
    R: Float[Array, "d d"],
    *,
    available: Bool[Array, ""] | bool = True,
    gate: Float[Array, ""] | float = jnp.inf,
    residual: Callable[[Array, Array], Array] | None = None,
) -> tuple[FilterState, UpdateResult]:
    """ESKF measurement update with gating.

    h: measurement function of the nominal state; y: measurement; R: its covariance;
    available: when False nothing changes (static shapes under scan);
    gate: chi-square threshold on the NIS (inf = no gating): updates above it are not applied and
    reported with ``accepted = False``; residual(y, yhat): innovation (default ``y - yhat``, use
    an angle wrap for headings).

    Covariance: the Joseph form ``(I - K H) P (I - K H)^T + K R K^T``, evaluated as
    ``A - (A H^T - K R) K^T`` with ``A = P - K (H P)`` (the same expression expanded: every
    product has the measurement dimension ``d`` on one side), then the reset ``G P G^T`` on the
    attitude rows and columns only. For ``d <= 3`` (antenna positions, headings) the Cholesky
    factor of ``S`` and its solves are closed-form elementwise code.
    """
    x, P = fs.x, fs.P
    zero = jnp.zeros(ins.ERROR_DIM, dtype=P.dtype)
    yhat, H = h(x), jax.jacfwd(lambda d: h(ins.retract(x, d)))(zero)
    nu = (y - yhat) if residual is None else residual(y, yhat)
    dm = nu.shape[0]
    HP = H @ P
    S = symmetrize(HP @ H.T + R)
    if dm <= 3:
        L_S = _factor_small(S)
        KT = _bwd_small(L_S, _fwd_small(L_S, HP))  # S^-1 H P = K^T (d, 15)
        z = _fwd_small(L_S, nu)
        nis = jnp.sum(z * z)
        logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(L_S)))
        ll = -0.5 * (nis + logdet + dm * math.log(2.0 * math.pi))
    else:
        L_S = safe_cholesky(S)
        KT = cho_solve(L_S, HP)
        nis, ll = nis_and_loglik(nu, S, L_S)
    K = KT.T
    accepted = jnp.logical_and(available, nis <= gate)
    dx = jnp.sum(KT * nu[:, None], axis=0)
    x_plus = ins.retract(x, dx)
    # rank-d terms as broadcast products (they fuse; the products over the 15 states stay dots)
    A = P - _kins.mm_terms(K, HP)
    P_plus = A - _kins.mm_terms(A @ H.T - _kins.mm_terms(K, R), KT)
    # reset G P G^T, G = reset_jacobian(dx): the identity except J_l(dtheta) on the attitude block
    J = so3.jac_left(dx[6:9])
    P_plus = P_plus.at[6:9, :].set(J @ P_plus[6:9, :])
    P_plus = symmetrize(P_plus.at[:, 6:9].set(P_plus[:, 6:9] @ J.T))
    new = FilterState(x=x_plus, P=P_plus, pending=fs.pending)
    out = jax.tree_util.tree_map(lambda a, b: jnp.where(accepted, a, b), new, fs)
    diag = UpdateResult(
        innovation=nu,
        S=S,
        nis=nis,
        loglik=ll,
        accepted=accepted,
        attempted=jnp.asarray(available),
    )
    return out, diag
