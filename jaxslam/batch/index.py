"""The batch index: ``OUTDIR/index.json``, ``index.csv`` and ``index.html`` (written atomically).

One record per mission, in the order the missions were given:

* ``name`` (folder under OUTDIR), ``mission`` (absolute path), ``status`` (``ok`` / ``failed``),
  ``skipped`` (ok from a previous run), ``error`` (one line, failed only), ``error_type``,
  ``error_kind`` (:data:`jaxslam.io.errors.KINDS` for bad input), ``exit_code`` (what
  ``jaxslam reprocess`` of that mission alone would return);
* ``output`` / ``report`` (paths relative to OUTDIR of the folder and its report.html);
* ``filter``, ``duration_s`` (mission), ``epochs``, ``imu_samples_read`` / ``imu_samples_used``,
  per antenna ``gnss_<role>_fixes_read`` / ``_used`` / ``_rejected``, ``repairs_total``;
* position 1-sigma statistics (m): ``sigma_h_median_m``, ``sigma_h_p95_m``, ``sigma_h_max_m``,
  ``sigma_v_median_m``, ``sigma_v_p95_m``, ``sigma_v_max_m`` (:func:`position_sigma_stats`);
* NIS summary per stream ``<stream>`` (``gnss_primary``, ``gnss_secondary``, ``gnss_heading``):
  ``nis_<stream>_mean``, ``nis_<stream>_in_band`` (fraction in the 95 % band), ``nis_<stream>_dof``;
* ``seconds``: wall time of the mission's processing (read, filter, write).

``index.json`` = ``{"jaxslam_version", "missions", "ok", "failed", "records": [...]}``;
``index.csv`` has the columns :data:`CSV_COLUMNS` (empty cell = not available); ``index.html`` is a
table linking each mission's report.html.
"""

from __future__ import annotations

import csv
import html
import io
import json
import os
from pathlib import Path
from typing import Mapping, Optional, Sequence

from jaxslam.io.atomic import atomic_write_text

__all__ = ["CSV_COLUMNS", "STREAMS", "record_from_summary", "write_index", "read_index"]

STREAMS = ("gnss_primary", "gnss_secondary", "gnss_heading")

CSV_COLUMNS = (
    "name",
    "status",
    "skipped",
    "error",
    "mission",
    "filter",
    "duration_s",
    "epochs",
    "imu_samples_read",
    "imu_samples_used",
    *[f"gnss_{a}_fixes_{k}" for a in ("primary", "secondary") for k in ("read", "used", "rejected")],
    "repairs_total",
    "sigma_h_median_m",
    "sigma_h_p95_m",
    "sigma_h_max_m",
    "sigma_v_median_m",
    "sigma_v_p95_m",
    "sigma_v_max_m",
    *[f"nis_{s}_{k}" for s in STREAMS for k in ("mean", "in_band", "dof")],
    "sonar_pings",
    "sonar_landmarks",
    "sonar_loop_closures",
    "seconds",
    "output",
    "report",
)


def record_from_summary(name: str, summary: Mapping, *, skipped: bool) -> dict:
    """The ``ok`` record of a mission from its summary.json content."""
    rec: dict = {
        "name": name,
        "mission": summary.get("mission"),
        "status": "ok",
        "skipped": bool(skipped),
        "error": None,
        "error_type": None,
        "error_kind": None,
        "exit_code": 0,
        "output": name,
        "report": f"{name}/report.html",
        "filter": summary.get("filter"),
        "duration_s": summary.get("duration_s"),
        "epochs": summary.get("epochs"),
    }
    imu = summary.get("imu") or {}
    rec["imu_samples_read"] = imu.get("samples_read")
    rec["imu_samples_used"] = imu.get("samples_used")
    gnss = summary.get("gnss") or {}
    for a in ("primary", "secondary"):
        g = gnss.get(a) or {}
        for k in ("read", "used", "rejected"):
            rec[f"gnss_{a}_fixes_{k}"] = g.get(f"fixes_{k}")
    rec["repairs_total"] = summary.get("repairs_total")
    ps = summary.get("position_sigma_m") or {}
    for short, key in (("h", "horizontal"), ("v", "vertical")):
        d = ps.get(key) or {}
        for q in ("median", "p95", "max"):
            rec[f"sigma_{short}_{q}_m"] = d.get(q)
    sensors = summary.get("sensors") or {}
    for s in STREAMS:
        d = sensors.get(s) or {}
        rec[f"nis_{s}_mean"] = d.get("mean_nis")
        rec[f"nis_{s}_in_band"] = d.get("fraction_in_95_band")
        rec[f"nis_{s}_dof"] = d.get("dof")
    son = summary.get("sonar")  # side-scan stage (jaxslam.sonar.mission); absent: no pings
    rec["sonar_pings"] = None if son is None else son.get("pings_read")
    rec["sonar_landmarks"] = None if son is None else son.get("landmarks_reobserved", 0)
    rec["sonar_loop_closures"] = None if son is None else son.get("loop_closures", 0)
    rec["seconds"] = summary.get("seconds")
    return rec


def _ordered(records: Sequence[Mapping], order: Optional[Sequence[str]]) -> list[dict]:
    if order is None:
        return [dict(r) for r in records]
    pos = {n: i for i, n in enumerate(order)}
    return [dict(r) for r in sorted(records, key=lambda r: pos.get(r["name"], len(pos)))]


def _csv_text(records: Sequence[Mapping]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in records:
        row = []
        for c in CSV_COLUMNS:
            v = r.get(c)
            if v is None:
                row.append("")
            elif isinstance(v, bool):
                row.append("true" if v else "false")
            elif isinstance(v, float):
                row.append(repr(v))
            else:
                row.append(str(v))
        w.writerow(row)
    return buf.getvalue()


def _num(v, spec: str) -> str:
    return "" if v is None else format(v, spec)


def _html_text(records: Sequence[Mapping], title: str) -> str:
    ok = sum(r["status"] == "ok" for r in records)
    rows = []
    for r in records:
        name = html.escape(str(r["name"]))
        if r["status"] == "ok":
            link = f"<a href='{html.escape(str(r['report']))}'>{name}</a>"
            nis = "; ".join(
                f"{s[5:]} {_num(r.get(f'nis_{s}_mean'), '.2f')}/{r.get(f'nis_{s}_dof')}"
                for s in STREAMS
                if r.get(f"nis_{s}_mean") is not None
            )
            detail = (
                f"<td>{_num(r.get('duration_s'), '.1f')}</td><td>{r.get('epochs')}</td>"
                f"<td>{_num(r.get('sigma_h_median_m'), '.3f')} / {_num(r.get('sigma_h_max_m'), '.3f')}</td>"
                f"<td>{html.escape(nis)}</td><td>{r.get('repairs_total')}</td>"
                f"<td>{_num(r.get('seconds'), '.1f')}{' (earlier run)' if r.get('skipped') else ''}</td>"
            )
            rows.append(f"<tr class='ok'><td>{link}</td><td>ok</td>{detail}</tr>")
        else:
            err = html.escape(str(r.get("error")))
            rows.append(
                f"<tr class='failed'><td>{name}</td><td>failed</td><td colspan='6'>{err}</td></tr>"
            )
    return (
        "<!DOCTYPE html><html><head><meta charset='utf-8'>"
        f"<title>{html.escape(title)}</title><style>"
        "body{font-family:sans-serif;margin:1.5em}table{border-collapse:collapse}"
        "td,th{border:1px solid #ccc;padding:3px 8px;text-align:left}"
        "tr.failed td{background:#fde2e2}tr.ok td:nth-child(2){color:#186a18}"
        "</style></head><body>"
        f"<h1>{html.escape(title)}</h1><p>{len(records)} missions: {ok} ok, "
        f"{len(records) - ok} failed. Data: <a href='index.json'>index.json</a>, "
        "<a href='index.csv'>index.csv</a>.</p><table><tr><th>mission</th><th>status</th>"
        "<th>duration (s)</th><th>epochs</th><th>horizontal 1-sigma median / max (m)</th>"
        "<th>mean NIS / dof</th><th>repairs</th><th>processing (s)</th></tr>"
        + "".join(rows)
        + "</table></body></html>\n"
    )


def write_index(
    outdir: os.PathLike | str, records: Sequence[Mapping], order: Optional[Sequence[str]] = None
) -> dict:
    """Write index.json, index.csv and index.html under ``outdir`` (each atomically); returns
    the index.json content. ``order``: mission names in batch order (records are sorted so)."""
    from jaxslam import __version__
    from jaxslam.io.outputs import _json_safe

    recs = _ordered(records, order)
    ok = sum(r["status"] == "ok" for r in recs)
    data = _json_safe(
        {
            "jaxslam_version": __version__,
            "missions": len(recs),
            "ok": ok,
            "failed": len(recs) - ok,
            "records": recs,
        }
    )
    out = Path(outdir)
    atomic_write_text(out / "index.json", json.dumps(data, indent=2, allow_nan=False) + "\n")
    atomic_write_text(out / "index.csv", _csv_text(data["records"]))
    atomic_write_text(out / "index.html", _html_text(data["records"], f"jaxslam batch {out.name}"))
    return data


def read_index(outdir: os.PathLike | str) -> dict:
    """The content of ``OUTDIR/index.json``."""
    return json.loads((Path(outdir) / "index.json").read_text(encoding="utf-8"))
