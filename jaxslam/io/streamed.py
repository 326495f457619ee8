"""The outputs of a solution that arrives in parts (:mod:`jaxslam.streaming`), written as it comes.

``estimates.npz`` and ``trajectory.csv`` (and the ``odometry.mcap`` of the filter) with the same
schema and content as :func:`jaxslam.io.outputs.write_outputs` writes for the whole solution,
but without the whole solution in memory: the per-epoch arrays (the state and its 15x15
covariance, ~2 kB per epoch) go to one raw file per array next to the output as the parts
arrive, and are copied into the ``.npz`` (an uncompressed zip of ``.npy`` entries, the layout of
``np.savez``) at the end. Kept in memory: the innovation diagnostics (small: ~0.1 kB per
update), the position 1-sigma per epoch (16 bytes) for the summary's statistics, and a
*thinned* solution, at most one epoch per ``thin_s`` seconds (and the last), for the report,
the HTML report and the GeoJSON track.
"""

from __future__ import annotations

import dataclasses
import os
import zipfile
from pathlib import Path
from typing import Optional

import numpy as np

from jaxslam.io.outputs import CSV_COLUMNS, estimates_arrays, position_sigma_stats, trajectory_csv_text
from jaxslam.solution import EPOCH_FIELDS, NavSolution, SensorDiagnostics

__all__ = ["SolutionStream", "EPOCH_ARRAYS"]

#: the per-epoch arrays of estimates.npz (streamed to disk)
EPOCH_ARRAYS = EPOCH_FIELDS
_DTYPES = {"stamp_ns": np.int64}


class SolutionStream:
    """Write ``npz_path`` and ``csv_path`` from solution parts (:meth:`add`, in time order), then
    :meth:`finish`; ``odometry``: an open :class:`jaxslam.io.mcap_writer.OdometryMcapWriter` fed
    with the same epochs. The raw array files live in ``<npz_path>.parts/`` until :meth:`finish`
    (inside the run's temporary folder: a failed run leaves nothing)."""

    def __init__(self, npz_path: os.PathLike | str, csv_path: os.PathLike | str, odometry=None, thin_s: float = 2.0):
        self.npz_path, self.csv_path = Path(npz_path), Path(csv_path)
        self.parts_dir = self.npz_path.with_name(self.npz_path.name + ".parts")
        self.parts_dir.mkdir()
        self._raw = {}
        try:
            for name in EPOCH_ARRAYS:
                self._raw[name] = open(self.parts_dir / name, "wb")
        except BaseException:
            for f in self._raw.values():
                f.close()
            raise
        self._shape: dict[str, tuple] = {}
        self._n = 0
        self._stamp_last: Optional[int] = None
        self._csv = open(self.csv_path, "w", encoding="utf-8", newline="")
        self._csv.write(",".join(CSV_COLUMNS) + "\n")
        self._odometry = odometry
        self._thin_ns = int(round(thin_s * 1e9))
        self._thin: list[NavSolution] = []
        self._last_thin: Optional[int] = None
        self._last: Optional[NavSolution] = None
        self._sensors: dict[str, list[SensorDiagnostics]] = {}
        self._sig_h: list[np.ndarray] = []
        self._sig_v: list[np.ndarray] = []
        self._first_stamp: Optional[int] = None
        self._loglik = 0.0
        self._counts: dict = {}

    def add(self, part: NavSolution) -> None:
        from jaxslam.io.mcap_reader import add_counts

        n = int(part.stamp_ns.shape[0])
        if n and self._n and int(part.stamp_ns[0]) <= self._stamp_last:
            raise ValueError("solution parts must come in time order")
        for name in EPOCH_ARRAYS:
            a = np.ascontiguousarray(getattr(part, name), dtype=_DTYPES.get(name, np.float64))
            self._shape.setdefault(name, a.shape[1:])
            self._raw[name].write(a.tobytes())
        if n:
            self._stamp_last = int(part.stamp_ns[-1])
        text = trajectory_csv_text(part)
        self._csv.write(text[text.index("\n") + 1 :])
        if self._odometry is not None and n:
            self._odometry.add(part.stamp_ns, part.p_ned, part.v_ned, part.q_ned_frd, part.P, part.lla)
        P = np.asarray(part.P)
        self._sig_h.append(np.sqrt(np.maximum(P[:, 0, 0] + P[:, 1, 1], 0.0)))
        self._sig_v.append(np.sqrt(np.maximum(P[:, 2, 2], 0.0)))
        keep = []
        for i, t in enumerate(np.asarray(part.stamp_ns, np.int64).tolist()):
            if self._last_thin is None or t - self._last_thin >= self._thin_ns:
                keep.append(i)
                self._last_thin = t
        if keep:
            self._thin.append(_take(part, np.asarray(keep)))
        if n:
            self._last = _take(part, np.asarray([n - 1]))
        for name, d in part.sensors.items():
            self._sensors.setdefault(name, []).append(d)
        if self._first_stamp is None and n:
            self._first_stamp = int(part.stamp_ns[0])
        self._loglik += float(part.loglik) if np.isfinite(part.loglik) else 0.0
        self._counts = add_counts(self._counts, part.counts)
        self._n += n

    def finish(self, counts: Optional[dict] = None) -> tuple[NavSolution, dict]:
        """Write the ``.npz`` (the CSV is complete); returns the thinned solution (with every
        update's diagnostics, the total log-likelihood and ``counts``, default the parts' sum)
        and ``{"epochs", "start_stamp_ns", "end_stamp_ns", "duration_s", "position_sigma_m"}``
        of the whole solution (:func:`jaxslam.io.outputs.summary_dict`'s definitions)."""
        if self._first_stamp is None:
            raise ValueError("no solution epoch was added")
        self.close()
        thin = self._thin_solution(counts)
        arrays = estimates_arrays(thin)  # the layout and the non-epoch entries
        tmp = self.npz_path.with_name(self.npz_path.name + ".tmp")
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for name, a in arrays.items():
                with zf.open(name + ".npy", "w", force_zip64=True) as out:
                    if name in self._raw:
                        dtype = np.dtype(_DTYPES.get(name, np.float64))
                        np.lib.format.write_array_header_1_0(
                            out, {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
                                  "shape": (self._n,) + self._shape[name]})
                        with open(self.parts_dir / name, "rb") as f:
                            while block := f.read(1 << 24):
                                out.write(block)
                    else:
                        np.lib.format.write_array(out, np.asanyarray(a), allow_pickle=False)
        os.replace(tmp, self.npz_path)
        for name in EPOCH_ARRAYS:
            os.unlink(self.parts_dir / name)
        self.parts_dir.rmdir()
        P = np.zeros((0, 15, 15))
        stats = position_sigma_stats(P)
        h, v = np.concatenate(self._sig_h), np.concatenate(self._sig_v)
        for key, x in (("horizontal", h), ("vertical", v)):
            if x.size:
                stats[key] = {"median": float(np.median(x)), "p95": float(np.percentile(x, 95.0)),
                              "max": float(np.max(x)), "final": float(x[-1])}
        t0, t1 = self._first_stamp, self._stamp_last
        whole = {"epochs": self._n, "start_stamp_ns": t0, "end_stamp_ns": t1, "duration_s": (t1 - t0) * 1e-9,
                 "position_sigma_m": stats}
        return thin, whole

    def close(self) -> None:
        """Close the files being written (idempotent; after an error the run's temporary folder,
        holding them, is removed)."""
        for f in self._raw.values():
            f.close()
        self._csv.close()

    def _thin_solution(self, counts) -> NavSolution:
        parts = list(self._thin)
        if self._last is not None and int(parts[-1].stamp_ns[-1]) != int(self._last.stamp_ns[0]):
            parts.append(self._last)
        sol = dataclasses.replace(
            parts[0], **{f: np.concatenate([getattr(p, f) for p in parts]) for f in EPOCH_ARRAYS})
        sensors = {}
        for name, ds in self._sensors.items():
            d0 = ds[0]
            sensors[name] = SensorDiagnostics(
                **{f: np.concatenate([getattr(d, f) for d in ds])
                   for f in ("stamp_ns", "innovation", "S", "nis", "accepted", "loglik")},
                dof=d0.dof, topic=d0.topic)
        loglik = self._loglik if sensors else float("nan")
        return dataclasses.replace(sol, sensors=sensors, loglik=loglik,
                                   counts=self._counts if counts is None else counts)


def _take(sol: NavSolution, idx: np.ndarray) -> NavSolution:
    return dataclasses.replace(sol, **{f: np.asarray(getattr(sol, f))[idx] for f in EPOCH_ARRAYS})
