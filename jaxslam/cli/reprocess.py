"""``jaxslam reprocess MISSION.mcap -o OUTDIR [--config CFG.yaml] [--filter ukfm|eskf]``.

Reads the mission (ROS 2 MCAP, rosbag2 folder or ROS 1 bag), runs the navigation filter and
writes OUTDIR atomically: estimates.npz, trajectory.csv, summary.json, report.png and config.yaml
(the effective configuration); ``--share`` adds odometry.mcap, track.geojson and report.html.
Schemas: README.md "Outputs" and :mod:`jaxslam.io.outputs`.

Batch mode (several missions, or ``--batch`` / ``--ray``): ``jaxslam reprocess A.mcap B.bag ...
-o OUTDIR [--workers N] [--ray auto|ADDRESS] [--force]`` writes ``OUTDIR/<name>/`` per mission
(every file above, the shareable ones included) and ``OUTDIR/index.{json,csv,html}``; see
:mod:`jaxslam.batch.runner`. A failed mission is recorded and the others go on; the exit code is
0 when all succeeded, 2 when every failure was bad input, 1 otherwise.

Every mission is filtered and then smoothed (``--no-smooth``: filtered only; estimates_smoothed.npz,
trajectory_smoothed.csv); a log with side-scan pings on ``sonar.topic`` also gets loop closures
from them in the smoother and a ``sonar/`` folder (mosaic, landmarks; :mod:`jaxslam.sonar.mission`).

``--json``: one JSON object per line on stdout (batch: one per mission as it finishes, then a
``{"event": "batch", ...}`` line; single: one ``{"event": "mission", ...}`` line), no progress
bars. ``--quiet``: no progress bars or messages (errors and failed missions are still printed).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from jaxslam.cli._args import int_at_least

__all__ = ["register", "run"]

log = logging.getLogger("jaxslam.reprocess")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "reprocess",
        help="reprocess a mission log into a navigation solution",
        description=(
            "Reprocess a ROS 2 MCAP mission (sensor_msgs/Imu, sensor_msgs/NavSatFix) with the "
            "INS/GNSS filter and write OUTDIR/{estimates.npz, trajectory.csv, summary.json, "
            "report.png, config.yaml}. OUTDIR appears only when complete; an existing OUTDIR "
            "is replaced only if it is a previous jaxslam result (or empty)."
        ),
    )
    p.add_argument(
        "mission",
        metavar="MISSION.mcap",
        nargs="+",
        help="mission log(s): ROS 2 MCAP, a rosbag2 folder holding one, or a ROS 1 .bag; "
        "several missions select batch mode",
    )
    p.add_argument("-o", "--output", metavar="OUTDIR", required=True, help="result folder")
    p.add_argument(
        "-c",
        "--config",
        metavar="CFG.yaml",
        help="configuration file (README.md, 'Configuration'); defaults apply without it",
    )
    p.add_argument(
        "--filter",
        choices=("ukfm", "eskf"),
        default=None,
        help="estimator; overrides filter.type of the configuration (default: ukfm)",
    )
    p.add_argument("--no-report", action="store_true", help="do not draw report.png")
    p.add_argument(
        "--smooth",
        action=argparse.BooleanOptionalAction,
        default=True,
        help=(
            "also smooth the mission (IMU preintegration + GNSS factor graph, sparse LM) and "
            "write estimates_smoothed.npz / trajectory_smoothed.csv (default: on)"
        ),
    )
    p.add_argument(
        "--segment-minutes",
        type=float,
        default=None,
        metavar="M",
        help=(
            "bounded memory for long missions: read, filter, smooth (fixed-lag, the smoother "
            "section's window and step) and write the log M minutes of stamps at a time "
            "(MCAP only); the same outputs, the reports drawn from one epoch per 2 s; 0: the "
            "whole log at once (default: segments of 20 min for a log over 2 h when that writes "
            "the same results: smoother.mode fixed_lag or --no-smooth, no side-scan topic; "
            "else the whole log)"
        ),
    )
    p.add_argument(
        "--share",
        action="store_true",
        help="single mission: also write odometry.mcap (Foxglove), track.geojson (QGIS) and "
        "report.html (browser); batch mode always writes them",
    )
    p.add_argument("--json", action="store_true", help="JSON lines on stdout, no progress bars")
    b = p.add_argument_group("batch mode (several missions, --batch or --ray)")
    b.add_argument("--batch", action="store_true", help="batch layout even for one mission")
    b.add_argument("-j", "--workers", type=int_at_least(1), default=1, metavar="N",
                   help="local worker processes (default 1: in this process); with --ray auto, "
                   "the CPUs of the local Ray runtime")
    b.add_argument("--ray", metavar="auto|ADDRESS", default=None,
                   help="run the missions as Ray tasks: 'auto' starts a local Ray runtime, an "
                   "address joins a cluster (needs 'pip install jaxslam[ray]')")
    b.add_argument("--force", action="store_true",
                   help="reprocess missions whose complete result is already in OUTDIR")
    b.add_argument("--cache-dir", metavar="DIR", default=None,
                   help="JAX persistent compilation cache (default $JAXSLAM_CACHE_DIR or "
                   "~/.cache/jaxslam/jax)")
    b.add_argument("--no-cache", action="store_true", help="no persistent compilation cache")
    p.set_defaults(func=run)


def _check_paths(args: argparse.Namespace) -> tuple[Path, Path]:
    mission = Path(args.mission[0])
    out = Path(args.output)
    if not mission.exists():
        raise FileNotFoundError(2, "mission file not found", str(mission))
    if out.exists() and not out.is_dir():
        raise FileExistsError(17, "output exists and is not a directory", str(out))
    m = mission.resolve()
    if out.resolve() == m or out.resolve() in m.parents:  # replacing OUTDIR would delete it
        raise FileExistsError(17, "output folder would contain the mission", str(out))
    return mission, out


def _load_cfg(args: argparse.Namespace):
    import dataclasses

    from jaxslam.config import Config
    from jaxslam.io.config_file import load_config

    cfg = load_config(args.config) if args.config else Config()
    if args.filter is not None:
        cfg = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, type=args.filter))
    return cfg


def _segment_s(args: argparse.Namespace):
    m = args.segment_minutes
    if m is None:
        return None
    if not (m >= 0 and m < float("inf")):
        from jaxslam.config import ConfigError

        raise ConfigError(f"--segment-minutes must be a finite number >= 0 (0: the whole log), got {m:g}")
    return 60.0 * float(m)


def _is_batch(args: argparse.Namespace) -> bool:
    return len(args.mission) > 1 or args.batch or args.ray is not None


def run(args: argparse.Namespace) -> int:
    if _is_batch(args):
        return run_batch_command(args)
    import time

    t_start = time.perf_counter()
    mission, out = _check_paths(args)

    from jaxslam.io.outputs import is_output_dir

    cfg = _load_cfg(args)
    if out.is_dir() and not is_output_dir(out):  # fail before the expensive work
        raise FileExistsError(
            17, "exists and is not a jaxslam output folder; refusing to replace it", str(out)
        )

    from jaxslam.batch.runner import compilation_cache, reprocess_mission

    # single mission: the compilation cache only when asked for
    with compilation_cache(args.cache_dir if args.cache_dir and not args.no_cache else None):
        summary = reprocess_mission(
            mission,
            out,
            cfg,
            config_path=args.config,
            report=not args.no_report,
            share=args.share,
            progress=not (args.quiet or args.json),
            t_start=t_start,
            smooth=args.smooth,
            segment_s=_segment_s(args),
        )
    parts = []
    for role, s in summary["sensors"].items():
        mean = s.get("mean_nis")
        parts.append(
            f"{role} mean NIS {mean:.2f}/{s['dof']}" if mean is not None else f"{role} no updates"
        )
    log.info(
        "wrote %s (%s, %d epochs, %.1f s; %s)",
        out,
        summary["filter"],
        summary["epochs"],
        summary["seconds"],
        "; ".join(parts),
    )
    if args.json:
        from jaxslam.batch.index import record_from_summary

        rec = record_from_summary(out.name, summary, skipped=False)
        rec.update(event="mission", output=str(out), report=str(out / "report.html") if args.share else None)
        _print_json(rec)
    return 0


def _print_json(obj) -> None:
    import json
    import sys

    from jaxslam.io.outputs import _json_safe

    sys.stdout.write(json.dumps(_json_safe(obj), allow_nan=False) + "\n")
    sys.stdout.flush()


def run_batch_command(args: argparse.Namespace) -> int:
    """Batch mode (module docstring); returns the batch exit code."""
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise FileExistsError(17, "output exists and is not a directory", str(out))
    for m in args.mission:  # OUTDIR must not hold (or be) a mission: replacing folders there
        mp = Path(m).absolute()
        if mp == out.absolute() or out.absolute() in mp.parents and mp.parent != out.absolute():
            raise FileExistsError(17, "output folder would contain a mission folder", str(out))
    cfg = _load_cfg(args)
    if args.ray is not None:
        try:
            import importlib.util

            found = importlib.util.find_spec("ray") is not None
        except (ImportError, ValueError):
            found = False
        if not found:
            from jaxslam.config import ConfigError

            raise ConfigError("--ray needs the 'ray' package: pip install 'jaxslam[ray]'")

    from jaxslam.batch.runner import run_batch

    def on_record(rec: dict) -> None:
        if rec["status"] == "ok":
            log.info("%s: ok%s (%s s)", rec["name"], " (done earlier)" if rec.get("skipped") else "",
                     "-" if rec.get("seconds") is None else f"{rec['seconds']:.1f}")
        else:
            log.warning("%s: failed: %s", rec["name"], rec["error"])
        if args.json:
            _print_json({"event": "mission", **rec})

    res = run_batch(
        args.mission,
        out,
        cfg,
        config_path=args.config,
        workers=args.workers,
        ray=args.ray,
        force=args.force,
        report=not args.no_report,
        cache_dir=None if args.no_cache else (args.cache_dir or "default"),
        progress=not (args.quiet or args.json),
        on_record=on_record,
        smooth=args.smooth,
        segment_s=_segment_s(args),
    )
    n, bad = len(res.records), res.n_failed
    log.info("%d missions: %d ok, %d failed (%.1f s); index %s", n, n - bad, bad, res.seconds,
             out / "index.html")
    if args.json:
        _print_json({"event": "batch", "missions": n, "ok": n - bad, "failed": bad,
                     "seconds": res.seconds, "index": str(out / "index.json"),
                     "exit_code": res.exit_code})
    return res.exit_code
