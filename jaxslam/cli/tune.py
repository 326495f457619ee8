"""``jaxslam tune MISSION.mcap [MORE.mcap ...] --config INITIAL.yaml -o TUNED.yaml
[--filter eskf|ukfm] [--objective nll|nis] [--fit KEY,KEY...] [--method NAME]``.

Fits the noise parameters (default: IMU noise densities and random walks, GNSS sigmas per
antenna; calibration values stay as given) to the logs and writes TUNED.yaml (the configuration
schema with fitted values) plus ``tuning_report.json`` / ``tuning_report.png`` beside it. Every
file is written atomically and only after the fit finished: Ctrl-C leaves no partial output.
"""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

__all__ = ["register", "run", "add_common_arguments", "read_logs", "write_results"]

log = logging.getLogger("jaxslam.tune")


def add_common_arguments(p: argparse.ArgumentParser, out_help: str) -> None:
    p.add_argument("missions", metavar="MISSION.mcap", nargs="+", help="mission logs (ROS 2 MCAP)")
    p.add_argument("-c", "--config", metavar="CFG.yaml", help="initial configuration (defaults without it)")
    p.add_argument("-o", "--output", metavar="OUT.yaml", required=True, help=out_help)
    p.add_argument("--filter", choices=("eskf", "ukfm"), default="eskf", help="filter (default: eskf)")
    p.add_argument(
        "--method", default=None,
        choices=("scoring", "lm", "bfgs", "lbfgsb", "adam", "lbfgs", "newton", "nelder-mead"),
        help=(
            "optimiser (default: Fisher scoring for --objective nll, optimistix BFGS for nis; "
            "lm: Levenberg-Marquardt on the NIS residuals)"
        ),
    )
    p.add_argument("--maxiter", type=int, default=200, help="iteration limit (default 200)")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "tune",
        help="fit IMU and GNSS noise parameters to logged missions",
        description=(
            "Fit noise parameters to one or more missions by maximising the filter's innovation "
            "likelihood (or NIS consistency) and write the tuned configuration plus "
            "tuning_report.json / tuning_report.png beside it."
        ),
    )
    add_common_arguments(p, "tuned configuration to write")
    p.add_argument("--objective", choices=("nll", "nis"), default="nll", help="objective (default nll)")
    p.add_argument(
        "--fit", metavar="KEY,KEY...", default=None,
        help="configuration keys to fit (default: IMU densities/random walks and GNSS sigmas)",
    )
    p.set_defaults(func=run)


def read_logs(args, cfg):
    import dataclasses

    from jaxslam.io.mcap_reader import read_mission

    out = Path(args.output)
    if out.exists() and out.is_dir():
        raise IsADirectoryError(21, "output is a directory", str(out))
    if not out.parent.resolve().is_dir():
        raise FileNotFoundError(2, "output folder does not exist", str(out.parent))
    topics = dataclasses.asdict(cfg.topics)
    if cfg.gnss.secondary is None:
        topics["gnss_secondary"] = None
    logs = []
    for m in args.missions:
        if not Path(m).exists():
            raise FileNotFoundError(2, "mission file not found", m)
        logs.append(read_mission(os.fspath(m), topics))
        log.info("%s: %d IMU samples", m, logs[-1].imu.n)
    return logs


def write_results(args, cfg, result, header: str, with_sigma: bool) -> None:
    """TUNED.yaml (+ ``*_sigma`` keys if the schema accepts them), tuning_report.json/png; on
    any failure or interrupt the files already written are removed."""
    from jaxslam.config import ConfigError, config_from_dict, config_to_dict
    from jaxslam.io.atomic import atomic_write_text
    from jaxslam.io.config_file import dump_yaml
    from jaxslam.tuning import report

    out = Path(args.output)
    data = config_to_dict(result.config)
    lines = [header]
    sig = report.sigma_keys(result) if with_sigma else {}
    if sig:
        trial = _with_sigma(data, sig)
        try:
            config_from_dict(trial)
            data = trial
        except ConfigError:  # the schema has no *_sigma keys yet: record them as comments
            lines += [f"{k}: {v}" for k, v in sig.items()]
    js, png = out.parent / "tuning_report.json", out.parent / "tuning_report.png"
    written = []
    try:
        report.write_report(result, js, png, missions=[os.fspath(m) for m in args.missions])
        written += [png, js]
        atomic_write_text(out, dump_yaml(data, "\n".join(lines)))
    except BaseException:
        for p in written:
            p.unlink(missing_ok=True)
        raise


def _with_sigma(data: dict, sig: dict) -> dict:
    import copy

    d = copy.deepcopy(data)
    for key, v in sig.items():
        parts = key.split(".")
        node = d
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = v
    return d


def _summary(result) -> None:
    for lab, a, b, s in zip(result.labels, result.initial, result.fitted, result.sigma):
        log.info("  %-40s %.6g -> %.6g (1-sigma %.2g)", lab, a, b, s)
    for name, d in result.nis_after.items():
        log.info("  %s mean NIS %.3f (dof %d, 95%% band %.3f..%.3f)", name, d["mean_nis"], d["dof"], *d["band95"])
    if not result.opt.converged:
        log.warning("the optimiser did NOT converge: %s", result.opt.message)
    if result.uncertainty is not None and result.uncertainty.warning:
        log.warning("%s", result.uncertainty.warning)


def run(args: argparse.Namespace) -> int:
    from jaxslam.config import Config, ConfigError
    from jaxslam.io.config_file import load_config
    from jaxslam.tuning.optimize import fit
    from jaxslam.tuning.params import noise_keys

    if args.method == "lm" and args.objective != "nis":
        raise ConfigError("--method lm needs --objective nis (Levenberg-Marquardt on the NIS residuals)")
    if args.method == "scoring" and args.objective != "nll":
        raise ConfigError("--method scoring needs --objective nll (Fisher scoring of the likelihood)")
    cfg = load_config(args.config) if args.config else Config()
    keys = tuple(k.strip() for k in args.fit.split(",") if k.strip()) if args.fit else noise_keys(cfg)
    logs = read_logs(args, cfg)
    log.info("tuning %d parameter block(s) on %d mission(s) with %s/%s", len(keys), len(logs), args.filter, args.method)
    result = fit(
        logs, cfg, keys, filter_type=args.filter, objective=args.objective, method=args.method,
        maxiter=args.maxiter,
    )
    _summary(result)
    write_results(args, cfg, result, "jaxslam tune: fitted configuration (see tuning_report.json)", False)
    log.info("wrote %s (%.1f s)", args.output, result.seconds)
    return 0
