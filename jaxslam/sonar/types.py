"""Side-scan sonar data as the sonar front end sees it (thesis ch. 7-8).

Containers only (numpy, frozen dataclasses, like :mod:`jaxslam.measurements`); readers
(:mod:`jaxslam.sonar.io_xtf`, :mod:`jaxslam.sonar.io_mcap`) and the simulator
(:mod:`jaxslam.sonar.sim`) produce them, :mod:`jaxslam.sonar.swath`, :mod:`jaxslam.sonar.geometry`,
:mod:`jaxslam.sonar.maps` consume them. Frames are the internal ones: body FRD, navigation NED.

Side-scan geometry conventions (every sonar module follows these):

* **Sonar frame** ``S``: origin at the transducers' acoustic centre, ``x`` forward along track,
  ``y`` to starboard, ``z`` down (FRD-like). ``SonarMounting`` gives its pose in body FRD:
  ``p_body = R_frd_sonar @ p_sonar + lever_arm_frd``.
* **Beam plane**: both channels look in the sonar frame's ``y-z`` plane (a thin fan across track).
  A return at slant range ``r`` on the starboard channel lies at ``r * [0, cos a, sin a]`` in ``S``,
  on the port channel at ``r * [0, -cos a, sin a]``, where ``a`` (depression below the ``y`` axis)
  is fixed by where that circle meets the seabed.
* **Samples**: sample ``j`` of a channel with ``S`` samples and maximum slant range ``R`` is centred
  at slant range ``(j + 0.5) * R / S``; sample 0 is nearest to the transducer.
* **Ground range**: horizontal distance from the nadir track to the return, positive on both
  channels (the side says which way).
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

__all__ = ["SideScanPings", "SonarMounting", "PingPoses", "GroundRangeSwaths", "sample_slant_ranges"]


@dataclasses.dataclass(frozen=True)
class SideScanPings:
    """Raw side-scan pings of one two-channel sonar.

    stamp_ns: (P,) int64 ping time on the navigation (IMU) clock, strictly increasing.
    port, starboard: (P, S) float32 raw echo intensity (linear, arbitrary units), sample 0 nearest.
    slant_range_m: (P,) maximum slant range of each ping (m).
    sound_velocity_mps: (P,) sound speed used for the ranges (m/s).
    altitude_m: (P,) transducer altitude above the seabed from the file (m), NaN when unknown.
    nav_lla: (P, 3) the file's own per-ping navigation: latitude (deg), longitude (deg), height
        (m, WGS84 or -depth when only depth is known), NaN rows where it was invalid.
    nav_rpy_rad: (P, 3) the file's own roll, pitch, heading (rad; ZYX, NED/FRD), NaN when unknown.
    frequency_hz: sonar frequency (Hz), NaN when unknown.
    source: where the pings came from (file name, and topic for MCAP), for messages.
    counts: how many pings were read, used and rejected, by reason (e.g. ``{"read": 461,
        "rejected_zero_navigation": 1}``); nothing is dropped without being counted here.
    """

    stamp_ns: np.ndarray
    port: np.ndarray
    starboard: np.ndarray
    slant_range_m: np.ndarray
    sound_velocity_mps: np.ndarray
    altitude_m: np.ndarray
    nav_lla: np.ndarray
    nav_rpy_rad: np.ndarray
    frequency_hz: float = float("nan")
    source: str = ""
    counts: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        p = self.stamp_ns.shape[0]
        s = self.port.shape[1] if self.port.ndim == 2 else -1
        shapes = {
            "port": (self.port.shape, (p, s)),
            "starboard": (self.starboard.shape, (p, s)),
            "slant_range_m": (self.slant_range_m.shape, (p,)),
            "sound_velocity_mps": (self.sound_velocity_mps.shape, (p,)),
            "altitude_m": (self.altitude_m.shape, (p,)),
            "nav_lla": (self.nav_lla.shape, (p, 3)),
            "nav_rpy_rad": (self.nav_rpy_rad.shape, (p, 3)),
        }
        bad = {k: got for k, (got, want) in shapes.items() if got != want}
        if bad:
            raise ValueError(f"{self.source or 'side-scan pings'}: array shapes disagree with {p} pings x {s} samples: {bad}")

    @property
    def n_pings(self) -> int:
        return int(self.stamp_ns.shape[0])

    @property
    def n_samples(self) -> int:
        return int(self.port.shape[1])


@dataclasses.dataclass(frozen=True)
class SonarMounting:
    """Pose of the sonar frame in body FRD (calibration parameters of the sonar).

    lever_arm_frd: (3,) m, acoustic centre in body FRD.
    rpy_rad: (3,) rad, ZYX Euler angles of ``R_frd_sonar`` (roll, pitch, yaw of the sonar frame
        relative to the body); zeros when the transducers are aligned with the hull.
    """

    lever_arm_frd: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    rpy_rad: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))

    @classmethod
    def from_degrees(cls, lever_arm_frd, rpy_deg) -> "SonarMounting":
        """From a config's ``lever_arm_frd`` (3,) m and ``mounting_rpy_deg`` (3,) deg."""
        return cls(np.asarray(lever_arm_frd, np.float64), np.radians(np.asarray(rpy_deg, np.float64)))


@dataclasses.dataclass(frozen=True)
class PingPoses:
    """Vehicle pose at each ping time (from ``jaxslam reprocess`` estimates or the file's nav).

    stamp_ns: (P,) int64.
    origin_lla: (3,) deg, deg, m: the NED origin.
    p_ned: (P, 3) m body origin in NED.
    R_ned_frd: (P, 3, 3) body attitude.
    cov: optional (P, 6, 6) covariance of [dp_ned (m), dtheta (rad, left NED)], the navigation
        error state's position and attitude blocks, for landmark covariances.
    """

    stamp_ns: np.ndarray
    origin_lla: np.ndarray
    p_ned: np.ndarray
    R_ned_frd: np.ndarray
    cov: Optional[np.ndarray] = None


def sample_slant_ranges(slant_range_m: float, n_samples: int) -> np.ndarray:
    """(S,) slant range (m) of each sample's centre: ``(j + 0.5) * R / S``."""
    return (np.arange(n_samples, dtype=np.float64) + 0.5) * (float(slant_range_m) / int(n_samples))


@dataclasses.dataclass(frozen=True)
class GroundRangeSwaths:
    """Slant-range-corrected swaths on a regular ground-range grid (:mod:`jaxslam.sonar.swath`).

    Cell ``c`` of a channel covers ground ranges ``[c, c + 1) * resolution_m`` from the nadir
    track (positive on both channels, ``ground_range_m`` gives the centres), P pings x G cells.

    stamp_ns: (P,) int64 ping stamps.
    port, starboard: (P, G) float32 intensity (mean of the slant samples the cell spans; after
        :func:`jaxslam.sonar.swath.normalise_intensity` normalised, ~1 on average seabed); 0 in
        cells that are not valid.
    port_valid, starboard_valid: (P, G) bool, the cell holds seabed returns (not in the water
        column / blind zone, inside the recorded range).
    port_slant_m, starboard_slant_m: (P, G) float64 slant range (m) of the cell centre, NaN where
        not valid; :func:`jaxslam.sonar.geometry.georeference_swath` places cells from it.
    resolution_m: ground-range cell size (m).
    altitude_m: (P,) altitude (m) the correction used: in the level-transducer ``"flat"`` mode
        (``counts["mode"]``) the tracked first-return range (vertical only for a level
        transducer), in the ``"flat_attitude"`` / ``"bathymetry"`` modes the vertical altitude.
    first_return_m: (P, 2) slant range of the first bottom return, [port, starboard] (m).
    normalisation: the normalisation steps applied (e.g. ``"tvg+angular+along_track"``), "" for
        none.
    source, counts: as :class:`SideScanPings`; counts of valid / blind / out-of-range cells.
    """

    stamp_ns: np.ndarray
    port: np.ndarray
    starboard: np.ndarray
    port_valid: np.ndarray
    starboard_valid: np.ndarray
    port_slant_m: np.ndarray
    starboard_slant_m: np.ndarray
    resolution_m: float
    altitude_m: np.ndarray
    first_return_m: np.ndarray
    normalisation: str = ""
    source: str = ""
    counts: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        p = self.stamp_ns.shape[0]
        g = self.port.shape[1] if self.port.ndim == 2 else -1
        want = {
            "port": (p, g), "starboard": (p, g), "port_valid": (p, g), "starboard_valid": (p, g),
            "port_slant_m": (p, g), "starboard_slant_m": (p, g), "altitude_m": (p,), "first_return_m": (p, 2),
        }  # fmt: skip
        bad = {k: getattr(self, k).shape for k, w in want.items() if getattr(self, k).shape != w}
        if bad:
            raise ValueError(f"{self.source or 'ground-range swaths'}: array shapes disagree with {p} pings x {g} cells: {bad}")

    @property
    def n_pings(self) -> int:
        return int(self.stamp_ns.shape[0])

    @property
    def n_cells(self) -> int:
        return int(self.port.shape[1])

    @property
    def ground_range_m(self) -> np.ndarray:
        """(G,) ground range (m) of the cell centres: ``(c + 0.5) * resolution_m``."""
        return (np.arange(self.n_cells, dtype=np.float64) + 0.5) * float(self.resolution_m)
