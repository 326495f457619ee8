"""Reprocessing benchmarks (issue 5): one long mission end to end, and a batch on 1 and 2 workers.

Usage::

    python benchmarks/bench_reprocess.py --smoke   # 30 s mission, batch of 4 x 20 s
    python benchmarks/bench_reprocess.py           # one hour, batches of 8 x 5 min and 8 x 30 min
    python benchmarks/bench_reprocess.py --only-batch --batch-minutes 60   # 8 one-hour missions

What is measured
----------------
* **Mission end to end**: one simulated survey (``examples/survey_sim.yaml``: 200 Hz IMU, two
  5 Hz GNSS antennas) written as ROS 2 MCAP, then ``jaxslam.batch.reprocess_mission`` (read the
  MCAP, ESKF filter, mission smoother, write every output incl. odometry.mcap, track.geojson and
  report.html) in this process, twice: the first call compiles (compile time = first - second,
  and the XLA compilations counted with ``_common.CompileCounter``), the second is the warm run
  time, split into read / filter / smoother / write stages. The smoother runs in the mode of
  ``smoother.mode`` (``--smoother batch|fixed_lag``; default batch, the configuration default;
  fixed_lag is the bounded-memory mode for long missions). The UKF-M is run on the same file in
  the same run as the peer and the ratio printed.
* **Other lengths**: the first 99 / 98 / 97 % of the same mission reprocessed after it in the
  same process (ESKF, batch smoother): missions of other lengths in the same shape buckets,
  which should compile nothing (XLA compilations counted) and cost what the warm run costs.
* **Deadlock guard**: the ESKF run again in a child process with ``JAXSLAM_XLA_CPU_POOL=default``
  (XLA's own intra-op pool instead of :mod:`jaxslam.runtime`'s one-thread pool): the ratio is
  what the guard costs.
* **Memory**: peak resident memory of ``jaxslam reprocess`` (ESKF, fixed-lag smoother, every
  output) in a fresh process for missions of several lengths (``--memory-hours``), with the
  fitted MB per hour of log: the bounded-memory claim of a 10-hour mission, measured.
* **Batch**: N copies of one simulated mission (different file names) through
  ``jaxslam.batch.run_batch``, each batch in a fresh driver process: first with 1 worker and an
  empty JAX compilation cache (the cold batch: its first mission compiles and fills the cache),
  then ``force`` reruns on 1 worker (in the driver) and 2 forked workers, both loading the
  compiled executables from the store beside the warm cache (`jaxslam.exported`), as interleaved
  pairs, (1, 2), (2, 1), ... (``--batch-pairs``; 3 by default, 1 in smoke): the speed-up is the
  median of the pairs' ratios (on this shared machine one pair's ratio moved between 1.45 and
  2.2 within an hour). Reported: batch
  wall time, speed-up 2 vs 1 worker, and per mission seconds (the first mission of the cold batch
  against the others shows what compilation costs and that later missions do not pay it). A
  worker's first mission still costs more with a warm cache (loading the executables, first
  imports and figures: 1.5-3.7 s here), once per worker process: the speed-up of n missions on 2 workers is
  bounded by ``(F + (n-1) m) / (F + (n/2-1) m)`` for a first mission F and the others m, printed
  next to it. It is therefore run for short (5 min) and realistic (30 min) missions. Before each
  pair, the machine's own 2-vs-1 scaling is measured on a fixed CPU-bound loop
  (:func:`machine_scaling`) and printed with the batch's (``batch / machine``).

The machine is shared: absolute seconds only mean something next to the ratios and the load
average printed with them (``_common.machine_info``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(__file__))

import jaxslam  # noqa: F401,E402
import numpy as np  # noqa: E402
from _common import CompileCounter, emit, machine_info, table  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def simulate(path: Path, duration_s: float, static_s: float, seed: int = 7) -> float:
    from jaxslam.io.mcap_writer import write_mission_mcap
    from jaxslam.sim import load_scenario, simulate_mission

    sc = load_scenario(ROOT / "examples" / "survey_sim.yaml")
    sc = dataclasses.replace(sc, duration_s=duration_s, static_s=static_s)
    t0 = time.perf_counter()
    log = simulate_mission(sc, seed)
    write_mission_mcap(path, log)
    return time.perf_counter() - t0


def mission_end_to_end(mcap: Path, work: Path, filt: str, smoother: str = "batch") -> dict:
    from jaxslam.batch import reprocess_mission
    from jaxslam.config import Config

    c0 = Config()
    cfg = dataclasses.replace(c0, filter=dataclasses.replace(c0.filter, type=filt),
                              smoother=dataclasses.replace(c0.smoother, mode=smoother))
    rows = []
    for k in range(2):
        with CompileCounter() as cc:
            t0 = time.perf_counter()
            s = reprocess_mission(mcap, work / f"{filt}{k}", cfg, share=True)
            sec = time.perf_counter() - t0
        rows.append({"seconds": sec, "compiles": cc.count, "compile_s": cc.seconds, **s["timings"]})
    cold, warm = rows
    return {
        "filter": filt,
        "smoother": smoother,
        "duration_s": s["duration_s"],
        "first_s": cold["seconds"],
        "warm_s": warm["seconds"],
        "compile_s": cold["seconds"] - warm["seconds"],
        "xla_compiles_first": cold["compiles"],
        "xla_compiles_warm": warm["compiles"],
        "read_s": warm["read"],
        "filter_s": warm["filter"],
        "smoother_s": warm.get("smoother"),
        "write_s": warm["write"],
        "html_s": warm.get("report_html"),
        "realtime_x": s["duration_s"] / warm["seconds"],
    }


def other_lengths(mcap: Path, work: Path, fractions=(0.99, 0.98, 0.97)) -> list[dict]:
    """The first ``fractions`` of the mission ``mcap`` (already reprocessed in this process by
    :func:`mission_end_to_end`: its computations compiled) reprocessed end to end with the ESKF
    and the batch smoother: missions of other lengths in the same shape buckets
    (`jaxslam.shapes.bucket`) should lower and compile nothing (issue 5: "missions of different
    lengths do not trigger a compilation each"). Reported per mission: keyframes and their
    bucket, XLA compilations, seconds."""
    from jaxslam.batch import reprocess_mission
    from jaxslam.config import Config
    from jaxslam.io.mcap_reader import read_mission
    from jaxslam.io.mcap_writer import write_mission_mcap
    from jaxslam.shapes import bucket

    c0 = Config()
    cfg = dataclasses.replace(c0, filter=dataclasses.replace(c0.filter, type="eskf"),
                              smoother=dataclasses.replace(c0.smoother, mode="batch"))
    log = read_mission(mcap)
    span = (int(log.imu.stamp_ns[-1]) - int(log.imu.stamp_ns[0])) * 1e-9
    rows = []
    for f in fractions:
        path = work / f"head{int(round(f * 100))}.mcap"
        write_mission_mcap(path, log.head(f * span))
        with CompileCounter() as cc:
            t0 = time.perf_counter()
            s = reprocess_mission(path, work / path.stem, cfg, share=True)
            sec = time.perf_counter() - t0
        n = s["smoother"]["keyframes"]
        rows.append({"fraction": f, "duration_s": s["duration_s"], "keyframes": n, "bucket": bucket(n),
                     "xla_compiles": cc.count, "compile_s": cc.seconds, "seconds": sec,
                     "smoother_s": s["timings"].get("smoother")})
    return rows


def mission_end_to_end_default_pool(mcap: Path, work: Path, smoother: str, timeout_s: float) -> dict:
    """:func:`mission_end_to_end` (ESKF) in a child process with ``JAXSLAM_XLA_CPU_POOL=default``:
    XLA's own multi-thread intra-op pool instead of jaxslam.runtime's one-thread pool, to show
    what the deadlock guard costs. The child is killed after ``timeout_s`` (it may deadlock:
    that is what the guard is for) and the row then says so."""
    import json
    import subprocess

    code = (
        "import json,sys\n"
        f"sys.path.insert(0,{os.path.dirname(os.path.abspath(__file__))!r})\n"
        "from pathlib import Path\n"
        "import bench_reprocess as b\n"
        f"print(json.dumps(b.mission_end_to_end(Path({str(mcap)!r}),Path({str(work / 'default_pool')!r}),'eskf',{smoother!r})))\n"
    )
    env = dict(os.environ, JAXSLAM_XLA_CPU_POOL="default")
    try:
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                           timeout=timeout_s, check=True)
    except subprocess.TimeoutExpired:
        return {"filter": "eskf (XLA default pool)", "smoother": smoother, "hung": True}
    row = json.loads(r.stdout.strip().splitlines()[-1])
    row["filter"] = "eskf (XLA default pool)"
    row["hung"] = False
    return row


def batch(mcap: Path, work: Path, n: int, pairs: int = 1, ref_loop: int = 150_000) -> list[dict]:
    """The batch of ``n`` copies of ``mcap``: a cold run (1 worker, fills the persistent cache),
    then ``pairs`` warm pairs of 1 and 2 workers, the order alternating (1, 2), (2, 1), ... so
    that a drift of the shared machine's speed during the run weighs on both sides alike; before
    each pair, :func:`machine_scaling` (``ref_loop`` iterations) measures what 2 processes get
    from this machine at that moment."""
    files = []
    for i in range(n):
        p = work / f"mission{i:02d}.mcap"
        shutil.copyfile(mcap, p)
        files.append(p)
    cache = work / "jax-cache"
    out = []
    # every batch runs in a fresh driver process (as ``jaxslam reprocess`` does), so that none
    # profits from this process's in-memory jit cache: the cold run fills the persistent cache,
    # the warm runs (1 worker: in the driver; 2: forked workers) load from it
    runs = [("cold cache, 1 worker", 1, False, None)]
    for k in range(pairs):
        order = (1, 2) if k % 2 == 0 else (2, 1)
        runs += [(f"warm, {w} worker{'s' if w > 1 else ''}", w, True, k) for w in order]
    for i, (label, workers, force, pair) in enumerate(runs):
        # the machine's own 2-vs-1 scaling, measured just before each pair
        ref = machine_scaling(ref_loop) if pair is not None and runs[i - 1][3] != pair else None
        res = _batch_subprocess(files, work / "batch", cache, workers, force)
        out.append({"run": label, "pair": pair, "workers": workers, "missions": n, "batch_s": res["seconds"],
                    "driver_s": res["driver_s"], "first_mission_s": res["mission_s"][0],
                    "other_missions_mean_s": sum(res["mission_s"][1:]) / max(1, n - 1),
                    "failed": res["failed"], "machine_2v1": None if ref is None else ref["speedup"]})
    return out


_REFERENCE_LOOP = (
    "import time\n"
    "import numpy as np\n"
    "a = np.random.default_rng(0).standard_normal((64, 64))\n"
    "t = time.perf_counter()\n"
    "s = 0.0\n"
    "for i in range({n}):\n"
    "    s += float((a @ a)[0, 0]) + sum(j * j for j in range(50))\n"
    "print(time.perf_counter() - t)\n"
)


def machine_scaling(n: int = 150_000) -> dict:
    """The machine's own speed-up of 2 processes over 1 on a fixed single-threaded CPU-bound
    loop (Python and small numpy products, like a mission's host work; BLAS pinned to one
    thread): one process alone, then two at once; ``2 t_alone / max(t_two)``. A shared 2-core
    machine does not always give 2 processes 2 cores' worth (on 2026-12-25 the same loop ran
    0.88-1.9x slower beside a copy of itself, minute to minute), so each batch pair is
    preceded by this reference, and the batch speed-up is read against it."""
    import subprocess

    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    code = _REFERENCE_LOOP.format(n=n)

    def run(k: int) -> list[float]:
        ps = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=env)
              for _ in range(k)]
        return [float(p.communicate()[0]) for p in ps]

    alone = run(1)[0]
    two = run(2)
    return {"alone_s": alone, "two_s": max(two), "speedup": 2.0 * alone / max(two)}


def _batch_subprocess(files, outdir: Path, cache: Path, workers: int, force: bool) -> dict:
    import json
    import subprocess

    code = (
        "import json,dataclasses,sys\n"
        "from jaxslam.batch import run_batch\n"
        "from jaxslam.config import Config\n"
        "cfg=dataclasses.replace(Config(),filter=dataclasses.replace(Config().filter,type='eskf'))\n"
        f"r=run_batch({[str(f) for f in files]!r},{str(outdir)!r},cfg,workers={workers},"
        f"force={force},cache_dir={str(cache)!r},progress=False)\n"
        "print(json.dumps({'seconds':r.seconds,'mission_s':[x['seconds'] for x in r.records],'failed':r.n_failed}))\n"
    )
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    res = json.loads(r.stdout.strip().splitlines()[-1])
    res["driver_s"] = time.perf_counter() - t0  # including the driver's own start-up
    return res


def peak_memory(mcap: Path, work: Path, smoother: str, segment_minutes: float | None = None) -> dict:
    """``jaxslam reprocess`` of ``mcap`` (ESKF, ``smoother``, every output) in a fresh process;
    its peak resident memory and wall time. The peak is the child's ``VmHWM`` (its own address
    space since ``exec``), not ``ru_maxrss``: Linux folds the high-water mark of the forked copy
    of this parent into the child's ``ru_maxrss`` at ``exec``, and this parent has just simulated
    the mission (earlier figures of 0.8 GB per hour were mostly that)."""
    import json
    import subprocess

    cfg = work / f"mem_{smoother}.yaml"
    cfg.write_text(f"filter:\n  type: eskf\nsmoother:\n  mode: {smoother}\n")
    out = work / f"mem_{mcap.stem}_{smoother}"
    seg = [] if segment_minutes is None else ["--segment-minutes", f"{segment_minutes:g}"]
    code = (
        "import json,resource,sys\n"
        "from jaxslam.cli.main import main\n"
        f"rc=main(['reprocess',{str(mcap)!r},'-o',{str(out)!r},'-c',{str(cfg)!r},'--share','-q',*{seg!r}])\n"
        "hwm=[l for l in open('/proc/self/status') if l.startswith('VmHWM:')]\n"
        "kb=int(hwm[0].split()[1]) if hwm else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "print(json.dumps({'rc':rc,'maxrss_kb':kb}))\n"
    )
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env=dict(os.environ, JAX_PLATFORMS="cpu"), check=True)
    res = json.loads(r.stdout.strip().splitlines()[-1])
    if res["rc"] != 0:
        raise RuntimeError(f"reprocess of {mcap} failed: {r.stderr[-2000:]}")
    shutil.rmtree(out, ignore_errors=True)
    return {"seconds": time.perf_counter() - t0, "peak_rss_mb": res["maxrss_kb"] / 1024.0}


def memory_scaling(work: Path, hours: list[float], smoother: str, segment_minutes: float | None = None,
                   smoke: bool = False) -> list[dict]:
    """Peak memory of ``jaxslam reprocess`` against mission length: what grows with the log
    (its samples, held as arrays of the used numbers, and the per-fix outputs) shows as the
    slope in MB per hour; the working set of the chunked filter and the fixed-lag smoother
    is the intercept. With ``segment_minutes`` every mission is also reprocessed segmented
    (``--segment-minutes``, the bounded-memory path), in the same run: its slope must vanish."""
    rows = []
    for h in hours:
        mcap = work / f"mem_{h:g}h.mcap"
        simulate(mcap, h * 3600.0, 60.0 if h * 3600.0 > 600 else 10.0, seed=11)
        # (smoke: the segmented path on the longest mission only)
        modes = [None] + ([segment_minutes] if segment_minutes and (not smoke or h == max(hours)) else [])
        for seg in modes:
            r = peak_memory(mcap, work, smoother, seg)
            rows.append({"hours": h, "smoother": smoother, "mode": "whole" if seg is None else f"segments of {seg:g} min",
                         "mcap_mb": mcap.stat().st_size / 2**20, **r})
        mcap.unlink()
    import numpy as np

    for mode in {r["mode"] for r in rows}:
        rs = [r for r in rows if r["mode"] == mode]
        if len(rs) < 2:
            continue
        x = np.array([r["hours"] for r in rs])
        y = np.array([r["peak_rss_mb"] for r in rs])
        slope, icpt = np.polyfit(x, y, 1)
        for r in rs:
            r["mb_per_hour_fit"] = float(slope)
            r["intercept_mb_fit"] = float(icpt)
    return rows


def _batches(work: Path, batch_n: int, lengths: list[float], pairs: int, ref_loop: int = 150_000) -> int:
    """The batch of ``batch_n`` copies of a simulated mission, once per mission length, with
    ``pairs`` interleaved warm pairs of 1 and 2 workers (the speed-up: their median ratio)."""
    for batch_s in lengths:
        short = work / f"short{batch_s:.0f}.mcap"
        simulate(short, batch_s, 10.0 if batch_s <= 600 else 60.0, seed=3)
        bw = work / f"batchwork{batch_s:.0f}"
        bw.mkdir(exist_ok=True)
        brows = batch(short, bw, batch_n, pairs, ref_loop)
        for r in brows:
            emit({"bench": "batch", "mission_s": batch_s, **r})
        table(brows, [("run", "run"), ("pair", "pair"), ("missions", "missions"), ("batch_s", "batch s"),
                      ("driver_s", "with start-up s"), ("first_mission_s", "first mission s"),
                      ("other_missions_mean_s", "other missions mean s"), ("failed", "failed"),
                      ("machine_2v1", "machine 2v1")],
              title=f"batch of {batch_n} x {batch_s:.0f} s missions (ESKF)")
        ratios = []
        for k in sorted({r["pair"] for r in brows if r["pair"] is not None}):
            one = next(r for r in brows if r["pair"] == k and r["workers"] == 1)
            two = next(r for r in brows if r["pair"] == k and r["workers"] == 2)
            ratios.append(one["batch_s"] / two["batch_s"])
        speedup = float(np.median(ratios))
        machine = [r["machine_2v1"] for r in brows if r["machine_2v1"] is not None]
        machine_med = float(np.median(machine))
        # what bounds the speed-up: with F the first mission of a worker (cache loads, imports,
        # first figures), m the others, 1 worker takes F + (n-1) m, 2 workers F + (n/2-1) m
        # plus their start-up (medians over the warm 1-worker runs)
        w1 = [r for r in brows if r["pair"] is not None and r["workers"] == 1]
        f = float(np.median([r["first_mission_s"] for r in w1]))
        m = float(np.median([r["other_missions_mean_s"] for r in w1]))
        bound = (f + (batch_n - 1) * m) / (f + (batch_n / 2 - 1) * m)
        print(f"speed-up 2 workers vs 1 (warm cache, {batch_s:.0f}-s missions): median {speedup:.2f}x over "
              f"{len(ratios)} interleaved pair(s) ({', '.join(f'{x:.2f}' for x in ratios)}; target >= 1.8 on "
              f"2 free cores; bound from the 1-worker runs' first {f:.1f} s and other missions {m:.1f} s, "
              f"without the workers' start-up: {bound:.2f}x)")
        print(f"the machine's own 2-vs-1 scaling before each pair (reference CPU loop): "
              f"{', '.join(f'{x:.2f}' for x in machine)} (median {machine_med:.2f}x); batch / machine "
              f"{speedup / machine_med:.2f}")
        emit({"bench": "batch_speedup", "mission_s": batch_s, "speedup_2_vs_1": speedup,
              "pair_ratios": ratios, "bound": bound, "machine_2v1": machine,
              "batch_over_machine": speedup / machine_med})
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--smoke", action="store_true", help="small sizes (CI)")
    ap.add_argument("--keep", metavar="DIR", help="work in DIR and keep it")
    ap.add_argument("--smoother", choices=("batch", "fixed_lag"), default=None,
                    help="smoother.mode of the end-to-end run (default: batch, the configuration default)")
    ap.add_argument("--no-batch", action="store_true", help="only the end-to-end mission")
    ap.add_argument("--memory-hours", type=float, nargs="+", metavar="H",
                    help="peak memory of reprocess (fixed-lag smoother) for missions of these lengths "
                         "(default: 0.25 0.5 1; smoke: 0.01 0.02)")
    ap.add_argument("--memory-segment-minutes", type=float, default=None, metavar="M",
                    help="the memory scaling also with --segment-minutes M (default 20; smoke 0.25)")
    ap.add_argument("--only-memory", action="store_true", help="only the memory scaling")
    ap.add_argument("--only-batch", action="store_true", help="only the batches")
    ap.add_argument("--batch-minutes", type=float, nargs="+", metavar="MIN",
                    help="mission length of the batch of 8, one batch per value (default: 5 30; "
                         "smoke: a batch of 4 x 20 s)")
    ap.add_argument("--batch-pairs", type=int, default=None, metavar="K",
                    help="interleaved warm pairs of 1 and 2 workers per batch (default 3; smoke 1)")
    args = ap.parse_args(argv)
    smoother = args.smoother or "batch"
    mission_s, batch_n = (30.0, 4) if args.smoke else (3600.0, 8)
    batch_lengths = [m * 60.0 for m in args.batch_minutes] if args.batch_minutes else (
        [20.0] if args.smoke else [300.0, 1800.0])
    pairs = args.batch_pairs or (1 if args.smoke else 3)
    ref_loop = 20_000 if args.smoke else 150_000  # the reference loop: ~0.3 s / ~2 s alone
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_reprocess_"))
    work.mkdir(parents=True, exist_ok=True)
    emit({"bench": "reprocess", "smoke": args.smoke, **machine_info()})
    try:
        if args.only_batch:
            return _batches(work, batch_n, batch_lengths, pairs, ref_loop)
        hours = args.memory_hours or ([0.01, 0.02] if args.smoke else [0.25, 0.5, 1.0])
        seg_min = args.memory_segment_minutes or (0.25 if args.smoke else 20.0)
        mrows = memory_scaling(work, hours, "fixed_lag", seg_min, smoke=args.smoke)
        for r in mrows:
            emit({"bench": "memory", **r})
        table(mrows, [("hours", "mission h"), ("mode", "mode"), ("mcap_mb", "MCAP MB"), ("peak_rss_mb", "peak RSS MB"),
                      ("seconds", "wall s")], title="peak memory of `jaxslam reprocess` (ESKF, fixed-lag smoother, all outputs)")
        if len(hours) >= 2 and max(hours) >= 0.5:  # shorter: the slope is noise
            for mode in dict.fromkeys(r["mode"] for r in mrows):
                m = next(r for r in mrows if r["mode"] == mode)
                print(f"{mode}: peak RSS ~ {m['intercept_mb_fit']:.0f} MB + {m['mb_per_hour_fit']:.0f} MB per hour of log "
                      f"(fit; projected 10 h: {m['intercept_mb_fit'] + 10 * m['mb_per_hour_fit']:.0f} MB)")
            w = [r for r in mrows if r["mode"] == "whole"]
            g = [r for r in mrows if r["mode"] != "whole"]
            if g:
                    print(f"longest mission ({w[-1]['hours']:g} h): peak RSS whole / segmented = "
                      f"{w[-1]['peak_rss_mb'] / g[-1]['peak_rss_mb']:.2f}x, wall time segmented / whole = "
                      f"{g[-1]['seconds'] / w[-1]['seconds']:.2f}x")
        if args.only_memory:
            return 0
        long = work / "long.mcap"
        sim_s = simulate(long, mission_s, 60.0 if mission_s > 600 else 10.0)
        emit({"bench": "simulate", "duration_s": mission_s, "seconds": sim_s,
              "mcap_bytes": long.stat().st_size})
        rows = [mission_end_to_end(long, work, f, smoother) for f in ("eskf", "ukfm")]
        rows.append(mission_end_to_end_default_pool(long, work, smoother, 300.0 if args.smoke else 1800.0))
        for r in rows:
            emit({"bench": "mission_end_to_end", **r})
        table(rows, [("filter", "filter"), ("duration_s", "mission s"), ("first_s", "first s"),
                     ("compile_s", "compile s"), ("warm_s", "warm s"), ("read_s", "read"),
                     ("filter_s", "filter"), ("smoother_s", "smoother"), ("write_s", "write"), ("html_s", "html"),
                     ("realtime_x", "x realtime"),
                     ("xla_compiles_warm", "compiles warm")],
              title=f"one mission end to end (read, filter, {smoother} smoother, outputs)")
        print(f"ukfm / eskf warm time: {rows[1]['warm_s'] / rows[0]['warm_s']:.2f}")
        lrows = other_lengths(long, work)
        for r in lrows:
            emit({"bench": "other_lengths", **r})
        table(lrows, [("fraction", "of the mission"), ("duration_s", "mission s"), ("keyframes", "keyframes"),
                      ("bucket", "bucket"), ("xla_compiles", "compiles"), ("compile_s", "compile s"),
                      ("seconds", "seconds"), ("smoother_s", "smoother s")],
              title=f"missions of other lengths after the first (ESKF + batch smoother; first warm "
                    f"{rows[0]['warm_s']:.2f} s, smoother {rows[0]['smoother_s']:.2f} s)")
        if rows[2]["hung"]:
            print("eskf with XLA's default intra-op pool: killed after the timeout (deadlocked?)")
        else:
            print(f"eskf warm time, jaxslam.runtime one-thread XLA pool / XLA default pool: "
                  f"{rows[0]['warm_s'] / rows[2]['warm_s']:.2f} (cost of the deadlock guard; first run "
                  f"{rows[0]['first_s'] / rows[2]['first_s']:.2f})")
        if args.no_batch:
            return 0

        _batches(work, batch_n, batch_lengths, pairs, ref_loop)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
