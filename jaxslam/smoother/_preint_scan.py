"""Preintegration accumulator interface, measurement records and the ``lax.scan`` driver (private).

GTSAM layering (``gtsam/navigation``): ``PreintegrationParams`` -> a preintegration *backend*
(``TangentPreintegration`` or ``ManifoldPreintegration``: the deltas, ``deltaTij``, ``biasHat``
and the bias Jacobians) -> ``PreintegratedImuMeasurements`` (backend + 9x9 ``preintMeasCov``) or
``PreintegratedCombinedMeasurements`` (backend + 15x15 covariance with bias random walk).

Covariance propagation per sample (GTSAM ``PreintegratedImuMeasurements::integrateMeasurement``;
thesis 6.2.8 with the discretisation made explicit; A, B, C from the backend's ``update``)::

    P <- A P A^T + B (Sigma_a / dt) B^T + C (Sigma_g / dt) C^T,   P[3:6, 3:6] += Sigma_int dt

Combined form (GTSAM 4.3 ``PreintegratedCombinedMeasurements::integrateMeasurement``), state
``[nav (9), b_a (3), b_g (3)]``::

    F = [[A, B, C], [0, I_6]],   P <- F P F^T + the same measurement terms
    P[9:12, 9:12] += Sigma_ba dt,  P[12:15, 12:15] += Sigma_bg dt

(GTSAM places ``+B, +C`` in ``F``, not the derivatives ``-B, -C`` with respect to the biases; this
flips the sign of the nav/bias cross-covariance only and is kept for equality with GTSAM.)
"""

from __future__ import annotations

import abc
from typing import TypeVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from jaxslam.smoother._preint_params import PreintegrationParams

_P = TypeVar("_P", bound="AbstractPreintegration")


class AbstractPreintegration(eqx.Module):
    """Interface of a preintegration backend (a pytree of arrays, one interval)."""

    bias_hat: eqx.AbstractVar[Float[Array, "6"]]
    delta_t: eqx.AbstractVar[Float[Array, ""]]

    @classmethod
    @abc.abstractmethod
    def identity(cls: type[_P], bias_hat: Float[Array, "6"]) -> _P:
        """Empty interval integrated with the bias estimate ``bias_hat = [b_a, b_g]``."""

    @abc.abstractmethod
    def update(
        self: _P, params: PreintegrationParams, acc: Float[Array, "3"], gyro: Float[Array, "3"], dt: Float[Array, ""]
    ) -> tuple[_P, Float[Array, "9 9"], Float[Array, "9 3"], Float[Array, "9 3"]]:
        """Integrate one raw sample; returns ``(new, A, B, C)`` with ``A = d new/d old`` and
        ``B``, ``C`` the derivatives with respect to the measured acceleration and rate."""

    @property
    @abc.abstractmethod
    def delta_R(self) -> Float[Array, "3 3"]:
        """``deltaRij = R_i^T R_j``."""

    @property
    @abc.abstractmethod
    def delta_p(self) -> Float[Array, "3"]:
        """``deltaPij`` (m, body-i frame, gravity not included)."""

    @property
    @abc.abstractmethod
    def delta_v(self) -> Float[Array, "3"]:
        """``deltaVij`` (m/s, body-i frame, gravity not included)."""

    @abc.abstractmethod
    def bias_corrected_delta(self, bias: Float[Array, "6"]) -> Float[Array, "9"]:
        """GTSAM ``biasCorrectedDelta``: first-order corrected ``[theta, dP, dV]`` for ``bias``."""

    @abc.abstractmethod
    def residual_chart_jacobian(self) -> Float[Array, "9 9"]:
        """Jacobian from this backend's covariance chart to the NavState component-wise chart
        of the factor residual (GTSAM ``residualCovariance``)."""


def _propagate(
    params: PreintegrationParams,
    P: Float[Array, "n n"],
    A: Float[Array, "9 9"],
    B: Float[Array, "9 3"],
    C: Float[Array, "9 3"],
    dt: Float[Array, ""],
) -> Float[Array, "n n"]:
    """One covariance step (9x9 or, for 15x15 ``P``, the combined form); see module docstring."""
    meas = B @ (params.accelerometer_covariance / dt) @ B.T + C @ (params.gyroscope_covariance / dt) @ C.T
    meas = meas.at[3:6, 3:6].add(params.integration_covariance * dt)
    if P.shape[0] == 9:
        return A @ P @ A.T + meas
    # F = [[A, B, C], [0, I]] applied blockwise (avoids a 15x15 product with an identity block).
    G = jnp.concatenate([B, C], axis=1)  # (9, 6)
    Pnn, Pnb, Pbb = P[:9, :9], P[:9, 9:], P[9:, 9:]
    FPnb = A @ Pnb + G @ Pbb  # (9, 6)
    new_nn = A @ Pnn @ A.T + A @ Pnb @ G.T + G @ Pnb.T @ A.T + G @ Pbb @ G.T + meas
    rw = jax.scipy.linalg.block_diag(params.bias_acc_covariance, params.bias_omega_covariance) * dt
    new_bb = Pbb + rw
    top = jnp.concatenate([new_nn, FPnb], axis=1)
    bottom = jnp.concatenate([FPnb.T, new_bb], axis=1)
    return jnp.concatenate([top, bottom], axis=0)


def scan_integrate(
    backend: type[_P],
    params: PreintegrationParams,
    bias_hat: Float[Array, "6"],
    acc: Float[Array, "N 3"],
    gyro: Float[Array, "N 3"],
    dt: Float[Array, "N"],
    mask: Bool[Array, "N"] | None,
    cov_dim: int,
    keep_steps: bool,
    unroll: int,
):
    """``lax.scan`` over the samples; masked samples (``mask == False``) are exact no-ops.

    Masked samples have their measurements replaced by 0 and ``dt`` by 1 before use, so any
    padding (zeros, NaN) never produces ``inf``/``NaN``, not even in gradients through the
    unselected branch."""
    acc = jnp.asarray(acc, dtype=jnp.float64)
    gyro = jnp.asarray(gyro, dtype=jnp.float64)
    dt = jnp.broadcast_to(jnp.asarray(dt, dtype=jnp.float64), acc.shape[:1])
    mask = jnp.ones(acc.shape[:1], dtype=bool) if mask is None else jnp.asarray(mask, dtype=bool)
    init = (backend.identity(jnp.asarray(bias_hat, dtype=jnp.float64)), jnp.zeros((cov_dim, cov_dim)))

    def step(carry, sample):
        preint, P = carry
        a, w, h, m = sample
        a, w, h = jnp.where(m, a, 0.0), jnp.where(m, w, 0.0), jnp.where(m, h, 1.0)
        new, A, B, C = preint.update(params, a, w, h)
        P_new = _propagate(params, P, A, B, C, h)
        out = jax.tree_util.tree_map(lambda n, o: jnp.where(m, n, o), (new, P_new), carry)
        return out, (out if keep_steps else None)

    final, steps = jax.lax.scan(step, init, (acc, gyro, dt, mask), unroll=unroll)
    return steps if keep_steps else final


def _run(backend, factored, params, bias_hat, acc, gyro, dt, mask, cov_dim, algorithm, unroll, keep_steps, chunk):
    if algorithm == "factored":
        fields, P = factored(params, bias_hat, acc, gyro, dt, mask, cov_dim, chunk)
        return backend(**fields), P
    return scan_integrate(backend, params, bias_hat, acc, gyro, dt, mask, cov_dim, keep_steps, unroll)


# No compile options here: JAX refuses them on a jit nested in another (and `integrate` is mostly
# traced inside the callers' jits); the top-level preintegration jits take
# `jaxslam.runtime.LEGACY_FUSION_EMITTERS` themselves.
_run_jit = eqx.filter_jit(_run)


def run(backend, factored, params, bias_hat, acc, gyro, dt, mask, cov_dim, algorithm, unroll, keep_steps=False,
        chunk=2048):
    """Integrate with ``algorithm`` (``"factored"``: `_preint_factored`, in chunks of ``chunk``
    samples; ``"stepwise"``: the literal per-sample recursion above, ``unroll`` steps per loop
    iteration).  Jitted (``equinox.filter_jit``), so repeated eager calls
    with the same shapes reuse one compilation; inside an outer ``jit``/``vmap`` it is traced."""
    if algorithm not in ("factored", "stepwise"):
        raise ValueError(f"algorithm must be 'factored' or 'stepwise', got {algorithm!r}")
    if keep_steps and algorithm != "stepwise":
        raise ValueError("per-sample results need algorithm='stepwise'")
    acc = jnp.asarray(acc, dtype=jnp.float64)
    gyro = jnp.asarray(gyro, dtype=jnp.float64)
    dt = jnp.broadcast_to(jnp.asarray(dt, dtype=jnp.float64), acc.shape[:1])
    mask = None if mask is None else jnp.asarray(mask, dtype=bool)
    bias_hat = jnp.asarray(bias_hat, dtype=jnp.float64)
    return _run_jit(
        backend, factored, params, bias_hat, acc, gyro, dt, mask, cov_dim, algorithm, unroll, keep_steps, int(chunk)
    )


class _MeasurementsBase(eqx.Module):
    """Shared accessors of the measurement records."""

    params: eqx.AbstractVar[PreintegrationParams]
    preint: eqx.AbstractVar[AbstractPreintegration]
    covariance: eqx.AbstractVar[Array]

    @property
    def delta_R(self) -> Float[Array, "3 3"]:
        return self.preint.delta_R

    @property
    def delta_p(self) -> Float[Array, "3"]:
        return self.preint.delta_p

    @property
    def delta_v(self) -> Float[Array, "3"]:
        return self.preint.delta_v

    @property
    def delta_t(self) -> Float[Array, ""]:
        return self.preint.delta_t

    @property
    def bias_hat(self) -> Float[Array, "6"]:
        return self.preint.bias_hat

    @property
    def preint_meas_cov(self) -> Array:
        """GTSAM ``preintMeasCov`` (alias of ``covariance``)."""
        return self.covariance


class PreintegratedImuMeasurements(_MeasurementsBase):
    """GTSAM ``PreintegratedImuMeasurements``: a backend plus its 9x9 covariance ``preintMeasCov``
    in the backend's chart, order ``[theta, p, v]``."""

    params: PreintegrationParams
    preint: AbstractPreintegration
    covariance: Float[Array, "9 9"]


class PreintegratedCombinedMeasurements(_MeasurementsBase):
    """GTSAM ``PreintegratedCombinedMeasurements``: backend plus the 15x15 covariance of
    ``[theta, p, v, b_a, b_g]`` including the bias random walk."""

    params: PreintegrationParams
    preint: AbstractPreintegration
    covariance: Float[Array, "15 15"]
