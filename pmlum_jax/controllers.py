"""The two control stages and the switching logic (paper eqs. 14-45; docs/method.md §3-4).

Every function is pure and works on one trajectory; batch with ``jax.vmap``. Joint indices
are 0-based: links ``0..m-1`` are active, link ``m = n-1`` is passive, link ``m-1`` is the
actuated link of the planar virtual Pendubot (PVP).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import identify
from .model import Arm, mass_bias_terms, pvp_params
from .params import ControlParams
from .trig import from_parts, sincos, sincos_parts

STAGE1, STEER, DONE, APPROACH, TOOTH = 0, 1, 2, 3, 4
APPROACH_SIN_MIN = 0.25  # floor on |sin 2q| in the approach amplitude (docs/method.md §7.2)
APPROACH_FAST = 2.0  # a PL faster than this many approach_v is braked before a switch (§7.2)
SAW_SLOW = 10.0  # a sawtooth's slow phase lasts at least this many creep times of the PL (§7.11)


class SteerState(NamedTuple):
    """Discrete controller state held in the scan carry between steps."""

    mode: jnp.ndarray  # STAGE1, STEER, DONE, APPROACH or TOOTH (a sawtooth move, §7.11)
    t_c: jnp.ndarray  # start time of the current cycle (steering, approach or sawtooth move)
    T: jnp.ndarray  # its period (eq. 41, approach_T, or the move's T_s + T_f of §7.11)
    A: jnp.ndarray  # its amplitude (eq. 43, the approach amplitude of §7.2, or the move's offset)
    n_cycles: jnp.ndarray  # steering cycles started so far
    n_approach: jnp.ndarray  # approach cycles started so far
    v_c: jnp.ndarray  # PL velocity at the start of the current cycle
    dv_pred: jnp.ndarray  # its velocity change predicted by eq. 36 (with ``gain``)
    gain: jnp.ndarray  # measured / predicted velocity change, learned over cycles (§7.5)
    coef: jnp.ndarray  # the inertia coefficients c_ij (i <= j) identified online (§7.10, :mod:`~pmlum_jax.identify`)


def cycling(mode):
    """Whether ``mode`` runs a cycle of link m (a steering or approach cycle, or a sawtooth move)."""
    return (mode == STEER) | (mode == APPROACH) | (mode == TOOTH)


def when(flag, compute, skipped):
    """``compute()``, or ``skipped`` (what it would give) where the batch-level ``flag`` is
    False: a ``lax.cond``, so the work is skipped for the whole batch; ``flag`` True or False
    (Python): just ``compute()`` or ``skipped``."""
    if flag is True or flag is False:
        return compute() if flag else skipped
    return jax.lax.cond(flag, compute, lambda: skipped)


def every(x):
    """``jnp.all(x)`` over the (short, static) first axis, unrolled into ``&``: XLA on CPU
    runs a small reduction as a scalar loop per row (in a profile of the step, one such
    reduction over 3 joints was its dearest kernel, 17 us for 2048 rows)."""
    out = x[0]
    for i in range(1, x.shape[0]):
        out = out & x[i]
    return out


def wrap(a):
    """Angle wrapped to (-pi, pi]."""
    return jnp.pi - jnp.mod(jnp.pi - a, 2 * jnp.pi)


def pfl(M, H, v):
    """Collocated partial feedback linearisation on the terms of :func:`mass_bias_terms`.

    Given active accelerations ``v`` (m entries), the passive row
    ``M_pa v + M_pp qdd_p + H_p = 0`` gives ``qdd_p`` and the active rows give
    ``tau_a = M_aa v + M_ap qdd_p + H_a``. Returns ``(tau_a, qdd_p)`` (a list, a scalar).
    """
    m = len(H) - 1
    qdd_p = -(sum(M[m][j] * v[j] for j in range(m)) + H[m]) / M[m][m]
    tau_a = [sum(M[i][j] * v[j] for j in range(m)) + M[i][m] * qdd_p + H[i] for i in range(m)]
    return tau_a, qdd_p


def impose_active_accel(arm: Arm, q, qd, v):
    """Torques that give the active joints the accelerations ``v`` (shape (m,)), tau_passive = 0.

    This is eq. 16 (``f_a + G_aa tau_a = v``, the m x m system) and eq. 22 for the PVP,
    solved by :func:`pfl` without inverting M. Returns shape (n,).
    """
    tau_a, qdd_p = pfl(*mass_bias_terms(arm, q, qd), v)
    return jnp.stack(tau_a + [jnp.zeros_like(qdd_p)])


def stage1_accel(cp: ControlParams, q, qd, q_d):
    """Closed-loop active accelerations of eq. 16: ``-P (q_a - q_ad) - D qd_a``, shape (m,)."""
    return -cp.P * (q[:-1] - q_d[:-1]) - cp.D * qd[:-1]


def s_a(cp: ControlParams, q, qd, q_d):
    """Switching condition S_a (eq. 21): every active ``|q_i - q_id| <= e1`` and ``|qd_i| <= e2``."""
    return every(jnp.abs(q[:-1] - q_d[:-1]) <= cp.e1) & every(jnp.abs(qd[:-1]) <= cp.e2)


def closed_form_t1(e0, ed0, P, D, e1, e2, dt, t_max):
    """First time on the grid ``k dt`` at which S_a holds for the linear stage-1 loop.

    Every active joint obeys ``e'' + D e' + P e = 0`` under eq. 16, whatever the arm, so
    ``t1`` follows from the gains and initial errors alone (NumPy, complex roots; NaN if
    S_a is not reached by ``t_max``).
    """
    t = np.arange(0, int(round(t_max / dt)) + 1) * dt
    ok = np.ones_like(t, bool)
    for a0, b0, p, d in zip(*np.broadcast_arrays(*map(np.atleast_1d, (e0, ed0, P, D)))):
        r1, r2 = np.roots([1, d, p]).astype(complex)
        if np.isclose(r1, r2):  # critically damped: (a0 + (b0 - r a0) t) e^{r t}
            e = (a0 + (b0 - r1 * a0) * t) * np.exp(r1 * t)
            ed = (b0 + r1 * (b0 - r1 * a0) * t) * np.exp(r1 * t)
        else:
            c2 = (b0 - r1 * a0) / (r2 - r1)
            c1 = a0 - c2
            e = c1 * np.exp(r1 * t) + c2 * np.exp(r2 * t)
            ed = c1 * r1 * np.exp(r1 * t) + c2 * r2 * np.exp(r2 * t)
        ok &= (np.abs(e.real) <= e1) & (np.abs(ed.real) <= e2)
    return float(t[np.argmax(ok)]) if ok.any() else float("nan")


def s_b(q20, v0, q2d, margin=0.0):
    """Admissible PL states S_b (eqs. 45a-d), angles wrapped to (-pi, pi].

    With ``margin > 0`` the PL must also lie within ``(1 - margin)`` of the distance from the
    entry edge (+-pi/2, the side the PL comes from) to ``q2d``.
    """
    q20, q2d = wrap(q20), wrap(q2d)
    half = jnp.asarray(jnp.pi / 2, jnp.result_type(q20, q2d))  # typed, as in steering_input
    upper = q2d >= 0  # Q1 or Q2: the entry edge is +pi/2, else -pi/2
    edge = jnp.where(upper, half, -half)
    same_quadrant = (jnp.sign(q20 - edge) == jnp.sign(q2d - edge)) & (jnp.sign(q20) == jnp.sign(q2d))
    # Q1 and Q3 are entered from above (q20 > q2d, v0 < 0); Q2 and Q4 from below.
    from_above = jnp.where(upper, q2d < half, q2d < -half)
    toward = jnp.where(from_above, (q20 > q2d) & (v0 < 0), (q20 < q2d) & (v0 > 0))
    inside = jnp.abs(q20 - q2d) <= (1 - margin) * jnp.abs(edge - q2d)
    return same_quadrant & toward & inside


def steering_period(cp: ControlParams, q20, v0, q2d):
    """Cycle period ``T = (1 - eta1)(q2d - q20) / v0`` (eq. 41).

    With ``period_correction`` the velocity is taken as the mean ``(1 + eta2) v0 / 2`` of the
    cycle's start and predicted end velocity instead of ``v0``.
    """
    v_eff = v0 * jnp.where(cp.period_correction > 0, (1 + cp.eta2) / 2, 1.0)
    return (1 - cp.eta1) * wrap(q2d - q20) / v_eff


FIT_ROOM = 0.9  # a lengthened cycle (fit_period) takes the PL at most this fraction of its way to q2d


def fitted_period(cp: ControlParams, N, q20, v0, q2d):
    """Eq. 41's period, or with ``fit_period`` the longer one at which eq. 43's amplitude is
    A_max (eq. 43 solved for T: ``T^3 = 64 pi^2 (eta2 - 1) v0 / (N^2 A_max^2 sin 2 q20)``),
    at most the time in which the PL, at the cycle's mean velocity ``(1 + eta2) v0 / 2``,
    covers :data:`FIT_ROOM` of its way to q2d (§7.6)."""
    T = steering_period(cp, q20, v0, q2d)
    cube = 64 * jnp.pi**2 * (cp.eta2 - 1) * v0 / ((N * cp.A_max) ** 2 * sincos(2 * q20)[0])
    room = FIT_ROOM * jnp.abs(wrap(q2d - q20)) / jnp.abs((1 + cp.eta2) * v0 / 2)
    longer = jnp.minimum(jnp.cbrt(cube), room)
    ok = (cp.fit_period > 0) & (cube > 0) & jnp.isfinite(longer)  # in S_b, with a finite A_max
    return jnp.maximum(T, jnp.where(ok, longer, T))


def steering_amplitude(cp: ControlParams, N, T, q20, v0):
    """Amplitude ``A = 8 pi / (N T) sqrt((eta2 - 1) v0 / (T sin 2 q20))`` (eq. 43), capped at A_max."""
    A = 8 * jnp.pi / (N * T) * jnp.sqrt((cp.eta2 - 1) * v0 / (T * sincos(2 * q20)[0]))
    return jnp.minimum(A, cp.A_max)


def steering_input(A, T, s, s_piece=None, barrier=None):
    """Input ``u`` (eq. 33) at time ``s`` into a cycle, with its first and second integrals.

    Returns ``(u, int u, int int u)``: the planned acceleration, velocity and displacement of
    link m. All three vanish outside ``[0, T)``; both integrals are zero at ``T/2`` and ``T``.
    ``s_piece`` (default ``s``) selects the half-cycle; an integrator passes its step's
    midpoint so that every RK4 stage of a step sees the same smooth piece of ``u``. ``s`` a
    tuple of times (one ``s_piece``): a tuple of triples, sharing the work that does not
    depend on the time. ``barrier``: a function the shared terms pass through (the batched
    step's fusion barrier; the result is the same).
    """
    times = s if isinstance(s, tuple) else (s,)
    s_piece = times[0] if s_piece is None else s_piece
    w = 4 * jnp.pi / T
    one = jnp.ones_like(A)  # typed: Python constants would make the select float64
    sign = jnp.where(s_piece < T / 2, one, -one) * ((s_piece >= 0) & (s_piece < T))
    sA = sign * A
    terms = (sA, sA / w, sA / w**2, [sincos_parts(w * x) for x in times])
    sA, sA_w, sA_w2, parts = terms if barrier is None else barrier(terms)
    out = tuple((sA * cos, sA_w * sin, sA_w2 * (1 - cos)) for sin, cos in (from_parts(*p) for p in parts))
    return out if isinstance(s, tuple) else out[0]


def tooth_input(A, T, Tf, s, s_piece):
    """Acceleration, velocity and offset of link m at the times ``s`` (a tuple) into a sawtooth
    move (§7.11): out by ``A`` over ``T - Tf`` and back over ``Tf``, each a half cosine, zero
    outside ``[0, T)``; ``s_piece`` selects the phase (as in :func:`steering_input`)."""
    slow = s_piece < T - Tf
    on = (s_piece >= 0) & (s_piece < T)
    d = jnp.where(slow, T - Tf, Tf)  # the phase's duration
    k = jnp.pi / d
    one = jnp.ones_like(k)  # typed: Python constants would make the select float64
    sign = jnp.where(slow, one, -one)
    out = []
    for x in s:
        sn, cs = sincos(k * jnp.where(slow, x, x - (T - Tf)))
        acc, vel, pos = sign * A * k * k / 2 * cs, sign * A * k / 2 * sn, A * (1 - sign * cs) / 2
        out.append(tuple(jnp.where(on, y, 0.0) for y in (acc, vel, pos)))
    return tuple(out)


def cycle_input(st: SteerState, times: tuple, t_piece, barrier=None, Tf=None):
    """``(u, int u, int int u)`` of :func:`steering_input` for the current cycle of ``st`` at
    each of ``times`` (a tuple of triples; ``t_piece``: the time that selects the half-cycle);
    with ``Tf`` (``saw_Tf``), those of :func:`tooth_input` where ``st`` is in a sawtooth move."""
    s, s_piece = tuple(t - st.t_c for t in times), t_piece - st.t_c
    steer = steering_input(st.A, st.T, s, s_piece, barrier)
    if Tf is None:
        return steer
    tooth = tooth_input(st.A, st.T, Tf, s, s_piece)
    return tuple(tuple(jnp.where(st.mode == TOOTH, a, b) for a, b in zip(ta, sa)) for ta, sa in zip(tooth, steer))


def active_accel(cp: ControlParams, st: SteerState, q, qd, q_d, plan=None, steering=True):
    """Active accelerations commanded in mode ``st.mode``: a list of m scalars.

    STAGE1 and DONE: eq. 16 on all active links. STEER and APPROACH: links 0..m-2 held by
    eq. 16, link m-1 follows ``u(t)`` (eq. 33), plus PD feedback around its planned path
    when ``link_m_feedback``; TOOTH: the sawtooth move's path (§7.11), with that feedback.
    ``plan``: :func:`cycle_input` at this time (it depends on the time only, so an
    integrator computes it once per stage time); None: eq. 16 only.
    ``steering`` False promises that no trajectory of the batch is in a cycle (a
    batch-level flag; the result is the same).
    """
    v = stage1_accel(cp, q, qd, q_d)
    m = q.shape[0] - 1

    def follow():
        u, u1, u2 = plan
        gain = jnp.where(st.mode == TOOTH, 1.0, cp.link_m_feedback)
        fb = gain * (cp.P[-1] * (q_d[-2] + u2 - q[-2]) + cp.D[-1] * (u1 - qd[-2]))
        return jnp.where(cycling(st.mode), u + fb, v[m - 1])

    last = when(False if plan is None else steering, follow, v[m - 1])
    return [v[j] for j in range(m - 1)] + [last]


def _even_steps(T, dt):
    """``T`` rounded to a whole, even number of steps ``dt`` (at least two).

    The jumps of ``u`` at ``T/2`` and ``T`` then fall on step boundaries and RK4 keeps its
    order.
    """
    return 2 * dt * jnp.maximum(1.0, jnp.round(T / (2 * dt)))


def model_pvp(arm: Arm, cp: ControlParams, st: SteerState | None = None):
    """``(b2, N)`` of the controller's model (eq. 10), or with ``identify`` of the coefficients
    identified in ``st``: ``b2 = c_mm``, ``N = c_{m-1,m} / c_mm`` (§7.10)."""
    pvp = pvp_params(arm)
    if st is None:
        return pvp.b2, pvp.N
    n = arm.m.shape[0]
    c_mm, c_lm = st.coef[identify.index(n, n - 1, n - 1)], st.coef[identify.index(n, n - 2, n - 1)]
    return jnp.where(cp.identify > 0, c_mm, pvp.b2), jnp.where(cp.identify > 0, c_lm / c_mm, pvp.N)


def _gain_N(arm: Arm, cp: ControlParams, st: SteerState):
    """N of :func:`model_pvp` scaled by the learned gain: the velocity change of a cycle is
    proportional to (A N)^2 (eq. 36)."""
    return model_pvp(arm, cp, st)[1] * jnp.sqrt(st.gain)


def _predicted_dv(N, A, T, q20):
    """Velocity change of one cycle by eq. 36."""
    return (A * N) ** 2 * T**3 * sincos(2 * q20)[0] / (64 * jnp.pi**2)


def start_cycle(arm: Arm, cp: ControlParams, st: SteerState, t, q20, v0, q2d, dt):
    """State of a new steering cycle from the PL state ``(q20, v0)`` (Algorithm 2).

    The period (eq. 41, or :func:`fitted_period`) is rounded by :func:`_even_steps`; the
    amplitude (eq. 43) is computed from the rounded period, with N scaled by the learned gain
    (:func:`learned_gain`).
    """
    q20 = wrap(q20)
    N = _gain_N(arm, cp, st)
    T = _even_steps(fitted_period(cp, N, q20, v0, q2d), dt)
    A = steering_amplitude(cp, N, T, q20, v0)
    # with passive-joint friction (§7.8): brake to eta2 v0, or to the speed that still coasts to
    # q2d if that is more; the friction takes a_f T of it, the cycle the rest
    a_f, speed = friction_decel(cp, arm, st), jnp.abs(v0)
    left = jnp.abs(wrap(q2d - q20)) - speed * (1 + cp.eta2) / 2 * T
    loss = friction_loss(cp, a_f, (1 + cp.eta2) / 2 * speed, T)
    share = jnp.sign(v0) * (jnp.maximum(cp.eta2 * speed, speed_for(a_f, left, 0.0)) - speed + loss)
    A_f = jnp.minimum(8 * jnp.pi / (N * T) * jnp.sqrt(jnp.maximum(share / (T * sincos(2 * q20)[0]), 0.0)), cp.A_max)
    A = jnp.where(a_f > 0, A_f, A)
    return _cycle(st, STEER, t, T, A, v0, _predicted_dv(N, A, T, q20), n_cycles=st.n_cycles + 1)


def saw_slow(cp: ControlParams, a_f):
    """The slow phase of a sawtooth move: ``saw_Ts``, or :data:`SAW_SLOW` times the PL's creep
    time ``v_s / a_f`` of its friction's viscous range if that is longer (§7.11)."""
    return jnp.maximum(cp.saw_Ts, SAW_SLOW * cp.pl_coulomb_v / jnp.where(a_f > 0, a_f, 1.0))


def _cycle(st: SteerState, mode, t, T, A, v0, dv_pred, **count) -> SteerState:
    """``st`` in a new cycle of ``mode`` from ``t``: period, amplitude, the PL velocity it
    starts from and the change eq. 36 predicts for it (what :func:`learned_gain` compares)."""
    return st._replace(mode=jnp.full_like(st.mode, mode), t_c=t, T=T, A=A, v_c=v0, dv_pred=dv_pred, **count)


def learned_gain(cp: ControlParams, st: SteerState, v, a_f=0.0):
    """The gain after a cycle that ended at PL velocity ``v`` (§7.5); ``a_f``: the friction's
    deceleration (:func:`friction_decel`), whose share of the change is not the cycle's.

    With ``adapt``, the ratio of the measured to the predicted velocity change of a steering
    cycle (and, with ``adapt_approach``, of an approach cycle) multiplies the gain (clipped
    to [1 / gain_max, gain_max]); cycles that predicted almost no change leave it alone.
    """
    lost = jnp.sign(st.v_c) * friction_loss(cp, a_f, (st.v_c + v) / 2, st.T)
    ratio = (v - st.v_c + lost) / jnp.where(st.dv_pred != 0, st.dv_pred, 1.0)
    ok = (cp.adapt > 0) & (jnp.abs(st.dv_pred) > 1e-3 * jnp.abs(st.v_c) + 1e-12) & (ratio > 0)
    return jnp.where(ok, jnp.clip(st.gain * ratio, 1 / cp.gain_max, cp.gain_max), st.gain)


def _to_quadrant_edge(q, direction):
    """Distance from ``q`` to the next multiple of pi/2 in ``direction`` (+1 or -1)."""
    quarter = jnp.pi / 2
    return jnp.where(direction > 0, jnp.ceil(q / quarter) * quarter - q, q - jnp.floor(q / quarter) * quarter)


def coast_reach(cp: ControlParams, a_f, v):
    """How far a PL at ``v`` coasts against the Coulomb friction the controller assumes
    (deceleration ``a_f``, :func:`friction_decel`): ``(v^2 / 2 + (pi^2 / 12) v_s^2 tanh(|v| /
    v_s)) / a_f`` with ``v_s = pl_coulomb_v``, the creep of ``cf tanh(qd / v_s)`` below v_s
    included (exact for ``|v| >> v_s``); inf without friction (§7.8)."""
    vs = cp.pl_coulomb_v
    dist = v * v / 2 + (jnp.pi**2 / 12) * vs * vs * jnp.tanh(jnp.abs(v) / vs)
    return jnp.where(a_f > 0, dist / jnp.where(a_f > 0, a_f, 1.0), jnp.inf)


def friction_loss(cp: ControlParams, a_f, v, T):
    """The speed the friction takes from a PL at about ``|v|`` over ``T``: ``a_f tanh(|v| /
    v_s) T`` (§7.8)."""
    return jnp.where(a_f > 0, a_f * jnp.tanh(jnp.abs(v) / cp.pl_coulomb_v) * T, 0.0)


def speed_for(a_f, dist, spare):
    """The speed that coasts ``dist`` against the friction with ``spare`` left,
    ``sqrt(spare^2 + 2 a_f dist)``; ``spare`` without friction (§7.8)."""
    return jnp.where(a_f > 0, jnp.sqrt(spare * spare + 2 * a_f * jnp.maximum(dist, 0.0)), spare)


def friction_decel(cp: ControlParams, arm: Arm, st: SteerState | None = None):
    """The PL's deceleration by the passive joint's Coulomb friction the controller assumes,
    ``pl_coulomb / M_pp`` with ``M_pp = b2`` (eq. 10) of the controller's model
    (:func:`model_pvp`; 0: none assumed, the paper's frictionless PL)."""
    return cp.pl_coulomb / model_pvp(arm, cp, st)[0]


def approach_period(cp: ControlParams, v):
    """Period of an approach cycle: ``approach_T``, shortened so that the PL moves at most
    pi/4 during it (eq. 36 holds for a PL that stays in one quadrant)."""
    return jnp.minimum(cp.approach_T, (jnp.pi / 4) / jnp.maximum(jnp.abs(v), 1e-12))


def approach_push(cp: ControlParams, q2, v, q2d, sb=None, a_f=0.0, barrier=None):
    """Whether to run an approach cycle now, and the velocity change it aims for (§7.2).

    ``E`` is the S_b entry edge (+-pi/2) and ``d`` the direction S_b needs (from E toward
    q2d); moving along ``d`` the PL reaches E from anywhere. A cycle can change the velocity
    only in the direction ``sigma = sign(sin 2q)`` (eq. 36). Where ``sigma = d`` ("feeder"
    quadrants) a cycle speeds the PL along ``d`` up to ``approach_v``, or brakes and
    reverses it. Where ``sigma = -d`` (q2d's quadrant and its opposite) a cycle brakes a PL
    moving along ``d`` faster than ``APPROACH_FAST approach_v`` to ``approach_v``; a slower one coasts if
    it reaches the next quadrant within ``approach_wait`` or moves at ``approach_v / 2`` at
    least (inside the S_b strip: if it reaches q2d within ``approach_wait``), else it is
    pushed along ``-d`` into the feeder quadrant behind it, like a PL at rest or moving
    along ``-d`` slower than ``approach_v``. A cycle starts only with room for it in the
    quadrant and, unless the PL is almost at rest, away from the quadrant edges
    (``|sin 2q| >= APPROACH_SIN_MIN``), where a cycle can do little. Returns ``(push, dv)``.
    With passive-joint friction (``a_f > 0``, §7.8) each target speed is raised to coast to
    where it leads (q2d forward, the feeder's edge backward) with ``approach_v`` to spare, and
    a PL coasts on only if the friction lets it reach.
    ``sb``: :func:`s_b` of the PL state when already computed (:class:`ModeEvents`). ``barrier``: a
    function the terms both outputs share pass through (the batched step's fusion barrier;
    the result is the same).
    """
    q2, q2d = wrap(q2), wrap(q2d)
    half, one = jnp.asarray(jnp.pi / 2, q2.dtype), jnp.ones_like(q2)
    E = jnp.where(q2d >= 0, half, -half)
    d = jnp.where(q2d >= E, one, -one)
    s2 = sincos(2 * q2)[0]
    if barrier is not None:
        q2, q2d, d, s2 = barrier((q2, q2d, d, s2))
    vd, va = v * d, cp.approach_v
    edge = _to_quadrant_edge(q2, d)
    va_f = speed_for(a_f, jnp.mod(d * (q2d - q2), 2 * jnp.pi), va)  # forward: on to q2d along d
    va_b = speed_for(a_f, _to_quadrant_edge(q2, -d), va)  # backward: into the feeder behind
    reach = coast_reach(cp, a_f, vd)
    feeder = (s2 >= 0) == (d > 0)
    fast = vd > APPROACH_FAST * va_f
    coast_q2d = (jnp.abs(wrap(q2d - q2)) <= cp.approach_wait * vd) & (reach >= jnp.abs(wrap(q2d - q2)))
    coast_on = jnp.where(a_f > 0, reach >= edge, vd >= va / 2) | ((edge <= cp.approach_wait * vd) & (reach >= edge))
    forward = jnp.where(feeder, vd < va_f, fast)  # aim at +approach_v along d
    sb = s_b(q2, v, q2d) if sb is None else sb
    backward = ~feeder & ~fast & jnp.where(vd > 0, ~jnp.where(sb, coast_q2d, coast_on), -vd < va_b)
    room = (v == 0) | (_to_quadrant_edge(q2, jnp.sign(v)) >= jnp.abs(v) * approach_period(cp, v))
    effective = (jnp.abs(s2) >= APPROACH_SIN_MIN) | (jnp.abs(v) < va / 10)  # not at an edge, or stalled
    return (forward | backward) & room & effective, jnp.where(forward, d * va_f, -d * va_b) - v


def approach_cycle(arm: Arm, cp: ControlParams, st: SteerState, t, q2, v, dv, dt):
    """State of an approach cycle that changes the PL velocity by about ``dv`` (§7.2).

    Period :func:`approach_period` (rounded by :func:`_even_steps`); amplitude from eq. 36
    solved for A with the model's N (with ``adapt_approach``, scaled by the learned gain), with
    ``|sin 2q|`` floored at :data:`APPROACH_SIN_MIN` so that A stays bounded near the
    quadrant edges, and capped at ``A_max``.
    """
    T = _even_steps(approach_period(cp, v), dt)
    q_mid = q2 + v * T / 2  # the cycle's mid-angle
    sin2 = sincos(2 * q_mid)[0]
    s2 = jnp.maximum(jnp.abs(sin2), APPROACH_SIN_MIN)
    N = jnp.where(cp.adapt_approach > 0, _gain_N(arm, cp, st), model_pvp(arm, cp, st)[1])
    # with passive-joint friction (§7.8) the cycle also makes up what the friction takes; a
    # change the cycle cannot give (the friction does more than asked) gets no amplitude
    a_f = friction_decel(cp, arm, st)
    dv_c = dv + jnp.sign(v) * friction_loss(cp, a_f, v, T)
    dv = jnp.where(a_f > 0, jnp.where(dv_c * sin2 > 0, jnp.abs(dv_c), 0.0), dv)
    A = jnp.minimum(8 * jnp.pi / (N * T) * jnp.sqrt(jnp.abs(dv) / (T * s2)), cp.A_max)
    return _cycle(st, APPROACH, t, T, A, v, _predicted_dv(N, A, T, q_mid), n_approach=st.n_approach + 1)


def settled_pl(cp: ControlParams, q, qd, q_d, Mp):
    """The PL angle and velocity it will have once the active links are at rest at their
    targets (§7.5), to first order in their errors: the passive row conserves
    ``p = sum_j M_pj qd_j`` while the links move, so ``v_s = p / M_pp`` and each link moved by
    ``-e_j`` shifts the PL by ``(M_pj / M_pp) e_j``. ``Mp``: the passive row of the
    controller's M (with ``identify``, of the identified coefficients, §7.10). Without
    ``settled`` (the paper), the PL state as measured.
    """
    m = q.shape[0] - 1
    c = [Mp[j] / Mp[m] for j in range(m)]
    on = cp.settled > 0
    q2 = q[m] + jnp.where(on, sum(c[j] * (q[j] - q_d[j]) for j in range(m)), 0.0)
    v = qd[m] + jnp.where(on, sum(c[j] * qd[j] for j in range(m)), 0.0)
    return q2, v


class ModeEvents(NamedTuple):
    """What the switching logic decides at a step boundary, per trajectory (:func:`mode_events`)."""

    q2: jnp.ndarray  # the PL angle and velocity it is judged by (:func:`settled_pl`)
    v: jnp.ndarray
    sb: jnp.ndarray  # S_b holds for them (no margin)
    a_f: jnp.ndarray  # the PL's deceleration by the friction the controller assumes (friction_decel)
    ask: jnp.ndarray  # STAGE1 with S_a, no switch, approach on: approach_push decides on a cycle
    dv: jnp.ndarray  # velocity change an approach cycle aims for (:func:`approach_push`)
    learn: jnp.ndarray  # a cycle ended whose velocity change updates the learned gain
    steer: jnp.ndarray  # start a steering cycle
    approach: jnp.ndarray  # start an approach cycle
    done: jnp.ndarray  # -> DONE
    to_stage1: jnp.ndarray  # -> STAGE1
    tooth: jnp.ndarray  # start a sawtooth move (§7.11)
    move: jnp.ndarray  # its offset of link m


def mode_events(
    arm: Arm, cp: ControlParams, st: SteerState, t, q, qd, q_d, dt, Mp, approaching=True, barrier=None
) -> ModeEvents:
    """Switching logic at a step boundary (S_1 = S_a and S_b; Algorithm 2; §7.1-7.2).

    STAGE1 -> STEER when S_a holds and S_b holds with the margin (and, with ``approach``,
    the PL reaches q2d within ``approach_wait`` at a speed of at most
    ``APPROACH_FAST approach_v``);
    STAGE1 -> APPROACH when S_a
    holds, S_1 does not and :func:`approach_push` asks for a cycle. At the end of a steering
    cycle the PL is re-measured: at rest at q2d (``stop_q``, ``stop_v``) -> DONE; S_b holds
    -> next cycle; otherwise back to STAGE1 (links held). An approach cycle always ends in
    STAGE1. In DONE the links are held; a PL that drifts more than half the tolerance from
    q2d is steered again (a cycle if S_b holds, else STAGE1). With ``pl_coulomb`` (§7.8) the
    switch also asks that the PL's coasting reach gets it to q2d, and "at rest" and "drifted"
    judge the point where the friction will stop it (within ``tol_q / 4``, beyond ``tol_q / 2``;
    with ``saw``, within ``saw_tol tol_q``, and "drifted" its angle beyond ``(1 + saw_tol) tol_q / 2``).
    With ``saw`` as well (§7.11), a PL whose point of rest lies within ``saw_reach`` of q2d is
    neither switched nor approached: in STAGE1 with S_a and the PL slower than ``saw_v`` it is
    DONE if at rest, else link m makes a sawtooth move (TOOTH, which ends in STAGE1); a PL that
    drifts off in DONE within that reach goes back to STAGE1.

    ``approaching`` False: :func:`approach_push` is not evaluated, ``approach`` is False and
    ``dv`` 0; the caller decides the approach cycles of the trajectories that ``ask`` for
    one (:func:`decide_approach`; the batched step does it on those rows only).
    ``barrier``: a function the tests that several decisions share pass through (the batched
    step's fusion barrier; the result is the same).
    """
    q2d = q_d[-1]
    q2, v = settled_pl(cp, q, qd, q_d, Mp)
    e = wrap(q2 - q2d)
    cycle_end = cycling(st.mode) & (t - st.t_c >= st.T - 1e-6 * dt)
    sa = s_a(cp, q, qd, q_d)
    if barrier is not None:
        q2, v, e, cycle_end, sa = barrier((q2, v, e, cycle_end, sa))
    sb = s_b(q2, v, q2d)
    approach_on = cp.approach > 0
    a_f = friction_decel(cp, arm, st)
    reach = coast_reach(cp, a_f, v)  # inf without friction
    too_fast = jnp.abs(v) > APPROACH_FAST * speed_for(a_f, jnp.abs(e), cp.approach_v)
    unfit = (jnp.abs(e) > cp.approach_wait * jnp.abs(v)) | too_fast | (reach < jnp.abs(e))
    # a PL that comes to rest near q2d is positioned by sawtooth moves (§7.11) instead
    rest = jnp.abs(e + jnp.sign(v) * jnp.where(a_f > 0, reach, 0.0))  # where the friction stops it
    saw = cp.saw > 0
    near = saw & (a_f > 0) & (rest <= cp.saw_reach)
    switch = (st.mode == STAGE1) & sa & s_b(q2, v, q2d, cp.sb_margin) & ~(approach_on & unfit) & ~near
    if barrier is not None:
        sb, switch = barrier((sb, switch))
    ask = (st.mode == STAGE1) & sa & ~switch & approach_on & ~near
    push, dv = when(
        approaching, lambda: approach_push(cp, q2, v, q2d, sb, a_f), (jnp.zeros((), bool), jnp.zeros_like(v))
    )
    steer_end = cycle_end & (st.mode == STEER)
    # with friction the PL is judged by where it will come to rest (§7.8); the sawtooth moves
    # can still place a PL that rests off q2d, so with them it may rest further off, and it
    # leaves DONE by its angle alone: finite-difference velocities throw its point of rest (§7.11)
    tol_rest = cp.tol_q * jnp.where(saw, cp.saw_tol, 0.25)
    at_rest = jnp.where(a_f > 0, rest <= tol_rest, (jnp.abs(e) <= cp.stop_q) & (jnp.abs(v) <= cp.stop_v))
    rest_off = jnp.where(saw, jnp.abs(e) > (tol_rest + cp.tol_q) / 2, rest > cp.tol_q / 2)
    off = jnp.where(a_f > 0, rest_off, (jnp.abs(e) > cp.tol_q / 2) | (jnp.abs(v) > cp.tol_v / 2))
    drifted = (st.mode == DONE) & off
    placed = (st.mode == STAGE1) & sa & near & at_rest
    tooth = (st.mode == STAGE1) & sa & near & ~at_rest & (jnp.abs(v) <= cp.saw_v)
    return ModeEvents(
        q2=q2,
        v=v,
        sb=sb,
        a_f=a_f,
        ask=ask,
        dv=dv,
        learn=steer_end | (cycle_end & (st.mode == APPROACH) & (cp.adapt_approach > 0)),
        steer=switch | (steer_end & ~at_rest & sb) | (drifted & sb & ~near),
        approach=ask & push,
        done=(steer_end & at_rest) | placed,
        to_stage1=(steer_end & ~at_rest & ~sb)
        | (cycle_end & ((st.mode == APPROACH) | (st.mode == TOOTH)))
        | (drifted & (~sb | near)),
        tooth=tooth,
        move=jnp.clip(-e * Mp[-1] / Mp[-2], -cp.saw_max, cp.saw_max),
    )


def decide_approach(ev: ModeEvents, push, dv) -> ModeEvents:
    """``ev`` with the decision of :func:`approach_push` (``push, dv``, needed only where
    ``ev.ask``) of a :func:`mode_events` evaluated without it."""
    return ev._replace(approach=ev.ask & push, dv=dv)


def only_where(ev: ModeEvents, now) -> ModeEvents:
    """``ev`` with no event where ``now`` is False: a sampled controller decides at its updates."""
    fields = ("ask", "learn", "steer", "approach", "done", "to_stage1", "tooth")
    return ev._replace(**{f: getattr(ev, f) & now for f in fields})


def any_event(ev: ModeEvents):
    """Whether :func:`apply_events` changes the state: False for most trajectories at most steps."""
    return ev.learn | ev.steer | ev.approach | ev.done | ev.to_stage1 | ev.tooth


def apply_events(arm: Arm, cp: ControlParams, st: SteerState, t, q2d, dt, ev: ModeEvents) -> SteerState:
    """The state after the events ``ev`` of :func:`mode_events`: the learned gain, a new
    steering or approach cycle, the mode. Exactly ``st`` where :func:`any_event` is False."""
    st = st._replace(gain=jnp.where(ev.learn, learned_gain(cp, st, ev.v, ev.a_f), st.gain))
    started = start_cycle(arm, cp, st, t, ev.q2, ev.v, q2d, dt)
    approaching = approach_cycle(arm, cp, st, t, ev.q2, ev.v, ev.dv, dt)
    T = dt * jnp.maximum(1.0, jnp.round((saw_slow(cp, ev.a_f) + cp.saw_Tf) / dt))
    moving = _cycle(st, TOOTH, t, T, ev.move, ev.v, jnp.zeros_like(ev.v))
    new = SteerState(
        *(
            jnp.where(ev.steer, a, jnp.where(ev.approach, b, jnp.where(ev.tooth, c, d)))
            for a, b, c, d in zip(started, approaching, moving, st)
        )
    )
    return new._replace(mode=jnp.where(ev.done, DONE, jnp.where(ev.to_stage1, STAGE1, new.mode)))


def schur_active(M):
    """``S = M_aa - M_ap M_pa / M_pp`` (nested lists): the active inertia under PFL.

    With the passive joint free, a torque ``z`` on the active joints changes their
    accelerations by ``S^{-1} z`` (§7.3).
    """
    m = len(M) - 1
    return [[M[i][j] - M[i][m] * M[m][j] / M[m][m] for j in range(m)] for i in range(m)]


def observer_update(cp: ControlParams, st: SteerState, d_hat, S, qd_a0, qd_a1, v0, v1, dt):
    """Disturbance-observer estimate after one step run in mode ``st.mode`` (§7.3), shape (m,).

    Over a step the active velocities changed by ``qd_a1 - qd_a0`` where the law asked for
    the mean of ``v0`` and ``v1`` (trapezoid, O(dt^2)); ``S`` times the difference is the
    torque the estimate still misses. The estimate moves toward it with time constant
    ``dob_tau`` (0: off, the estimate stays exactly 0). It learns only while the links are
    held (STAGE1, DONE) and is frozen, but still applied, during a cycle: a lagging estimate
    of the cycle's fast torque mismatch would break the zero integrals of ``u`` (eq. 25-26),
    to which the PL responds to first order.
    """
    miss = (qd_a1 - qd_a0) / dt - (v0 + v1) / 2
    m = miss.shape[0]
    torque = jnp.stack([sum(S[i][j] * miss[j] for j in range(m)) for i in range(m)])
    gain = jnp.minimum(dt / jnp.where(cp.dob_tau > 0, cp.dob_tau, 1.0), 1.0)
    learn = (cp.dob_tau > 0) & ((st.mode == STAGE1) | (st.mode == DONE))
    return jnp.where(learn, d_hat + gain * torque, d_hat)
