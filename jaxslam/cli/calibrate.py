"""``jaxslam calibrate MISSION.mcap [MORE.mcap ...] --config CFG.yaml -o CALIBRATED.yaml
[--what lever-arms,time-offset,biases]``.

Calibrates GNSS lever arms per antenna, the GNSS time offset and the initial IMU biases by
maximising the innovation likelihood; writes the configuration with calibrated values, their
1-sigma as ``KEY_sigma`` keys where the schema has them (otherwise as header comments; the
report always has them) and ``tuning_report.json`` / ``.png`` beside it. Atomic, as ``tune``.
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
        help="comma-separated: lever-arms, time-offset, biases (default: all)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from jaxslam.config import Config, ConfigError
    from jaxslam.io.config_file import load_config
    from jaxslam.tuning.calibrate import WHAT, calibrate

    cfg = load_config(args.config) if args.config else Config()
    what = tuple(w.strip() for w in args.what.split(",") if w.strip())
    bad = sorted(set(what) - set(WHAT))
    if bad or not what:
        raise ConfigError(f"--what: unknown item(s) {', '.join(bad) or '(none given)'}; choose from {', '.join(WHAT)}")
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
