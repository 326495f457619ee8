"""jaxslam: differentiable navigation and side-scan-sonar SLAM for marine vehicles, in JAX.

Importing jaxslam changes two things in JAX:

* it enables float64 (``jax_enable_x64``): every estimator here is written for double precision
  (see ARCHITECTURE.md);
* it wraps JAX's CPU backend factory so that the CPU client, when JAX first creates it, gets a
  one-thread intra-op pool (:mod:`jaxslam.runtime`): jaxlib 0.10's batched LAPACK kernels
  deadlock a multi-thread pool. Nothing is initialised early; ``JAXSLAM_XLA_CPU_POOL=default``
  turns it off.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from jaxslam import runtime as _runtime  # noqa: E402

_runtime.install()

from jaxslam._version import __version__  # noqa: E402

__all__ = ["__version__"]
