"""Output writers of ``jaxslam reprocess``: estimates.npz, trajectory.csv, summary.json, report.png.

Every file is written atomically (:mod:`jaxslam.io.atomic`) and :func:`write_outputs` builds the
whole result folder as ``OUTDIR.partial-<pid>`` and renames it into place only when every file
is complete, so a crash or Ctrl-C never leaves half a result.

Schemas (README.md "Outputs"):

* ``estimates.npz`` -- arrays of :class:`jaxslam.solution.NavSolution` under their own names
  (``stamp_ns`` int64 (N,), ``origin_lla`` (3,), ``lla``, ``p_ned``, ``v_ned`` (N, 3),
  ``q_ned_frd`` (N, 4), ``accel_bias``, ``gyro_bias`` (N, 3), ``P`` (N, 15, 15)), the string
  ``error_state`` (= ``ERROR_STATE``), ``estimator``, ``loglik``, ``sensors`` (the sensor roles),
  and per sensor role ``<role>_stamp_ns``, ``<role>_innovation``, ``<role>_S``, ``<role>_nis``,
  ``<role>_accepted``, ``<role>_loglik``, ``<role>_dof``, ``<role>_topic``. No pickled objects:
  ``np.load(path)`` reads it without ``allow_pickle``.
* ``trajectory.csv`` -- one row per output epoch, columns :data:`CSV_COLUMNS`; angles in degrees,
  roll/pitch/yaw ZYX of ``R_ned_frd`` (ARCHITECTURE.md), yaw in (-180, 180].
* ``summary.json`` -- see :func:`summary_dict`.
"""

from __future__ import annotations

import io
import json
import math
import os
from pathlib import Path
from typing import Any, Mapping, Optional, Union

import numpy as np

from jaxslam.io.atomic import atomic_directory, atomic_write_bytes, atomic_write_text
from jaxslam.solution import ERROR_STATE, NavSolution

__all__ = [
    "CSV_COLUMNS",
    "OUTPUT_FILES",
    "SMOOTHED_FILES",
    "SHARE_FILES",
    "position_sigma_stats",
    "attitude_euler_deg",
    "euler_sigma_deg",
    "estimates_arrays",
    "write_estimates_npz",
    "trajectory_table",
    "write_trajectory_csv",
    "summary_dict",
    "write_summary_json",
    "is_output_dir",
    "write_outputs",
]

PathLike = Union[str, os.PathLike]

CSV_COLUMNS = (
    "time_s",  # stamp in seconds (exact decimal of stamp_ns)
    "stamp_ns",
    "lat_deg",
    "lon_deg",
    "height_m",  # WGS84 ellipsoidal height
    "north_m",
    "east_m",
    "down_m",  # w.r.t. origin_lla
    "vn_mps",
    "ve_mps",
    "vd_mps",
    "roll_deg",
    "pitch_deg",
    "yaw_deg",
    "sigma_north_m",
    "sigma_east_m",
    "sigma_down_m",
    "sigma_vn_mps",
    "sigma_ve_mps",
    "sigma_vd_mps",
    "sigma_roll_deg",
    "sigma_pitch_deg",
    "sigma_yaw_deg",
)

# printf formats of the numeric columns after time_s / stamp_ns: lat/lon 1e-10 deg (~10 um),
# lengths and speeds 10 um, angles 1e-6 deg, sigmas 7 significant digits.
_CSV_FMT = (
    ["%.10f", "%.10f", "%.5f"]
    + ["%.5f"] * 3
    + ["%.5f"] * 3
    + ["%.6f"] * 3
    + ["%.7g"] * 9
)

OUTPUT_FILES = ("estimates.npz", "trajectory.csv", "summary.json", "report.png", "config.yaml")
#: the files people open elsewhere, written with ``write_outputs(..., share=True)`` (batch mode
#: and ``reprocess --share``): Foxglove (nav_msgs/Odometry + sensor_msgs/NavSatFix MCAP), QGIS /
#: web maps (GeoJSON), a browser (self-contained HTML report)
SHARE_FILES = ("odometry.mcap", "track.geojson", "report.html")
#: written when the mission was smoothed (``write_outputs(..., smoothed=...)``)
SMOOTHED_FILES = ("estimates_smoothed.npz", "trajectory_smoothed.csv")

NIS_BAND_PROBABILITY = 0.95


# ----------------------------------------------------------------------------- attitude


def _euler_fns():
    import jax
    import jax.numpy as jnp

    from jaxslam.lie import euler, so3

    def rpy(q):
        return euler.quat_to_euler(q)

    def sigma(q, P_att):
        # R_true = Exp(dtheta) R_est (NED attitude error, left perturbation): the Euler
        # covariance to first order is J P_att J^T with J = d euler(Exp(d) R) / d d at d = 0.
        R = so3.from_quat(q)
        J = jax.jacfwd(lambda d: euler.matrix_to_euler(so3.exp(d) @ R))(jnp.zeros(3, R.dtype))
        C = J @ P_att @ J.T
        return jnp.sqrt(jnp.maximum(jnp.diagonal(C), 0.0))

    from jaxslam import exported

    return exported.jit(jax.vmap(rpy), "rows_euler"), exported.jit(jax.vmap(sigma), "rows_euler_sigma")


_EULER_FNS = None


def _fns():
    global _EULER_FNS
    if _EULER_FNS is None:
        _EULER_FNS = _euler_fns()
    return _EULER_FNS


_CHUNK = 2048  # rows per compiled call: one compilation serves missions of every length


def _chunked(fn, *arrays: np.ndarray) -> np.ndarray:
    """``fn`` over the leading axis in fixed-size chunks (the last one padded by repeating its
    first row), so the jitted ``fn`` compiles once whatever N is."""
    n = arrays[0].shape[0]
    out = []
    for s in range(0, n, _CHUNK):
        part = [a[s : s + _CHUNK] for a in arrays]
        m = part[0].shape[0]
        if m < _CHUNK:
            part = [np.concatenate([a, np.repeat(a[:1], _CHUNK - m, axis=0)]) for a in part]
        out.append(np.asarray(fn(*part))[:m])
    return np.concatenate(out) if out else np.zeros((0, 3))


def attitude_euler_deg(q_ned_frd: np.ndarray) -> np.ndarray:
    """(N, 4) w,x,y,z quaternions (FRD -> NED) -> (N, 3) roll, pitch, yaw in degrees (ZYX)."""
    q = np.asarray(q_ned_frd, dtype=np.float64)
    if q.shape[0] == 0:
        return np.zeros((0, 3))
    return np.degrees(_chunked(_fns()[0], q))


def euler_sigma_deg(q_ned_frd: np.ndarray, P_att: np.ndarray) -> np.ndarray:
    """1-sigma of roll, pitch, yaw (deg) from the NED attitude-error covariance.

    q_ned_frd: (N, 4); P_att: (N, 3, 3) rad^2, covariance of ``dtheta`` in
    ``R_true = Exp(dtheta) R_est``. Returns (N, 3): ``sqrt(diag(J P J^T))`` with ``J`` the
    Jacobian of the ZYX Euler map (``jax.jacfwd``); infinite near gimbal lock, as it should be."""
    q = np.asarray(q_ned_frd, dtype=np.float64)
    if q.shape[0] == 0:
        return np.zeros((0, 3))
    return np.degrees(_chunked(_fns()[1], q, np.asarray(P_att, dtype=np.float64)))


# ----------------------------------------------------------------------------- npz


def _check(sol: NavSolution) -> int:
    n = int(np.shape(sol.stamp_ns)[0])
    shapes = {
        "stamp_ns": (n,),
        "origin_lla": (3,),
        "lla": (n, 3),
        "p_ned": (n, 3),
        "v_ned": (n, 3),
        "q_ned_frd": (n, 4),
        "accel_bias": (n, 3),
        "gyro_bias": (n, 3),
        "P": (n, 15, 15),
    }
    for name, shape in shapes.items():
        got = np.shape(getattr(sol, name))
        if got != shape:
            raise ValueError(f"NavSolution.{name} has shape {got}, expected {shape}")
    return n


def estimates_arrays(sol: NavSolution) -> dict[str, np.ndarray]:
    """The arrays of ``estimates.npz`` (module docstring), by name."""
    _check(sol)
    out: dict[str, np.ndarray] = {
        "stamp_ns": np.asarray(sol.stamp_ns, dtype=np.int64),
        "origin_lla": np.asarray(sol.origin_lla, dtype=np.float64),
    }
    for name in ("lla", "p_ned", "v_ned", "q_ned_frd", "accel_bias", "gyro_bias", "P"):
        out[name] = np.asarray(getattr(sol, name), dtype=np.float64)
    out["error_state"] = np.array(ERROR_STATE)
    out["estimator"] = np.array(str(sol.estimator))
    out["loglik"] = np.array(float(sol.loglik))
    roles = sorted(sol.sensors)
    out["sensors"] = np.array(roles, dtype=str) if roles else np.zeros((0,), dtype="<U1")
    for role in roles:
        d = sol.sensors[role]
        out[f"{role}_stamp_ns"] = np.asarray(d.stamp_ns, dtype=np.int64)
        out[f"{role}_innovation"] = np.asarray(d.innovation, dtype=np.float64)
        out[f"{role}_S"] = np.asarray(d.S, dtype=np.float64)
        out[f"{role}_nis"] = np.asarray(d.nis, dtype=np.float64)
        out[f"{role}_accepted"] = np.asarray(d.accepted, dtype=bool)
        out[f"{role}_loglik"] = np.asarray(d.loglik, dtype=np.float64)
        out[f"{role}_dof"] = np.array(int(d.dof), dtype=np.int64)
        out[f"{role}_topic"] = np.array(str(d.topic))
    return out


def write_estimates_npz(path: PathLike, sol: NavSolution) -> None:
    """Write ``estimates.npz`` atomically (uncompressed: fast to write and to memory-map)."""
    buf = io.BytesIO()
    np.savez(buf, **estimates_arrays(sol))
    atomic_write_bytes(path, buf.getvalue())


# ----------------------------------------------------------------------------- csv


def _stamp_seconds_text(stamp_ns: np.ndarray) -> list[str]:
    """Exact decimal seconds of int64 nanosecond stamps (float64 would lose the nanoseconds)."""
    out = []
    for s in np.asarray(stamp_ns, dtype=np.int64).tolist():
        sign = "-" if s < 0 else ""
        sec, ns = divmod(abs(s), 1_000_000_000)
        out.append(f"{sign}{sec}.{ns:09d}")
    return out


def trajectory_table(sol: NavSolution) -> np.ndarray:
    """(N, 21) float64 of the numeric CSV columns after ``time_s`` and ``stamp_ns``
    (``CSV_COLUMNS[2:]``): lla, NED position, velocity, Euler (deg), then the 1-sigma columns."""
    n = _check(sol)
    P = np.asarray(sol.P, dtype=np.float64)
    diag = np.diagonal(P, axis1=1, axis2=2) if n else np.zeros((0, 15))
    sig_pv = np.sqrt(np.maximum(diag[:, 0:6], 0.0))
    rpy = attitude_euler_deg(sol.q_ned_frd)
    sig_rpy = euler_sigma_deg(sol.q_ned_frd, P[:, 6:9, 6:9])
    return np.concatenate(
        [
            np.asarray(sol.lla, dtype=np.float64),
            np.asarray(sol.p_ned, dtype=np.float64),
            np.asarray(sol.v_ned, dtype=np.float64),
            rpy,
            sig_pv,
            sig_rpy,
        ],
        axis=1,
    )


def trajectory_csv_text(sol: NavSolution) -> str:
    """The text of ``trajectory.csv``: header row ``CSV_COLUMNS``, then one row per epoch."""
    table = trajectory_table(sol)
    row_fmt = ",".join(_CSV_FMT)
    lines = [",".join(CSV_COLUMNS)]
    stamps = np.asarray(sol.stamp_ns, dtype=np.int64).tolist()
    for t, s, row in zip(_stamp_seconds_text(sol.stamp_ns), stamps, table.tolist()):
        lines.append(f"{t},{s}," + row_fmt % tuple(row))
    return "\n".join(lines) + "\n"


def write_trajectory_csv(path: PathLike, sol: NavSolution) -> None:
    """Write ``trajectory.csv`` atomically."""
    atomic_write_text(path, trajectory_csv_text(sol))


# ----------------------------------------------------------------------------- summary


def _json_safe(x: Any) -> Any:
    """Plain JSON: numpy scalars to Python, NaN / inf to null (strict JSON has neither)."""
    if isinstance(x, Mapping):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return _json_safe(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        v = float(x)
        return v if math.isfinite(v) else None
    return x


# How the per-topic counts of the reader (jaxslam.io.mcap_reader) and the pipeline are grouped
# in summary.json: skips by reason, repairs by kind; every other count is kept under its name.
_SKIP_KEYS = {
    "skipped_no_fix": "no_fix",  # NavSatFix status NO_FIX
    "before_alignment": "before_alignment",  # IMU samples before the initial alignment
    "outside_imu_span": "outside_imu_span",  # fixes before the first / after the last IMU stamp
}
_REPAIR_KEYS = ("duplicates_dropped", "reordered", "orientation_invalid")


def _split_counts(counts: Mapping[str, Any]) -> tuple[dict, dict, dict]:
    """(plain counts, skipped by reason, repairs by kind) of one topic's counts."""
    plain, skipped, repairs = {}, {}, {}
    for k, v in counts.items():
        if k in _SKIP_KEYS:
            skipped[_SKIP_KEYS[k]] = int(v)
        elif k.startswith("skipped_"):
            skipped[k[len("skipped_") :]] = int(v)
        elif k in _REPAIR_KEYS:
            repairs[k] = int(v)
        else:
            plain[k] = _json_safe(v)
    return plain, skipped, repairs


def position_sigma_stats(P: np.ndarray) -> dict:
    """Statistics of the position 1-sigma over the epochs of ``P`` (N, 15, 15):
    ``horizontal`` = ``sqrt(P_nn + P_ee)`` and ``vertical`` = ``sqrt(P_dd)`` (m), each with
    ``median``, ``p95``, ``max`` and ``final`` (last epoch); None entries when N = 0."""
    P = np.asarray(P, dtype=np.float64)
    out = {}
    if P.shape[0]:
        h = np.sqrt(np.maximum(P[:, 0, 0] + P[:, 1, 1], 0.0))
        v = np.sqrt(np.maximum(P[:, 2, 2], 0.0))
    else:
        h = v = np.zeros(0)
    for name, x in (("horizontal", h), ("vertical", v)):
        if x.size == 0:
            out[name] = {"median": None, "p95": None, "max": None, "final": None}
            continue
        out[name] = {
            "median": float(np.median(x)),
            "p95": float(np.percentile(x, 95.0)),
            "max": float(np.max(x)),
            "final": float(x[-1]),
        }
    return out


def summary_dict(
    sol: NavSolution,
    *,
    mission: Optional[PathLike] = None,
    seconds: Optional[float] = None,
    config_path: Optional[PathLike] = None,
    timings: Optional[Mapping[str, float]] = None,
    imu_topic: Optional[str] = None,
    gnss_topics: Optional[Mapping[str, str]] = None,
) -> dict:
    """The content of ``summary.json`` (strict JSON: NaN / inf become null).

    * ``jaxslam_version``, ``filter`` (the estimator), ``mission``, ``config`` (paths as given);
    * ``epochs``, ``start_stamp_ns``, ``end_stamp_ns``, ``duration_s``, ``origin_lla``;
    * ``imu``: ``topic``, ``samples_read``, ``samples_used`` (propagated), ``samples_skipped``
      (by reason in ``skipped``), ``repairs``;
    * ``gnss``: per antenna role (``primary``, ``secondary``) ``topic``, ``fixes_read``,
      ``fixes_used`` (accepted updates), ``fixes_rejected`` (chi-square gate), ``fixes_skipped``
      with ``skipped`` by reason (``no_fix``, ``outside_imu_span``), ``repairs``;
    * ``topics``: every count of the reader and the pipeline per topic, skips grouped under
      ``skipped`` and repairs (``duplicates_dropped``, ``reordered``, ``orientation_invalid``)
      under ``repairs``; ``repairs`` (topic -> kind -> count, the non-zero ones) and
      ``repairs_total``;
    * ``sensors``: per measurement stream (thesis 5.7) ``topic``, ``dof``, ``updates_attempted``,
      ``updates_used``, ``updates_rejected``, ``mean_nis`` (accepted updates), ``nis_band_95``
      (two-sided 95% chi-square band of one NIS value), ``fraction_in_95_band``, ``loglik``;
    * ``loglik``: total innovation log-likelihood of the accepted updates;
    * ``position_sigma_m``: :func:`position_sigma_stats` of ``P``;
    * ``seconds``: wall clock of the whole run; ``timings``: per stage (read, filter, write;
      with ``write_outputs(share=True)`` also ``report_html``, the HTML report drawn after the
      summary).

    imu_topic: the IMU topic; when None, the one topic of ``sol.counts`` that no sensor uses.
    gnss_topics: antenna role -> topic of the mission (``MissionLog.gnss``); when None, the
        antennas of the position streams ``gnss_<role>`` of ``sol.sensors``. In heading mode the
        secondary's fixes count as used / rejected by the ``gnss_heading`` updates.
    """
    from jaxslam import __version__

    n = _check(sol)
    stamps = np.asarray(sol.stamp_ns, dtype=np.int64)

    sensors = {}
    for role in sorted(sol.sensors):
        d = sol.sensors[role]
        s = d.summary(NIS_BAND_PROBABILITY)
        s["nis_band_95"] = list(d.nis_band(NIS_BAND_PROBABILITY))
        sensors[role] = s

    topics: dict[str, dict] = {}
    for topic, counts in (sol.counts or {}).items():
        plain, skipped, rep = _split_counts(counts)
        topics[topic] = {**plain, "skipped": skipped, "repairs": rep}
    repairs = {}  # only the repairs that happened
    for topic, e in topics.items():
        done = {k: v for k, v in e["repairs"].items() if v}
        if done:
            repairs[topic] = done

    def stream(topic: str) -> dict:
        return topics.get(topic, {"skipped": {}, "repairs": {}})

    if gnss_topics is None:  # antennas from the position streams
        gnss_topics = {
            role[len("gnss_") :]: d.topic
            for role, d in sorted(sol.sensors.items())
            if role.startswith("gnss_") and role != "gnss_heading"
        }
    gnss = {}
    for ant, topic in gnss_topics.items():
        t = stream(topic)
        d = sol.sensors.get(f"gnss_{ant}")
        if d is None and ant == "secondary":  # heading mode: its fixes feed the heading updates
            d = sol.sensors.get("gnss_heading")
        if d is not None:
            acc = np.asarray(d.accepted, dtype=bool)
            used, rejected = int(acc.sum()), int((~acc).sum())
        else:
            used, rejected = t.get("used"), t.get("rejected_gate", 0)
        gnss[ant] = {
            "topic": topic,
            "fixes_read": t.get("read"),
            "fixes_used": used,
            "fixes_rejected": rejected,
            "fixes_skipped": int(sum(t["skipped"].values())),
            "skipped": dict(t["skipped"]),
            "repairs": dict(t["repairs"]),
        }

    if imu_topic is None:
        sensor_topics = {d.topic for d in sol.sensors.values()}
        rest = [t for t in topics if t not in sensor_topics]
        imu_topic = rest[0] if len(rest) == 1 else None
    imu = None
    if imu_topic is not None:
        t = stream(imu_topic)
        imu = {
            "topic": imu_topic,
            "samples_read": t.get("read"),
            "samples_used": t.get("used"),
            "samples_skipped": int(sum(t["skipped"].values())),
            "skipped": dict(t["skipped"]),
            "repairs": dict(t["repairs"]),
        }

    summary = {
        "jaxslam_version": __version__,
        "filter": str(sol.estimator),
        "mission": None if mission is None else str(mission),
        "config": None if config_path is None else str(config_path),
        "epochs": n,
        "start_stamp_ns": int(stamps[0]) if n else None,
        "end_stamp_ns": int(stamps[-1]) if n else None,
        "duration_s": float((stamps[-1] - stamps[0]) * 1e-9) if n else 0.0,
        "origin_lla": np.asarray(sol.origin_lla, dtype=np.float64).tolist(),
        "imu": imu,
        "gnss": gnss,
        "topics": topics,
        "repairs": repairs,
        "repairs_total": int(sum(sum(r.values()) for r in repairs.values())),
        "sensors": sensors,
        "loglik": float(sol.loglik),
        "position_sigma_m": position_sigma_stats(sol.P),
        "seconds": None if seconds is None else float(seconds),
        "timings": dict(timings or {}),
    }
    return _json_safe(summary)


def write_summary_json(path: PathLike, summary: Mapping) -> None:
    """Write ``summary.json`` atomically (strict JSON, indented)."""
    text = json.dumps(_json_safe(summary), indent=2, allow_nan=False)
    atomic_write_text(path, text + "\n")


# ----------------------------------------------------------------------------- folder


def is_output_dir(path: PathLike) -> bool:
    """True if ``path`` may be replaced by a new result: empty, or a previous jaxslam result
    (it holds a ``summary.json`` with a ``jaxslam_version``)."""
    p = Path(path)
    try:
        entries = list(p.iterdir())
    except OSError:
        return False
    if not entries:
        return True
    try:
        data = json.loads((p / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and "jaxslam_version" in data


def write_outputs(
    outdir: PathLike,
    sol: NavSolution,
    *,
    mission: Optional[PathLike] = None,
    seconds_start: Optional[float] = None,
    config=None,
    config_path: Optional[PathLike] = None,
    timings: Optional[Mapping[str, float]] = None,
    imu_topic: Optional[str] = None,
    gnss_topics: Optional[Mapping[str, str]] = None,
    report: bool = True,
    share: bool = False,
    title: Optional[str] = None,
    smoothed=None,
    sonar_outputs=None,
) -> dict:
    """Write the result folder ``outdir`` atomically; returns the summary written.

    sonar_outputs: optional callable ``f(folder) -> dict`` writing the side-scan products into
    the (temporary) result folder (:func:`jaxslam.sonar.mission.write_sonar_outputs`); its dict
    becomes ``summary["sonar"]``.

    smoothed: a :class:`jaxslam.smoother.mission.SmootherResult`; adds
    estimates_smoothed.npz and trajectory_smoothed.csv (same schemas, at the keyframe stamps,
    ``P`` from the marginals), ``summary["smoother"]`` and the smoother in report.png.

    Files: estimates.npz, trajectory.csv, report.png (``report=True``), config.yaml (the
    effective configuration, when ``config`` is given), with ``share=True`` also
    :data:`SHARE_FILES` (odometry.mcap: :func:`jaxslam.io.mcap_writer.write_odometry_mcap`;
    track.geojson: :mod:`jaxslam.io.geojson`; report.html: :mod:`jaxslam.report.html`, titled
    ``title``), and summary.json (last). An existing
    ``outdir`` is replaced only when it is a previous result or empty (``is_output_dir``), and
    only once the new folder is complete.

    seconds_start: ``time.perf_counter()`` at the start of the run; ``summary["seconds"]`` is the
        wall time from then until the summary is written (reading, filtering and writing)."""
    import time

    timings = dict(timings or {})
    with atomic_directory(outdir, may_replace=is_output_dir) as tmp:
        t0 = time.perf_counter()
        write_estimates_npz(tmp / "estimates.npz", sol)
        write_trajectory_csv(tmp / "trajectory.csv", sol)
        if smoothed is not None:
            write_estimates_npz(tmp / "estimates_smoothed.npz", smoothed.solution)
            write_trajectory_csv(tmp / "trajectory_smoothed.csv", smoothed.solution)
        if config is not None:
            from jaxslam.io.config_file import save_config

            save_config(config, tmp / "config.yaml")
        if report:
            from jaxslam.report import write_report

            write_report(
                tmp / "report.png", sol, smoothed=None if smoothed is None else smoothed.solution
            )
        if share:
            from jaxslam.io.geojson import write_track_geojson
            from jaxslam.io.mcap_writer import write_odometry_mcap

            write_odometry_mcap(
                tmp / "odometry.mcap", sol.stamp_ns, sol.p_ned, sol.v_ned, sol.q_ned_frd, sol.P,
                sol.origin_lla, sol.lla,
            )
            write_track_geojson(tmp / "track.geojson", sol, None if mission is None else str(mission))
        sonar_summary = None
        if sonar_outputs is not None:
            t1 = time.perf_counter()
            sonar_summary = sonar_outputs(tmp)
            timings["sonar_outputs"] = time.perf_counter() - t1
        timings["write"] = time.perf_counter() - t0
        seconds = None if seconds_start is None else time.perf_counter() - seconds_start
        summary = summary_dict(
            sol,
            mission=mission,
            seconds=seconds,
            config_path=config_path,
            timings=timings,
            imu_topic=imu_topic,
            gnss_topics=gnss_topics,
        )
        if smoothed is not None:
            summary["smoother"] = {
                "keyframes": smoothed.n_keyframes,
                "initial_cost": smoothed.initial_cost,
                "final_cost": smoothed.cost,
                "iterations": smoothed.iterations,
                "result": smoothed.result,
                "seconds": smoothed.seconds,
                "mode": "batch" if smoothed.windows is None else "fixed_lag",
                "windows": smoothed.windows,
            }
        if sonar_summary is not None:
            summary["sonar"] = sonar_summary
        if share:
            from jaxslam.report.html import write_html_report

            t1 = time.perf_counter()
            write_html_report(tmp / "report.html", sol, summary, title=title)
            summary["timings"]["report_html"] = time.perf_counter() - t1
            if seconds_start is not None:
                summary["seconds"] = time.perf_counter() - seconds_start
        write_summary_json(tmp / "summary.json", summary)
    return summary
