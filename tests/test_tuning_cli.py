"""``jaxslam tune`` and ``jaxslam calibrate`` end to end as real subprocesses (issue 4).

One short simulated mission (``jaxslam simulate`` of a small scenario with a known GNSS latency);
``tune`` fits the four GNSS sigmas from a start 3x off, ``calibrate`` the lever arms and the time
offset from a start 6-12 cm and 40 ms off. The written YAML must load with
:mod:`jaxslam.io.config_file`, the fitted values must have moved toward the simulator's truth,
``tuning_report.json`` must carry every field the issue lists and ``reprocess --config`` must
accept the calibrated file. An interrupt while writing leaves nothing behind.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

TOFF = 0.04  # s, simulated fix stamp minus true measurement time
PRIMARY = np.array([0.45, -0.35, -0.60])  # simulated lever arms (m, FRD)
SECONDARY = np.array([0.45, 0.35, -0.60])
SIGMAS = {"primary": (0.015, 0.03), "secondary": (0.015, 0.03)}  # simulated (horizontal, vertical)

SCENARIO = f"""\
name: tune_cli
seed: 3
duration_s: 45.0
static_s: 3.0
survey: {{leg_length_m: 25.0, line_spacing_m: 12.0, speed_ramp_s: 8.0}}
imu: {{rate_hz: 100.0}}
gnss:
  time_offset_s: {TOFF}
  primary: {{lever_arm_frd: {PRIMARY.tolist()}, sigma_horizontal: 0.015, sigma_vertical: 0.03}}
  secondary: {{lever_arm_frd: {SECONDARY.tolist()}, sigma_horizontal: 0.015, sigma_vertical: 0.03}}
"""

SIGMA_KEYS = (
    "gnss.primary.sigma_horizontal",
    "gnss.primary.sigma_vertical",
    "gnss.secondary.sigma_horizontal",
    "gnss.secondary.sigma_vertical",
)


def _cmd() -> list[str]:
    """The installed console script when it belongs to this interpreter, else the module."""
    exe = shutil.which("jaxslam")
    if exe and Path(exe).absolute().parent == Path(sys.executable).absolute().parent:
        return [exe]
    return [sys.executable, "-m", "jaxslam"]


def _run(*args) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")
    r = subprocess.run([*_cmd(), *map(str, args)], capture_output=True, text=True, env=env, timeout=900)
    assert r.returncode == 0, (args, r.returncode, r.stderr[-3000:])
    assert "Traceback" not in r.stderr
    return r


def _write_config(path: Path, **gnss) -> None:
    from jaxslam.config import Config
    from jaxslam.io.config_file import save_config

    c = Config()
    g = c.gnss
    prim = dataclasses.replace(g.primary, **gnss.pop("primary", {}))
    sec = dataclasses.replace(g.secondary, **gnss.pop("secondary", {}))
    save_config(dataclasses.replace(c, gnss=dataclasses.replace(g, primary=prim, secondary=sec, **gnss)), path)


@pytest.fixture(scope="module")
def mission(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("tune_cli")
    (d / "scenario.yaml").write_text(SCENARIO)
    m = d / "mission.mcap"
    _run("-q", "simulate", d / "scenario.yaml", "-o", m)
    return m


def _check_report(path: Path, labels: list[str], mission: Path) -> dict:
    rep = json.loads(path.read_text())
    assert rep["missions"] == [os.fspath(mission)]
    assert set(rep["parameters"]) == set(labels)
    for lab, p in rep["parameters"].items():
        assert set(p) == {"initial", "fitted", "sigma"}, lab
        assert all(isinstance(p[k], float) for k in p), (lab, p)
        assert p["sigma"] > 0.0, (lab, p)
    assert rep["objective_after"] < rep["objective_before"]
    for when in ("nis_before", "nis_after"):
        assert set(rep[when]) == {"gnss_primary", "gnss_secondary"}, rep[when]
        for s in rep[when].values():
            assert s["count"] > 100 and s["dof"] == 3
            assert 0.0 < s["mean_nis"] and 0.0 <= s["fraction_in_95_band"] <= 1.0
            lo, hi = s["band95"]
            assert lo < 3.0 < hi and s["in_band"] == (lo <= s["mean_nis"] <= hi)
    assert isinstance(rep["optimizer"]["iterations"], int) and rep["optimizer"]["iterations"] > 0
    assert rep["optimizer"]["converged"] is True, rep["optimizer"]
    assert rep["seconds"] > 0.0
    assert path.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    return rep


def test_tune_subprocess_writes_tuned_config_and_report(tmp_path, mission):
    from jaxslam.io.config_file import load_config

    init = tmp_path / "initial.yaml"
    start = {"primary": (0.045, 0.01), "secondary": (0.005, 0.09)}  # 3x off, both ways
    _write_config(
        init, time_offset_s=TOFF,
        **{a: {"sigma_horizontal": h, "sigma_vertical": v} for a, (h, v) in start.items()},
    )
    out = tmp_path / "tuned" / "tuned.yaml"
    out.parent.mkdir()
    r = _run("tune", mission, "--config", init, "-o", out, "--fit", ",".join(SIGMA_KEYS))
    assert "wrote" in r.stderr
    assert sorted(os.listdir(out.parent)) == ["tuned.yaml", "tuning_report.json", "tuning_report.png"]
    cfg = load_config(out)
    for ant in ("primary", "secondary"):
        a = getattr(cfg.gnss, ant)
        for fitted, s0, truth in zip((a.sigma_horizontal, a.sigma_vertical), start[ant], SIGMAS[ant]):
            # toward the truth, by more than half of the (log) distance of the start
            assert abs(np.log(fitted / truth)) < 0.5 * abs(np.log(s0 / truth)), (ant, fitted, s0)
            assert abs(fitted / truth - 1) < 0.3, (ant, fitted)
    # what was not fitted is as given
    assert cfg.gnss.time_offset_s == TOFF and cfg.gnss.primary.lever_arm_frd == tuple(PRIMARY)
    rep = _check_report(out.parent / "tuning_report.json", list(SIGMA_KEYS), mission)
    for k in SIGMA_KEYS:
        ant, name = k.split(".")[1:]
        assert rep["parameters"][k]["initial"] == pytest.approx(dict(zip(("sigma_horizontal", "sigma_vertical"), start[ant]))[name])
        assert rep["parameters"][k]["fitted"] == pytest.approx(getattr(getattr(cfg.gnss, ant), name), rel=1e-9)
    # the badly tuned start is inconsistent, the tuned filter is not
    assert not all(s["in_band"] for s in rep["nis_before"].values())
    for s in rep["nis_after"].values():
        assert s["in_band"] and abs(s["fraction_in_95_band"] - 0.95) < 0.05, s


def test_calibrate_subprocess_and_reprocess_accepts_the_file(tmp_path, mission):
    from jaxslam.io.config_file import load_config

    init = tmp_path / "initial.yaml"
    p0 = PRIMARY + [0.08, -0.06, 0.10]
    s0 = SECONDARY + [-0.07, 0.05, -0.08]
    _write_config(init, primary={"lever_arm_frd": tuple(map(float, p0))}, secondary={"lever_arm_frd": tuple(map(float, s0))})
    out = tmp_path / "cal" / "calibrated.yaml"
    out.parent.mkdir()
    _run("calibrate", mission, "--config", init, "-o", out, "--what", "lever-arms,time-offset")
    cfg = load_config(out)
    g = cfg.gnss
    for fit, start, truth in ((g.primary.lever_arm_frd, p0, PRIMARY), (g.secondary.lever_arm_frd, s0, SECONDARY)):
        assert np.linalg.norm(np.subtract(fit, truth)) < 0.3 * np.linalg.norm(start - truth), (fit, truth)
    assert abs(g.time_offset_s - TOFF) < 0.3 * TOFF, g.time_offset_s
    # 1-sigma keys in the schema, matching the report
    rep = _check_report(out.parent / "tuning_report.json",
                        [f"gnss.{a}.lever_arm_frd[{i}]" for a in ("primary", "secondary") for i in range(3)]
                        + ["gnss.time_offset_s"], mission)
    for ant in ("primary", "secondary"):
        sig = getattr(g, ant).lever_arm_frd_sigma
        assert sig is not None and len(sig) == 3
        ref = [rep["parameters"][f"gnss.{ant}.lever_arm_frd[{i}]"]["sigma"] for i in range(3)]
        np.testing.assert_allclose(sig, ref, rtol=1e-12)
    assert g.time_offset_s_sigma == pytest.approx(rep["parameters"]["gnss.time_offset_s"]["sigma"], rel=1e-12)
    # the fitted values lie within a few of their own 1-sigma of the truth
    assert abs(g.time_offset_s - TOFF) < 4 * g.time_offset_s_sigma
    # every command accepts a file calibrate wrote
    run = tmp_path / "run"
    _run("-q", "reprocess", mission, "--config", out, "-o", run, "--no-smooth", "--filter", "eskf")
    summary = json.loads((run / "summary.json").read_text())
    assert summary["filter"] == "eskf"
    assert load_config(run / "config.yaml").gnss == g
    for role in ("gnss_primary", "gnss_secondary"):
        assert 2.0 < summary["sensors"][role]["mean_nis"] < 4.0, summary["sensors"][role]


def test_interrupt_while_writing_leaves_no_partial_output(tmp_path, mission, monkeypatch, capsys):
    """Ctrl-C while the YAML is being written (the report files are complete by then): exit 130
    and no file left, neither the report nor a temporary."""
    import jaxslam.io.atomic as atomic
    import jaxslam.tuning.optimize as optimize
    from jaxslam.cli.main import main
    from jaxslam.config import Config

    def fake_fit(logs, cfg, keys, **kw):  # the fit itself is covered above; only the writing here
        opt = optimize.OptResult(
            x=np.zeros(1), fun=1.0, converged=True, n_iter=1, n_eval=1, history=[1.0],
            message="converged", seconds=0.0, method="bfgs",
        )
        nis = {"gnss_primary": {"count": 1, "mean_nis": 3.0, "dof": 3, "band95": [0.2, 9.3],
                                "in_band": True, "band95_single": [0.2, 9.3], "fraction_in_95_band": 1.0}}
        return optimize.TuningResult(
            config=Config(), labels=["gnss.time_offset_s"], initial=np.zeros(1), fitted=np.zeros(1),
            sigma=np.ones(1), objective_before=2.0, objective_after=1.0, nis_before=nis,
            nis_after=nis, opt=opt, uncertainty=None, u=np.zeros(1), seconds=0.0,
            filter_type="eskf", objective="nll",
        )

    real = atomic.atomic_write_text

    def interrupted(path, text):  # Ctrl-C halfway through writing the YAML
        if str(path).endswith(".yaml"):
            with atomic.atomic_path(path) as tmp:
                tmp.write_text(text[: len(text) // 2])
                raise KeyboardInterrupt
        return real(path, text)

    monkeypatch.setattr(optimize, "fit", fake_fit)
    monkeypatch.setattr(atomic, "atomic_write_text", interrupted)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    rc = main(["tune", str(mission), "-o", str(out_dir / "tuned.yaml"), "--fit", "gnss.time_offset_s"])
    assert rc == 130
    assert capsys.readouterr().err.strip().splitlines()[-1] == "jaxslam: interrupted"
    assert os.listdir(out_dir) == []  # neither the report nor a temporary file is left


@pytest.mark.parametrize(
    "argv, words",
    [
        (["tune", "m.mcap", "-o", "t.yaml", "--method", "lm"], "--method lm needs --objective nis"),
        (["tune", "m.mcap", "-o", "t.yaml", "--method", "scoring", "--objective", "nis"], "--method scoring needs --objective nll"),
        (["calibrate", "m.mcap", "-o", "c.yaml", "--method", "lm"], "calibrate maximises the likelihood"),
    ],
)
def test_method_objective_mismatch_is_a_usage_error(tmp_path, monkeypatch, capsys, argv, words):
    """Rejected before any mission is read (the missions here do not exist), exit code 2."""
    from jaxslam.cli.main import main

    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err
    assert os.listdir(tmp_path) == []
