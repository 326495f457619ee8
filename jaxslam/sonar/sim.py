"""Side-scan sonar simulator with truth (for tests and examples of thesis ch. 7-8).

A seabed (smooth relief on a depth grid, a log-normal reflectivity texture, known targets -
boxes, standing cylinders, spheres - resting on it), an AUV-like lawnmower survey at constant
altitude (optional small roll / pitch), a known :class:`~jaxslam.sonar.types.SonarMounting`, and
rendered port / starboard swaths.  Everything is numpy (vectorised over pings and samples) and
independent of :mod:`jaxslam.sonar.geometry`, so the geometry can be tested against it.

Rendering (per ping; the 2-D "profile" method of heightfield sonar simulators, e.g. Bell &
Linnett, "Simulation and analysis of synthetic sidescan sonar images", IEE Proc. Radar Sonar
Navig. 144(4), 1997):

1. The beam plane (sonar ``y-z`` plane) is spanned by its horizontal direction ``d_h`` (towards
   starboard) and its steepest-descent direction ``v``; the scene surface (seabed with the targets'
   tops and walls, a 2.5-D heightfield) is sampled along the plane at horizontal offsets ``s``
   (``oversample`` points per range sample) by a fixed-point solve of ``z(s, t) = depth(x(s, t))``
   (exact for a vertical plane, converges for small pitch).
2. Occlusion: a profile point at in-plane polar angle ``beta = atan2(s, t)`` is lit iff no point
   nearer nadir on the same side has a larger ``|beta|`` (running maximum outwards) - this makes
   the acoustic shadows behind targets.  A point belongs to the channel whose half plane
   (``sigma y_sonar >= 0``) contains it.
3. For every sample centre ``r_j = (j + 0.5) R / S`` every lit profile segment whose slant-range
   interval contains ``r_j`` contributes (the arc of radius ``r_j`` meets the seabed there; several
   crossings add up, i.e. layover)

       I = SL mu cos^2(psi) B(a) r^-n 10^(-2 alpha r / 10),

   ``mu`` the reflectivity, ``cos^2 psi`` Lambert's law for backscatter with ``psi`` the incidence
   on the profile segment (Lurton, *An Introduction to Underwater Acoustics*, 2010, sec. 3.4;
   the along-track slope is ignored, the usual 2-D approximation), ``B(a)`` a Gaussian vertical
   beam pattern around the depression tilt (half power at +-width/2), ``r^-n`` two-way spreading
   (``n = 4`` for spherical spreading of intensity) and ``alpha`` the absorption (dB/m).
   Samples no arc meets the seabed at stay empty: the water column before the first bottom
   return and the shadows.
4. Speckle (fully developed, ``looks``-look Gamma intensity of unit mean), an optional slow
   gain drift, additive noise (exponential intensity of mean ``noise_floor``) and optional
   water-column clutter (bright short blobs before the bottom, for the bottom tracker); a fixed
   ``seed`` makes everything deterministic.

Truth per ping and sample: the seabed point the arc meets on the channel's own side of the
beam plane's deepest direction, nearest nadir (the same branch :mod:`jaxslam.sonar.geometry`
solves for), and whether it lies on a target.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Optional

import numpy as np
from scipy import ndimage
from scipy.spatial.transform import Rotation

from jaxslam.sonar.geometry import Bathymetry
from jaxslam.sonar.types import PingPoses, SideScanPings, SonarMounting

__all__ = [
    "Target",
    "SeabedSpec",
    "SurveySpec",
    "SonarSpec",
    "SideScanScenario",
    "SeabedTruth",
    "SideScanTruth",
    "SideScanSim",
    "default_targets",
    "make_seabed",
    "survey_poses",
    "simulate_sidescan",
]

_KINDS = ("box", "cylinder", "sphere")


@dataclasses.dataclass(frozen=True)
class Target:
    """A target resting on the seabed.

    kind: 'box' (size = length along ``yaw``, width, height), 'cylinder' (standing, vertical axis;
        size = radius, height) or 'sphere' (size = radius,).
    north, east: horizontal position of the footprint centre (m, NED).
    yaw_rad: box orientation (rad, length axis from north towards east).
    reflectivity: backscatter coefficient ``mu`` of its surface (linear).
    """

    kind: str
    north: float
    east: float
    size: tuple
    yaw_rad: float = 0.0
    reflectivity: float = 1.0

    def __post_init__(self):
        n = {"box": 3, "cylinder": 2, "sphere": 1}.get(self.kind)
        if n is None or len(self.size) != n:
            raise ValueError(f"target kind {self.kind!r} needs size of length {n} (kinds {_KINDS})")

    @property
    def height_m(self) -> float:
        return float(2.0 * self.size[0]) if self.kind == "sphere" else float(self.size[-1])

    @property
    def radius_m(self) -> float:
        """Horizontal half-extent (m): footprint circumradius."""
        if self.kind == "box":
            return 0.5 * math.hypot(self.size[0], self.size[1])
        return float(self.size[0])


@dataclasses.dataclass(frozen=True)
class SeabedSpec:
    """Seabed: depth = base + slope . (n, e) + smooth relief; reflectivity = log-normal texture.

    The grids cover ``extent_n`` x ``extent_e`` (m).  Relief: Gaussian-smoothed white noise of
    correlation length ``relief_scale_m`` scaled to standard deviation ``relief_std_m``.
    Reflectivity: ``mu_mean exp(c n - c^2/2)`` with ``n`` smoothed unit noise (scale
    ``texture_scale_m``) and ``c = texture_contrast`` (0: uniform seabed).
    """

    extent_n: tuple = (-40.0, 80.0)
    extent_e: tuple = (-40.0, 90.0)
    depth_resolution_m: float = 0.5
    reflectivity_resolution_m: float = 0.2
    base_depth_m: float = 20.0
    slope_ne: tuple = (0.0, 0.0)
    relief_std_m: float = 0.3
    relief_scale_m: float = 8.0
    mu_mean: float = 0.3
    texture_contrast: float = 0.4
    texture_scale_m: float = 1.5


@dataclasses.dataclass(frozen=True)
class SurveySpec:
    """Lawnmower survey at constant altitude: ``n_lines`` lines of ``line_length_m`` heading north,
    south, north, ... starting at ``start_ne`` and stepping ``line_spacing_m`` east.  Pings at
    ``ping_rate_hz`` while on a line (turns are not pinged); roll and pitch are sinusoids of
    amplitude ``roll_amp_rad`` / ``pitch_amp_rad`` and period ``motion_period_s``."""

    n_lines: int = 3
    line_length_m: float = 40.0
    line_spacing_m: float = 24.0
    start_ne: tuple = (0.0, 0.0)
    speed_mps: float = 1.5
    ping_rate_hz: float = 10.0
    altitude_m: float = 8.0
    roll_amp_rad: float = 0.0
    pitch_amp_rad: float = 0.0
    motion_period_s: float = 7.0
    t0_ns: int = 1_700_000_000_000_000_000
    origin_lla: tuple = (63.44, 10.40, 0.0)


@dataclasses.dataclass(frozen=True)
class SonarSpec:
    """The sonar and the acoustics.  Loss ``r^-spreading_exponent 10^(-2 alpha r / 10)``; vertical
    beam pattern ``2^(-((a - beam_tilt) / (beam_width / 2))^2)`` (``None`` width: omnidirectional);
    ``tvg_applied`` multiplies the recorded samples by the inverse loss (as many sonars do);
    ``gain_jitter_std`` is the log standard deviation of a slow gain drift (correlation
    ``gain_jitter_pings`` pings) common to both channels."""

    n_samples: int = 1024
    max_range_m: float = 30.0
    sound_velocity_mps: float = 1500.0
    frequency_hz: float = 680e3
    source_level: float = 1e6
    spreading_exponent: float = 4.0
    absorption_db_per_m: float = 0.15
    beam_tilt_rad: float = math.radians(45.0)
    beam_width_rad: Optional[float] = math.radians(60.0)
    speckle_looks: float = 4.0
    noise_floor: float = 1e-5
    gain_jitter_std: float = 0.0
    gain_jitter_pings: float = 10.0
    clutter_probability: float = 0.0
    altitude_noise_m: float = 0.05
    oversample: int = 1
    tvg_applied: bool = False


def default_targets(survey: SurveySpec = SurveySpec()) -> tuple:
    """One box, one cylinder and one sphere between the first two lines (each seen looking east
    from line 0 and looking west from line 1, both on starboard) and, with three lines or more,
    a box between lines 1 and 2 (seen on port from both)."""
    n0, e0 = survey.start_ne
    L, d = survey.line_length_m, survey.line_spacing_m
    out = [
        Target("box", n0 + 0.3 * L, e0 + 0.40 * d, (2.0, 1.0, 1.0), yaw_rad=0.3),
        Target("cylinder", n0 + 0.5 * L, e0 + 0.55 * d, (0.5, 1.2)),
        Target("sphere", n0 + 0.7 * L, e0 + 0.45 * d, (0.6,)),
    ]
    if survey.n_lines >= 3:
        out.append(Target("box", n0 + 0.5 * L, e0 + 1.5 * d, (1.5, 1.5, 0.8)))
    return tuple(out)


@dataclasses.dataclass(frozen=True)
class SideScanScenario:
    seabed: SeabedSpec = SeabedSpec()
    survey: SurveySpec = SurveySpec()
    sonar: SonarSpec = SonarSpec()
    mounting: SonarMounting = dataclasses.field(
        default_factory=lambda: SonarMounting(np.array([0.4, 0.0, 0.3]), np.array([0.0, 0.0, 0.0]))
    )
    targets: Optional[tuple] = None  # None: default_targets(survey)
    seed: int = 0


@dataclasses.dataclass(frozen=True)
class SeabedTruth:
    """bathymetry: seabed depth grid (no targets), a :class:`~jaxslam.sonar.geometry.Bathymetry`
    of numpy arrays.  reflectivity: (Mn, Me) ``mu`` on its own grid (``refl_origin_ne``,
    ``refl_spacing_m``)."""

    bathymetry: Bathymetry
    reflectivity: np.ndarray
    refl_origin_ne: np.ndarray
    refl_spacing_m: np.ndarray

    def depth_at(self, n, e) -> np.ndarray:
        return _bilinear(self.bathymetry.depth_m, self.bathymetry.origin_ne, self.bathymetry.spacing_m, n, e)

    def reflectivity_at(self, n, e) -> np.ndarray:
        return _bilinear(self.reflectivity, self.refl_origin_ne, self.refl_spacing_m, n, e)


@dataclasses.dataclass(frozen=True)
class SideScanTruth:
    """Truth of a simulated survey (P pings, S samples; channel axis 0 = port, 1 = starboard).

    poses: vehicle poses at the ping stamps; mounting; targets (tuple of :class:`Target`) with
    target_base_ned (T, 3) footprint centre on the seabed and target_top_ned (T, 3) highest point;
    seabed grids; line (P,) survey line index; p_sonar (P, 3), R_ned_sonar (P, 3, 3) transducer
    poses; altitude_m (P,) vertical transducer altitude above the seabed (no targets);
    first_return_m (P, 2) slant range of each channel's first bottom return; sample_points_ned
    (2, P, S, 3) where each sample's arc meets the seabed (module notes; NaN: none);
    sample_on_target (2, P, S) bool; echo_free (2, P, S) float64 noise-free intensity.
    """

    poses: PingPoses
    mounting: SonarMounting
    targets: tuple
    target_base_ned: np.ndarray
    target_top_ned: np.ndarray
    seabed: SeabedTruth
    line: np.ndarray
    p_sonar: np.ndarray
    R_ned_sonar: np.ndarray
    altitude_m: np.ndarray
    first_return_m: np.ndarray
    sample_points_ned: np.ndarray
    sample_on_target: np.ndarray
    echo_free: np.ndarray


@dataclasses.dataclass(frozen=True)
class SideScanSim:
    pings: SideScanPings
    truth: SideScanTruth


# ---------------------------------------------------------------------------------- seabed


def _bilinear(grid, origin, spacing, n, e):
    fn = np.clip((np.asarray(n) - origin[0]) / spacing[0], 0.0, grid.shape[0] - 1.0)
    fe = np.clip((np.asarray(e) - origin[1]) / spacing[1], 0.0, grid.shape[1] - 1.0)
    i = np.minimum(np.floor(fn).astype(np.intp), grid.shape[0] - 2)
    j = np.minimum(np.floor(fe).astype(np.intp), grid.shape[1] - 2)
    tn, te = fn - i, fe - j
    g00, g01, g10, g11 = grid[i, j], grid[i, j + 1], grid[i + 1, j], grid[i + 1, j + 1]
    return (g00 * (1 - te) + g01 * te) * (1 - tn) + (g10 * (1 - te) + g11 * te) * tn


def _smooth_noise(rng, shape, sigma_cells):
    """Unit-variance Gaussian-correlated noise (std normalised after smoothing)."""
    x = ndimage.gaussian_filter(rng.standard_normal(shape), sigma_cells, mode="wrap")
    return x / max(float(x.std()), 1e-12)


def make_seabed(spec: SeabedSpec, rng: np.random.Generator) -> SeabedTruth:
    """Depth and reflectivity grids of :class:`SeabedSpec`."""
    dr = spec.depth_resolution_m
    nn = np.arange(spec.extent_n[0], spec.extent_n[1] + 0.5 * dr, dr)
    ee = np.arange(spec.extent_e[0], spec.extent_e[1] + 0.5 * dr, dr)
    N, E = np.meshgrid(nn, ee, indexing="ij")
    relief = spec.relief_std_m * _smooth_noise(rng, N.shape, spec.relief_scale_m / dr) if spec.relief_std_m > 0 else 0.0
    depth = spec.base_depth_m + spec.slope_ne[0] * N + spec.slope_ne[1] * E + relief
    bathy = Bathymetry(np.asarray(depth, np.float64), np.array([nn[0], ee[0]]), np.array([dr, dr]))
    rr = spec.reflectivity_resolution_m
    mn = int(round((spec.extent_n[1] - spec.extent_n[0]) / rr)) + 1
    me = int(round((spec.extent_e[1] - spec.extent_e[0]) / rr)) + 1
    c = spec.texture_contrast
    if c > 0:
        tex = _smooth_noise(rng, (mn, me), spec.texture_scale_m / rr)
        refl = spec.mu_mean * np.exp(c * tex - 0.5 * c * c)
    else:
        refl = np.full((mn, me), spec.mu_mean)
    return SeabedTruth(bathy, refl, np.array([spec.extent_n[0], spec.extent_e[0]]), np.array([rr, rr]))


def _target_bases(targets, seabed: SeabedTruth) -> np.ndarray:
    if not targets:
        return np.zeros((0, 3))
    n = np.array([t.north for t in targets])
    e = np.array([t.east for t in targets])
    return np.stack([n, e, seabed.depth_at(n, e)], axis=1)


def _targets_on(n, e, depth, targets, bases, refl=None):
    """Put the targets on a seabed ``depth`` sampled at flat ``n, e``: returns (depth, refl, tid);
    each target is evaluated only on the points inside its bounding square."""
    depth = depth.copy()
    refl = None if refl is None else refl.copy()
    tid = np.full(n.shape, -1, np.int32)
    for k, (t, b) in enumerate(zip(targets, bases)):
        rad = t.radius_m
        sel = np.nonzero((np.abs(n - b[0]) <= rad) & (np.abs(e - b[1]) <= rad))[0]
        if sel.size == 0:
            continue
        dn, de = n[sel] - b[0], e[sel] - b[1]
        if t.kind == "box":
            c, s = math.cos(t.yaw_rad), math.sin(t.yaw_rad)
            x, y = c * dn + s * de, -s * dn + c * de
            inside = (np.abs(x) <= 0.5 * t.size[0]) & (np.abs(y) <= 0.5 * t.size[1])
            top = np.full(sel.shape, b[2] - t.size[2])
        elif t.kind == "cylinder":
            inside = dn * dn + de * de <= t.size[0] ** 2
            top = np.full(sel.shape, b[2] - t.size[1])
        else:
            R = t.size[0]
            d2 = dn * dn + de * de
            inside = d2 <= R * R
            top = b[2] - R - np.sqrt(np.maximum(R * R - d2, 0.0))
        hit = inside & (top < depth[sel])
        hs = sel[hit]
        depth[hs] = top[hit]
        tid[hs] = k
        if refl is not None:
            refl[hs] = t.reflectivity
    return depth, refl, tid


# ---------------------------------------------------------------------------------- survey


def survey_poses(survey: SurveySpec, seabed: SeabedTruth, mounting: SonarMounting):
    """Ping stamps, vehicle poses and line index of the lawnmower survey.

    The body depth keeps the transducer ``altitude_m`` above the seabed along track (seabed depth
    under the body smoothed over ~5 m so the vehicle does not follow every bump)."""
    step = survey.speed_mps / survey.ping_rate_hz
    n_per = int(math.floor(survey.line_length_m / step)) + 1
    n0, e0 = survey.start_ne
    turn_s = 0.5 * math.pi * survey.line_spacing_m / survey.speed_mps
    north, east, yaw, t, line = [], [], [], [], []
    t_line = 0.0
    for k in range(survey.n_lines):
        along = np.arange(n_per) * step
        north.append(n0 + (along if k % 2 == 0 else survey.line_length_m - along))
        east.append(np.full(n_per, e0 + k * survey.line_spacing_m))
        yaw.append(np.full(n_per, 0.0 if k % 2 == 0 else math.pi))
        t.append(t_line + np.arange(n_per) / survey.ping_rate_hz)
        line.append(np.full(n_per, k, np.int32))
        t_line = t[-1][-1] + turn_s
    north, east, yaw, t, line = (np.concatenate(x) for x in (north, east, yaw, t, line))
    w = 2.0 * math.pi * t / survey.motion_period_s
    roll = survey.roll_amp_rad * np.sin(w)
    pitch = survey.pitch_amp_rad * np.sin(0.77 * w + 0.5)
    R = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=1)).as_matrix()
    lever = np.asarray(mounting.lever_arm_frd, np.float64)
    off = R @ lever  # (P, 3)
    seabed_z = seabed.depth_at(north + off[:, 0], east + off[:, 1])
    win = max(1, int(round(5.0 / step)))
    smooth = np.empty_like(seabed_z)
    for k in range(survey.n_lines):  # per line (short loop over lines, not pings)
        m = line == k
        smooth[m] = ndimage.uniform_filter1d(seabed_z[m], win, mode="nearest")
    z = smooth - survey.altitude_m - off[:, 2]
    p = np.stack([north, east, z], axis=1)
    stamps = survey.t0_ns + np.round(t * 1e9).astype(np.int64)
    return stamps, p, R, np.stack([roll, pitch, yaw], axis=1), line


# ------------------------------------------------------------------------------- rendering


def _beam_pattern(a, sonar: SonarSpec):
    if sonar.beam_width_rad is None:
        return np.ones_like(a)
    return np.exp2(-(((a - sonar.beam_tilt_rad) / (0.5 * sonar.beam_width_rad)) ** 2))


def _loss(r, sonar: SonarSpec):
    return r ** (-sonar.spreading_exponent) * 10.0 ** (-2.0 * sonar.absorption_db_per_m * r / 10.0)


def _render(p_s, R_ns, seabed, targets, bases, sonar: SonarSpec):
    """Noise-free echo (2, P, S), truth points (2, P, S, 3), on-target (2, P, S), first return (P, 2)."""
    P = p_s.shape[0]
    S = sonar.n_samples
    dr = sonar.max_range_m / S
    ds = dr / sonar.oversample
    half = int(math.ceil(sonar.max_range_m / ds))
    s = np.arange(-half, half + 1) * ds  # (K,), s[half] == 0
    xa, ya, za = R_ns[:, :, 0], R_ns[:, :, 1], R_ns[:, :, 2]
    ez = np.array([0.0, 0.0, 1.0])
    dh = np.cross(ez, xa)
    dh /= np.linalg.norm(dh, axis=1, keepdims=True)
    dh *= np.sign(np.sum(dh * ya, axis=1, keepdims=True))
    v = np.cross(xa, dh)
    v *= np.sign(v[:, 2:3])
    K = s.size
    # fixed-point solve of the profile depth t(s): p_s,z + t v_z = depth(p_s + s dh + t v); one
    # pass is exact when the beam plane is vertical (no pitch), otherwise 4 passes
    bn = (p_s[:, 0:1] + s[None, :] * dh[:, 0:1]).ravel()
    be = (p_s[:, 1:2] + s[None, :] * dh[:, 1:2]).ravel()
    vn = np.repeat(v[:, 0], K)
    ve = np.repeat(v[:, 1], K)
    vz = np.repeat(v[:, 2], K)
    pz = np.repeat(p_s[:, 2], K)
    n_iter = 1 if np.max(np.abs(v[:, :2])) < 1e-12 else 4
    t = np.zeros(P * K)
    for it in range(n_iter):
        n_, e_ = bn + t * vn, be + t * ve
        depth = seabed.depth_at(n_, e_)
        last = it == n_iter - 1
        depth, refl, tid = _targets_on(n_, e_, depth, targets, bases, seabed.reflectivity_at(n_, e_) if last else None)
        t = (depth - pz) / vz
    t = t.reshape(P, K)
    refl = refl.reshape(P, K)
    tid = tid.reshape(P, K)
    r = np.hypot(s[None, :], t)
    ys = s[None, :] * np.sum(dh * ya, 1)[:, None] + t * np.sum(v * ya, 1)[:, None]
    zs = s[None, :] * np.sum(dh * za, 1)[:, None] + t * np.sum(v * za, 1)[:, None]
    # occlusion: running max of |beta| outwards from nadir on each side
    beta = np.arctan2(s[None, :], t)
    lit = np.zeros((P, K), bool)
    right = beta[:, half:]
    lit[:, half:] = right >= np.maximum.accumulate(right, axis=1) - 1e-12
    left = -beta[:, : half + 1][:, ::-1]
    lit[:, : half + 1] |= (left >= np.maximum.accumulate(left, axis=1) - 1e-12)[:, ::-1]
    t_f, r_f, ys_f, zs_f, refl_f, tid_f = (x.ravel() for x in (t, r, ys, zs, refl, tid))

    echo = np.zeros((2, P * S))
    pts = np.full((2, P * S, 3), np.nan)
    on_t = np.zeros((2, P * S), bool)
    first = np.full((P, 2), np.nan)
    # a channel's half plane reaches past s = 0 by at most R |v.y| / |dh.y| (roll): work on
    # that part of the profile only
    dy, vy = np.abs(np.sum(dh * ya, 1)), np.abs(np.sum(v * ya, 1))
    m = min(half, int(np.ceil(sonar.max_range_m * np.max(vy / np.maximum(dy, 1e-9)) / ds)) + 2)
    for ci, sigma in enumerate((-1.0, 1.0)):
        c0, c1 = (0, half + m + 1) if sigma < 0 else (half - m, K)
        inch = lit[:, c0:c1] & (sigma * ys[:, c0:c1] >= 0.0)
        first[:, ci] = np.where(inch, r[:, c0:c1], np.inf).min(axis=1)
        seg = inch[:, :-1] & inch[:, 1:]
        pi_, ki = np.nonzero(seg)
        ki = ki + c0
        g0 = pi_ * K + ki  # flat index of the segment start
        r0, r1 = r_f[g0], r_f[g0 + 1]
        lo, hi = np.minimum(r0, r1), np.maximum(r0, r1)
        j_lo = np.clip(np.ceil(lo / dr - 0.5), 0, S).astype(np.int64)
        j_hi = np.clip(np.ceil(hi / dr - 0.5), 0, S).astype(np.int64)
        cnt = j_hi - j_lo
        keep = cnt > 0
        pi_, ki, g0, r0, r1, j_lo, cnt = pi_[keep], ki[keep], g0[keep], r0[keep], r1[keep], j_lo[keep], cnt[keep]
        idx = np.repeat(np.arange(cnt.size), cnt)
        j = j_lo[idx] + (np.arange(idx.size) - np.repeat(np.cumsum(cnt) - cnt, cnt))
        pp, kk, gg = pi_[idx], ki[idx], g0[idx]
        # exact crossing of the circle r_j with the straight segment: |P0 + f d|^2 = r_j^2
        rj = (j + 0.5) * dr
        s0, t0 = s[kk], t_f[gg]
        dt = t_f[gg + 1] - t0
        qa = ds * ds + dt * dt
        qb = 2.0 * (s0 * ds + t0 * dt)
        qc = s0 * s0 + t0 * t0 - rj * rj
        sq = np.sqrt(np.maximum(qb * qb - 4.0 * qa * qc, 0.0))
        f_hi, f_lo = (-qb + sq) / (2.0 * qa), (-qb - sq) / (2.0 * qa)
        f = np.clip(np.where((f_hi >= 0.0) & (f_hi <= 1.0), f_hi, f_lo), 0.0, 1.0)
        lerp = lambda x: x[gg] + f * (x[gg + 1] - x[gg])  # noqa: E731
        sj = s0 + f * ds
        tj = t0 + f * dt
        mu = lerp(refl_f)
        cos_psi = np.abs(dt * (-sj) - ds * (-tj)) / (np.hypot(dt, ds) * rj)  # |n . u|, n ~ (dt, -ds)
        aj = np.arctan2(lerp(zs_f), sigma * lerp(ys_f))
        inten = sonar.source_level * mu * cos_psi**2 * _beam_pattern(aj, sonar) * _loss(rj, sonar)
        flat = pp * S + j
        echo[ci] = np.bincount(flat, weights=inten, minlength=P * S)
        # truth: crossing on the channel's side of the deepest direction, nearest nadir
        side_ok = sigma * sj >= 0.0
        fs, asj = flat[side_ok], np.abs(sj[side_ok])
        order = np.lexsort((asj, fs))
        uf, first_i = np.unique(fs[order], return_index=True)
        sel = np.nonzero(side_ok)[0][order[first_i]]
        q = pp[sel]
        Xj = p_s[q] + sj[sel, None] * dh[q] + tj[sel, None] * v[q]
        pts[ci, uf] = Xj
        on_t[ci, uf] = (tid_f[gg[sel]] >= 0) | (tid_f[gg[sel] + 1] >= 0)
    return echo.reshape(2, P, S), pts.reshape(2, P, S, 3), on_t.reshape(2, P, S), first


@functools.cache
def _ned_to_lla_fn():
    import jax

    from jaxslam.geodesy import ned_to_lla

    return jax.jit(jax.vmap(ned_to_lla, in_axes=(0, None)))


def _ned_to_lla_batch(p, origin):
    return _ned_to_lla_fn()(p, origin)


def simulate_sidescan(scenario: SideScanScenario = SideScanScenario(), trajectory=None) -> SideScanSim:
    """Simulate the survey of ``scenario``; deterministic for a given ``scenario.seed``.

    trajectory: optional ``(stamp_ns (P,) int64, p_ned (P, 3) m, R_ned_frd (P, 3, 3), line (P,))``
    vehicle poses at the ping times to render along instead of the lawnmower of
    ``scenario.survey`` (e.g. the true trajectory of a :mod:`jaxslam.sim` INS/GNSS mission, so
    one mission carries IMU, GNSS and side-scan of the same motion); ``line`` labels the passes
    (evaluation only). ``survey.origin_lla`` must then be the mission's NED origin."""
    rng = np.random.default_rng(scenario.seed)
    sonar, survey = scenario.sonar, scenario.survey
    targets = default_targets(survey) if scenario.targets is None else tuple(scenario.targets)
    seabed = make_seabed(scenario.seabed, rng)
    bases = _target_bases(targets, seabed)
    tops = bases - np.array([[0.0, 0.0, t.height_m] for t in targets]).reshape(-1, 3)
    if trajectory is None:
        stamps, p, R, rpy, line = survey_poses(survey, seabed, scenario.mounting)
    else:
        stamps, p, R, line = (np.asarray(a) for a in trajectory)
        stamps, p, R, line = stamps.astype(np.int64), p.astype(np.float64), R.astype(np.float64), line.astype(np.int32)
        if not (p.shape == (stamps.size, 3) and R.shape == (stamps.size, 3, 3) and line.shape == (stamps.size,)):
            raise ValueError(f"trajectory shapes {stamps.shape}, {p.shape}, {R.shape}, {line.shape} do not match")
        rpy = Rotation.from_matrix(R).as_euler("ZYX")[:, ::-1].copy()
    lever = np.asarray(scenario.mounting.lever_arm_frd, np.float64)
    R_bs = Rotation.from_euler("ZYX", np.asarray(scenario.mounting.rpy_rad, np.float64)[::-1]).as_matrix()
    p_s = p + R @ lever
    R_ns = R @ R_bs
    echo, pts, on_t, first = _render(p_s, R_ns, seabed, targets, bases, sonar)

    P, S = p.shape[0], sonar.n_samples
    raw = echo.copy()
    if sonar.speckle_looks and sonar.speckle_looks > 0:
        raw *= rng.gamma(sonar.speckle_looks, 1.0 / sonar.speckle_looks, size=raw.shape)
    if sonar.gain_jitter_std > 0:  # slow source-level / gain drift, common to both channels
        drift = ndimage.gaussian_filter1d(rng.standard_normal(P), sonar.gain_jitter_pings, mode="nearest")
        drift /= max(float(drift.std()), 1e-12)
        raw *= np.exp(sonar.gain_jitter_std * drift)[None, :, None]
    if sonar.clutter_probability > 0:
        level = np.nanmedian(np.where(echo > 0, echo, np.nan), axis=2, keepdims=True)
        hit = rng.random((2, P)) < sonar.clutter_probability
        dr = sonar.max_range_m / S
        for ci, pi_ in zip(*np.nonzero(hit)):  # a handful of blobs: loop over blobs only
            j1 = int(first[pi_, ci] / dr) - 4
            if j1 > 8:
                j0 = int(rng.integers(2, j1 - 6))
                raw[ci, pi_, j0 : j0 + int(rng.integers(2, 6))] += 20.0 * level[ci, pi_, 0]
    raw += rng.exponential(sonar.noise_floor, size=raw.shape)
    if sonar.tvg_applied:
        rj = (np.arange(S) + 0.5) * (sonar.max_range_m / S)
        raw = raw / (_loss(rj, sonar) * sonar.source_level)

    # truth altitude: seabed (no targets) under the transducer
    alt = seabed.depth_at(p_s[:, 0], p_s[:, 1]) - p_s[:, 2]
    origin = np.asarray(survey.origin_lla, np.float64)
    lla = np.asarray(_ned_to_lla_batch(p, origin))
    pings = SideScanPings(
        stamp_ns=stamps,
        port=raw[0].astype(np.float32),
        starboard=raw[1].astype(np.float32),
        slant_range_m=np.full(P, sonar.max_range_m),
        sound_velocity_mps=np.full(P, sonar.sound_velocity_mps),
        altitude_m=alt + sonar.altitude_noise_m * rng.standard_normal(P),
        nav_lla=lla,
        nav_rpy_rad=rpy.copy(),
        frequency_hz=sonar.frequency_hz,
        source="simulated side-scan",
        counts={"read": P, "used": P},
    )
    truth = SideScanTruth(
        poses=PingPoses(stamps, origin, p, R),
        mounting=scenario.mounting,
        targets=targets,
        target_base_ned=bases,
        target_top_ned=tops,
        seabed=seabed,
        line=line,
        p_sonar=p_s,
        R_ned_sonar=R_ns,
        altitude_m=alt,
        first_return_m=first,
        sample_points_ned=pts,
        sample_on_target=on_t,
        echo_free=echo,
    )
    return SideScanSim(pings, truth)


def gap_targets(waypoints_ne: np.ndarray, per_gap: int, radius_m: float = 0.5, height_m: float = 1.0, jitter_m: float = 2.0,
                rng: Optional[np.random.Generator] = None) -> tuple:
    """``per_gap`` standing cylinders midway between each pair of neighbouring lines of a
    lawnmower (``waypoints_ne`` (K, 2) of :func:`jaxslam.sim.vessel.lawnmower_waypoints`: legs
    ``wp[2i] -> wp[2i+1]``), evenly along the line (20-80 % of its length), each moved by up to
    ``jitter_m`` along and across (``rng``; none without)."""
    wp = np.asarray(waypoints_ne, np.float64)
    out = []
    for i in range(wp.shape[0] // 2 - 1):
        a, b, c, d = wp[2 * i], wp[2 * i + 1], wp[2 * i + 2], wp[2 * i + 3]
        for f in np.linspace(0.2, 0.8, per_gap) if per_gap > 1 else [0.5] * per_gap:
            p = 0.5 * ((a + f * (b - a)) + (d + f * (c - d)))  # the next leg runs the other way
            if rng is not None:
                p = p + rng.uniform(-jitter_m, jitter_m, 2)
            out.append(Target("cylinder", float(p[0]), float(p[1]), (float(radius_m), float(height_m))))
    return tuple(out)


def mission_sidescan(result, spec=None) -> SideScanSim:
    """Side-scan pings of a simulated INS/GNSS mission (``result``: a
    :class:`jaxslam.sim.SimResult`; ``spec``: a :class:`jaxslam.sim.SidescanSpec`, default the
    scenario's ``sidescan``): rendered along the true poses at the IMU stamps nearest to each
    ping time, over a seabed covering the survey plus the sonar's range, targets between the
    lines (:func:`gap_targets`); ``line`` of the truth is the vessel's guidance segment."""
    sc = result.scenario
    spec = sc.sidescan if spec is None else spec
    if spec is None:
        raise ValueError("the scenario has no sidescan section")
    stamps = np.asarray(result.log.imu.stamp_ns, np.int64)
    t0 = sc.static_s + 2.0 if spec.start_s is None else float(spec.start_s)
    first = int(sc.start_time_ns) + int(round(t0 * 1e9))
    want = np.arange(first, stamps[-1] + 1, int(round(1e9 / spec.ping_rate_hz)), dtype=np.int64)  # exact ns
    i = np.unique(np.clip(np.searchsorted(stamps, want), 0, stamps.size - 1))
    wp = np.asarray(result.waypoints_ne)
    pad = spec.max_range_m + 15.0
    lo, hi = np.minimum(wp.min(0), result.p_ned[:, :2].min(0)) - pad, np.maximum(wp.max(0), result.p_ned[:, :2].max(0)) + pad
    rng = np.random.default_rng(spec.seed)
    targets = gap_targets(wp, spec.targets_per_gap, spec.target_radius_m, spec.target_height_m, rng=rng)
    scen = SideScanScenario(
        seabed=SeabedSpec(extent_n=(float(lo[0]), float(hi[0])), extent_e=(float(lo[1]), float(hi[1])), base_depth_m=spec.seabed_depth_m,
                          relief_std_m=spec.relief_std_m, reflectivity_resolution_m=0.5),
        survey=dataclasses.replace(SurveySpec(), origin_lla=tuple(sc.origin_lla), t0_ns=int(sc.start_time_ns)),
        sonar=SonarSpec(n_samples=int(spec.n_samples), max_range_m=float(spec.max_range_m)),
        mounting=SonarMounting(np.asarray(spec.lever_arm_frd, np.float64), np.radians(np.asarray(spec.mounting_rpy_deg, np.float64))),
        targets=targets,
        seed=int(spec.seed),
    )
    return simulate_sidescan(scen, trajectory=(stamps[i], result.p_ned[i], result.R_ned_frd[i], result.segment[i]))
