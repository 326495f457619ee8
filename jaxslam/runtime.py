"""JAX CPU runtime guard: XLA's CPU client with a one-thread intra-op pool (jaxlib 0.10 deadlock).

Why. jaxlib 0.10.2's batched LAPACK kernels (``lapack_dtrsm_ffi`` and the other ``*_ffi``
custom calls on a batch of small matrices) split their batch with ``ParallelBatchMap`` over
XLA's intra-op thread pool and block until it is done. XLA runs independent operations of one
executable concurrently on that same pool; when as many batched LAPACK calls as the pool has
threads start together, every thread waits for work queued behind it and the process hangs at
0% CPU, forever. On a 2-core machine two vmapped ``solve_triangular`` in one jitted function
suffice (``tests/test_runtime.py`` reproduces it in a subprocess: it hangs within a second
without this guard). The test suite hit it in a tuning gradient; a reprocess, tune or calibrate
run can hit it as well. ``--xla_cpu_multi_thread_eigen=false`` does not help; the
concurrency-optimised scheduler flag only hides the simplest case.

What. XLA sizes the pool from the CPU affinity of the thread that creates the CPU client. So
:func:`install` wraps JAX's CPU backend factory: the creating thread is pinned to one CPU while
the client is built, then it and every thread the client started are given back the full CPU
set. The pool has one thread (no two blocking kernels can hold all of it), and the operating
system still spreads the process over every core: numpy/BLAS, CHOLMOD, OpenCV and the other
processes of a batch are unaffected. Nothing is initialised early: the wrapper runs when JAX
first needs its backend, so JAX options set after ``import jaxslam`` still apply.

Cost. The estimators are long scans of 15x15 algebra that XLA runs on one thread anyway;
``benchmarks/bench_reprocess.py`` measures the one-hour mission with and without the guard.

``import jaxslam`` calls :func:`install`. Set ``JAXSLAM_XLA_CPU_POOL=default`` in the
environment to leave JAX's thread pool alone (for a jaxlib without the bug). The wrapper uses
JAX's private backend registry (``jax._src.xla_bridge._backend_factories``); when that is not
there it does nothing and :func:`status` says why.
"""

from __future__ import annotations

import dataclasses
import os
import threading

__all__ = ["install", "status", "ENV_VAR", "NO_YNN_FUSIONS", "LEGACY_FUSION_EMITTERS"]

ENV_VAR = "JAXSLAM_XLA_CPU_POOL"

# Compile option (``jax.jit(..., compiler_options=NO_YNN_FUSIONS)``) for the executables whose
# small batched products XLA:CPU (jaxlib 0.10.2) would hand to its YNNPACK fusions, several times
# slower per call than its own loop fusions at these shapes: the tuning's gradient + Fisher and
# Hessian passes (`objectives.value_grad_fisher`, `observed_hessian`: the tangent copies of the
# 15x15 algebra, 1.9-2.1x faster without) and `run_filter`'s engine for the preintegrated UKF-M
# (`pipeline._run_epochs_chunk_ukfm`, sigma points: ~20 % faster). Not applied to the gradient
# the quasi-Newton drivers compile inside their own jit, nor to the tuning's forward passes.
# Not process-wide: the ESKF's forward objective is ~10 % slower without them (interleaved in
# one process, 120-600 s missions, 2026-12-21) and its `run_filter` the same either way; the
# smoothers are within noise.
NO_YNN_FUSIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}

# Compile option for the top-level IMU preintegration executables (the mission and INS/GNSS
# smoothers' `_integrate`, `benchmarks/bench_preintegration.py`; JAX refuses compile options on a
# nested jit, so `TangentPreintegration.integrate`'s own jit, mostly traced inside the callers'
# jits, has none): XLA:CPU's older elemental loop emitters instead of its MLIR fusion emitters.
# On the factored preintegration's wide SoA loop fusions they are 1.1-1.5x faster (10^5 samples,
# interleaved in one process, 2026-12-24: tangent 78 -> 54 ms, manifold 38 -> 32 ms; 2500
# intervals of 40: 93 -> 69 ms), with bit-identical results. Not process-wide: the ESKF's
# forward objective was ~1.5x slower with it (bench_tuning, 120 s mission, same day).
LEGACY_FUSION_EMITTERS = {"xla_cpu_use_fusion_emitters": False}

_state = {"installed": False, "reason": "not installed", "pinned_init": False}
_lock = threading.Lock()


def status() -> dict:
    """``{"installed": bool, "reason": str, "pinned_init": bool}``: whether the wrapper is in
    place, why not, and whether the CPU client was created through it (pinned)."""
    return dict(_state)


def _threads() -> set[int]:
    try:
        return {int(t) for t in os.listdir("/proc/self/task")}
    except OSError:
        return set()


def _wrap(factory):
    def make_cpu_client_one_thread_pool(*args, **kwargs):
        try:
            allowed = os.sched_getaffinity(0)
        except OSError:
            return factory(*args, **kwargs)
        if len(allowed) <= 1:  # already one CPU: the pool has one thread
            return factory(*args, **kwargs)
        before = _threads()
        os.sched_setaffinity(0, {min(allowed)})
        try:
            client = factory(*args, **kwargs)
        finally:
            os.sched_setaffinity(0, allowed)
            for tid in _threads() - before:  # the client's own threads: back to every CPU
                try:
                    os.sched_setaffinity(tid, allowed)
                except OSError:  # a thread that already ended
                    pass
        _state["pinned_init"] = True
        return client

    return make_cpu_client_one_thread_pool


def install() -> bool:
    """Wrap JAX's CPU backend factory (see the module docstring); idempotent. Returns whether
    the wrapper is in place. Does nothing when ``JAXSLAM_XLA_CPU_POOL=default``, when the
    platform has no ``sched_setaffinity`` (not Linux) or when JAX's backend is already
    initialised (too late: call it, or ``import jaxslam``, before the first JAX computation)."""
    with _lock:
        if _state["installed"]:
            return True
        if os.environ.get(ENV_VAR, "").strip().lower() == "default":
            _state["reason"] = f"{ENV_VAR}=default"
            return False
        if not hasattr(os, "sched_setaffinity"):
            _state["reason"] = "no sched_setaffinity on this platform"
            return False
        try:
            from jax._src import xla_bridge as xb

            if xb.backends_are_initialized():
                _state["reason"] = "JAX backend already initialised before jaxslam was imported"
                return False
            reg = xb._backend_factories["cpu"]
            xb._backend_factories["cpu"] = dataclasses.replace(reg, factory=_wrap(reg.factory))
        except Exception as e:  # noqa: BLE001 - a JAX without this private registry
            _state["reason"] = f"JAX backend registry not found: {type(e).__name__}: {e}"
            return False
        _state.update(installed=True, reason="installed")
        return True
