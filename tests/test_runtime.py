"""jaxslam.runtime: the CPU client's one-thread intra-op pool keeps jaxlib 0.10.2's batched LAPACK
kernels from deadlocking.

The reproducer runs in a subprocess with every CPU of the machine (conftest pins this worker to
one, and a process that sees one CPU never hangs): four independent vmapped triangular solves in
one jitted function, 200 times. Without the guard it hangs within a second on a 2-core machine
(killed after HANG_S); with it, it finishes in a few seconds. The timeout only detects the hang,
it does not assert speed."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

HANG_S = 25.0  # the reproducer needs ~3 s with the guard; hung runs are killed after this
DONE_S = 240.0  # generous bound for a loaded machine

_SCRIPT = textwrap.dedent(
    """
    import json, os, sys
    os.sched_setaffinity(0, range(os.cpu_count()))  # this test's worker is pinned to one CPU
    import jaxslam, jax, jax.numpy as jnp
    from jax.scipy.linalg import solve_triangular

    def f(A, B, b):
        s1 = jax.vmap(lambda a, c: solve_triangular(a, c, lower=True))(A, b)
        s2 = jax.vmap(lambda a, c: solve_triangular(a, c, lower=False))(B, b)
        s3 = jax.vmap(lambda a, c: solve_triangular(a, c, lower=True, trans=1))(A, b)
        s4 = jax.vmap(lambda a, c: solve_triangular(a, c, lower=False, trans=1))(B, b)
        return s1, s2, s3, s4

    g = jax.jit(f)
    A = jnp.tril(jnp.ones((4000, 15, 15))) + 3 * jnp.eye(15)
    B = jnp.swapaxes(A, 1, 2)
    b = jnp.ones((4000, 15, 3))
    for i in range(200):
        out = jax.block_until_ready(g(A + i * 1e-9, B, b))
    masks = set()
    for tid in os.listdir("/proc/self/task"):
        try:
            masks.add(tuple(sorted(os.sched_getaffinity(int(tid)))))
        except OSError:
            pass
    print(json.dumps({"status": jaxslam.runtime.status(), "masks": sorted(masks),
                      "x": float(out[0][0, 0, 0]), "cpus": sorted(os.sched_getaffinity(0))}))
    """
)


def _run(env_extra: dict, timeout: float):
    env = {**os.environ, **env_extra}
    env.pop("XLA_FLAGS", None)
    return subprocess.run([sys.executable, "-c", _SCRIPT], env=env, capture_output=True, text=True, timeout=timeout)


needs_two_cpus = pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or (os.cpu_count() or 1) < 2,
                                    reason="the deadlock needs a pool of two threads or more")


@needs_two_cpus
def test_guard_runs_concurrent_batched_lapack_kernels():
    p = _run({"JAXSLAM_XLA_CPU_POOL": ""}, DONE_S)
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads(p.stdout.strip().splitlines()[-1])
    assert res["status"] == {"installed": True, "reason": "installed", "pinned_init": True}
    # first entry of L^-1 b of the last call: 1 / L[0, 0], L[0, 0] = 1 + 3 + 199e-9
    assert res["x"] == pytest.approx(1.0 / (4.0 + 199e-9), rel=1e-13)
    # the guard only shapes the pool: every thread of the process may still run on every CPU
    assert res["masks"] == [res["cpus"]] and len(res["cpus"]) >= 2


@needs_two_cpus
def test_without_guard_the_reproducer_deadlocks():
    """The control: the reproducer does hang on this jaxlib without the guard, so the test above
    tests the guard. If this fails, jaxlib has been fixed and jaxslam.runtime can go."""
    try:
        p = _run({"JAXSLAM_XLA_CPU_POOL": "default"}, HANG_S)
    except subprocess.TimeoutExpired:
        return
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads(p.stdout.strip().splitlines()[-1])
    assert res["status"]["installed"] is False
    pytest.fail(f"200 runs finished without the guard: the deadlock is gone from this jaxlib ({p.stdout[-200:]})")


def test_install_is_idempotent_and_reports():
    import jaxslam.runtime as rt

    assert rt.install() is rt.status()["installed"]
    st = rt.status()
    assert set(st) == {"installed", "reason", "pinned_init"}
    if st["installed"]:
        assert st["reason"] == "installed"


def test_no_ynn_fusions_option_keeps_batched_products_out_of_ynnpack():
    """``runtime.NO_YNN_FUSIONS`` as a jit compile option: a vmapped 15x15 product compiles to
    XLA's own fusions (no ``__ynn_fusion``), the same value; the control without it shows this
    jaxlib does fuse it into YNNPACK (if that fails, jaxlib changed and the option may go)."""
    import jax
    import jax.numpy as jnp

    import jaxslam.runtime as rt

    def f(a, b):
        return jnp.einsum("kij,kjl->kil", a, b) + 1.0

    a = jnp.ones((64, 15, 15)) * 0.5
    b = jnp.ones((64, 15, 15)) * 2.0
    plain = jax.jit(f).lower(a, b).compile()
    off = jax.jit(f, compiler_options=rt.NO_YNN_FUSIONS).lower(a, b).compile()
    assert off.as_text().count('"kind":"__ynn_fusion"') == 0
    assert plain.as_text().count('"kind":"__ynn_fusion"') > 0
    np.testing.assert_array_equal(np.asarray(off(a, b)), np.full((64, 15, 15), 16.0))
