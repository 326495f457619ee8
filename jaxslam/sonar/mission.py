"""Side-scan loop closures inside ``jaxslam reprocess`` (issue 6: "reprocess uses the sonar
topic of a mission when present"; thesis 8 and 9.2.8).

When a mission log carries side-scan pings on ``cfg.sonar.topic`` (the
``jaxslam_msgs/msg/SideScanPing`` layout of :mod:`jaxslam.sonar.io_mcap`), reprocess runs this
stage after the INS/GNSS smoother:

1. **Ping poses** from the smoothed trajectory (keyframes at the GNSS epochs and, in GNSS gaps,
   about one fix interval apart) interpolated to the ping stamps, with its position / attitude
   marginals (:func:`ping_poses_from_solution`).
2. **Passes.** The pings are cut into straight passes where the heading turns by more than
   ``turn_deg`` from the pass's start (:func:`pass_windows`), each split into local maps of at most
   ``max_pings``; pings of passes too short to map (the turns) are counted, not used.
3. **Detections and association**: :func:`jaxslam.sonar.closures.observations_from_maps` (local
   maps, highlight/shadow objects, JCBB across maps), each detection an observation of its
   landmark from the mission keyframe nearest to the ping whose fan crossed it.
4. **Factors in the mission graph.** The smoother's own factor graph (IMU preintegration, bias,
   GNSS, prior) gets one :data:`LANDMARK4` variable per associated landmark (seen in at least two
   local maps) and a *switchable* layover-aware side-scan factor per observation
   (:func:`sidescan_pose3_kind`: the :func:`jaxslam.sonar.closures.sidescan_observation` model
   on the keyframe's horizontal pose ``(n, e, yaw)`` taken from its ``T_ned_body``), switch
   priors and weak priors on the landmark's ``[zeta, rho]``; re-solved with the same
   Levenberg-Marquardt from the smoothed values. A wrong JCBB match is switched off instead of
   bending the trajectory. With GNSS everywhere the closures change little; in GNSS gaps
   (AUV-like, dived) they bound the drift against landmarks mapped before (tested).

The corrected trajectory's covariance is the chain marginal of the navigation factors at the
corrected optimum, i.e. *without* the information of the landmarks (exact marginals would need
the Schur complement of the landmarks, which couples non-consecutive keyframes and breaks the
O(n) chain recursion); it is therefore conservative. Only the batch smoother is extended (the
fixed-lag windows would need the landmarks in their marginal priors); with ``smoother.mode:
fixed_lag`` the stage maps and detects but does not close loops, and says so in the summary.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam.smoother import robust_factors as rf
from jaxslam.smoother.graph import POSE3, FactorKind, Factors, Graph, Values
from jaxslam.smoother.noise import Gaussian
from jaxslam.sonar.closures import LANDMARK4, LANDMARK_SHAPE_PRIOR, MapObservations, _ss_res, observations_from_maps
from jaxslam.sonar.landmarks import DetectionNoise
from jaxslam.sonar.types import PingPoses, SideScanPings, SonarMounting

__all__ = [
    "mission_has_topic",
    "ping_poses_from_solution",
    "pass_windows",
    "se2_of_pose3",
    "sidescan_pose3_kind",
    "SonarStage",
    "sonar_stage",
    "write_sonar_outputs",
    "SONAR_DIR",
]

log = logging.getLogger("jaxslam.sonar")


def mission_has_topic(mission: os.PathLike | str, topic: str) -> bool:
    """True when the ROS 2 MCAP (file or rosbag2 folder) ``mission`` has a channel ``topic``
    (from the summary section; a file without summary is scanned). ROS 1 bags: False (side-scan
    is read from MCAP only)."""
    from mcap.reader import make_reader

    from jaxslam.io.mcap_reader import resolve_mcap_path

    if not Path(mission).is_dir() and Path(mission).suffix.lower() != ".mcap":
        return False
    path = resolve_mcap_path(mission)  # the navigation streams were read from it already
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is not None:
                return any(c.topic == topic for c in summary.channels.values())
            for _, channel, _ in reader.iter_messages(topics=[topic]):
                return channel.topic == topic
    except Exception as e:  # the navigation streams were read (and repaired) already: say so
        log.warning("%s: cannot look for the side-scan topic %s (%s: %s); no sonar stage", path, topic, type(e).__name__, e)
    return False


def ping_poses_from_solution(sol, stamps_ns: np.ndarray) -> tuple[PingPoses, np.ndarray]:
    """Vehicle poses at the ping stamps from a :class:`jaxslam.solution.NavSolution` (positions
    linearly, attitudes by SLERP, the ``[dp, dtheta]`` blocks of ``P`` linearly); returns
    ``(PingPoses, inside)`` as :func:`jaxslam.sonar.maps.interpolate_poses`."""
    from jaxslam.sonar import maps

    idx = np.array([0, 1, 2, 6, 7, 8])
    P = np.asarray(sol.P, np.float64)
    cov = P[:, idx][:, :, idx] if P.ndim == 3 and np.all(np.isfinite(P)) else None
    return maps.interpolate_poses(sol.stamp_ns, sol.p_ned, sol.q_ned_frd, stamps_ns, sol.origin_lla, cov)


def pass_windows(R_ned_frd: np.ndarray, max_pings: int = 300, turn_deg: float = 25.0, min_pings: int = 20) -> tuple[list[tuple[int, int]], int]:
    """Straight passes of a ping sequence and their local-map windows.

    A pass ends where the heading differs from its first ping's by more than ``turn_deg``; passes
    of fewer than ``min_pings`` pings (turns) are not mapped. Returns ``(windows, n_unmapped)``:
    ``[(start, stop), ...]`` ping ranges of at most ``max_pings`` (a pass split evenly, no
    overlap: each detection is then seen once per pass) and the count of pings left out."""
    yaw = np.arctan2(R_ned_frd[:, 1, 0], R_ned_frd[:, 0, 0])
    lim = math.radians(turn_deg)
    bounds, a = [], 0
    for i in range(1, yaw.size):  # one pass over the pings (host side, cheap)
        if abs(math.remainder(float(yaw[i] - yaw[a]), 2.0 * math.pi)) > lim:
            bounds.append((a, i))
            a = i
    bounds.append((a, yaw.size))
    windows, left = [], 0
    for a, b in bounds:
        n = b - a
        if n < min_pings:
            left += n
            continue
        k = -(-n // max_pings)
        cuts = np.linspace(a, b, k + 1).round().astype(int)
        windows += [(int(cuts[j]), int(cuts[j + 1])) for j in range(k)]
    return windows, left


def se2_of_pose3(T: jax.Array) -> jax.Array:
    """(3, 3) SE(2) ``[[c, -s, n], [s, c, e], [0, 0, 1]]`` of a (4, 4) ``T_ned_body``: yaw of the
    body x axis projected on the horizontal (as :func:`jaxslam.sonar.slam.se2_from_ned`)."""
    x = T[:2, 0]
    r = jnp.sqrt(jnp.sum(x**2))
    c, s = x[0] / r, x[1] / r
    return jnp.array([[c, -s, T[0, 3]], [s, c, T[1, 3]], [0.0, 0.0, 1.0]])


def _ss3_res(psi, xs, p):
    """:data:`jaxslam.sonar.closures.SIDESCAN_LANDMARK`'s residual (params ``p`` (5,): measured
    ``z`` (2,), altitude ``h``, transducer lever ``(x, y)``) on the pose's horizontal part,
    switched."""
    f, _ = rf.switch_function(psi)
    return f(xs[2][0]) * _ss_res((se2_of_pose3(xs[0]), xs[1]), p)


@functools.cache
def sidescan_pose3_kind(psi: rf.PsiName = "linear") -> FactorKind:
    """Switched layover-aware side-scan landmark factor on ``(POSE3, LANDMARK4, SWITCH)`` of the
    mission graph (Jacobians by ``jacfwd``; params ``[z_x, z_y, h, lever_x, lever_y]``)."""
    rf.switch_function(psi)
    return FactorKind(f"switchable_sidescan_pose3_{psi}", (POSE3, LANDMARK4, rf.SWITCH), 2, functools.partial(_ss3_res, psi))


@dataclasses.dataclass
class SonarStage:
    """Result of :func:`sonar_stage`.

    corrected: the smoother result with loop closures (``None`` when none were applied, with the
    reason in ``summary["loop_closures"]``); landmarks (L, 4) ``[n, e, zeta, rho]``, their
    (L, 2, 2) horizontal covariances and the local maps that saw each (``landmark_maps``); observations; switch weights (M,); layers (local maps) and
    poses (the pings' poses on the corrected trajectory) for the mosaic; summary (JSON-able)."""

    corrected: object
    landmarks: np.ndarray
    landmark_cov: np.ndarray
    observations: MapObservations
    switch: np.ndarray
    pings: SideScanPings
    poses: PingPoses
    summary: dict
    landmark_maps: list = dataclasses.field(default_factory=list)
    swaths: object = None  # the pings' ground-range swaths (GroundRangeSwaths), computed once


def _keyframe_pings(key_stamp: np.ndarray, ping_stamp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mission keyframes inside the ping span and the ping nearest to each."""
    inside = np.nonzero((key_stamp >= ping_stamp[0]) & (key_stamp <= ping_stamp[-1]))[0]
    j = np.clip(np.searchsorted(ping_stamp, key_stamp[inside]), 1, ping_stamp.size - 1)
    near = np.where(np.abs(ping_stamp[j - 1] - key_stamp[inside]) <= np.abs(ping_stamp[j] - key_stamp[inside]), j - 1, j)
    return inside, near


def _corrected_solution(smoothed, graph_nav: Graph, values: Values):
    from jaxslam.smoother import mission as M

    # the batch graph may be padded past the mission's keyframes (`M.keyframe_bucket`): the
    # first n are the mission's
    n = int(smoothed.n_keyframes)
    nav_values = Values({k: values.arrays[k] for k in (POSE3.name, M.VEL.name, M.BIAS.name)})
    covs = M.chain_marginals(graph_nav, nav_values)[:n]
    s = smoothed.solution
    T, v, b = (np.asarray(values[vt])[:n] for vt in (POSE3, M.VEL, M.BIAS))
    return dataclasses.replace(s, **M.keyframe_fields(T, v, b, covs, s.origin_lla),
                               extra={**s.extra, "loop_closures": True})


def sonar_stage(
    mission: os.PathLike | str,
    cfg,
    smoothed,
    *,
    max_pings: int = 100,
    min_maps: int = 2,
    switch_sigma: float = 0.3,
    zeta_prior: tuple = (0.5, 1.0),
    rho_prior: tuple = (0.3, 0.5),
    range_fraction: float = 0.08,
) -> SonarStage:
    """Steps 1-4 of the module notes for the mission log ``mission`` and its smoother result
    ``smoothed`` (:class:`jaxslam.smoother.mission.SmootherResult` of the batch smoother, or of
    the fixed-lag one: then no loop closures). Raises :class:`jaxslam.io.errors.InputError` for
    unreadable pings or pings outside the trajectory."""
    import time

    from jaxslam.io.errors import InputError
    from jaxslam.smoother.solver import LevenbergMarquardt, solve
    from jaxslam.sonar import slam, swath
    from jaxslam.sonar.io_mcap import read_sidescan_mcap

    t0 = time.perf_counter()
    sc = cfg.sonar
    pings = read_sidescan_mcap(mission, topic=sc.topic)
    sol = smoothed.solution
    poses, inside = ping_poses_from_solution(sol, pings.stamp_ns)
    summary = {"topic": sc.topic, "pings_read": int(pings.n_pings), "pings_outside_navigation": int((~inside).sum())}
    if not inside.any():
        raise InputError("no side-scan ping lies inside the smoothed trajectory's time span", file=mission, topic=sc.topic, kind="time")
    from jaxslam.sonar import maps

    pings = maps.select_pings(pings, inside)
    poses = maps.subset_poses(poses, inside)
    mounting = SonarMounting.from_degrees(sc.lever_arm_frd, sc.mounting_rpy_deg)
    windows, unmapped = pass_windows(poses.R_ned_frd, max_pings)
    summary.update(pings_in_turns=int(unmapped), local_maps=len(windows))
    key_in, key_ping = _keyframe_pings(np.asarray(sol.stamp_ns), pings.stamp_ns)
    from jaxslam.lie import so3

    R_kf = np.asarray(jax.vmap(so3.from_quat)(jnp.asarray(sol.q_ned_frd[key_in])))
    X_kf = slam.se2_from_ned(np.asarray(sol.p_ned)[key_in], R_kf)
    res = float(sc.resolution_m)
    # detections of one object on opposite passes differ by twice its layover (``h zeta / g``:
    # metres at near range, more than the navigation's cm under GNSS): JCBB gates with an
    # across-track layover sigma for ``sigma_zeta = zeta_prior[1]``; the factors model the
    # layover themselves and get the detector's sigma only
    swaths, bottom = swath.process_swaths(pings, res, min_range_m=float(sc.blind_zone_m))
    alt = np.asarray(bottom.altitude_m, np.float64)
    h_med = float(np.median(alt[np.isfinite(alt)])) if np.isfinite(alt).any() else 10.0  # m, no bottom found: a typical altitude
    noise = DetectionNoise(layover_m2=h_med * float(zeta_prior[1]))
    obs = observations_from_maps(pings, poses, mounting, key_ping, X_kf, windows, resolution_m=res, noise=noise,
                                 factor_noise=DetectionNoise(), kf_stamp_ns=np.asarray(sol.stamp_ns)[key_in], swaths=swaths) if windows else None
    empty = np.zeros((0, 4)), np.zeros((0, 2, 2))
    if obs is None or obs.z.shape[0] == 0:
        summary.update(detections=0, landmarks=0, loop_closures=0, loop_closure_status="none: no detections", seconds=round(time.perf_counter() - t0, 3))
        return SonarStage(None, *empty, obs, np.zeros(0), pings, poses, summary, swaths=swaths)
    # landmarks seen in at least `min_maps` local maps (the others close no loop)
    ids, inv = np.unique(obs.assoc, return_inverse=True)
    win = np.searchsorted([w[0] for w in windows], obs.ping, side="right") - 1  # local map of each detection
    maps_of = [np.unique(win[inv == k]).size for k in range(ids.size)]
    keep_lm = np.asarray(maps_of) >= min_maps
    use = keep_lm[inv]
    summary.update(detections=int(obs.z.shape[0]), associations_accepted=int(obs.associations_accepted), landmarks=int(ids.size), landmarks_reobserved=int(keep_lm.sum()))
    fixed_lag = smoothed.windows is not None
    if fixed_lag or not use.any():
        why = "none: fixed-lag smoother (loop closures need smoother.mode: batch)" if fixed_lag else "none: no landmark re-observed in another local map"
        summary.update(loop_closures=0, loop_closure_status=why, seconds=round(time.perf_counter() - t0, 3))
        return SonarStage(None, *empty, obs, np.zeros(0), pings, poses, summary, swaths=swaths)
    sel = np.nonzero(use)[0]
    lm_of = np.unique(inv[sel], return_inverse=True)[1]
    L, Mo = int(lm_of.max()) + 1, sel.size
    key = key_in[obs.keyframe[sel]]  # mission keyframe index of each observation
    # altitude of the transducer above the seabed at the observing ping (bottom tracked)
    h = np.asarray(bottom.altitude_m, np.float64)[obs.ping[sel]]
    h = np.where(np.isfinite(h), h, h_med)
    prm = np.concatenate([obs.z[sel], h[:, None], np.broadcast_to(mounting.lever_arm_frd[:2], (Mo, 2))], axis=1)
    sw_ids = np.arange(Mo)
    psi = "linear"
    ss = Factors.create(sidescan_pose3_kind(psi), np.stack([key, lm_of, sw_ids], 1), jnp.asarray(prm), Gaussian.diagonal(jnp.asarray(obs.sigma[sel])))
    sp = rf.switch_prior_factors(sw_ids, 1.0, switch_sigma)
    mu = jnp.broadcast_to(jnp.array([zeta_prior[0], rho_prior[0]], jnp.float64), (L, 2))
    shape = Factors.create(LANDMARK_SHAPE_PRIOR, np.arange(L)[:, None], mu, Gaussian.diagonal(jnp.array([zeta_prior[1], rho_prior[1]], jnp.float64)))
    g0 = smoothed.graph
    variables = {vt: g0.counts[vt.name] for vt in g0.var_types}
    variables.update({LANDMARK4: L, rf.SWITCH: Mo})
    graph = Graph(list(g0.factors) + [ss, sp, shape], variables)
    seen = obs.p_ned[sel]
    l0 = np.stack([np.r_[np.median(seen[lm_of == k], axis=0), zeta_prior[0], rho_prior[0]] for k in range(L)])
    v0 = Values({**smoothed.values.arrays, LANDMARK4.name: jnp.asarray(l0), rf.SWITCH.name: jnp.ones((Mo, 1))})
    t1 = time.perf_counter()
    out = solve(graph, v0, LevenbergMarquardt(max_iterations=int(cfg.smoother.max_iterations)))
    v = out.values
    sw = rf.switch_weights(v, psi)
    corrected_sol = _corrected_solution(smoothed, g0, v)
    from jaxslam.smoother.marginals import Marginals

    lm_cov = np.zeros((L, 2, 2))
    try:
        mg = Marginals(graph, v)
        for k in range(L):
            lm_cov[k] = mg.covariance(LANDMARK4, k)[:2, :2]
    except Exception as e:  # singular information (a landmark seen from one side only): report NaN
        log.warning("landmark covariances unavailable: %s", e)
        lm_cov[:] = np.nan
    corrected_sol = dataclasses.replace(corrected_sol, extra={
        **corrected_sol.extra, "cost": float(out.cost), "initial_cost": float(out.initial_cost), "iterations": int(out.iterations)})
    t_solve = time.perf_counter() - t1
    corrected = dataclasses.replace(
        smoothed, solution=corrected_sol, cost=float(out.cost), initial_cost=float(out.initial_cost),
        iterations=int(out.iterations), result=out.result, graph=graph, values=v,
        seconds=smoothed.seconds + t_solve, timings={**(smoothed.timings or {}), "loop_closure_solve_s": t_solve},
    )
    shift = np.linalg.norm(corrected_sol.p_ned[:, :2] - sol.p_ned[:, :2], axis=1)
    poses_c, _ = ping_poses_from_solution(corrected_sol, pings.stamp_ns)
    summary.update(
        loop_closures=int(np.sum(sw > 0.5)),  # observations of re-observed landmarks kept (switch > 0.5)
        loop_closure_status="applied",
        observations=int(Mo),
        switched_off=int(np.sum(sw <= 0.5)),
        solve={"result": str(out.result), "iterations": int(out.iterations), "initial_cost": float(out.initial_cost), "cost": float(out.cost)},
        trajectory_shift_m={"mean": float(shift.mean()), "max": float(shift.max())},
        covariance="chain marginals of the navigation factors at the corrected optimum (landmark information not included: conservative)",
        seconds=round(time.perf_counter() - t0, 3),
    )
    lm_maps = [tuple(int(m) for m in np.unique(win[sel][lm_of == k])) for k in range(L)]
    return SonarStage(corrected, np.asarray(v[LANDMARK4]), lm_cov, obs, sw, pings, poses_c, summary, lm_maps, swaths=swaths)


SONAR_DIR = "sonar"
"""Sub-folder of a reprocess result holding the side-scan products (:func:`write_sonar_outputs`)."""


def write_sonar_outputs(outdir: os.PathLike | str, stage: SonarStage, cfg, window_pings: int = 120) -> dict:
    """Write ``outdir/sonar/``: the mosaic (``mosaic.png`` + ``.pgw`` + ``.prj``, ``coverage.*``:
    :func:`jaxslam.sonar.mosaic.write_mosaic_files`) georeferenced with the corrected trajectory
    (the smoothed one when no loop was closed) and ``landmarks.geojson`` (the loop-closure
    landmarks with their marginal covariances, else the detections' landmarks). Returns
    ``stage.summary`` with the files and mosaic georeference added (for ``summary["sonar"]``)."""
    import json

    from jaxslam.io.atomic import atomic_write_text
    from jaxslam.sonar import maps, mosaic, swath

    out = Path(outdir) / SONAR_DIR
    out.mkdir(parents=True, exist_ok=True)
    sc = cfg.sonar
    res = float(sc.resolution_m)
    mounting = SonarMounting.from_degrees(sc.lever_arm_frd, sc.mounting_rpy_deg)
    sw = stage.swaths if stage.swaths is not None else swath.process_swaths(stage.pings, res, min_range_m=float(sc.blind_zone_m))[0]
    mcfg = maps.MapConfig(resolution_m=res, window_pings=int(window_pings))
    layers = maps.build_local_maps(sw, stage.poses, mounting, mcfg, windows=maps.window_slices(sw.n_pings, mcfg.window_pings, mcfg.overlap))
    summary = dict(stage.summary)
    if layers:
        mo = mosaic.build_mosaic(layers, stage.poses.origin_lla, res)
        summary["mosaic"] = mosaic.write_mosaic_files(out, mo)
        summary["coverage_m2"] = mo.coverage_area_m2
    if stage.corrected is not None:
        L = stage.landmarks.shape[0]
        found = [mosaic.MosaicLandmark(stage.landmarks[k, :2], stage.landmark_cov[k], stage.landmark_maps[k], 0.0, 0.0, "unknown") for k in range(L)]
        source = "loop-closure landmarks [n, e] with marginal covariances (zeta, rho: properties)"
        gj = mosaic.landmarks_geojson(found, stage.poses.origin_lla, res)
        for k, f in enumerate(gj["features"]):
            f["properties"].update(zeta_m=float(stage.landmarks[k, 2]), rho_m=float(stage.landmarks[k, 3]))
    else:
        found, _ = mosaic.collect_landmarks(layers) if layers else ([], 0)
        source = "detections associated across local maps (no loop closure)"
        gj = mosaic.landmarks_geojson(found, stage.poses.origin_lla, res)
    for f in gj["features"]:  # a covariance that could not be computed is null, not NaN
        pr = f["properties"]
        if not np.all(np.isfinite(pr["cov_ne_m2"])):
            pr.update(cov_ne_m2=None, sigma_major_m=None, sigma_minor_m=None, major_axis_azimuth_deg=None)
    atomic_write_text(out / "landmarks.geojson", json.dumps(gj, allow_nan=False) + "\n")
    summary["landmarks_geojson"] = {"file": f"{SONAR_DIR}/landmarks.geojson", "features": len(gj["features"]), "source": source}
    summary["folder"] = SONAR_DIR
    return summary
