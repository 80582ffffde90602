"""The two control stages and the switching logic (paper eqs. 14-45; docs/method.md §3-4).

Every function is pure and works on one trajectory; batch with ``jax.vmap``. Joint indices
are 0-based: links ``0..m-1`` are active, link ``m = n-1`` is passive, link ``m-1`` is the
actuated link of the planar virtual Pendubot (PVP).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .model import Arm, mass_bias_terms, pvp_params
from .trig import sincos

STAGE1, STEER, DONE = 0, 1, 2


class ControlParams(NamedTuple):
    """Controller parameters of one trajectory (all arrays, so a sweep can vary them).

    P, D: stage-1 gains, shape (m,) (eq. 16). eta1, eta2: convergence coefficients in [0, 1)
    (eqs. 39-43). e1, e2: S_a thresholds (eq. 21). tol_q, tol_v: convergence tolerances.
    sb_margin: fraction of the way from the quadrant edge to q_d the PL must be before the
    stage-1 switch (0 = the paper's literal S_b). A_max: cap on the steering amplitude
    (inf = none). link_m_feedback: PD feedback of link m around its planned path in stage 2
    (0 = the paper's open loop). period_correction: 1 uses the mean of the start and
    predicted end velocity in eq. 41 (0 = the paper's eq. 41).
    """

    P: jnp.ndarray
    D: jnp.ndarray
    eta1: jnp.ndarray
    eta2: jnp.ndarray
    e1: jnp.ndarray
    e2: jnp.ndarray
    tol_q: jnp.ndarray
    tol_v: jnp.ndarray
    sb_margin: jnp.ndarray
    A_max: jnp.ndarray
    link_m_feedback: jnp.ndarray
    period_correction: jnp.ndarray


class SteerState(NamedTuple):
    """Discrete controller state held in the scan carry between steps."""

    mode: jnp.ndarray  # STAGE1, STEER or DONE
    t_c: jnp.ndarray  # start time of the current steering cycle
    T: jnp.ndarray  # its period (eq. 41)
    A: jnp.ndarray  # its amplitude (eq. 43)
    n_cycles: jnp.ndarray  # cycles started so far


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
    return jnp.all(jnp.abs(q[:-1] - q_d[:-1]) <= cp.e1) & jnp.all(jnp.abs(qd[:-1]) <= cp.e2)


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
    half = jnp.pi / 2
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


def steering_amplitude(cp: ControlParams, N, T, q20, v0):
    """Amplitude ``A = 8 pi / (N T) sqrt((eta2 - 1) v0 / (T sin 2 q20))`` (eq. 43), capped at A_max."""
    A = 8 * jnp.pi / (N * T) * jnp.sqrt((cp.eta2 - 1) * v0 / (T * sincos(2 * q20)[0]))
    return jnp.minimum(A, cp.A_max)


def steering_input(A, T, s, s_piece=None):
    """Input ``u`` (eq. 33) at time ``s`` into a cycle, with its first and second integrals.

    Returns ``(u, int u, int int u)``: the planned acceleration, velocity and displacement of
    link m. All three vanish outside ``[0, T)``; both integrals are zero at ``T/2`` and ``T``.
    ``s_piece`` (default ``s``) selects the half-cycle; an integrator passes its step's
    midpoint so that every RK4 stage of a step sees the same smooth piece of ``u``.
    """
    s_piece = s if s_piece is None else s_piece
    w = 4 * jnp.pi / T
    sign = jnp.where(s_piece < T / 2, 1.0, -1.0) * ((s_piece >= 0) & (s_piece < T))
    sin, cos = sincos(w * s)
    return sign * A * cos, sign * A / w * sin, sign * A / w**2 * (1 - cos)


def active_accel(cp: ControlParams, st: SteerState, t, q, qd, q_d, t_piece=None):
    """Active accelerations commanded in mode ``st.mode``: a list of m scalars.

    STAGE1 and DONE: eq. 16 on all active links. STEER: links 0..m-2 held by eq. 16, link
    m-1 follows ``u(t)`` (eq. 33), plus PD feedback around its planned path when
    ``link_m_feedback``. ``t_piece``: see :func:`steering_input`.
    """
    v = stage1_accel(cp, q, qd, q_d)
    t_piece = t if t_piece is None else t_piece
    u, u1, u2 = steering_input(st.A, st.T, t - st.t_c, t_piece - st.t_c)
    fb = cp.link_m_feedback * (cp.P[-1] * (q_d[-2] + u2 - q[-2]) + cp.D[-1] * (u1 - qd[-2]))
    m = q.shape[0] - 1
    return [v[j] for j in range(m - 1)] + [jnp.where(st.mode == STEER, u + fb, v[m - 1])]


def start_cycle(arm: Arm, cp: ControlParams, st: SteerState, t, q, qd, q_d, dt):
    """State of a new steering cycle measured at ``(q, qd)`` (Algorithm 2).

    The period is rounded to a whole, even number of steps ``dt`` (at least two) so that the
    jumps of ``u`` at ``T/2`` and ``T`` fall on step boundaries and RK4 keeps its order; the
    amplitude is computed from the rounded period.
    """
    q20, v0 = wrap(q[-1]), qd[-1]
    T = steering_period(cp, q20, v0, q_d[-1])
    T = 2 * dt * jnp.maximum(1.0, jnp.round(T / (2 * dt)))
    A = steering_amplitude(cp, pvp_params(arm).N, T, q20, v0)
    return SteerState(jnp.full_like(st.mode, STEER), t, T, A, st.n_cycles + 1)


def update_mode(arm: Arm, cp: ControlParams, st: SteerState, t, q, qd, q_d, dt):
    """Switching logic at a step boundary (S_1 = S_a and S_b; Algorithm 2).

    STAGE1 -> STEER when S_a holds and S_b holds with the margin. At the end of a cycle the PL
    is re-measured: at ``q_d`` and at rest within tolerance -> DONE; S_b holds -> next cycle;
    otherwise back to STAGE1, which holds the links and waits for the PL to re-enter S_b.
    A PL that drifts out of tolerance in DONE (no friction holds it) also goes back to STAGE1.
    """
    q2d = q_d[-1]
    switch = (st.mode == STAGE1) & s_a(cp, q, qd, q_d) & s_b(q[-1], qd[-1], q2d, cp.sb_margin)
    cycle_end = (st.mode == STEER) & (t - st.t_c >= st.T - 1e-6 * dt)
    pl_done = (jnp.abs(wrap(q[-1] - q2d)) <= cp.tol_q) & (jnp.abs(qd[-1]) <= cp.tol_v)
    again = cycle_end & ~pl_done & s_b(q[-1], qd[-1], q2d)
    new = start_cycle(arm, cp, st, t, q, qd, q_d, dt)
    st = SteerState(*(jnp.where(switch | again, a, b) for a, b in zip(new, st)))
    drifted = (st.mode == DONE) & ~pl_done
    mode = jnp.where(cycle_end & pl_done, DONE,
                     jnp.where((cycle_end & ~again & ~pl_done) | drifted, STAGE1, st.mode))
    return st._replace(mode=mode)
