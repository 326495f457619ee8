"""Estimator products: what ``reprocess`` writes, as numpy containers (no I/O here).

``NavSolution`` is the filter's (or smoother's) trajectory at the output rate plus the
per-sensor innovation diagnostics of thesis 5.7 (NIS, gating). The error-state order of ``P`` is
``ERROR_STATE`` (see ARCHITECTURE.md).
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

__all__ = ["ERROR_STATE", "EPOCH_FIELDS", "SensorDiagnostics", "NavSolution"]

#: the NavSolution fields with one row per epoch (leading axis N)
EPOCH_FIELDS = ("stamp_ns", "lla", "p_ned", "v_ned", "q_ned_frd", "accel_bias", "gyro_bias", "P")

ERROR_STATE = (
    "error-state order (15): [0:3] position error NED (m), [3:6] velocity error NED (m/s), "
    "[6:9] attitude error (rad) in NED, left perturbation R_true = Exp(dtheta) R_est, "
    "[9:12] accelerometer bias error body FRD (m/s^2), [12:15] gyroscope bias error body FRD (rad/s)"
)


@dataclasses.dataclass(frozen=True)
class SensorDiagnostics:
    """Innovation record of one measurement stream (thesis 5.7.2, 5.7.5).

    stamp_ns: (M,) int64 stamps of the updates attempted.
    innovation: (M, d) y - h(x^-) (angles wrapped), units of the measurement.
    S: (M, d, d) innovation covariance.
    nis: (M,) normalised innovation squared nu^T S^-1 nu.
    accepted: (M,) bool, False where the chi-square gate rejected the update.
    loglik: (M,) Gaussian log-likelihood of each innovation (accepted ones count in the total).
    dof: measurement dimension d.
    topic: source topic.
    """

    stamp_ns: np.ndarray
    innovation: np.ndarray
    S: np.ndarray
    nis: np.ndarray
    accepted: np.ndarray
    loglik: np.ndarray
    dof: int
    topic: str

    @property
    def n(self) -> int:
        return int(self.stamp_ns.shape[0])

    def nis_band(self, prob: float = 0.95) -> tuple[float, float]:
        """Two-sided chi-square band of a single NIS value with ``dof`` degrees of freedom."""
        from jaxslam.filters.gaussian import chi2_threshold

        lo = (1.0 - prob) / 2.0
        return chi2_threshold(self.dof, lo), chi2_threshold(self.dof, 1.0 - lo)

    def summary(self, prob: float = 0.95) -> dict:
        lo, hi = self.nis_band(prob)
        acc = self.accepted.astype(bool)
        nis = self.nis[acc]
        return {
            "topic": self.topic,
            "dof": self.dof,
            "updates_attempted": self.n,
            "updates_used": int(acc.sum()),
            "updates_rejected": int((~acc).sum()),
            "mean_nis": float(nis.mean()) if nis.size else float("nan"),
            "fraction_in_95_band": float(((nis >= lo) & (nis <= hi)).mean()) if nis.size else float("nan"),
            "loglik": float(self.loglik[acc].sum()),
        }


@dataclasses.dataclass(frozen=True)
class NavSolution:
    """A navigation solution at the output stamps.

    stamp_ns (N,) int64; origin_lla (3,) deg, deg, m; lla (N, 3); p_ned (N, 3) m w.r.t.
    origin_lla; v_ned (N, 3) m/s; q_ned_frd (N, 4) w,x,y,z (body FRD -> NED); accel_bias,
    gyro_bias (N, 3) body FRD; P (N, 15, 15) in ERROR_STATE order.
    sensors: diagnostics per measurement stream, keyed by role ("gnss_primary", ...).
    loglik: total innovation log-likelihood of the accepted updates.
    counts: per topic bookkeeping from the reader (read/used/skipped/repaired).
    estimator: "ukfm", "eskf" or "smoother".
    """

    stamp_ns: np.ndarray
    origin_lla: np.ndarray
    lla: np.ndarray
    p_ned: np.ndarray
    v_ned: np.ndarray
    q_ned_frd: np.ndarray
    accel_bias: np.ndarray
    gyro_bias: np.ndarray
    P: np.ndarray
    sensors: dict[str, SensorDiagnostics]
    loglik: float
    counts: dict[str, dict[str, int]]
    estimator: str
    extra: Optional[dict] = None
