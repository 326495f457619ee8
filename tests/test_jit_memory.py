"""jaxslam.batch.jit_memory: compiled executables' memory mappings are released on demand."""

import sys

import jax
import jax.numpy as jnp
import pytest

from jaxslam.batch import jit_memory

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc/self/maps is Linux's")


def _compile_many(n: int) -> list:
    fns = [jax.jit(lambda x, k=k: jnp.sin(x) * k + jnp.cos(x) ** 2) for k in range(n)]
    for k, f in enumerate(fns):
        f(jnp.ones(k + 3)).block_until_ready()  # a distinct shape: one executable each
    return fns


def test_mapping_count_and_limit_are_read():
    n, limit = jit_memory.mapping_count(), jit_memory.mapping_limit()
    assert isinstance(n, int) and n > 10
    assert isinstance(limit, int) and limit >= 1000


def test_release_frees_the_mappings_of_compiled_executables():
    jit_memory.release_compiled(force=True)
    n0 = jit_memory.mapping_count()
    fns = _compile_many(60)  # the functions stay referenced: the caches, not the objects, hold them
    n1 = jit_memory.mapping_count()
    assert n1 - n0 >= 60, (n0, n1)  # at least one mapping per executable (about three here)
    assert jit_memory.release_compiled(fraction=1.0) is False  # far below the limit: kept
    assert jit_memory.mapping_count() >= n1 - 5
    assert jit_memory.release_compiled(fraction=0.0) is True
    n2 = jit_memory.mapping_count()
    assert n2 - n0 <= 0.2 * (n1 - n0), (n0, n1, n2)
    # and the functions still work (recompiled)
    assert float(fns[5](jnp.zeros(8))[0]) == pytest.approx(1.0, abs=1e-15)


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise AssertionError("no VmRSS")


def test_release_heap_returns_freed_small_blocks_to_the_os():
    """Freed blocks below glibc's mmap threshold stay resident until trimmed: 200 MB in 64 KB
    arrays (heap, not mmap), every other one kept alive (a fragmented heap: no free top to
    shrink), the rest freed; the trim gives back at least half of the freed 100 MB."""
    import numpy as np

    jit_memory.release_heap()
    base = _rss_mb()
    blocks = [np.ones(8192) for _ in range(3200)]  # 3200 x 64 KB
    keep = blocks[1::2]
    grown = _rss_mb() - base
    assert grown > 150.0
    del blocks
    freed_but_resident = _rss_mb() - base
    assert jit_memory.release_heap() is True
    after = _rss_mb() - base
    assert freed_but_resident - after > 0.5 * 100.0, (grown, freed_but_resident, after)
    assert len(keep) == 1600 and float(sum(b[0] for b in keep[:10])) == 10.0
