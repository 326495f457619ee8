"""Tuning benchmark (issue 4): tuning time, gradient time over forward time, and the same tuning
with a derivative-free optimiser (scipy Nelder-Mead on the same objective) in the same run.

    python benchmarks/bench_tuning.py            # 10 min and 1 h of 200 Hz IMU + 5 Hz dual GNSS
    python benchmarks/bench_tuning.py --smoke    # 30 s mission (well under 2 minutes)
    python benchmarks/bench_tuning.py --minutes 60 --no-reverse   # the 1-hour target alone

Problem: the four GNSS sigmas (two antennas, horizontal / vertical) started 3-10x off, ESKF,
innovation NLL (scaled by the measurement count). Gradient-based: optimistix BFGS and Fisher
scoring (the default of ``jaxslam tune`` for the NLL). Baseline: scipy Nelder-Mead (adaptive)
from the same start on the same jitted objective, with the same ``tol`` (see below). Reported: wall seconds (best of 3 for forward / gradient, after compile),
evaluations, final objective of each, and the ratios; and the whole ``jaxslam tune`` fit
(``optimize.fit``: NIS before / after, Fisher scoring warm-started on the first 120 s and 600 s of
missions longer than twice those, Laplace 1-sigma), warm, with its first-call time. BFGS is skipped on missions over 10 minutes unless ``--bfgs``. The gradient is forward mode (one tangent per
parameter, with the Fisher information from the same pass); the full run also times reverse mode
through the checkpointed scan for comparison. Nelder-Mead is run on the shortest
mission only in full mode (on 1 h it would take hours); the ratio is stated for that mission,
against the cold scoring (``NM/scoring``) and against the whole ``jaxslam tune`` fit (``NM/fit``);
on missions long enough for the fit's warm start, Nelder-Mead is also run with the same warm start
(on 10 min: the first 120 s, then the whole mission; ``staged NM/fit``), the fair comparison.
"Same tolerance": ``tol=1e-6`` in each driver's own test (Nelder-Mead's ``xatol`` / ``fatol``,
scoring's Newton decrement with its final-step check).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
import jaxslam  # noqa: E402,F401
from _common import best_of, emit, machine_info, table  # noqa: E402
from jaxslam.config import Config  # noqa: E402
from jaxslam.sim.mission import SimScenario, simulate_mission  # noqa: E402
from jaxslam.sim.vessel import SurveyGeometry  # noqa: E402
from jaxslam.tuning import objectives as ob  # noqa: E402
from jaxslam.tuning import optimize  # noqa: E402
from jaxslam.tuning.params import TunableSet  # noqa: E402

KEYS = (
    "gnss.primary.sigma_horizontal",
    "gnss.primary.sigma_vertical",
    "gnss.secondary.sigma_horizontal",
    "gnss.secondary.sigma_vertical",
)


def _start() -> Config:
    c = Config()
    g = c.gnss
    return dataclasses.replace(
        c,
        gnss=dataclasses.replace(
            g,
            primary=dataclasses.replace(g.primary, sigma_horizontal=0.15, sigma_vertical=0.01),
            secondary=dataclasses.replace(g.secondary, sigma_horizontal=0.005, sigma_vertical=0.3),
        ),
    )


def _reverse_vg(u, pb):
    return jax.value_and_grad(ob.objective)(u, pb)


def _fit(log, cfg):
    """``jaxslam tune``'s fit (Fisher scoring, warm start on long missions, Laplace 1-sigma)."""
    return optimize.fit([log], cfg, KEYS, filter_type="eskf", objective="nll")


def _staged_nelder_mead(log, cfg, ts, u0, pb, maxfev: int) -> dict:
    """Nelder-Mead on the heads of ``optimize.fit``'s warm start (``WARM_START_S`` shorter than
    half the mission: the first 120 s on the 10-min mission), each from the previous optimum,
    then the whole mission: the fit's coarse-to-fine start given to the derivative-free baseline.
    Not mirrored: fit's fallback to the configuration when the warm start is worse on the whole
    mission (``START_REJECTED``; it does not happen on this problem). Seconds exclude
    compilation (each head's forward pass is compiled before its clock starts). ``pb``: the
    whole mission's scaled problem (the last stage)."""
    u, seconds, evals, ok = jnp.asarray(u0), 0.0, 0, True
    heads = [h for h in optimize.WARM_START_S if 2.0 * h < log.duration_s]
    for h in heads + [None]:
        p = pb if h is None else ob.scaled(ob.make_problem([log.head(h)], cfg, ts, "eskf"))
        jax.block_until_ready(ob.objective_jit(u, p))  # compile outside the clock
        r = optimize.minimize(ob.objective, u, p, "nelder-mead", tol=1e-6, maxiter=maxfev // 2)
        u, seconds, evals, ok = jnp.asarray(r.x), seconds + r.seconds, evals + r.n_eval, ok and r.converged
    return {"seconds": seconds, "evals": evals, "fun": r.fun, "converged": ok}


def bench(duration_s: float, nelder_mead: bool, nm_maxfev: int, reverse: bool = True, bfgs: bool = True) -> dict:
    sc = SimScenario(duration_s=duration_s, static_s=5.0, survey=SurveyGeometry(leg_length_m=60.0))
    t0 = time.perf_counter()
    log = simulate_mission(sc, seed=1)
    t_sim = time.perf_counter() - t0
    cfg = _start()
    ts = TunableSet.from_keys(KEYS)
    pb = ob.scaled(ob.make_problem([log], cfg, ts, "eskf"))
    u0 = jnp.asarray(ts.initial(cfg))
    fwd, _, _ = best_of(ob.objective_jit, u0, pb, k=3, warmup=1)
    grad, _, _ = best_of(ob.value_and_grad, u0, pb, k=3, warmup=1)  # forward mode (+ Fisher)
    rev = None
    if reverse:  # the same gradient by reverse mode through the checkpointed scan
        rev, _, _ = best_of(eqx.filter_jit(_reverse_vg), u0, pb, k=3, warmup=1)
    r = None
    if bfgs:
        r = optimize.minimize(ob.objective_fwdgrad, u0, pb, "bfgs", tol=1e-6, maxiter=200)
        # a second run: the tuning time without compilation
        r = optimize.minimize(ob.objective_fwdgrad, u0, pb, "bfgs", tol=1e-6, maxiter=200)
    # Fisher scoring (fit's default for the NLL), also warm
    # compile the unscaled problem's pass first (scale is static): the scoring time is then
    # after compilation
    jax.block_until_ready(ob.value_grad_fisher(u0, dataclasses.replace(pb, scale=1.0)))
    optimize.nis_summary(pb, u0)  # the forward pass of its final check (unscaled inside)
    sc_r = optimize.minimize_scoring(pb, [u0], tol=1e-6)
    # the whole `jaxslam tune` fit: objective and NIS before / after, scoring (warm-started on the
    # first 120 s / 600 s of longer missions), Laplace 1-sigma; the first call compiles
    t0 = time.perf_counter()
    _fit(log, cfg)
    fit_first = time.perf_counter() - t0
    fr = _fit(log, cfg)
    rec = {
        "bench": "tuning",
        "duration_s": duration_s,
        "n_imu": int(log.imu.n),
        "simulate_s": t_sim,
        "forward_s": fwd,
        "gradient_s": grad,
        "gradient_over_forward": grad / fwd,
        "reverse_gradient_s": rev,
        "reverse_over_forward": None if rev is None else rev / fwd,
        "bfgs_s": None if r is None else r.seconds,
        "bfgs_evals": None if r is None else r.n_eval,
        "bfgs_fun": None if r is None else r.fun,
        "bfgs_converged": None if r is None else r.converged,
        "fitted": None if r is None else np.exp(r.x).tolist(),
        "scoring_s": sc_r.seconds,
        "scoring_evals": sc_r.n_eval,
        "scoring_converged": sc_r.converged,
        "scoring_fitted": np.exp(sc_r.x).tolist(),
        "bfgs_over_scoring_seconds": None if r is None else r.seconds / sc_r.seconds,
        "fit_s": fr.seconds,
        "fit_first_call_s": fit_first,
        "fit_evals": fr.opt.n_eval + sum(st["evaluations"] for st in fr.opt.stages),
        "fit_warm_start_evals": sum(st["evaluations"] for st in fr.opt.stages),
        "fit_converged": fr.opt.converged,
        "fit_message": fr.opt.message,
        "fit_stage_messages": [st.get("message") for st in fr.opt.stages],
        "fit_fitted": fr.fitted.tolist(),
        "fit_sigma": fr.sigma.tolist(),
        "fit_in_band": {k: v["in_band"] for k, v in fr.nis_after.items()},
    }
    if nelder_mead and r is not None:
        nm = optimize.minimize(ob.objective, u0, pb, "nelder-mead", tol=1e-6, maxiter=nm_maxfev // 2)
        rec.update(
            nm_s=nm.seconds, nm_evals=nm.n_eval, nm_fun=nm.fun, nm_converged=nm.converged,
            nm_over_bfgs_seconds=nm.seconds / r.seconds, nm_over_bfgs_evals=nm.n_eval / r.n_eval,
            nm_over_scoring_seconds=nm.seconds / sc_r.seconds,
            # the tuning as `jaxslam tune` runs it (fit: warm-started scoring, NIS before / after,
            # Laplace 1-sigma) against Nelder-Mead alone
            nm_over_fit_seconds=nm.seconds / fr.seconds,
        )
        if fr.opt.stages:  # Nelder-Mead given the same warm start as the fit (fairer to it)
            nst = _staged_nelder_mead(log, cfg, ts, u0, pb, nm_maxfev)
            rec.update(nm_staged_s=nst["seconds"], nm_staged_evals=nst["evals"], nm_staged_fun=nst["fun"],
                       nm_staged_converged=nst["converged"], nm_staged_over_fit_seconds=nst["seconds"] / fr.seconds)
    rec.update(machine_info())
    emit(rec)
    return rec


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="one 30 s mission (well under 2 minutes)")
    ap.add_argument("--minutes", type=float, nargs="+", metavar="MIN",
                    help="mission lengths (default 10 60); Nelder-Mead on missions of at most 10 minutes")
    ap.add_argument("--no-reverse", action="store_true", help="skip the reverse-mode gradient timing")
    ap.add_argument("--bfgs", action="store_true", help="also BFGS on missions over 10 minutes (> 10 min per fit on 1 h)")
    args = ap.parse_args(argv)
    logging.getLogger("jaxslam").setLevel(logging.ERROR)
    if args.smoke:
        rows = [bench(30.0, True, 400, reverse=False)]
    else:
        rows = [bench(m * 60.0, m <= 10.0, 2000, reverse=not args.no_reverse, bfgs=m <= 10.0 or args.bfgs)
                for m in (args.minutes or [10.0, 60.0])]
    table(
        rows,
        [
            ("duration_s", "mission s"), ("forward_s", "forward s"), ("gradient_s", "grad s"),
            ("gradient_over_forward", "grad/fwd"), ("reverse_over_forward", "rev grad/fwd"), ("bfgs_s", "BFGS s"), ("bfgs_evals", "BFGS evals"),
            ("scoring_s", "scoring s"), ("scoring_evals", "scoring evals"), ("bfgs_over_scoring_seconds", "BFGS/scoring s"),
            ("nm_s", "NM s"), ("nm_evals", "NM evals"), ("nm_over_bfgs_seconds", "NM/BFGS s"),
            ("nm_over_scoring_seconds", "NM/scoring s"), ("fit_s", "fit s"), ("fit_evals", "fit evals"),
            ("fit_warm_start_evals", "warm-start evals"), ("nm_over_fit_seconds", "NM/fit s"),
            ("nm_staged_s", "staged NM s"), ("nm_staged_evals", "staged NM evals"),
            ("nm_staged_over_fit_seconds", "staged NM/fit s"),
        ],
        title="tuning: gradient-based (Fisher scoring, optimistix BFGS) vs derivative-free (scipy Nelder-Mead)",
    )


if __name__ == "__main__":
    main()
