"""``tuning_report.json`` / ``tuning_report.png`` of a :class:`~jaxslam.tuning.optimize.TuningResult`.

JSON: per parameter ``initial``, ``fitted``, ``sigma`` (1-sigma, physical units); objective before
and after; per measurement stream mean NIS, its 95 % band and whether it lies inside, before and
after; iterations, evaluations, converged flag and message; seconds; observability warning.
PNG: mean NIS per stream before / after against the chi-square band, and the convergence history.
Both written atomically (:mod:`jaxslam.io.atomic`); the I/O import is local, so the numerical
modules of :mod:`jaxslam.tuning` never load it.
"""

from __future__ import annotations

import io
import json
import math
import os
from typing import Union

import numpy as np

__all__ = ["report_dict", "report_json_text", "report_png_bytes", "write_report", "sigma_keys"]

PathLike = Union[str, os.PathLike]


def _num(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _finite(obj):
    """``obj`` with every non-finite float replaced by None (strict JSON)."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, float):
        return _num(obj)
    return obj


def report_dict(result, missions: list | None = None) -> dict:
    """Plain mapping of ``result`` (the JSON schema; see module docstring)."""
    params = {
        lab: {"initial": _num(a), "fitted": _num(b), "sigma": _num(s)}
        for lab, a, b, s in zip(result.labels, result.initial, result.fitted, result.sigma)
    }
    un = result.uncertainty
    opt = result.opt
    return {
        "missions": list(missions or []),
        "filter": result.filter_type,
        "objective": result.objective,
        "parameters": params,
        "objective_before": _num(result.objective_before),
        "objective_after": _num(result.objective_after),
        "nis_before": _finite(result.nis_before),
        "nis_after": _finite(result.nis_after),
        "optimizer": {
            "method": opt.method,
            "iterations": opt.n_iter,
            "evaluations": opt.n_eval,
            "converged": opt.converged,
            "message": opt.message,
            "restarts": [{"objective": _num(f), "converged": c} for _, f, c in opt.restarts],
            "stages": [{k: (_num(v) if isinstance(v, float) else v) for k, v in st.items()} for st in opt.stages],
        },
        "unobservable": list(un.unobservable) if un is not None else [],
        "warning": un.warning if un is not None else "",
        "seconds": result.seconds,
    }


def report_json_text(result, missions: list | None = None) -> str:
    return json.dumps(report_dict(result, missions), indent=2) + "\n"


def report_png_bytes(result, dpi: int = 90) -> bytes:
    """The figure: mean NIS / dof per stream before and after (with the 95 % band), convergence."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11.0, 4.0), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    names = sorted(result.nis_after)
    x = np.arange(len(names))
    for off, key, label in ((-0.15, "nis_before", "before"), (0.15, "nis_after", "after")):
        d = getattr(result, key)
        vals = [d[n]["mean_nis"] / d[n]["dof"] for n in names]
        ax1.bar(x + off, vals, width=0.3, label=label)
    for i, n in enumerate(names):
        lo, hi = result.nis_after[n]["band95"]
        dof = result.nis_after[n]["dof"]
        ax1.fill_between([i - 0.4, i + 0.4], lo / dof, hi / dof, color="0.6", alpha=0.4, lw=0)
    ax1.axhline(1.0, color="k", lw=0.8)
    ax1.set_yscale("log")
    ax1.set_xticks(x, names)
    ax1.set_ylabel("mean NIS / dof (95% band shaded)")
    ax1.legend()
    h = np.asarray(result.opt.history, dtype=float)
    if h.size:
        ax2.plot(np.arange(h.size), h - np.nanmin(h) + 1e-12)
        ax2.set_yscale("log")
    ax2.set_xlabel("objective evaluation")
    ax2.set_ylabel("objective - best")
    ax2.set_title(f"{result.opt.method}: {'converged' if result.opt.converged else 'NOT converged'}")
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def write_report(result, json_path: PathLike, png_path: PathLike | None = None, missions=None) -> None:
    """Write the JSON (and the PNG) atomically; the PNG first, so a complete JSON means both."""
    from jaxslam.io.atomic import atomic_write_bytes, atomic_write_text

    if png_path is not None:
        atomic_write_bytes(png_path, report_png_bytes(result))
    atomic_write_text(json_path, report_json_text(result, missions))


def sigma_keys(result) -> dict:
    """``{config key + "_sigma": 1-sigma}`` per fitted block (a list for vector blocks)."""
    out: dict = {}
    for lab, s in zip(result.labels, result.sigma):
        key, _, idx = lab.partition("[")
        v = _num(s)
        if idx:
            out.setdefault(key + "_sigma", []).append(v)
        else:
            out[key + "_sigma"] = v
    return out
