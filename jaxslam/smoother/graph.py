"""Factor graphs: typed variables as ids, a values container, factor groups, and the structure
analysis done once on the host (thesis 9.2.1, 9.3.9; the jaxls / GTSAM separation of factors
and values).

* A `VarType` names a manifold (`POSE2`, `POSE3`, `vector(n)`) with its *right* retraction
  ``x (+) d = x Exp(d)`` (GTSAM's ``retract`` for Pose2/Pose3) and inverse ``local``.
* `Values` holds one stacked array per variable type, ``values[POSE3]`` of shape ``(n, 4, 4)``;
  a variable is ``(VarType, index)``.
* A `FactorKind` is a pure residual ``residual(xs, params) -> (r,)`` of a tuple of variables,
  with an optional analytic ``jacobian(xs, params) -> (r, J)`` (``J`` is ``(r, D)``, the blocks
  of each variable's right-perturbation tangent concatenated in slot order); without one the
  Jacobian is ``jax.jacfwd`` through the retraction.
* `Factors` is a batch of ``B`` factors of one kind: variable indices ``ids`` ``(B, k)`` (host
  numpy) and their `FactorData` (params, `noise.Gaussian`, optional robust loss), a pytree of
  arrays with leading axis ``B``, evaluated together with ``vmap``.
* `Graph` analyses the factors once (numpy): tangent offsets of the free variables (variables
  can be held fixed), the sparsity of the lower triangle of the Gauss-Newton Hessian
  ``H = J^T W J`` in CSC form, and per-group scatter maps from each factor's dense ``(D, D)``
  block into the CSC data.  `Graph.linearize` then assembles ``(H data, gradient J^T W r, cost)``
  in one jitted call; the graph's index arrays are *arguments* of that call (not constants), so
  problems of the same sizes share one compilation.

The cost is GTSAM's ``graph.error``: ``sum_f rho_f(||R_f r_f||)`` with ``rho = d^2/2`` for plain
Gaussian factors (thesis eq. 26 with the 1/2).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Optional

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxslam import exported
from jaxslam.lie import se2, se3
from jaxslam.shapes import device_array
from jaxslam.smoother.noise import AbstractRobustLoss, Gaussian

__all__ = [
    "VarType",
    "POSE2",
    "POSE3",
    "vector",
    "Values",
    "FactorKind",
    "FactorData",
    "Factors",
    "Graph",
    "GraphIndex",
    "linearize_group",
    "graph_cost",
    "graph_linearize",
    "graph_retract",
    "graph_step",
]


# ----------------------------------------------------------------------------- variables


@dataclasses.dataclass(frozen=True)
class VarType:
    """A kind of variable: name, tangent dimension, parameter shape, right retraction.

    ``retract(x, d) = x Exp(d)`` and ``local(x, y) = Log(x^-1 y)`` (``x + d`` and ``y - x`` on
    ``R^n``), so ``local(x, retract(x, d)) == d``."""

    name: str
    dim: int
    shape: tuple[int, ...]
    retract: Callable[[Array, Array], Array]
    local: Callable[[Array, Array], Array]
    identity: Callable[[], Array]


def _se2_retract(x, d):
    return se2.compose(x, se2.exp(d))


def _se2_local(x, y):
    return se2.log(se2.between(x, y))


def _se3_retract(x, d):
    return se3.compose(x, se3.exp(d))


def _se3_local(x, y):
    return se3.log(se3.between(x, y))


POSE2 = VarType("pose2", 3, (3, 3), _se2_retract, _se2_local, se2.identity)
"""SE(2) pose, 3x3 matrix, tangent ``[x, y, theta]`` (GTSAM Pose2, ``retract = x Expmap(d)``)."""

POSE3 = VarType("pose3", 6, (4, 4), _se3_retract, _se3_local, se3.identity)
"""SE(3) pose, 4x4 matrix, tangent ``[phi; rho]`` (GTSAM Pose3, ``retract = x Expmap(d)``)."""


def _vec_retract(x, d):
    return x + d


def _vec_local(x, y):
    return y - x


@functools.cache
def vector(n: int) -> VarType:
    """``R^n`` (biases, lever arms, velocities): ``retract = x + d``."""
    return VarType(f"r{n}", n, (n,), _vec_retract, _vec_local, lambda: jnp.zeros((n,), jnp.float64))


class Values(eqx.Module):
    """Variable values: ``arrays[var_type.name]`` is ``(n_type, *var_type.shape)``."""

    arrays: dict[str, Array]

    def __getitem__(self, vt: VarType | str) -> Array:
        return self.arrays[vt if isinstance(vt, str) else vt.name]

    def set(self, vt: VarType | str, array: Array) -> "Values":
        """A copy with ``vt``'s array replaced."""
        name = vt if isinstance(vt, str) else vt.name
        return Values({**self.arrays, name: jnp.asarray(array)})

    @staticmethod
    def create(items: Mapping[VarType, Any]) -> "Values":
        return Values({vt.name: jnp.asarray(a, dtype=jnp.float64) for vt, a in items.items()})


# ----------------------------------------------------------------------------- factors


@dataclasses.dataclass(frozen=True, eq=False)
class FactorKind:
    """A residual function of typed variables (hashed by identity: a static jit argument).

    residual(xs, params) -> (res_dim,): ``xs`` is a tuple with one parameter array per slot.
    jacobian(xs, params) -> (r, J) with ``J`` (res_dim, D), optional (else ``jacfwd``)."""

    name: str
    var_types: tuple[VarType, ...]
    res_dim: int
    residual: Callable[[tuple, Any], Array]
    jacobian: Optional[Callable[[tuple, Any], tuple[Array, Array]]] = None

    @property
    def tangent_dim(self) -> int:
        return sum(vt.dim for vt in self.var_types)

    def linearize(self, xs: tuple, params: Any) -> tuple[Float[Array, " r"], Float[Array, "r D"]]:
        """Residual and Jacobian w.r.t. the right perturbations of every slot (one factor)."""
        if self.jacobian is not None:
            return self.jacobian(xs, params)
        return self.residual(xs, params), _autodiff_jacobian(self, xs, params)


def _split(delta: Array, var_types: Sequence[VarType]) -> list[Array]:
    out, k = [], 0
    for vt in var_types:
        out.append(delta[k : k + vt.dim])
        k += vt.dim
    return out


def _autodiff_jacobian(kind: FactorKind, xs: tuple, params: Any) -> Array:
    def f(delta):
        ds = _split(delta, kind.var_types)
        moved = tuple(vt.retract(x, d) for vt, x, d in zip(kind.var_types, xs, ds))
        return kind.residual(moved, params)

    return jax.jacfwd(f)(jnp.zeros((kind.tangent_dim,), dtype=jnp.float64))


class FactorData(eqx.Module):
    """The differentiable part of a factor batch: ``params`` (pytree, leading axis B), noise
    (``sqrt_info`` (B, r, r)) and an optional robust loss (parameters (B,))."""

    params: Any
    noise: Gaussian
    robust: Optional[AbstractRobustLoss] = None


@dataclasses.dataclass(frozen=True, eq=False)
class Factors:
    """``B`` factors of one kind: ``ids`` (B, k) indices into each slot's variable type."""

    kind: FactorKind
    ids: np.ndarray
    data: FactorData

    def __post_init__(self):
        ids = np.asarray(self.ids, dtype=np.int64)
        if ids.ndim == 1:
            ids = ids[:, None]
        if ids.ndim != 2 or ids.shape[1] != len(self.kind.var_types):
            raise ValueError(f"{self.kind.name}: ids must be (B, {len(self.kind.var_types)}), got {ids.shape}")
        object.__setattr__(self, "ids", ids)

    @property
    def size(self) -> int:
        return int(self.ids.shape[0])

    @staticmethod
    def create(
        kind: FactorKind,
        ids: np.ndarray,
        params: Any,
        noise: Gaussian,
        robust: Optional[AbstractRobustLoss] = None,
    ) -> "Factors":
        """Broadcast noise and robust parameters to one per factor and build the batch."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1, len(kind.var_types))
        B = ids.shape[0]
        r = kind.res_dim
        L = jnp.broadcast_to(jnp.asarray(noise.sqrt_info, dtype=jnp.float64), (B, r, r))
        if robust is not None:
            robust = jax.tree_util.tree_map(
                lambda a: jnp.broadcast_to(jnp.asarray(a, dtype=jnp.float64), (B,)), robust
            )
        return Factors(kind, ids, FactorData(params, Gaussian(L), robust))


def linearize_group(kind: FactorKind, data: FactorData, xs: tuple):
    """Whitened, robust-reweighted linearisation of a batch (GTSAM ``Robust::WhitenSystem``).

    Returns ``Jw (B, r, D)``, ``rw (B, r)`` (scaled by ``sqrt(w)``) and the cost ``(B,)``
    ``rho(||R r||)``."""
    r, J = jax.vmap(kind.linearize)(xs, data.params)
    rw = data.noise.whiten(r)
    Jw = data.noise.whiten_jacobian(J)
    s = jnp.sum(rw * rw, axis=-1)
    if data.robust is None:
        return Jw, rw, 0.5 * s
    cost = data.robust.loss_sq(s)
    sw = jnp.sqrt(data.robust.weight(jnp.sqrt(s)))
    return Jw * sw[:, None, None], rw * sw[:, None], cost


def group_cost(kind: FactorKind, data: FactorData, xs: tuple) -> Float[Array, " B"]:
    """Per-factor cost ``rho(||R r||)`` (``||R r||^2 / 2`` without a robust loss)."""
    r = jax.vmap(kind.residual)(xs, data.params)
    rw = data.noise.whiten(r)
    s = jnp.sum(rw * rw, axis=-1)
    return 0.5 * s if data.robust is None else data.robust.loss_sq(s)


# ----------------------------------------------------------------------------- structure


class GraphIndex(eqx.Module):
    """Device-side index arrays of a `Graph` (an argument of every jitted graph function).

    ids[g][k]: (B_g,) variable index of slot k of group g.  h_src[g], h_dst[g]: entries of the
    group's flattened (B, D, D) Hessian blocks that land in the lower-triangle CSC data, and
    where.  g_dst[g]: (B_g * D_g,) gradient rows (``n`` = fixed, dropped).  tangent[t]: (n_t, d_t)
    rows of each variable's tangent in the global vector (``n`` for fixed variables)."""

    kinds: tuple[FactorKind, ...] = eqx.field(static=True)
    var_types: tuple[VarType, ...] = eqx.field(static=True)
    n: int = eqx.field(static=True)
    nnz: int = eqx.field(static=True)
    ids: tuple
    h_src: tuple
    h_dst: tuple
    g_dst: tuple
    tangent: tuple
    rows: Array  # (nnz,) row of each CSC entry
    cols: Array  # (nnz,) column of each CSC entry


class Graph:
    """A factor graph analysed once on the host.

    factors: the factor groups; variables: ``{VarType: count}``; fixed: ``{VarType: indices}``
    held constant (e.g. the first pose, to fix the gauge).  Attributes: ``n`` (size of the free
    tangent vector), ``indptr``/``indices`` (CSC pattern of the lower triangle of H, diagonal
    always present), ``diag_pos`` (n,) positions of the diagonal in the CSC data, ``offsets``
    ``{name: (count, dim) int}`` global tangent rows (-1 for fixed), ``index`` (`GraphIndex`),
    ``data`` (the factors' `FactorData`, the default for every method)."""

    def __init__(
        self,
        factors: Sequence[Factors],
        variables: Mapping[VarType, int],
        fixed: Optional[Mapping[VarType, Sequence[int]]] = None,
    ):
        self.factors = tuple(factors)
        self.var_types = tuple(variables)
        self.counts = {vt.name: int(c) for vt, c in variables.items()}
        fixed = fixed or {}
        self.fixed = {vt.name: np.zeros(self.counts[vt.name], bool) for vt in self.var_types}
        for vt, idx in fixed.items():
            self.fixed[vt.name][np.asarray(idx, dtype=np.int64)] = True
        for f in self.factors:
            for k, vt in enumerate(f.kind.var_types):
                if vt.name not in self.counts:
                    raise ValueError(f"{f.kind.name}: variable type {vt.name} not in variables")
                ids = f.ids[:, k]
                if ids.size and (ids.min() < 0 or ids.max() >= self.counts[vt.name]):
                    raise ValueError(f"{f.kind.name}: {vt.name} index out of range")
        self._analyse()
        self.data = tuple(f.data for f in self.factors)
        self._solvers: dict = {}

    # -- analysis (numpy, once)
    def _analyse(self) -> None:
        offsets, start = {}, 0
        for vt in self.var_types:
            free = ~self.fixed[vt.name]
            first = np.full(self.counts[vt.name], -1, dtype=np.int64)
            first[free] = start + vt.dim * np.arange(int(free.sum()))
            start += vt.dim * int(free.sum())
            off = first[:, None] + np.arange(vt.dim)[None, :]
            off[~free] = -1
            offsets[vt.name] = off
        n = start
        self.n, self.offsets = n, offsets

        indptr, indices, per_group = self._pattern()
        self.nnz = int(indices.size)
        self.indptr, self.indices = indptr, indices
        self.diag_pos = indptr[:-1].copy()  # the diagonal leads every column
        col_of = np.repeat(np.arange(n, dtype=np.int64), np.diff(indptr))
        h_src, h_dst, g_dst = [], [], []
        for src, dst, gd in per_group:
            order = np.argsort(dst, kind="stable")
            h_src.append(_int32(src[order]))
            h_dst.append(_int32(dst[order]))
            g_dst.append(_int32(gd))
        tangent = []
        for vt in self.var_types:
            off = offsets[vt.name].copy()
            off[off < 0] = n
            tangent.append(_int32(off))
        self.index = GraphIndex(
            kinds=tuple(f.kind for f in self.factors),
            var_types=self.var_types,
            n=n,
            nnz=self.nnz,
            ids=tuple(
                tuple(_int32(f.ids[:, k]) for k in range(f.ids.shape[1]))
                for f in self.factors
            ),
            h_src=tuple(h_src),
            h_dst=tuple(h_dst),
            g_dst=tuple(g_dst),
            tangent=tuple(tangent),
            rows=_int32(self.indices),
            cols=_int32(col_of),
        )

    def _pattern(self):
        """CSC pattern of the lower triangle of H and every group's scatter map, built on
        variable *blocks* (a free variable's ``d x d`` tangent block) so only block pairs are
        sorted: column ``c`` of block ``b`` holds the diagonal block's rows ``c..`` first, then
        the full row blocks ``b' > b`` coupled to ``b`` by some factor, in increasing order."""
        n = self.n
        blk_of, bdim, boff, nb = {}, [], [], 0
        for vt in self.var_types:
            off = self.offsets[vt.name]
            free = off[:, 0] >= 0
            ids = np.full(off.shape[0], -1, dtype=np.int64)
            ids[free] = nb + np.arange(int(free.sum()))
            nb += int(free.sum())
            blk_of[vt.name] = ids
            bdim.append(np.full(int(free.sum()), vt.dim, dtype=np.int64))
            boff.append(off[free, 0])
        bdim = np.concatenate(bdim) if bdim else np.zeros(0, np.int64)
        boff = np.concatenate(boff) if boff else np.zeros(0, np.int64)

        # off-diagonal block pairs (bc < br) coupled by a factor
        slots = []
        pair_keys = []
        for f in self.factors:
            bl = np.stack([blk_of[vt.name][f.ids[:, k]] for k, vt in enumerate(f.kind.var_types)], axis=1)
            slots.append(bl)
            k = bl.shape[1]
            for sr in range(k):
                for sc in range(k):
                    br, bc = bl[:, sr], bl[:, sc]
                    m = (br >= 0) & (bc >= 0) & (br > bc)
                    pair_keys.append(bc[m] * nb + br[m])
        ukeys = np.unique(np.concatenate(pair_keys)) if pair_keys else np.zeros(0, np.int64)
        pc, pr = np.divmod(ukeys, max(nb, 1))
        w = bdim[pr]
        cs = np.cumsum(w)
        first = np.searchsorted(pc, pc, side="left")
        before = np.where(first > 0, cs[np.maximum(first - 1, 0)], 0)
        listoff = cs - w - before  # rows of earlier off-diagonal blocks in the same block column
        S = np.bincount(pc, weights=w, minlength=nb).astype(np.int64) if nb else np.zeros(0, np.int64)

        col_blk = np.repeat(np.arange(nb), bdim)
        col_j = np.arange(n) - boff[col_blk] if n else np.zeros(0, np.int64)
        cnt = bdim[col_blk] - col_j + S[col_blk]
        indptr = np.concatenate([[0], np.cumsum(cnt)]).astype(np.int64)
        indices = np.empty(int(indptr[-1]), dtype=np.int64)
        # diagonal blocks: column c holds rows c .. end of its block
        L = bdim[col_blk] - col_j
        rep = np.repeat(np.arange(n), L)
        wthin = np.arange(int(L.sum())) - np.repeat(np.cumsum(L) - L, L)
        indices[indptr[rep] + wthin] = rep + wthin
        # off-diagonal blocks
        if ukeys.size:
            ne = bdim[pc] * bdim[pr]
            rp = np.repeat(np.arange(ukeys.size), ne)
            t = np.arange(int(ne.sum())) - np.repeat(np.cumsum(ne) - ne, ne)
            j, a = np.divmod(t, bdim[pr][rp])
            c = boff[pc][rp] + j
            indices[indptr[c] + (bdim[pc][rp] - j) + listoff[rp] + a] = boff[pr][rp] + a

        per_group = []
        for f, bl in zip(self.factors, slots):
            D = f.kind.tangent_dim
            dims = [vt.dim for vt in f.kind.var_types]
            so = np.concatenate([[0], np.cumsum(dims)[:-1]]).astype(np.int64)
            src_l, dst_l = [], []
            k = bl.shape[1]
            for sr in range(k):
                for sc in range(k):
                    br, bc = bl[:, sr], bl[:, sc]
                    A, J = np.meshgrid(np.arange(dims[sr]), np.arange(dims[sc]), indexing="ij")
                    A, J = A.reshape(-1), J.reshape(-1)
                    local = (so[sr] + A) * D + (so[sc] + J)
                    m = (br >= 0) & (bc >= 0) & (br > bc)
                    if m.any():
                        b = np.nonzero(m)[0]
                        p = np.searchsorted(ukeys, bc[b] * nb + br[b])
                        cc = boff[bc[b]][:, None] + J[None, :]
                        pos = indptr[cc] + (bdim[bc[b]][:, None] - J[None, :]) + listoff[p][:, None] + A[None, :]
                        src_l.append((b[:, None] * (D * D) + local[None, :]).reshape(-1))
                        dst_l.append(pos.reshape(-1))
                    m = (br >= 0) & (br == bc)
                    lower = A >= J
                    if m.any() and lower.any():
                        b = np.nonzero(m)[0]
                        cc = boff[bc[b]][:, None] + J[None, lower]
                        pos = indptr[cc] + (A - J)[None, lower]
                        src_l.append((b[:, None] * (D * D) + local[None, lower]).reshape(-1))
                        dst_l.append(pos.reshape(-1))
            src = np.concatenate(src_l) if src_l else np.zeros(0, np.int64)
            dst = np.concatenate(dst_l) if dst_l else np.zeros(0, np.int64)
            cols = np.concatenate(
                [self.offsets[vt.name][f.ids[:, kk]] for kk, vt in enumerate(f.kind.var_types)], axis=1
            )
            gd = cols.reshape(-1).copy()
            gd[gd < 0] = n
            per_group.append((src, dst, gd))
        return indptr, indices, per_group

    # -- conveniences
    @property
    def n_factors(self) -> int:
        return sum(f.size for f in self.factors)

    @property
    def n_vars(self) -> int:
        return sum(self.counts.values())

    def with_data(self, data: Sequence[FactorData]) -> "Graph":
        """The same structure (and cached symbolic factorisations) with other factor data."""
        g = object.__new__(Graph)
        g.__dict__.update(self.__dict__)
        g.data = tuple(data)
        return g

    def cost(self, values: Values, data: Optional[Sequence[FactorData]] = None) -> float:
        """``sum_f rho_f(||R_f r_f||)`` (GTSAM ``graph.error``)."""
        return float(graph_cost(self.index, tuple(self.data if data is None else data), values))

    def linearize(self, values: Values, data: Optional[Sequence[FactorData]] = None):
        """``(H_lower_csc_data (nnz,), gradient (n,), cost, linear_error0)`` as numpy.

        ``linear_error0 = sum_f w_f ||R_f r_f||^2 / 2`` is the linearised system's error at zero
        step (differs from the cost only with robust losses, GTSAM's ``oldLinearizedError``)."""
        H, g, c, e0 = graph_linearize(self.index, tuple(self.data if data is None else data), values)
        return np.asarray(H), np.asarray(g), float(c), float(e0)

    def retract(self, values: Values, delta: Float[Array, " n"]) -> Values:
        """``x_i (+) delta_i`` for every free variable (fixed ones unchanged)."""
        return graph_retract(self.index, values, jnp.asarray(delta, dtype=jnp.float64))

    def step(self, values: Values, delta: Float[Array, " n"], data: Optional[Sequence[FactorData]] = None):
        """`retract` then `linearize` at the new values (the optimiser's trial step: its cost
        decides acceptance, its linearisation is the next iteration's).

        Returns ``(new_values, H_data, gradient, cost, linear_error0)`` (arrays as numpy)."""
        d = tuple(self.data if data is None else data)
        # two jitted calls sharing `graph_linearize`'s compilation (the fused `graph_step` costs a
        # second full compilation of the linearisation for no measurable run-time gain)
        new = graph_retract(self.index, values, jnp.asarray(delta, dtype=jnp.float64))
        H, g, c, e0 = graph_linearize(self.index, d, new)
        return new, np.asarray(H), np.asarray(g), float(c), float(e0)

    def local(self, values: Values, other: Values) -> np.ndarray:
        """Tangent vector ``delta`` (n,) with ``retract(values, delta) ~= other`` (free variables)."""
        return np.asarray(graph_local(self.index, values, other))

    def hessian_csc(self, H_data: np.ndarray):
        """The full symmetric ``scipy.sparse.csc_matrix`` of lower-triangle data."""
        import scipy.sparse as sp

        L = sp.csc_matrix((H_data, self.indices, self.indptr), shape=(self.n, self.n))
        return (L + L.T - sp.diags(H_data[self.diag_pos])).tocsc()


def _int32(a) -> jax.Array:
    """Host index array as an int32 device array (converted by numpy and transferred: an eager
    ``jnp.asarray`` compiles a conversion per shape in every new process, `device_array`)."""
    return device_array(np.asarray(a, dtype=np.int32))


def _gather(values: Values, index: GraphIndex, g: int) -> tuple:
    kind = index.kinds[g]
    return tuple(values[vt][ids] for vt, ids in zip(kind.var_types, index.ids[g]))


@eqx.filter_jit
def graph_cost(index: GraphIndex, data: tuple, values: Values) -> Float[Array, ""]:
    """Total cost (jitted; see `Graph.cost`)."""
    total = jnp.zeros((), dtype=jnp.float64)
    for g, kind in enumerate(index.kinds):
        total = total + jnp.sum(group_cost(kind, data[g], _gather(values, index, g)))
    return total


@exported.persistent("graph_linearize", filter=True)
def graph_linearize(index: GraphIndex, data: tuple, values: Values):
    """Assemble the lower-triangle CSC data of ``H = sum J^T W J``, ``g = sum J^T W r``, the cost
    and the linearised error at zero (jitted; see `Graph.linearize`; its traced computation
    kept in `jaxslam.exported`'s store when the compilation cache is on)."""
    H = jnp.zeros((index.nnz,), dtype=jnp.float64)
    grad = jnp.zeros((index.n + 1,), dtype=jnp.float64)
    cost = jnp.zeros((), dtype=jnp.float64)
    err0 = jnp.zeros((), dtype=jnp.float64)
    for g, kind in enumerate(index.kinds):
        Jw, rw, c = linearize_group(kind, data[g], _gather(values, index, g))
        Hb = jnp.einsum("bri,brj->bij", Jw, Jw)
        gb = jnp.einsum("bri,br->bi", Jw, rw)
        H = H.at[index.h_dst[g]].add(Hb.reshape(-1)[index.h_src[g]], indices_are_sorted=True)
        grad = grad.at[index.g_dst[g]].add(gb.reshape(-1))
        cost = cost + jnp.sum(c)
        err0 = err0 + 0.5 * jnp.sum(rw * rw)
    return H, grad[: index.n], cost, err0


@exported.persistent("graph_retract", filter=True)
def graph_retract(index: GraphIndex, values: Values, delta: Float[Array, " n"]) -> Values:
    """Apply the tangent step to every variable type with ``vmap`` (fixed rows read a zero)."""
    ext = jnp.concatenate([delta, jnp.zeros((1,), dtype=delta.dtype)])
    out = dict(values.arrays)
    for vt, tan in zip(index.var_types, index.tangent):
        out[vt.name] = jax.vmap(vt.retract)(values[vt], ext[tan])
    return Values(out)


@eqx.filter_jit
def graph_step(index: GraphIndex, data: tuple, values: Values, delta: Float[Array, " n"]):
    """``new = retract(values, delta)`` and ``linearize(new)`` (see `Graph.step`)."""
    new = graph_retract(index, values, delta)
    return (new,) + graph_linearize(index, data, new)


@eqx.filter_jit
def graph_local(index: GraphIndex, values: Values, other: Values) -> Float[Array, " n"]:
    """Inverse of `graph_retract` on the free variables."""
    out = jnp.zeros((index.n + 1,), dtype=jnp.float64)
    for vt, tan in zip(index.var_types, index.tangent):
        d = jax.vmap(vt.local)(values[vt], other[vt])
        out = out.at[tan.reshape(-1)].set(d.reshape(-1))
    return out[: index.n]
