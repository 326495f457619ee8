"""WGS84 geodesy: geodetic <-> ECEF <-> local NED/ENU, normal gravity, earth rate (thesis 4.3).

Pure ``jax.numpy`` functions written for one point (shape ``(3,)``), jittable, vmappable, and
also accepting leading batch axes (``(..., 3)``; origins broadcast against points).
All arithmetic is float64 (``import jaxslam`` enables it).

Conventions
-----------
* ``lla`` = (geodetic latitude deg, longitude deg, ellipsoidal height m), WGS84. Longitudes may be
  given in any range; returned longitudes are wrapped to ``(-180, 180]``. Because everything goes
  through ECEF, origin/point pairs across the antimeridian need no special case.
* ECEF in metres. NED (north, east, down) is the local tangent frame at ``origin_lla``; ENU is
  the ROS convention (east, north, up), used only at the I/O boundary.
* ``rot_ecef_to_ned(origin)`` is ``R_ned_ecef`` (rows: north, east, down unit vectors in ECEF),
  so ``p_ned = R_ned_ecef (x_ecef - x0_ecef)``.

References: NIMA TR8350.2 (WGS84, 3rd ed., 2000) ch. 3-4 for the constants and the normal
gravity formulas; Bowring (1976/1985) for the latitude iteration; Groves, *Principles of GNSS,
Inertial and Multisensor Integrated Navigation* (2nd ed.) ch. 2 for the frames.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = [
    "WGS84_A",
    "WGS84_F",
    "WGS84_B",
    "WGS84_E2",
    "WGS84_EP2",
    "WGS84_GM",
    "OMEGA_EARTH",
    "WGS84_GAMMA_E",
    "WGS84_GAMMA_P",
    "geodetic_to_ecef",
    "ecef_to_geodetic",
    "rot_ecef_to_ned",
    "ecef_to_ned",
    "ned_to_ecef",
    "lla_to_ned",
    "ned_to_lla",
    "ned_to_enu",
    "enu_to_ned",
    "cov_enu_to_ned",
    "cov_ned_to_enu",
    "normal_gravity",
    "earth_rate_ned",
    "wrap_lon_deg",
]

# --- WGS84 defining and derived constants (TR8350.2 tables 3.1, 3.3, 3.4) -----------------------
WGS84_A = 6378137.0  # semi-major axis (m)
WGS84_F = 1.0 / 298.257223563  # flattening
WGS84_B = WGS84_A * (1.0 - WGS84_F)  # semi-minor axis (m)
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared
WGS84_EP2 = WGS84_E2 / (1.0 - WGS84_E2)  # second eccentricity squared
WGS84_GM = 3.986004418e14  # geocentric gravitational constant incl. atmosphere (m^3/s^2)
OMEGA_EARTH = 7.292115e-5  # earth rotation rate (rad/s)
WGS84_GAMMA_E = 9.7803253359  # normal gravity at the equator (m/s^2)
WGS84_GAMMA_P = 9.8321849378  # normal gravity at the poles (m/s^2)
# Somigliana constant k = b*gamma_p / (a*gamma_e) - 1 and m = omega^2 a^2 b / GM
# (TR8350.2 eq. 4-1, 4-3)
_SOMIGLIANA_K = WGS84_B * WGS84_GAMMA_P / (WGS84_A * WGS84_GAMMA_E) - 1.0
_M = OMEGA_EARTH**2 * WGS84_A**2 * WGS84_B / WGS84_GM

# Bowring iterations: the error contracts roughly like e^4 per step (~1e-5 each) for terrestrial
# heights, so two steps from the reduced-latitude start reach float64 round-off (< 1e-9 m) for
# |h| << a; the third is margin. Fixed count: no data-dependent control flow under jit.
_BOWRING_ITERS = 3

_P_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def wrap_lon_deg(lon: Float[Array, "..."]) -> Float[Array, "..."]:
    """Wrap longitudes (deg) to ``(-180, 180]``."""
    w = jnp.mod(lon + 180.0, 360.0) - 180.0  # [-180, 180)
    return jnp.where(w == -180.0, 180.0, w)


def geodetic_to_ecef(lla: Float[Array, "3"]) -> Float[Array, "3"]:
    """WGS84 geodetic (deg, deg, m) -> ECEF (m).

    ``x = (N + h) cos(phi) cos(lambda)``, ``y = (N + h) cos(phi) sin(lambda)``,
    ``z = (N (1 - e^2) + h) sin(phi)`` with ``N = a / sqrt(1 - e^2 sin^2 phi)`` (TR8350.2 eq. 4-14).
    """
    lla = jnp.asarray(lla, dtype=jnp.float64)
    phi = jnp.deg2rad(lla[..., 0])
    lam = jnp.deg2rad(lla[..., 1])
    h = lla[..., 2]
    sphi, cphi = jnp.sin(phi), jnp.cos(phi)
    n = WGS84_A / jnp.sqrt(1.0 - WGS84_E2 * sphi**2)
    return jnp.stack(
        [
            (n + h) * cphi * jnp.cos(lam),
            (n + h) * cphi * jnp.sin(lam),
            (n * (1.0 - WGS84_E2) + h) * sphi,
        ],
        axis=-1,
    )


def ecef_to_geodetic(xyz: Float[Array, "3"]) -> Float[Array, "3"]:
    """ECEF (m) -> WGS84 geodetic (deg, deg, m), Bowring's iteration with a fixed step count.

    With ``p = sqrt(x^2 + y^2)`` and the reduced latitude ``beta``:
    ``phi = atan2(z + e'^2 b sin^3 beta, p - e^2 a cos^3 beta)``,
    ``beta = atan2((1 - f) sin phi, cos phi)``, iterated from ``beta_0 = atan2(a z, b p)``.
    Height without division by ``cos phi`` (well conditioned at the poles):
    ``h = p cos phi + z sin phi - a sqrt(1 - e^2 sin^2 phi)``.
    Accurate to float64 round-off (< 1e-9 m, < 1e-14 rad) for heights well inside
    +-1000 km of the ellipsoid; the region near the earth's centre is not supported.
    """
    xyz = jnp.asarray(xyz, dtype=jnp.float64)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    p = jnp.hypot(x, y)
    lam = jnp.arctan2(y, x)
    beta = jnp.arctan2(WGS84_A * z, WGS84_B * p)
    phi = beta
    for _ in range(_BOWRING_ITERS):
        sb, cb = jnp.sin(beta), jnp.cos(beta)
        phi = jnp.arctan2(
            z + WGS84_EP2 * WGS84_B * sb**3, p - WGS84_E2 * WGS84_A * cb**3
        )
        beta = jnp.arctan2((1.0 - WGS84_F) * jnp.sin(phi), jnp.cos(phi))
    sphi, cphi = jnp.sin(phi), jnp.cos(phi)
    h = p * cphi + z * sphi - WGS84_A * jnp.sqrt(1.0 - WGS84_E2 * sphi**2)
    return jnp.stack([jnp.rad2deg(phi), wrap_lon_deg(jnp.rad2deg(lam)), h], axis=-1)


def rot_ecef_to_ned(origin_lla: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """``R_ned_ecef`` at ``origin_lla``: rows are the north, east, down unit vectors in ECEF.

    ``R = [[-sphi clam, -sphi slam, cphi], [-slam, clam, 0], [-cphi clam, -cphi slam, -sphi]]``
    (Groves eq. 2.150, transposed).
    """
    origin_lla = jnp.asarray(origin_lla, dtype=jnp.float64)
    phi = jnp.deg2rad(origin_lla[..., 0])
    lam = jnp.deg2rad(origin_lla[..., 1])
    sp, cp, sl, cl = jnp.sin(phi), jnp.cos(phi), jnp.sin(lam), jnp.cos(lam)
    z = jnp.zeros_like(sp)
    return jnp.stack(
        [
            jnp.stack([-sp * cl, -sp * sl, cp], axis=-1),
            jnp.stack([-sl, cl, z], axis=-1),
            jnp.stack([-cp * cl, -cp * sl, -sp], axis=-1),
        ],
        axis=-2,
    )


def ecef_to_ned(xyz: Float[Array, "3"], origin_lla: Float[Array, "3"]) -> Float[Array, "3"]:
    """ECEF point (m) -> NED coordinates (m) relative to ``origin_lla``."""
    d = jnp.asarray(xyz, dtype=jnp.float64) - geodetic_to_ecef(origin_lla)
    return jnp.einsum("...ij,...j->...i", rot_ecef_to_ned(origin_lla), d)


def ned_to_ecef(ned: Float[Array, "3"], origin_lla: Float[Array, "3"]) -> Float[Array, "3"]:
    """NED coordinates (m) relative to ``origin_lla`` -> ECEF point (m)."""
    ned = jnp.asarray(ned, dtype=jnp.float64)
    R = rot_ecef_to_ned(origin_lla)
    return geodetic_to_ecef(origin_lla) + jnp.einsum("...ji,...j->...i", R, ned)


def lla_to_ned(lla: Float[Array, "3"], origin_lla: Float[Array, "3"]) -> Float[Array, "3"]:
    """Geodetic point (deg, deg, m) -> NED (m) relative to ``origin_lla``."""
    return ecef_to_ned(geodetic_to_ecef(lla), origin_lla)


def ned_to_lla(ned: Float[Array, "3"], origin_lla: Float[Array, "3"]) -> Float[Array, "3"]:
    """NED (m) relative to ``origin_lla`` -> geodetic point (deg, deg, m)."""
    return ecef_to_geodetic(ned_to_ecef(ned, origin_lla))


def _xnp(x):
    """numpy for numpy input (the I/O boundary: the MCAP reader and writer convert whole
    columns, and eager jax ops there would compile once per column length), else jax.numpy."""
    return np if isinstance(x, (np.ndarray, list, tuple, float, int)) else jnp


def ned_to_enu(x: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """NED vector -> ENU vector: ``(e, n, u) = (x_e, x_n, -x_d)``. Leading axes allowed
    (numpy in, numpy out)."""
    xp = _xnp(x)
    x = xp.asarray(x)
    return xp.stack([x[..., 1], x[..., 0], -x[..., 2]], axis=-1)


def enu_to_ned(x: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """ENU vector -> NED vector: ``(n, e, d) = (x_n, x_e, -x_u)``. Leading axes allowed
    (numpy in, numpy out)."""
    xp = _xnp(x)
    x = xp.asarray(x)
    return xp.stack([x[..., 1], x[..., 0], -x[..., 2]], axis=-1)


def cov_enu_to_ned(C: Float[Array, "... 3 3"]) -> Float[Array, "... 3 3"]:
    """ENU covariance (m^2) -> NED covariance: ``T C T^T`` with the permutation-sign ``T``.

    ``T`` is its own inverse, so :func:`cov_ned_to_enu` is the same map. Leading axes allowed
    (numpy in, numpy out).
    """
    xp = _xnp(C)
    C = xp.asarray(C)
    T = xp.asarray(_P_NED_ENU).astype(C.dtype)
    return T @ C @ T.T


def cov_ned_to_enu(C: Float[Array, "... 3 3"]) -> Float[Array, "... 3 3"]:
    """NED covariance (m^2) -> ENU covariance (same permutation as :func:`cov_enu_to_ned`)."""
    return cov_enu_to_ned(C)


def normal_gravity(lat_deg: Float[Array, ""], h_m: Float[Array, ""]) -> Float[Array, ""]:
    """WGS84 normal gravity magnitude (m/s^2, positive) at geodetic latitude and height.

    Somigliana on the ellipsoid (TR8350.2 eq. 4-1):
    ``gamma_0 = gamma_e (1 + k sin^2 phi) / sqrt(1 - e^2 sin^2 phi)``,
    ``k = b gamma_p/(a gamma_e) - 1``;
    second-order free-air height correction (TR8350.2 eq. 4-3):
    ``gamma_h = gamma_0 [1 - 2/a (1 + f + m - 2 f sin^2 phi) h + 3 h^2 / a^2]``,
    ``m = omega^2 a^2 b / GM``. Against the exact closed-form normal field (TR8350.2 eq. 4-4..4-8)
    the series is off by less than ``1e-10 + 2e-10 |h|`` m/s^2 (about 1.5e-6 at h = 20 km).
    Gravity points down in NED: ``g_ned = (0, 0, normal_gravity(lat, h))``.
    """
    phi = jnp.deg2rad(jnp.asarray(lat_deg, dtype=jnp.float64))
    h = jnp.asarray(h_m, dtype=jnp.float64)
    s2 = jnp.sin(phi) ** 2
    g0 = WGS84_GAMMA_E * (1.0 + _SOMIGLIANA_K * s2) / jnp.sqrt(1.0 - WGS84_E2 * s2)
    corr = (
        1.0
        - 2.0 / WGS84_A * (1.0 + WGS84_F + _M - 2.0 * WGS84_F * s2) * h
        + 3.0 * h**2 / WGS84_A**2
    )
    return g0 * corr


# for host-side calls: run eagerly, each operation of `normal_gravity` is compiled separately in
# every process (one executable here)
normal_gravity_jit = jax.jit(normal_gravity)


def earth_rate_ned(lat_deg: Float[Array, ""]) -> Float[Array, "3"]:
    """Earth rotation rate in NED (rad/s): ``omega_ie^n = Omega (cos phi, 0, -sin phi)``."""
    phi = jnp.deg2rad(jnp.asarray(lat_deg, dtype=jnp.float64))
    return OMEGA_EARTH * jnp.stack([jnp.cos(phi), jnp.zeros_like(phi), -jnp.sin(phi)], axis=-1)
