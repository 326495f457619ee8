"""``jaxslam calibrate MISSION.mcap [MORE.mcap ...] --config CFG.yaml -o CALIBRATED.yaml
[--what lever-arms,time-offset,biases | --what sonar-mounting]``.

Calibrates GNSS lever arms per antenna, the GNSS time offset and the initial IMU biases by
maximising the innovation likelihood; writes the configuration with calibrated values, their
1-sigma as ``KEY_sigma`` keys where the schema has them (otherwise as header comments; the
report always has them) and ``tuning_report.json`` / ``.png`` beside it. Atomic, as ``tune``.

``--what sonar-mounting`` (on its own): the arguments are side-scan files (``.xtf``, ``.mcap``,
``.sl2/.sl3``, several passes or surveys over the same objects), with their trajectories from
``--nav estimates.npz`` (one per file, in order) or the files' own navigation. The sonar mounting
(``sonar.lever_arm_frd``, ``sonar.mounting_rpy_deg``) is fitted to re-observed objects by
:func:`jaxslam.sonar.calibration.calibrate_surveys` (landmarks in local maps, JCBB association,
leading-edge ranges in the raw pings, Levenberg-Marquardt with 1-sigma; the roll, which ranges
cannot see, from the intensities: the same seabed seen on different passes,
:func:`jaxslam.sonar.calibration.roll_from_overlap`, combined with the channels' ratio on each ping
while the vehicle rolls, :func:`jaxslam.sonar.calibration.roll_from_beam_pattern`); the configuration is written with the
fitted values (unobservable components keep their initial value; 1-sigma and observability as
header comments) and ``sonar_mounting_report.json`` beside it.
The seabed is the ``--bathymetry`` grid (``depth_m``, ``origin_ne``, ``spacing_m`` about the
navigation origin), flat at ``--seabed-depth`` (NED z, m) or, without either, flat at the median
bottom-tracked depth under the transducer (then the vertical lever arm is only as good as that
depth, and relief shows as range residuals).
"""

from __future__ import annotations

import argparse
import logging

from jaxslam.cli.tune import _summary, add_common_arguments, read_logs, write_results

__all__ = ["register", "run"]

log = logging.getLogger("jaxslam.calibrate")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "calibrate",
        help="calibrate GNSS lever arms, time offset and initial IMU biases from logged missions",
        description=(
            "Calibrate GNSS lever arms (per antenna, body FRD), the GNSS time offset and the "
            "initial IMU biases on one or more missions; writes the calibrated configuration "
            "with 1-sigma values and tuning_report.json / tuning_report.png beside it."
        ),
    )
    add_common_arguments(p, "calibrated configuration to write")
    p.add_argument(
        "--what", default="lever-arms,time-offset,biases", metavar="ITEMS",
        help="comma-separated: lever-arms, time-offset, biases (default: all); or sonar-mounting alone "
             "(then the arguments are side-scan files)",
    )
    g = p.add_argument_group("sonar mounting (--what sonar-mounting)")
    g.add_argument("--nav", metavar="estimates.npz", action="append", default=None,
                   help="trajectory of each sonar file (repeat, in the files' order); default: the files' own navigation")
    g.add_argument("--target-radius", metavar="M", type=float, default=0.0,
                   help="radius of the objects (calibration spheres; default 0: point reflectors on the seabed)")
    g.add_argument("--seabed-depth", metavar="M", type=float, default=None,
                   help="flat seabed depth (NED z about the navigation origin, m); default: median bottom-tracked depth")
    g.add_argument("--bathymetry", metavar="GRID.npz", default=None,
                   help="seabed depth grid: depth_m (Nn, Ne; NED z, m), origin_ne (2,), spacing_m (2,) about the navigation origin")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from jaxslam.config import Config, ConfigError
    from jaxslam.io.config_file import load_config
    from jaxslam.tuning.calibrate import WHAT, calibrate

    cfg = load_config(args.config) if args.config else Config()
    what = tuple(w.strip() for w in args.what.split(",") if w.strip())
    if "sonar-mounting" in what:
        if len(what) > 1:
            raise ConfigError("--what sonar-mounting takes side-scan files: calibrate it on its own, not with " + ", ".join(w for w in what if w != "sonar-mounting"))
        return run_sonar_mounting(args, cfg)
    bad = sorted(set(what) - set(WHAT))
    if bad or not what:
        raise ConfigError(f"--what: unknown item(s) {', '.join(bad) or '(none given)'}; choose from {', '.join(WHAT)}, sonar-mounting")
    if args.method == "lm":
        raise ConfigError(
            "--method lm fits the NIS objective (jaxslam tune --objective nis); calibrate maximises "
            "the likelihood: use scoring (the default) or bfgs"
        )
    logs = read_logs(args, cfg)
    result = calibrate(logs, cfg, what, filter_type=args.filter, method=args.method, maxiter=args.maxiter)
    _summary(result)
    write_results(args, cfg, result, "jaxslam calibrate: calibrated configuration (see tuning_report.json)", True)
    log.info("wrote %s (%.1f s)", args.output, result.seconds)
    return 0


def _reorigin(poses, origin_lla):
    """The poses with positions about ``origin_lla`` (the NED axes of two origins a few km apart
    differ by ~1e-3 rad; attitudes are kept as they are, which is exact for one origin)."""
    import dataclasses

    import jax
    import numpy as np

    from jaxslam.geodesy import lla_to_ned, ned_to_lla

    o0, o1 = np.asarray(poses.origin_lla, np.float64), np.asarray(origin_lla, np.float64)
    if np.allclose(o0, o1, rtol=0.0, atol=1e-12):
        return poses
    move = jax.jit(jax.vmap(lambda p: lla_to_ned(ned_to_lla(p, o0), o1)))
    return dataclasses.replace(poses, p_ned=np.asarray(move(np.asarray(poses.p_ned, np.float64))), origin_lla=o1)


def _read_bathymetry(path):
    """:class:`~jaxslam.sonar.geometry.Bathymetry` from an npz (``depth_m``, ``origin_ne``,
    ``spacing_m``); InputError naming the file and field otherwise."""
    import numpy as np

    from jaxslam.io.errors import InputError
    from jaxslam.sonar.geometry import Bathymetry

    if not path.is_file():
        raise InputError("bathymetry grid not found", file=path, kind="missing_file")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: np.asarray(z[k], np.float64) for k in z.files}
    except Exception as e:
        raise InputError(f"not a readable .npz file ({type(e).__name__})", file=path, kind="corrupt") from e
    want = {"depth_m": 2, "origin_ne": 1, "spacing_m": 1}
    for k, nd in want.items():
        if k not in data:
            raise InputError("missing array", file=path, field=k, kind="schema")
        if data[k].ndim != nd or (nd == 1 and data[k].shape != (2,)) or (nd == 2 and min(data[k].shape) < 2):
            raise InputError(f"shape {data[k].shape} not allowed", file=path, field=k, kind="schema")
        if not np.all(np.isfinite(data[k])):
            raise InputError("non-finite value", file=path, field=k, kind="nonfinite")
    if not np.all(data["spacing_m"] > 0):
        raise InputError("grid spacing must be > 0", file=path, field="spacing_m", kind="schema")
    return Bathymetry(data["depth_m"], data["origin_ne"], data["spacing_m"])


def run_sonar_mounting(args: argparse.Namespace, cfg) -> int:
    """``--what sonar-mounting`` (module docstring)."""
    import copy
    import json
    import os
    import time
    from pathlib import Path

    import numpy as np

    from jaxslam.cli.mosaic import load_pings_and_poses
    from jaxslam.config import ConfigError, config_from_dict, config_to_dict
    from jaxslam.io.atomic import atomic_write_text
    from jaxslam.io.config_file import dump_yaml
    from jaxslam.io.errors import InputError
    from jaxslam.sonar import calibration, geometry, swath
    from jaxslam.sonar.types import SonarMounting

    t0 = time.perf_counter()
    files = [Path(f) for f in args.missions]
    navs = args.nav
    if navs is not None and len(navs) != len(files):
        raise ConfigError(f"--nav: give one estimates file per sonar file ({len(files)} files, {len(navs)} --nav)")
    if args.method is not None or args.filter != "eskf":
        raise ConfigError("--method / --filter do not apply to --what sonar-mounting (Levenberg-Marquardt on the ranges)")
    if not args.target_radius >= 0.0:
        raise ConfigError(f"--target-radius: must be >= 0, got {args.target_radius}")
    out = Path(args.output)
    if out.exists() and out.is_dir():
        raise IsADirectoryError(21, "output is a directory", str(out))
    if not out.parent.resolve().is_dir():
        raise FileNotFoundError(2, "output folder does not exist", str(out.parent))
    for f in files + [Path(n) for n in navs or []]:
        if not f.exists():
            raise FileNotFoundError(2, "file not found", str(f))
    sc = cfg.sonar
    initial = SonarMounting.from_degrees(sc.lever_arm_frd, sc.mounting_rpy_deg)
    surveys, counts, origin = [], {}, None
    for k, f in enumerate(files):
        pings, poses, rejected, _, nav_source = load_pings_and_poses(f, cfg, navs[k] if navs else None, origin)
        origin = poses.origin_lla if origin is None else origin
        poses = _reorigin(poses, origin)
        surveys.append((pings, poses))
        counts[str(f)] = {"pings": int(pings.n_pings), "rejected": rejected, "navigation": nav_source}
        log.info("%s: %d pings (%s)", f, pings.n_pings, nav_source)
    if args.bathymetry is not None and args.seabed_depth is not None:
        raise ConfigError("give --bathymetry or --seabed-depth, not both")
    if args.bathymetry is not None:
        seabed = _read_bathymetry(Path(args.bathymetry))
        seabed_source = str(args.bathymetry)
    elif args.seabed_depth is not None:
        seabed = float(args.seabed_depth)
        seabed_source = "--seabed-depth"
    else:
        depths = []
        for pings, poses in surveys:
            bt = swath.track_bottom(pings)
            p_s, _ = geometry.transducer_poses(poses.p_ned, poses.R_ned_frd, initial)
            depths.append(np.asarray(p_s)[:, 2] + np.asarray(bt.altitude_m, np.float64))
        d = np.concatenate(depths)
        d = d[np.isfinite(d)]
        if d.size == 0:
            raise InputError("no bottom return found to estimate the seabed depth; give --seabed-depth", file=files[0], kind="empty")
        seabed = float(np.median(d))
        seabed_source = "median bottom-tracked depth under the transducer"
    res = calibration.calibrate_surveys(
        surveys, seabed, initial, radius_m=float(args.target_radius), resolution_m=float(sc.resolution_m),
        progress=lambda m: log.info("  %s", m),
    )  # fmt: skip
    vals, sig, obs = res["values"], res["sigma"], res["observable"]
    lever = [vals[k] for k in calibration.MOUNTING_NAMES[:3]]
    rpy_deg = [float(np.degrees(vals[k])) for k in calibration.MOUNTING_NAMES[3:]]
    data = copy.deepcopy(config_to_dict(cfg))
    data.setdefault("sonar", {})
    data["sonar"]["lever_arm_frd"] = [round(v, 6) for v in lever]
    data["sonar"]["mounting_rpy_deg"] = [round(v, 6) for v in rpy_deg]
    config_from_dict(data)  # the written file must load
    lines = ["jaxslam calibrate --what sonar-mounting: fitted sonar mounting (see sonar_mounting_report.json)"]
    for k in calibration.MOUNTING_NAMES:
        unit, f = ("m", 1.0) if k.startswith("lever") else ("deg", float(np.degrees(1.0)))
        ri = res.get("roll_from_intensity") or {}
        how = f" (from the intensities: {ri['method']})" if k == "roll" and ri.get("observable") else ""
        lines.append(f"sonar.{k}: {vals[k] * f:.4f} {unit}, 1-sigma {sig[k] * f:.4f} {unit}{how}" + ("" if obs[k] else " (not observable: kept at its initial value)"))
    report = {
        "command": "calibrate --what sonar-mounting",
        "sonar_files": [str(f) for f in files],
        "inputs": counts,
        "seabed": {"depth_m": seabed if isinstance(seabed, float) else None, "source": seabed_source},
        "target_radius_m": float(args.target_radius),
        "initial": {"lever_arm_frd_m": [float(x) for x in initial.lever_arm_frd], "rpy_deg": [float(x) for x in sc.mounting_rpy_deg]},
        "fitted": {"lever_arm_frd_m": lever, "rpy_deg": rpy_deg},
        "values": vals,
        "sigma": sig,
        "observable": obs,
        "covariance": np.asarray(res["covariance"]).tolist(),
        "null_directions": np.asarray(res["null_directions"]).tolist(),
        "targets_ne_m": np.asarray(res["targets_ne"]).tolist(),
        "targets_sigma_m": np.asarray(res["targets_sigma"]).tolist(),
        **{k: res[k] for k in ("chi2", "dof", "rms_residual_m", "n_observations", "n_rejected", "iterations", "result",
                               "targets_used", "targets_dropped", "landmarks_per_survey", "target_mean_sq_residual", "rounds",
                               "roll_from_intensity")},
        "seconds": round(time.perf_counter() - t0, 3),
    }
    js = out.parent / "sonar_mounting_report.json"
    try:
        atomic_write_text(js, json.dumps(report, indent=2, allow_nan=False) + "\n")
        atomic_write_text(out, dump_yaml(data, "\n".join(lines)))
    except BaseException:
        js.unlink(missing_ok=True)
        raise
    for line in lines[1:]:
        log.info("  %s", line)
    if res["result"] != "converged":
        log.warning("the mounting fit did NOT converge (%s)", res["result"])
    log.info("wrote %s and %s (%.1f s)", os.fspath(out), js.name, report["seconds"])
    return 0
