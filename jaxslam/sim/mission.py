"""Simulated survey missions: scenario, truth integration, sensor synthesis -> ``MissionLog``.

Time axis: the simulation starts at ``t = 0`` (``start_time_ns``) with the vessel at rest on the
first waypoint; IMU stamps are ``t_k = k dt`` for ``k = 1..N`` (``dt`` an integer number of ns),
so sample ``k`` is the mean over ``(t_{k-1}, t_k]`` and ``Truth`` holds the state at the stamps.

Truth integration: the planar state ``x = (n, e, psi, u, v, r, X, Y, N)`` (pose, velocity,
thrust) is integrated with fixed-step RK4 (an even number ``n_sub`` of substeps of at most
``max_substep_s`` per IMU interval) inside one ``lax.scan`` over IMU intervals; waypoint switching
happens only at IMU stamps, so the right-hand side is smooth inside every interval. Roll, pitch and
heave are closed-form functions of time. The ideal ``f_b`` and ``w_b`` (``jaxslam.sim.sensors``)
are evaluated, batched, at every substep node, and each IMU sample is their composite-Simpson mean
over its interval (error ``h^4 max|f''''| / 180``, far below 1e-12). GNSS fixes measured between
nodes use the planar pose by cubic Hermite interpolation (same fourth order) and the closed-form
wave motion at the exact measurement time. Everything is deterministic given the seed.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import typing
from pathlib import Path
from typing import Any, Mapping, Optional, Union

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from jaxslam import geodesy
from jaxslam.lie import euler
from jaxslam.measurements import GnssFixes, ImuSamples, MissionLog, Truth
from jaxslam.sim import sensors, vessel
from jaxslam.sim.sensors import AntennaSpec, GnssSpec, ImuSpec, SidescanSpec
from jaxslam.sim.vessel import ControllerGains, SurveyGeometry, VesselParams, WaveMotion

__all__ = [
    "ScenarioError",
    "SimScenario",
    "SimResult",
    "simulate",
    "simulate_mission",
    "noise_free",
    "scenario_from_dict",
    "scenario_to_dict",
    "load_scenario",
]

# Per-purpose subkeys of the mission seed (fold_in constants: adding a source never changes others)
_KEY_WAVES, _KEY_BA0, _KEY_BG0, _KEY_BA, _KEY_BG, _KEY_IMU, _KEY_GNSS = range(7)


class ScenarioError(ValueError):
    """A scenario value or key is wrong; the message names the key path."""


@dataclasses.dataclass(frozen=True)
class SimScenario:
    """A simulated mission.

    duration_s: simulated time after the start (s); IMU samples ``round(duration * rate)``.
    seed: default seed of :func:`simulate_mission`.
    start_time_ns: clock value of ``t = 0`` (int64 ns, IMU clock).
    origin_lla: local NED origin (deg, deg, m); the survey is laid out in its tangent plane.
    earth_rotation: include ``w_ie`` in the ideal gyro / accelerometer (navigation model).
    static_s: the vessel lies still (no thrust, no waves) for this long before the survey starts.
    max_substep_s: largest RK4 step of the truth integration (s); the number of substeps per
        IMU interval is rounded up to an even number (Simpson means).
    """

    duration_s: float = 600.0
    seed: int = 0
    name: str = "survey"
    start_time_ns: int = 1_700_000_000_000_000_000
    origin_lla: tuple[float, float, float] = (63.44, 10.40, 0.0)
    earth_rotation: bool = False
    static_s: float = 0.0
    max_substep_s: float = 2.5e-3
    survey: SurveyGeometry = SurveyGeometry()
    controller: ControllerGains = ControllerGains()
    vessel: VesselParams = VesselParams()
    waves: WaveMotion = WaveMotion()
    imu: ImuSpec = ImuSpec()
    gnss: GnssSpec = GnssSpec()
    sidescan: Optional[SidescanSpec] = None  # a side-scan sonar (jaxslam.sonar.sim.mission_sidescan)


@dataclasses.dataclass(frozen=True)
class SimResult:
    """Everything the simulator knows (numpy). ``log`` is what the estimators get.

    At the IMU stamps (N rows): ``t_s`` (s since start), ``p_ned``, ``v_ned``, ``a_ned`` (m, m/s,
    m/s^2), ``R_ned_frd`` (N, 3, 3), ``rpy`` (rad), instantaneous ideal ``omega_frd`` (rad/s, incl.
    ``R^T w_ie``) and ``specific_force_frd`` (m/s^2), the noise- and bias-free IMU samples
    ``gyro_mean_frd`` / ``accel_mean_frd`` (means over the preceding interval), the planar
    velocity ``nu`` (u, v, r), thrust ``tau`` (X, Y, N) and the active ``segment`` index.
    Per antenna role: ``gnss_true_time_s`` (M,) measurement times (s since start) and
    ``gnss_true_ned`` (M, 3) true antenna positions. ``earth_rate_ned`` (3,) as used.
    """

    log: MissionLog
    scenario: SimScenario
    seed: int
    t_s: np.ndarray
    p_ned: np.ndarray
    v_ned: np.ndarray
    a_ned: np.ndarray
    R_ned_frd: np.ndarray
    rpy: np.ndarray
    omega_frd: np.ndarray
    specific_force_frd: np.ndarray
    gyro_mean_frd: np.ndarray
    accel_mean_frd: np.ndarray
    nu: np.ndarray
    tau: np.ndarray
    segment: np.ndarray
    waypoints_ne: np.ndarray
    gnss_true_time_s: dict[str, np.ndarray]
    gnss_true_ned: dict[str, np.ndarray]
    earth_rate_ned: np.ndarray


# --------------------------------------------------------------------------------------------
# Truth model (pytree) and its right-hand side
# --------------------------------------------------------------------------------------------
class _Model(eqx.Module):
    vessel: vessel.Vessel
    ctrl: vessel.Controller
    waves: vessel.Waves
    origin_lla: Float[Array, "3"]
    w_ie: Float[Array, "3"]


def _planar_rhs(model: _Model, idx: Int[Array, ""]):
    """``x_dot = f(t, x)`` of the planar state with segment ``idx`` active (thesis 4.5.2)."""

    def f(t, x):
        eta, nu, tau = x[0:3], x[3:6], x[6:9]
        tau_cmd = vessel.control_law(model.ctrl, model.vessel, t, x[0:2], x[2], nu, idx)
        return jnp.concatenate(
            [
                vessel.kinematics(eta[2], nu),
                vessel.kinetics(model.vessel, nu, tau),
                (tau_cmd - tau) / model.ctrl.actuator_tau,
            ]
        )

    return f


def _body(model: _Model, t: Array, x: Float[Array, "9"]) -> dict[str, Array]:
    """6-DOF body motion and ideal sensors at time ``t`` (s) from the planar state ``x``.

    Depends on the state only (the thrust is a state), not on the active segment."""
    nu = x[3:6]
    nu_dot = vessel.kinetics(model.vessel, nu, x[6:9])
    out = vessel.body_motion(model.waves, t, x[0:3], nu, nu_dot)
    R = out["R_ned_frd"]
    g = sensors.gravity_ned(model.origin_lla, out["p_ned"][2])
    out["specific_force_frd"] = sensors.ideal_specific_force(R, out["a_ned"], out["v_ned"], g, model.w_ie)
    out["omega_frd"] = sensors.ideal_angular_rate(R, out.pop("omega_nb_frd"), model.w_ie)
    return out


def _substeps(f, t0: Array, x: Array, h: Array, n_sub: int) -> Float[Array, "n_sub 9"]:
    """``n_sub`` RK4 steps (unrolled) from ``t0``; returns the states after each step."""
    nodes = []
    for j in range(n_sub):
        x = vessel.rk4_step(f, t0 + j * h, x, h)
        nodes.append(x)
    return jnp.stack(nodes)


def _integrate(model: _Model, x0: Array, dt: Array, n_imu: int, n_sub: int):
    """Scan over IMU intervals: the states after every substep, (N, n_sub, 9), and the segment
    index (N,) chosen at each stamp for the following interval."""
    h = dt / n_sub

    def outer(carry, k):
        x, idx = carry
        nodes = _substeps(_planar_rhs(model, idx), k * dt, x, h, n_sub)
        idx = vessel.advance_waypoint(model.ctrl, idx, nodes[-1, 0:2])
        return (nodes[-1], idx), (nodes, idx)

    _, out = jax.lax.scan(outer, (x0, jnp.asarray(0)), jnp.arange(n_imu))
    return out


def _dense(model: _Model, x0: Array, nodes: Array, dt: Array, n_sub: int):
    """Body motion and ideal sensors at the stamps, and the interval means of ``(f_b, w_b)``
    (N, 6) by composite Simpson over the substep nodes (``n_sub`` even): the error of a mean is
    at most ``h^4 max|q''''| / 180``, below 1e-12 m/s^2 (rad/s) for wave periods above 1 s."""
    n_imu = nodes.shape[0]
    h = dt / n_sub
    xs = jnp.concatenate([x0[None], nodes.reshape(-1, 9)], axis=0)  # (N n_sub + 1, 9)
    ts = h * jnp.arange(xs.shape[0])
    out = jax.vmap(lambda t, x: _body(model, t, x))(ts, xs)
    q = jnp.concatenate([out["specific_force_frd"], out["omega_frd"]], axis=1)
    w = jnp.ones(n_sub + 1).at[1:-1:2].set(4.0).at[2:-1:2].set(2.0) / (3.0 * n_sub)
    rows = n_sub * jnp.arange(n_imu)[:, None] + jnp.arange(n_sub + 1)[None, :]
    means = jnp.einsum("j,kjc->kc", w, q[rows])
    at_stamps = {k: v[n_sub::n_sub] for k, v in out.items()}
    return at_stamps, means


def _hermite_eta(xa: Array, xb: Array, h: Array, s: Array) -> Float[Array, "3"]:
    """Cubic Hermite interpolation of ``eta = (n, e, psi)`` between two nodes ``h`` apart at
    offset ``s`` (``eta_dot`` from the kinematics); error ``h^4 max|eta''''| / 384``."""
    th = s / h
    h00 = 2 * th**3 - 3 * th**2 + 1
    h10 = th**3 - 2 * th**2 + th
    h01 = -2 * th**3 + 3 * th**2
    h11 = th**3 - th**2
    da = vessel.kinematics(xa[2], xa[3:6])
    db = vessel.kinematics(xb[2], xb[3:6])
    return h00 * xa[0:3] + h10 * h * da + h01 * xb[0:3] + h11 * h * db


def _pose(model: _Model, t: Array, eta: Float[Array, "3"]) -> tuple[Array, Array]:
    """Body origin (NED, m) and ``R_ned_frd`` at time ``t`` from the planar pose ``eta``."""
    y, _, _ = vessel.wave_motion(model.waves, t)
    p = jnp.stack([eta[0], eta[1], y[2]])
    return p, euler.euler_to_matrix(jnp.stack([y[0], y[1], eta[2]]))


class _ImuErrors(eqx.Module):
    """IMU error constants (traced, so changing them does not recompile): initial biases
    ``b0 = mean + sigma N(0, I)``, Gauss-Markov ``(phi, sigma_w)`` per step, white-noise sigmas
    per sample."""

    ba0_mean: Float[Array, "3"]
    ba0_sigma: Float[Array, ""]
    bg0_mean: Float[Array, "3"]
    bg0_sigma: Float[Array, ""]
    phi_a: Float[Array, ""]
    sigma_wa: Float[Array, ""]
    phi_g: Float[Array, ""]
    sigma_wg: Float[Array, ""]
    sigma_accel: Float[Array, ""]
    sigma_gyro: Float[Array, ""]


class _GnssErrors(eqx.Module):
    """Antenna lever arms (n_ant, 3) m FRD and NED noise sigmas (n_ant, 3) m."""

    lever_arms: Float[Array, "n_ant 3"]
    sigma_gnss: Float[Array, "n_ant 3"]


@functools.partial(jax.jit, static_argnames=("n_imu", "n_sub"))
def _run(
    model: _Model, x0: Array, dt: Array, key: Array, err: _ImuErrors, n_imu: int, n_sub: int
) -> dict[str, Array]:
    """Truth and IMU samples of one mission (one compilation per ``n_imu, n_sub``)."""
    nodes, idxs = _integrate(model, x0, dt, n_imu, n_sub)
    dense, means = _dense(model, x0, nodes, dt, n_sub)
    out = dict(dense)
    out.update(nodes=nodes, segment=idxs, accel_mean=means[:, 0:3], gyro_mean=means[:, 3:6])

    k = lambda i: jax.random.fold_in(key, i)  # noqa: E731
    ba0 = err.ba0_mean + err.ba0_sigma * jax.random.normal(k(_KEY_BA0), (3,))
    bg0 = err.bg0_mean + err.bg0_sigma * jax.random.normal(k(_KEY_BG0), (3,))
    ba = sensors.gauss_markov_sequence(k(_KEY_BA), ba0, n_imu, err.phi_a, err.sigma_wa)
    bg = sensors.gauss_markov_sequence(k(_KEY_BG), bg0, n_imu, err.phi_g, err.sigma_wg)
    accel, gyro = sensors.add_imu_errors(
        k(_KEY_IMU), out["accel_mean"], out["gyro_mean"], ba, bg, err.sigma_accel, err.sigma_gyro
    )
    out.update(accel_bias=ba, gyro_bias=bg, accel=accel, gyro=gyro)

    return out


@functools.partial(jax.jit, static_argnames=("n_sub",))
def _gnss(
    model: _Model, x0: Array, nodes: Array, dt: Array, key: Array, err: _GnssErrors, t_fix: Array,
    n_sub: int,
) -> dict[str, Array]:
    """True antenna positions and noisy fixes (lla) at the measurement times ``t_fix`` (s): the
    planar pose by cubic Hermite interpolation between the substep nodes (same order as RK4),
    roll / pitch / heave from their closed form at ``t_fix``."""
    out = {}
    h = dt / n_sub
    xs = jnp.concatenate([x0[None], nodes.reshape(-1, 9)], axis=0)
    j = jnp.clip(jnp.floor(t_fix / h).astype(jnp.int32), 0, xs.shape[0] - 2)
    eta = jax.vmap(lambda a, b, s: _hermite_eta(a, b, h, s))(xs[j], xs[j + 1], t_fix - j * h)
    p_f, R_f = jax.vmap(lambda t, e: _pose(model, t, e))(t_fix, eta)
    kg = jax.random.fold_in(key, _KEY_GNSS)
    for i in range(err.lever_arms.shape[0]):
        true_ned = sensors.antenna_positions(p_f, R_f, err.lever_arms[i])
        noise = err.sigma_gnss[i] * jax.random.normal(jax.random.fold_in(kg, i), true_ned.shape)
        lla = jax.vmap(geodesy.ned_to_lla, in_axes=(0, None))(true_ned + noise, model.origin_lla)
        out[f"gnss{i}_true_ned"] = true_ned
        out[f"gnss{i}_lla"] = lla
    return out


# --------------------------------------------------------------------------------------------
# Simulation
# --------------------------------------------------------------------------------------------
def _period_ns(rate_hz: float, what: str) -> int:
    if not rate_hz > 0.0:
        raise ScenarioError(f"{what}: must be > 0, got {rate_hz!r}")
    return int(round(1e9 / rate_hz))


def _validate(sc: SimScenario) -> None:
    nonneg = {
        "static_s": sc.static_s,
        "imu.accelerometer_noise_density": sc.imu.accelerometer_noise_density,
        "imu.gyroscope_noise_density": sc.imu.gyroscope_noise_density,
        "imu.accelerometer_random_walk": sc.imu.accelerometer_random_walk,
        "imu.gyroscope_random_walk": sc.imu.gyroscope_random_walk,
        "gnss.primary.sigma_horizontal": sc.gnss.primary.sigma_horizontal,
        "gnss.primary.sigma_vertical": sc.gnss.primary.sigma_vertical,
    }
    if sc.gnss.secondary is not None:
        nonneg["gnss.secondary.sigma_horizontal"] = sc.gnss.secondary.sigma_horizontal
        nonneg["gnss.secondary.sigma_vertical"] = sc.gnss.secondary.sigma_vertical
    for k, v in nonneg.items():
        if not v >= 0.0:
            raise ScenarioError(f"{k}: must be >= 0, got {v!r}")
    positive = {
        "duration_s": sc.duration_s,
        "max_substep_s": sc.max_substep_s,
        "imu.rate_hz": sc.imu.rate_hz,
        "gnss.rate_hz": sc.gnss.rate_hz,
        "imu.accelerometer_bias_tau_s": sc.imu.accelerometer_bias_tau_s,
        "imu.gyroscope_bias_tau_s": sc.imu.gyroscope_bias_tau_s,
        "survey.speed_mps": sc.survey.speed_mps,
        "controller.actuator_tau_s": sc.controller.actuator_tau_s,
        "controller.lookahead_m": sc.controller.lookahead_m,
    }
    if sc.sidescan is not None:
        ss = sc.sidescan
        positive.update({"sidescan.ping_rate_hz": ss.ping_rate_hz, "sidescan.max_range_m": ss.max_range_m,
                         "sidescan.seabed_depth_m": ss.seabed_depth_m, "sidescan.target_radius_m": ss.target_radius_m,
                         "sidescan.target_height_m": ss.target_height_m})
        if ss.n_samples < 16 or ss.targets_per_gap < 0:
            raise ScenarioError("sidescan: n_samples must be >= 16 and targets_per_gap >= 0")
    if sc.gnss.outage_s is not None and not sc.gnss.outage_s[1] > sc.gnss.outage_s[0]:
        raise ScenarioError(f"gnss.outage_s: end must be after start, got {sc.gnss.outage_s!r}")
    for k, v in positive.items():
        if not v > 0.0:
            raise ScenarioError(f"{k}: must be > 0, got {v!r}")


def _initial_bias_sigma(given, sigma, tau: float, rw: float) -> tuple[np.ndarray, float]:
    """(mean, sigma) of the initial bias: the given value exactly, else ``N(0, sigma^2)`` with
    ``sigma = None`` meaning the stationary Gauss-Markov sigma (0 for a random walk)."""
    if given is not None:
        return np.asarray(given, dtype=float), 0.0
    if sigma is None:
        s = sensors.gauss_markov_stationary_sigma(tau, rw)
        sigma = 0.0 if math.isinf(s) else s
    return np.zeros(3), float(sigma)


def _truth_model(sc: SimScenario, key: Array) -> tuple[_Model, np.ndarray, np.ndarray]:
    """Truth pytree, initial planar state (at rest on the first waypoint, heading along the
    first leg) and the waypoints (K, 2)."""
    origin = jnp.asarray(sc.origin_lla, dtype=jnp.float64)
    wps = vessel.lawnmower_waypoints(sc.survey, max(sc.duration_s - sc.static_s, 0.0))
    # wave phases from the seed; waves_model uses the first columns (<= 64 components per axis)
    phases = 2.0 * np.pi * np.asarray(jax.random.uniform(jax.random.fold_in(key, _KEY_WAVES), (3, 64)))
    model = _Model(
        vessel=vessel.vessel_model(sc.vessel),
        ctrl=vessel.controller_model(sc.controller, sc.survey, wps, sc.static_s),
        waves=vessel.waves_model(sc.waves, phases, sc.static_s),
        origin_lla=origin,
        w_ie=sensors.earth_rate(origin, sc.earth_rotation),
    )
    d0 = wps[1] - wps[0]
    x0 = np.array([wps[0, 0], wps[0, 1], math.atan2(d0[1], d0[0]), 0, 0, 0, 0, 0, 0], dtype=float)
    return model, x0, wps


def _imu_errors(imu: ImuSpec, dt: float) -> _ImuErrors:
    """Discrete IMU error constants for the sample period ``dt`` (s)."""
    ba0, sba0 = _initial_bias_sigma(imu.initial_accel_bias, imu.initial_accel_bias_sigma,
                                    imu.accelerometer_bias_tau_s, imu.accelerometer_random_walk)
    bg0, sbg0 = _initial_bias_sigma(imu.initial_gyro_bias, imu.initial_gyro_bias_sigma,
                                    imu.gyroscope_bias_tau_s, imu.gyroscope_random_walk)
    pa, swa = sensors.gauss_markov_coefficients(dt, imu.accelerometer_bias_tau_s, imu.accelerometer_random_walk)
    pg, swg = sensors.gauss_markov_coefficients(dt, imu.gyroscope_bias_tau_s, imu.gyroscope_random_walk)
    a = jnp.asarray
    return _ImuErrors(
        ba0_mean=a(ba0), ba0_sigma=a(sba0), bg0_mean=a(bg0), bg0_sigma=a(sbg0),
        phi_a=a(pa), sigma_wa=a(swa), phi_g=a(pg), sigma_wg=a(swg),
        sigma_accel=a(sensors.white_noise_sigma(imu.accelerometer_noise_density, dt)),
        sigma_gyro=a(sensors.white_noise_sigma(imu.gyroscope_noise_density, dt)),
    )


def _antennas(g: GnssSpec) -> dict[str, AntennaSpec]:
    return {"primary": g.primary} | ({} if g.secondary is None else {"secondary": g.secondary})


def _gnss_errors(g: GnssSpec) -> _GnssErrors:
    ants = _antennas(g).values()
    return _GnssErrors(
        lever_arms=jnp.asarray([a.lever_arm_frd for a in ants], dtype=jnp.float64),
        sigma_gnss=jnp.asarray(
            [[a.sigma_horizontal, a.sigma_horizontal, a.sigma_vertical] for a in ants], dtype=jnp.float64
        ),
    )


def _gnss_times(g: GnssSpec, dt_ns: int, n_imu: int) -> tuple[np.ndarray, np.ndarray]:
    """Fix stamps relative to the start (int64 ns) and true measurement times (s)."""
    offset_ns = int(round(g.time_offset_s * 1e9))
    rel = sensors.gnss_stamps_ns(
        _period_ns(g.rate_hz, "gnss.rate_hz"), int(round(g.stamp_phase_s * 1e9)), offset_ns,
        dt_ns, n_imu * dt_ns,
    )
    return rel, (rel - offset_ns) * 1e-9


def _outside_outage(g: GnssSpec, rel: np.ndarray) -> np.ndarray:
    """(M,) bool: fixes (stamps ``rel`` ns after the start) outside ``g.outage_s``."""
    if g.outage_s is None:
        return np.ones(rel.shape, bool)
    t = rel * 1e-9
    return ~((t >= g.outage_s[0]) & (t < g.outage_s[1]))


def _log(sc: SimScenario, seed: int, out: dict, stamps: np.ndarray, rel: np.ndarray) -> MissionLog:
    """The estimator-facing containers."""
    imu = ImuSamples(stamp_ns=stamps, gyro_frd=out["gyro"], accel_frd=out["accel"], topic=sc.imu.topic)
    fixes = {}
    for i, (role, ant) in enumerate(_antennas(sc.gnss).items()):
        sig2 = np.array([ant.sigma_horizontal, ant.sigma_horizontal, ant.sigma_vertical]) ** 2
        fixes[role] = GnssFixes(
            stamp_ns=np.int64(sc.start_time_ns) + rel,
            lla=out[f"gnss{i}_lla"],
            cov_ned=np.broadcast_to(np.diag(sig2), (rel.size, 3, 3)).copy(),
            topic=ant.topic,
        )
    if sc.gnss.outage_s is not None:  # a dropout: the receiver reports nothing
        keep = _outside_outage(sc.gnss, rel)
        fixes = {r: GnssFixes(f.stamp_ns[keep], f.lla[keep], f.cov_ned[keep], f.topic) for r, f in fixes.items()}
    counts = {imu.topic: {"read": imu.n}} | {f.topic: {"read": f.n} for f in fixes.values()}
    truth = Truth(
        stamp_ns=stamps, p_ned=out["p_ned"], v_ned=out["v_ned"], R_ned_frd=out["R_ned_frd"],
        accel_bias=out["accel_bias"], gyro_bias=out["gyro_bias"],
    )
    return MissionLog(
        source=f"sim:{sc.name} seed={seed}", imu=imu, gnss=fixes, counts=counts,
        origin_lla=np.asarray(sc.origin_lla, dtype=float), truth=truth,
    )


def simulate(scenario: SimScenario, seed: Optional[int] = None) -> SimResult:
    """Run ``scenario`` (seed ``scenario.seed`` unless given): truth, IMU, GNSS -> :class:`SimResult`."""
    sc = scenario
    _validate(sc)
    seed = int(sc.seed if seed is None else seed)
    key = jax.random.key(seed)
    dt_ns = _period_ns(sc.imu.rate_hz, "imu.rate_hz")
    dt = dt_ns * 1e-9
    n_imu = int(round(sc.duration_s / dt))
    if n_imu < 2:
        raise ScenarioError("duration_s: shorter than two IMU periods")
    n_sub = 2 * max(1, int(math.ceil(dt / (2.0 * sc.max_substep_s) - 1e-9)))  # even: Simpson

    model, x0, wps = _truth_model(sc, key)
    x0 = jnp.asarray(x0)
    out = _run(model, x0, jnp.asarray(dt), key, _imu_errors(sc.imu, dt), n_imu, n_sub)
    rel, t_true = _gnss_times(sc.gnss, dt_ns, n_imu)
    m = int(t_true.size)
    t_pad = np.zeros(max(8, 1 << max(m - 1, 0).bit_length()))  # power of two: shared compilations
    t_pad[:m] = t_true
    gerr = _gnss_errors(sc.gnss)
    gn = _gnss(model, x0, out["nodes"], jnp.asarray(dt), key, gerr, jnp.asarray(t_pad), n_sub)
    out.update({name: v[:m] for name, v in gn.items()})
    out = {name: np.asarray(v) for name, v in out.items()}

    stamps = np.int64(sc.start_time_ns) + np.int64(dt_ns) * np.arange(1, n_imu + 1, dtype=np.int64)
    roles = list(_antennas(sc.gnss))
    keep = _outside_outage(sc.gnss, rel)
    return SimResult(
        log=_log(sc, seed, out, stamps, rel), scenario=sc, seed=seed,
        t_s=dt * np.arange(1, n_imu + 1),
        p_ned=out["p_ned"], v_ned=out["v_ned"], a_ned=out["a_ned"],
        R_ned_frd=out["R_ned_frd"], rpy=out["rpy"], omega_frd=out["omega_frd"],
        specific_force_frd=out["specific_force_frd"],
        gyro_mean_frd=out["gyro_mean"], accel_mean_frd=out["accel_mean"],
        nu=out["nodes"][:, -1, 3:6], tau=out["nodes"][:, -1, 6:9], segment=out["segment"],
        waypoints_ne=wps,
        gnss_true_time_s={r: t_true[keep].copy() for r in roles},
        gnss_true_ned={r: out[f"gnss{i}_true_ned"][keep] for i, r in enumerate(roles)},
        earth_rate_ned=np.asarray(model.w_ie),
    )


def simulate_mission(scenario: SimScenario, seed: Optional[int] = None) -> MissionLog:
    """The simulated mission as the estimators see it, with ``truth`` and ``origin_lla`` set.

    Deterministic given ``seed`` (default ``scenario.seed``)."""
    return simulate(scenario, seed).log


def noise_free(scenario: SimScenario) -> SimScenario:
    """Copy of ``scenario`` with every sensor error off (no noise, zero constant biases)."""
    imu = dataclasses.replace(
        scenario.imu,
        accelerometer_noise_density=0.0, gyroscope_noise_density=0.0,
        accelerometer_random_walk=0.0, gyroscope_random_walk=0.0,
        initial_accel_bias=(0.0, 0.0, 0.0), initial_gyro_bias=(0.0, 0.0, 0.0),
    )
    ants = {"primary": dataclasses.replace(scenario.gnss.primary, sigma_horizontal=0.0, sigma_vertical=0.0)}
    if scenario.gnss.secondary is not None:
        ants["secondary"] = dataclasses.replace(
            scenario.gnss.secondary, sigma_horizontal=0.0, sigma_vertical=0.0
        )
    else:
        ants["secondary"] = None
    return dataclasses.replace(scenario, imu=imu, gnss=dataclasses.replace(scenario.gnss, **ants))


# --------------------------------------------------------------------------------------------
# YAML / dict round trip
# --------------------------------------------------------------------------------------------
def _coerce(value: Any, hint: Any, base: Any, key: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin is Union:  # Optional[X]
        if value is None:
            return None
        inner = [a for a in args if a is not type(None)][0]
        return _coerce(value, inner, base, key)
    if dataclasses.is_dataclass(hint):
        if base is None:
            base = hint()
        if not isinstance(value, Mapping):
            raise ScenarioError(f"{key}: expected a mapping, got {value!r}")
        return _build(hint, value, base, key)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ScenarioError(f"{key}: expected a list, got {value!r}")
        if not (len(args) == 2 and args[1] is Ellipsis) and len(value) != len(args):
            raise ScenarioError(f"{key}: expected {len(args)} numbers, got {value!r}")
        try:
            return tuple(float(v) for v in value)
        except (TypeError, ValueError):
            raise ScenarioError(f"{key}: expected numbers, got {value!r}") from None
    if hint is bool:
        if not isinstance(value, bool):
            raise ScenarioError(f"{key}: expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{key}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(f"{key}: expected a number, got {value!r}")
        v = float(value)
        if math.isnan(v):
            raise ScenarioError(f"{key}: value is NaN")
        return v
    if hint is str:
        if not isinstance(value, str):
            raise ScenarioError(f"{key}: expected a string, got {value!r}")
        return value
    raise ScenarioError(f"{key}: unsupported type {hint!r}")  # pragma: no cover


def _build(cls, data: Mapping, base: Any, path: str):
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ScenarioError(f"unknown scenario key(s) in {path or 'scenario'}: {', '.join(unknown)}")
    kw = {}
    for name, value in data.items():
        key = f"{path}.{name}" if path else name
        sub_base = getattr(base, name)
        if sub_base is None and isinstance(value, Mapping):
            sub_base = getattr(cls(), name)  # e.g. gnss.secondary re-enabled: its own defaults
        kw[name] = _coerce(value, hints[name], sub_base, key)
    return dataclasses.replace(base, **kw)


def scenario_from_dict(data: Optional[Mapping], base: SimScenario = SimScenario()) -> SimScenario:
    """Scenario from a plain (parsed YAML) mapping, merged onto ``base``; unknown keys are an
    error naming them; ``gnss: {secondary: null}`` selects a single antenna."""
    sc = _build(SimScenario, data or {}, base, "")
    _validate(sc)
    return sc


def scenario_to_dict(sc: SimScenario) -> dict:
    """Plain mapping (lists for tuples), the inverse of :func:`scenario_from_dict`."""

    def conv(obj):
        if dataclasses.is_dataclass(obj):
            return {f.name: conv(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
        if isinstance(obj, tuple):
            return [conv(v) for v in obj]
        return obj

    return conv(sc)


def load_scenario(path: Union[str, Path]) -> SimScenario:
    """Read a scenario YAML file (keys as :class:`SimScenario`, nested sections ``survey``,
    ``controller``, ``vessel``, ``waves``, ``imu``, ``gnss``)."""
    import yaml

    text = Path(path).read_text()
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ScenarioError(f"{path}: not valid YAML: {e}") from None
    if data is not None and not isinstance(data, Mapping):
        raise ScenarioError(f"{path}: expected a mapping at the top level")
    return scenario_from_dict(data)
