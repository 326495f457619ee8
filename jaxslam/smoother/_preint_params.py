"""IMU preintegration parameters (GTSAM ``PreintegrationParams`` / ``PreintegrationCombinedParams``).

Private module; the public names are re-exported by `jaxslam.smoother.preintegration`.
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxslam.lie import so3
from jaxslam.shapes import device_array

ErrorMode = Literal["logmap", "componentwise", "legacy"]
_MODES = ("logmap", "componentwise", "legacy")


def _mat(x) -> Array:
    if isinstance(x, jnp.ndarray):  # JAX arrays and tracers
        return jnp.asarray(x, dtype=jnp.float64)
    return device_array(np.asarray(x, dtype=np.float64))  # host values: no eager conversion


class PreintegrationParams(eqx.Module):
    """Noise densities, gravity and optional extrinsics of an IMU (GTSAM 4.3 semantics).

    Attributes (continuous-time densities, GTSAM's convention; the discrete covariance of one
    sample of length ``dt`` is ``Sigma / dt`` for measurements and ``Sigma dt`` for the
    integration and bias random-walk terms, thesis eq. 21 and 6.2.8):

    * ``n_gravity`` (3,): gravity in the navigation frame, m/s^2 (NED: ``(0, 0, +g)``).
    * ``accelerometer_covariance`` (3, 3): (m/s^2)^2 / Hz.
    * ``gyroscope_covariance`` (3, 3): (rad/s)^2 / Hz.
    * ``integration_covariance`` (3, 3): m^2/s^2 / Hz, added to the position block.
    * ``bias_acc_covariance``, ``bias_omega_covariance`` (3, 3): bias random-walk densities,
      used only by the combined form (``PreintegrationCombinedParams`` in GTSAM).
    * ``omega_coriolis`` (3,) or ``None``: navigation-frame rotation rate, rad/s (Earth rate in
      NED at the origin); ``None`` is an inertial navigation frame.
    * ``body_P_sensor``: ``(R_body_sensor (3, 3), t_body_sensor (3,) m)`` or ``None`` (the IMU
      frame is the body frame).  A general pose is supported exactly as GTSAM does it
      (rotation of both measurements and removal of the centripetal term of the lever arm).
    * ``imu_factor_error_mode`` (static): ``"logmap"`` (GTSAM 4.3 default, SE_2(3) Logmap),
      ``"componentwise"`` or ``"legacy"`` (= component-wise for the tangent and manifold forms).
    """

    n_gravity: Float[Array, "3"]
    accelerometer_covariance: Float[Array, "3 3"]
    gyroscope_covariance: Float[Array, "3 3"]
    integration_covariance: Float[Array, "3 3"]
    bias_acc_covariance: Float[Array, "3 3"]
    bias_omega_covariance: Float[Array, "3 3"]
    omega_coriolis: Float[Array, "3"] | None = None
    body_P_sensor: tuple[Float[Array, "3 3"], Float[Array, "3"]] | None = None
    imu_factor_error_mode: str = eqx.field(static=True, default="logmap")

    def __init__(
        self,
        n_gravity,
        accelerometer_covariance=None,
        gyroscope_covariance=None,
        integration_covariance=None,
        bias_acc_covariance=None,
        bias_omega_covariance=None,
        omega_coriolis=None,
        body_P_sensor=None,
        imu_factor_error_mode: str = "logmap",
    ):
        eye = device_array(np.eye(3))
        # GTSAM's constructor defaults: identity measurement/integration covariances.
        self.n_gravity = _mat(n_gravity)
        self.accelerometer_covariance = eye if accelerometer_covariance is None else _mat(accelerometer_covariance)
        self.gyroscope_covariance = eye if gyroscope_covariance is None else _mat(gyroscope_covariance)
        self.integration_covariance = eye if integration_covariance is None else _mat(integration_covariance)
        # GTSAM's PreintegrationCombinedParams defaults: identity random-walk densities.
        self.bias_acc_covariance = eye if bias_acc_covariance is None else _mat(bias_acc_covariance)
        self.bias_omega_covariance = eye if bias_omega_covariance is None else _mat(bias_omega_covariance)
        self.omega_coriolis = None if omega_coriolis is None else _mat(omega_coriolis)
        self.body_P_sensor = (
            None if body_P_sensor is None else (_mat(body_P_sensor[0]), _mat(body_P_sensor[1]))
        )
        mode = imu_factor_error_mode.lower()
        if mode not in _MODES:
            raise ValueError(f"imu_factor_error_mode must be one of {_MODES}, got {imu_factor_error_mode!r}")
        self.imu_factor_error_mode = mode

    @classmethod
    def make_shared_d(cls, g: float = 9.81, **kwargs) -> "PreintegrationParams":
        """Z-down navigation frame (NED): ``n_gravity = (0, 0, g)`` (GTSAM ``MakeSharedD``)."""
        return cls(jnp.array([0.0, 0.0, g]), **kwargs)

    @classmethod
    def make_shared_u(cls, g: float = 9.81, **kwargs) -> "PreintegrationParams":
        """Z-up navigation frame (ENU): ``n_gravity = (0, 0, -g)`` (GTSAM ``MakeSharedU``)."""
        return cls(jnp.array([0.0, 0.0, -g]), **kwargs)


def correct_measurements(
    params: PreintegrationParams, acc: Float[Array, "3"], gyro: Float[Array, "3"], bias_hat: Float[Array, "6"]
) -> tuple[Array, Array, Array | None, Array | None, Array | None]:
    """Bias- and sensor-pose-corrected ``(a, w)`` in the body frame, with the Jacobians GTSAM uses.

    ``a_u = acc - b_a``, ``w_u = gyro - b_g``; with ``body_P_sensor = (bRs, r)``:
    ``w = bRs w_u``, ``a = bRs a_u - [w]x [w]x r`` (GTSAM
    ``PreintegrationBase::correctMeasurementsBySensorPose``).  Returns
    ``(a, w, da/da_u, da/dw_u, dw/dw_u)``; the Jacobians are ``None`` without a sensor pose.
    """
    a_u = acc - bias_hat[:3]
    w_u = gyro - bias_hat[3:]
    if params.body_P_sensor is None:
        return a_u, w_u, None, None, None
    bRs, arm = params.body_P_sensor
    w = bRs @ w_u
    W = so3.hat(w)
    a = bRs @ a_u - W @ (W @ arm)
    # d/dw_u of -[w]x^2 r with w = bRs w_u:  -((w.r) I + w r^T) bRs + 2 r w_u^T
    da_dw = -(jnp.dot(w, arm) * jnp.eye(3, dtype=w.dtype) + jnp.outer(w, arm)) @ bRs + 2.0 * jnp.outer(arm, w_u)
    return a, w, bRs, da_dw, bRs
