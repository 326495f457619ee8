"""Reprocess many missions: one result folder each, in a local process pool or on Ray.

``run_batch(missions, outdir, cfg)`` writes ``OUTDIR/<name>/`` (the single-mission outputs of
:func:`jaxslam.io.outputs.write_outputs` plus :data:`~jaxslam.io.outputs.SHARE_FILES`) for every
mission and ``OUTDIR/index.{json,csv,html}`` (:mod:`jaxslam.batch.index`), rewritten atomically
after every finished mission, so an interrupted batch leaves a valid index of what is done.

* **Isolation**: a mission that fails (bad file, no alignment, any exception, even a worker
  process that dies) is recorded with status ``failed`` and its one-line error; the others go on.
* **Atomicity**: each mission folder is built as ``<name>.partial-<pid>`` and renamed into place
  only when complete (:mod:`jaxslam.io.atomic`); a killed run never leaves a folder that looks
  done.
* **Resume**: a mission whose folder holds a complete result (``summary.json``) of the same
  mission file and the same effective configuration (``config.yaml`` loads to an equal
  :class:`~jaxslam.config.Config`) is skipped (status ``ok``, ``skipped: true``) unless
  ``force``.
* **Determinism**: a task carries only the mission path, the configuration and output options
  (no arrays); every mission is computed by the same code on the CPU in a fresh process state,
  so the estimates are bit-identical with 1 worker (in the calling process), N spawned worker
  processes and Ray workers. Worker processes are forked from the driver when that is safe (no
  JAX backend initialised and no other thread running in it, as in ``jaxslam reprocess``:
  :func:`worker_start_method`), which saves each worker the interpreter start-up and the imports
  (~1-2 s of a batch's critical path); else they are started with ``spawn`` (a process that has
  run JAX computations is not fork-safe).
* **Compile once**: every worker enables JAX's persistent compilation cache
  (:func:`enable_compilation_cache`, default folder :func:`default_cache_dir`); with the
  pipeline's fixed chunk shapes a mission of any length reuses the compiled chunk, and a new
  worker process loads it from the cache instead of compiling. Beside it (``<cache>/exported``)
  :mod:`jaxslam.exported` keeps the traced computations of the big functions (filter engine,
  smoother linearisation and preintegration), which a new worker loads instead of tracing.
* **No oversubscription**: workers get native thread pools (BLAS, OpenMP) of
  ``cpus // workers`` threads each unless the environment sets them (:func:`worker_thread_env`;
  a forked worker also resizes the pools of the libraries the driver had loaded already, with
  ``threadpoolctl``).

Ray (optional extra ``jaxslam[ray]``): ``ray="auto"`` starts a private local runtime with
``num_cpus=workers`` and its temporary files under ``/tmp/jaxslam-ray-<uid>`` (never the home
folder), shut down at the end; any other string is the address of a running cluster to join
(``ray.init(address=...)``; its workers need jaxslam installed). JAX is imported only inside the
tasks, which run it on the CPU (``JAX_PLATFORMS=cpu`` unless the driver's environment sets it):
that is what makes Ray results bit-identical to local ones. Start the Ray driver in a process
that has not run JAX computations yet (``jaxslam reprocess`` does so): Ray forks helper processes
while starting, and JAX warns that forking a process with initialised JAX may deadlock.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import logging
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

from jaxslam.batch.jit_memory import release_compiled

__all__ = [
    "MissionTask",
    "BatchResult",
    "mission_names",
    "default_cache_dir",
    "enable_compilation_cache",
    "read_log",
    "reprocess_mission",
    "process_task",
    "is_done",
    "run_batch",
    "worker_thread_env",
]

log = logging.getLogger("jaxslam.batch")


# ----------------------------------------------------------------------------- helpers


def default_cache_dir() -> Path:
    """JAX compilation cache folder: ``$JAXSLAM_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/jaxslam/jax`` (``~/.cache/jaxslam/jax``)."""
    env = os.environ.get("JAXSLAM_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jaxslam" / "jax"


def enable_compilation_cache(cache_dir: Optional[os.PathLike | str]) -> None:
    """Turn on JAX's persistent compilation cache in ``cache_dir`` (None: leave it off).

    Every compiled executable is stored (no minimum compile time or size), keyed by JAX on the
    computation, the JAX / XLA versions and the device, so a stale entry is never used. Call
    before the first compilation of the process."""
    if cache_dir is None:
        return
    import jax

    from jaxslam import exported

    Path(cache_dir).mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", os.fspath(cache_dir))
    # the traced computations of the big top-level functions beside it (a worker's first
    # mission skips tracing and lowering them; see jaxslam.exported)
    exported.enable(Path(cache_dir) / "exported")
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


_CACHE_KEYS = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
               "jax_persistent_cache_min_entry_size_bytes")


@contextlib.contextmanager
def compilation_cache(cache_dir: Optional[os.PathLike | str]):
    """:func:`enable_compilation_cache` for the duration of the block, then the previous settings
    back and JAX's cache state reset: missions reprocessed *in this process* (one worker) use
    the cache without every later compilation of the process (the caller's own work, a test
    suite) being written to that folder."""
    if cache_dir is None:
        yield
        return
    import jax
    from jax._src import compilation_cache as _cc  # reset_cache: no public equivalent

    from jaxslam import exported

    prev = {k: getattr(jax.config, k) for k in _CACHE_KEYS}
    if prev["jax_compilation_cache_dir"] == os.fspath(cache_dir):  # already on (a worker process)
        yield
        return
    prev_store = exported.store_dir()
    _cc.reset_cache()
    enable_compilation_cache(cache_dir)
    try:
        yield
    finally:
        for k, v in prev.items():
            jax.config.update(k, v)
        exported.enable(prev_store)
        _cc.reset_cache()


def mission_names(missions: Sequence[os.PathLike | str]) -> list[str]:
    """Folder name per mission: the file stem (a rosbag2 folder's name), made unique in the given
    order by appending ``-2``, ``-3``, ... to repeats."""
    names, seen = [], {}
    for m in missions:
        p = Path(m)
        base = p.name if p.is_dir() else p.stem
        base = base or "mission"
        k = seen.get(base, 0) + 1
        seen[base] = k
        names.append(base if k == 1 else f"{base}-{k}")
    # a generated "x-2" could collide with a real stem "x-2": extend until unique
    out, used = [], set()
    for n in names:
        cand, i = n, 2
        while cand in used:
            cand, i = f"{n}-{i}", i + 1
        used.add(cand)
        out.append(cand)
    return out


#: largest forward step of the IMU header stamps bridged by dead reckoning (one strapdown step
#: over the gap with the sample's mean rates); a longer step is a clock jump or a hole in the log
#: and an InputError (kind "time"): integrating over it would make the solution meaningless.
MAX_IMU_GAP_S = 1.0
#: a step of more than this many median intervals counts as a gap (``gaps`` in the counts)
GAP_FACTOR = 1.5


def check_gaps(mlog, max_imu_gap_s: float = MAX_IMU_GAP_S) -> None:
    """Count forward gaps in the stamps of every topic of ``mlog`` (in place, in
    ``mlog.counts[topic]``: ``gaps`` = steps longer than ``GAP_FACTOR`` median steps,
    ``max_gap_s`` = longest step, s) and raise :class:`InputError` (kind ``time``) when an IMU
    step exceeds ``max_imu_gap_s``. GNSS gaps (dropouts) are only counted: the filter coasts on
    the IMU and the chi-square gate checks the first fixes after the gap."""
    import numpy as np

    from jaxslam.io.errors import InputError

    streams = [(mlog.imu.topic, mlog.imu.stamp_ns, True)]
    streams += [(fx.topic, fx.stamp_ns, False) for fx in mlog.gnss.values()]
    for topic, stamps, is_imu in streams:
        d = np.diff(np.asarray(stamps, dtype=np.int64))
        c = mlog.counts.setdefault(topic, {})
        if d.size == 0:
            c["gaps"], c["max_gap_s"] = 0, 0.0
            continue
        med = float(np.median(d))
        c["gaps"] = int((d > GAP_FACTOR * med).sum())
        c["max_gap_s"] = float(d.max()) * 1e-9
        if is_imu and d.max() * 1e-9 > max_imu_gap_s:
            i = int(np.argmax(d > max_imu_gap_s * 1e9))
            raise InputError(
                f"header stamps jump forward by {d[i] * 1e-9:.3f} s (clock jump or a hole in the "
                f"log; at most {max_imu_gap_s:g} s of IMU gap is bridged)",
                file=mlog.source, topic=topic, field="header.stamp", stamp_ns=int(stamps[i + 1]),
                kind="time",
            )


class SegmentGaps:
    """:func:`check_gaps` over a log read in segments: each segment's stamps are checked with
    the last stamp of the previous one in front (a clock jump between segments raises too);
    ``gaps`` add up, ``max_gap_s`` is the largest over the segments (medians per segment).
    :meth:`apply` writes them into the whole log's counts."""

    def __init__(self, max_imu_gap_s: float = MAX_IMU_GAP_S):
        self.max_imu_gap_s = max_imu_gap_s
        self.last: dict = {}
        self.stats: dict = {}

    def check(self, seg) -> None:
        import numpy as np

        from jaxslam.measurements import ImuSamples, MissionLog

        def ext(topic, stamps):
            prev = self.last.get(topic)
            s = np.asarray(stamps, np.int64)
            if s.size:
                self.last[topic] = int(s[-1])
            return s if prev is None else np.concatenate([[prev], s])

        t_imu = ext(seg.imu.topic, seg.imu.stamp_ns)
        z = np.zeros((t_imu.size, 3))
        gnss = {r: _StampsOnly(fx.topic, ext(fx.topic, fx.stamp_ns)) for r, fx in seg.gnss.items()}
        stand_in = MissionLog(source=seg.source, imu=ImuSamples(t_imu, z, z, topic=seg.imu.topic), gnss=gnss, counts={})
        check_gaps(stand_in, self.max_imu_gap_s)
        for topic, c in stand_in.counts.items():
            o = self.stats.setdefault(topic, {"gaps": 0, "max_gap_s": 0.0})
            o["gaps"] += int(c["gaps"])
            o["max_gap_s"] = max(o["max_gap_s"], float(c["max_gap_s"]))

    def apply(self, counts: dict) -> dict:
        out = {t: dict(c) for t, c in counts.items()}
        for topic, c in self.stats.items():
            out.setdefault(topic, {}).update(c)
        return out


@dataclasses.dataclass(frozen=True)
class _StampsOnly:
    topic: str
    stamp_ns: object


def read_log(mission: os.PathLike | str, cfg):
    """Read a mission with the configured topics: a ROS 1 bag (``#ROSBAG V2.0`` magic, via
    :mod:`jaxslam.io.rosbag1`) or a ROS 2 MCAP / rosbag2 folder (:mod:`jaxslam.io.mcap_reader`);
    then :func:`check_gaps`."""
    mlog = _read(mission, cfg)
    check_gaps(mlog)
    return mlog


def _topics(cfg) -> dict:
    """The reader's topics of ``cfg``: a single-antenna configuration does not read the secondary."""
    topics = dataclasses.asdict(cfg.topics)
    if cfg.gnss.secondary is None:
        topics["gnss_secondary"] = None
    return topics


def _read(mission, cfg):
    topics = _topics(cfg)
    from jaxslam.io.rosbag1 import is_ros1_bag

    if Path(mission).is_file() and is_ros1_bag(mission):
        from jaxslam.io.rosbag1 import read_bag

        return read_bag(os.fspath(mission), topics)
    from jaxslam.io.mcap_reader import read_mission

    return read_mission(os.fspath(mission), topics)


def _sonar_outputs(write, folder, *, stage, cfg, mission) -> dict:
    """``write(folder, stage, cfg)`` (:func:`jaxslam.sonar.mission.write_sonar_outputs`); if it
    fails, its partial ``sonar/`` folder is removed and the error becomes ``summary["sonar"]``
    (the navigation products are written regardless)."""
    import shutil

    from jaxslam.sonar.mission import SONAR_DIR

    try:
        return write(folder, stage, cfg)
    except Exception as e:
        shutil.rmtree(Path(folder) / SONAR_DIR, ignore_errors=True)
        logging.getLogger("jaxslam.reprocess").warning("%s: side-scan outputs failed: %s: %s", mission, type(e).__name__, e)
        return {**stage.summary, "error": f"outputs: {type(e).__name__}: {e}"}


#: missions longer than this (s, from the MCAP summary's message times) are reprocessed in
#: segments of :data:`AUTO_SEGMENT_S` when that gives the same results (see :func:`auto_segment_s`)
AUTO_SEGMENT_AFTER_S = 2.0 * 3600.0
AUTO_SEGMENT_S = 20.0 * 60.0
#: ``segment_s`` value that asks for the whole log at once whatever its length
WHOLE_LOG = 0.0


def log_duration_s(mission: os.PathLike | str) -> Optional[float]:
    """The span of the message log times (s) in the summary section of the MCAP ``mission``
    (file or rosbag2 folder), or None when it cannot be had without reading the file (no
    summary or statistics, not an MCAP, a damaged summary: the reader reports that)."""
    from mcap.reader import make_reader

    from jaxslam.io.mcap_reader import resolve_mcap_path
    from jaxslam.io.rosbag1 import is_ros1_bag

    try:
        if Path(mission).is_file() and is_ros1_bag(mission):
            return None
        with open(resolve_mcap_path(mission), "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 - best effort: the read itself reports damage precisely
        return None
    st = None if summary is None else summary.statistics
    if st is None or st.message_count == 0:
        return None
    return (int(st.message_end_time) - int(st.message_start_time)) * 1e-9


def auto_segment_s(mission: os.PathLike | str, cfg, smooth: bool = True) -> Optional[float]:
    """``segment_s`` for :func:`reprocess_mission` left to choose: :data:`AUTO_SEGMENT_S` for a
    log longer than :data:`AUTO_SEGMENT_AFTER_S` whose segmented reprocessing writes what the
    whole-log path writes (an MCAP without the side-scan topic, the fixed-lag smoother or none:
    ``tests/test_streaming.py``), else None (the whole log). A long log with the batch smoother
    stays whole (its optimum is over the whole mission) and the log says how to bound memory."""
    dur = log_duration_s(mission)
    if dur is None or dur <= AUTO_SEGMENT_AFTER_S:
        return None
    lg = logging.getLogger("jaxslam.reprocess")
    if smooth and cfg.smoother.mode != "fixed_lag":
        lg.info("%s: %.1f h of log with smoother.mode %r: the whole log is held in memory "
                "(smoother.mode fixed_lag, or --segment-minutes, reprocesses it in bounded memory)",
                mission, dur / 3600.0, cfg.smoother.mode)
        return None
    from jaxslam.sonar.mission import mission_has_topic

    if cfg.sonar.topic and mission_has_topic(mission, cfg.sonar.topic):
        lg.info("%s: %.1f h of log with side-scan pings: read whole (the segmented path has no "
                "side-scan stage)", mission, dur / 3600.0)
        return None
    lg.info("%s: %.1f h of log: reprocessed in segments of %g min (bounded memory; "
            "--segment-minutes 0 reads it whole)", mission, dur / 3600.0, AUTO_SEGMENT_S / 60.0)
    return AUTO_SEGMENT_S


def reprocess_mission(
    mission: os.PathLike | str,
    out: os.PathLike | str,
    cfg,
    *,
    config_path: Optional[str] = None,
    report: bool = True,
    share: bool = False,
    progress: bool = False,
    mission_label: Optional[str] = None,
    t_start: Optional[float] = None,
    smooth: bool = True,
    segment_s: Optional[float] = None,
) -> dict:
    """Read, filter, smooth (``smooth=True``: the mission factor graph of
    :mod:`jaxslam.smoother.mission`, initialised from the filter), close loops on the side-scan
    pings when the log has the ``cfg.sonar.topic`` (:mod:`jaxslam.sonar.mission`: landmark
    factors in the smoother's graph; outputs under ``sonar/``) and write one mission (the
    work of ``jaxslam reprocess``); returns the summary written. Exceptions propagate
    (InputError, AlignmentError, OSError, ...).

    mission_label: the mission as recorded in summary.json (default: ``mission`` as given).
    segment_s: read and process the log in segments of this many seconds of header stamps
    (:func:`reprocess_mission_segmented`: bounded memory); :data:`WHOLE_LOG` (0): the whole log
    at once; None: chosen by :func:`auto_segment_s` (segments for a long log when that writes
    the same results, else the whole log)."""
    automatic = segment_s is None
    if automatic:
        segment_s = auto_segment_s(mission, cfg, smooth)
    if segment_s is not None and segment_s != WHOLE_LOG:
        return reprocess_mission_segmented(
            mission, out, cfg, segment_s=segment_s, config_path=config_path, report=report, share=share,
            progress=progress, mission_label=mission_label, t_start=t_start, smooth=smooth,
            automatic=automatic)
    from jaxslam.batch.jit_memory import release_heap
    from jaxslam.io.outputs import write_outputs
    from jaxslam.pipeline import prepare, run_filter

    t_start = time.perf_counter() if t_start is None else t_start
    timings = {}
    t0 = time.perf_counter()
    mission_log = read_log(mission, cfg)
    timings["read"] = time.perf_counter() - t0
    release_heap()  # between stages: freed host memory back to the OS (bounds the peak)
    logging.getLogger("jaxslam.reprocess").info(
        "%s: %d IMU samples, GNSS %s",
        mission,
        mission_log.imu.n,
        ", ".join(f"{role} {fx.n} fixes" for role, fx in mission_log.gnss.items()) or "none",
    )
    t0 = time.perf_counter()
    prep = prepare(mission_log, cfg)  # shared by the filter and the smoother
    sol = run_filter(mission_log, cfg, filter_type=cfg.filter.type, progress=progress, prep=prep)
    timings["filter"] = time.perf_counter() - t0
    release_heap()
    smoothed = None
    if smooth:
        from jaxslam.smoother.mission import smooth_log_configured

        t0 = time.perf_counter()
        smoothed = smooth_log_configured(mission_log, cfg, sol, prep=prep)
        timings["smoother"] = time.perf_counter() - t0
    del prep
    release_heap()
    sonar_outputs = None
    from jaxslam.sonar.mission import mission_has_topic

    if mission_has_topic(mission, cfg.sonar.topic):
        if smoothed is None:
            logging.getLogger("jaxslam.reprocess").warning(
                "%s: side-scan topic %s not used (loop closures need the smoother; --no-smooth given)", mission, cfg.sonar.topic)
        else:
            from jaxslam.sonar.mission import sonar_stage, write_sonar_outputs

            t0 = time.perf_counter()
            lg = logging.getLogger("jaxslam.reprocess")
            try:
                stage = sonar_stage(mission, cfg, smoothed)
            except Exception as e:  # the navigation products stand without the sonar: keep them
                lg.warning("%s: side-scan stage failed, navigation written without it: %s: %s", mission, type(e).__name__, e)
                err = {"topic": cfg.sonar.topic, "error": f"{type(e).__name__}: {e}", "loop_closures": 0,
                       "loop_closure_status": "none: side-scan stage failed"}
                sonar_outputs = lambda folder: err  # noqa: E731
            else:
                lg.info("%s: side-scan %d pings, %d detections, %s landmarks, loop closures: %s (%s)", mission,
                        stage.summary["pings_read"], stage.summary.get("detections", 0), stage.summary.get("landmarks", 0),
                        stage.summary["loop_closures"], stage.summary["loop_closure_status"])
                if stage.corrected is not None:
                    smoothed = stage.corrected
                sonar_outputs = functools.partial(_sonar_outputs, write_sonar_outputs, stage=stage, cfg=cfg, mission=mission)
            timings["sonar"] = time.perf_counter() - t0
    label = os.fspath(mission) if mission_label is None else mission_label
    return write_outputs(
        out,
        sol,
        mission=label,
        seconds_start=t_start,
        config=cfg,
        config_path=config_path,
        timings=timings,
        imu_topic=mission_log.imu.topic,
        gnss_topics={role: fx.topic for role, fx in mission_log.gnss.items()},
        report=report,
        share=share,
        title=Path(out).name if share else None,
        smoothed=smoothed,
        sonar_outputs=sonar_outputs,
    )


def reprocess_mission_segmented(
    mission: os.PathLike | str,
    out: os.PathLike | str,
    cfg,
    *,
    segment_s: float,
    config_path: Optional[str] = None,
    report: bool = True,
    share: bool = False,
    progress: bool = False,
    mission_label: Optional[str] = None,
    t_start: Optional[float] = None,
    smooth: bool = True,
    automatic: bool = False,
) -> dict:
    """:func:`reprocess_mission` in bounded memory, for missions of many hours: the MCAP read in
    segments of ``segment_s`` seconds (:func:`jaxslam.io.mcap_reader.read_mission_segments`),
    filtered part by part from the carried state (:mod:`jaxslam.streaming`), smoothed by the
    fixed-lag smoother over the parts (:func:`jaxslam.smoother.mission.smooth_parts_fixed_lag`,
    window and step of the ``smoother`` configuration, whatever its ``mode``), every part
    written as it comes (:class:`jaxslam.io.streamed.SolutionStream`): the same files and
    schemas as the whole-log path. The report, the HTML report and the GeoJSON track show a
    thinned solution (one epoch per 2 s); the summary's statistics are over every epoch.
    Side-scan pings are not processed on this path (logged, ``summary["sonar"]`` says so).
    MCAP only (ROS 1 bags: the whole-log path)."""
    from jaxslam import streaming
    from jaxslam.io.atomic import atomic_directory
    from jaxslam.io.mcap_reader import read_mission_segments
    from jaxslam.io.mcap_writer import OdometryMcapWriter
    from jaxslam.io.outputs import is_output_dir, summary_dict, write_summary_json
    from jaxslam.io.streamed import SolutionStream
    from jaxslam.smoother.mission import FixedLag, smooth_parts_fixed_lag
    from jaxslam.smoother.solver import LevenbergMarquardt
    from jaxslam.sonar.mission import mission_has_topic

    from jaxslam.io.rosbag1 import is_ros1_bag

    if Path(mission).is_file() and is_ros1_bag(mission):
        from jaxslam.config import ConfigError

        raise ConfigError(f"{mission}: segmented reprocessing reads MCAP logs only (a ROS 1 bag is read whole)")
    lg = logging.getLogger("jaxslam.reprocess")
    t_start = time.perf_counter() if t_start is None else t_start
    topics = _topics(cfg)
    label = os.fspath(mission) if mission_label is None else mission_label
    sm = cfg.smoother
    fixed_lag = FixedLag(sm.window_keyframes, sm.step_keyframes, LevenbergMarquardt(max_iterations=sm.max_iterations))
    timings: dict = {}
    with atomic_directory(out, may_replace=is_output_dir) as tmp, contextlib.ExitStack() as stack:
        t0 = time.perf_counter()
        gaps = SegmentGaps()

        def checked(segs):
            for seg in segs:
                gaps.check(seg)
                yield seg

        # closed on an error too (the file, the progress bar)
        segments = stack.enter_context(contextlib.closing(
            checked(read_mission_segments(os.fspath(mission), topics, segment_s=segment_s))))
        odo = None  # odometry.mcap: opened at the first part (the origin is known then)
        state: dict = {}
        filt_out = smooth_out = None
        first_part = {}

        def filter_parts():
            nonlocal filt_out, odo
            parts = stack.enter_context(contextlib.closing(
                streaming.filter_parts(segments, cfg, cfg.filter.type, progress=progress, state=state)))
            for prep, part in parts:
                if filt_out is None:
                    if share:
                        odo = stack.enter_context(OdometryMcapWriter(tmp / "odometry.mcap", prep.origin_lla))
                    filt_out = SolutionStream(tmp / "estimates.npz", tmp / "trajectory.csv", odometry=odo)
                    stack.callback(filt_out.close)
                    first_part.update(roles=prep.roles, topics=prep.topics)
                filt_out.add(part)
                yield prep, part

        summary_sm: dict = {}
        if smooth:
            t1 = time.perf_counter()
            for sp in smooth_parts_fixed_lag(cfg, filter_parts(), lambda: state["fs0"], fixed_lag, summary_sm):
                if smooth_out is None:
                    smooth_out = SolutionStream(tmp / "estimates_smoothed.npz", tmp / "trajectory_smoothed.csv")
                    stack.callback(smooth_out.close)
                smooth_out.add(sp)
            summary_sm["seconds"] = time.perf_counter() - t1  # (reading and filtering interleaved)
        else:
            for _ in filter_parts():
                pass
        timings["read_filter_smooth"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        thin, whole = filt_out.finish()
        thin = dataclasses.replace(thin, counts=gaps.apply(thin.counts))
        smoothed_thin = None
        if smooth_out is not None:
            smoothed_thin, _ = smooth_out.finish(counts=thin.counts)
        odo = None
        stack.close()  # odometry.mcap complete
        from jaxslam.io.config_file import save_config

        save_config(cfg, tmp / "config.yaml")
        if report:
            from jaxslam.report import write_report

            write_report(tmp / "report.png", thin, smoothed=smoothed_thin)
        if share:
            from jaxslam.io.geojson import write_track_geojson

            write_track_geojson(tmp / "track.geojson", thin, label)
        timings["write"] = time.perf_counter() - t0
        summary = summary_dict(
            thin, mission=label, seconds=time.perf_counter() - t_start, config_path=config_path, timings=timings,
            imu_topic=cfg.topics.imu,
            gnss_topics={r.split("_", 1)[1]: t for r, t in zip(first_part["roles"], first_part["topics"])},
        )
        summary.update(whole)
        summary["segmented"] = {"segment_s": float(segment_s), "report_epoch_spacing_s": 2.0,
                                "automatic": bool(automatic)}
        if smooth:
            summary["smoother"] = {
                "keyframes": summary_sm.get("n_keyframes"),
                "initial_cost": summary_sm.get("initial_cost"),
                "final_cost": summary_sm.get("cost"),
                "iterations": summary_sm.get("iterations"),
                "result": summary_sm.get("result"),
                "seconds": summary_sm.get("seconds"),
                "mode": "fixed_lag",
                "windows": summary_sm.get("windows"),
            }
        if mission_has_topic(mission, cfg.sonar.topic):
            lg.warning("%s: side-scan topic %s not processed: segmented reprocessing (bounded memory) "
                       "does not run the side-scan stage", mission, cfg.sonar.topic)
            summary["sonar"] = {"topic": cfg.sonar.topic, "loop_closures": 0,
                                "loop_closure_status": "none: not run in segmented reprocessing"}
        if share:
            from jaxslam.report.html import write_html_report

            t1 = time.perf_counter()
            write_html_report(tmp / "report.html", thin, summary, title=Path(out).name)
            summary["timings"]["report_html"] = time.perf_counter() - t1
            summary["seconds"] = time.perf_counter() - t_start
        from jaxslam.io.outputs import _json_safe

        summary = _json_safe(summary)
        write_summary_json(tmp / "summary.json", summary)
    return summary


# ----------------------------------------------------------------------------- tasks


@dataclasses.dataclass(frozen=True)
class MissionTask:
    """One mission of a batch: plain, picklable data (no arrays)."""

    name: str  # folder name under the batch OUTDIR
    mission: str  # absolute path of the log
    out: str  # absolute path of the mission folder
    config: Any  # jaxslam.config.Config (frozen dataclass)
    config_path: Optional[str] = None
    report: bool = True
    share: bool = True
    cache_dir: Optional[str] = None
    progress: bool = False
    smooth: bool = True
    segment_s: Optional[float] = None  # reprocess_mission's: None automatic, 0 the whole log, else segments (s)


def _error_record(task: MissionTask, exc: BaseException, seconds: float) -> dict:
    from jaxslam.cli.main import _classify, _one_line

    code, msg = _classify(exc)
    return {
        "name": task.name,
        "mission": task.mission,
        "status": "failed",
        "error": _one_line(msg),
        "error_type": type(exc).__name__,
        "error_kind": getattr(exc, "kind", None),
        "exit_code": code,
        "seconds": seconds,
    }


def process_task(task: MissionTask) -> dict:
    """Run one task (in any process) and return its index record; never raises (except
    KeyboardInterrupt / SystemExit): a failure becomes a ``failed`` record."""
    from jaxslam.batch.index import record_from_summary

    t0 = time.perf_counter()
    try:
        with compilation_cache(task.cache_dir):
            summary = reprocess_mission(
                task.mission,
                task.out,
                task.config,
                config_path=task.config_path,
                report=task.report,
                share=task.share,
                progress=task.progress,
                mission_label=task.mission,
                smooth=task.smooth,
                t_start=t0,
                segment_s=task.segment_s,
            )
    except Exception as exc:  # noqa: BLE001 - one bad mission must not stop the batch
        return _error_record(task, exc, time.perf_counter() - t0)
    finally:
        release_compiled()  # a worker that reprocesses many missions stays under vm.max_map_count
    return record_from_summary(task.name, summary, skipped=False)


def _worker_init(cache_dir: Optional[str], level: int, threads: Optional[int] = None) -> None:
    """Worker process: logging like the driver, cache on before the first compilation. A forked
    worker (``threads`` given) inherits the native thread pools of the libraries the driver had
    loaded (numpy's OpenBLAS, sized when it loaded, before :func:`worker_thread_env`): resized
    here to ``threads``, the share a spawned worker gets from its environment."""
    logging.getLogger("jaxslam").setLevel(level)
    if threads is not None:
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=threads)
    enable_compilation_cache(cache_dir)


START_ENV_VAR = "JAXSLAM_WORKER_START"
"""``fork`` / ``spawn`` force how :func:`run_batch` starts its local worker processes (default:
:func:`worker_start_method` decides)."""


def _jax_initialised() -> bool:
    """Whether this process has initialised a JAX backend (threads, device buffers): forking it
    then may deadlock the child. Importing JAX does not initialise one."""
    xb = sys.modules.get("jax._src.xla_bridge")
    if xb is None:
        return False
    probe = getattr(xb, "backends_are_initialized", None)
    return True if probe is None else bool(probe())  # unknown JAX internals: assume the worst


def worker_start_method() -> str:
    """``"fork"`` when forking this process is safe: the platform forks, no JAX backend is
    initialised here (:func:`_jax_initialised`) and no other Python thread runs (a lock held by a
    thread at the fork stays locked in the child); else ``"spawn"``. :data:`START_ENV_VAR`
    overrides (``fork`` is still refused when JAX is initialised)."""
    import multiprocessing as mp

    forced = os.environ.get(START_ENV_VAR, "").strip().lower()
    if forced not in ("", "fork", "spawn"):
        raise ValueError(f"{START_ENV_VAR}={forced!r}: expected 'fork' or 'spawn'")
    if forced == "spawn" or "fork" not in mp.get_all_start_methods() or _jax_initialised():
        return "spawn"
    if forced == "fork":
        return "fork"
    return "fork" if threading.active_count() == 1 else "spawn"


def is_done(task: MissionTask) -> Optional[dict]:
    """The summary of a previous complete result of ``task`` (same mission file, equal effective
    configuration), else None."""
    out = Path(task.out)
    try:
        summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(summary, dict) or "jaxslam_version" not in summary:
        return None
    if summary.get("mission") != task.mission:
        return None
    if task.share and not all((out / f).is_file() for f in ("report.html", "track.geojson", "odometry.mcap")):
        return None
    try:
        from jaxslam.io.config_file import load_config

        if load_config(out / "config.yaml") != task.config:
            return None
    except Exception:  # noqa: BLE001 - an unreadable config.yaml means: not done
        return None
    return summary


# ----------------------------------------------------------------------------- batch


@dataclasses.dataclass
class BatchResult:
    """Records in mission order (see :mod:`jaxslam.batch.index`) and where the index went."""

    records: list[dict]
    outdir: Path
    seconds: float

    @property
    def n_failed(self) -> int:
        return sum(r["status"] != "ok" for r in self.records)

    @property
    def exit_code(self) -> int:
        """0 all ok; 2 every failure is bad input (exit code 2 of ``jaxslam``); else 1."""
        codes = [r.get("exit_code", 1) for r in self.records if r["status"] != "ok"]
        if not codes:
            return 0
        return 2 if all(c == 2 for c in codes) else 1


def _private_token(path: Path) -> None:
    """A random token for a private local Ray runtime (file mode 0600, made once)."""
    import secrets

    if path.is_file() and path.stat().st_size > 0:
        return
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_hex(32))


def _ray_runner(address: str, workers: int, env: dict):
    """Start / join Ray; returns (submit(task) -> ref, wait(refs) -> (done, rest), get, stop)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import ray

    started = False
    if not ray.is_initialized():
        runtime_env = {"env_vars": env}
        if address == "auto":
            tmp = Path("/tmp") / f"jaxslam-ray-{os.getuid() if hasattr(os, 'getuid') else 'u'}"
            tmp.mkdir(mode=0o700, parents=True, exist_ok=True)
            if not (os.environ.get("RAY_AUTH_TOKEN") or os.environ.get("RAY_AUTH_TOKEN_PATH")):
                # Ray >= 2.5x enables token authentication and would store a new token in
                # ~/.ray; the private runtime gets its own random token next to its temp files
                _private_token(tmp / "auth_token")
                os.environ["RAY_AUTH_TOKEN_PATH"] = os.fspath(tmp / "auth_token")
            ray.init(
                num_cpus=workers,
                include_dashboard=False,
                _temp_dir=str(tmp),
                runtime_env=runtime_env,
                log_to_driver=False,
                configure_logging=False,
            )
        else:
            ray.init(address=address, runtime_env=runtime_env, log_to_driver=False,
                     configure_logging=False)
        started = True
    remote = ray.remote(num_cpus=1, max_retries=0)(process_task)

    def submit(task):
        return remote.remote(task)

    def wait(refs):
        return ray.wait(list(refs), num_returns=1)

    def stop():
        if started:
            ray.shutdown()

    return submit, wait, ray.get, stop


def run_batch(
    missions: Sequence[os.PathLike | str],
    outdir: os.PathLike | str,
    cfg,
    *,
    config_path: Optional[str] = None,
    workers: int = 1,
    ray: Optional[str] = None,
    force: bool = False,
    report: bool = True,
    cache_dir: Optional[os.PathLike | str] = "default",
    progress: bool = True,
    on_record: Optional[Callable[[dict], None]] = None,
    smooth: bool = True,
    segment_s: Optional[float] = None,
) -> BatchResult:
    """Reprocess ``missions`` into ``outdir`` (module docstring); returns the records.

    workers: local worker processes (1: in this process); with ``ray``, Ray CPUs (``auto``).
    ray: None (local), ``"auto"`` (private local Ray runtime) or a cluster address.
    cache_dir: JAX compilation cache; ``"default"`` = :func:`default_cache_dir`, None = off.
    progress: batch progress bar (and per-mission bars when missions run in this process).
    on_record: called in the driver with each record as its mission finishes (skips first)."""
    from jaxslam.batch.index import record_from_summary, write_index

    t_start = time.perf_counter()
    out = Path(outdir)
    if out.exists() and not out.is_dir():
        raise FileExistsError(17, "output exists and is not a directory", str(out))
    out.mkdir(parents=True, exist_ok=True)
    if cache_dir == "default":
        cache_dir = default_cache_dir()
    cache = None if cache_dir is None else os.fspath(Path(cache_dir).absolute())
    workers = max(1, int(workers))
    names = mission_names(missions)
    tasks = [
        MissionTask(
            name=n,
            mission=os.fspath(Path(m).absolute()),
            out=os.fspath((out / n).absolute()),
            config=cfg,
            config_path=None if config_path is None else os.fspath(config_path),
            report=report,
            share=True,
            cache_dir=cache,
            progress=False,
            smooth=smooth,
            segment_s=segment_s,
        )
        for n, m in zip(names, missions)
    ]
    records: list[Optional[dict]] = [None] * len(tasks)

    bar = None
    if progress:
        from tqdm.auto import tqdm

        class _Bar(tqdm):  # no monitor thread: workers are forked only from a single-threaded driver
            monitor_interval = 0

        bar = _Bar(total=len(tasks), desc="missions", unit="mission", disable=None)

    def finish(i: int, rec: dict) -> None:
        records[i] = rec
        write_index(out, [r for r in records if r is not None], order=names)
        if on_record is not None:
            on_record(rec)
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"{rec['name']} {rec['status']}", refresh=True)

    todo = []
    for i, task in enumerate(tasks):
        prev = None if force else is_done(task)
        if prev is not None:
            finish(i, record_from_summary(task.name, prev, skipped=True))
        else:
            todo.append(i)

    try:
        if ray is not None:
            _run_ray(tasks, todo, finish, ray, workers)
        elif workers == 1 or len(todo) <= 1:  # in this process: the cache for these missions only
            for i in todo:
                task = dataclasses.replace(tasks[i], progress=progress)
                finish(i, process_task(task))
        else:
            _run_pool(tasks, todo, finish, workers, cache)
    finally:
        if bar is not None:
            bar.close()
    done = [r for r in records if r is not None]
    write_index(out, done, order=names)
    return BatchResult(records=done, outdir=out, seconds=time.perf_counter() - t_start)


THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS")
"""Thread-pool sizes of the native libraries (OpenMP, OpenBLAS - numpy's, cvxopt's -, MKL, BLIS),
read once when a library loads: :func:`worker_thread_env` sets them for spawned workers."""


def _cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


@contextlib.contextmanager
def worker_thread_env(workers: int):
    """While the block runs (the worker pool's lifetime: workers are spawned lazily), give every
    :data:`THREAD_VARIABLES` the driver's environment does not set the value
    ``max(1, cpus // workers)``, so that ``workers`` processes each with a BLAS / OpenMP pool as
    large as the machine do not oversubscribe it (spinning idle BLAS threads of one worker take
    the core the other one computes on). Values the user set are kept. Restored afterwards."""
    n = str(max(1, _cpu_count() // max(1, workers)))
    added = [k for k in THREAD_VARIABLES if k not in os.environ]
    for k in added:
        os.environ[k] = n
    try:
        yield {k: os.environ[k] for k in THREAD_VARIABLES}
    finally:
        for k in added:
            os.environ.pop(k, None)


def _run_pool(tasks, todo, finish, workers: int, cache: Optional[str]) -> None:
    with worker_thread_env(workers):
        _run_pool_inner(tasks, todo, finish, workers, cache)


def _run_pool_inner(tasks, todo, finish, workers: int, cache: Optional[str]) -> None:
    import concurrent.futures as cf
    import multiprocessing as mp
    from concurrent.futures.process import BrokenProcessPool

    level = logging.getLogger("jaxslam").getEffectiveLevel()
    pending = list(todo)

    def new_pool(n: int):
        """A pool of ``n`` workers, forked or spawned as :func:`worker_start_method` says now; a
        forked worker's inherited native pools cut to its share of ``workers``."""
        method = worker_start_method()
        log.debug("starting %d worker processes (%s)", n, method)
        threads = max(1, _cpu_count() // workers) if method == "fork" else None
        return cf.ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context(method),
                                      initializer=_worker_init, initargs=(cache, level, threads))

    while pending:
        with new_pool(min(workers, len(pending))) as pool:
            futs = {pool.submit(process_task, tasks[i]): i for i in pending}
            broken = []
            for fut in cf.as_completed(futs):
                i = futs[fut]
                try:
                    finish(i, fut.result())
                except BrokenProcessPool:
                    broken.append(i)
        if not broken:
            return
        # a worker died (killed, out of memory, crash in native code): the pool cannot tell
        # which task killed it. Run each unfinished task alone, in its own pool, once.
        for i in sorted(broken):
            with new_pool(1) as pool:
                try:
                    finish(i, pool.submit(process_task, tasks[i]).result())
                except BrokenProcessPool as exc:
                    finish(i, _error_record(tasks[i], RuntimeError(
                        "the worker process died while reprocessing this mission "
                        "(killed or out of memory?)"), 0.0) | {"error_type": type(exc).__name__})
        return


def _run_ray(tasks, todo, finish, address: str, workers: int) -> None:
    env = {k: os.environ[k] for k in ("JAX_PLATFORMS", "JAX_ENABLE_X64") if k in os.environ}
    env.setdefault("JAX_PLATFORMS", "cpu")
    submit, wait, get, stop = _ray_runner(address, workers, env)
    try:
        refs = {submit(tasks[i]): i for i in todo}
        while refs:
            done, _ = wait(refs)
            for ref in done:
                i = refs.pop(ref)
                try:
                    rec = get(ref)
                except Exception as exc:  # noqa: BLE001 - a dead Ray worker is a failed mission
                    rec = _error_record(tasks[i], exc, 0.0)
                finish(i, rec)
    finally:
        stop()


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use: jaxslam reprocess A.mcap B.mcap ... -o OUTDIR")
