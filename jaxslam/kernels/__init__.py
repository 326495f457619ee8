"""jaxslam.kernels: hot numerical kernels, each with a plain reference implementation.

Batched Lie maps on ``(N, ...)`` arrays (`_lie`); see `jaxslam.lie` for the single-element maps.
Fused sigma-point propagation of the UKF-M (`_sigma`), tested against `reference_propagate`.
Component-wise (fusion-friendly, any batch shape) strapdown INS step and NED-left retraction
pair (`_ins`, used by `jaxslam.models.ins`), tested against the matrix forms.
Vectorised float64 ``sin`` / ``cos`` (`_trig`, used by the preintegration's SO(3) series),
tested against numpy.
"""

from jaxslam.kernels._lie import (
    between_log,
    se3_compose_batch,
    se3_exp_batch,
    se3_inverse_batch,
    se3_log_batch,
    so3_between_log,
    so3_exp_batch,
    so3_log_batch,
)
from jaxslam.kernels._sigma import (
    fused_propagate,
    propagate_points,
    reference_propagate,
    sigma_offsets,
    spread_covariance,
)
from jaxslam.kernels._trig import reference_sincos, sincos

__all__ = [
    "fused_propagate",
    "propagate_points",
    "reference_propagate",
    "sigma_offsets",
    "spread_covariance",
    "so3_exp_batch",
    "so3_log_batch",
    "so3_between_log",
    "se3_exp_batch",
    "se3_log_batch",
    "se3_compose_batch",
    "se3_inverse_batch",
    "between_log",
    "sincos",
    "reference_sincos",
]
