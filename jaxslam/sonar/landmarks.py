"""Landmarks in georeferenced side-scan local maps (thesis 7, "Feature Extraction (Landmark
Detection)", and 9.2.8, "Alternative way to finding Gamma").

A local map (`LocalMap`) is an intensity image on a regular grid whose pose in NED is known with a
covariance.  Two kinds of landmark are extracted with OpenCV:

* **objects** (`detect_objects`): a highlight (bright blob, the echo of something standing proud of
  the seabed) followed, further from the track, by an acoustic shadow (dark region where the object
  blocks the beam).  Requiring the pair rejects bright speckle and flat bright patches.
* **keypoints** (`detect_keypoints`): scale-space interest points with descriptors, AKAZE (when the
  installed OpenCV provides it), SIFT or ORB, for map-to-map matching (`jaxslam.sonar.association`).

Grid convention (every function here follows it)
------------------------------------------------

Pixel ``(row, col)`` has its centre at grid coordinates ``q = res * [row, col]`` (m) in the map
frame ``M``, whose ``x`` axis runs along increasing rows and ``y`` axis along increasing columns
(with ``z`` down the frame is right handed, like NED).  The map pose ``[n0, e0, psi]`` places ``M``
in NED: pixel ``(0, 0)`` is at north ``n0``, east ``e0``, and ``psi`` is the rotation about down
from north to the ``x`` axis::

    p_ned(row, col) = [n0, e0] + R(psi) @ (res * [row, col]),   R(psi) = [[c, -s], [s, c]].

So a north-up raster has ``psi = 0`` with rows increasing *northwards* (show it with
``imshow(origin="lower")``), and a waterfall-like map with one row per ping (rows forward along
track) and columns from port to starboard has ``psi`` = the vessel's course.

Landmark covariance (thesis 9.2.8: ``Sigma_l = J Sigma_pose J^T + Gamma``)
-------------------------------------------------------------------------

The map pose covariance ``Sigma_pose`` (3x3, additive on ``[n0, e0, psi]``: ``n0_true = n0 + dn``,
``psi_true = psi + dpsi``) is propagated through the Jacobian of ``p_ned`` w.r.t. the pose,

    J = [I_2, S (p_ned - [n0, e0])],   S = [[0, -1], [1, 0]]  (d R(psi) / d psi = S R(psi)),

and the measurement term ``Gamma`` adds the detector's pixel localisation error (``sigma_px``,
pixels, rotated into NED and scaled by ``res``) and a range-proportional across-track term
(``range_fraction * ground range``, m, along the across-track direction: sound-speed and altitude
errors grow with range).  All landmarks of one map share the pose error, so their *joint*
covariance has off-diagonal blocks ``J_a Sigma_pose J_b^T`` (`Landmarks.joint_covariance`), which
joint-compatibility association (JCBB) exploits.
"""

from __future__ import annotations

import dataclasses
from typing import Literal, Optional

import cv2
import numpy as np

__all__ = [
    "LocalMap",
    "Landmarks",
    "DetectionNoise",
    "ObjectDetector",
    "detect_objects",
    "detect_keypoints",
    "keypoint_methods",
    "landmark_covariances",
    "normalise_intensity",
    "to_uint8",
    "pose_cov_from_right_tangent",
    "rot2",
]

_S = np.array([[0.0, -1.0], [1.0, 0.0]])


def rot2(psi: float) -> np.ndarray:
    """(2, 2) rotation about down by ``psi`` (rad): NED north/east components of map axes."""
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s], [s, c]])


def pose_cov_from_right_tangent(pose: np.ndarray, cov_right: np.ndarray) -> np.ndarray:
    """(3, 3) additive ``[n0, e0, psi]`` covariance from a covariance in the SE(2) *right* tangent
    (GTSAM Pose2 / `jaxslam.smoother` marginals, ``T (+) d = T Exp(d)``, ``d = [x, y, theta]``):
    to first order ``t_true = t + R(psi) d_xy``, ``psi_true = psi + d_theta``, so
    ``Sigma = A Sigma_right A^T`` with ``A = blockdiag(R(psi), 1)``."""
    A = np.eye(3)
    A[:2, :2] = rot2(float(pose[2]))
    return A @ np.asarray(cov_right, np.float64) @ A.T


# ----------------------------------------------------------------------------- containers


@dataclasses.dataclass(frozen=True)
class LocalMap:
    """A georeferenced local map (one image of a survey leg, thesis ch. 7).

    image: (H, W) float32 intensity (linear, arbitrary units), NaN where there is no coverage.
    resolution_m: grid spacing (m per pixel), the same along rows and columns.
    pose: (3,) ``[n0 (m), e0 (m), psi (rad)]``: NED north/east of pixel (0, 0)'s centre and the
        rotation about down of the map frame (module docstring for the full convention).
    pose_cov: (3, 3) covariance of ``pose`` (m^2, m rad, rad^2), additive on ``[n0, e0, psi]``
        (`pose_cov_from_right_tangent` converts an SE(2) right-tangent covariance).
    across_track: (2,) unit vector in pixel ``(row, col)`` axes perpendicular to the vehicle track.
        With ``track_px`` it points to starboard and shadows point away from the track line on
        both sides; without ``track_px`` the whole map lies on one side of the track and it points
        away from the track (the direction shadows are cast).  Default ``(0, 1)``: columns
        increasing away from the track (starboard channel of a waterfall-like map).
    track_px: optional (2,) a point ``(row, col)`` (fractional pixels, may lie outside the image)
        on the nadir track line, which runs perpendicular to ``across_track``.
    map_id: integer id of the map (for factors and messages).
    stamp_ns: representative time of the map (e.g. its middle ping), int64 ns; 0 when unknown.
    """

    image: np.ndarray
    resolution_m: float
    pose: np.ndarray
    pose_cov: np.ndarray
    across_track: np.ndarray = dataclasses.field(default_factory=lambda: np.array([0.0, 1.0]))
    track_px: Optional[np.ndarray] = None
    map_id: int = 0
    stamp_ns: int = 0

    def __post_init__(self):
        img = np.asarray(self.image)
        if img.ndim != 2:
            raise ValueError(f"local map {self.map_id}: image must be (H, W), got {img.shape}")
        object.__setattr__(self, "image", img.astype(np.float32, copy=False))
        object.__setattr__(self, "pose", np.asarray(self.pose, np.float64).reshape(3))
        cov = np.asarray(self.pose_cov, np.float64)
        if cov.shape != (3, 3):
            raise ValueError(f"local map {self.map_id}: pose_cov must be (3, 3), got {cov.shape}")
        object.__setattr__(self, "pose_cov", cov)
        a = np.asarray(self.across_track, np.float64).reshape(2)
        na = np.linalg.norm(a)
        if not na > 0:
            raise ValueError(f"local map {self.map_id}: across_track must be a non-zero vector")
        object.__setattr__(self, "across_track", a / na)
        if self.track_px is not None:
            object.__setattr__(self, "track_px", np.asarray(self.track_px, np.float64).reshape(2))
        if not float(self.resolution_m) > 0:
            raise ValueError(f"local map {self.map_id}: resolution_m must be positive, got {self.resolution_m}")

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.image.shape)  # type: ignore[return-value]

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool coverage mask (finite intensity)."""
        return np.isfinite(self.image)

    @property
    def R(self) -> np.ndarray:
        """(2, 2) ``R(psi)``: map axes in NED."""
        return rot2(float(self.pose[2]))

    def grid_coords(self, px: np.ndarray) -> np.ndarray:
        """(N, 2) map-frame coordinates ``res * [row, col]`` (m) of pixel positions (N, 2)."""
        return float(self.resolution_m) * np.asarray(px, np.float64).reshape(-1, 2)

    def pixel_to_ned(self, px: np.ndarray, pose: Optional[np.ndarray] = None) -> np.ndarray:
        """(N, 2) NED north/east (m) of pixel positions ``(row, col)`` (N, 2); ``pose`` overrides
        the map pose (for perturbation studies)."""
        pose = self.pose if pose is None else np.asarray(pose, np.float64)
        q = self.grid_coords(px)
        return pose[:2][None, :] + q @ rot2(float(pose[2])).T

    def ned_to_pixel(self, p_ned: np.ndarray) -> np.ndarray:
        """(N, 2) fractional ``(row, col)`` of NED north/east points (N, 2)."""
        d = np.asarray(p_ned, np.float64).reshape(-1, 2) - self.pose[None, :2]
        return (d @ self.R) / float(self.resolution_m)

    def pose_jacobian(self, px: np.ndarray) -> np.ndarray:
        """(N, 2, 3) Jacobian of `pixel_to_ned` w.r.t. ``[n0, e0, psi]``: ``[I, S R q]``."""
        q = self.grid_coords(px)
        col = (q @ self.R.T) @ _S.T  # S R q per row
        J = np.zeros((q.shape[0], 2, 3))
        J[:, 0, 0] = J[:, 1, 1] = 1.0
        J[:, :, 2] = col
        return J

    def shadow_direction(self, px: np.ndarray) -> np.ndarray:
        """(N, 2) unit ``(row, col)`` direction away from the track at pixel positions (N, 2)."""
        px = np.asarray(px, np.float64).reshape(-1, 2)
        a = self.across_track
        if self.track_px is None:
            return np.broadcast_to(a, px.shape).copy()
        side = np.sign((px - self.track_px[None, :]) @ a)
        side = np.where(side == 0, 1.0, side)
        return side[:, None] * a[None, :]

    def ground_range(self, px: np.ndarray) -> np.ndarray:
        """(N,) horizontal distance (m) from the track line (NaN without ``track_px``)."""
        px = np.asarray(px, np.float64).reshape(-1, 2)
        if self.track_px is None:
            return np.full(px.shape[0], np.nan)
        return np.abs((px - self.track_px[None, :]) @ self.across_track) * float(self.resolution_m)


@dataclasses.dataclass(frozen=True)
class DetectionNoise:
    """Measurement term ``Gamma`` of a landmark position (thesis 9.2.8).

    sigma_px: localisation standard deviation of a detection (pixels), isotropic.
    scale_fraction: for keypoints, an extra ``scale_fraction * keypoint diameter`` (pixels).
    range_fraction: across-track standard deviation per metre of ground range (m/m); used only
        when the map has ``track_px``.
    layover_m2: across-track standard deviation ``layover_m2 / ground range`` (m; ground range
        floored at 1 m) for the layover of an object of unknown height: a point ``zeta`` above a
        flat seabed seen from altitude ``h`` maps ``h zeta / g`` nearer the track, so
        ``layover_m2 = h * sigma_zeta`` (m^2). For association across passes (the layover has
        opposite signs on opposite passes); a factor that models the layover should not add it."""

    sigma_px: float = 0.5
    scale_fraction: float = 0.05
    range_fraction: float = 0.0
    layover_m2: float = 0.0


@dataclasses.dataclass(frozen=True)
class Landmarks:
    """Landmarks of one local map.

    kind: ``"object"`` or ``"keypoint"``.
    pixel: (N, 2) fractional ``(row, col)`` of each landmark.
    p_ned: (N, 2) NED north/east (m).
    cov: (N, 2, 2) marginal covariance of ``p_ned`` (m^2): pose term + measurement term.
    J_pose: (N, 2, 3) Jacobian of ``p_ned`` w.r.t. the map pose ``[n0, e0, psi]``.
    meas_cov: (N, 2, 2) the measurement term ``Gamma`` alone (m^2), independent between landmarks.
    pose_cov: (3, 3) the map pose covariance used.
    score: (N,) detector response (objects: shadow fraction in [0, 1]; keypoints: OpenCV response).
    size_px: (N,) size (objects: equivalent diameter of the highlight; keypoints: diameter).
    descriptors: (N, D) descriptors (uint8 for binary ones, float32 for SIFT) or None.
    binary: True when ``descriptors`` are binary strings (Hamming distance), else L2.
    shadow_length_px: (N,) objects only: length of the shadow along the across-track ray (pixels).
    map_id: id of the local map they come from.
    """

    kind: str
    pixel: np.ndarray
    p_ned: np.ndarray
    cov: np.ndarray
    J_pose: np.ndarray
    meas_cov: np.ndarray
    pose_cov: np.ndarray
    score: np.ndarray
    size_px: np.ndarray
    descriptors: Optional[np.ndarray] = None
    binary: bool = False
    shadow_length_px: Optional[np.ndarray] = None
    map_id: int = 0

    def __len__(self) -> int:
        return int(self.pixel.shape[0])

    def joint_covariance(self) -> np.ndarray:
        """(2N, 2N) joint covariance of the stacked positions: ``J Sigma_pose J^T +
        blockdiag(Gamma)`` (landmarks of one map are correlated through the map pose)."""
        n = len(self)
        J = self.J_pose.reshape(2 * n, 3)
        C = J @ self.pose_cov @ J.T
        for k in range(n):
            C[2 * k : 2 * k + 2, 2 * k : 2 * k + 2] += self.meas_cov[k]
        return C

    def subset(self, idx: np.ndarray) -> "Landmarks":
        """The landmarks at indices / mask ``idx``."""
        idx = np.asarray(idx)
        take = lambda a: None if a is None else a[idx]  # noqa: E731
        return dataclasses.replace(
            self,
            pixel=self.pixel[idx],
            p_ned=self.p_ned[idx],
            cov=self.cov[idx],
            J_pose=self.J_pose[idx],
            meas_cov=self.meas_cov[idx],
            score=self.score[idx],
            size_px=self.size_px[idx],
            descriptors=take(self.descriptors),
            shadow_length_px=take(self.shadow_length_px),
        )


def landmark_covariances(
    local_map: LocalMap, px: np.ndarray, sigma_px: np.ndarray, range_fraction: float = 0.0, layover_m2: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(p_ned (N, 2), cov (N, 2, 2), J_pose (N, 2, 3), Gamma (N, 2, 2))`` of pixel positions
    ``px`` (N, 2) with per-landmark pixel sigmas ``sigma_px`` (N,) (module docstring)."""
    px = np.asarray(px, np.float64).reshape(-1, 2)
    n = px.shape[0]
    p = local_map.pixel_to_ned(px)
    J = local_map.pose_jacobian(px)
    res = float(local_map.resolution_m)
    sig = np.broadcast_to(np.asarray(sigma_px, np.float64), (n,))
    # isotropic in pixels -> isotropic in NED (R R^T = I)
    G = (res * sig)[:, None, None] ** 2 * np.eye(2)[None]
    if (range_fraction > 0.0 or layover_m2 > 0.0) and local_map.track_px is not None:
        a_ned = local_map.R @ local_map.across_track  # across-track direction in NED
        g = local_map.ground_range(px)
        var = (range_fraction * g) ** 2 + (layover_m2 / np.maximum(g, 1.0)) ** 2
        G = G + var[:, None, None] * np.outer(a_ned, a_ned)[None]
    C = np.einsum("nij,jk,nlk->nil", J, local_map.pose_cov, J) + G
    return p, C, J, G


# ----------------------------------------------------------------------------- image helpers


def _smooth_masked(img: np.ndarray, valid: np.ndarray, sigma: float) -> np.ndarray:
    """Normalised convolution: Gaussian mean of the valid pixels (NaN where none is near)."""
    v = valid.astype(np.float32)
    x = np.where(valid, img, 0.0).astype(np.float32)
    k = int(2 * np.ceil(3 * sigma) + 1)
    num = cv2.GaussianBlur(x, (k, k), sigma, borderType=cv2.BORDER_CONSTANT)
    den = cv2.GaussianBlur(v, (k, k), sigma, borderType=cv2.BORDER_CONSTANT)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = num / den
    return np.where(den > 1e-3, out, np.nan).astype(np.float32)


def normalise_intensity(local_map: LocalMap, background_sigma_px: float = 25.0, speckle_sigma_px: float = 1.2):
    """``(ratio (H, W) float32, valid (H, W) bool)``: the speckle-smoothed intensity divided by
    its slowly varying background (normalised convolutions, so uncovered pixels neither count
    nor leave edges), 1 on plain seabed, > 1 on highlights, < 1 in shadows; 1 where uncovered."""
    valid = local_map.valid
    if not valid.any():
        raise ValueError(f"local map {local_map.map_id}: no covered pixel")
    img = np.where(valid, local_map.image, 0.0).astype(np.float32)
    bg = _smooth_masked(img, valid, background_sigma_px)
    sm = _smooth_masked(img, valid, speckle_sigma_px) if speckle_sigma_px > 0 else img
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = sm / bg
    ratio = np.where(valid & np.isfinite(ratio), ratio, 1.0).astype(np.float32)
    return ratio, valid


# ----------------------------------------------------------------------------- objects


@dataclasses.dataclass(frozen=True)
class ObjectDetector:
    """Parameters of the highlight/shadow object detector (`detect_objects`).

    background_sigma_px, speckle_sigma_px: scales of the background estimate and of the speckle
        smoothing (pixels), see `normalise_intensity`.
    highlight_ratio / shadow_ratio: intensity relative to the background above which a pixel is
        highlight, below which it is shadow.
    min_area_px / max_area_px: accepted highlight blob areas (pixels).
    shadow_gap_px: how far beyond the highlight's far edge the shadow may start (pixels).
    shadow_window_px: length of the window, along the shadow direction, tested for shadow.
    min_shadow_fraction: fraction of shadow pixels that window must hold.
    max_shadow_px: longest shadow measured (pixels).
    """

    background_sigma_px: float = 25.0
    speckle_sigma_px: float = 1.2
    highlight_ratio: float = 1.8
    shadow_ratio: float = 0.5
    min_area_px: int = 6
    max_area_px: int = 2000
    shadow_gap_px: float = 2.0
    shadow_window_px: float = 6.0
    min_shadow_fraction: float = 0.6
    max_shadow_px: float = 80.0


def _sample_mask(mask: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-pixel values of a bool mask at (K, 2) ``(row, col)`` points and whether inside."""
    H, W = mask.shape
    r = np.rint(pts[:, 0]).astype(np.int64)
    c = np.rint(pts[:, 1]).astype(np.int64)
    inside = (r >= 0) & (r < H) & (c >= 0) & (c < W)
    out = np.zeros(pts.shape[0], bool)
    out[inside] = mask[r[inside], c[inside]]
    return out, inside


def detect_objects(
    local_map: LocalMap,
    detector: ObjectDetector = ObjectDetector(),
    noise: DetectionNoise = DetectionNoise(),
) -> Landmarks:
    """Objects as highlight/shadow pairs (thesis ch. 7 landmark detection).

    1. ``ratio`` = speckle-smoothed intensity / background (`normalise_intensity`).
    2. Highlight blobs: connected components (8-neighbour, ``cv2.connectedComponentsWithStats``)
       of ``ratio > highlight_ratio`` with ``min_area_px <= area <= max_area_px``.
    3. Shadow test: a window ``shadow_window_px`` long and as wide as the blob, starting at most
       ``shadow_gap_px`` beyond the blob's far edge along the shadow direction
       (`LocalMap.shadow_direction`), must be at least ``min_shadow_fraction`` covered by
       ``ratio < shadow_ratio`` (uncovered samples do not count).  A bright patch without a
       shadow (flat reflective seabed, speckle) is rejected.
    4. Position: the centroid of the blob weighted by ``ratio - 1``; pixel sigma
       ``noise.sigma_px``; NED position and covariance by `landmark_covariances`.
    """
    ratio, valid = normalise_intensity(local_map, detector.background_sigma_px, detector.speckle_sigma_px)
    hi = ((ratio > detector.highlight_ratio) & valid).astype(np.uint8)
    shadow = (ratio < detector.shadow_ratio) & valid
    n_lab, labels, stats, _ = cv2.connectedComponentsWithStats(hi, connectivity=8)
    pix, score, size, slen = [], [], [], []
    for k in range(1, n_lab):
        area = int(stats[k, cv2.CC_STAT_AREA])
        if area < detector.min_area_px or area > detector.max_area_px:
            continue
        x0, y0 = stats[k, cv2.CC_STAT_LEFT], stats[k, cv2.CC_STAT_TOP]
        w, h = stats[k, cv2.CC_STAT_WIDTH], stats[k, cv2.CC_STAT_HEIGHT]
        sub = labels[y0 : y0 + h, x0 : x0 + w] == k
        rr, cc = np.nonzero(sub)
        rr = rr + y0
        cc = cc + x0
        wts = np.maximum(ratio[rr, cc] - 1.0, 1e-6).astype(np.float64)
        cen = np.array([np.sum(wts * rr), np.sum(wts * cc)]) / np.sum(wts)
        d = local_map.shadow_direction(cen[None])[0]
        perp = np.array([-d[1], d[0]])
        rel = np.stack([rr - cen[0], cc - cen[1]], axis=1)
        far = float(np.max(rel @ d))
        half_w = max(1.0, 0.5 * float(np.ptp(rel @ perp)))
        # window of shadow samples, 0.5 px grid
        t = far + 0.5 + np.arange(0.0, detector.shadow_gap_px + detector.shadow_window_px, 0.5)
        s = np.arange(-half_w, half_w + 1e-9, 0.5)
        T, Sg = np.meshgrid(t, s, indexing="ij")
        pts = cen[None, :] + T.reshape(-1, 1) * d[None, :] + Sg.reshape(-1, 1) * perp[None, :]
        vals, inside = _sample_mask(shadow, pts)
        cov_ok, _ = _sample_mask(valid, pts)
        vals = vals.reshape(T.shape)
        ok = (inside & cov_ok).reshape(T.shape)
        # the shadow may begin anywhere within the gap: best window start
        n_gap = int(round(detector.shadow_gap_px / 0.5)) + 1
        n_win = max(1, int(round(detector.shadow_window_px / 0.5)))
        best = 0.0
        for g in range(n_gap):
            v = vals[g : g + n_win]
            o = ok[g : g + n_win]
            if o.sum() >= 0.5 * o.size:
                best = max(best, float(v[o].mean()))
        if best < detector.min_shadow_fraction:
            continue
        # shadow length along the central ray
        ray_t = far + 0.5 + np.arange(0.0, detector.max_shadow_px, 0.5)
        ray, _ = _sample_mask(shadow, cen[None, :] + ray_t[:, None] * d[None, :])
        first = int(np.argmax(ray)) if ray.any() else 0
        run = ray[first:]
        length = 0.5 * (int(np.argmin(run)) if not run.all() else run.size)
        pix.append(cen)
        score.append(best)
        size.append(2.0 * np.sqrt(area / np.pi))
        slen.append(length)
    pix = np.asarray(pix, np.float64).reshape(-1, 2)
    sig = np.full(pix.shape[0], noise.sigma_px)
    p, C, J, G = landmark_covariances(local_map, pix, sig, noise.range_fraction, noise.layover_m2)
    return Landmarks(
        kind="object",
        pixel=pix,
        p_ned=p,
        cov=C,
        J_pose=J,
        meas_cov=G,
        pose_cov=local_map.pose_cov,
        score=np.asarray(score, np.float64),
        size_px=np.asarray(size, np.float64),
        shadow_length_px=np.asarray(slen, np.float64),
        map_id=local_map.map_id,
    )


# ----------------------------------------------------------------------------- keypoints

KeypointMethod = Literal["auto", "akaze", "sift", "orb"]


def keypoint_methods() -> list[str]:
    """Keypoint detectors the installed OpenCV provides, in the order ``"auto"`` tries them.

    AKAZE is in OpenCV 4's main modules; OpenCV 5 moved it to the contrib modules, which
    ``opencv-python-headless`` 5.x does not ship, so there ``"auto"`` uses SIFT."""
    out = []
    if hasattr(cv2, "AKAZE_create"):
        out.append("akaze")
    if hasattr(cv2, "SIFT_create"):
        out.append("sift")
    out.append("orb")
    return out


def _make_detector(method: str, max_features: int):
    if method == "auto":
        method = keypoint_methods()[0]
    if method == "akaze":
        if not hasattr(cv2, "AKAZE_create"):
            raise ValueError(
                f"AKAZE is not in this OpenCV ({cv2.__version__}); choose one of {keypoint_methods()}"
            )
        return method, cv2.AKAZE_create(threshold=1e-4), True
    if method == "sift":
        return method, cv2.SIFT_create(nfeatures=max_features), False
    if method == "orb":
        return method, cv2.ORB_create(nfeatures=max_features, edgeThreshold=15, patchSize=15), True
    raise ValueError(f"unknown keypoint method {method!r}; choose one of {['auto'] + keypoint_methods()}")


def to_uint8(ratio: np.ndarray, valid: np.ndarray, clip: float = 3.0) -> np.ndarray:
    """(H, W) uint8 image of a background-normalised intensity: ``ratio`` in ``[0, clip]`` mapped
    linearly to ``[0, 255]`` (uncovered pixels at the seabed level 1)."""
    x = np.where(valid, ratio, 1.0)
    return np.clip(np.rint(x * (255.0 / clip)), 0, 255).astype(np.uint8)


def detect_keypoints(
    local_map: LocalMap,
    method: KeypointMethod = "auto",
    max_features: int = 500,
    noise: DetectionNoise = DetectionNoise(sigma_px=0.7, scale_fraction=0.05),
    background_sigma_px: float = 25.0,
    speckle_sigma_px: float = 2.0,
    border_px: int = 8,
) -> Landmarks:
    """Keypoints with descriptors (AKAZE, SIFT or ORB through OpenCV) of a local map.

    The image is background-normalised and speckle-smoothed (`normalise_intensity`), mapped to
    uint8 (`to_uint8`), and keypoints are detected inside the coverage eroded by ``border_px``
    (no features on the coverage edge, which moves from map to map).  At most ``max_features``
    strongest keypoints are kept.  Pixel sigma: ``sqrt(sigma_px^2 + (scale_fraction * size)^2)``.
    ``descriptors`` are uint8 (AKAZE, ORB: Hamming) or float32 (SIFT: L2)."""
    name, det, binary = _make_detector(method, max_features)
    ratio, valid = normalise_intensity(local_map, background_sigma_px, speckle_sigma_px)
    img = to_uint8(ratio, valid)
    mask = valid.astype(np.uint8) * 255
    if border_px > 0:
        k = 2 * border_px + 1
        mask = cv2.erode(mask, np.ones((k, k), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    kps, desc = det.detectAndCompute(img, mask)
    if kps and len(kps) > max_features:
        order = np.argsort([-kp.response for kp in kps], kind="stable")[:max_features]
        kps = [kps[i] for i in order]
        desc = desc[order]
    n = len(kps)
    pix = np.array([[kp.pt[1], kp.pt[0]] for kp in kps], np.float64).reshape(n, 2)
    size = np.array([kp.size for kp in kps], np.float64)
    resp = np.array([kp.response for kp in kps], np.float64)
    sig = np.sqrt(noise.sigma_px**2 + (noise.scale_fraction * size) ** 2)
    p, C, J, G = landmark_covariances(local_map, pix, sig, noise.range_fraction, noise.layover_m2)
    if desc is None:
        desc = np.zeros((0, 32 if binary else 128), np.uint8 if binary else np.float32)
    return Landmarks(
        kind="keypoint",
        pixel=pix,
        p_ned=p,
        cov=C,
        J_pose=J,
        meas_cov=G,
        pose_cov=local_map.pose_cov,
        score=resp,
        size_px=size,
        descriptors=desc,
        binary=binary,
        map_id=local_map.map_id,
    )
