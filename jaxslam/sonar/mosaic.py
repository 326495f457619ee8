"""Georeferenced side-scan mosaic from local maps, and its files (thesis ch. 10, "Outputs").

Grid and CRS
------------
The mosaic is a north-up raster in the UTM zone of the survey origin (WGS84 / UTM, EPSG 326zz
north, 327zz south; :func:`utm_epsg`): pixel ``(row, col)`` has its centre at easting
``E0 + col res`` and northing ``N0 - row res`` (row 0 is the northern edge, as image files store
it), corners snapped to multiples of ``res``. Every mosaic pixel is pulled from the local maps
(``cv2.remap``, bilinear): its UTM centre -> latitude / longitude (pyproj) -> NED about the maps'
origin (:func:`jaxslam.geodesy.lla_to_ned`) -> the local map's fractional pixel
(:meth:`~jaxslam.sonar.landmarks.LocalMap.ned_to_pixel`). The UTM -> NED step is evaluated
exactly on a coarse lattice (every ``lattice_px`` pixels) and bilinearly in between in float64:
the map is smooth (UTM scale and grid convergence vary by < 1e-7 per metre), so the interpolation
error is far below a millimetre.

Blending
--------
Each covered local-map pixel contributes with weight ``w = w_min + (1 - w_min) sin(2 gamma)``,
``gamma`` the grazing angle at the seabed (:attr:`MapLayers.grazing_rad`): highest at 45 deg,
lower towards nadir (specular, poor across-track resolution) and towards far range (low
signal-to-noise, long shadows), never zero so every covered pixel counts. The mosaic is
``sum(w I) / sum(w)``; the confidence layer is ``sum(w)`` (``weight``) and the number of local maps
covering the pixel (``count``; overlapping windows share pings, so count 2 in a window overlap
does not mean two passes).

Files (:func:`write_mosaic_files`)
----------------------------------
No GeoTIFF writer (GDAL / rasterio / tifffile) is among the installed dependencies, so the mosaic
is written as a 16-bit greyscale PNG with an ESRI world file and a projection file (read by GDAL,
QGIS, ArcGIS):

* ``mosaic.png``: ``DN = 0`` no data; covered pixels ``DN = 1 + round(65534 min(I, I_max) /
  I_max)`` with ``I_max`` the 99.5th percentile of the covered intensities (in the summary).
* ``mosaic.pgw``: six lines ``res, 0, 0, -res, E0, N0`` (pixel size, rotations, centre of the
  upper-left pixel; metres in the CRS).
* ``mosaic.prj``: the CRS as ESRI WKT1 (pyproj).
* ``coverage.png`` (+ ``.pgw``, ``.prj``): 16-bit ``round(1000 sum(w))`` (clipped at 65535).

Landmarks (:func:`collect_landmarks`, :func:`landmarks_geojson`): objects detected in every local
map (:func:`jaxslam.sonar.landmarks.detect_objects`) are associated map by map with the landmarks
found so far by joint compatibility (:func:`jaxslam.sonar.association.jcbb`); an accepted
pairing fuses the two estimates (information-weighted mean of the positions, the landmark keeps
the smaller covariance: overlapping windows share pings, so their errors are not independent),
the rest start new landmarks.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import Optional, Sequence

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pyproj

from jaxslam.io.atomic import atomic_write_bytes, atomic_write_text
from jaxslam.sonar.maps import MapLayers

__all__ = [
    "Mosaic",
    "utm_epsg",
    "blend_weight",
    "build_mosaic",
    "MosaicLandmark",
    "associate_map_detections",
    "collect_landmarks",
    "landmarks_geojson",
    "write_mosaic_files",
    "world_file_text",
    "MOSAIC_FILES",
]

MOSAIC_FILES = ("mosaic.png", "mosaic.pgw", "mosaic.prj", "coverage.png", "coverage.pgw", "coverage.prj")
COVERAGE_SCALE = 1000.0


def utm_epsg(lat_deg: float, lon_deg: float) -> int:
    """EPSG code of the WGS84 / UTM zone holding ``(lat, lon)`` (326zz north, 327zz south; the
    regular 6-degree zones, without the Norway / Svalbard exceptions)."""
    zone = int(math.floor((float(lon_deg) + 180.0) / 6.0)) % 60 + 1
    return (32600 if lat_deg >= 0 else 32700) + zone


def blend_weight(grazing_rad: np.ndarray, w_min: float = 0.05) -> np.ndarray:
    """``w_min + (1 - w_min) sin(2 gamma)`` (module notes); 0 where ``gamma`` is NaN."""
    g = np.asarray(grazing_rad, np.float64)
    w = w_min + (1.0 - w_min) * np.clip(np.sin(2.0 * np.clip(g, 0.0, 0.5 * np.pi)), 0.0, 1.0)
    return np.where(np.isfinite(g), w, 0.0).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class Mosaic:
    """A north-up UTM raster (module notes).

    image: (H, W) float32 blended intensity, NaN where no local map covers the pixel.
    weight: (H, W) float32 summed blend weight (0 where uncovered).
    count: (H, W) uint16 number of local maps covering the pixel.
    east0_m, north0_m: UTM easting / northing (m) of pixel (0, 0)'s centre.
    resolution_m: pixel size (m).
    epsg: the UTM CRS (EPSG code).
    origin_lla: (3,) the NED origin of the local maps (deg, deg, m).
    """

    image: np.ndarray
    weight: np.ndarray
    count: np.ndarray
    east0_m: float
    north0_m: float
    resolution_m: float
    epsg: int
    origin_lla: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.image.shape)  # type: ignore[return-value]

    @property
    def crs(self) -> pyproj.CRS:
        return pyproj.CRS.from_epsg(self.epsg)

    @property
    def coverage_area_m2(self) -> float:
        """Area (m^2) of the covered pixels."""
        return float(np.count_nonzero(self.count)) * self.resolution_m**2

    def pixel_to_utm(self, rc: np.ndarray) -> np.ndarray:
        """(N, 2) easting, northing (m) of fractional ``(row, col)`` (N, 2)."""
        rc = np.asarray(rc, np.float64).reshape(-1, 2)
        return np.stack([self.east0_m + rc[:, 1] * self.resolution_m, self.north0_m - rc[:, 0] * self.resolution_m], 1)

    def utm_to_pixel(self, en: np.ndarray) -> np.ndarray:
        """(N, 2) fractional ``(row, col)`` of easting, northing (N, 2)."""
        en = np.asarray(en, np.float64).reshape(-1, 2)
        return np.stack([(self.north0_m - en[:, 1]) / self.resolution_m, (en[:, 0] - self.east0_m) / self.resolution_m], 1)

    def pixel_to_lla(self, rc: np.ndarray) -> np.ndarray:
        """(N, 2) latitude, longitude (deg) of fractional ``(row, col)``."""
        en = self.pixel_to_utm(rc)
        lon, lat = _transformer(self.epsg, inverse=True).transform(en[:, 0], en[:, 1])
        return np.stack([lat, lon], 1)

    def lla_to_pixel(self, latlon: np.ndarray) -> np.ndarray:
        """(N, 2) fractional ``(row, col)`` of latitude, longitude (deg) (N, 2)."""
        ll = np.asarray(latlon, np.float64).reshape(-1, 2)
        e, n = _transformer(self.epsg).transform(ll[:, 1], ll[:, 0])
        return self.utm_to_pixel(np.stack([e, n], 1))


def _transformer(epsg: int, inverse: bool = False) -> pyproj.Transformer:
    a, b = ("EPSG:4326", f"EPSG:{epsg}") if not inverse else (f"EPSG:{epsg}", "EPSG:4326")
    return pyproj.Transformer.from_crs(a, b, always_xy=True)


@jax.jit
def _ned_to_lla(ned, origin):
    from jaxslam.geodesy import ned_to_lla

    return jax.vmap(ned_to_lla, in_axes=(0, None))(ned, origin)


@jax.jit
def _lla_to_ned(lla, origin):
    from jaxslam.geodesy import lla_to_ned

    return jax.vmap(lla_to_ned, in_axes=(0, None))(lla, origin)


def ned_to_latlon(ne: np.ndarray, origin_lla: np.ndarray) -> np.ndarray:
    """(N, 2) latitude, longitude (deg) of NED north/east points (N, 2) at the origin's height."""
    ne = np.asarray(ne, np.float64).reshape(-1, 2)
    ned = np.concatenate([ne, np.zeros((ne.shape[0], 1))], 1)
    return np.asarray(_ned_to_lla(jnp.asarray(ned), jnp.asarray(origin_lla, jnp.float64)))[:, :2]


def _utm_to_ne(east: np.ndarray, north: np.ndarray, epsg: int, origin_lla: np.ndarray) -> np.ndarray:
    lon, lat = _transformer(epsg, inverse=True).transform(np.ravel(east), np.ravel(north))
    lla = np.stack([lat, lon, np.full(lat.shape, float(origin_lla[2]))], 1)
    ned = np.asarray(_lla_to_ned(jnp.asarray(lla), jnp.asarray(origin_lla, jnp.float64)))
    return ned[:, :2].reshape(np.shape(east) + (2,))


def _bilinear_lattice(F: np.ndarray, rows: np.ndarray, cols: np.ndarray, step: int) -> np.ndarray:
    """Bilinear interpolation (float64) of a lattice ``F`` (h, w, k) sampled every ``step``
    pixels at integer pixel ``rows`` (R,) x ``cols`` (C,) -> (R, C, k)."""
    fr = rows / step
    fc = cols / step
    i = np.clip(np.floor(fr).astype(np.int64), 0, F.shape[0] - 2)
    j = np.clip(np.floor(fc).astype(np.int64), 0, F.shape[1] - 2)
    tr = (fr - i)[:, None, None]
    tc = (fc - j)[None, :, None]
    f00, f01 = F[i][:, j], F[i][:, j + 1]
    f10, f11 = F[i + 1][:, j], F[i + 1][:, j + 1]
    return (f00 * (1 - tc) + f01 * tc) * (1 - tr) + (f10 * (1 - tc) + f11 * tc) * tr


def _map_bounds_ne(lm) -> np.ndarray:
    """(4, 2) NED corners of a local map's image."""
    H, W = lm.shape
    px = np.array([[-0.5, -0.5], [-0.5, W - 0.5], [H - 0.5, -0.5], [H - 0.5, W - 0.5]])
    return lm.pixel_to_ned(px)


def build_mosaic(
    layers: Sequence[MapLayers],
    origin_lla: np.ndarray,
    resolution_m: Optional[float] = None,
    *,
    epsg: Optional[int] = None,
    w_min: float = 0.05,
    lattice_px: int = 32,
) -> Mosaic:
    """Blend local maps (all in NED about ``origin_lla``) into a UTM mosaic (module notes).

    resolution_m: mosaic pixel size (default: the finest local-map resolution).
    epsg: output CRS (default :func:`utm_epsg` of the origin); must be a projected CRS in metres.
    """
    if not layers:
        raise ValueError("build_mosaic: no local maps (no covered swath cell)")
    origin = np.asarray(origin_lla, np.float64)
    res = float(resolution_m) if resolution_m is not None else min(float(l.map.resolution_m) for l in layers)
    epsg = int(epsg) if epsg is not None else utm_epsg(origin[0], origin[1])
    fwd = _transformer(epsg)
    corners = np.concatenate([_map_bounds_ne(l.map) for l in layers])
    ll = ned_to_latlon(corners, origin)
    e, n = fwd.transform(ll[:, 1], ll[:, 0])
    e0 = math.floor(np.min(e) / res) * res
    n0 = math.ceil(np.max(n) / res) * res
    W = int(math.ceil((np.max(e) - e0) / res)) + 1
    H = int(math.ceil((n0 - np.min(n)) / res)) + 1
    step = max(2, int(lattice_px))
    lr = np.arange(0, H + step, step)
    lc = np.arange(0, W + step, step)
    LE, LN = np.meshgrid(e0 + lc * res, n0 - lr * res)
    lattice = _utm_to_ne(LE, LN, epsg, origin)  # (len(lr), len(lc), 2)

    sumw = np.zeros((H, W), np.float64)
    sumwi = np.zeros((H, W), np.float64)
    count = np.zeros((H, W), np.uint16)
    for layer in layers:  # a handful of maps; each one is one vectorised remap
        lm = layer.map
        cn = _map_bounds_ne(lm)
        cl = ned_to_latlon(cn, origin)
        ce, cnn = fwd.transform(cl[:, 1], cl[:, 0])
        c0 = max(0, int(math.floor((np.min(ce) - e0) / res)) - 1)
        c1 = min(W, int(math.ceil((np.max(ce) - e0) / res)) + 2)
        r0 = max(0, int(math.floor((n0 - np.max(cnn)) / res)) - 1)
        r1 = min(H, int(math.ceil((n0 - np.min(cnn)) / res)) + 2)
        if r1 <= r0 or c1 <= c0:
            continue
        ne = _bilinear_lattice(lattice, np.arange(r0, r1), np.arange(c0, c1), step)
        px = lm.ned_to_pixel(ne.reshape(-1, 2)).reshape(r1 - r0, c1 - c0, 2)
        my = px[..., 0].astype(np.float32)
        mx = px[..., 1].astype(np.float32)
        valid = lm.valid
        img = np.where(valid, lm.image, 0.0).astype(np.float32)
        w = blend_weight(layer.grazing_rad, w_min)
        rm = lambda x: cv2.remap(x, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)  # noqa: E731
        m = rm(valid.astype(np.float32))
        wi = rm(w * img)
        ww = rm(w)
        # nearest-pixel coverage decides where the map counts (no half-covered fringe)
        cov_near = cv2.remap(valid.astype(np.uint8), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
        ok = cov_near & (m > 1e-3) & (ww > 0)
        with np.errstate(invalid="ignore", divide="ignore"):
            wbar = np.where(ok, ww / m, 0.0)  # mean weight of the valid neighbours
            ibar = np.where(ok, wi / np.where(ok, ww, 1.0), 0.0)  # weighted mean intensity
        sumw[r0:r1, c0:c1] += wbar
        sumwi[r0:r1, c0:c1] += wbar * ibar
        count[r0:r1, c0:c1] += ok.astype(np.uint16)
    with np.errstate(invalid="ignore", divide="ignore"):
        image = np.where(sumw > 0, sumwi / sumw, np.nan).astype(np.float32)
    return Mosaic(image, sumw.astype(np.float32), count, float(e0), float(n0), res, epsg, origin)


# ------------------------------------------------------------------------------ landmarks


@dataclasses.dataclass(frozen=True)
class MosaicLandmark:
    """A landmark of the survey: NED north/east ``p_ned`` (2,) m with covariance ``cov`` (2, 2)
    m^2, the maps that saw it (``map_ids``), detector ``score`` (best) and ``size_px`` (largest),
    and the side of the track (``"port"`` / ``"starboard"``) it was first seen on."""

    p_ned: np.ndarray
    cov: np.ndarray
    map_ids: tuple
    score: float
    size_px: float
    side: str


def _side(layer: MapLayers, px: np.ndarray) -> str:
    lm = layer.map
    if lm.track_px is None:
        return "unknown"
    s = float((np.asarray(px) - lm.track_px) @ lm.across_track)
    return "starboard" if s > 0 else "port"


def associate_map_detections(layers: Sequence[MapLayers], detector=None, noise=None, prob: float = 0.95):
    """Objects of every local map, associated map by map (module notes): each map's detections
    are matched to the landmarks so far by JCBB on their joint covariance (detections of one map
    are correlated through its pose), matched ones fused, the others start new landmarks.

    Returns ``(found, per_map, associations_accepted)``: ``found`` the landmarks as dicts (``p``,
    ``cov``, ``maps``, ``score``, ``size``, ``side``); ``per_map`` one ``(layer index,
    Landmarks, landmark index (N,))`` per map with detections."""
    from jaxslam.sonar import association, landmarks as lmk

    detector = detector or lmk.ObjectDetector()
    noise = noise or lmk.DetectionNoise()
    found: list[dict] = []
    per_map = []
    accepted = 0
    for li, layer in enumerate(layers):
        if not layer.map.valid.any():
            continue
        det = lmk.detect_objects(layer.map, detector, noise)
        if len(det) == 0:
            continue
        assign = np.full(len(det), -1, np.int64)
        if found:
            h = np.stack([f["p"] for f in found])
            hc = np.stack([f["cov"] for f in found])
            prob_ = association.AssociationProblem.from_blocks(det.p_ned, det.joint_covariance(), h, hc)
            assign = association.jcbb(prob_, prob=prob, max_nodes=20_000).assignment
        ids = np.empty(len(det), np.int64)
        for i in range(len(det)):
            j = int(assign[i])
            if j >= 0:
                f = found[j]
                Ia, Ib = np.linalg.inv(f["cov"]), np.linalg.inv(det.cov[i])
                f["p"] = np.linalg.solve(Ia + Ib, Ia @ f["p"] + Ib @ det.p_ned[i])
                f["cov"] = f["cov"] if np.trace(f["cov"]) <= np.trace(det.cov[i]) else det.cov[i].copy()
                f["maps"].append(layer.map.map_id)
                f["score"] = max(f["score"], float(det.score[i]))
                f["size"] = max(f["size"], float(det.size_px[i]))
                accepted += 1
                ids[i] = j
            else:
                found.append(
                    {"p": det.p_ned[i].copy(), "cov": det.cov[i].copy(), "maps": [layer.map.map_id], "score": float(det.score[i]),
                     "size": float(det.size_px[i]), "side": _side(layer, det.pixel[i])}
                )  # fmt: skip
                ids[i] = len(found) - 1
        per_map.append((li, det, ids))
    return found, per_map, accepted


def collect_landmarks(layers: Sequence[MapLayers], detector=None, noise=None, prob: float = 0.95) -> tuple[list[MosaicLandmark], int]:
    """Objects of every local map, associated map by map (:func:`associate_map_detections`).

    Returns ``(landmarks, associations_accepted)``."""
    found, _, accepted = associate_map_detections(layers, detector, noise, prob)
    out = [MosaicLandmark(f["p"], f["cov"], tuple(f["maps"]), f["score"], f["size"], f["side"]) for f in found]
    return out, accepted


def landmarks_geojson(landmarks: Sequence[MosaicLandmark], origin_lla: np.ndarray, resolution_m: float) -> dict:
    """GeoJSON (RFC 7946) FeatureCollection of ``Point`` landmarks ``[lon, lat]`` with properties
    ``north_m``, ``east_m`` (NED about ``origin_lla``), ``cov_ne_m2`` (2x2, north/east),
    ``sigma_major_m`` / ``sigma_minor_m`` / ``major_axis_azimuth_deg`` (1-sigma ellipse), ``maps``
    (local map ids), ``observations``, ``score``, ``size_m``, ``side``."""
    feats = []
    if landmarks:
        ll = ned_to_latlon(np.stack([l.p_ned for l in landmarks]), origin_lla)
    for k, l in enumerate(landmarks):
        ev, evec = np.linalg.eigh(0.5 * (l.cov + l.cov.T))
        major = evec[:, 1]
        feats.append(
            {
                "type": "Feature",
                "geometry": {"type": "Point", "coordinates": [round(float(ll[k, 1]), 9), round(float(ll[k, 0]), 9)]},
                "properties": {
                    "id": k,
                    "kind": "object",
                    "north_m": round(float(l.p_ned[0]), 4),
                    "east_m": round(float(l.p_ned[1]), 4),
                    "cov_ne_m2": [[float(x) for x in row] for row in l.cov],
                    "sigma_major_m": float(np.sqrt(max(ev[1], 0.0))),
                    "sigma_minor_m": float(np.sqrt(max(ev[0], 0.0))),
                    "major_axis_azimuth_deg": float(np.degrees(np.arctan2(major[1], major[0])) % 180.0),
                    "maps": [int(m) for m in l.map_ids],
                    "observations": len(l.map_ids),
                    "score": float(l.score),
                    "size_m": float(l.size_px) * float(resolution_m),
                    "side": l.side,
                },
            }
        )
    return {
        "type": "FeatureCollection",
        "properties": {"origin_lla": [float(x) for x in origin_lla], "frame": "NED about origin_lla; coordinates WGS84 lon/lat"},
        "features": feats,
    }


# ---------------------------------------------------------------------------------- files


def world_file_text(m: Mosaic) -> str:
    """ESRI world file: pixel size x, rotation terms, -pixel size y, centre of the upper-left
    pixel (easting, northing)."""
    r = repr(float(m.resolution_m))
    return f"{r}\n0.0\n0.0\n-{r}\n{m.east0_m!r}\n{m.north0_m!r}\n"


def _png16(a: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(a, np.uint16))
    if not ok:  # pragma: no cover - OpenCV always encodes uint16 greyscale PNG
        raise OSError("PNG encoding failed")
    return buf.tobytes()


def write_mosaic_files(outdir: os.PathLike | str, m: Mosaic, percentile: float = 99.5) -> dict:
    """Write :data:`MOSAIC_FILES` into ``outdir`` atomically (module notes); returns what the
    summary records: the files, ``intensity_max`` (the value of DN 65535), CRS, bounds."""
    out = Path(outdir)
    cov = np.isfinite(m.image)
    imax = float(np.percentile(m.image[cov], percentile)) if cov.any() else 1.0
    imax = imax if imax > 0 else 1.0
    dn = np.zeros(m.shape, np.uint16)
    dn[cov] = (1.0 + np.rint(65534.0 * np.clip(m.image[cov], 0.0, imax) / imax)).astype(np.uint16)
    cdn = np.clip(np.rint(COVERAGE_SCALE * m.weight), 0, 65535).astype(np.uint16)
    wkt = m.crs.to_wkt(pyproj.enums.WktVersion.WKT1_ESRI)
    wld = world_file_text(m)
    atomic_write_bytes(out / "mosaic.png", _png16(dn))
    atomic_write_text(out / "mosaic.pgw", wld)
    atomic_write_text(out / "mosaic.prj", wkt + "\n")
    atomic_write_bytes(out / "coverage.png", _png16(cdn))
    atomic_write_text(out / "coverage.pgw", wld)
    atomic_write_text(out / "coverage.prj", wkt + "\n")
    H, W = m.shape
    return {
        "files": list(MOSAIC_FILES),
        "format": "PNG 16-bit + ESRI world file + WKT1 .prj (no GeoTIFF writer installed)",
        "crs": f"EPSG:{m.epsg}",
        "crs_name": m.crs.name,
        "width_px": int(W),
        "height_px": int(H),
        "upper_left_pixel_centre_en_m": [m.east0_m, m.north0_m],
        "dn_no_data": 0,
        "intensity_max": imax,
        "dn_formula": "DN = 1 + round(65534 * min(I, intensity_max) / intensity_max)",
        "coverage_formula": f"DN = round({COVERAGE_SCALE:g} * summed blend weight)",
    }
