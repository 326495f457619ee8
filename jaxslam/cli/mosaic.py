"""``jaxslam mosaic SONAR [--nav estimates.npz] [--config CFG.yaml] -o OUTDIR [--resolution M]``.

Reads side-scan pings (XTF, MCAP, SL2/SL3: :func:`jaxslam.sonar.io.read_sonar`), processes the
swaths (bottom tracking, blind zone, slant -> ground range, normalisation:
:func:`jaxslam.sonar.swath.process_swaths`), georeferences them with the trajectory (``--nav``:
the ``estimates.npz`` of ``jaxslam reprocess`` interpolated to the ping times; otherwise the
file's own navigation) and the sonar mounting of the configuration (``sonar`` section), builds
local maps in windows with 1/3 overlap (:mod:`jaxslam.sonar.maps`), blends them into a UTM mosaic
and detects and associates object landmarks (:mod:`jaxslam.sonar.mosaic`). OUTDIR appears
atomically with:

* ``mosaic.png`` + ``mosaic.pgw`` + ``mosaic.prj`` (16-bit PNG, world file, CRS WKT) and
  ``coverage.png`` (+ ``.pgw``, ``.prj``): summed blend weight (:mod:`jaxslam.sonar.mosaic`);
* ``landmarks.geojson``: the landmarks with their covariances;
* ``summary.json``: pings read / used / rejected by reason, coverage (m^2), resolution, local
  maps, landmarks found, associations accepted, the mosaic's georeference and DN scale.

Bad input (unreadable sonar file, navigation unknown, bad ``--nav``, bad configuration) is one
line on stderr and exit code 2 (:mod:`jaxslam.cli.main`).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from jaxslam.cli._args import int_at_least, positive_float

__all__ = ["register", "run", "make_mosaic", "load_pings_and_poses"]

log = logging.getLogger("jaxslam.mosaic")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "mosaic",
        help="side-scan sonar file -> georeferenced mosaic, landmarks and summary",
        description=(
            "Process the side-scan pings of SONAR (.xtf, .mcap or rosbag2 folder, .sl2/.sl3) into "
            "local maps and a georeferenced mosaic; write OUTDIR/{mosaic.png, mosaic.pgw, "
            "mosaic.prj, coverage.png, coverage.pgw, coverage.prj, landmarks.geojson, "
            "summary.json}. OUTDIR appears only when complete; an existing OUTDIR is replaced "
            "only if it is a previous jaxslam result (or empty)."
        ),
    )
    p.add_argument("sonar", metavar="SONAR", help="side-scan file: .xtf, .mcap (or rosbag2 folder), .sl2, .sl3")
    p.add_argument("-o", "--output", metavar="OUTDIR", required=True, help="result folder")
    p.add_argument("--nav", metavar="estimates.npz", default=None,
                   help="trajectory from 'jaxslam reprocess' (interpolated to the pings); default: the file's own navigation")
    p.add_argument("-c", "--config", metavar="CFG.yaml", help="configuration file (README.md, 'Configuration', section sonar)")
    p.add_argument("--resolution", metavar="M", type=positive_float, default=None,
                   help="mosaic / local-map pixel size in metres (overrides sonar.resolution_m)")
    p.add_argument("--window-pings", metavar="N", type=int_at_least(2), default=120, help="pings per local map (default 120; windows overlap by 1/3)")
    p.add_argument("--no-landmarks", action="store_true", help="skip landmark detection (landmarks.geojson is then empty)")
    p.set_defaults(func=run)


def _check_paths(args: argparse.Namespace) -> tuple[Path, Path]:
    sonar = Path(args.sonar)
    out = Path(args.output)
    if not sonar.exists():
        raise FileNotFoundError(2, "sonar file not found", str(sonar))
    if args.nav is not None and not Path(args.nav).exists():
        raise FileNotFoundError(2, "navigation estimates not found", str(args.nav))
    if out.exists() and not out.is_dir():
        raise FileExistsError(17, "output exists and is not a directory", str(out))
    s = sonar.resolve()
    if out.resolve() == s or out.resolve() in s.parents:
        raise FileExistsError(17, "output folder would contain the sonar file", str(out))
    return sonar, out


def make_mosaic(sonar: Path, out: Path, cfg, *, nav=None, resolution_m=None, window_pings: int = 120,
                landmarks: bool = True, progress: bool = True) -> dict:
    """The whole command (module docstring); returns the summary written to summary.json."""
    import json
    import time

    import numpy as np
    from tqdm import tqdm

    from jaxslam import __version__
    from jaxslam.io.atomic import atomic_directory, atomic_write_text
    from jaxslam.io.errors import InputError
    from jaxslam.io.outputs import is_output_dir
    from jaxslam.sonar import maps, mosaic, swath
    from jaxslam.sonar.types import SonarMounting

    t0 = time.perf_counter()
    if out.is_dir() and not is_output_dir(out):  # fail before the work
        raise FileExistsError(17, "exists and is not a jaxslam output folder; refusing to replace it", str(out))
    sc = cfg.sonar
    res = float(resolution_m) if resolution_m is not None else float(sc.resolution_m)
    mounting = SonarMounting.from_degrees(sc.lever_arm_frd, sc.mounting_rpy_deg)
    pings, poses, rejected, counts, nav_source = load_pings_and_poses(sonar, cfg, nav)

    sw, bottom = swath.process_swaths(pings, res, min_range_m=float(sc.blind_zone_m))
    has_cells = sw.port_valid.any(axis=1) | sw.starboard_valid.any(axis=1)
    if not has_cells.all():
        rejected["no_seabed_cells"] = int((~has_cells).sum())
    if not has_cells.any():
        raise InputError("no ping holds a seabed return after bottom tracking", file=sonar, kind="empty")
    n_used = int(has_cells.sum())
    mcfg = maps.MapConfig(resolution_m=res, window_pings=int(window_pings))
    windows = maps.window_slices(sw.n_pings, mcfg.window_pings, mcfg.overlap)
    with tqdm(total=len(windows), desc="local maps", unit="map", disable=not progress, leave=False) as bar:
        layers = maps.build_local_maps(sw, poses, mounting, mcfg, windows=windows, progress=lambda n: bar.update(1))
    if not layers:
        raise InputError("no swath cell could be georeferenced", file=sonar, kind="empty")
    mo = mosaic.build_mosaic(layers, poses.origin_lla, res)
    found, n_assoc = [], 0
    if landmarks:
        with tqdm(total=1, desc="landmarks", unit="step", disable=not progress, leave=False) as bar:
            found, n_assoc = mosaic.collect_landmarks(layers)
            bar.update(1)
    gj = mosaic.landmarks_geojson(found, poses.origin_lla, res)
    summary = {
        "jaxslam_version": __version__,
        "command": "mosaic",
        "sonar": str(sonar),
        "navigation": nav_source,
        "pings": {
            "read": int(counts.get("read", pings.n_pings)),
            "used": n_used,
            "rejected": rejected,
            "rejected_total": int(sum(rejected.values())),
            "first_used_stamp_ns": int(pings.stamp_ns[np.argmax(has_cells)]),
        },
        "reader_counts": counts,
        "swath_counts": sw.counts,
        "normalisation": sw.normalisation,
        "resolution_m": res,
        "window_pings": int(window_pings),
        "window_overlap": mcfg.overlap,
        "local_maps": len(layers),
        "coverage_m2": mo.coverage_area_m2,
        "origin_lla": [float(x) for x in poses.origin_lla],
        "mounting": {"lever_arm_frd_m": [float(x) for x in mounting.lever_arm_frd], "rpy_deg": [float(x) for x in sc.mounting_rpy_deg]},
        "landmarks_found": len(found),
        "associations_accepted": int(n_assoc),
        "landmark_detection": "jaxslam.sonar.landmarks.detect_objects + jcbb" if landmarks else "skipped (--no-landmarks)",
    }
    with atomic_directory(out, may_replace=is_output_dir) as tmp:
        summary["mosaic"] = mosaic.write_mosaic_files(tmp, mo)
        atomic_write_text(tmp / "landmarks.geojson", json.dumps(gj, allow_nan=False) + "\n")
        summary["seconds"] = round(time.perf_counter() - t0, 3)
        atomic_write_text(tmp / "summary.json", json.dumps(summary, indent=2, allow_nan=False) + "\n")
    return summary



def load_pings_and_poses(sonar: Path, cfg, nav=None, origin_lla=None):
    """Read the pings of ``sonar`` (topic ``cfg.sonar.topic`` for MCAP) and their vehicle poses:
    the ``nav`` estimates (``estimates.npz`` of ``jaxslam reprocess``) interpolated to the ping
    times, pings outside their span counted as ``outside_navigation``; otherwise the file's own
    navigation (about ``origin_lla`` when given, else the first ping). Returns ``(pings, poses,
    rejected, reader_counts, nav_source)``."""
    from jaxslam.io.errors import InputError
    from jaxslam.sonar import maps
    from jaxslam.sonar.io import read_sonar

    is_mcap = sonar.is_dir() or sonar.suffix.lower() == ".mcap"
    pings = read_sonar(sonar, topic=cfg.sonar.topic if is_mcap else None)
    counts = dict(pings.counts)
    rejected = {k[len("rejected_"):]: int(v) for k, v in counts.items() if k.startswith("rejected_") and v}
    if nav is not None:
        poses, inside = maps.poses_from_estimates(nav, pings.stamp_ns)
        n_out = int((~inside).sum())
        if n_out:
            rejected["outside_navigation"] = n_out
        if not inside.any():
            raise InputError(f"no ping lies inside the time span of the navigation estimates {nav}", file=sonar, kind="time")
        pings = maps.select_pings(pings, inside)
        poses = maps.subset_poses(poses, inside)
        return pings, poses, rejected, counts, str(nav)
    return pings, maps.poses_from_file_navigation(pings, origin_lla), rejected, counts, "file navigation"


def run(args: argparse.Namespace) -> int:
    from jaxslam.config import Config
    from jaxslam.io.config_file import load_config

    sonar, out = _check_paths(args)
    cfg = load_config(args.config) if args.config else Config()
    s = make_mosaic(
        sonar, out, cfg, nav=args.nav, resolution_m=args.resolution, window_pings=args.window_pings,
        landmarks=not args.no_landmarks, progress=not args.quiet,
    )
    p = s["pings"]
    log.info("wrote %s (%d/%d pings used, %d local maps, %.0f m^2, %d landmarks, %.1f s)",
             out, p["used"], p["read"], s["local_maps"], s["coverage_m2"], s["landmarks_found"], s["seconds"])
    return 0
