"""Long missions in bounded memory: the filter over a log read one time segment at a time.

:func:`jaxslam.io.mcap_reader.read_mission_segments` hands the log over in segments of header
stamps; :func:`filter_segments` filters them one after another and yields the solution in
*parts*, each holding only its own blocks, so what is in memory is one segment of log and one
part of solution, not the mission. Data flow per part::

    segments (MissionLog) -> inputs in the filter's frames (IMU mounted to FRD, fixes in NED at
    the mission origin, AHRS yaw) appended to the pending inputs -> the whole output blocks of
    the pending inputs -> timeline -> filter from the carried state -> part (NavSolution);
    the inputs after the last whole block stay pending (its end sample included: the next
    part's initial epoch).

Because every part ends on an output block of the whole mission's grid (the blocks of
``output_every`` IMU samples from the alignment epoch, :func:`jaxslam.filters.timeline.
build_timeline`) and the filter continues from the state at that block's end, the parts are
the whole-mission filter cut in pieces: the same events, the same blocks, the same
arithmetic (:func:`concat_solutions` of the parts equals :func:`jaxslam.pipeline.run_filter` of
the whole log; tested), up to the filter's own dependence on where its chunks of blocks start
(ESKF ~1e-13 m; the preintegrated UKF-M ~1e-8 m, its covariance intervals restart at every
chunk). The slots per block ``K`` (padding of no-op slots) is the largest any part so far
needed, so that the parts share their compilations. The alignment runs on the first segment (the first few, merged, when one is too short to
align). The counts of each part are its own (the reader's counts of the segments it took in,
the IMU samples it propagated, its updates): they add up (:func:`add_counts`).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Iterable, Iterator, Optional

import jax.numpy as jnp
import numpy as np

from jaxslam import pipeline
from jaxslam.config import Config
from jaxslam.filters import nav
from jaxslam.filters.timeline import build_timeline
from jaxslam.io.mcap_reader import add_counts
from jaxslam.measurements import GnssFixes, ImuSamples, MissionLog
from jaxslam.models.alignment import AlignmentError
from jaxslam.solution import EPOCH_FIELDS, NavSolution, SensorDiagnostics

__all__ = ["add_counts", "concat_logs", "concat_solutions", "filter_segments"]

log_ = logging.getLogger("jaxslam.streaming")


def concat_logs(a: MissionLog, b: MissionLog) -> MissionLog:
    """Two consecutive segments of one log as one (arrays concatenated, counts added)."""

    def imu_q(x: ImuSamples):
        return np.full((x.n, 4), np.nan) if x.q_ned_frd is None else np.asarray(x.q_ned_frd)

    q = None
    if a.imu.q_ned_frd is not None or b.imu.q_ned_frd is not None:
        q = np.concatenate([imu_q(a.imu), imu_q(b.imu)])
    imu = ImuSamples(
        stamp_ns=np.concatenate([a.imu.stamp_ns, b.imu.stamp_ns]),
        gyro_frd=np.concatenate([a.imu.gyro_frd, b.imu.gyro_frd]),
        accel_frd=np.concatenate([a.imu.accel_frd, b.imu.accel_frd]),
        q_ned_frd=q,
        topic=a.imu.topic,
    )
    gnss = {}
    for role in dict.fromkeys([*a.gnss, *b.gnss]):
        parts = [x.gnss[role] for x in (a, b) if role in x.gnss]
        gnss[role] = GnssFixes(
            stamp_ns=np.concatenate([p.stamp_ns for p in parts]),
            lla=np.concatenate([p.lla for p in parts]),
            cov_ned=np.concatenate([p.cov_ned for p in parts]),
            topic=parts[0].topic,
        )
    origin = a.origin_lla if a.origin_lla is not None else b.origin_lla
    return MissionLog(source=a.source, imu=imu, gnss=gnss, counts=add_counts(a.counts, b.counts), origin_lla=origin)


@dataclasses.dataclass
class _Inputs:
    """Filter inputs not yet filtered: IMU (N,) in body FRD and, per stream, (stamp, y, cov)."""

    stamp_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    streams: list

    def append(self, other: "_Inputs") -> "_Inputs":
        return _Inputs(
            np.concatenate([self.stamp_ns, other.stamp_ns]),
            np.concatenate([self.gyro, other.gyro]),
            np.concatenate([self.accel, other.accel]),
            [tuple(np.concatenate([x, y]) for x, y in zip(s, o)) for s, o in zip(self.streams, other.streams)],
        )

    def split(self, j: int) -> tuple["_Inputs", "_Inputs"]:
        """IMU ``[:j + 1]`` with the stream entries stamped up to ``stamp_ns[j]``, and IMU ``[j:]``
        (sample j again: the next part's initial epoch) with the entries after it."""
        t = int(self.stamp_ns[j])
        head, tail = [], []
        for s in self.streams:
            k = int(np.searchsorted(s[0], t, side="right"))
            head.append(tuple(x[:k] for x in s))
            tail.append(tuple(x[k:] for x in s))
        return (
            _Inputs(self.stamp_ns[: j + 1], self.gyro[: j + 1], self.accel[: j + 1], head),
            _Inputs(self.stamp_ns[j:], self.gyro[j:], self.accel[j:], tail),
        )


def _segment_inputs(log: MissionLog, cfg: Config, a: pipeline.Aligned, yaw_first: int) -> tuple[_Inputs, int, dict]:
    """A later segment's inputs in the filter's frames; returns (inputs, next AHRS yaw phase,
    counts of GNSS fixes on an antenna role the mission's first segment did not have)."""
    gyro, accel = pipeline.mounted_imu(log, cfg)
    streams, unused = [], {}
    for role in a.roles:
        key = role.split("_", 1)[1]
        if key in log.gnss:
            streams.append(pipeline._fixes_ned(log, a.origin_lla, role))
        else:
            streams.append((np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3))))
    for key, fx in log.gnss.items():
        if f"gnss_{key}" not in a.roles:  # counted, not silently dropped
            unused[fx.topic] = {"unused_no_role": fx.n}
            log_.warning("%s: %d fixes of %s after the first segment, which had none: not used",
                         log.source, fx.n, fx.topic)
    if a.yaw_stream:
        streams.append(pipeline.ahrs_yaw(log, cfg, a.imu_rate_hz, yaw_first, required=False))
        yaw_first = _next_yaw_phase(log, cfg, a, yaw_first)
    return _Inputs(np.asarray(log.imu.stamp_ns), gyro, accel, streams), yaw_first, unused


def _next_yaw_phase(log: MissionLog, cfg: Config, a: pipeline.Aligned, first: int) -> int:
    """The AHRS yaw decimation's ``first`` for the segment after ``log`` (whose was ``first``)."""
    n_ok = int(pipeline.orientation_valid(log).sum())
    return (first - n_ok) % pipeline.ahrs_yaw_every(cfg, a.imu_rate_hz)


#: the alignment of the first segments is accepted once the log read reaches this far past its
#: epoch: the alignment looks at most 10 s of fixes ahead (a course over 10 s, the velocity from
#: the next fix), so with this margin it is the whole log's alignment
ALIGNMENT_LOOKAHEAD_S = 12.0


def _align_first(it: Iterator[MissionLog], cfg: Config) -> tuple[MissionLog, pipeline.Aligned]:
    """The first segments (merged until the alignment succeeds with its look-ahead inside them:
    :data:`ALIGNMENT_LOOKAHEAD_S`) and their alignment."""
    buf = None
    for seg in it:
        buf = seg if buf is None else concat_logs(buf, seg)
        if buf.imu.n < 3 or "primary" not in buf.gnss:
            continue
        try:
            a = pipeline.align_log(buf, cfg, yaw_required=False)
        except AlignmentError as e:
            log_.info("%s: alignment not possible on the first %.0f s yet (%s); reading on", buf.source, buf.duration_s, e)
            continue
        t = buf.imu.stamp_ns
        if int(t[-1]) - int(t[a.alignment.start_index]) > ALIGNMENT_LOOKAHEAD_S * 1e9:
            return buf, a
        log_.info("%s: the alignment's look-ahead reaches past the first %.0f s; reading on", buf.source, buf.duration_s)
    if buf is None:
        raise AlignmentError("the log has no segments")
    return buf, pipeline.align_log(buf, cfg, yaw_required=False)  # all of the log (raises its reason)


def filter_segments(
    segments: Iterable[MissionLog],
    cfg: Config,
    filter_type: Optional[str] = None,
    chunk_blocks: int = pipeline.CHUNK_BLOCKS,
    progress: bool = False,
) -> Iterator[NavSolution]:
    """Filter a mission given as consecutive segments (:func:`read_mission_segments`); yields
    the solution in parts (module docstring), in time order: the first part begins with the
    initial epoch, each later one with the epoch after the previous part's last. Raises as
    :func:`jaxslam.pipeline.run_filter` (AlignmentError, InputError, ...)."""
    for _, part in filter_parts(segments, cfg, filter_type, chunk_blocks, progress):
        yield part


def filter_parts(
    segments: Iterable[MissionLog],
    cfg: Config,
    filter_type: Optional[str] = None,
    chunk_blocks: int = pipeline.CHUNK_BLOCKS,
    progress: bool = False,
    state: Optional[dict] = None,
) -> Iterator[tuple[pipeline.Prepared, NavSolution]]:
    """:func:`filter_segments` yielding ``(prep, part)``: each part with its prepared timeline
    (the smoother's input, :func:`jaxslam.smoother.mission.smooth_parts_fixed_lag`). ``state``
    (a dict) receives ``fs0``, the filter's initial state, before the first part."""
    t_start = time.perf_counter()
    ftype = filter_type or cfg.filter.type
    it = iter(segments)
    first_log, a = _align_first(it, cfg)
    core = pipeline.make_core(ftype, cfg)
    al = a.alignment
    pending = _Inputs(a.stamp_ns, a.gyro, a.accel, list(a.streams))
    a = dataclasses.replace(a, stamp_ns=np.zeros(0, np.int64), gyro=np.zeros((0, 3)), accel=np.zeros((0, 3)),
                            streams=[])  # (the inputs live on in `pending` only)
    start = al.start_index
    params = fs = None
    counts = first_log.counts
    yaw_first = _next_yaw_phase(first_log, cfg, a, 0) if a.yaw_stream else 0
    n_yaw = pending.streams[-1][0].size if a.yaw_stream else 0
    source, imu_topic = first_log.source, first_log.imu.topic
    del first_log
    every = a.output_every
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(desc=f"{ftype} {source}", unit="epoch", leave=False, disable=None)
    n_part, K = 0, 0
    epoch_shape: dict = {}  # the epoch engine's compiled shape, the largest so far
    held = None  # the latest part, yielded when the next one exists or the input ended
    try:
        while True:
            seg = next(it, None)
            last = seg is None
            n = pending.stamp_ns.shape[0]
            j = n - 1 if last else start + every * ((n - 1 - start) // every)
            if j > start:
                # the last part takes everything left: fixes after the last IMU sample are
                # counted outside the IMU span by its timeline, as in the whole-log run
                head, pending = (pending, None) if last else pending.split(j)
                tl = build_timeline(head.stamp_ns, head.gyro, head.accel, head.streams, start_index=start,
                                    output_every=every, block_multiple=pipeline._K_QUANTUM)
                if tl.dt.shape[1] < K:  # the largest block length so far: one compiled shape
                    tl = build_timeline(head.stamp_ns, head.gyro, head.accel, head.streams, start_index=start,
                                        output_every=every, block_size=K)
                K = tl.dt.shape[1]
                prep = pipeline.prepared(a, tl, al if n_part == 0 else dataclasses.replace(al, start_index=0))
                if params is None:
                    params = pipeline.nav_params(cfg, prep)
                    fs = core.init(pipeline.initial_filter_state(
                        prep, jnp.asarray(cfg.imu.initial_accel_bias), jnp.asarray(cfg.imu.initial_gyro_bias),
                        deferred=core.flush is not nav._identity))
                    if state is not None:
                        state["fs0"] = pipeline.initial_filter_state(
                            prep, jnp.asarray(cfg.imu.initial_accel_bias), jnp.asarray(cfg.imu.initial_gyro_bias))
                fs_start = fs
                x_blocks, P_blocks, streams, fs = pipeline.filter_timeline(cfg, core, params, tl, fs, chunk_blocks, bar,
                                                                           epoch_shape)
                stand_in = MissionLog(
                    source=source,
                    imu=ImuSamples(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), topic=imu_topic),
                    gnss={}, counts=counts,
                )
                part = pipeline._solution(stand_in, cfg, prep, params, fs_start, x_blocks, P_blocks, streams, ftype,
                                          time.perf_counter() - t_start)
                del x_blocks, P_blocks, streams, head
                if n_part:
                    part = _drop_first(part)  # the previous part's last epoch
                n_part += 1
                counts = {}
                start = 0
                if held is not None:
                    yield held
                held = (prep, part)
            if last:
                break
            inputs, yaw_first, unused = _segment_inputs(seg, cfg, a, yaw_first)
            if a.yaw_stream:
                n_yaw += inputs.streams[-1][0].size
            counts = add_counts(add_counts(counts, seg.counts), unused)
            del seg
            pending = pending.append(inputs)
            del inputs
        prep, part = held
        if pending is not None:  # the input ended with no IMU sample to propagate: what is left
            extra = dict(counts)  # (the reader's counts of the last segments, fixes after the IMU)
            for topic, (stamps, _, _) in zip(a.topics, pending.streams):
                extra = add_counts(extra, {topic: {"outside_imu_span": int(stamps.size)}})
            part = dataclasses.replace(part, counts=add_counts(part.counts, extra))
        if a.yaw_stream and n_yaw == 0:
            raise pipeline.no_orientation_error(source, imu_topic)
        yield prep, part
    finally:
        if bar is not None:
            bar.close()


def _drop_first(sol: NavSolution) -> NavSolution:
    return dataclasses.replace(sol, **{f: getattr(sol, f)[1:] for f in EPOCH_FIELDS})


def concat_solutions(parts: list[NavSolution]) -> NavSolution:
    """The parts of :func:`filter_segments` as one solution (arrays and diagnostics concatenated,
    counts added, log-likelihoods summed; ``extra`` of the last part)."""
    first = parts[0]
    arrays = {f: np.concatenate([getattr(p, f) for p in parts]) for f in EPOCH_FIELDS}
    sensors = {}
    for name, s0 in first.sensors.items():
        ss = [p.sensors[name] for p in parts]
        sensors[name] = SensorDiagnostics(
            **{f: np.concatenate([getattr(s, f) for s in ss]) for f in ("stamp_ns", "innovation", "S", "nis", "accepted", "loglik")},
            dof=s0.dof, topic=s0.topic,
        )
    counts: dict = {}
    for p in parts:
        counts = add_counts(counts, p.counts)
    return dataclasses.replace(
        first, **arrays, sensors=sensors, counts=counts, loglik=float(sum(p.loglik for p in parts)),
        extra=parts[-1].extra,
    )
