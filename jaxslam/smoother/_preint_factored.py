"""Factored preintegration: the per-sample GTSAM recursion re-associated for speed (private).

Same results as the literal recursion of `_preint_scan` (tested to ~1e-15 against it and GTSAM),
organised so that only the genuinely sequential parts run in ``lax.scan``, with short bodies and
one packed array as carry, and everything linear runs as array operations over all samples.

Linear covariance propagation is a sum over samples ``k`` of the noise injected at ``k`` and
carried to the end by ``Phi(N, k+1) = A_{N-1} ... A_{k+1}`` (exact algebra)::

    P_N  = sum_k dt_k (Pa_k Sigma_a Pa_k^T + Pg_k Sigma_g Pg_k^T) + integration term
    H_ba = -sum_k dt_k Pa_k,   H_bg = -sum_k dt_k Pg_k

with ``Pa_k = Phi(N, k+1) B_k / dt_k`` and ``Pg_k = Phi(N, k+1) C_k / dt_k`` (B, C carry a
factor ``dt``, the measurement covariances ``Sigma / dt``).  Combined form: a bias step injected at
``k`` reaches the navigation block through ``S_k = sum_{m>k} dt_m [Pa_m, Pg_m]`` (GTSAM's
``F = [[A, B, C], [0, I]]``), so ``P_nn += sum_k dt_k S_k Sigma_b S_k^T``,
``P_nb = sum_k dt_k S_k Sigma_b`` and ``P_bb = T Sigma_b``.

* **Manifold** (Forster et al. 2017 eqs. 59-63 re-expressed): in the chart with all errors
  rotated into body frame ``i`` (``e = (dR e_theta, dR e_p, dR e_v)`` for GTSAM's
  component-wise errors ``e_*``), the transition has the closed form::

      e_theta,N = e_theta,k+1
      e_v,N     = e_v,k+1 - [dV_N - dV_k+1]x e_theta,k+1
      e_p,N     = e_p,k+1 + tau_k e_v,k+1 - [dP_N - dP_k+1 - tau_k dV_k+1]x e_theta,k+1

  (``tau_k = T - t_{k+1}``), so only ``(dR, dV, dP)`` need a scan; the result is mapped back to
  GTSAM's chart with ``diag(dR_N^T, dR_N^T, dR_N^T)``.
* **Tangent** (GTSAM's default): ``theta`` is an Euler recursion in tangent coordinates (forward
  scan); with ``A = [[A00, 0, 0], [A10, I, dt I], [A20, 0, I]]`` the rows
  ``Z_k = d(theta, p, v)_N / d theta_k`` (9x3) obey ``Z_k = Z_{k+1} A00_k + [0; A10_k + tau_k A20_k;
  A20_k]``, ``Z_N = [I; 0; 0]`` (backward scan).

Chunks: long intervals are cut into chunks of ``chunk`` samples processed in sequence (an outer
scan) so that the per-sample arrays of one chunk stay in cache (on a busy 2-core machine a
100k-sample interval processed at once is ~10x slower than in 2048-sample chunks); chunk results
compose exactly: ``P <- Phi_c P Phi_c^T + P_c``, ``H <- Phi_c H + H_c`` with the chunk transition
``Phi_c`` (15x15 ``[[Phi_c, -H_c], [0, I]]`` for the combined form).

Layout: per-sample quantities are stored structure-of-arrays, vectors ``(3, N)`` and matrices
``(r, c, N)``, so that every operation is a contiguous vector operation over the samples; small
matrix products are unrolled into broadcast multiply-adds (`_mm`), which XLA fuses, and every
``lax.scan`` carries one packed array.  Masked samples get ``dt = 0`` and zero measurements,
which makes every step an exact identity.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array

from jaxslam.kernels._trig import sincos
from jaxslam.smoother._preint_params import PreintegrationParams

# ------------------------------------------------------------------------------ SoA helpers
# Vectors v: (3, ...); matrices M: (r, c, ...); trailing axes are the samples.


def _cross(a: Array, b: Array) -> Array:
    """Cross product on the first axis."""
    return jnp.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _dot(a: Array, b: Array) -> Array:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _mm(A: Array, B: Array) -> Array:
    """Per-sample matrix product ``(r, m, ...) x (m, c, ...) -> (r, c, ...)``, written as ``m``
    broadcast multiply-adds (XLA fuses them into one loop; a ``sum`` over a broadcast product
    or a batched ``dot`` is 5-15x slower for these shapes on CPU)."""
    out = A[:, 0][:, None] * B[0][None]
    for j in range(1, A.shape[1]):
        out = out + A[:, j][:, None] * B[j][None]
    return out


def _mm_const(A: Array, K: Array) -> Array:
    """``A @ K`` with a constant ``K`` (m, c): ``(r, m, ...) -> (r, c, ...)``."""
    Kb = K.reshape(K.shape + (1,) * (A.ndim - 2))
    out = A[:, 0][:, None] * Kb[0][None]
    for j in range(1, A.shape[1]):
        out = out + A[:, j][:, None] * Kb[j][None]
    return out


def _mv(A: Array, v: Array) -> Array:
    """Per-sample ``A v``: ``(r, 3, ...) x (3, ...) -> (r, ...)`` (unrolled like `_mm`)."""
    return A[:, 0] * v[0] + A[:, 1] * v[1] + A[:, 2] * v[2]


def _outer(a: Array, b: Array) -> Array:
    return a[:, None] * b[None, :]


def _eye_like(x: Array) -> Array:
    """Identity ``(3, 3, ...)`` broadcast over the trailing axes of the scalar field ``x``."""
    return jnp.eye(3, dtype=x.dtype).reshape((3, 3) + (1,) * x.ndim) * jnp.ones_like(x)


def _skew(v: Array) -> Array:
    z = jnp.zeros_like(v[0])
    return jnp.stack([jnp.stack([z, -v[2], v[1]]), jnp.stack([v[2], z, -v[0]]), jnp.stack([-v[1], v[0], z])])


def _cross_cols(v: Array, M: Array) -> Array:
    """``[v]x M`` column by column: ``(3, ...) x (3, c, ...)``."""
    return jnp.stack([v[1][None] * M[2] - v[2][None] * M[1],
                      v[2][None] * M[0] - v[0][None] * M[2],
                      v[0][None] * M[1] - v[1][None] * M[0]])  # fmt: skip


def _coeffs(x: Array) -> tuple[Array, Array, Array, Array, Array]:
    """SO(3) series in ``x = theta^2``: ``A = sin t/t``, ``B = (1-cos t)/t^2``,
    ``C = (t - sin t)/t^3``, ``D = 1/t^2 - cot(t/2)/(2t)`` (the ``[w]x^2`` coefficient of
    ``J_r^-1``) and ``dD = dD/dx``.  Taylor series for ``x < 1e-2`` (truncation < 1e-19 relative;
    the closed forms lose accuracy by cancellation at small angles), double ``where`` so the
    gradients stay finite at zero.  One `jaxslam.kernels.sincos` of the half angle serves all
    (``sin t = 2 sin(t/2) cos(t/2)``): XLA:CPU's own float64 ``sin``/``cos`` run element by
    element, ~8x slower than this vectorised one."""
    small = x < 1e-2
    x2 = jnp.where(small, 1.0, x)
    t = jnp.sqrt(x2)
    half, ch = sincos(0.5 * t)
    # stored once: XLA would recompute the sincos inside every fusion that reads it (one per
    # coefficient below)
    half, ch = _keep(half), _keep(ch)
    s = 2.0 * half * ch
    cot_h = ch / half
    A = jnp.where(small, 1 - x / 6 + x**2 / 120 - x**3 / 5040 + x**4 / 362880 - x**5 / 39916800, s / t)
    B = jnp.where(
        small, 0.5 - x / 24 + x**2 / 720 - x**3 / 40320 + x**4 / 3628800 - x**5 / 479001600, 2 * half * half / x2
    )
    C = jnp.where(
        small, 1 / 6 - x / 120 + x**2 / 5040 - x**3 / 362880 + x**4 / 39916800 - x**5 / 6227020800, (t - s) / (x2 * t)
    )
    D = jnp.where(
        small,
        1 / 12 + x / 720 + x**2 / 30240 + x**3 / 1209600 + x**4 / 47900160 + x**5 * (691 / 1307674368000),
        1 / x2 - cot_h / (2 * t),
    )
    dD = jnp.where(
        small,
        1 / 720 + 2 * x / 30240 + 3 * x**2 / 1209600 + 4 * x**3 / 47900160 + 5 * x**4 * (691 / 1307674368000),
        -1 / (x2 * x2) + (t / (half * half) + 2 * cot_h) / (8 * x2 * t),
    )
    return A, B, C, D, dD


def _exp_apply(theta: Array, a: Array) -> Array:
    """``Exp(theta) a = a + A theta x a + B theta x (theta x a)``."""
    A, B, _, _, _ = _coeffs(_dot(theta, theta))
    ta = _cross(theta, a)
    return a + A * ta + B * _cross(theta, ta)


def _jr_inv_apply(theta: Array, w: Array) -> Array:
    """``J_r(theta)^-1 w = w + theta x w / 2 + D theta x (theta x w)``."""
    _, _, _, D, _ = _coeffs(_dot(theta, theta))
    tw = _cross(theta, w)
    return w + 0.5 * tw + D * _cross(theta, tw)


def _so3_mats(theta: Array) -> tuple[Array, Array, Array, Array]:
    """``(Exp, J_r, J_r^-1, coeffs)`` from ``[t]x^2 = t t^T - |t|^2 I``:
    ``Exp = (1-Bx) I + A[t]x + B t t^T``, ``J_r = (1-Cx) I - B[t]x + C t t^T``,
    ``J_r^-1 = (1-Dx) I + [t]x/2 + D t t^T``."""
    x = _dot(theta, theta)
    # the coefficients stored once (`_keep`): else their sqrt / sincos / divisions are evaluated
    # again inside the fusion of each matrix entry that reads them (27 of them); bit-identical,
    # 10^5 samples ~10 % faster (interleaved in one process, 2026-12-25)
    A, B, C, D, dD = (_keep(k) for k in _coeffs(x))
    I, W, TT = _eye_like(x), _skew(theta), _outer(theta, theta)
    R = (1 - B * x) * I + A * W + B * TT
    Jr = (1 - C * x) * I - B * W + C * TT
    Jri = (1 - D * x) * I + 0.5 * W + D * TT
    return R, Jr, Jri, (x, D, dD)


def _keep(y: Array) -> Array:
    """``y / (1 + 0 y)``: exactly ``y`` (finite ``y``), but computed once and stored instead of
    recomputed inside every consumer fusion.  XLA's fusion pass duplicates cheap elementwise
    producers (such as the SO(3) matrices' entries) into each of their consumers and does not
    duplicate a division, which it cannot fold here (``0 y`` is not folded for floats; a
    divisor broadcast from a scalar would be: XLA rewrites ``y / broadcast(c)`` as
    ``y * broadcast(1 / c)`` and the barrier would be gone under ``vmap``).  Tangent chunk
    1.4-2x faster with the marked intermediates kept (10^5 samples, interleaved in one
    process, 2026-12-24), bit-identical."""
    return y / (1.0 + 0.0 * y)


def _scan_packed(body, init: Array, xs: Array, reverse: bool = False) -> tuple[Array, Array]:
    """``lax.scan`` with one flat array as carry and as per-step input/output: on XLA:CPU a
    tuple carry of several small buffers costs about ten times more per iteration."""
    return jax.lax.scan(body, init, xs, reverse=reverse)


def _reverse_exclusive_cumsum(x: Array) -> Array:
    """``out[..., k] = sum_{m > k} x[..., m]`` (samples on the last axis)."""
    shape = x.shape
    flat = x.reshape(-1, shape[-1]).T
    _, out = _scan_packed(lambda s, xk: (s + xk, s), jnp.zeros_like(flat[0]), flat, reverse=True)
    return out.T.reshape(shape)


def _blocks(n: int) -> tuple[int, int]:
    """``(n_blocks, block_len)`` with ``n_blocks * block_len >= n``, both about ``sqrt(n)``."""
    nb = max(1, int(round(n**0.5)))
    return nb, -(-n // nb)


def _to_blocks(x: Array, nb: int, bl: int, fill: float = 0.0) -> Array:
    """``(..., n) -> (bl, ..., nb)``: samples split into ``nb`` consecutive blocks, the in-block
    index leading (the scan axis) and the block index last (vector lanes)."""
    n = x.shape[-1]
    x = jnp.concatenate([x, jnp.full(x.shape[:-1] + (nb * bl - n,), fill, x.dtype)], axis=-1)
    x = x.reshape(x.shape[:-1] + (nb, bl))
    return jnp.moveaxis(x, -1, 0)


def _lanes_to_samples(y: Array, n: int) -> Array:
    """``(..., bl, nb) -> (..., n)`` (sample ``b * bl + k`` from block ``b``, step ``k``)."""
    y = jnp.swapaxes(y, -1, -2)
    return y.reshape(y.shape[:-2] + (-1,))[..., :n]


def _backward_affine(L: Array, c: Array, Z_end: Array) -> Array:
    """``Z_{k+1}`` for ``k = 0..N-1`` of the backward recursion ``Z_k = Z_{k+1} L_k + c_k``.

    ``L`` (m, m, N), ``c`` (r, m, N), ``Z_N = Z_end`` (r, m).  Blocked: inside every block the
    pair ``[Lam; Gam]`` with ``Z_k = Z_blockend Lam_k + Gam_k`` follows the same recursion from
    ``[I; 0]``, all blocks at once in vector lanes; the ``Z`` at the block ends then follow from a
    short sequential pass over the blocks.  Exact algebra (only the rounding is re-associated)."""
    r, m, n = c.shape
    nb, bl = _blocks(n)
    eye = jnp.eye(m, dtype=c.dtype)
    Lb = _to_blocks(L - eye[:, :, None], nb, bl) + eye[None, :, :, None]  # padding: identity maps
    cb = _to_blocks(c, nb, bl)
    xs = jnp.concatenate([Lb, cb], axis=1)  # (bl, m + r, m, nb)
    init = jnp.concatenate([jnp.broadcast_to(eye[:, :, None], (m, m, nb)), jnp.zeros((r, m, nb), c.dtype)], 0)

    def body(lg, x):
        new = _mm(lg, x[:m])
        return new.at[m:].add(x[m:]), lg

    lg_start, lg_next = jax.lax.scan(body, init, xs, reverse=True)  # lg_next[k]: value at k + 1

    def blocks_body(Z, lg):  # Z at the block's end -> Z at its start
        return Z @ lg[:m] + lg[m:], Z

    _, Z_ends = jax.lax.scan(blocks_body, Z_end, jnp.moveaxis(lg_start, -1, 0), reverse=True)  # (nb, r, m)
    lg_next = jnp.moveaxis(lg_next, 0, 2)  # (m + r, m, bl, nb)
    out = _mm(jnp.moveaxis(Z_ends, 0, -1)[:, :, None, :], lg_next[:m]) + lg_next[m:]
    return _lanes_to_samples(out, n)


def _forward_navstate(E: Array, a: Array, dt: Array):
    """States ``(dR, dV, dP, t)`` before every sample of ``dR+ = dR E``, ``dV+ = dV + dR a dt``,
    ``dP+ = dP + dV dt + dR a dt^2/2``, ``t+ = t + dt``, and the final state.

    Blocked like `_backward_affine`: each block integrates from the identity in vector lanes,
    the block start states follow from composing the block increments in order
    (``X (.) Y = (R_X R_Y, V_X + R_X V_Y, P_X + V_X t_Y + R_X P_Y, t_X + t_Y)``), and every sample's
    state is ``start (.) local``."""
    n = dt.shape[0]
    nb, bl = _blocks(n)
    eye = jnp.eye(3, dtype=E.dtype)
    xs = jnp.concatenate(
        [(_to_blocks(E - eye[:, :, None], nb, bl) + eye[None, :, :, None]).reshape(bl, 9, nb),
         _to_blocks(a, nb, bl), _to_blocks(dt, nb, bl)[:, None]], axis=1)  # fmt: skip  (bl, 13, nb)
    init = jnp.concatenate([jnp.broadcast_to(eye.reshape(9, 1), (9, nb)), jnp.zeros((7, nb), E.dtype)], 0)

    def body(c, x):
        R, V, P, t = c[:9].reshape(3, 3, nb), c[9:12], c[12:15], c[15]
        Ek, ak, hk = x[:9].reshape(3, 3, nb), x[9:12], x[12]
        Ra = R[:, 0] * ak[0] + R[:, 1] * ak[1] + R[:, 2] * ak[2]
        new = jnp.concatenate(
            [_mm(R, Ek).reshape(9, nb), V + Ra * hk, P + V * hk + 0.5 * hk * hk * Ra, (t + hk)[None]], 0
        )
        return new, c

    local_end, local = jax.lax.scan(body, init, xs)  # local: (bl, 16, nb) before each step

    def compose(X, Y):
        RX, VX, PX, tX = X[:9].reshape(3, 3), X[9:12], X[12:15], X[15]
        RY, VY, PY, tY = Y[:9].reshape(3, 3), Y[9:12], Y[12:15], Y[15]
        return jnp.concatenate([(RX @ RY).reshape(9), VX + RX @ VY, PX + VX * tY + RX @ PY, (tX + tY)[None]])

    final, starts = jax.lax.scan(lambda X, Y: (compose(X, Y), X), init[:, 0], local_end.T)  # (nb, 16)
    S = starts.T[:, None, :]  # (16, 1, nb) broadcast over the in-block steps
    loc = jnp.moveaxis(local, 0, 1)  # (16, bl, nb)
    RS, VS, PS, tS = S[:9].reshape(3, 3, 1, nb), S[9:12], S[12:15], S[15]
    RL, VL, PL, tL = loc[:9].reshape(3, 3, bl, nb), loc[9:12], loc[12:15], loc[15]
    R = _mm(RS, RL)
    V = VS + _mv(RS, VL)
    P = PS + VS * tL + _mv(RS, PL)
    t = tS + tL
    traj = jnp.concatenate([R.reshape(9, bl, nb), V, P, t[None]], 0)
    return _lanes_to_samples(traj, n), final


# ------------------------------------------------------------------------------ shared pieces


def _prepare(params: PreintegrationParams, bias_hat, acc, gyro, dt, mask):
    """Corrected body-frame samples ``(3, N)``, effective ``dt`` (0 when masked) and, with a
    sensor pose, ``d a / d w_u`` per sample ``(3, 3, N)`` (else ``None``)."""
    acc = jnp.asarray(acc, dtype=jnp.float64)
    gyro = jnp.asarray(gyro, dtype=jnp.float64)
    n = acc.shape[0]
    dt = jnp.broadcast_to(jnp.asarray(dt, dtype=jnp.float64), (n,))
    mask = jnp.ones((n,), dtype=bool) if mask is None else jnp.asarray(mask, dtype=bool)
    bias_hat = jnp.asarray(bias_hat, dtype=jnp.float64)
    dt = jnp.where(mask, dt, 0.0)
    acc = jnp.where(mask[:, None], acc, 0.0).T
    gyro = jnp.where(mask[:, None], gyro, 0.0).T
    if params.body_P_sensor is None:
        a, w, da_dw = acc - bias_hat[:3, None], gyro - bias_hat[3:, None], None
    else:
        a, w, da_dw = _correct_soa(params, acc, gyro, bias_hat)
    a = jnp.where(mask[None], a, 0.0)
    w = jnp.where(mask[None], w, 0.0)
    return bias_hat, a, w, dt, da_dw


def _correct_soa(params, acc, gyro, bias_hat):
    """SoA version of `correct_measurements` with a sensor pose (``(3, N)`` inputs)."""
    bRs, arm = params.body_P_sensor
    a_u = acc - bias_hat[:3, None]
    w_u = gyro - bias_hat[3:, None]
    w = bRs @ w_u
    a = bRs @ a_u - _cross(w, _cross(w, jnp.broadcast_to(arm[:, None], w.shape)))
    # d/dw_u of -[w]x^2 r, w = bRs w_u:  -((w.r) I + w r^T) bRs + 2 r w_u^T
    wr = _dot(w, jnp.broadcast_to(arm[:, None], w.shape))
    M = wr * _eye_like(wr) + _outer(w, jnp.broadcast_to(arm[:, None], w.shape))
    da_dw = -_mm_const(M, bRs) + 2.0 * _outer(jnp.broadcast_to(arm[:, None], w.shape), w_u)
    return a, w, da_dw


def _apply_extrinsics(params, Pa, Pg, da_dw):
    """GTSAM's sensor-pose chain rule: ``Pg <- Pg bRs + Pa da/dw_u``, ``Pa <- Pa bRs``."""
    if params.body_P_sensor is None:
        return Pa, Pg
    bRs = params.body_P_sensor[0]
    return _mm_const(Pa, bRs), _mm_const(Pg, bRs) + _mm(Pa, da_dw)


def _gram(X: Array, K: Array, Y: Array, weight: Array) -> Array:
    """``sum_k weight_k X_k K Y_k^T`` for ``X, Y`` (r, c, N), constant ``K`` (c, c): one GEMM."""
    return jnp.einsum("ian,jan->ij", _mm_const(X, K) * weight, Y)


def _acc_block(params, M: Array, c: Array, dt: Array) -> Array:
    """``sum_k dt_k Pa_k Sigma_a Pa_k^T`` for the structured ``Pa_k = [0; c_k M_k; M_k] S``
    (``S = bRs`` with a sensor pose, else ``I``): with ``U_k = M_k (S Sigma_a S^T) M_k^T`` it is
    ``[[0, 0, 0], [0, sum c^2 U, sum c U], [0, sum c U, sum U]]`` (dt-weighted sums)."""
    Sa = params.accelerometer_covariance
    if params.body_P_sensor is not None:
        bRs = params.body_P_sensor[0]
        Sa = bRs @ Sa @ bRs.T
    U = _mm(_mm_const(M, Sa), jnp.swapaxes(M, 0, 1)) * dt
    U0, U1, U2 = jnp.sum(U, axis=-1), jnp.sum(U * c, axis=-1), jnp.sum(U * (c * c), axis=-1)
    Z = jnp.zeros((3, 3))
    return jnp.block([[Z, Z, Z], [Z, U2, U1], [Z, U1, U0]])


def _covariance(params, M, c, Pa, Pg, dt, cov_dim, extra_pp):
    """Assemble the 9x9 (or 15x15 combined) covariance from the propagated input Jacobians:
    ``Pa = [0; c M; M] (bRs)`` (given both ways: `_acc_block` uses the structure) and ``Pg``."""
    P = _acc_block(params, M, c, dt) + _gram(Pg, params.gyroscope_covariance, Pg, dt)
    P = P.at[3:6, 3:6].add(extra_pp)
    P = 0.5 * (P + P.T)
    if cov_dim == 9:
        return P
    S = _reverse_exclusive_cumsum(jnp.concatenate([Pa, Pg], axis=1) * dt)  # (9, 6, N)
    Sb = jax.scipy.linalg.block_diag(params.bias_acc_covariance, params.bias_omega_covariance)
    P_nn = P + _gram(S, Sb, S, dt)
    P_nb = jnp.sum(_mm_const(S, Sb) * dt, axis=-1)
    P_bb = jnp.sum(dt) * Sb
    P_nn = 0.5 * (P_nn + P_nn.T)
    return jnp.block([[P_nn, P_nb], [P_nb.T, P_bb]])


# ------------------------------------------------------------------------------ chunks
# A chunk function maps (start state, samples of one chunk) to the end state and the chunk's
# transition Phi (9x9), covariance P_c (from zero) and input Jacobians H_c = -sum dt [Pa, Pg]
# (9x6) in a chart where chunks compose exactly (see `_combine`).


def _manifold_chunk(params, start, a, w, dt, da_dw, cov_dim):
    """Manifold chunk in the frame-i chart of the *interval* (errors rotated into body frame i):
    computed in the chunk's own frame (from the identity) and rotated by the start attitude."""
    n = dt.shape[0]
    R_s, V_s, P_s, t_s = start
    E, Jr, _, _ = _so3_mats(w * dt)
    traj, final = _forward_navstate(E, a, dt)  # (16, N): local state before each sample
    R_N, V_N, P_N, T = final[:9].reshape(3, 3), final[9:12], final[12:15], final[15]
    nxt = jnp.concatenate([traj[:, 1:], final[:, None]], axis=1)  # local state after each sample
    R_k, R_k1 = traj[:9].reshape(3, 3, n), nxt[:9].reshape(3, 3, n)
    V_k1, P_k1, t_k1 = nxt[9:12], nxt[12:15], nxt[15]
    tau = T - t_k1
    av = V_N[:, None] - V_k1
    bp = P_N[:, None] - P_k1 - tau * V_k1
    c = 0.5 * dt + tau

    G = _mm(R_k1, Jr)  # frame-i rotation error per unit dt of gyro input
    Pg = jnp.concatenate([G, -_cross_cols(bp, G), -_cross_cols(av, G)], axis=0)  # (9, 3, N) [theta, p, v]
    Pa = jnp.concatenate([jnp.zeros_like(R_k), c * R_k, R_k], axis=0)
    # GTSAM propagates the manifold bias Jacobians without the sensor-pose chain rule (see
    # ManifoldPreintegration.update): keep the unmodified ones apart.
    H_raw = -jnp.concatenate([jnp.sum(Pa * dt, axis=-1), jnp.sum(Pg * dt, axis=-1)], axis=1)
    Pa, Pg = _apply_extrinsics(params, Pa, Pg, da_dw)
    H = H_raw if params.body_P_sensor is None else -jnp.concatenate(
        [jnp.sum(Pa * dt, axis=-1), jnp.sum(Pg * dt, axis=-1)], axis=1)  # fmt: skip
    # Integration noise Sigma_i dt enters GTSAM's chart at k+1: dR_{k+1} Sigma_i dR_{k+1}^T in frame i.
    extra = _gram(R_k1, params.integration_covariance, R_k1, dt)
    P = _covariance(params, R_k, c, Pa, Pg, dt, cov_dim, extra)
    I3, Z3 = jnp.eye(3), jnp.zeros((3, 3))
    Phi = jnp.block([[I3, Z3, Z3], [-_skew(P_N), I3, T * I3], [-_skew(V_N), Z3, I3]])
    D = jax.scipy.linalg.block_diag(R_s, R_s, R_s)
    Dc = jax.scipy.linalg.block_diag(D, *([jnp.eye(3)] * ((cov_dim - 9) // 3)))
    end = (R_s @ R_N, V_s + R_s @ V_N, P_s + V_s * T + R_s @ P_N, t_s + T)
    return end, D @ Phi @ D.T, Dc @ P @ Dc.T, D @ H, D @ H_raw


def _tangent_chunk(params, start, a, w, dt, da_dw, cov_dim):
    """Tangent chunk in GTSAM's tangent chart, starting from the interval's ``(theta, p, v)``."""
    th0, p0, v0 = start

    def forward(c, x):
        th, p, v, t = c[:3], c[3:6], c[6:9], c[9]
        ak, wk, hk = x[:3], x[3:6], x[6]
        an = _exp_apply(th, ak)
        new = jnp.concatenate(
            [th + _jr_inv_apply(th, wk) * hk, p + v * hk + 0.5 * hk * hk * an, v + an * hk, (t + hk)[None]]
        )
        return new, c[jnp.array([0, 1, 2, 9])]

    xs = jnp.concatenate([a, w, dt[None]], axis=0).T
    final, traj = _scan_packed(forward, jnp.concatenate([th0, p0, v0, jnp.zeros(1)]), xs)
    th, t_k = traj.T[:3], traj.T[3]
    T = final[9]
    tau = T - (t_k + dt)

    R, Jr, Jri, (_, D, dD) = _so3_mats(th)
    R, Jr, Jri, D, dD = _keep(R), _keep(Jr), _keep(Jri), _keep(D), _keep(dD)
    # A00 = I + dt d(J_r^-1(theta) w)/dtheta with
    # d/dtheta = -[w]x/2 + D((theta.w) I + theta w^T - 2 w theta^T) + 2 dD (theta x (theta x w)) theta^T
    tw = _dot(th, w)
    dwt = (-0.5 * _skew(w) + D * (tw * _eye_like(tw) + _outer(th, w) - 2.0 * _outer(w, th))
           + 2.0 * dD * _outer(_cross(th, _cross(th, w)), th))  # fmt: skip
    A00 = _keep(_eye_like(dt) + dt * dwt)
    A20 = _keep(dt * (-_mm(_mm(R, _skew(a)), Jr)))  # d(R a)/dtheta dt
    A10 = 0.5 * dt * A20
    cvec = jnp.concatenate([jnp.zeros_like(A20), A10 + tau * A20, A20], axis=0)  # (9, 3, N)
    Z_end = jnp.concatenate([jnp.eye(3), jnp.zeros((6, 3))], axis=0)
    Z_next = _keep(_backward_affine(A00, cvec, Z_end))  # Z_{k+1}: (9, 3, N)
    Z0 = Z_next[..., 0] @ A00[..., 0] + cvec[..., 0]  # d(theta, p, v)_end / d theta_start
    Pg = _mm(Z_next, Jri)
    c = 0.5 * dt + tau
    Pa = jnp.concatenate([jnp.zeros_like(R), c * R, R], axis=0)
    Pa, Pg = _apply_extrinsics(params, Pa, Pg, da_dw)
    H = -jnp.concatenate([jnp.sum(Pa * dt, axis=-1), jnp.sum(Pg * dt, axis=-1)], axis=1)
    P = _covariance(params, R, c, Pa, Pg, dt, cov_dim, T * params.integration_covariance)
    I3, Z3 = jnp.eye(3), jnp.zeros((3, 3))
    Phi = jnp.concatenate([Z0, jnp.concatenate([jnp.zeros((3, 6)), jnp.block([[I3, T * I3], [Z3, I3]])])], axis=1)
    return (final[:3], final[3:6], final[6:9]), Phi, P, H, H


def _combine(acc, Phi, P, H, H_raw):
    """Append a chunk: ``P <- Phi P Phi^T + P_c``, ``H <- Phi H + H_c``; combined form with the
    15x15 transition ``[[Phi, -H_c], [0, I]]`` (GTSAM's ``+B, +C`` coupling, summed over the chunk)."""
    P0, H0, Hr0 = acc
    if P.shape[0] == 15:
        F = jnp.block([[Phi, -H], [jnp.zeros((6, 9)), jnp.eye(6)]])
    else:
        F = Phi
    return F @ P0 @ F.T + P, Phi @ H0 + H, Phi @ Hr0 + H_raw


def _chunked(chunk_fn, params, start, a, w, dt, da_dw, cov_dim, chunk: int):
    """Run ``chunk_fn`` over consecutive chunks of at most ``chunk`` samples (an outer scan), so
    the per-sample arrays of one chunk stay in cache, and compose the chunk results."""
    n = dt.shape[0]
    zero = (jnp.zeros((cov_dim, cov_dim)), jnp.zeros((9, 6)), jnp.zeros((9, 6)))
    if n <= chunk:
        end, Phi, P, H, Hr = chunk_fn(params, start, a, w, dt, da_dw, cov_dim)
        return end, (P, H, Hr)
    nc = -(-n // chunk)
    pad = nc * chunk - n

    def split(x):  # (..., n) -> (nc, ..., chunk), zero padding = identity steps (dt = 0)
        x = jnp.concatenate([x, jnp.zeros(x.shape[:-1] + (pad,), x.dtype)], axis=-1)
        return jnp.moveaxis(x.reshape(x.shape[:-1] + (nc, chunk)), -2, 0)

    xs = (split(a), split(w), split(dt), None if da_dw is None else split(da_dw))

    def body(carry, x):
        state, acc = carry
        end, Phi, P, H, Hr = chunk_fn(params, state, x[0], x[1], x[2], x[3], cov_dim)
        return (end, _combine(acc, Phi, P, H, Hr)), None

    (end, acc), _ = jax.lax.scan(body, (start, zero), xs)
    return end, acc


# ------------------------------------------------------------------------------ drivers

CHUNK = 2048  # samples per chunk: keeps the per-sample working set (~1-2 kB/sample) in L2


def manifold(params: PreintegrationParams, bias_hat, acc, gyro, dt, mask, cov_dim: int, chunk: int = CHUNK):
    """``(ManifoldPreintegration fields, covariance)`` by the factored algorithm (module doc)."""
    bias_hat, a, w, dt, da_dw = _prepare(params, bias_hat, acc, gyro, dt, mask)
    start = (jnp.eye(3), jnp.zeros(3), jnp.zeros(3), jnp.zeros(()))
    (R_N, V_N, P_N, T), (P, H, H_raw) = _chunked(_manifold_chunk, params, start, a, w, dt, da_dw, cov_dim, chunk)
    fields = dict(
        bias_hat=bias_hat, delta_t=T, deltaRij=R_N, deltaPij=P_N, deltaVij=V_N,
        delRdelBiasOmega=R_N.T @ H_raw[0:3, 3:], delPdelBiasAcc=H_raw[3:6, :3], delPdelBiasOmega=H_raw[3:6, 3:],
        delVdelBiasAcc=H_raw[6:9, :3], delVdelBiasOmega=H_raw[6:9, 3:],
    )  # fmt: skip
    Rt = R_N.T  # frame-i chart -> GTSAM's component-wise chart at j
    D = jax.scipy.linalg.block_diag(Rt, Rt, Rt, *([jnp.eye(3)] * ((cov_dim - 9) // 3)))
    P = D @ P @ D.T
    return fields, 0.5 * (P + P.T)


def tangent(params: PreintegrationParams, bias_hat, acc, gyro, dt, mask, cov_dim: int, chunk: int = CHUNK):
    """``(TangentPreintegration fields, covariance)`` by the factored algorithm (module doc)."""
    bias_hat, a, w, dt, da_dw = _prepare(params, bias_hat, acc, gyro, dt, mask)
    z3 = jnp.zeros(3)
    (th, p, v), (P, H, _) = _chunked(_tangent_chunk, params, (z3, z3, z3), a, w, dt, da_dw, cov_dim, chunk)
    fields = dict(
        bias_hat=bias_hat, delta_t=jnp.sum(dt), preintegrated=jnp.concatenate([th, p, v]),
        preintegrated_H_biasAcc=H[:, :3], preintegrated_H_biasOmega=H[:, 3:],
    )  # fmt: skip
    return fields, 0.5 * (P + P.T)
