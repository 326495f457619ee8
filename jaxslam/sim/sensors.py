"""Simulated IMU and GNSS, consistent with the navigation model the estimators use.

Navigation model (thesis 4.5.3 eq. 4, local tangent plane NED at ``origin_lla``, body FRD,
``jaxslam.models.ins``):

    p_dot = v,   v_dot = R f + g(p) - 2 [w_ie]x v,   R_dot = R [w_b]x - [w_ie]x R
    g(p) = (0, 0, normal_gravity(lat0, h0 - p_down)),   w_ie = earth_rate_ned(lat0) or 0

so for a prescribed truth ``(p, v, v_dot, R, w_nb)`` the ideal sensors are
``f_b = R^T (v_dot - g + 2 w_ie x v)`` and ``w_b = w_nb + R^T w_ie`` (w_nb: body rate w.r.t. NED).

IMU sample ``k`` (stamp ``t_k``) holds the *mean* of ``w_b`` and ``f_b`` over ``(t_{k-1}, t_k]``
(``jaxslam.measurements``) plus the bias at ``t_k`` plus white noise of standard deviation
``density * sqrt(rate)`` (continuous densities, Kalibr names). Biases are first-order Gauss-Markov
(thesis 4.5.3 ``b_dot = -b / tau + w``), discretised exactly between stamps:
``b_{k+1} = exp(-dt/tau) b_k + w_k``, ``var(w_k) = sigma_rw^2 tau / 2 (1 - exp(-2 dt / tau))``,
and ``var(w_k) = sigma_rw^2 dt`` for ``tau = inf`` (random walk).

GNSS antenna ``i`` at lever arm ``l_i`` (FRD) measures ``p + R l_i`` plus white noise
``N(0, diag(s_h^2, s_h^2, s_v^2))`` in NED, reported in WGS84 lla (``geodesy.ned_to_lla``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxslam import geodesy

__all__ = [
    "ImuSpec",
    "AntennaSpec",
    "GnssSpec",
    "gravity_ned",
    "earth_rate",
    "ideal_specific_force",
    "ideal_angular_rate",
    "gauss_markov_coefficients",
    "gauss_markov_stationary_sigma",
    "gauss_markov_sequence",
    "white_noise_sigma",
    "add_imu_errors",
    "antenna_positions",
    "gnss_stamps_ns",
]


@dataclasses.dataclass(frozen=True)
class ImuSpec:
    """IMU model (continuous densities, Kalibr names and units).

    accelerometer_noise_density: m/s^2/sqrt(Hz); gyroscope_noise_density: rad/s/sqrt(Hz);
    accelerometer_random_walk: m/s^3/sqrt(Hz); gyroscope_random_walk: rad/s^2/sqrt(Hz)
    (the white noise driving the bias); *_bias_tau_s: Gauss-Markov correlation time (s),
    ``inf`` = random walk. initial_*_bias: bias (FRD) at the first IMU stamp; ``None`` draws it
    from ``N(0, sigma^2 I)`` with sigma ``initial_*_bias_sigma``, which ``None`` sets to the
    stationary ``sigma_rw sqrt(tau / 2)`` (0 for a random walk).
    """

    rate_hz: float = 200.0
    accelerometer_noise_density: float = 6.0e-4
    gyroscope_noise_density: float = 1.2e-4
    accelerometer_random_walk: float = 2.0e-5
    gyroscope_random_walk: float = 2.0e-6
    accelerometer_bias_tau_s: float = math.inf
    gyroscope_bias_tau_s: float = math.inf
    initial_accel_bias: Optional[tuple[float, float, float]] = None
    initial_gyro_bias: Optional[tuple[float, float, float]] = None
    initial_accel_bias_sigma: Optional[float] = 0.01  # m/s^2
    initial_gyro_bias_sigma: Optional[float] = 2.0e-4  # rad/s
    topic: str = "/imu/data"


@dataclasses.dataclass(frozen=True)
class AntennaSpec:
    """One GNSS antenna: lever arm (m, FRD, from the body origin), white-noise sigmas (m)."""

    lever_arm_frd: tuple[float, float, float] = (0.45, -0.35, -0.60)
    sigma_horizontal: float = 0.015  # north and east each
    sigma_vertical: float = 0.03  # down
    topic: str = "/gnss/primary/fix"


@dataclasses.dataclass(frozen=True)
class GnssSpec:
    """GNSS receivers on the IMU clock. Fix stamps are ``start + stamp_phase_s + j / rate_hz``;
    a fix stamped ``s`` measures the antenna at ``s - time_offset_s`` (``time_offset_s`` = stamp
    minus true measurement time, i.e. receiver latency). ``secondary = None``: single antenna."""

    rate_hz: float = 5.0
    primary: AntennaSpec = AntennaSpec()
    secondary: Optional[AntennaSpec] = AntennaSpec(
        lever_arm_frd=(0.45, 0.35, -0.60), topic="/gnss/secondary/fix"
    )
    time_offset_s: float = 0.0
    stamp_phase_s: float = 0.0
    # no fixes from outage_s[0] to outage_s[1] (s after the start; the end may lie past the
    # mission's end): a GNSS dropout, e.g. a dive
    outage_s: Optional[tuple[float, float]] = None


@dataclasses.dataclass(frozen=True)
class SidescanSpec:
    """A side-scan sonar on the simulated vessel (:func:`jaxslam.sonar.sim.mission_sidescan`):
    pings at ``ping_rate_hz`` from ``start_s`` (s after the start; default: when the survey
    begins) rendered along the true trajectory over a seabed ``seabed_depth_m`` deep (smooth
    relief of ``relief_std_m``, textured), with ``targets_per_gap`` cylinders (radius, height)
    midway between each pair of neighbouring survey lines; transducers at ``lever_arm_frd`` (m)
    rotated by ``mounting_rpy_deg`` (ZYX, deg) in body FRD. Written on ``topic``
    (``jaxslam_msgs/msg/SideScanPing``, :mod:`jaxslam.sonar.io_mcap`)."""

    ping_rate_hz: float = 5.0
    start_s: Optional[float] = None
    topic: str = "/sonar/sidescan"
    n_samples: int = 512
    max_range_m: float = 30.0
    lever_arm_frd: tuple[float, float, float] = (0.3, 0.0, 0.5)
    mounting_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    seabed_depth_m: float = 12.0
    relief_std_m: float = 0.3
    targets_per_gap: int = 4
    target_radius_m: float = 0.5
    target_height_m: float = 1.0
    seed: int = 1


# --------------------------------------------------------------------------------------------
# Navigation model and ideal sensors
# --------------------------------------------------------------------------------------------
def gravity_ned(origin_lla: Float[Array, "3"], down: Float[Array, ""]) -> Float[Array, "3"]:
    """``g_ned = (0, 0, normal_gravity(lat0, h0 - down))`` (m/s^2) at NED depth ``down`` (m)."""
    g = geodesy.normal_gravity(origin_lla[0], origin_lla[2] - down)
    return jnp.stack([jnp.zeros_like(g), jnp.zeros_like(g), g])


def earth_rate(origin_lla: Float[Array, "3"], on: bool) -> Float[Array, "3"]:
    """``w_ie`` in NED (rad/s) at the origin latitude, or zeros when Earth rotation is off."""
    w = geodesy.earth_rate_ned(origin_lla[0])
    return w if on else jnp.zeros_like(w)


def ideal_specific_force(
    R: Float[Array, "3 3"],
    a_ned: Float[Array, "3"],
    v_ned: Float[Array, "3"],
    g_ned: Float[Array, "3"],
    w_ie: Float[Array, "3"],
) -> Float[Array, "3"]:
    """``f_b = R^T (v_dot - g + 2 w_ie x v)`` (m/s^2, FRD), the inverse of the velocity equation."""
    return R.T @ (a_ned - g_ned + 2.0 * jnp.cross(w_ie, v_ned))


def ideal_angular_rate(
    R: Float[Array, "3 3"], omega_nb: Float[Array, "3"], w_ie: Float[Array, "3"]
) -> Float[Array, "3"]:
    """``w_b = w_nb + R^T w_ie`` (rad/s, FRD), so that ``R_dot = R [w_b]x - [w_ie]x R``."""
    return omega_nb + R.T @ w_ie


# --------------------------------------------------------------------------------------------
# IMU errors
# --------------------------------------------------------------------------------------------
def gauss_markov_coefficients(dt: float, tau: float, sigma_rw: float) -> tuple[float, float]:
    """Exact discretisation of ``b_dot = -b / tau + w`` (PSD ``sigma_rw^2``) over ``dt``:
    ``(phi, sigma_w)`` with ``phi = exp(-dt/tau)``,
    ``sigma_w^2 = sigma_rw^2 tau / 2 (1 - exp(-2 dt/tau))``; ``tau = inf``: ``(1, sigma_rw sqrt(dt))``."""
    if not tau > 0.0:
        raise ValueError(f"bias correlation time must be > 0 (inf for a random walk), got {tau}")
    if math.isinf(tau):
        return 1.0, sigma_rw * math.sqrt(dt)
    phi = math.exp(-dt / tau)
    var = sigma_rw**2 * 0.5 * tau * (-math.expm1(-2.0 * dt / tau))
    return phi, math.sqrt(var)


def gauss_markov_stationary_sigma(tau: float, sigma_rw: float) -> float:
    """Stationary standard deviation ``sigma_rw sqrt(tau / 2)`` (inf for a random walk)."""
    return math.inf if math.isinf(tau) else sigma_rw * math.sqrt(0.5 * tau)


def gauss_markov_sequence(
    key: Array, b0: Float[Array, "d"], n: int, phi: Float[Array, ""], sigma_w: Float[Array, ""]
) -> Float[Array, "n d"]:
    """``b[0] = b0``, ``b[k+1] = phi b[k] + sigma_w N(0, I)``; returns (n, d) (d = 3 for a
    sensor triad; any d, e.g. many independent chains at once)."""
    b0 = jnp.asarray(b0, dtype=jnp.float64)
    w = sigma_w * jax.random.normal(key, (max(n - 1, 0),) + b0.shape)

    def step(b, wk):
        b1 = phi * b + wk
        return b1, b1

    _, rest = jax.lax.scan(step, b0, w)
    return jnp.concatenate([b0[None], rest], axis=0)


def white_noise_sigma(density: float, dt: float) -> float:
    """Discrete standard deviation of a sample averaged over ``dt``: ``density / sqrt(dt)``."""
    return density / math.sqrt(dt)


def add_imu_errors(
    key: Array,
    accel_mean: Float[Array, "n 3"],
    gyro_mean: Float[Array, "n 3"],
    accel_bias: Float[Array, "n 3"],
    gyro_bias: Float[Array, "n 3"],
    sigma_accel: float,
    sigma_gyro: float,
) -> tuple[Array, Array]:
    """Measured samples ``y = mean + b + sigma N(0, I)`` (thesis 4.5.3): (accel, gyro), (n, 3)."""
    ka, kg = jax.random.split(key)
    na = sigma_accel * jax.random.normal(ka, accel_mean.shape)
    ng = sigma_gyro * jax.random.normal(kg, gyro_mean.shape)
    return accel_mean + accel_bias + na, gyro_mean + gyro_bias + ng


# --------------------------------------------------------------------------------------------
# GNSS
# --------------------------------------------------------------------------------------------
def antenna_positions(
    p_ned: Float[Array, "m 3"], R_ned_frd: Float[Array, "m 3 3"], lever_arm_frd: Float[Array, "3"]
) -> Float[Array, "m 3"]:
    """``p + R l`` (thesis eq. 6) for a batch of poses, m NED."""
    return p_ned + jnp.einsum("mij,j->mi", R_ned_frd, jnp.asarray(lever_arm_frd))


def gnss_stamps_ns(
    period_ns: int, phase_ns: int, offset_ns: int, first_ns: int, last_ns: int
) -> np.ndarray:
    """Relative fix stamps ``phase + j period`` (int64 ns) inside ``[first, last]`` whose true
    measurement time ``stamp - offset`` lies in ``[0, last]`` (the simulated span)."""
    lo = max(first_ns, offset_ns)
    hi = min(last_ns, last_ns + offset_ns)
    j0 = -((phase_ns - lo) // period_ns)  # ceil((lo - phase) / period)
    j1 = (hi - phase_ns) // period_ns
    if j1 < j0:
        return np.zeros(0, dtype=np.int64)
    return phase_ns + period_ns * np.arange(j0, j1 + 1, dtype=np.int64)
