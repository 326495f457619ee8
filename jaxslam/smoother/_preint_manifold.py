"""On-manifold preintegration (Forster et al. 2017 = GTSAM ``ManifoldPreintegration``) (private).

State ``deltaXij = (dR, dP, dV)`` (a NavState in the body-i frame).  One bias-corrected body-frame
sample ``(a, w)`` of length ``dt`` (Forster eq. 38; thesis eq. 22, which has the same mean)::

    dR+ = dR Exp(w dt),   dP+ = dP + dV dt + dR a dt^2/2,   dV+ = dV + dR a dt

GTSAM writes it as ``NavState::update``: ``X+ = retract_cw(X, xi)`` with
``xi = [w dt, dR^T dV dt + a dt^2/2, a dt]``; its Jacobians in the component-wise NavState chart
(``delta_X = (dR Exp(e_R), dP + dR e_P, dV + dR e_V)``) are, with ``E = Exp(w dt)``::

    A = [[E^T,                                0,    0      ],
         [-E^T [xi_P]x + dt E^T [dR^T dV]x,   E^T,  dt E^T ],
         [-E^T [xi_V]x,                       0,    E^T    ]]
    B = [0; E^T dt^2/2; E^T dt],   C = [J_r(w dt) dt; 0; 0]

so the covariance lives in that chart: Forster's ``[dphi, dv, dp]`` covariance with the p and v
blocks rotated by ``dR^T`` (and GTSAM's ``[theta, p, v]`` order).

Bias Jacobians (Forster eq. 69 / appendix; GTSAM names)::

    delRdelBiasOmega <- E^T delRdelBiasOmega - J_r(w dt) dt
    delPdelBiasAcc   += delVdelBiasAcc dt - dR dt^2/2
    delPdelBiasOmega += delVdelBiasOmega dt - dR [a]x delRdelBiasOmega dt^2/2
    delVdelBiasAcc   += -dR dt
    delVdelBiasOmega += -dR [a]x delRdelBiasOmega dt

(old ``dR`` and old ``delRdelBiasOmega`` on the right).  The thesis (6.2.4) writes the first line
as ``J - dR Gamma_1 dt`` and then sums the per-step Jacobians; that is not Forster's recursion
(the propagated Jacobian must be rotated by ``E^T``, and it is the recursion itself, not a sum of
its iterates, that gives the total derivative).  We follow Forster / GTSAM.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from jaxslam.lie import so3
from jaxslam.smoother._preint_params import PreintegrationParams, correct_measurements
from jaxslam.smoother import _preint_factored
from jaxslam.smoother._preint_scan import (
    AbstractPreintegration,
    PreintegratedCombinedMeasurements,
    PreintegratedImuMeasurements,
    run,
)


class ManifoldPreintegration(AbstractPreintegration):
    """GTSAM ``ManifoldPreintegration`` state for one interval (final class).

    Attributes: ``bias_hat`` (6, ``[b_a, b_g]``), ``delta_t`` (s), ``deltaRij`` (3, 3),
    ``deltaPij`` (3, m), ``deltaVij`` (3, m/s), and the bias Jacobians ``delRdelBiasOmega``,
    ``delPdelBiasAcc``, ``delPdelBiasOmega``, ``delVdelBiasAcc``, ``delVdelBiasOmega`` (3, 3).
    """

    bias_hat: Float[Array, "6"]
    delta_t: Float[Array, ""]
    deltaRij: Float[Array, "3 3"]
    deltaPij: Float[Array, "3"]
    deltaVij: Float[Array, "3"]
    delRdelBiasOmega: Float[Array, "3 3"]
    delPdelBiasAcc: Float[Array, "3 3"]
    delPdelBiasOmega: Float[Array, "3 3"]
    delVdelBiasAcc: Float[Array, "3 3"]
    delVdelBiasOmega: Float[Array, "3 3"]

    @classmethod
    def identity(cls, bias_hat: Float[Array, "6"]) -> "ManifoldPreintegration":
        z3 = jnp.zeros((3, 3))
        return cls(
            jnp.asarray(bias_hat, dtype=jnp.float64), jnp.zeros(()), jnp.eye(3), jnp.zeros(3), jnp.zeros(3),
            z3, z3, z3, z3, z3,
        )  # fmt: skip

    def update(self, params: PreintegrationParams, acc, gyro, dt):
        """GTSAM ``ManifoldPreintegration::update`` for one raw sample (sensor frame).

        With a sensor pose, GTSAM applies the extrinsic chain rule to ``B`` and ``C`` (hence to
        the covariance) but propagates the bias Jacobians with the corrected body-frame
        measurements directly; this is reproduced as is."""
        a, w, da_da, da_dw, dw_dw = correct_measurements(params, acc, gyro, self.bias_hat)
        dR, dP, dV = self.deltaRij, self.deltaPij, self.deltaVij
        dt22 = 0.5 * dt * dt
        phi = w * dt
        E = so3.exp(phi)
        Et = E.T
        Jr = so3.jac_right(phi)
        b_v = dR.T @ dV
        xi_p = b_v * dt + a * dt22
        xi_v = a * dt
        new_R = dR @ E
        new_P = dP + dR @ xi_p
        new_V = dV + dR @ xi_v

        Z3 = jnp.zeros((3, 3), dtype=dP.dtype)
        A = jnp.block(
            [
                [Et, Z3, Z3],
                [-Et @ so3.hat(xi_p) + dt * Et @ so3.hat(b_v), Et, dt * Et],
                [-Et @ so3.hat(xi_v), Z3, Et],
            ]
        )
        B = jnp.concatenate([Z3, Et * dt22, Et * dt], axis=0)
        C = jnp.concatenate([Jr * dt, Z3, Z3], axis=0)
        if params.body_P_sensor is not None:
            C = C @ dw_dw + B @ da_dw
            B = B @ da_da

        D_acc_bg = -dR @ so3.hat(a) @ self.delRdelBiasOmega
        out = ManifoldPreintegration(
            self.bias_hat,
            self.delta_t + dt,
            new_R,
            new_P,
            new_V,
            Et @ self.delRdelBiasOmega - Jr * dt,
            self.delPdelBiasAcc + self.delVdelBiasAcc * dt - dt22 * dR,
            self.delPdelBiasOmega + dt * self.delVdelBiasOmega + dt22 * D_acc_bg,
            self.delVdelBiasAcc - dR * dt,
            self.delVdelBiasOmega + D_acc_bg * dt,
        )
        return out, A, B, C

    # ----------------------------------------------------------------------------- accessors
    @property
    def delta_R(self) -> Float[Array, "3 3"]:
        return self.deltaRij

    @property
    def delta_p(self) -> Float[Array, "3"]:
        return self.deltaPij

    @property
    def delta_v(self) -> Float[Array, "3"]:
        return self.deltaVij

    def bias_corrected_delta(self, bias: Float[Array, "6"]) -> Float[Array, "9"]:
        """``[Log(dR Exp(J_R d_bg)), dP + J d_b, dV + J d_b]`` (GTSAM
        ``ManifoldPreintegration::biasCorrectedDelta``, Forster eq. 44)."""
        d = jnp.asarray(bias) - self.bias_hat
        dba, dbg = d[:3], d[3:]
        theta = so3.log(self.deltaRij @ so3.exp(self.delRdelBiasOmega @ dbg))
        dp = self.deltaPij + self.delPdelBiasAcc @ dba + self.delPdelBiasOmega @ dbg
        dv = self.deltaVij + self.delVdelBiasAcc @ dba + self.delVdelBiasOmega @ dbg
        return jnp.concatenate([theta, dp, dv])

    def residual_chart_jacobian(self) -> Float[Array, "9 9"]:
        """Identity: the covariance is already in the NavState component-wise chart."""
        return jnp.eye(9)

    # ----------------------------------------------------------------------------- integration
    @classmethod
    def integrate(
        cls,
        params: PreintegrationParams,
        bias_hat: Float[Array, "6"],
        acc: Float[Array, "N 3"],
        gyro: Float[Array, "N 3"],
        dt: Float[Array, "N"],
        mask: Bool[Array, "N"] | None = None,
        *,
        algorithm: str = "factored",
        unroll: int = 1,
        chunk: int = 2048,
    ) -> PreintegratedImuMeasurements:
        """Preintegrate ``N`` samples; masked samples are exact no-ops.

        Same inputs, options (``algorithm``, ``chunk``, ``unroll``) and semantics as
        `TangentPreintegration.integrate`; equal to GTSAM's ``PreintegratedImuMeasurements``
        built on ``ManifoldPreintegration``."""
        preint, P = cls._run(params, bias_hat, acc, gyro, dt, mask, 9, algorithm, unroll, chunk)
        return PreintegratedImuMeasurements(params, preint, P)

    @classmethod
    def integrate_combined(
        cls, params, bias_hat, acc, gyro, dt, mask=None, *, algorithm: str = "factored", unroll: int = 1,
        chunk: int = 2048,
    ) -> PreintegratedCombinedMeasurements:
        """As :meth:`integrate`, with the 15x15 covariance of GTSAM's combined form."""
        preint, P = cls._run(params, bias_hat, acc, gyro, dt, mask, 15, algorithm, unroll, chunk)
        return PreintegratedCombinedMeasurements(params, preint, P)

    @classmethod
    def _run(cls, params, bias_hat, acc, gyro, dt, mask, cov_dim, algorithm, unroll, chunk):
        fn = _preint_factored.manifold
        return run(cls, fn, params, bias_hat, acc, gyro, dt, mask, cov_dim, algorithm, unroll, chunk=chunk)

    @classmethod
    def integrate_steps(cls, params, bias_hat, acc, gyro, dt, mask=None) -> PreintegratedImuMeasurements:
        """All intermediate results (leaves with a leading axis ``N``)."""
        preint, P = run(cls, None, params, bias_hat, acc, gyro, dt, mask, 9, "stepwise", 1, keep_steps=True)
        return PreintegratedImuMeasurements(params, preint, P)
