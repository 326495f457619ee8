"""Calibration from logged missions: GNSS lever arms per antenna (body FRD, m), the GNSS time
offset (fix stamp minus true measurement time, s) and the initial IMU biases, by maximising the
innovation likelihood (:mod:`jaxslam.tuning.objectives`).

Lever arms are observable only when the attitude changes (turns; the heave/roll of waves gives
the vertical component some leverage); on a straight line the horizontal lever arm is a constant
position offset, and :func:`jaxslam.tuning.uncertainty.laplace` names it as unobservable.

Extra parameter blocks: a later calibration (e.g. the sonar mounting: lever arm and rotation)
passes ``extra_blocks`` (:class:`~jaxslam.tuning.params.ParamSpec` with its own key, shape and
bijector), their ``extra_values`` (initial physical values) and ``extra_term(phys) -> scalar``
(its negative log-likelihood, using ``phys[key]``); the blocks are fitted jointly with the
navigation parameters and get their 1-sigma from the same Hessian.
"""

from __future__ import annotations

from typing import Callable, Optional, Sequence

from jaxslam.config import Config
from jaxslam.tuning.optimize import TuningResult, fit
from jaxslam.tuning.params import ParamSpec

__all__ = ["WHAT", "calibration_keys", "calibrate"]

WHAT = ("lever-arms", "time-offset", "biases")


def calibration_keys(cfg: Config, what: Sequence[str] = WHAT) -> tuple[str, ...]:
    """Configuration keys calibrated for ``what`` (subset of :data:`WHAT`)."""
    bad = sorted(set(what) - set(WHAT))
    if bad:
        raise ValueError(f"unknown calibration item(s) {', '.join(bad)}: choose from {', '.join(WHAT)}")
    keys = []
    if "lever-arms" in what:
        keys.append("gnss.primary.lever_arm_frd")
        if cfg.gnss.secondary is not None:
            keys.append("gnss.secondary.lever_arm_frd")
    if "time-offset" in what:
        keys.append("gnss.time_offset_s")
    if "biases" in what:
        keys += ["imu.initial_accel_bias", "imu.initial_gyro_bias"]
    return tuple(keys)


def calibrate(
    logs: Sequence,
    cfg: Config,
    what: Sequence[str] = WHAT,
    *,
    also: Sequence[str] = (),
    filter_type: str = "eskf",
    method: Optional[str] = None,
    extra_blocks: Sequence[ParamSpec] = (),
    extra_values: Optional[dict] = None,
    extra_term: Optional[Callable] = None,
    maxiter: int = 200,
    tol: float = 1e-6,
) -> TuningResult:
    """Calibrate ``what`` (plus any tuning keys ``also``, e.g. GNSS sigmas fitted jointly) on
    ``logs``; see :func:`jaxslam.tuning.optimize.fit` for the result."""
    keys = calibration_keys(cfg, what) + tuple(also)
    return fit(
        logs, cfg, keys, filter_type=filter_type, objective="nll", method=method,
        extra_blocks=extra_blocks, extra_values=extra_values, extra_term=extra_term,
        maxiter=maxiter, tol=tol,
    )
