"""``jaxslam simulate SCENARIO.yaml -o MISSION.mcap [--seed N] [--duration S] [--truth TRUTH.npz]``.

Runs the surface-vessel simulator (:mod:`jaxslam.sim`) and writes the mission as a ROS 2 MCAP
(sensor_msgs/Imu, sensor_msgs/NavSatFix per antenna; with a ``sidescan`` section also side-scan
pings of the same motion, :func:`jaxslam.sonar.sim.mission_sidescan`). Deterministic: the same scenario and seed
give the same file. The file appears only when complete (temporary name, then rename).
"""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

__all__ = ["register", "run", "truth_arrays"]

log = logging.getLogger("jaxslam.simulate")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="simulate a survey mission and write it as ROS 2 MCAP",
        description=(
            "Simulate a surface-vessel survey (IMU and GNSS antennas with their noise and bias "
            "models) from a scenario file and write it as a ROS 2 MCAP mission."
        ),
    )
    p.add_argument("scenario", metavar="SCENARIO.yaml", help="scenario file (examples/survey_sim.yaml)")
    p.add_argument("-o", "--output", metavar="MISSION.mcap", required=True, help="MCAP file to write")
    p.add_argument(
        "--seed", type=int, default=None, help="random seed (default: the scenario's seed, else 0)"
    )
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="simulated time in seconds (default: the scenario's duration_s)",
    )
    p.add_argument(
        "--truth",
        metavar="TRUTH.npz",
        default=None,
        help="also write the true trajectory (stamp_ns, p_ned, v_ned, q_ned_frd, biases, origin_lla; "
        "sidescan_target_base_ned with a sidescan section)",
    )
    p.set_defaults(func=run)


def truth_arrays(mission_log) -> dict:
    """Arrays of the truth file: stamp_ns (N,) int64, origin_lla (3,), p_ned, v_ned (N, 3),
    q_ned_frd (N, 4) w,x,y,z, R_ned_frd (N, 3, 3), accel_bias, gyro_bias (N, 3)."""
    import jax
    import numpy as np

    from jaxslam.lie import so3

    tr = mission_log.truth
    if tr is None:
        raise ValueError("the simulator returned no truth")
    q = np.asarray(jax.jit(jax.vmap(so3.to_quat))(np.asarray(tr.R_ned_frd, dtype=np.float64)))
    origin = mission_log.origin_lla
    return {
        "stamp_ns": np.asarray(tr.stamp_ns, dtype=np.int64),
        "origin_lla": np.asarray(origin if origin is not None else np.full(3, np.nan)),
        "p_ned": np.asarray(tr.p_ned),
        "v_ned": np.asarray(tr.v_ned),
        "q_ned_frd": q,
        "R_ned_frd": np.asarray(tr.R_ned_frd),
        "accel_bias": np.asarray(tr.accel_bias),
        "gyro_bias": np.asarray(tr.gyro_bias),
    }


def run(args: argparse.Namespace) -> int:
    import io

    import numpy as np

    from jaxslam.io.atomic import atomic_path, atomic_write_bytes

    scenario_path = Path(args.scenario)
    out = Path(args.output)
    if not scenario_path.exists():
        raise FileNotFoundError(2, "scenario file not found", str(scenario_path))
    if out.is_dir():
        raise IsADirectoryError(21, "is a directory, expected an .mcap file name", str(out))
    if out.exists() and out.resolve() == scenario_path.resolve():
        raise FileExistsError(17, "output would overwrite the scenario file", str(out))

    from jaxslam.io.mcap_writer import write_mission_mcap
    from jaxslam.sim import ScenarioError, load_scenario, simulate

    scenario = load_scenario(os.fspath(scenario_path))
    if args.duration is not None:
        import dataclasses

        if not args.duration > 0.0:
            raise ScenarioError(f"--duration: must be > 0 s, got {args.duration!r}")
        scenario = dataclasses.replace(scenario, duration_s=float(args.duration))
    seed = args.seed
    if seed is None:
        seed = int(getattr(scenario, "seed", 0) or 0)
    result = simulate(scenario, seed)
    mission_log = result.log
    extra, sss = None, None
    if scenario.sidescan is not None:  # side-scan pings of the same motion, in the same file
        from jaxslam.sonar.io_mcap import write_sidescan_mcap
        from jaxslam.sonar.sim import mission_sidescan

        sss = mission_sidescan(result)
        extra = lambda w: write_sidescan_mcap(w, sss.pings, topic=scenario.sidescan.topic)  # noqa: E731

    out.parent.mkdir(parents=True, exist_ok=True)
    if args.truth:
        truth = truth_arrays(mission_log)
        if sss is not None:
            truth["sidescan_target_base_ned"] = sss.truth.target_base_ned
    with atomic_path(out) as tmp:
        write_mission_mcap(os.fspath(tmp), mission_log, extra=extra)
        if args.truth:  # inside: no truth file without its mission, and vice versa
            buf = io.BytesIO()
            np.savez(buf, **truth)
            Path(args.truth).parent.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(args.truth, buf.getvalue())
    dur = (mission_log.imu.stamp_ns[-1] - mission_log.imu.stamp_ns[0]) * 1e-9
    log.info(
        "wrote %s (%.0f s, %d IMU samples, GNSS %s; seed %d)",
        out,
        dur,
        mission_log.imu.n,
        ", ".join(f"{r} {g.n}" for r, g in mission_log.gnss.items())
        + ("" if sss is None else f", side-scan {sss.pings.n_pings} pings"),
        seed,
    )
    return 0
