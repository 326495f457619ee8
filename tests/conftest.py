"""Test configuration: float64 everywhere, shared data folder from the environment."""

import os
from pathlib import Path


def _pin_xdist_worker() -> None:
    """Pin each pytest-xdist worker to one CPU of its own, before JAX creates its CPU client.

    jaxlib 0.10.2's batched LAPACK kernels (e.g. ``lapack_dtrsm_ffi`` of a vmapped triangular
    solve) split their batch over XLA's intra-op thread pool and block until the pieces are done;
    when the thunk executor runs two such kernels at once on a pool of two threads (a 2-core
    machine), both threads wait for work that no thread is left to run and the process hangs
    for ever at 0% CPU (seen in CI in test_tuning's gradient test; reproduced standalone by four
    independent vmapped ``solve_triangular`` in one jit; ``--xla_cpu_multi_thread_eigen=false``
    does not help). A worker that sees one CPU gets a pool of one, where the kernels run inline:
    no hang, and with one worker per core the suite loses no throughput. ``import jaxslam``
    guards the same way without pinning the process (:mod:`jaxslam.runtime`); the pin stays
    here because some tests import JAX code before jaxslam, and so that the two workers do not
    compete for one core."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    if not worker.startswith("gw") or not hasattr(os, "sched_setaffinity"):
        return
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) > 1:
        os.sched_setaffinity(0, {cpus[int(worker[2:]) % len(cpus)]})


_pin_xdist_worker()

import jax  # noqa: E402  (after the pinning: the CPU client sizes its thread pool from it)
import pytest  # noqa: E402

from jaxslam.batch.jit_memory import release_compiled  # noqa: E402

jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The reference-data folder (``JAXSLAM_SHARED_DATA``; ``.ci/run`` sets it to ../shared/data).

    Under CI (``CI=true``) a missing folder is a failure; elsewhere the tests that need it skip."""
    env = os.environ.get("JAXSLAM_SHARED_DATA")
    path = Path(env) if env else Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
    if not path.is_dir():
        if os.environ.get("CI") == "true":
            pytest.fail(f"reference data folder {path} is missing (JAXSLAM_SHARED_DATA)")
        pytest.skip(f"reference data folder {path} not present")
    return path


def require_file(path: Path) -> Path:
    """Return ``path``; fail under CI when it is missing, skip elsewhere."""
    if not path.exists():
        if os.environ.get("CI") == "true":
            pytest.fail(f"reference file {path} is missing")
        pytest.skip(f"reference file {path} not present")
    return path


@pytest.fixture(autouse=True)
def _no_leaked_compilation_cache():
    """Every test leaves JAX's persistent compilation cache as it found it (off): a test that
    switched it on for the rest of its worker process would make later, unrelated tests write
    their executables into a temporary folder (and hit JAX's rare serialisation crashes)."""
    yield
    # compiled executables hold ~3 memory mappings each: a worker that kept them all would cross
    # vm.max_map_count (65530) ~25 min into the suite and segfault in LLVM's next mmap
    # (jaxslam.batch.jit_memory); past 40% of the limit the caches are dropped
    release_compiled()
    leaked = jax.config.jax_compilation_cache_dir
    if leaked is not None:
        from jax._src import compilation_cache as _cc

        jax.config.update("jax_compilation_cache_dir", None)
        _cc.reset_cache()
        pytest.fail(f"the test left the JAX compilation cache on ({leaked})")
    from jaxslam import exported

    if exported.store_dir() is not None:  # on with the cache (batch.enable_compilation_cache)
        left = exported.store_dir()
        exported.disable()
        pytest.fail(f"the test left the store of exported computations on ({left})")
    import sys

    if "ray._raylet" in sys.modules:  # ray's native libraries next to jaxlib's: later compiles abort
        pytest.fail("the test imported ray into the pytest process (run Ray drivers in a subprocess)")
