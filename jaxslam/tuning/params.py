"""Tunable parameters as one unconstrained vector ``u`` (thesis 5.7.3-5.7.4; dynamax-style
parameter + property trees, flattened).

Every tunable quantity is named by its configuration key (``"imu.accelerometer_noise_density"``,
``"gnss.primary.lever_arm_frd"``, ``"gnss.time_offset_s"`` ...). A :class:`ParamSpec` gives its
shape and the bijector from ``u`` to the physical value ``x``:

* ``"log"``      ``x = exp(u)``                       scales (noise densities, sigmas), x > 0
* ``"identity"`` ``x = u``                            lever arms (m, FRD), initial biases
* ``"sigmoid"``  ``x = lo + (hi - lo) / (1 + e^-u)``  bounded by physics (GNSS latency, s)
* ``"cholesky_log"`` a full covariance ``Sigma = L L^T`` (shape ``(n, n)``) from the
  ``n (n + 1) / 2`` entries of its lower-triangular Cholesky factor in row-major order of
  ``np.tril_indices(n)``, the diagonal log-parameterised: ``L_ii = exp(u_ii)``,
  ``L_ij = u_ij`` (i > j). Every ``u`` gives a symmetric positive-definite ``Sigma`` and every
  SPD ``Sigma`` has exactly one ``u`` (the Cholesky factor with a positive diagonal), so the
  map is a bijection onto the SPD cone (Pinheiro and Bates 1996, "log-Cholesky").

The *reported coordinates* of a block (:meth:`TunableSet.physical_flat`, what reports and the
Laplace 1-sigma refer to) are an elementwise function of ``u``: the physical value itself for
the elementwise bijectors, the entries of ``L`` for ``"cholesky_log"`` (labels ``key[Li,j]``).

A :class:`TunableSet` (static, hashable) lays the chosen keys out in ``u``; ``physical(u)`` maps
back to a dict of physical arrays, ``apply`` writes them into the filter inputs
(:class:`~jaxslam.filters.nav.NavFilterParams`, initial biases, initial sigmas) and
``to_config`` into a :class:`~jaxslam.config.Config`. Keys not in :data:`REGISTRY` (e.g. a sonar
mounting block) are carried as *extra* blocks: they live in ``u`` and in ``physical(u)`` and are
left for an extra objective term to use.
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxslam.config import Config
from jaxslam.filters import nav

__all__ = [
    "ParamSpec",
    "REGISTRY",
    "NOISE_KEYS",
    "TunableSet",
    "noise_keys",
    "forward",
    "inverse",
    "coordinates",
    "entry_bijectors",
]

BIJECTORS = ("log", "identity", "sigmoid", "cholesky_log")


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """One parameter block: config key, physical shape (``(n, n)`` for "cholesky_log"), bijector
    ("log" | "identity" | "sigmoid" | "cholesky_log") and the bounds of "sigmoid" (physical
    units)."""

    key: str
    shape: tuple[int, ...] = ()
    bijector: str = "log"
    lower: float = -np.inf
    upper: float = np.inf

    def __post_init__(self):
        if self.bijector not in BIJECTORS:
            raise ValueError(f"{self.key}: unknown bijector {self.bijector!r} (one of {BIJECTORS})")
        if self.bijector == "cholesky_log" and (len(self.shape) != 2 or self.shape[0] != self.shape[1]):
            raise ValueError(
                f"{self.key}: a cholesky_log block needs a square shape (n, n), got {self.shape}"
            )

    @property
    def size(self) -> int:
        """Number of entries in ``u`` (``n (n + 1) / 2`` for "cholesky_log")."""
        if self.bijector == "cholesky_log":
            n = self.shape[0]
            return n * (n + 1) // 2
        return int(np.prod(self.shape, dtype=int))

    @property
    def u_shape(self) -> tuple[int, ...]:
        """Shape of the block's slice of ``u`` as :func:`forward` takes it."""
        return (self.size,) if self.bijector == "cholesky_log" else self.shape


def _cholesky_factor(n: int, u: Array) -> Array:
    """(n, n) lower-triangular ``L`` from ``u`` (n (n + 1) / 2,): diagonal ``exp``."""
    rows, cols = np.tril_indices(n)
    return jnp.zeros((n, n), dtype=u.dtype).at[rows, cols].set(_tril_values(n, u))


def _tril_values(n: int, u: Array) -> Array:
    """Entries of ``L`` in ``np.tril_indices`` order: ``exp(u)`` on the diagonal, ``u`` below
    (double ``where``: no overflow, no NaN gradient from a large off-diagonal ``u``)."""
    rows, cols = np.tril_indices(n)
    diag = jnp.asarray(rows == cols)
    return jnp.where(diag, jnp.exp(jnp.where(diag, u, 0.0)), u)


def coordinates(spec: ParamSpec, u: Array) -> Array:
    """The block's reported coordinates, flat (elementwise in ``u``; see module docstring)."""
    if spec.bijector == "cholesky_log":
        return _tril_values(spec.shape[0], u)
    return jnp.reshape(forward(spec, u), -1)


def entry_bijectors(spec: ParamSpec) -> list[str]:
    """The elementwise bijector from each entry of ``u`` to its reported coordinate."""
    if spec.bijector == "cholesky_log":
        rows, cols = np.tril_indices(spec.shape[0])
        return ["log" if r == c else "identity" for r, c in zip(rows, cols)]
    return [spec.bijector] * spec.size


def forward(spec: ParamSpec, u: Array) -> Array:
    """Unconstrained ``u`` (shape ``spec.u_shape``) -> physical value (``spec.shape``)."""
    if spec.bijector == "cholesky_log":
        L = _cholesky_factor(spec.shape[0], u)
        return L @ L.T
    if spec.bijector == "log":
        return jnp.exp(u)
    if spec.bijector == "identity":
        return u
    if spec.bijector == "sigmoid":
        return spec.lower + (spec.upper - spec.lower) * jnp.reciprocal(1.0 + jnp.exp(-u))
    raise ValueError(f"{spec.key}: unknown bijector {spec.bijector!r}")


def inverse(spec: ParamSpec, x) -> np.ndarray:
    """Physical value -> unconstrained ``u`` (numpy; raises when ``x`` is outside the domain)."""
    x = np.asarray(x, dtype=float)
    if spec.bijector == "log":
        if np.any(~(x > 0)) or np.any(~np.isfinite(x)):
            raise ValueError(f"{spec.key}: a log-parameterised value must be finite and > 0, got {x}")
        return np.log(x)
    if spec.bijector == "identity":
        return x
    if spec.bijector == "sigmoid":
        s = (x - spec.lower) / (spec.upper - spec.lower)
        if np.any(~((s > 0) & (s < 1))):
            raise ValueError(f"{spec.key}: {x} outside its bounds ({spec.lower}, {spec.upper})")
        return np.log(s) - np.log1p(-s)
    if spec.bijector == "cholesky_log":
        n = spec.shape[0]
        ok = x.shape == (n, n) and bool(np.all(np.isfinite(x)))
        if not ok or not np.allclose(x, x.T, rtol=1e-9, atol=1e-15 * np.max(np.abs(x), initial=0.0)):
            raise ValueError(f"{spec.key}: a cholesky_log value must be a finite symmetric ({n}, {n}) matrix")
        try:
            L = np.linalg.cholesky(0.5 * (x + x.T))
        except np.linalg.LinAlgError:
            raise ValueError(f"{spec.key}: the covariance is not positive definite") from None
        rows, cols = np.tril_indices(n)
        v = L[rows, cols]
        return np.where(rows == cols, np.log(np.where(rows == cols, v, 1.0)), v)
    raise ValueError(f"{spec.key}: unknown bijector {spec.bijector!r}")


def _specs() -> dict[str, ParamSpec]:
    out = {}
    for k in (
        "imu.accelerometer_noise_density",
        "imu.gyroscope_noise_density",
        "imu.accelerometer_random_walk",
        "imu.gyroscope_random_walk",
        "imu.accelerometer_bias_tau_s",
        "imu.gyroscope_bias_tau_s",
        "initial.sigma_position_m",
        "initial.sigma_velocity_mps",
        "initial.sigma_accel_bias",
        "initial.sigma_gyro_bias",
    ):
        out[k] = ParamSpec(k)
    for ant in ("primary", "secondary"):
        for k in ("sigma_horizontal", "sigma_vertical"):
            key = f"gnss.{ant}.{k}"
            out[key] = ParamSpec(key)
        key = f"gnss.{ant}.lever_arm_frd"
        out[key] = ParamSpec(key, (3,), "identity")
    # receiver latency: physically within +-0.5 s (a fix older than that is another epoch)
    out["gnss.time_offset_s"] = ParamSpec("gnss.time_offset_s", (), "sigmoid", -0.5, 0.5)
    for k in ("imu.initial_accel_bias", "imu.initial_gyro_bias"):
        out[k] = ParamSpec(k, (3,), "identity")
    return out


#: every configuration key the filter layer knows how to tune
REGISTRY: dict[str, ParamSpec] = _specs()

#: the default set of ``jaxslam tune``: IMU densities and random walks, GNSS sigmas per antenna
NOISE_KEYS = (
    "imu.accelerometer_noise_density",
    "imu.gyroscope_noise_density",
    "imu.accelerometer_random_walk",
    "imu.gyroscope_random_walk",
    "gnss.primary.sigma_horizontal",
    "gnss.primary.sigma_vertical",
    "gnss.secondary.sigma_horizontal",
    "gnss.secondary.sigma_vertical",
)

# blocks of the 15-state initial sigma vector (ARCHITECTURE.md error-state order)
_SIGMA_SLICES = {
    "initial.sigma_position_m": slice(0, 3),
    "initial.sigma_velocity_mps": slice(3, 6),
    "initial.sigma_accel_bias": slice(9, 12),
    "initial.sigma_gyro_bias": slice(12, 15),
}


def noise_keys(cfg: Config) -> tuple[str, ...]:
    """:data:`NOISE_KEYS` without the secondary antenna when the configuration has none."""
    return tuple(k for k in NOISE_KEYS if cfg.gnss.secondary is not None or "secondary" not in k)


def _get(cfg: Config, key: str):
    obj = cfg
    for part in key.split("."):
        obj = getattr(obj, part)
    return obj


def _set(obj, parts: Sequence[str], value):
    if len(parts) == 1:
        return dataclasses.replace(obj, **{parts[0]: value})
    child = getattr(obj, parts[0])
    return dataclasses.replace(obj, **{parts[0]: _set(child, parts[1:], value)})


@dataclasses.dataclass(frozen=True)
class TunableSet:
    """The layout of ``u``: parameter blocks in order (static and hashable, so it can be a
    static argument of ``jit``)."""

    specs: tuple[ParamSpec, ...]

    @staticmethod
    def from_keys(keys: Sequence[str], extra: Sequence[ParamSpec] = ()) -> "TunableSet":
        """Blocks for configuration ``keys`` (see :data:`REGISTRY`) followed by ``extra`` blocks."""
        specs = []
        for k in keys:
            if k not in REGISTRY:
                raise KeyError(f"not a tunable key: {k!r} (known: {', '.join(sorted(REGISTRY))})")
            specs.append(REGISTRY[k])
        specs.extend(extra)
        names = [s.key for s in specs]
        if len(set(names)) != len(names):
            raise ValueError(f"a key is given twice: {names}")
        return TunableSet(tuple(specs))

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(s.key for s in self.specs)

    @property
    def size(self) -> int:
        return sum(s.size for s in self.specs)

    def offsets(self) -> list[tuple[int, int]]:
        out, i = [], 0
        for s in self.specs:
            out.append((i, i + s.size))
            i += s.size
        return out

    def labels(self) -> list[str]:
        """One name per entry of ``u``: ``key``, ``key[i]`` or, for "cholesky_log",
        ``key[Li,j]`` (entry ``(i, j)`` of the Cholesky factor)."""
        out = []
        for s in self.specs:
            if s.bijector == "cholesky_log":
                out.extend(f"{s.key}[L{i},{j}]" for i, j in zip(*np.tril_indices(s.shape[0])))
            elif s.shape == ():
                out.append(s.key)
            else:
                out.extend(f"{s.key}[{i}]" for i in range(s.size))
        return out

    def entry_bijectors(self) -> list[str]:
        """The elementwise bijector of every entry of ``u`` (see :func:`entry_bijectors`)."""
        return [b for s in self.specs for b in entry_bijectors(s)]

    def check(self, cfg: Config) -> None:
        for s in self.specs:
            if s.key in REGISTRY and s.key.startswith("gnss.secondary") and cfg.gnss.secondary is None:
                raise KeyError(f"{s.key}: the configuration has no secondary antenna")

    def initial(self, cfg: Config, extra_values: Optional[dict] = None) -> np.ndarray:
        """``u`` of the configuration's values (and of ``extra_values`` for the extra blocks)."""
        self.check(cfg)
        parts = []
        for s in self.specs:
            v = _get(cfg, s.key) if s.key in REGISTRY else (extra_values or {})[s.key]
            parts.append(np.reshape(inverse(s, v), -1))
        return np.concatenate(parts) if parts else np.zeros(0)

    def physical(self, u: Float[Array, " n"]) -> dict[str, Array]:
        """``u`` -> {key: physical value of its shape}."""
        return {
            s.key: forward(s, jnp.reshape(u[a:b], s.u_shape))
            for s, (a, b) in zip(self.specs, self.offsets())
        }

    def physical_flat(self, u: Float[Array, " n"]) -> Float[Array, " n"]:
        """The reported coordinates in the order of ``u`` (physical values; Cholesky-factor
        entries for "cholesky_log"): an elementwise map of ``u``, for the delta method."""
        return jnp.concatenate(
            [coordinates(s, u[a:b]) for s, (a, b) in zip(self.specs, self.offsets())]
        )

    def to_config(self, cfg: Config, u) -> Config:
        """``cfg`` with the registry keys replaced by ``physical(u)`` (plain floats / tuples)."""
        phys = self.physical(jnp.asarray(u))
        for s in self.specs:
            if s.key not in REGISTRY:
                continue
            v = np.asarray(phys[s.key], dtype=float)
            if v.ndim == 2:
                val = tuple(tuple(float(x) for x in row) for row in v)
            else:
                val = tuple(float(x) for x in v) if s.shape else float(v)
            cfg = _set(cfg, s.key.split("."), val)
        return cfg

    def apply(
        self,
        params: nav.NavFilterParams,
        accel_bias: Array,
        gyro_bias: Array,
        sigmas0: Array,
        phys: dict[str, Array],
    ) -> tuple[nav.NavFilterParams, Array, Array, Array]:
        """Filter inputs with the tuned values in place: (params, accel bias, gyro bias, P0 sigmas).

        The heading sigma of mode "position_heading" is left as given (it is not re-derived from
        tuned antenna sigmas)."""
        noise = params.ins.noise
        imu_map = {
            "imu.accelerometer_noise_density": "accel_nd",
            "imu.gyroscope_noise_density": "gyro_nd",
            "imu.accelerometer_random_walk": "accel_rw",
            "imu.gyroscope_random_walk": "gyro_rw",
        }
        nk = {f: phys[k] for k, f in imu_map.items() if k in phys}
        if "imu.accelerometer_bias_tau_s" in phys:
            nk["inv_tau_a"] = 1.0 / phys["imu.accelerometer_bias_tau_s"]
        if "imu.gyroscope_bias_tau_s" in phys:
            nk["inv_tau_g"] = 1.0 / phys["imu.gyroscope_bias_tau_s"]
        noise = dataclasses.replace(noise, **nk)
        g = params.gnss
        lever, sh, sv = g.lever_arm_frd, g.sigma_h, g.sigma_v
        for a, ant in enumerate(("primary", "secondary")):
            if a >= lever.shape[0]:
                continue
            if f"gnss.{ant}.lever_arm_frd" in phys:
                lever = lever.at[a].set(phys[f"gnss.{ant}.lever_arm_frd"])
            if f"gnss.{ant}.sigma_horizontal" in phys:
                sh = sh.at[a].set(phys[f"gnss.{ant}.sigma_horizontal"])
            if f"gnss.{ant}.sigma_vertical" in phys:
                sv = sv.at[a].set(phys[f"gnss.{ant}.sigma_vertical"])
        toff = phys.get("gnss.time_offset_s", g.time_offset_s)
        g = dataclasses.replace(g, lever_arm_frd=lever, sigma_h=sh, sigma_v=sv, time_offset_s=toff)
        params = dataclasses.replace(
            params, ins=dataclasses.replace(params.ins, noise=noise), gnss=g
        )
        ba = phys.get("imu.initial_accel_bias", accel_bias)
        bg = phys.get("imu.initial_gyro_bias", gyro_bias)
        s = sigmas0
        for k, sl in _SIGMA_SLICES.items():
            if k in phys:
                s = s.at[sl].set(phys[k])
        return params, ba, bg, s
