"""The 15-state INS as a UKF-M model (thesis 5.6; Brossard, Barrau & Bonnabel 2020).

State ``x = (R, v, p, b_a, b_g)`` (:class:`jaxslam.models.ins.NavState`) with the retraction
``phi(x, xi) = (Exp(xi_theta) R, v + xi_v, p + xi_p, b_a + xi_ba, b_g + xi_bg)`` (the same left,
NED-frame error as the ESKF, so both filters report the same ``P``) and its inverse
``phi_inv(x, y) = y (-) x``. The process noise ``w = [n_a, n_g, w_a, w_g]`` is propagated through
the INS step as noise sigma points, as the original UKF-M does: sample noises enter the IMU
sample, bias noises the bias, with discrete covariances
``diag(s_a^2/dt, s_g^2/dt, var_GM(s_ba, tau_a, dt), var_GM(s_bg, tau_g, dt))``. With
``mean="ukfm"`` the bias noises, which enter f linearly, are added in closed form
(:func:`propagate_reduced`; equal to the full noise sigma set to rounding, tested to 1e-9).

Preintegrated propagation (``make_core(propagation="preintegrated")``, config
``filter.ukfm_propagation``): the mean is propagated at every IMU step exactly as the centre
point above, while the IMU samples are preintegrated relative to the state ``x0`` at the start
of the interval (:class:`PreintPending`: increments, first-order bias Jacobians, 9x9 noise
covariance, Earth-rate sums); once per ``covariance_interval_s`` and before every update
(``FilterCore.flush``, the driver mechanism of the ESKF's deferred covariance) the ``2 * 15``
state sigma points around ``x0`` are mapped through the increments, the preintegration noise
and the bias noise are added in closed form, and ``P`` is rebuilt about the propagated mean with
the same weights (:func:`flush_points`). With a flush every IMU step it is the per-step filter
(to ~1e-9, tests/test_ukfm_preintegrated.py).

By the epoch engine (``filter.ukfm_engine: epochs``, :func:`make_epoch_stage`), the preintegration
of all flush segments of a GNSS epoch is computed at once (:func:`epoch_segments`), parallel in
time, instead of sample by sample; the result is the same filter.

No Cholesky jitter (ukfm's ``TOL = 1e-9`` is added to ``P`` at every step there): on this state
the bias variances are ~1e-12 (rad/s)^2, so a fixed 1e-9 would dominate the bias random walk and
make the filter grossly conservative; ``safe_cholesky`` still guards semi-definite input.
"""

from __future__ import annotations

import equinox as eqx
import jax
import numpy as np
import jax.numpy as jnp

from jaxslam.filters import ukfm
from jaxslam.filters.eskf import FilterState, UpdateResult
from jaxtyping import Array
from jaxslam.filters.gaussian import safe_cholesky, symmetrize
from jaxslam.kernels._sigma import fused_propagate, sigma_offsets, spread_covariance
from jaxslam.filters.nav import EpochStage, FilterCore
from jaxslam.kernels import _ins as _kins
from jaxslam.lie import _numerics as nm
from jaxslam.lie import so3
from jaxslam.models import ins
from jaxslam.models.discretize import discrete_gauss_markov_var

__all__ = [
    "make_core", "process_noise_cov", "propagate_reduced", "PreintPending", "init_preint", "preint_step",
    "flush_points", "epoch_segments", "make_epoch_stage",
]


def process_noise_cov(noise: ins.ImuNoise, dt) -> jnp.ndarray:
    """(12, 12) covariance of the step noise in f's noise space (see module docstring)."""
    va = discrete_gauss_markov_var(noise.accel_rw, noise.inv_tau_a, dt)
    vg = discrete_gauss_markov_var(noise.gyro_rw, noise.inv_tau_g, dt)
    d = jnp.concatenate(
        [
            jnp.full(3, noise.accel_nd**2 / dt),
            jnp.full(3, noise.gyro_nd**2 / dt),
            jnp.full(3, va),
            jnp.full(3, vg),
        ]
    )
    return jnp.diag(d)


N_SAMPLE_NOISE = 6  # [n_a, n_g]: propagated as sigma points; [w_a, w_g] in closed form


def propagate_reduced(f, x, P, u, Q, dt, w_state, w_noise):
    """UKF-M propagation (``mean="ukfm"``) with the bias random-walk noise in closed form.

    The bias noises ``w_a, w_g`` enter f linearly and only the biases (``b+ = e b + w``), so
    their ``2 * 6`` noise sigma points have the deviations ``+-s_q sqrt(Q_ii)`` on the bias axis
    exactly and pairwise cancel in the noise mean ``ebar``; over the full 24-point set the
    noise covariance ``wcj sum (E_j - ebar)(..)^T + wc0 ebar ebar^T`` therefore equals the same
    sum over the 12 sample-noise points (``n_a, n_g``, same weights of the 12-dim set) plus
    ``Q_bias`` on the bias block (``wcj 2 s_q^2 = 1``) plus ``12 wcj ebar ebar^T``. Only
    ``2 * 15 + 2 * 6`` points are propagated instead of 54 (tests: equal to the full set to
    1e-9). ``Q`` (12, 12) diagonal: its square root is ``sqrt(diag Q)`` (no Cholesky)."""
    d = P.shape[0]
    xis = sigma_offsets(safe_cholesky(P), w_state.scale)
    q_diag = jnp.diagonal(Q)
    sq = jnp.sqrt(q_diag[:N_SAMPLE_NOISE])
    ws6 = sigma_offsets(jnp.diag(sq), w_noise.scale)  # (12, 6)
    ws = jnp.concatenate([ws6, jnp.zeros((ws6.shape[0], ins.NOISE_DIM - N_SAMPLE_NOISE), P.dtype)], 1)
    wz = jnp.zeros(ins.NOISE_DIM, P.dtype)
    x_c, E_state, E_noise = fused_propagate(f, _phi, _phi_inv, x, u, dt, xis, ws, wz)
    e0 = jnp.zeros(d, P.dtype)
    ws_, wq = w_state, w_noise
    P_new = spread_covariance(e0, E_state, ws_.wm0, ws_.wmj, ws_.wc0, ws_.wcj)
    P_noise = spread_covariance(e0, E_noise, wq.wm0, wq.wmj, wq.wc0, wq.wcj)
    ebar = wq.wmj * jnp.sum(E_noise, axis=0)
    n_bias_pts = 2 * (ins.NOISE_DIM - N_SAMPLE_NOISE)
    q_bias = jnp.concatenate([jnp.zeros(9, P.dtype), q_diag[N_SAMPLE_NOISE:]])
    P_noise = P_noise + jnp.diag(q_bias) + n_bias_pts * wq.wcj * jnp.outer(ebar, ebar)
    return x_c, symmetrize(P_new + P_noise)


def _phi(x: ins.NavState, xi):
    return ins.retract(x, xi)


def _phi_inv(x: ins.NavState, y: ins.NavState):
    return ins.local(x, y)


def make_core(
    alpha: tuple[float, float, float] = (1e-3, 1e-3, 1e-3),
    weights: str = "unscented",
    mean: str = "ukfm",
    propagation: str = "steps",
    interval_s: float = 0.05,
) -> FilterCore:
    """UKF-M filter core for :func:`jaxslam.filters.nav.run`.

    alpha: sigma spreads (state, noise, update) of Brossard et al.'s weights; weights:
    "unscented" or "symmetric" (thesis 5.6.7); mean: "ukfm" (propagated centre) or "iterative"
    (manifold mean of the sigma points, 5.6.6).

    propagation: "steps" (sigma points through every IMU step) or "preintegrated": the mean is
    propagated at every IMU step and the IMU preintegrated (:class:`PreintPending`); the sigma
    points are propagated once per ``interval_s`` and before every update (``FilterCore.flush``,
    :func:`flush_points`), as the ESKF's deferred covariance. Needs ``mean="ukfm"``; the state
    must carry a :class:`PreintPending` (``FilterCore.init``, applied by ``nav.run``)."""
    if weights == "unscented":
        w_state = ukfm.SigmaWeights.from_alpha(ins.ERROR_DIM, alpha[0])
        w_noise = ukfm.SigmaWeights.from_alpha(ins.NOISE_DIM, alpha[1])
        w_update = ukfm.SigmaWeights.from_alpha(ins.ERROR_DIM, alpha[2])
    elif weights == "symmetric":
        w_state = ukfm.SigmaWeights.symmetric(ins.ERROR_DIM)
        w_noise = ukfm.SigmaWeights.symmetric(ins.NOISE_DIM)
        w_update = ukfm.SigmaWeights.symmetric(ins.ERROR_DIM)
    else:
        raise ValueError(f"unknown weights {weights!r}")
    # weights are constants of the core (static): convert to Python floats
    to_static = lambda w: jax.tree_util.tree_map(float, w)  # noqa: E731
    w_state, w_noise, w_update = map(to_static, (w_state, w_noise, w_update))

    def predict(fs: FilterState, gyro, accel, dt, params: ins.InsParams) -> FilterState:
        def do(fs):
            dts = jnp.where(dt > 0.0, dt, 1.0)

            def f(x, u, w, dt_):
                return ins.propagate(x, u[0], u[1], dt_, params, noise=w)

            Q = process_noise_cov(params.noise, dts)
            if mean != "ukfm":  # iterative manifold mean: the full sigma set (ukfm_propagate)
                x, P = ukfm.ukfm_propagate(
                    f, _phi, _phi_inv, fs.x, fs.P, (gyro, accel), Q, dts, w_state=w_state,
                    w_noise=w_noise, noise="sigma", mean=mean, tol=0.0,
                )
                return FilterState(x=x, P=P)
            x, P = propagate_reduced(f, fs.x, fs.P, (gyro, accel), Q, dts, w_state, w_noise)
            return FilterState(x=x, P=P)

        return jax.lax.cond(dt > 0.0, do, lambda fs: fs, fs)

    if propagation not in ("steps", "preintegrated"):
        raise ValueError(f"unknown propagation {propagation!r}: 'steps' or 'preintegrated'")
    if propagation == "preintegrated" and mean != "ukfm":
        raise ValueError("propagation 'preintegrated' needs mean 'ukfm'")

    def update(fs: FilterState, h, y, R, *, available=True, gate=jnp.inf, residual=None):
        x, P, d = ukfm.ukfm_update(
            h, _phi, _phi_inv, fs.x, fs.P, y, R, w_update=w_update, gate_chi2=gate, y_minus=residual,
            tol=0.0,
        )
        acc = jnp.logical_and(available, d.accepted)
        new = FilterState(x=x, P=P, pending=fs.pending)
        out = jax.tree_util.tree_map(lambda a, b: jnp.where(acc, a, b), new, fs)
        return out, UpdateResult(
            innovation=d.nu,
            S=d.S,
            nis=d.nis,
            loglik=d.loglik,
            accepted=acc,
            attempted=jnp.asarray(available),
        )

    if propagation == "preintegrated":
        p_predict, p_flush = make_preint_functions(w_state, float(interval_s))

        def p_update(fs, h, y, R, **kw):
            # on a flushed state (nav.run flushes before every update: ``pending.T = 0``); the
            # next interval starts at the updated state
            fs, d = update(fs, h, y, R, **kw)
            return FilterState(x=fs.x, P=fs.P, pending=PreintPending.start(fs.x)), d

        return FilterCore(predict=p_predict, update=p_update, name="ukfm", flush=p_flush, init=init_preint,
                          epochs=make_epoch_stage(w_state))
    return FilterCore(predict=predict, update=update, name="ukfm")


# ================================================================================================
# Preintegrated propagation (``filter.ukfm_propagation = "preintegrated"``)
# ================================================================================================
class PreintPending(eqx.Module):
    """IMU preintegration since the last covariance flush (``FilterState.pending`` of the
    preintegrated UKF-M; the ESKF's :class:`~jaxslam.filters.eskf.PendingCov` plays that role
    there).

    All relative to the state ``x0`` at the start of the interval (``T`` seconds ago), with the
    IMU samples corrected by the *mean* biases of each step (which decay by ``exp(-dt / tau)``
    as in :func:`jaxslam.models.ins.propagate`):

    * ``dR, dV, dP``: the increments in the body frame of ``x0``, integrated with the INS step's
      own closed forms (``dR+ = dR Exp(phi)``, ``dV+ = dV + dR J_l(phi) f dt``,
      ``dP+ = dP + dV dt + dR Gamma_2(phi) f dt^2``), so that without Earth rotation
      ``R = R0 dR``, ``v = v0 + g T + R0 dV``, ``p = p0 + v0 T + g T^2/2 + R0 dP`` reproduce the
      step-by-step mean exactly (to rounding);
    * the increment error ``e = [e_P, e_V, e_theta]``: ``dP + e_P``, ``dV + e_V`` (additive) and
      ``Exp(e_theta) dR`` (left, in the body frame of ``x0``; then the NED attitude error of the
      propagated state is ``R0 e_theta``);
    * ``Jb`` (9, 6): ``d e / d [d_ba, d_bg]`` for a bias error at ``x0`` (Forster et al. 2017
      first-order bias correction, in this chart; the decay of the bias error over the
      interval included);
    * ``Sig`` (9, 9): covariance of ``e`` from the sample white noise (``s^2 / dt`` per step, as
      :func:`process_noise_cov`), propagated with the same per-step linearisation (the 9x9
      preintegrated-measurement covariance). The bias Gauss-Markov noise is added in closed form
      at the flush (``var_GM(T)`` on the bias block); its effect on ``e`` inside the interval
      (relative order ``(s_rw / s_a)^2 T^2 / 3``, ~1e-7 at 50 ms) is left out;
    * ``Vw, Pw, a2``: sums for the first-order Earth-rate (Coriolis and frame-rotation) terms
      (see :func:`flush_points`).

    Stored as one flat vector ``data`` (fields by the properties below): ``nav.run`` flattens the
    filter state at every slot, and one leaf instead of fourteen saves that many copies.
    """

    data: jnp.ndarray

    _LAYOUT = (("R0", (3, 3)), ("v0", (3,)), ("p0", (3,)), ("ba0", (3,)), ("bg0", (3,)),
               ("dR", (3, 3)), ("dV", (3,)), ("dP", (3,)), ("T", ()), ("Jb", (9, 6)),
               ("Sig", (9, 9)), ("Vw", (3,)), ("Pw", (3,)), ("a2", ()))

    @classmethod
    def pack(cls, **fields) -> "PreintPending":
        return cls(jnp.concatenate([jnp.reshape(fields[k], (-1,)) for k, _ in cls._LAYOUT]))

    def _get(self, name):
        i = 0
        for k, shape in self._LAYOUT:
            n = int(np.prod(shape, dtype=int))
            if k == name:
                return self.data[..., i : i + n].reshape(self.data.shape[:-1] + shape)
            i += n
        raise KeyError(name)

    x0 = property(lambda self: ins.NavState(
        R=self._get("R0"), v=self._get("v0"), p=self._get("p0"), ba=self._get("ba0"), bg=self._get("bg0")))
    dR = property(lambda self: self._get("dR"))
    dV = property(lambda self: self._get("dV"))
    dP = property(lambda self: self._get("dP"))
    T = property(lambda self: self._get("T"))
    Jb = property(lambda self: self._get("Jb"))
    Sig = property(lambda self: self._get("Sig"))
    Vw = property(lambda self: self._get("Vw"))
    Pw = property(lambda self: self._get("Pw"))
    a2 = property(lambda self: self._get("a2"))

    @classmethod
    def make(cls, x0: ins.NavState, dR, dV, dP, T, Jb, Sig, Vw, Pw, a2) -> "PreintPending":
        return cls.pack(R0=x0.R, v0=x0.v, p0=x0.p, ba0=x0.ba, bg0=x0.bg, dR=dR, dV=dV, dP=dP, T=T,
                        Jb=Jb, Sig=Sig, Vw=Vw, Pw=Pw, a2=a2)

    @staticmethod
    def start(x: ins.NavState) -> "PreintPending":
        dtype = x.v.dtype
        z3 = jnp.zeros(3, dtype)
        return PreintPending.make(
            x0=x, dR=jnp.eye(3, dtype=dtype), dV=z3, dP=z3, T=jnp.zeros((), dtype),
            Jb=jnp.zeros((9, 6), dtype), Sig=jnp.zeros((9, 9), dtype), Vw=z3, Pw=z3,
            a2=jnp.zeros((), dtype),
        )


def init_preint(fs: FilterState, params=None) -> FilterState:
    """Give ``fs`` an (empty) :class:`PreintPending` (idempotent; any other ``pending``, e.g. the
    ESKF's ``PendingCov`` that ``pipeline.initial_filter_state(deferred=True)`` builds, or None,
    is replaced)."""
    if isinstance(fs.pending, PreintPending):
        return fs
    return FilterState(x=fs.x, P=fs.P, pending=PreintPending.start(fs.x))


def _dcoef(s, c):
    """``d k(t^2) / d phi = 2 phi k'(s)`` factor ``2 k'(s)`` of the series ``k = sum c_n s^n``."""
    return 2.0 * (c[1] + 2.0 * c[2] * s + 3.0 * c[3] * s * s)


def step_jacobians(f, om, dt):
    """One INS step's increments and their derivatives (body frame, identity start, no gravity)::

        u = J_l(phi) f dt,  q = Gamma_2(phi) f dt^2,  E = Exp(phi),  phi = om dt

    returns ``(u, q, E, U_f, U_w, Q_f, Q_w)`` with ``U_f = du/df`` etc. (exact in
    ``f``; in ``om`` the derivatives of the rotation coefficients use their series, exact to
    ~1e-8 relative for ``|phi| < 0.1`` rad, i.e. any IMU rate above ~20 Hz at 2 rad/s)."""
    phi = om * dt
    th2, a, b, c, d = _kins.rot_coeffs(phi)
    W = so3.hat(phi)
    W2 = W @ W
    I3 = jnp.eye(3, dtype=f.dtype)
    G1 = I3 + b * W + c * W2  # J_l(phi)
    G2 = 0.5 * I3 + c * W + d * W2  # Gamma_2(phi)
    pf = jnp.cross(phi, f)
    ppf = jnp.cross(phi, pf)
    Fx = so3.hat(f)
    PFx = so3.hat(pf)
    dpp = -PFx - W @ Fx  # d (phi x (phi x f)) / d phi
    db = _dcoef(th2, nm.COSC)
    dc = _dcoef(th2, nm.SINC3)
    dd = _dcoef(th2, nm.Q2)
    D1 = -b * Fx + db * jnp.outer(pf, phi) + c * dpp + dc * jnp.outer(ppf, phi)  # d(G1 f)/d phi
    D2 = -c * Fx + dc * jnp.outer(pf, phi) + d * dpp + dd * jnp.outer(ppf, phi)  # d(G2 f)/d phi
    u = (f + b * pf + c * ppf) * dt
    q = (0.5 * f + c * pf + d * ppf) * (dt * dt)
    E = I3 + a * W + b * W2
    return u, q, E, G1 * dt, D1 * (dt * dt), G2 * (dt * dt), D2 * (dt * dt * dt)


def _error_transition(T, dp, dv) -> Array:
    """(9, 9) transition of the increment error ``[e_P, e_V, e_theta]`` over an interval of
    ``T`` seconds whose position / velocity increments, in the chart of the error, are ``dp``,
    ``dv``: ``[[I, T I, -[dp]x], [0, I, -[dv]x], [0, 0, I]]`` (one step in :func:`preint_step`,
    a whole preintegration in :func:`_compose_pending`)."""
    I3 = jnp.eye(3, dtype=dp.dtype)
    Z = jnp.zeros((3, 3), dp.dtype)
    return jnp.concatenate(
        [jnp.concatenate([I3, T * I3, -so3.hat(dp)], 1), jnp.concatenate([Z, I3, -so3.hat(dv)], 1),
         jnp.concatenate([Z, Z, I3], 1)], 0,
    )


def preint_step(pend: PreintPending, x: ins.NavState, gyro, accel, dt, params: ins.InsParams) -> PreintPending:
    """One IMU sample into the preintegration (``x``: the mean at the start of the step, whose
    biases correct the sample). Pure; ``dt = 0`` is an exact no-op.

    Error recursion (chart of :class:`PreintPending`, sample error ``-(n + d_b)``)::

        e_P+ = e_P + dt e_V - [dR q]x e_theta - dR (Q_f d_f + Q_w d_w)
        e_V+ = e_V - [dR u]x e_theta - dR (U_f d_f + U_w d_w)
        e_theta+ = e_theta - dR J_l(phi) dt d_w      (Exp(phi + d_w dt) = Exp(J_l(phi) d_w dt) Exp(phi))

    (``U_f = J_l(phi) dt``, so the gyro column of ``e_theta`` is ``dR U_f``.)
    """
    n = params.noise
    f = accel - x.ba
    om = gyro - x.bg
    u, q, E, Uf, Uw, Qf, Qw = step_jacobians(f, om, dt)
    dR, dV, dP, tp = pend.dR, pend.dV, pend.dP, pend.T
    # every product with dR in one dot: [Q_f, Q_w, U_f, U_w, E, q, u]
    RX = dR @ jnp.concatenate([Qf, Qw, Uf, Uw, E, q[:, None], u[:, None]], axis=1)  # (3, 17)
    RG, dR_new, Rq, Ru = RX[:, :12], RX[:, 12:15], RX[:, 15], RX[:, 16]
    Z = jnp.zeros((3, 3), f.dtype)
    # input of the sample error [d_f, d_w] = -[n_a + d_ba, n_g + d_bg] (theta row: dR U_f)
    G = -jnp.concatenate([RG[:, 0:6], RG[:, 6:12], jnp.concatenate([Z, RG[:, 6:9]], 1)], 0)  # (9, 6)
    A = _error_transition(dt, Rq, Ru)  # (9, 9)
    # dt = 0 (padding slot): G = 0 and the step is an exact no-op
    qs = jnp.repeat(jnp.stack([n.accel_nd**2, n.gyro_nd**2]) / jnp.where(dt > 0.0, dt, 1.0), 3)
    # bias error of the step: the one at x0 decayed over the time since the interval start
    cb = jnp.repeat(jnp.exp(-jnp.stack([n.inv_tau_a, n.inv_tau_g]) * tp), 3)
    AS = A @ jnp.concatenate([pend.Sig, pend.Jb], 1)
    Sig = symmetrize(AS[:, :9] @ A.T + (G * qs) @ G.T)
    Jb = AS[:, 9:] + G * cb
    tm = tp + 0.5 * dt
    vmid = dV + 0.5 * Ru
    return PreintPending.make(
        x0=pend.x0,
        dR=dR_new,
        dV=dV + Ru,
        dP=dP + dV * dt + Rq,
        T=tp + dt,
        Jb=Jb,
        Sig=Sig,
        Vw=pend.Vw + tm * Ru + 2.0 * vmid * dt,
        Pw=pend.Pw + pend.Vw * dt + tm * Rq + vmid * dt * dt,
        a2=pend.a2 + tp * tp * dt + tm * dt * dt,
    )


def flush_points(pend: PreintPending, P, params: ins.InsParams, w_state):
    """``(x_c, P+)``: the UKF-M propagation of ``(x0, P)`` over the preintegrated interval.

    State sigma points ``x_j = x0 (+) xi_j`` (``2 * 15``, same offsets and weights as the
    per-step propagation) are each mapped through the increments with their own ``R, v, p`` and
    their bias error ``d_b`` by first-order correction
    (``dP + Jb_P d_b``, ``dV + Jb_V d_b``, ``Exp(Jb_theta d_b) dR``)::

        R+ = Exp(-w T) R dR
        v+ = v + g T + R dV - [w]x (R Vw + 2 v T + g T^2)
        p+ = p + v T + g T^2 / 2 + R dP - [w]x (R Pw + v T^2 + g a2)
        b+ = exp(-T / tau) b

    (``w`` the Earth rate in NED: the frame rotation and the Coriolis term of the INS step to
    first order in ``w``, exact in ``w = 0``; the neglected terms are of order ``(|w| T)^2``,
    ~1e-11 relative at 50 ms. The bias correction and the noise ignore the Earth rate's coupling
    to the bias and noise errors, relative order ``|w| T``, ~4e-6 at 50 ms.)
    The preintegration noise enters in closed form: at the centre the map from the increment
    error to the left NED error is linear, ``blockdiag(R0, R0, R0)``, so noise sigma points on
    the increments would give exactly ``M Sig M^T``; the bias Gauss-Markov noise is
    ``var_GM(T)`` on the bias block (exact for the bias marginal)."""
    x0, T = pend.x0, pend.T
    n = params.noise
    g, w = params.gravity_ned, params.earth_rate_ned
    xis = sigma_offsets(safe_cholesky(P), w_state.scale)
    xi_all = jnp.concatenate([jnp.zeros((1, P.shape[0]), P.dtype), xis], axis=0)
    Om = _kins._small_exp(-w * T)
    ca, cg = jnp.exp(-n.inv_tau_a * T), jnp.exp(-n.inv_tau_g * T)

    def point(xi):
        xr = ins.retract(x0, xi)
        c = pend.Jb @ xi[9:15]
        dP = pend.dP + c[0:3]
        dV = pend.dV + c[3:6]
        dR = _kins.so3_exp(c[6:9]) @ pend.dR
        R, v, p = xr.R, xr.v, xr.p
        R_new = Om @ R @ dR
        v_new = v + g * T + R @ dV - jnp.cross(w, R @ pend.Vw + 2.0 * T * v + (T * T) * g)
        p_new = p + v * T + 0.5 * T * T * g + R @ dP - jnp.cross(w, R @ pend.Pw + (T * T) * v + pend.a2 * g)
        return ins.NavState(R=R_new, v=v_new, p=p_new, ba=ca * xr.ba, bg=cg * xr.bg)

    pts = jax.vmap(point)(xi_all)
    x_c = jax.tree_util.tree_map(lambda a: a[0], pts)
    rest = jax.tree_util.tree_map(lambda a: a[1:], pts)
    E = jax.vmap(lambda y: ins.local(x_c, y))(rest)
    e0 = jnp.zeros(P.shape[0], P.dtype)
    P_state = spread_covariance(e0, E, w_state.wm0, w_state.wmj, w_state.wc0, w_state.wcj)
    M = jax.scipy.linalg.block_diag(x0.R, x0.R, x0.R)
    qb = jnp.repeat(
        jnp.stack([
            discrete_gauss_markov_var(n.accel_rw, n.inv_tau_a, T),
            discrete_gauss_markov_var(n.gyro_rw, n.inv_tau_g, T),
        ]),
        3,
    )
    P_noise = jax.scipy.linalg.block_diag(M @ pend.Sig @ M.T, jnp.diag(qb))
    return x_c, symmetrize(P_state + P_noise)


def make_preint_functions(w_state, interval_s: float):
    """``(predict, flush)`` of the preintegrated UKF-M core (see :func:`make_core`); the
    core's ``update`` must be applied to a flushed state and start a new interval at the
    updated state (:func:`make_core` wraps it so)."""

    def flush(fs: FilterState, params: ins.InsParams) -> FilterState:
        pend = fs.pending

        def do(fs):
            _, P = flush_points(pend, fs.P, params, w_state)
            return FilterState(x=fs.x, P=P, pending=PreintPending.start(fs.x))

        return jax.lax.cond(pend.T > 0.0, do, lambda f: f, fs)

    def predict(fs: FilterState, gyro, accel, dt, params: ins.InsParams) -> FilterState:
        # the interval starts at pending.x0 (set by init, flush and update); dt = 0 (padding
        # slots) is an exact no-op of both steps, as in the ESKF's predict_deferred
        pend = preint_step(fs.pending, fs.x, gyro, accel, dt, params)
        x = ins.propagate(fs.x, gyro, accel, dt, params)
        fs = FilterState(x=x, P=fs.P, pending=pend)
        return jax.lax.cond(pend.T >= interval_s, lambda f: flush(f, params), lambda f: f, fs)

    return predict, flush


# ================================================================================================
# Epoch engine (``jaxslam.filters.nav_epochs.run_epochs``): every flush segment of an epoch at once
# ================================================================================================
def _compose_pending(a: PreintPending, b: dict, p_ins: ins.InsParams) -> PreintPending:
    """``a`` followed by the preintegration ``b`` (fields of :class:`PreintPending` without
    ``x0``, integrated from the identity over the samples after ``a``'s, with the same mean
    biases): the same record as continuing ``a`` with :func:`preint_step` over those samples,
    up to rounding. With ``D = blockdiag(dR_a, dR_a, dR_a)`` and the transition of ``a``'s
    error over ``b`` ``Phi = [[I, T_b I, -[dR_a dP_b]x], [0, I, -[dR_a dV_b]x], [0, 0, I]]``::

        dR = dR_a dR_b, dV = dV_a + dR_a dV_b, dP = dP_a + dV_a T_b + dR_a dP_b, T = T_a + T_b
        Sig = Phi Sig_a Phi^T + D Sig_b D^T,  Jb = Phi Jb_a + D Jb_b diag(exp(-T_a / tau))
        Vw = Vw_a + dR_a Vw_b + T_a dR_a dV_b + 2 T_b dV_a
        Pw = Pw_a + T_b Vw_a + dR_a Pw_b + T_a dR_a dP_b + T_b^2 dV_a
        a2 = a2_a + a2_b + T_a^2 T_b + T_a T_b^2

    (``b``'s bias Jacobian is for the bias error at its start, which is ``a``'s decayed over
    ``T_a``.) An empty ``a`` (the identity, ``T_a = 0``) leaves ``b`` exact."""
    n = p_ins.noise
    Ra, Ta = a.dR, a.T
    Tb = b["T"]
    RdV, RdP = Ra @ b["dV"], Ra @ b["dP"]
    Phi = _error_transition(Tb, RdP, RdV)
    D = jax.scipy.linalg.block_diag(Ra, Ra, Ra)
    cb = jnp.repeat(jnp.exp(-jnp.stack([n.inv_tau_a, n.inv_tau_g]) * Ta), 3)
    return PreintPending.make(
        x0=a.x0,
        dR=Ra @ b["dR"],
        dV=a.dV + RdV,
        dP=a.dP + a.dV * Tb + RdP,
        T=Ta + Tb,
        Jb=Phi @ a.Jb + (D @ b["Jb"]) * cb,
        Sig=symmetrize(Phi @ a.Sig @ Phi.T + D @ b["Sig"] @ D.T),
        Vw=a.Vw + Ra @ b["Vw"] + Ta * RdV + 2.0 * Tb * a.dV,
        Pw=a.Pw + Tb * a.Vw + Ra @ b["Pw"] + Ta * RdP + (Tb * Tb) * a.dV,
        a2=a.a2 + b["a2"] + Ta * Ta * Tb + Ta * Tb * Tb,
    )


def epoch_segments(fs: FilterState, ep: dict, xs: ins.NavState, p_ins: ins.InsParams, S: int) -> Array:
    """The :class:`PreintPending` of every flush segment of an epoch at once, packed (S + 1, n)
    (row r the segment ending at flush r; row 0 continues ``fs.pending``; row ``n_flush`` is the
    one carried out), equal to :func:`preint_step` slot by slot with a restart at every flush.

    Parallel in time: the per-slot step quantities (:func:`step_jacobians`, with the mean biases
    of the nominal states ``xs``) are chained in the body frame of the epoch start (``Q_k =
    Exp(phi_0) .. Exp(phi_{k-1})`` by a prefix product, ``V_k = sum_{i<k} Q_i u_i``, ``P_k =
    sum_{i<k} (V_i dt_i + Q_i q_i)`` by triangular sums); in that chart the error transition
    from slot ``k + 1`` to the segment end ``j`` is known in closed form,
    ``Phi(j, k+1) = [[I, tau I, -[P_j - P_{k+1} - tau V_{k+1}]x], [0, I, -[V_j - V_{k+1}]x],
    [0, 0, I]]`` (``tau = t_j - t_{k+1}``; the per-step recursion's ``A`` matrices multiply to
    it), so the segment's noise covariance is the sum ``sum_k H_k diag(q_k) H_k^T`` of
    ``H_k = Phi(j, k+1) G_k`` and its bias Jacobian ``sum_k H_k diag(c_k)``: one one-hot
    product over the slots for all segments, rotated into the segment's chart
    (``blockdiag(Q_s)^T . blockdiag(Q_s)``) at the end. The Earth-rate sums ``Vw, Pw, a2`` are
    sums over the slots too (``Pw``'s inner sum of ``Vw`` by the time left to the segment end)."""
    from jaxslam.filters import nav_epochs as ne

    n = p_ins.noise
    dt = ep["dt"]
    M = dt.shape[0]
    dtype = dt.dtype
    eye = jnp.eye(3, dtype=dtype)
    f = ep["accel"] - xs.ba[:-1]
    om = ep["gyro"] - xs.bg[:-1]
    u, q, E, Uf, Uw, Qf, Qw = jax.vmap(step_jacobians)(f, om, dt)
    Qin = ne._prefix(ne._bmm, E, eye)  # (M,) Q_{k+1} = E_0 .. E_k
    Qall = jnp.concatenate([eye[None], Qin])  # (M + 1,) Q_k
    Qk = Qall[:-1]
    Qu = _kins.mv(Qk, u)
    Qq = _kins.mv(Qk, q)
    tri = jnp.tril(jnp.ones((M + 1, M), dtype), -1)
    t = tri @ dt  # (M + 1,)
    V = tri @ Qu
    Pp = tri @ (V[:-1] * dt[:, None] + Qq)
    seg = ep["seg"]
    rows = jnp.arange(S + 1)
    onehot = (seg[None, :] == rows[:, None]).astype(dtype)  # (S + 1, M)
    start = jnp.sum(seg[None, :] < rows[:, None], axis=1)  # (S + 1,) state index at the segment start
    end = jnp.sum(seg[None, :] <= rows[:, None], axis=1)  # state index at its end
    st, en = start[seg], end[seg]  # (M,) of each slot's segment
    # noise input G_k (9, 6) in the epoch chart and its transition to the segment end
    QQf, QQw, QUf, QUw = (ne._bmm(Qk, X) for X in (Qf, Qw, Uf, Uw))
    Gp = -jnp.concatenate([QQf, QQw], -1)
    Gv = -jnp.concatenate([QUf, QUw], -1)
    Gt = -jnp.concatenate([jnp.zeros_like(QUf), QUf], -1)
    tau = t[en] - t[1:]
    X = Pp[en] - Pp[1:] - tau[:, None] * V[1:]
    Y = V[en] - V[1:]
    Hp = Gp + tau[:, None, None] * Gv - ne._bmm(ne._hat(X), Gt)
    Hv = Gv - ne._bmm(ne._hat(Y), Gt)
    H = jnp.concatenate([Hp, Hv, Gt], axis=1)  # (M, 9, 6)
    qs = jnp.repeat(jnp.stack([jnp.full_like(dt, n.accel_nd**2), jnp.full_like(dt, n.gyro_nd**2)], -1)
                    / jnp.where(dt > 0.0, dt, 1.0)[:, None], 3, axis=-1)  # (M, 6)
    tseg = t[:-1] - t[st]  # time since the segment start, before the slot
    cb = jnp.repeat(jnp.exp(-jnp.stack([n.inv_tau_a * tseg, n.inv_tau_g * tseg], -1)), 3, axis=-1)
    Hq = H * qs[:, None, :]
    outer = jnp.sum(Hq[:, :, None, :] * H[:, None, :, :], axis=-1)  # (M, 9, 9)
    # Earth-rate sums (epoch chart; the segment's velocity increment a_k = V_k - V_s)
    ak = V[:-1] - V[st]
    tm = tseg + 0.5 * dt
    vmid = ak + 0.5 * Qu
    w = tm[:, None] * Qu + 2.0 * vmid * dt[:, None]
    pw = w * (t[en] - t[1:])[:, None] + tm[:, None] * Qq + vmid * (dt * dt)[:, None]
    a2 = tseg * tseg * dt + tm * dt * dt
    per_slot = jnp.concatenate([outer.reshape(M, 81), (H * cb[:, None, :]).reshape(M, 54), w, pw, a2[:, None]], 1)
    sums = onehot @ per_slot  # (S + 1, 142)
    Qs, Qe = Qall[start], Qall[end]
    QsT = jnp.swapaxes(Qs, -1, -2)
    SigE = sums[:, :81].reshape(S + 1, 3, 3, 3, 3)
    Sig = jnp.einsum("sia,sAiBj,sjb->sAaBb", Qs, SigE, Qs).reshape(S + 1, 9, 9)
    Jb = jnp.einsum("sia,sAic->sAac", Qs, sums[:, 81:135].reshape(S + 1, 3, 3, 6)).reshape(S + 1, 9, 6)
    T = t[end] - t[start]
    dR = jnp.where((T > 0.0)[:, None, None], ne._bmm(QsT, Qe), eye)
    dV = _kins.mv(QsT, V[end] - V[start])
    dP = _kins.mv(QsT, Pp[end] - Pp[start] - T[:, None] * V[start])
    segs = dict(dR=dR, dV=dV, dP=dP, T=T, Jb=Jb, Sig=0.5 * (Sig + jnp.swapaxes(Sig, -1, -2)),
                Vw=_kins.mv(QsT, sums[:, 135:138]), Pw=_kins.mv(QsT, sums[:, 138:141]), a2=sums[:, 141])
    x0s = jax.tree_util.tree_map(lambda a: a[start], xs)
    packed = jax.vmap(lambda x0, s: PreintPending.make(x0=x0, **s).data)(x0s, segs)
    first = _compose_pending(fs.pending, jax.tree_util.tree_map(lambda a: a[0], segs), p_ins)
    return packed.at[0].set(first.data)


def make_epoch_stage(w_state) -> EpochStage:
    """The preintegrated UKF-M's :class:`jaxslam.filters.nav.EpochStage`: the epoch's segments
    (:func:`epoch_segments`), then :func:`flush_points` for the flush rows in order."""
    def covariance(fs, ep, xs, p_ins, S):
        packed = epoch_segments(fs, ep, xs, p_ins, S)

        def row(P, rd):  # a scan over the rows, not S unrolled copies (S is ~40 at a 5 ms interval)
            r, data = rd
            _, Pn = flush_points(PreintPending(data), P, p_ins, w_state)
            P = jnp.where(r < ep["n_flush"], Pn, P)
            return P, P

        P, rows = jax.lax.scan(row, fs.P, (jnp.arange(S), packed[:S]))
        return jnp.concatenate([fs.P[None], rows]), P, PreintPending(packed[ep["n_flush"]])

    return EpochStage(covariance=covariance, empty_pending=jax.vmap(PreintPending.start))
