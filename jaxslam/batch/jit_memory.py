"""Bound the memory mappings a long-lived process spends on compiled XLA executables.

Every executable XLA's CPU backend compiles keeps its machine code, read-only data and data in
separate anonymous memory mappings (about three per executable here). JAX keeps executables
cached for the life of the process, and Linux caps the mappings of a process at
``vm.max_map_count`` (65530 by default): a process that compiles some 20 000 programs (a batch
of missions of many shapes, a long test session) then fails a ``mmap`` deep inside LLVM and
dies with a segmentation fault, in whatever compilation happens to come next. We measured
22 000 mappings in a pytest worker after 10 minutes of the suite.

:func:`release_compiled` drops JAX's caches (``jax.clear_caches``, then a garbage collection
frees the executables) once the process has used a given fraction of the limit; the batch
runner calls it after every mission and the test suite after every test. Later calls then
recompile (or read the persistent compilation cache); results are unchanged.
"""

from __future__ import annotations

import gc
import logging
from pathlib import Path
from typing import Optional

log = logging.getLogger(__name__)

MAPS = Path("/proc/self/maps")
MAX_MAP_COUNT = Path("/proc/sys/vm/max_map_count")


def mapping_count() -> Optional[int]:
    """Memory mappings of this process (lines of ``/proc/self/maps``); None off Linux."""
    try:
        with open(MAPS, "rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return None


def mapping_limit() -> Optional[int]:
    """``vm.max_map_count`` of this machine; None when it cannot be read."""
    try:
        return int(MAX_MAP_COUNT.read_text().strip())
    except (OSError, ValueError):
        return None


def release_compiled(fraction: float = 0.4, force: bool = False) -> bool:
    """Clear JAX's compiled-function caches when this process holds more than ``fraction`` of
    ``vm.max_map_count`` memory mappings (or always with ``force``). Returns whether it did."""
    if not force:
        n, limit = mapping_count(), mapping_limit()
        if n is None or limit is None or n <= fraction * limit:
            return False
        log.info("%d of %d memory mappings in use: clearing JAX's compiled-function caches", n, limit)
    import jax

    from jaxslam import exported

    jax.clear_caches()
    exported.forget_executables()  # the executables the store's wrappers hold
    gc.collect()
    return True


def release_heap() -> bool:
    """Give the C heap's free memory back to the operating system (glibc ``malloc_trim(0)``,
    after a garbage collection); returns whether it could (False off glibc).

    A mission's stages free hundreds of MB of host arrays and XLA buffers (chunk inputs and
    outputs, timelines, decoded messages), but glibc keeps freed blocks below its (adaptive,
    up to 32 MB) mmap threshold on the heap, where later stages of other sizes reuse them
    poorly: measured on a 2-hour mission, the resident size after the filter fell from 1295 MB
    to 737 MB with a trim, and the peak of the whole reprocess by ~200 MB. The batch runner
    calls this between the stages of a mission."""
    gc.collect()
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return False
    trim.argtypes = [ctypes.c_size_t]
    trim(0)
    return True
