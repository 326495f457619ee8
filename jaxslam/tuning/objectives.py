"""Tuning objectives over one or several missions, as pure functions of the unconstrained ``u``.

* ``"nll"``: innovation negative log-likelihood by the prediction-error decomposition
  (Schweppe 1965; thesis 5.7.3): ``-log p(y_1..N | theta) = sum_k 1/2 (nu_k^T S_k^-1 nu_k
  + log det 2 pi S_k)``, which is ``-nav.run(...).loglik`` of the ESKF or the UKF-M.
* ``"nis"``: NIS consistency (Chen et al. 2018, "Weak in the NEES?: auto-tuning Kalman filters
  with Bayesian optimization"; thesis 5.7.4): per measurement stream ``j``
  ``(log mean_k NIS_k - log d_j)^2`` plus, per innovation component ``i``,
  ``(log mean_k nu_ki^2 / S_k,ii)^2`` (each has expectation 1 for a consistent filter; the
  component terms separate horizontal from vertical sigmas, which the total NIS alone cannot).
  The log makes over- and under-confidence symmetric, the square makes it smooth.

The filter is the one ``jaxslam reprocess`` runs: for the deferred-covariance ESKF with
``filter.eskf_engine: epochs`` (the default) the epoch engine of :mod:`jaxslam.filters.nav_epochs`
(one scan step per GNSS epoch, checkpointed per epoch for reverse mode; the same filter as the
per-IMU-sample scan to ~1e-11, ~3x faster, and so are its derivatives), run with
``records=False`` (only the updates' diagnostics, one row per epoch: no block states or dense
per-slot arrays for the tangents to carry; 1 h: gradient + Fisher 48 s -> 31 s), else
``nav.run`` over the timeline (checkpointed scan).

Several missions share one ``u``: the objective is the sum over missions (one configuration
fitted to a fleet's logs). Gating is switched off (gate = inf) so the objectives are smooth.

Derivatives are taken in **forward mode** (:func:`value_grad_fisher`: one ``jvp`` of the filter
per parameter, ``vmap``-ed over the ``n`` basis tangents, so the filter's mean and covariance
recursion runs once with ``n`` tangent copies). Tuning problems have few parameters (n <~ 30)
and a long scan, the regime where reverse mode through ``lax.scan`` pays for storing or
recomputing every step (measured on a 30 s, 200 Hz mission with 6 parameters: reverse 38x the
filter's time, forward 4.6x, and a third less compilation). :data:`objective_fwdgrad` is the
objective with a custom VJP that uses this forward-mode gradient, so reverse-mode optimisers
(optimistix, jaxopt, optax) get it without tracing the scan backwards.

The same pass gives the **Fisher information** of the innovation likelihood (Gupta and Mehra
1974, "Maximum likelihood identification of dynamic systems", eq. 4.25 / Schweppe's form):
``I_ij = sum_k dnu_k/di^T S_k^-1 dnu_k/dj + 1/2 tr(S_k^-1 dS_k/di S_k^-1 dS_k/dj)`` over the
accepted updates; first derivatives only, positive semi-definite, asymptotically the Hessian of
the NLL at the optimum. :mod:`jaxslam.tuning.uncertainty` uses it for the Laplace 1-sigma.
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxslam import pipeline, runtime
from jaxslam.config import Config
from jaxslam.filters import nav, nav_epochs
from jaxslam.filters.eskf import FilterState
from jaxslam.measurements import MissionLog
from jaxslam.tuning.params import TunableSet

__all__ = [
    "MissionData",
    "Problem",
    "mission_data",
    "make_problem",
    "objective",
    "value_and_grad",
    "value_grad_fisher",
    "objective_fwdgrad",
    "nis_residuals",
    "observed_hessian",
    "run_mission",
    "nis_statistics",
    "OBJECTIVES",
    "n_measurements",
    "scaled",
]

OBJECTIVES = ("nll", "nis")


class MissionData(eqx.Module):
    """One prepared mission (pytree): the filter's input (``layout``, the GNSS epochs of
    :func:`jaxslam.filters.nav_epochs.build_epoch_layout`, for the epoch-engine ESKF; else
    ``arrays``, the dense timeline arrays of ``nav.run``; with a layout ``arrays`` holds ``has``
    only), filter parameters from the configuration (gating off), initial state and initial
    sigmas (15,); per measurement stream its degrees of freedom and name (``gnss_primary``,
    ``gnss_secondary`` or ``gnss_heading``)."""

    arrays: dict
    params: nav.NavFilterParams
    fs0: FilterState
    sigmas0: Float[Array, "15"]
    dofs: tuple[int, ...] = eqx.field(static=True)
    streams: tuple[str, ...] = eqx.field(static=True, default=())
    layout: Optional[nav_epochs.EpochLayout] = None


class Problem(eqx.Module):
    """Missions, filter core, parameter layout and objective name; ``extra`` is an optional
    static callable ``extra(phys: dict) -> scalar`` added to the objective (e.g. a sonar
    mounting term using extra parameter blocks)."""

    missions: tuple[MissionData, ...]
    core: nav.FilterCore = eqx.field(static=True)
    tunable: TunableSet = eqx.field(static=True)
    kind: str = eqx.field(static=True, default="nll")
    extra: Optional[object] = eqx.field(static=True, default=None)
    scale: float = eqx.field(static=True, default=1.0)  # objective multiplier (optimiser conditioning)


def mission_data(log: MissionLog, cfg: Config, core: nav.FilterCore) -> MissionData:
    """Prepare ``log`` once (alignment, timeline) for repeated objective evaluations."""
    prep = pipeline.prepare(log, cfg)
    params = pipeline.nav_params(cfg, prep)
    params = dataclasses.replace(
        params, gate_pos=jnp.asarray(jnp.inf), gate_heading=jnp.asarray(jnp.inf)
    )
    deferred = core.flush is not nav._identity
    fs0 = pipeline.initial_filter_state(
        prep,
        jnp.asarray(cfg.imu.initial_accel_bias, dtype=float),
        jnp.asarray(cfg.imu.initial_gyro_bias, dtype=float),
        deferred=deferred,
    )
    dense = prep.timeline.arrays()
    layout = None
    if pipeline.uses_epoch_engine(cfg, core):
        layout = nav_epochs.build_epoch_layout(
            dense, interval_s=cfg.filter.covariance_interval_s, mode=params.mode, yaw_aiding=params.yaw_aiding)
        arrays = {"has": jnp.asarray(dense["has"])}
    else:
        arrays = {k: jnp.asarray(v) for k, v in dense.items()}
    if cfg.gnss.mode == "position_heading":
        dofs, streams = (3, 1), (prep.roles[0], "gnss_heading")
    else:
        dofs, streams = (3,) * len(prep.roles), tuple(prep.roles)
    if prep.yaw_stream:  # AHRS yaw aiding: the last stream (jaxslam.filters.nav)
        dofs, streams = dofs + (1,), streams + ("imu_yaw",)
    return MissionData(
        arrays=arrays,
        params=params,
        fs0=fs0,
        sigmas0=jnp.asarray(prep.alignment.sigmas, dtype=float),
        dofs=dofs,
        streams=streams,
        layout=layout,
    )


def make_problem(
    logs: Sequence[MissionLog],
    cfg: Config,
    tunable: TunableSet,
    filter_type: str = "eskf",
    kind: str = "nll",
    extra=None,
) -> Problem:
    """A :class:`Problem` for ``logs`` under ``cfg`` (the values of keys not in ``tunable`` are
    held fixed at the configuration's)."""
    if kind not in OBJECTIVES:
        raise ValueError(f"unknown objective {kind!r}: choose one of {OBJECTIVES}")
    tunable.check(cfg)
    core = pipeline.make_core(filter_type, cfg)
    missions = tuple(mission_data(log, cfg, core) for log in logs)
    return Problem(missions=missions, core=core, tunable=tunable, kind=kind, extra=extra)


def run_mission(problem: Problem, m: MissionData, u: Float[Array, " n"]) -> nav.RunOutput:
    """The filter over mission ``m`` with parameters ``u``."""
    phys = problem.tunable.physical(u)
    params, ba, bg, s = problem.tunable.apply(m.params, m.fs0.x.ba, m.fs0.x.bg, m.sigmas0, phys)
    x0 = dataclasses.replace(m.fs0.x, ba=ba, bg=bg)
    fs0 = dataclasses.replace(m.fs0, x=x0, P=jnp.diag(s**2))
    if m.layout is not None:
        return nav_epochs.run_epochs(params, fs0, m.layout, checkpoint=True, records=False, core=problem.core)
    return nav.run(problem.core, params, fs0, m.arrays, checkpoint=True)


def nis_statistics(out: nav.RunOutput) -> list[tuple[Array, Array, Array]]:
    """Per stream: (count of accepted updates, mean NIS, mean nu_i^2 / S_ii per component (d,)).
    The diagnostics' leading axes are the slots (B, K) of ``nav.run`` or the epochs (E,) of
    ``run_epochs(records=False)``."""
    stats = []
    for d in out.diag:
        w = jnp.logical_and(d.accepted, d.attempted).astype(float)  # (B, K) or (E,)
        n = jnp.sum(w)
        nd = jnp.maximum(n, 1.0)
        mean_nis = jnp.sum(w * d.nis) / nd
        S_diag = jnp.diagonal(d.S, axis1=-2, axis2=-1)
        safe = jnp.where(w[..., None] > 0, S_diag, 1.0)
        comp = jnp.sum(w[..., None] * d.innovation**2 / safe, axis=tuple(range(w.ndim))) / nd
        stats.append((n, mean_nis, comp))
    return stats


def _nis_residuals(out: nav.RunOutput, dofs: tuple[int, ...]) -> Array:
    """The NIS objective's residuals (its least-squares form): per stream
    ``log mean NIS - log d`` and the ``log`` of each component's mean ``nu_i^2 / S_ii``."""
    res = []
    for (n, mean_nis, comp), dof in zip(nis_statistics(out), dofs):
        has = n > 0
        mn = jnp.where(has, mean_nis, float(dof))
        cp = jnp.where(has, comp, 1.0)
        res.append(jnp.concatenate([jnp.reshape(jnp.log(mn) - np.log(dof), (1,)), jnp.log(cp)]))
    return jnp.concatenate(res)


def _nis_objective(out: nav.RunOutput, dofs: tuple[int, ...]) -> Array:
    return jnp.sum(_nis_residuals(out, dofs) ** 2)


def nis_residuals(u: Float[Array, " n"], problem: Problem) -> Float[Array, " m"]:
    """Residual vector whose sum of squares is the ``"nis"`` objective of ``problem`` at ``u``
    (without ``extra``; ``problem.scale`` ignored), for least-squares drivers (optimistix
    Levenberg-Marquardt). Missions grouped as the objective evaluates them, streams in order
    within each."""

    def one(m):
        return _nis_residuals(run_mission(problem, m, u), m.dofs)

    return jnp.concatenate([jnp.reshape(r, -1) for r in _map_mission_groups(problem.missions, one)])


def _mission_groups(missions) -> list[list[MissionData]]:
    """Missions grouped by pytree structure and leaf shapes (same length, same streams):
    each group is evaluated by one ``lax.map`` over its stacked missions, so the filter is
    compiled once per group, not once per mission."""
    groups: dict = {}
    for m in missions:
        leaves, treedef = jax.tree_util.tree_flatten(m)
        key = (treedef, tuple((jnp.shape(x), jnp.result_type(x)) for x in leaves))
        groups.setdefault(key, []).append(m)
    return list(groups.values())


def _map_mission_groups(missions, fn) -> list:
    """``fn(mission)`` over every group of :func:`_mission_groups`: one output per group with a
    leading mission axis (one ``lax.map`` over the stacked missions; a group of one is called
    directly and given the axis)."""
    out = []
    for group in _mission_groups(missions):
        if len(group) == 1:
            out.append(jax.tree_util.tree_map(lambda x: x[None], fn(group[0])))
        else:
            stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *group)
            out.append(jax.lax.map(fn, stacked))
    return out


def _one_mission(problem: Problem, m: MissionData, u):
    out = run_mission(problem, m, u)
    if problem.kind == "nll":
        value = -out.loglik
    else:
        value = _nis_objective(out, m.dofs)
    innov = [(d.innovation, d.S, jnp.logical_and(d.accepted, d.attempted)) for d in out.diag]
    return value, innov


def _objective_and_innovations(u, problem: Problem):
    """The objective (without ``problem.extra``) and, per mission group and stream, the
    updates' innovations (M, ..., d), covariances (M, ..., d, d) and acceptance (M, ...)."""
    total = 0.0
    innov = []
    for values, parts in _map_mission_groups(problem.missions, lambda m: _one_mission(problem, m, u)):
        total = total + jnp.sum(values)
        innov.extend(parts)
    return total, innov


def objective(u: Float[Array, " n"], problem: Problem) -> Float[Array, ""]:
    """The objective of ``problem`` at ``u``, summed over its missions."""
    total, _ = _objective_and_innovations(u, problem)
    if problem.extra is not None:
        total = total + problem.extra(problem.tunable.physical(u))
    return problem.scale * total


def _fisher_of_stream(S, w, dnu, dS) -> Array:
    """Fisher information (n, n) of one stream's updates from the tangents ``dnu`` (n, ..., d),
    ``dS`` (n, ..., d, d) (see module docstring); ``w`` (...,) selects the accepted updates."""
    n, d = dnu.shape[0], S.shape[-1]
    S, w = S.reshape(-1, d, d), w.reshape(-1)
    dnu, dS = dnu.reshape(n, -1, d), dS.reshape(n, -1, d, d)
    Sinv = jnp.linalg.inv(jnp.where(w[:, None, None], S, jnp.eye(d, dtype=S.dtype)))
    wf = w.astype(S.dtype)
    a = jnp.einsum("kde,ike->ikd", Sinv, dnu)
    f1 = jnp.einsum("ikd,jkd,k->ij", dnu, a, wf)
    M = jnp.einsum("kde,ikef->ikdf", Sinv, dS)
    f2 = 0.5 * jnp.einsum("ikde,jked,k->ij", M, M, wf)
    return f1 + f2


def _value_grad_fisher(u: Float[Array, " n"], problem: Problem):
    """``(objective, gradient (n,), Fisher information (n, n))`` of ``problem`` at ``u``, all
    from one forward-mode pass (see module docstring), times ``problem.scale``. The Fisher
    information is that of the innovation likelihood (meaningful for ``kind="nll"``); an
    ``extra`` term adds its exact Hessian."""
    n = u.shape[0]

    def f(v):
        return _objective_and_innovations(v, problem)

    def one(t):
        return jax.jvp(f, (u,), (t,))

    (val, innov), (dval, dinnov) = jax.vmap(one)(jnp.eye(n, dtype=u.dtype))
    val = val[0]
    fisher = jnp.zeros((n, n), dtype=u.dtype)
    for (_, S, w), (dnu, dS, _) in zip(innov, dinnov):
        fisher = fisher + _fisher_of_stream(S[0], w[0], dnu, dS)
    if problem.extra is not None:
        g_extra = lambda v: problem.extra(problem.tunable.physical(v))  # noqa: E731
        v_e, d_e = jax.value_and_grad(g_extra)(u)
        val, dval = val + v_e, dval + d_e
        fisher = fisher + jax.hessian(g_extra)(u)
    s = problem.scale
    return s * val, s * dval, s * fisher


# the tangent pass's small batched products (n tangent copies of the 15x15 covariance algebra)
# kept out of XLA:CPU's YNNPACK fusions: 1.9-2.1x faster (300-600 s missions, 4 parameters, same
# results to 6e-14); see `jaxslam.runtime.NO_YNN_FUSIONS`
value_grad_fisher = eqx.filter_jit(_value_grad_fisher, compiler_options=runtime.NO_YNN_FUSIONS)


def _value_and_grad_fwd(u, problem):
    """``(objective, gradient)`` of ``problem`` at ``u`` (forward mode)."""
    v, g, _ = _value_grad_fisher(u, problem)
    return v, g


def value_and_grad(u: Float[Array, " n"], problem: Problem):
    """``(objective, gradient)`` of ``problem`` at ``u`` (forward mode; the compiled
    :func:`value_grad_fisher`, shared with the uncertainty pass)."""
    v, g, _ = value_grad_fisher(u, problem)
    return v, g


@jax.custom_vjp
def objective_fwdgrad(u: Float[Array, " n"], problem: Problem) -> Float[Array, ""]:
    """:func:`objective` whose reverse-mode derivative (``jax.grad``, what optimistix, jaxopt
    and optax take) is computed in forward mode (see module docstring). Not forward-mode
    differentiable itself (use :func:`objective` for ``jax.jvp`` / ``jax.hessian``)."""
    return objective(u, problem)


def _objective_fwdgrad_fwd(u, problem):
    v, g = _value_and_grad_fwd(u, problem)
    return v, g


def _objective_fwdgrad_bwd(g, ct):
    return ct * g, None


objective_fwdgrad.defvjp(_objective_fwdgrad_fwd, _objective_fwdgrad_bwd)


def _observed_hessian(u, problem):
    """Exact Hessian (n, n) of :func:`objective` at ``u`` (forward over forward mode; compiles
    the filter with n^2 tangents: several times slower to compile than the Fisher pass)."""
    return jax.jacfwd(lambda v: _value_and_grad_fwd(v, problem)[1])(u)


observed_hessian = eqx.filter_jit(_observed_hessian, compiler_options=runtime.NO_YNN_FUSIONS)


def n_measurements(problem: Problem) -> int:
    """Scalar GNSS measurements in the missions (the NLL grows with it)."""
    n = 0
    for m in problem.missions:
        has = np.asarray(m.arrays["has"])  # (B, K, A)
        n += 3 * int(has.sum())
    return max(n, 1)


def scaled(problem: Problem) -> Problem:
    """``problem`` with the NLL divided by its measurement count (O(1) gradients for the
    quasi-Newton drivers, whose first step is the raw gradient); the NIS objective is O(1)."""
    s = 1.0 / n_measurements(problem) if problem.kind == "nll" else 1.0
    return dataclasses.replace(problem, scale=s)


objective_jit = eqx.filter_jit(objective)
