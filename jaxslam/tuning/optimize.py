"""Optimiser drivers chosen by name, over an objective ``f(u, args) -> scalar`` (traceable).

Methods:

* ``"bfgs"``     optimistix BFGS (quasi-Newton, backtracking line search);
* ``"lbfgsb"``   jaxopt L-BFGS-B with box bounds on ``u`` (``bounds=(lower, upper)``);
* ``"adam"``     optax Adam (fixed learning rate, stops on the gradient norm);
* ``"lbfgs"``    optax L-BFGS with zoom line search;
* ``"newton"``   damped saddle-free Newton (``|H|`` through its eigenvalues, step halving);
  few-parameter problems; a pure function (:func:`newton`) that ``vmap`` batches over missions;
* ``"nelder-mead"`` scipy's derivative-free simplex (the baseline of the benchmark);
* ``"lm"``       optimistix Levenberg-Marquardt on a least-squares form ``r(u, args)`` (vector)
  (:func:`minimize_least_squares`; in :func:`fit` the NIS objective's residuals, whose sum of
  squares it is); Jacobians by forward mode;
* ``"scoring"``  Fisher scoring with Levenberg-Marquardt damping (:func:`minimize_scoring`), for
  the innovation NLL of a tuning :class:`~jaxslam.tuning.objectives.Problem` only: each step
  solves ``(I + lambda diag I) d = -g`` with the Fisher information ``I`` from the same
  forward-mode pass as the gradient (Gupta and Mehra 1974's "modified Newton-Raphson"), so it
  converges in a handful of iterations where BFGS needs tens to hundreds. The default of
  :func:`fit` for ``objective="nll"``.

Every driver returns an :class:`OptResult` with the convergence history (objective at every
evaluation the solver made), ``converged`` and a message that says why not when it did not.
:func:`minimize_restarts` runs several initial points and keeps the best.

``f`` and ``args`` are passed separately (and ``f`` should be a module-level function) so the
compiled solver is cached across calls with different data of the same shapes.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import time
from typing import Callable, Optional, Sequence, Union

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "OptResult", "TuningResult", "METHODS", "minimize", "minimize_restarts", "minimize_scoring",
    "minimize_least_squares",
    "newton", "forward_value_and_grad", "fit", "nis_summary",
]

log = logging.getLogger("jaxslam.tuning")

METHODS = ("scoring", "lm", "bfgs", "lbfgsb", "adam", "lbfgs", "newton", "nelder-mead")


@dataclasses.dataclass
class OptResult:
    """Result of one optimisation. ``history``: objective at each evaluation (in order)."""

    x: np.ndarray
    fun: float
    converged: bool
    n_iter: int
    n_eval: int
    history: list
    message: str
    seconds: float
    method: str
    restarts: list = dataclasses.field(default_factory=list)  # (initial x, fun, converged)
    stages: list = dataclasses.field(default_factory=list)  # earlier stages (warm start): dicts
    fisher: Optional[np.ndarray] = None  # Fisher information (scoring: at x, or before its final step)
    nis: Optional[dict] = None  # NIS summary at x when the driver computed it (scoring's final check)


# ---- evaluation recording (host callback inside the compiled solvers) ------------------------
_HISTORY: list = []


def _record(v):
    _HISTORY.append(float(v))
    log.info("evaluation %d: objective %.9g", len(_HISTORY), _HISTORY[-1])


def _recorded(u, f_args):
    f, args = f_args
    v = f(u, args)
    jax.debug.callback(_record, v)
    return v


# ---- drivers ---------------------------------------------------------------------------------
def _bfgs(f, x0, args, maxiter, tol, **_):
    import optimistix as optx

    solver = optx.BFGS(rtol=tol, atol=tol)
    sol = optx.minimise(
        _recorded, solver, jnp.asarray(x0), args=(f, args), max_steps=maxiter, throw=False
    )
    ok = bool(sol.result == optx.RESULTS.successful)
    n = int(sol.stats["num_steps"])
    msg = "converged" if ok else f"optimistix BFGS stopped unconverged after {n} steps ({sol.result})"
    return np.asarray(sol.value), ok, n, msg


@functools.lru_cache(maxsize=None)
def _lbfgsb_solver(f, maxiter: int, tol: float):
    import jaxopt

    def fun(u, args):
        return _recorded(u, (f, args))

    return jaxopt.LBFGSB(fun=fun, maxiter=maxiter, tol=tol)


def _lbfgsb(f, x0, args, maxiter, tol, bounds=None, **_):
    solver = _lbfgsb_solver(f, maxiter, tol)  # cached: one compilation per objective
    x0 = jnp.asarray(x0)
    if bounds is None:
        bounds = (jnp.full_like(x0, -jnp.inf), jnp.full_like(x0, jnp.inf))
    res = solver.run(x0, bounds=(jnp.asarray(bounds[0]), jnp.asarray(bounds[1])), args=args)
    err = float(res.state.error)
    ok = err <= tol
    msg = "converged" if ok else f"projected-gradient norm {err:.3g} > tol {tol:g}"
    return np.asarray(res.params), ok, int(res.state.iter_num), msg


@functools.lru_cache(maxsize=None)
def _optax_opt(name: str, lr: float):
    import optax

    if name == "adam":
        return optax.adam(lr)
    return optax.lbfgs()


@eqx.filter_jit
def _optax_step(u, state, f, args, name, lr):
    import optax

    opt = _optax_opt(name, lr)
    value_fn = lambda x: f(x, args)  # noqa: E731
    if name == "lbfgs":
        v, g = optax.value_and_grad_from_state(value_fn)(u, state=state)
        upd, state = opt.update(g, state, u, value=v, grad=g, value_fn=value_fn)
    else:
        v, g = jax.value_and_grad(value_fn)(u)
        upd, state = opt.update(g, state, u)
    return optax.apply_updates(u, upd), state, v, jnp.linalg.norm(g)


def _optax(f, x0, args, maxiter, tol, method="adam", learning_rate=0.05, **_):
    lr = float(learning_rate) if method == "adam" else 0.0
    opt = _optax_opt(method, lr)
    u = jnp.asarray(x0)
    state = opt.init(u)
    gnorm = np.inf
    it = 0
    for it in range(1, maxiter + 1):
        u_new, state, v, gn = _optax_step(u, state, f, args, method, lr)
        _HISTORY.append(float(v))
        gnorm = float(gn)
        if gnorm <= tol:
            break  # the gradient at ``u`` is small: keep ``u``
        u = u_new
    ok = gnorm <= tol
    msg = "converged" if ok else f"gradient norm {gnorm:.3g} > tol {tol:g} after {it} steps"
    return np.asarray(u), ok, it, msg


def forward_value_and_grad(f: Callable) -> Callable:
    """``(u, args) -> (f(u, args), grad_u f)`` in forward mode: one ``jvp`` per parameter,
    ``vmap``-ed over the basis tangents (the primal runs once). For few parameters and long
    scans (the tuning objectives) this is much cheaper than reverse mode."""

    def vg(u, args):
        eye = jnp.eye(u.shape[0], dtype=u.dtype)
        vals, ders = jax.vmap(lambda t: jax.jvp(lambda v: f(v, args), (u,), (t,)))(eye)
        return vals[0], ders

    return vg


def newton(f: Callable, u0, args, steps: int = 8, floor: float = 1e-8):
    """Damped saddle-free Newton: ``d = -V |Lambda|^-1 V^T g`` (eigenvalues floored at
    ``floor * max|lambda|``), then the best of ``u + d, u + d/2, u + d/4, u`` (never uphill).
    Pure and fixed-length (``lax.scan``), so ``jax.vmap`` batches it. Returns ``(u, f(u), |g|)``.
    Gradient and Hessian in forward mode (few parameters); ``f`` must be forward-mode
    differentiable (e.g. :func:`jaxslam.tuning.objectives.objective`)."""
    vg = forward_value_and_grad(f)
    hess = jax.jacfwd(lambda u, a: vg(u, a)[1])

    def body(u, _):
        v, g = vg(u, args)
        H = hess(u, args)
        lam, V = jnp.linalg.eigh(0.5 * (H + H.T))
        a = jnp.maximum(jnp.abs(lam), floor * jnp.max(jnp.abs(lam)))
        d = -V @ ((V.T @ g) / a)
        cands = jnp.stack([u + d, u + 0.5 * d, u + 0.25 * d, u])
        vals = jax.vmap(lambda x: f(x, args))(cands)
        vals = jnp.where(jnp.isfinite(vals), vals, jnp.inf)
        return cands[jnp.argmin(vals)], None

    u, _ = jax.lax.scan(body, jnp.asarray(u0), None, length=steps)
    v, g = vg(u, args)
    return u, v, jnp.linalg.norm(g)


@functools.partial(jax.jit, static_argnums=(0, 3))
def _newton_jit(f, u0, args, steps):
    return newton(f, u0, args, steps)


def _newton(f, x0, args, maxiter, tol, **_):
    steps = min(maxiter, 12)
    u, v, gn = _newton_jit(f, jnp.asarray(x0), args, steps)
    _HISTORY.append(float(v))
    ok = float(gn) <= tol
    msg = "converged" if ok else f"gradient norm {float(gn):.3g} > tol {tol:g} after {steps} Newton steps"
    return np.asarray(u), ok, steps, msg


def _nelder_mead(f, x0, args, maxiter, tol, **_):
    from scipy.optimize import minimize as sp_minimize

    fj = eqx.filter_jit(f)

    def fun(x):
        v = float(fj(jnp.asarray(x), args))
        _HISTORY.append(v)
        return v

    res = sp_minimize(
        fun, np.asarray(x0), method="Nelder-Mead",
        options={"maxiter": maxiter, "maxfev": 50 * maxiter, "xatol": tol, "fatol": tol, "adaptive": True},
    )
    return np.asarray(res.x), bool(res.success), int(res.nit), str(res.message)


_DRIVERS = {
    "bfgs": _bfgs,
    "lbfgsb": _lbfgsb,
    "adam": functools.partial(_optax, method="adam"),
    "lbfgs": functools.partial(_optax, method="lbfgs"),
    "newton": _newton,
    "nelder-mead": _nelder_mead,
}


def minimize(
    f: Callable,
    x0,
    args=None,
    method: str = "bfgs",
    *,
    maxiter: int = 200,
    tol: float = 1e-6,
    bounds: Optional[tuple] = None,
    learning_rate: float = 0.05,
    evaluate: Optional[Callable] = None,
) -> OptResult:
    """Minimise ``f(u, args)`` from ``x0`` with the driver ``method`` (see module docstring).

    ``tol``: relative/absolute step and objective tolerance (BFGS), gradient tolerance (the
    others). A run that stops without meeting it has ``converged = False`` and logs a warning.
    ``evaluate(x) -> float``: how the objective at the result is computed (default: ``f``
    compiled once more); the tuning driver passes its NIS pass, which it compiles anyway."""
    if method == "scoring":
        raise ValueError("'scoring' needs a tuning Problem: use minimize_scoring() or fit()")
    if method == "lm":
        raise ValueError("'lm' needs a residual function: use minimize_least_squares() or fit()")
    if method not in _DRIVERS:
        raise ValueError(f"unknown optimiser {method!r}: choose one of {', '.join(METHODS)}")
    _HISTORY.clear()
    t0 = time.perf_counter()
    x, ok, nit, msg = _DRIVERS[method](
        f, np.asarray(x0, dtype=float), args, maxiter, tol, bounds=bounds, learning_rate=learning_rate
    )
    seconds = time.perf_counter() - t0
    hist = list(_HISTORY)
    fun = float(evaluate(x)) if evaluate is not None else float(eqx.filter_jit(f)(jnp.asarray(x), args))
    if not ok:
        log.warning("%s did not converge: %s", method, msg)
    return OptResult(
        x=x, fun=fun, converged=ok, n_iter=nit, n_eval=len(hist), history=hist, message=msg,
        seconds=seconds, method=method,
    )


def minimize_restarts(
    f: Callable, x0s: Sequence, args=None, method: str = "bfgs", **kw
) -> OptResult:
    """:func:`minimize` from every initial point in ``x0s``; the best (lowest objective) result,
    with every start's ``(x0, fun, converged)`` in ``restarts``."""
    return _best_of_starts(x0s, lambda x0: minimize(f, x0, args, method, **kw))


def _best_of_starts(x0s: Sequence, run: Callable) -> OptResult:
    """``run(x0)`` for every start; the lowest finite objective, with every start's
    ``(x0, fun, converged)`` in ``restarts`` and the summed seconds."""
    best, runs, seconds = None, [], 0.0
    for x0 in x0s:
        r = run(x0)
        seconds += r.seconds
        runs.append((np.asarray(x0, dtype=float), r.fun, r.converged))
        if best is None or (np.isfinite(r.fun) and (r.fun < best.fun or not np.isfinite(best.fun))):
            best = r
    best.restarts = runs
    best.seconds = seconds
    return best


def _recorded_residuals(u, r_args):
    r, args = r_args
    res = r(u, args)
    jax.debug.callback(_record, jnp.sum(res**2))
    return res


def minimize_least_squares(
    r: Callable, x0s: Sequence, args=None, *, maxiter: int = 200, tol: float = 1e-8
) -> OptResult:
    """Minimise ``sum(r(u, args)^2)`` by optimistix Levenberg-Marquardt from every start in
    ``x0s`` (the best one kept, the others in ``restarts``); ``tol``: its relative and absolute
    step / objective tolerance. ``fun`` is the sum of squares."""
    import optimistix as optx

    solver = optx.LevenbergMarquardt(rtol=tol, atol=tol)

    def run(x0) -> OptResult:
        _HISTORY.clear()
        t0 = time.perf_counter()
        sol = optx.least_squares(
            _recorded_residuals, solver, jnp.asarray(x0, dtype=float), args=(r, args),
            max_steps=maxiter, throw=False,
        )
        ok = bool(sol.result == optx.RESULTS.successful)
        n = int(sol.stats["num_steps"])
        msg = "converged" if ok else f"optimistix Levenberg-Marquardt stopped unconverged after {n} steps ({sol.result})"
        if not ok:
            log.warning("lm did not converge: %s", msg)
        x = np.asarray(sol.value)
        fun = float(jnp.sum(eqx.filter_jit(r)(jnp.asarray(x), args) ** 2))
        return OptResult(
            x=x, fun=fun, converged=ok, n_iter=n, n_eval=len(_HISTORY), history=list(_HISTORY),
            message=msg, seconds=time.perf_counter() - t0, method="lm",
        )

    return _best_of_starts(x0s, run)


WARM_START_S = (120.0, 600.0)  # fit's default coarse-to-fine heads (seconds), see fit()
FINAL_STEP_NATS = 0.1  # scoring: below this Newton decrement, the last step is checked by a forward pass only
START_REJECTED = "the objective at the start is above start_limit"


def _scoring_one(problem, u0, maxiter: int, tol: float, lambda0: float = 1e-3,
                 final_step: float = FINAL_STEP_NATS, check: Optional[Callable] = None,
                 start_limit: Optional[float] = None):
    """One Fisher-scoring run from ``u0`` on the (unscaled) ``problem``: see
    :func:`minimize_scoring`. Returns ``(u, f, converged, iterations, message, F, info)`` with
    ``F`` the Fisher information at ``u`` (or at the point before the final step) and ``info`` what
    ``check(u)`` returned with the objective when the final step was checked by it (else None).
    ``start_limit``: give up at once (message ``START_REJECTED``) when the objective at ``u0``
    is above it (or not finite)."""
    from jaxslam.tuning.objectives import value_grad_fisher

    def evaluate(u):
        v, g, F = value_grad_fisher(jnp.asarray(u), problem)
        v = float(v)
        _HISTORY.append(v)
        log.info("evaluation %d: objective %.9g", len(_HISTORY), v)
        return v, np.asarray(g), 0.5 * (np.asarray(F) + np.asarray(F).T)

    def solve(A, b):
        try:
            return np.linalg.solve(A, b)
        except np.linalg.LinAlgError:
            return np.linalg.lstsq(A, b, rcond=None)[0]

    u = np.asarray(u0, dtype=float)
    v, g, F = evaluate(u)
    # NaN fails this too; the slack covers the rounding between the tangent and forward executables
    if start_limit is not None and not v <= start_limit + 1e-12 * abs(start_limit):
        return u, v, False, 0, START_REJECTED, F, None
    if not (np.isfinite(v) and np.all(np.isfinite(g)) and np.all(np.isfinite(F))):
        return u, v, False, 0, "the objective or its derivatives are not finite at the start", F, None
    lam = lambda0
    for it in range(1, maxiter + 1):
        d_scale = np.maximum(np.diag(F), 1e-12 * max(float(np.max(np.diag(F))), 1e-300))
        floor = np.diag(1e-12 * d_scale)
        newton = solve(F + floor, g)  # the full (undamped) step is -newton
        decrement = 0.5 * float(g @ newton)  # expected NLL decrease of a full step
        log.info("scoring iteration %d: Newton decrement %.3g nats", it, decrement)
        if decrement < tol:
            return u, v, True, it - 1, "converged", F, None
        if check is not None and decrement < final_step:
            # the final step (minimize_scoring's docstring): near the optimum a full step
            # contracts the decrement 100-1000-fold (measured 0.73 -> 6e-4, 12.8 -> 0.014,
            # 23 -> 0.0095 nats on bench_tuning's missions); on a quadratic model the distance
            # left is |1 - decrease / decrement| of the one before, so the 10 % test bounds it
            # where the Fisher information is not the Hessian (a misspecified model)
            d = -newton
            vn, info = check(u + d)
            vn = float(vn)
            _HISTORY.append(vn)
            log.info("evaluation %d (forward only, final step): objective %.9g", len(_HISTORY), vn)
            if np.isfinite(vn) and abs((v - vn) - decrement) <= 0.1 * decrement + 1e-12 * abs(v):
                return u + d, vn, True, it, (
                    f"converged (final Newton step from a decrement of {decrement:.2g} nats, checked "
                    "by the objective: within ~0.05 standard errors of the optimum)"
                ), F, info
            log.info("final-step check failed (decrease %.3g nats for a decrement of %.3g): damped steps",
                     v - vn, decrement)
            check, lam = None, max(lam * 10.0, lambda0)
        while True:
            d = -solve(F + lam * np.diag(d_scale) + floor, g)
            vn, gn, Fn = evaluate(u + d)
            if np.isfinite(vn) and vn <= v and np.all(np.isfinite(gn)) and np.all(np.isfinite(Fn)):
                lam = max(lam / 10.0, 1e-12)
                break
            lam *= 10.0
            if lam > 1e10:
                return u, v, False, it, (
                    f"Fisher scoring found no descent step (damping {lam:.1g}); the objective is "
                    "flat or not smooth here"
                ), F, None
        # a barely damped step that changed nothing measurable: at the optimum up to rounding
        converged_f = lam <= lambda0 and abs(v - vn) < 1e-3 * tol
        u, v, g, F = u + d, vn, gn, Fn
        if converged_f:
            return u, v, True, it, "converged (no further decrease)", F, None
    return u, v, False, maxiter, (
        f"Fisher scoring: Newton decrement {decrement:.3g} > tol {tol:g} after {maxiter} steps"
    ), F, None


def minimize_scoring(problem, x0s: Sequence, *, maxiter: int = 50, tol: float = 1e-6,
                     final_step: float = FINAL_STEP_NATS, start_limit: Optional[float] = None) -> OptResult:
    """Minimise the innovation NLL of ``problem`` (``kind="nll"``) by damped Fisher scoring from
    every start in ``x0s``; the best result (the other starts in ``restarts``).

    Step: ``d = -(I + lambda diag(I))^-1 g`` with the Fisher information ``I`` and gradient
    ``g`` of the unscaled NLL (one forward-mode pass per evaluation), ``lambda`` divided by 10
    after a step that lowers the NLL and multiplied by 10 (re-solving) otherwise. Converged when
    the Newton decrement ``g^T I^-1 g / 2`` (the NLL, in nats, a full step is expected to gain)
    is below ``tol``, or, once it is below ``final_step`` nats (the point within
    ``sqrt(2 final_step)`` standard errors of the optimum), after the full step if the objective
    there (one forward pass, no derivatives: the costly evaluation saved) decreased by the
    decrement to 10 %: that step ends within ~0.05 standard errors of the optimum (its decrement
    contracts 100-1000-fold where the Fisher information is close to the Hessian), not
    necessarily within ``tol``; ``fisher`` is then the information before that step (the
    Laplace 1-sigma moves by ~1e-4 relative) and ``nis`` the NIS summary at ``x`` from that
    pass. A failed check goes on with damped steps, without further checks. ``final_step=0``: off.
    ``start_limit``: a start whose objective is above it is given up after its first evaluation
    (``message`` :data:`START_REJECTED`, ``history[0]`` its objective)."""
    if problem.kind != "nll":
        raise ValueError("Fisher scoring needs the innovation NLL (objective 'nll'); use bfgs for 'nis'")
    problem = dataclasses.replace(problem, scale=1.0)

    def check(u):
        info, f = _nis_and_objective(problem, u)
        return f, info

    def run(x0) -> OptResult:
        _HISTORY.clear()
        t0 = time.perf_counter()
        u, fun, ok, nit, msg, F, info = _scoring_one(
            problem, x0, maxiter, tol, final_step=final_step, check=check, start_limit=start_limit)
        if not ok and msg != START_REJECTED:
            log.warning("scoring did not converge: %s", msg)
        return OptResult(
            x=np.asarray(u), fun=float(fun), converged=ok, n_iter=nit, n_eval=len(_HISTORY),
            history=list(_HISTORY), message=msg, seconds=time.perf_counter() - t0, method="scoring",
            fisher=F, nis=info,
        )

    return _best_of_starts(x0s, run)


# ---- the tuning driver: missions + configuration -> fitted configuration ---------------------
@dataclasses.dataclass
class TuningResult:
    """Everything ``tune`` / ``calibrate`` report. ``nis_before`` / ``nis_after``: per stream
    name, the NIS statistics of :func:`nis_summary` pooled over the missions."""

    config: object  # fitted jaxslam.config.Config
    labels: list
    initial: np.ndarray  # physical, per label
    fitted: np.ndarray
    sigma: np.ndarray
    objective_before: float
    objective_after: float
    nis_before: dict
    nis_after: dict
    opt: OptResult
    uncertainty: object  # jaxslam.tuning.uncertainty.Uncertainty or None
    u: np.ndarray
    seconds: float
    filter_type: str
    objective: str
    extra_fitted: dict = dataclasses.field(default_factory=dict)


def nis_summary(problem, u) -> dict:
    """Per measurement stream NIS statistics (see :func:`_nis_and_objective`)."""
    return _nis_and_objective(problem, u)[0]


def _nis_and_objective(problem, u) -> tuple[dict, float]:
    """Per measurement stream (named as in ``summary.json``: ``gnss_primary``, ...), pooled over
    the missions of ``problem``: count of updates, mean NIS, dof, the two-sided 95 % band of the
    mean NIS (``chi2(count dof) / count``) and whether the mean lies inside (``in_band``), the
    95 % band of one NIS value (``band95_single``) and the fraction of updates inside it
    (``fraction_in_95_band``, 0.95 for a consistent filter)."""
    from scipy.stats import chi2

    from jaxslam.tuning.objectives import _nis_objective

    acc: dict = {}
    total = 0.0
    base = dataclasses.replace(problem, scale=1.0)  # one compilation for scaled and unscaled
    for m in base.missions:
        out = _run_jit(base, m, jnp.asarray(u))
        total += -float(out.loglik) if problem.kind == "nll" else float(_nis_objective(out, m.dofs))
        for j, d in enumerate(out.diag):
            w = np.asarray(d.accepted) & np.asarray(d.attempted)
            nis = np.asarray(d.nis)[w]
            acc.setdefault(j, []).append(nis)
    m0 = problem.missions[0]
    res = {}
    for j, parts in acc.items():
        nis = np.concatenate(parts)
        c = nis.size
        dof = m0.dofs[j]
        name = m0.streams[j] if j < len(m0.streams) else f"stream{j}"
        lo, hi = chi2.ppf([0.025, 0.975], max(c, 1) * dof) / max(c, 1)
        lo1, hi1 = chi2.ppf([0.025, 0.975], dof)
        mean = float(nis.mean()) if c else float("nan")
        frac = float(np.mean((nis >= lo1) & (nis <= hi1))) if c else float("nan")
        res[name] = {
            "count": int(c), "mean_nis": mean, "dof": dof, "band95": [float(lo), float(hi)],
            "in_band": bool(lo <= mean <= hi), "band95_single": [float(lo1), float(hi1)],
            "fraction_in_95_band": frac,
        }
    if problem.extra is not None:
        total += float(problem.extra(problem.tunable.physical(jnp.asarray(u))))
    return res, problem.scale * total


@eqx.filter_jit
def _run_jit(problem, m, u):
    from jaxslam.tuning.objectives import run_mission

    return run_mission(problem, m, u)


def fit(
    logs: Sequence,
    cfg,
    keys: Sequence[str],
    *,
    filter_type: str = "eskf",
    objective: str = "nll",
    method: Optional[str] = None,
    extra_blocks: Sequence = (),
    extra_values: Optional[dict] = None,
    extra_term: Optional[Callable] = None,
    starts: Sequence = (),
    maxiter: int = 200,
    tol: float = 1e-6,
    uncertainty: bool = True,
    warm_start_s: Union[float, Sequence[float], None] = WARM_START_S,
) -> TuningResult:
    """Fit the configuration keys ``keys`` (and ``extra_blocks``) to ``logs``.

    ``method``: a name of :data:`METHODS`; default ``"scoring"`` for the NLL, ``"bfgs"`` for the
    NIS objective. ``starts``: additional initial configurations (restarts); the configuration's
    own values are always the first start. ``warm_start_s``: with Fisher scoring, coarse to fine:
    for each length ``h`` (seconds, increasing) shorter than half of every mission, the fit is
    first run on the missions' first ``h`` seconds (:meth:`MissionLog.head`; an evaluation costs
    in proportion to the length), each stage starting from the previous stage's optimum and the
    full missions' scoring from the last one, so the long filter runs only for the last few
    steps. The result is the full missions' optimum, by the same convergence test;
    ``opt.stages`` records the earlier stages. When the last stage's result has a higher
    objective on the whole missions than the first start (a head too short to excite some
    parameter), the whole-mission scoring starts from the configuration instead (its first
    evaluation from the warm start is the check, a derivative pass; ``used: False`` and
    ``whole_mission_check_seconds`` in the stage). None or ``()``: off. Returns the fitted configuration, per-parameter initial / fitted /
    1-sigma (1-sigma from the NLL's Hessian, also when the objective is ``"nis"``), objective and
    NIS statistics before and after."""
    from jaxslam.tuning import objectives as ob
    from jaxslam.tuning import uncertainty as unc
    from jaxslam.tuning.params import TunableSet

    t0 = time.perf_counter()
    ts = TunableSet.from_keys(keys, extra_blocks)
    problem = ob.make_problem(logs, cfg, ts, filter_type, objective, extra_term)
    u0 = ts.initial(cfg, extra_values)
    x0s = [u0] + [ts.initial(c, extra_values) for c in starts]
    nis_before, f_before = _nis_and_objective(problem, u0)
    if method is None:
        method = "scoring" if objective == "nll" else "bfgs"
    if method == "scoring":
        stages, all_starts = [], x0s
        heads = [warm_start_s] if isinstance(warm_start_s, (int, float)) else list(warm_start_s or ())
        shortest = min(lg.duration_s for lg in logs)
        for h in sorted(float(x) for x in heads if x and 2.0 * float(x) < shortest):
            head = ob.make_problem([lg.head(h) for lg in logs], cfg, ts, filter_type, objective, extra_term)
            st = minimize_scoring(head, x0s, maxiter=min(maxiter, 100), tol=tol)
            log.info("warm start on the first %.0f s: %d evaluations, %.1f s (%s)", h, st.n_eval, st.seconds, st.message)
            stages.append({"stage": f"first {h:g} s of each mission", "evaluations": st.n_eval,
                           "iterations": st.n_iter, "converged": st.converged, "objective": st.fun,
                           "seconds": st.seconds, "restarts": len(st.restarts), "message": st.message})
            x0s = [st.x]
        # a head that does not excite some parameter may mislead: the whole missions' scoring from
        # the warm start gives up after its first evaluation if the objective there is above the
        # configuration's, and starts from the configuration instead
        opt = minimize_scoring(problem, x0s, maxiter=min(maxiter, 100), tol=tol,
                               start_limit=f_before if stages else None)
        if stages:
            stages[-1]["objective_whole_missions"] = opt.history[0]
            if opt.message == START_REJECTED:
                # the check cost one derivative pass on the whole missions: recorded with the stage
                stages[-1]["whole_mission_check_seconds"] = opt.seconds
                log.warning("the warm start is worse on the whole missions (%.6g > %.6g): starting from "
                            "the configuration instead", opt.history[0], f_before)
                stages[-1]["used"] = False
                opt = minimize_scoring(problem, all_starts, maxiter=min(maxiter, 100), tol=tol)
        opt.stages = stages
    elif method == "lm":
        if objective != "nis" or extra_term is not None:
            raise ValueError("method 'lm' fits the NIS objective (its least-squares form) without extra terms")
        opt = minimize_least_squares(ob.nis_residuals, x0s, problem, maxiter=maxiter, tol=tol)
    else:
        # reverse-mode drivers get the forward-mode gradient through a custom VJP; the Newton
        # driver and Nelder-Mead take the plain objective (forward-differentiable / none)
        f = ob.objective if method in ("newton", "nelder-mead") else ob.objective_fwdgrad
        sp = ob.scaled(problem)
        opt = minimize_restarts(
            f, x0s, sp, method, maxiter=maxiter, tol=tol, evaluate=lambda x: _nis_and_objective(sp, x)[1]
        )
    u = opt.x
    if opt.nis is not None:  # the scoring's final step was checked by this very pass
        nis_after, f_after = opt.nis, opt.fun
    else:
        nis_after, f_after = _nis_and_objective(problem, u)
    un = None
    sigma = np.full(ts.size, np.nan)
    if uncertainty:
        nll_problem = problem if objective == "nll" else dataclasses.replace(problem, kind="nll")
        # the scoring's last derivative evaluation (at u, or one final step before it: the
        # information differs by ~1e-4 relative there): its Fisher information, no filter pass
        un = unc.laplace(nll_problem, u, fisher_matrix=opt.fisher if objective == "nll" else None)
        sigma = un.sigma
    phys = {k: np.asarray(v) for k, v in ts.physical(jnp.asarray(u)).items()}
    extra_fitted = {s.key: phys[s.key] for s in extra_blocks}
    return TuningResult(
        config=ts.to_config(cfg, u),
        labels=ts.labels(),
        initial=np.asarray(ts.physical_flat(jnp.asarray(u0))),
        fitted=np.asarray(ts.physical_flat(jnp.asarray(u))),
        sigma=sigma,
        objective_before=f_before,
        objective_after=f_after,
        nis_before=nis_before,
        nis_after=nis_after,
        opt=opt,
        uncertainty=un,
        u=np.asarray(u),
        seconds=time.perf_counter() - t0,
        filter_type=filter_type,
        objective=objective,
        extra_fitted=extra_fitted,
    )
