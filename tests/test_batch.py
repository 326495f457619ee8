"""Batch reprocessing: failure isolation, index files, resume, atomicity under SIGKILL, and
bit-identical estimates between 1 worker (in process), 2 spawned workers and Ray.

Three simulated 40 s missions (``jaxslam.sim``, different seeds) and one truncated copy are
reprocessed with the ESKF. Independent references: the simulator's truth (position error against
the 1-sigma of the written covariance), numpy over the written ``P`` for the index statistics,
the stdlib ``csv`` module for index.csv. One JAX compilation cache (a temporary folder) serves
every run of the module, so only the first run compiles.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from jaxslam.batch import read_index, run_batch
from jaxslam.cli.main import main
from jaxslam.config import Config
from jaxslam.io.outputs import OUTPUT_FILES, SHARE_FILES, SMOOTHED_FILES

ROOT = Path(__file__).resolve().parents[1]
SEEDS = (1, 2, 3)
CFG = dataclasses.replace(Config(), filter=dataclasses.replace(Config().filter, type="eskf"))


@pytest.fixture(scope="module")
def missions(tmp_path_factory):
    from jaxslam.io.mcap_writer import write_mission_mcap
    from jaxslam.sim import load_scenario, simulate_mission

    d = tmp_path_factory.mktemp("missions")
    sc = load_scenario(ROOT / "examples" / "survey_sim.yaml")
    sc = dataclasses.replace(sc, duration_s=40.0, static_s=15.0)
    out = {}
    for k, seed in enumerate(SEEDS):
        m = simulate_mission(sc, seed)
        path = write_mission_mcap(d / f"m{k}.mcap", m)
        out[f"m{k}"] = (Path(path), m.truth)
    data = out["m0"][0].read_bytes()
    bad = d / "cut.mcap"
    bad.write_bytes(data[: len(data) // 2])  # truncated in the middle of a chunk
    out["cut"] = (bad, None)
    out["cache"] = tmp_path_factory.mktemp("jaxcache")
    return out


@pytest.fixture(scope="module")
def first_batch(missions, tmp_path_factory):
    """m0, cut, m1 in this process (workers=1)."""
    out = tmp_path_factory.mktemp("b1") / "batch"
    paths = [missions[k][0] for k in ("m0", "cut", "m1")]
    res = run_batch(paths, out, CFG, workers=1, cache_dir=missions["cache"], progress=False)
    return out, res


def _estimates(folder: Path) -> dict:
    with np.load(folder / "estimates.npz") as z:
        return {k: z[k] for k in z.files}


def _assert_same_estimates(a: Path, b: Path) -> None:
    ea, eb = _estimates(a), _estimates(b)
    assert ea.keys() == eb.keys()
    for k in ea:
        assert ea[k].dtype == eb[k].dtype, k
        assert ea[k].tobytes() == eb[k].tobytes(), f"{k} differs between {a} and {b}"


def test_failed_mission_is_recorded_and_the_others_complete(first_batch, missions):
    out, res = first_batch
    assert [r["name"] for r in res.records] == ["m0", "cut", "m1"]
    assert [r["status"] for r in res.records] == ["ok", "failed", "ok"]
    assert res.exit_code == 2  # every failure is bad input
    bad = res.records[1]
    assert bad["error_kind"] == "corrupt"
    assert "truncated" in bad["error"] or "damaged" in bad["error"]
    assert str(missions["cut"][0]) in bad["error"]
    assert not (out / "cut").exists()  # no folder for a failed mission
    for name in ("m0", "m1"):
        assert sorted(os.listdir(out / name)) == sorted(OUTPUT_FILES + SHARE_FILES + SMOOTHED_FILES)
    assert sorted(p.name for p in out.iterdir()) == ["index.csv", "index.html", "index.json", "m0", "m1"]


def test_index_files_agree_with_the_results(first_batch, missions):
    out, res = first_batch
    idx = read_index(out)
    assert (idx["missions"], idx["ok"], idx["failed"]) == (3, 2, 1)
    rows = list(csv.DictReader(io.StringIO((out / "index.csv").read_text(encoding="utf-8"))))
    assert [r["name"] for r in rows] == ["m0", "cut", "m1"]
    assert rows[1]["status"] == "failed" and rows[1]["error"] == idx["records"][1]["error"]
    html = (out / "index.html").read_text(encoding="utf-8")
    assert "href='m0/report.html'" in html and "href='m1/report.html'" in html
    assert "cut" in html and ("truncated" in html or "damaged" in html)
    for rec, row in zip(idx["records"], rows):
        if rec["status"] != "ok":
            continue
        e = _estimates(out / rec["name"])
        P = e["P"]
        sig_h = np.sqrt(P[:, 0, 0] + P[:, 1, 1])
        sig_v = np.sqrt(P[:, 2, 2])
        # index statistics = numpy over the written covariance (rel 1e-12)
        np.testing.assert_allclose(rec["sigma_h_median_m"], np.median(sig_h), rtol=1e-12)
        np.testing.assert_allclose(rec["sigma_h_max_m"], sig_h.max(), rtol=1e-12)
        np.testing.assert_allclose(rec["sigma_v_p95_m"], np.percentile(sig_v, 95), rtol=1e-12)
        np.testing.assert_allclose(float(row["sigma_h_median_m"]), np.median(sig_h), rtol=1e-12)
        assert rec["epochs"] == e["stamp_ns"].shape[0] == int(row["epochs"])
        nis = e["gnss_primary_nis"][e["gnss_primary_accepted"]]
        np.testing.assert_allclose(rec["nis_gnss_primary_mean"], nis.mean(), rtol=1e-12)
        assert 2.0 < rec["nis_gnss_primary_mean"] < 4.5  # chi2(3) mean 3 for a consistent filter
        # independent reference: the simulator's truth, within 4 sigma after the first 20 s
        truth = missions[rec["name"]][1]
        t = e["stamp_ns"]
        keep = t > t[0] + 20_000_000_000
        idx_t = np.searchsorted(truth.stamp_ns, t[keep])
        assert np.array_equal(truth.stamp_ns[idx_t], t[keep])
        err = e["p_ned"][keep] - truth.p_ned[idx_t]
        sig = np.sqrt(np.diagonal(P[keep], axis1=1, axis2=2)[:, :3])
        assert np.max(np.abs(err) / sig) < 5.0
        assert np.sqrt(np.mean(err[:, :2] ** 2)) < 0.05  # m, 15 mm GNSS


def test_resume_skips_done_missions_and_retries_failed(first_batch, missions, tmp_path):
    out, _ = first_batch
    before = {n: (out / n / "estimates.npz").stat().st_mtime_ns for n in ("m0", "m1")}
    paths = [missions[k][0] for k in ("m0", "cut", "m1")]
    res = run_batch(paths, out, CFG, workers=1, cache_dir=missions["cache"], progress=False)
    assert [r["status"] for r in res.records] == ["ok", "failed", "ok"]
    assert [r.get("skipped") for r in res.records] == [True, None, True]
    assert {n: (out / n / "estimates.npz").stat().st_mtime_ns for n in ("m0", "m1")} == before
    # another configuration is not "done": m0 is redone with it (same shapes: no compilation);
    # in a copy, so the first batch stays the reference of the determinism test
    out = tmp_path / "copy"
    shutil.copytree(first_batch[0], out)
    cfg2 = dataclasses.replace(CFG, filter=dataclasses.replace(CFG.filter, gating_probability=0.999))
    res = run_batch(paths[:1], out, cfg2, workers=1, cache_dir=missions["cache"], progress=False)
    assert res.records[0]["skipped"] is False and res.records[0]["status"] == "ok"
    assert "gating_probability: 0.999\n" in (out / "m0" / "config.yaml").read_text()
    # --force redoes a done mission
    res = run_batch(paths[:1], out, cfg2, workers=1, cache_dir=missions["cache"], progress=False,
                    force=True)
    assert res.records[0]["skipped"] is False and res.records[0]["status"] == "ok"


def test_a_mission_of_another_length_pays_no_compilation(first_batch, missions, tmp_path):
    """Issue 5, compile once: after the first batch (40 s missions), the first 39.5 s of m0
    (another IMU count, fix count and keyframe count, in the same shape buckets:
    `jaxslam.shapes.bucket`) is reprocessed end to end - read, filter, batch smoother, every
    output - without lowering or compiling a single XLA computation (JAX's monitoring events,
    which fire for every lowering, persistent-cache hits included). Before the smoother's graph
    was padded to a keyframe bucket, such a mission compiled ~45 computations (~10 s)."""
    import jax

    from jaxslam.io.mcap_writer import write_mission_mcap
    from jaxslam.sim import load_scenario, simulate_mission
    from jaxslam.smoother.mission import keyframe_bucket

    sc = load_scenario(ROOT / "examples" / "survey_sim.yaml")
    log = simulate_mission(dataclasses.replace(sc, duration_s=40.0, static_s=15.0), SEEDS[0]).head(39.5)
    path = write_mission_mcap(tmp_path / "short.mcap", log)
    events = []

    def listener(event, duration, **_):
        if event in ("/jax/core/compile/jaxpr_to_mlir_module_duration", "/jax/core/compile/backend_compile_duration"):
            events.append(event)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        res = run_batch([path], tmp_path / "out", CFG, workers=1, cache_dir=missions["cache"], progress=False)
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert [r["status"] for r in res.records] == ["ok"]
    summary = json.loads((tmp_path / "out" / "short" / "summary.json").read_text())
    first = json.loads((first_batch[0] / "m0" / "summary.json").read_text())
    n, n0 = summary["smoother"]["keyframes"], first["smoother"]["keyframes"]
    assert n < n0 and keyframe_bucket(n) == keyframe_bucket(n0)
    assert summary["imu"]["samples_read"] < first["imu"]["samples_read"]
    assert len(events) == 0, f"{len(events)} lowerings / compilations for a mission of another length"


def test_a_fresh_worker_process_traces_none_of_the_big_functions(first_batch, missions, tmp_path):
    """Issue 5, a worker's first mission: a fresh process with the cache of the first batch
    (which stored the exported filter engine, smoother linearisation and preintegration beside
    the compiled executables: `jaxslam.exported`) reprocesses m0 without tracing those three
    functions (JAX's trace events name every function it traces), loading them from the
    store, and writes estimates bit-identical to the first batch's."""
    script = textwrap.dedent(f"""
        import json, jax
        traced = []
        jax.monitoring.register_event_duration_secs_listener(
            lambda e, d, **kw: traced.append(kw.get("fun_name")) if e.endswith("jaxpr_trace_duration") else None)
        import dataclasses
        from jaxslam import exported
        from jaxslam.batch import run_batch
        from jaxslam.config import Config
        cfg = dataclasses.replace(Config(), filter=dataclasses.replace(Config().filter, type="eskf"))
        r = run_batch([{str(missions["m0"][0])!r}], {str(tmp_path / "out")!r}, cfg, workers=1,
                      cache_dir={str(missions["cache"])!r}, progress=False)
        print(json.dumps({{"status": r.records[0]["status"], "traced": traced, "stats": exported.stats()}}))
    """)
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["status"] == "ok"
    assert res["stats"]["loaded"] >= 3 and res["stats"]["exported"] == 0, res["stats"]
    # their executables too (no lowering, no compilation-cache lookup): none compiled here
    assert res["stats"]["executables"] >= 3 and res["stats"]["compiled"] == 0, res["stats"]
    big = {"_epochs_chunk", "graph_linearize", "_integrate"}
    assert not big & set(res["traced"]), sorted(big & set(res["traced"]))
    assert len(res["traced"]) > 0  # the listener sees the small functions it still traces
    _assert_same_estimates(first_batch[0] / "m0", tmp_path / "out" / "m0")


def test_workers_forked_from_a_fresh_driver_give_identical_estimates(first_batch, missions, tmp_path):
    """A driver that has not initialised JAX (as ``jaxslam reprocess``) forks its workers
    instead of spawning them (`worker_start_method`): no interpreter start-up and imports per
    worker; each forked worker's BLAS pool is cut to its share. Estimates bit-identical to the
    first batch's (1 worker, in process)."""
    script = textwrap.dedent(f"""
        import dataclasses, json, logging, sys
        logging.basicConfig(stream=sys.stderr, level=logging.WARNING)
        logging.getLogger("jaxslam.batch").setLevel(logging.DEBUG)
        from jaxslam.batch import run_batch
        from jaxslam.batch.runner import worker_start_method
        from jaxslam.config import Config
        cfg = dataclasses.replace(Config(), filter=dataclasses.replace(Config().filter, type="eskf"))
        method = worker_start_method()
        r = run_batch([{str(missions["m0"][0])!r}, {str(missions["m1"][0])!r}], {str(tmp_path / "out")!r}, cfg,
                      workers=2, cache_dir={str(missions["cache"])!r}, progress=True)
        print(json.dumps({{"method": method, "status": [x["status"] for x in r.records]}}))
    """)
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("JAXSLAM_WORKER_START", None)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res == {"method": "fork", "status": ["ok", "ok"]}, (res, r.stderr[-2000:])
    assert "starting 2 worker processes (fork)" in r.stderr  # the progress bar started no thread
    for name in ("m0", "m1"):
        _assert_same_estimates(first_batch[0] / name, tmp_path / "out" / name)


def test_worker_start_method_spawns_from_a_process_with_jax_initialised(monkeypatch):
    import jax

    from jaxslam.batch.runner import START_ENV_VAR, worker_start_method

    jax.numpy.zeros(1).block_until_ready()  # this pytest process has a backend
    monkeypatch.delenv(START_ENV_VAR, raising=False)
    assert worker_start_method() == "spawn"
    monkeypatch.setenv(START_ENV_VAR, "fork")  # refused: forking initialised JAX may deadlock
    assert worker_start_method() == "spawn"
    monkeypatch.setenv(START_ENV_VAR, "threads")
    with pytest.raises(ValueError, match=START_ENV_VAR):
        worker_start_method()


def test_two_workers_and_ray_give_identical_estimates(first_batch, missions, tmp_path, capsys):
    out1, _ = first_batch
    out2 = tmp_path / "pool"
    args = [str(missions[k][0]) for k in ("m0", "cut", "m1")]
    rc = main(["reprocess", *args, "-o", str(out2), "--workers", "2", "--filter", "eskf",
               "--cache-dir", str(missions["cache"]), "--json"])
    assert rc == 2
    lines = [json.loads(ln) for ln in capsys.readouterr().out.splitlines()]
    assert lines[-1]["event"] == "batch" and (lines[-1]["ok"], lines[-1]["failed"]) == (2, 1)
    assert sorted(ln["name"] for ln in lines[:-1]) == ["cut", "m0", "m1"]
    for name in ("m0", "m1"):
        _assert_same_estimates(out1 / name, out2 / name)

    # installed through the test extra; skips only without ray. Looked up, not imported: ray's
    # extension modules (its own grpc / protobuf / abseil) loaded into this process next to
    # jaxlib's made a later XLA compilation in the same pytest worker abort
    import importlib.util

    if importlib.util.find_spec("ray") is None:
        pytest.skip("ray is not installed")
    # the Ray driver is a fresh process (as on the command line): this pytest process has JAX
    # initialised, and Ray forks helpers while starting
    out3 = tmp_path / "ray"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    r = subprocess.run(
        [sys.executable, "-m", "jaxslam.cli.main", "reprocess", *args[:1], args[2], "-o", str(out3),
         "--ray", "auto", "--workers", "2", "--filter", "eskf", "--cache-dir",
         str(missions["cache"]), "--json"],
        env=env, capture_output=True, text=True, timeout=900,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(r.stdout.splitlines()[-1])["ok"] == 2
    assert [r["status"] for r in read_index(out3)["records"]] == ["ok", "ok"]
    for name in ("m0", "m1"):
        _assert_same_estimates(out1 / name, out3 / name)


def test_killed_run_leaves_no_mission_marked_done(missions, tmp_path):
    """SIGKILL while the first mission's folder is being written: nothing looks done; the next
    run removes the leftover and completes."""
    out = tmp_path / "killed"
    m0 = missions["m0"][0]
    script = textwrap.dedent(
        f"""
        import os, signal, dataclasses
        import jaxslam.report.html as h
        from jaxslam.batch import run_batch
        from jaxslam.config import Config
        def die(*a, **k):
            os.kill(os.getpid(), signal.SIGKILL)
        h.write_html_report = die
        cfg = dataclasses.replace(Config(), filter=dataclasses.replace(Config().filter, type="eskf"))
        run_batch([{str(m0)!r}], {str(out)!r}, cfg, cache_dir={str(missions["cache"])!r}, progress=False)
        """
    )
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, timeout=600)
    assert r.returncode == -signal.SIGKILL, r.stderr.decode()[-2000:]
    left = sorted(p.name for p in out.iterdir())
    assert not (out / "m0").exists()
    assert any(n.startswith("m0.partial-") for n in left), left  # the half-written folder
    assert not (out / "index.json").exists() or read_index(out)["ok"] == 0
    res = run_batch([m0], out, CFG, cache_dir=missions["cache"], progress=False)
    assert res.records[0]["status"] == "ok" and res.records[0]["skipped"] is False
    assert sorted(p.name for p in out.iterdir()) == ["index.csv", "index.html", "index.json", "m0"]


def _child_thread_env() -> dict:
    from jaxslam.batch.runner import THREAD_VARIABLES

    return {k: os.environ.get(k) for k in THREAD_VARIABLES}


def test_spawned_workers_get_one_share_of_the_native_thread_pools(monkeypatch):
    """Workers of a pool get BLAS / OpenMP thread pools of cpus // workers (the variables are read
    when the libraries load, so they must be in the environment the workers are spawned with);
    a value the user set is kept; the driver's environment is restored afterwards."""
    import concurrent.futures as cf
    import multiprocessing as mp

    from jaxslam.batch.runner import THREAD_VARIABLES, _cpu_count, worker_thread_env

    for k in THREAD_VARIABLES:
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("MKL_NUM_THREADS", "7")  # the user's choice wins
    share = str(max(1, _cpu_count() // 2))
    with worker_thread_env(2) as env:
        with cf.ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn")) as pool:
            child = pool.submit(_child_thread_env).result(timeout=120)
    expected = {k: ("7" if k == "MKL_NUM_THREADS" else share) for k in THREAD_VARIABLES}
    assert env == expected
    assert child == expected
    assert _child_thread_env() == {k: ("7" if k == "MKL_NUM_THREADS" else None) for k in THREAD_VARIABLES}
    with worker_thread_env(64):  # more workers than CPUs: one thread each, never zero
        assert os.environ["OPENBLAS_NUM_THREADS"] == "1"
