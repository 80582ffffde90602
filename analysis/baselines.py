"""Baselines for the throughput comparison: the AAP1 closed loop as a good engineer would write it.

Every baseline integrates the 3-link AAP1 arm (``pmlum_jax.preset("AAP1")``, exact model) with
classical RK4 at a fixed step ``dt`` in float64, with the same arithmetic, in the same order, as
the JAX engine (:mod:`pmlum_jax.simulation`), so that the results can be checked against it:

* :func:`numpy_stage1`: NumPy over the batch, the closed form of ``M`` and ``H`` unrolled into
  (B,) vectors, the stage-1 controller of eq. 16 as collocated PFL (active accelerations
  ``v = -P (q_a - q_ad) - D qd_a`` imposed, the passive row solved for ``qdd_p``, the active
  torques computed at each step start, as the engine does for its ``max_abs_tau``);
* :func:`numpy_hybrid`: NumPy over the batch, the full hybrid controller of :func:`numba_hybrid`
  with every controller variable a (B,) vector and the switching logic as masks;
* :func:`numba_stage1`: the same loop in Numba, ``prange`` over trajectories, scalar code
  inside (only the passive row of ``M`` and ``H`` is needed: ``qdd_a = v``,
  ``qdd_p = -(M_pa v + H_p) / M_pp``);
* :func:`numba_hybrid`: the full hybrid controller of the ``paper`` profile (stage 1, S_a,
  S_b with margin, cycle start with T and A, u(t) and its integrals, link-m feedback, the stop
  rule, the fallback to stage 1, DONE's re-steer) with the engine's metrics.

Numba is an optional extra (``pip install -e '.[bench]'``); this module imports without it and
the Numba functions raise ``ImportError`` when called. :func:`measure` times them (and
the NumPy ones) in trajectory-steps per second.

The closed form (docs/method.md §1): with ``phi_j = theta_j - theta_0`` (``theta`` the absolute
angles) and ``c`` from :func:`pmlum_jax.model.coefficient_terms`, the absolute-angle mass
matrix is ``Ma_ij = c_ij cos(phi_i - phi_j)`` and ``Ha_i = sum_j c_ij sin(phi_i - phi_j)
thetadot_j^2``; ``M = S^T Ma S`` and ``H = S^T Ha`` are suffix sums. The expressions below are
those of :func:`pmlum_jax.model.mass_bias_terms` with the products by the constants
``sin phi_0 = 0`` and ``cos phi_0 = 1`` written out (they are exact), summed in the same
order, so that they round alike.

``trig``: ``"libm"`` (the default, what a user writes: ``math.sin``/``math.cos``,
``np.sin``/``np.cos``) or ``"engine"`` (the engine's own polynomial
:func:`pmlum_jax.trig.sincos`, ported; then the rounding can agree to the last bit).
"""

from __future__ import annotations

import math
import os
import platform
import re
import subprocess
import time

import numpy as np

try:  # optional extra: pip install -e '.[bench]'
    import numba
except ImportError:  # pragma: no cover - exercised only without the extra
    numba = None

# The paper's AAP1 start and target (pmlum_jax.cases.PAPER), and the bench's gains and step.
Q0 = np.array([0.7, 0.6, 0.8])
Q_D = np.array([1.4290, -1.0792, -1.8458])
P_BENCH, D_BENCH, DT_BENCH = 1.01, 1.775, 0.01
# What pmlum_jax/bench.py runs on top of the paper profile.
HYBRID_OPTIONS = dict(sb_margin=0.3, link_m_feedback=True)

STAGE1, STEER, DONE = 0, 1, 2  # pmlum_jax.controllers' mode codes (APPROACH is off here)
STATUSES = ("converged", "not_switched", "steering_failed", "timeout", "diverged")
QD_DIVERGED = 1e3  # pmlum_jax.simulation.QD_DIVERGED
TURN_DIVERGED = 2 * math.pi  # pmlum_jax.simulation.TURN_DIVERGED

_PI = math.pi
_TWO_PI = 2 * math.pi
_HALF_PI = math.pi / 2
_FOUR_PI = 4 * math.pi
_EIGHT_PI = 8 * math.pi
# XLA rewrites a division by a constant as a product with its reciprocal (RK4's dt / 6).
# So does the engine's graph: x / c -> x * (1 / c) for a constant c, (a / b) / c -> a / (b c),
# a / (b / c) -> (a c) / b. The baselines write these expressions as XLA computes them (the
# same cost), so that they round alike.
_SIXTH = 1 / 6
_INV_FOUR_PI = 1 / (4 * math.pi)

# pmlum_jax.trig's constants (Cody-Waite pi/2 in three parts, fdlibm kernel polynomials).
_TWO_OVER_PI = 6.36619772367581382433e-01
_PIO2_1, _PIO2_2, _PIO2_3 = 1.57079632673412561417e00, 6.07710050630396597660e-11, 2.02226624871116645580e-21
_S1, _S2, _S3, _S4, _S5, _S6 = (
    -1.66666666666666324348e-01,
    8.33333333332248946124e-03,
    -1.98412698298579493134e-04,
    2.75573137070700676789e-06,
    -2.50507602534068634195e-08,
    1.58969099521155010221e-10,
)
_C1, _C2, _C3, _C4, _C5, _C6 = (
    4.16666666666666019037e-02,
    -1.38888888888741095749e-03,
    2.48015872894767294178e-05,
    -2.75573143513906633035e-07,
    2.08757232129817482790e-09,
    -1.13596475577881948265e-11,
)


# ---------------------------------------------------------------------------------------------
# Model constants
# ---------------------------------------------------------------------------------------------


def aap1_constants():
    """``(c00, c11, c22, c01, c02, c12, N)`` of AAP1 as Python floats.

    ``c``: :func:`pmlum_jax.model.coefficient_terms` (symmetric, so six numbers), ``N``: the
    PVP ratio ``b3 / b2`` of :func:`pmlum_jax.model.pvp_params`; computed by the engine's own
    functions so that they are the engine's bits.
    """
    import pmlum_jax as pj
    from pmlum_jax.model import coefficient_terms, pvp_params

    arm = pj.preset("AAP1")
    c = [[float(x) for x in row] for row in coefficient_terms(arm)]
    assert all(c[i][j] == c[j][i] for i in range(3) for j in range(3))
    return c[0][0], c[1][1], c[2][2], c[0][1], c[0][2], c[1][2], float(pvp_params(arm).N)


def start_states(batch: int, seed: int = 0, noise: float = 0.2):
    """``(q0, qd0)`` of shape (batch, 3): the paper's AAP1 q0 plus N(0, noise) (the bench's
    draw: ``default_rng(seed).normal(0, noise, (batch, 3))``), at rest."""
    rng = np.random.default_rng(seed)
    q0 = Q0 + rng.normal(0, noise, (batch, 3))
    return q0, np.zeros_like(q0)


def hybrid_params(**given) -> dict:
    """The scalar controller parameters :func:`numba_hybrid` reads: the ``paper`` profile with
    :data:`HYBRID_OPTIONS`, overridden by ``given`` (validated by :func:`pmlum_jax.params.resolve`).

    Refuses the options whose terms the baseline does not implement (observer, approach,
    settled, adapt, period correction), and per-link gains that differ (``P``, ``D`` are the
    arguments of :func:`numba_hybrid`)."""
    from pmlum_jax.params import resolve

    p = resolve(2, "paper", **{**HYBRID_OPTIONS, **given})
    for name in ("approach", "settled", "adapt", "period_correction", "dob_tau"):
        if float(p[name]) != 0:
            raise ValueError(f"numba_hybrid does not implement '{name}' (the paper profile has it off)")
    return {k: float(v) for k, v in p.items() if k not in ("P", "D")}


def jax_scenario(q0, qd0, q_d=Q_D, P=P_BENCH, D=D_BENCH, dt=DT_BENCH, dtype=None, **ctrl):
    """The batched :class:`pmlum_jax.Scenario` of the same runs (float64 unless ``dtype``):
    the paper profile with :data:`HYBRID_OPTIONS` unless ``ctrl`` overrides them."""
    import jax
    import jax.numpy as jnp

    import pmlum_jax as pj

    q0, qd0 = np.asarray(q0, float), np.asarray(qd0, float)
    base = pj.make_scenario(
        pj.preset("AAP1"), q0[0], q_d, qd0=qd0[0], P=P, D=D, dt=dt, dtype=dtype, **{**HYBRID_OPTIONS, **ctrl}
    )
    scn = jax.tree.map(lambda x: jnp.broadcast_to(x, (q0.shape[0],) + x.shape) + 0, base)
    return scn._replace(q0=jnp.asarray(q0, scn.q0.dtype), qd0=jnp.asarray(qd0, scn.qd0.dtype))


def _gains(P, D):
    P = np.broadcast_to(np.asarray(P, float), (2,))
    D = np.broadcast_to(np.asarray(D, float), (2,))
    return float(P[0]), float(P[1]), float(D[0]), float(D[1])


def _inputs(q0, qd0, q_d):
    q0 = np.ascontiguousarray(np.asarray(q0, float).reshape(-1, 3))
    qd0 = np.ascontiguousarray(np.broadcast_to(np.asarray(qd0, float), q0.shape))
    q_d = np.asarray(q_d, float).reshape(3)
    return q0, qd0, q_d


# ---------------------------------------------------------------------------------------------
# 1. NumPy over the batch, closed form unrolled into (B,) vectors, stage 1
# ---------------------------------------------------------------------------------------------


def _np_sincos_engine(x):
    """:func:`pmlum_jax.trig.sincos` in NumPy (the same operations)."""
    k = np.round(x * _TWO_OVER_PI)
    r = ((x - k * _PIO2_1) - k * _PIO2_2) - k * _PIO2_3
    z = r * r
    ps = _S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * _S6))))
    pc = _C1 + z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * _C6))))
    s = r + r * z * ps
    c = 1.0 - 0.5 * z + z * z * pc
    quad = k - 4.0 * np.floor(k * 0.25)
    swap = (quad == 1) | (quad == 3)
    sin = np.where(swap, c, s) * np.where(quad >= 2, -1.0, 1.0)
    cos = np.where(swap, s, c) * np.where((quad == 1) | (quad == 2), -1.0, 1.0)
    return sin, cos


def _np_sincos_libm(x):
    return np.sin(x), np.cos(x)


def _np_terms(cc, q1, q2, w0, w1, w2, sincos):
    """Everything of ``M`` and ``H`` that PFL with m = 2 needs, as (B,) arrays."""
    c00, c11, c22, c01, c02, c12 = cc
    s1, k1 = sincos(q1)
    s2, k2 = sincos(q2)
    sp2 = s1 * k2 + k1 * s2  # sin, cos of phi_2 = q1 + q2 by angle addition
    cp2 = k1 * k2 - s1 * s2
    Ma01 = c01 * k1
    Ma02 = c02 * cp2
    Ma12 = c12 * (k1 * cp2 + s1 * sp2)
    T0 = w0 * w0
    a1 = w0 + w1
    T1 = a1 * a1
    a2 = a1 + w2
    T2 = a2 * a2
    Ha0 = c01 * (-s1) * T1 + c02 * (-sp2) * T2
    Ha1 = c01 * s1 * T0 + c12 * (s1 * cp2 - k1 * sp2) * T2
    Ha2 = c02 * sp2 * T0 + c12 * (sp2 * k1 - cp2 * s1) * T1
    return Ma01, Ma02, Ma12, Ha0, Ha1, Ha2


def _np_pfl(cc, q1, q2, w0, w1, w2, v0, v1, sincos, torques=False):
    """``qdd_p`` (and with ``torques`` the active torques) of collocated PFL."""
    c00, c11, c22 = cc[:3]
    Ma01, Ma02, Ma12, Ha0, Ha1, Ha2 = _np_terms(cc, q1, q2, w0, w1, w2, sincos)
    M21 = Ma12 + c22
    M20 = Ma02 + M21
    qdd_p = -(M20 * v0 + M21 * v1 + Ha2) / c22
    if not torques:
        return qdd_p
    # R[i][l] = sum_{j >= l} Ma[i][j]; M[col][k] = sum_{i >= k} R[i][col] (model.mass_bias_terms)
    R01 = Ma01 + Ma02
    R00 = c00 + R01
    R11 = c11 + Ma12
    R10 = Ma01 + R11
    R21 = Ma12 + c22
    R20 = Ma02 + R21
    M01 = R10 + R20
    M00 = R00 + M01
    M11 = R11 + R21
    M10 = R01 + M11
    H1 = Ha1 + Ha2
    H0 = Ha0 + H1
    tau0 = M00 * v0 + M01 * v1 + R20 * qdd_p + H0  # M[0][2] = R20, M[1][2] = R21
    tau1 = M10 * v0 + M11 * v1 + R21 * qdd_p + H1
    return qdd_p, tau0, tau1


def numpy_stage1(q0, qd0, q_d=Q_D, P=P_BENCH, D=D_BENCH, dt=DT_BENCH, n_steps=300, *, trig="libm", return_tau=False):
    """Stage 1 (eq. 16 by collocated PFL, exact model) for a batch, NumPy over the batch.

    ``q0``, ``qd0``: shape (B, 3) (``qd0`` broadcasts); ``q_d``: (3,); ``P``, ``D``: one value
    or one per active link. Every joint is a (B,) vector and the closed form of ``M`` and
    ``H`` is unrolled into a few dozen (B,)-vector operations per field evaluation; the active
    torques are computed at each step start (the RK4 stage the engine takes them from).
    Returns the final ``(q, qd)``, shape (B, 3) each, and with ``return_tau`` also
    ``max_abs_tau`` (B,).
    """
    q0, qd0, q_d = _inputs(q0, qd0, q_d)
    cc = aap1_constants()[:6]
    P0, P1, D0, D1 = _gains(P, D)
    qa0, qa1 = q_d[0], q_d[1]
    sincos = _np_sincos_engine if trig == "engine" else _np_sincos_libm
    h2, h6 = dt / 2, dt * _SIXTH
    x = [np.array(q0[:, j]) for j in range(3)] + [np.array(qd0[:, j]) for j in range(3)]
    max_tau = np.zeros(q0.shape[0])

    def field(q0_, q1_, q2_, w0_, w1_, w2_, torques=False):
        v0 = -P0 * (q0_ - qa0) - D0 * w0_
        v1 = -P1 * (q1_ - qa1) - D1 * w1_
        out = _np_pfl(cc, q1_, q2_, w0_, w1_, w2_, v0, v1, sincos, torques)
        return (v0, v1) + (out if torques else (out,))

    for _ in range(n_steps):
        q0_, q1_, q2_, w0_, w1_, w2_ = x
        a0, a1, a2, tau0, tau1 = field(*x, torques=True)
        np.maximum(max_tau, np.maximum(np.abs(tau0), np.abs(tau1)), out=max_tau)
        y = (q0_ + h2 * w0_, q1_ + h2 * w1_, q2_ + h2 * w2_, w0_ + h2 * a0, w1_ + h2 * a1, w2_ + h2 * a2)
        b0, b1, b2 = field(*y)
        z = (q0_ + h2 * y[3], q1_ + h2 * y[4], q2_ + h2 * y[5], w0_ + h2 * b0, w1_ + h2 * b1, w2_ + h2 * b2)
        c0, c1, c2 = field(*z)
        u = (q0_ + dt * z[3], q1_ + dt * z[4], q2_ + dt * z[5], w0_ + dt * c0, w1_ + dt * c1, w2_ + dt * c2)
        d0, d1, d2 = field(*u)
        x = [
            q0_ + h6 * (w0_ + 2 * y[3] + 2 * z[3] + u[3]),
            q1_ + h6 * (w1_ + 2 * y[4] + 2 * z[4] + u[4]),
            q2_ + h6 * (w2_ + 2 * y[5] + 2 * z[5] + u[5]),
            w0_ + h6 * (a0 + 2 * b0 + 2 * c0 + d0),
            w1_ + h6 * (a1 + 2 * b1 + 2 * c1 + d1),
            w2_ + h6 * (a2 + 2 * b2 + 2 * c2 + d2),
        ]
    q, qd = np.stack(x[:3], 1), np.stack(x[3:], 1)
    return (q, qd, max_tau) if return_tau else (q, qd)


def _np_wrap(a):
    """controllers.wrap: pi - mod(pi - a, 2 pi), mod as jnp.remainder."""
    r = np.fmod(_PI - a, _TWO_PI)
    return _PI - np.where((r != 0) & (r < 0), r + _TWO_PI, r)


def _np_s_b(q20, v0, q2d, margin):
    """controllers.s_b (eqs. 45a-d) with margin, over the batch (q2d a scalar)."""
    q20, q2d = _np_wrap(q20), float(_np_wrap(np.float64(q2d)))
    edge = _HALF_PI if q2d >= 0 else -_HALF_PI
    same = (np.sign(q20 - edge) == np.sign(q2d - edge)) & (np.sign(q20) == np.sign(q2d))
    from_above = (q2d < _HALF_PI) if q2d >= 0 else (q2d < -_HALF_PI)
    toward = ((q20 > q2d) & (v0 < 0)) if from_above else ((q20 < q2d) & (v0 > 0))
    return same & toward & (np.abs(q20 - q2d) <= (1 - margin) * abs(edge - q2d))


def numpy_hybrid(q0, qd0, q_d=Q_D, P=P_BENCH, D=D_BENCH, dt=DT_BENCH, n_steps=15000, *, trig="libm", **ctrl) -> dict:
    """:func:`numba_hybrid` in NumPy over the batch: every joint and every controller variable
    a (B,) vector, the closed form unrolled (:func:`_np_pfl`), the switching logic as masks,
    ``u(t)`` evaluated for every row and selected where a row steers. Returns the same dict."""
    q0, qd0, q_d = _inputs(q0, qd0, q_d)
    P0, P1, D0, D1 = _gains(P, D)
    p = hybrid_params(**ctrl)
    cc = aap1_constants()
    N = cc[6]
    sincos = _np_sincos_engine if trig == "engine" else _np_sincos_libm
    qa0, qa1, q2d = q_d
    B = q0.shape[0]
    h2, h6, two_dt, end_tol = dt / 2, dt * _SIXTH, 2 * dt, 1e-6 * dt
    x0, x1, x2 = (np.array(q0[:, j]) for j in range(3))
    w0, w1, w2 = (np.array(qd0[:, j]) for j in range(3))
    mode = np.full(B, STAGE1)
    n_cycles = np.zeros(B, np.int64)
    t_c, T, A, t1, t_switch, t_conv = (np.full(B, np.nan) for _ in range(6))
    max_tau = np.zeros(B)
    bad = np.zeros(B, bool)
    # simulation._reach of links 0 and 1 at the start, plus a turn: how far it may grow in stage 1
    far0 = np.sqrt((x0 - qa0) * (x0 - qa0) + w0 * w0 / P0) + TURN_DIVERGED
    far1 = np.sqrt((x1 - qa1) * (x1 - qa1) + w1 * w1 / P1) + TURN_DIVERGED

    def accel(t, t_piece, x0, x1, w0, w1):
        v0 = -P0 * (x0 - qa0) - D0 * w0
        v1 = -P1 * (x1 - qa1) - D1 * w1
        s, sp = t - t_c, t_piece - t_c
        w = _FOUR_PI / T
        sg = np.where(sp < T / 2, 1.0, -1.0) * ((sp >= 0) & (sp < T))
        sn, cs = sincos(w * s)
        sA = sg * A
        u1 = sA * T * _INV_FOUR_PI * sn
        u2 = sA / (w * w) * (1 - cs)
        fb = p["link_m_feedback"] * (P1 * (qa1 + u2 - x1) + D1 * (u1 - w1))
        return v0, np.where(mode == STEER, sA * cs + fb, v1)

    def qdd_p(x1, x2, w0, w1, w2, v0, v1):
        return _np_pfl(cc[:6], x1, x2, w0, w1, w2, v0, v1, sincos)

    with np.errstate(invalid="ignore", divide="ignore"):
        for k in range(n_steps + 1):
            t = k * dt
            # -- simulation._state_events on the state at t
            bad |= ~(np.isfinite(x0) & np.isfinite(x1) & np.isfinite(x2))
            bad |= ~((np.abs(w0) < QD_DIVERGED) & (np.abs(w1) < QD_DIVERGED) & (np.abs(w2) < QD_DIVERGED))
            reach0 = np.sqrt((x0 - qa0) * (x0 - qa0) + w0 * w0 / P0)
            reach1 = np.sqrt((x1 - qa1) * (x1 - qa1) + w1 * w1 / P1)
            bad |= (mode == STAGE1) & (n_cycles == 0) & ~((reach0 <= far0) & (reach1 <= far1))
            sa = (np.abs(x0 - qa0) <= p["e1"]) & (np.abs(x1 - qa1) <= p["e1"])
            sa &= (np.abs(w0) <= p["e2"]) & (np.abs(w1) <= p["e2"])
            t1 = np.where(np.isnan(t1) & sa & ~bad, t, t1)
            inside = (np.abs(_np_wrap(x0 - qa0)) <= p["tol_q"]) & (np.abs(_np_wrap(x1 - qa1)) <= p["tol_q"])
            inside &= (np.abs(_np_wrap(x2 - q2d)) <= p["tol_q"]) & (np.abs(w0) <= p["tol_v"])
            inside &= (np.abs(w1) <= p["tol_v"]) & (np.abs(w2) <= p["tol_v"]) & ~bad
            t_conv = np.where(inside, np.where(np.isnan(t_conv), t, t_conv), np.nan)
            if k == n_steps:
                break
            # -- controllers.mode_events and apply_events (paper profile)
            e = _np_wrap(x2 - q2d)
            cycle_end = (mode == STEER) & (t - t_c >= T - end_tol)
            at_rest = (np.abs(e) <= p["stop_q"]) & (np.abs(w2) <= p["stop_v"])
            drifted = (mode == DONE) & ((np.abs(e) > p["tol_q"] / 2) | (np.abs(w2) > p["tol_v"] / 2))
            sb = _np_s_b(x2, w2, q2d, 0.0)
            switch = (mode == STAGE1) & sa & _np_s_b(x2, w2, q2d, p["sb_margin"])
            steer = switch | (cycle_end & ~at_rest & sb) | (drifted & sb)
            to_stage1 = (cycle_end & ~at_rest & ~sb) | (drifted & ~sb)
            q20 = _np_wrap(x2)
            Tn = two_dt * np.maximum(1.0, np.rint((1 - p["eta1"]) * _np_wrap(q2d - q20) / (w2 * two_dt)))
            An = _EIGHT_PI / (N * Tn) * np.sqrt((p["eta2"] - 1) * w2 / (Tn * sincos(2 * q20)[0]))
            T, A = np.where(steer, Tn, T), np.where(steer, np.minimum(An, p["A_max"]), A)
            t_c = np.where(steer, t, t_c)
            n_cycles += steer
            new_mode = np.where(steer, STEER, mode)
            new_mode = np.where(cycle_end & at_rest, DONE, np.where(to_stage1, STAGE1, new_mode))
            t_switch = np.where((mode == STAGE1) & (new_mode == STEER) & np.isnan(t_switch), t, t_switch)
            mode = new_mode
            # -- one RK4 step in the new mode (simulation._step)
            tm, te = t + h2, t + dt
            a0, a1 = accel(t, tm, x0, x1, w0, w1)
            a2, tau0, tau1 = _np_pfl(cc[:6], x1, x2, w0, w1, w2, a0, a1, sincos, torques=True)
            max_tau = np.where(bad, max_tau, np.maximum(max_tau, np.maximum(np.abs(tau0), np.abs(tau1))))
            y0, y1, y2 = x0 + h2 * w0, x1 + h2 * w1, x2 + h2 * w2
            yw0, yw1, yw2 = w0 + h2 * a0, w1 + h2 * a1, w2 + h2 * a2
            b0, b1 = accel(tm, tm, y0, y1, yw0, yw1)
            b2 = qdd_p(y1, y2, yw0, yw1, yw2, b0, b1)
            z0, z1, z2 = x0 + h2 * yw0, x1 + h2 * yw1, x2 + h2 * yw2
            zw0, zw1, zw2 = w0 + h2 * b0, w1 + h2 * b1, w2 + h2 * b2
            g0, g1 = accel(tm, tm, z0, z1, zw0, zw1)
            g2 = qdd_p(z1, z2, zw0, zw1, zw2, g0, g1)
            u0, u1, u2 = x0 + dt * zw0, x1 + dt * zw1, x2 + dt * zw2
            uw0, uw1, uw2 = w0 + dt * g0, w1 + dt * g1, w2 + dt * g2
            f0, f1 = accel(te, tm, u0, u1, uw0, uw1)
            f2 = qdd_p(u1, u2, uw0, uw1, uw2, f0, f1)
            new = (
                x0 + h6 * (w0 + 2 * yw0 + 2 * zw0 + uw0),
                x1 + h6 * (w1 + 2 * yw1 + 2 * zw1 + uw1),
                x2 + h6 * (w2 + 2 * yw2 + 2 * zw2 + uw2),
                w0 + h6 * (a0 + 2 * b0 + 2 * g0 + f0),
                w1 + h6 * (a1 + 2 * b1 + 2 * g1 + f1),
                w2 + h6 * (a2 + 2 * b2 + 2 * g2 + f2),
            )
            x0, x1, x2, w0, w1, w2 = (np.where(bad, old, n) for old, n in zip((x0, x1, x2, w0, w1, w2), new))
    status = np.select([bad, ~np.isnan(t_conv), np.isnan(t_switch), mode == STEER], [4, 0, 1, 3], default=2)
    return dict(
        q=np.stack([x0, x1, x2], 1),
        qd=np.stack([w0, w1, w2], 1),
        t1=t1,
        t_switch=t_switch,
        t_converged=t_conv,
        max_abs_tau=max_tau,
        n_cycles=n_cycles,
        mode=mode,
        status=status,
    )


# ---------------------------------------------------------------------------------------------
# 2.-3. Numba: prange over trajectories, scalar code inside
# ---------------------------------------------------------------------------------------------

_KERNELS: dict = {}


def _require_numba():
    if numba is None:
        raise ImportError("the Numba baselines need numba: pip install -e '.[bench]'")


def _kernels(trig: str):
    """The compiled (lazily, on first call) Numba kernels for ``trig``: (stage1, hybrid)."""
    _require_numba()
    if trig not in ("libm", "engine"):
        raise ValueError(f"trig must be 'libm' or 'engine', got {trig!r}")
    if trig not in _KERNELS:
        _KERNELS[trig] = _build(trig)
    return _KERNELS[trig]


def _build(trig: str):
    nj = numba.njit(fastmath=False, error_model="numpy")

    if trig == "engine":

        @nj
        def sincos(x):
            k = np.rint(x * _TWO_OVER_PI)  # jnp.round: half to even
            r = ((x - k * _PIO2_1) - k * _PIO2_2) - k * _PIO2_3
            z = r * r
            ps = _S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * _S6))))
            pc = _C1 + z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * _C6))))
            s = r + r * z * ps
            c = 1.0 - 0.5 * z + z * z * pc
            quad = k - 4.0 * math.floor(k * 0.25)
            if quad == 1 or quad == 3:
                s, c = c, s
            sin = -s if quad >= 2 else s
            cos = -c if (quad == 1 or quad == 2) else c
            return sin, cos
    else:

        @nj
        def sincos(x):
            return math.sin(x), math.cos(x)

    @nj
    def passive_row(c01, c02, c12, c22, q1, q2, w0, w1, w2, v0, v1):
        """qdd_p = -(M_pa v + H_p) / M_pp, and what the active torques need."""
        s1, k1 = sincos(q1)
        s2, k2 = sincos(q2)
        sp2 = s1 * k2 + k1 * s2
        cp2 = k1 * k2 - s1 * s2
        Ma01 = c01 * k1
        Ma02 = c02 * cp2
        Ma12 = c12 * (k1 * cp2 + s1 * sp2)
        T0 = w0 * w0
        a1 = w0 + w1
        T1 = a1 * a1
        a2 = a1 + w2
        T2 = a2 * a2
        Ha2 = c02 * sp2 * T0 + c12 * (sp2 * k1 - cp2 * s1) * T1
        M21 = Ma12 + c22
        M20 = Ma02 + M21
        qdd_p = -(M20 * v0 + M21 * v1 + Ha2) / c22
        return qdd_p, s1, k1, sp2, cp2, Ma01, Ma02, Ma12, T0, T1, T2, Ha2

    @nj
    def torques(c00, c11, c22, c01, c02, c12, q1, q2, w0, w1, w2, v0, v1):
        """``(qdd_p, tau0, tau1)`` of collocated PFL: all of M and H (model.mass_bias_terms)."""
        qdd_p, s1, k1, sp2, cp2, Ma01, Ma02, Ma12, T0, T1, T2, Ha2 = passive_row(
            c01, c02, c12, c22, q1, q2, w0, w1, w2, v0, v1
        )
        Ha0 = c01 * (-s1) * T1 + c02 * (-sp2) * T2
        Ha1 = c01 * s1 * T0 + c12 * (s1 * cp2 - k1 * sp2) * T2
        R01 = Ma01 + Ma02
        R00 = c00 + R01
        R11 = c11 + Ma12
        R10 = Ma01 + R11
        R21 = Ma12 + c22
        R20 = Ma02 + R21
        M01 = R10 + R20
        M00 = R00 + M01
        M11 = R11 + R21
        M10 = R01 + M11
        H1 = Ha1 + Ha2
        H0 = Ha0 + H1
        tau0 = M00 * v0 + M01 * v1 + R20 * qdd_p + H0
        tau1 = M10 * v0 + M11 * v1 + R21 * qdd_p + H1
        return qdd_p, tau0, tau1

    @numba.njit(parallel=True, fastmath=False, error_model="numpy")
    def stage1(q0, qd0, qa0, qa1, P0, P1, D0, D1, dt, n_steps, c01, c02, c12, c22, out_q, out_qd):
        h2 = dt / 2
        h6 = dt * _SIXTH
        for i in numba.prange(q0.shape[0]):
            x0, x1, x2 = q0[i, 0], q0[i, 1], q0[i, 2]
            w0, w1, w2 = qd0[i, 0], qd0[i, 1], qd0[i, 2]
            for _ in range(n_steps):
                a0 = -P0 * (x0 - qa0) - D0 * w0
                a1 = -P1 * (x1 - qa1) - D1 * w1
                a2 = passive_row(c01, c02, c12, c22, x1, x2, w0, w1, w2, a0, a1)[0]
                y0, y1, y2 = x0 + h2 * w0, x1 + h2 * w1, x2 + h2 * w2
                yw0, yw1, yw2 = w0 + h2 * a0, w1 + h2 * a1, w2 + h2 * a2
                b0 = -P0 * (y0 - qa0) - D0 * yw0
                b1 = -P1 * (y1 - qa1) - D1 * yw1
                b2 = passive_row(c01, c02, c12, c22, y1, y2, yw0, yw1, yw2, b0, b1)[0]
                z0, z1, z2 = x0 + h2 * yw0, x1 + h2 * yw1, x2 + h2 * yw2
                zw0, zw1, zw2 = w0 + h2 * b0, w1 + h2 * b1, w2 + h2 * b2
                e0 = -P0 * (z0 - qa0) - D0 * zw0
                e1 = -P1 * (z1 - qa1) - D1 * zw1
                e2 = passive_row(c01, c02, c12, c22, z1, z2, zw0, zw1, zw2, e0, e1)[0]
                u0, u1, u2 = x0 + dt * zw0, x1 + dt * zw1, x2 + dt * zw2
                uw0, uw1, uw2 = w0 + dt * e0, w1 + dt * e1, w2 + dt * e2
                f0 = -P0 * (u0 - qa0) - D0 * uw0
                f1 = -P1 * (u1 - qa1) - D1 * uw1
                f2 = passive_row(c01, c02, c12, c22, u1, u2, uw0, uw1, uw2, f0, f1)[0]
                x0 = x0 + h6 * (w0 + 2 * yw0 + 2 * zw0 + uw0)
                x1 = x1 + h6 * (w1 + 2 * yw1 + 2 * zw1 + uw1)
                x2 = x2 + h6 * (w2 + 2 * yw2 + 2 * zw2 + uw2)
                w0 = w0 + h6 * (a0 + 2 * b0 + 2 * e0 + f0)
                w1 = w1 + h6 * (a1 + 2 * b1 + 2 * e1 + f1)
                w2 = w2 + h6 * (a2 + 2 * b2 + 2 * e2 + f2)
            out_q[i, 0], out_q[i, 1], out_q[i, 2] = x0, x1, x2
            out_qd[i, 0], out_qd[i, 1], out_qd[i, 2] = w0, w1, w2

    @nj
    def wrap(a):
        """controllers.wrap: pi - mod(pi - a, 2 pi), mod as jnp.remainder."""
        x = _PI - a
        r = np.fmod(x, _TWO_PI)  # lax.rem
        if r != 0 and r < 0:
            r = r + _TWO_PI
        return _PI - r

    @nj
    def sign(x):
        if x > 0:
            return 1.0
        if x < 0:
            return -1.0
        if x == 0:
            return 0.0
        return math.nan

    @nj
    def s_b(q20, v0, q2d, margin):
        """controllers.s_b (eqs. 45a-d) with margin."""
        q20 = wrap(q20)
        q2d = wrap(q2d)
        upper = q2d >= 0
        edge = _HALF_PI if upper else -_HALF_PI
        same = (sign(q20 - edge) == sign(q2d - edge)) and (sign(q20) == sign(q2d))
        from_above = (q2d < _HALF_PI) if upper else (q2d < -_HALF_PI)
        if from_above:
            toward = (q20 > q2d) and (v0 < 0)
        else:
            toward = (q20 < q2d) and (v0 > 0)
        inside = abs(q20 - q2d) <= (1 - margin) * abs(edge - q2d)
        return same and toward and inside

    @nj
    def accel(mode, t, t_piece, t_c, T, A, x0, x1, w0, w1, qa0, qa1, P0, P1, D0, D1, lmf):
        """controllers.active_accel: (v0, v1)."""
        v0 = -P0 * (x0 - qa0) - D0 * w0
        v1 = -P1 * (x1 - qa1) - D1 * w1
        if mode == STEER:
            s = t - t_c
            sp = t_piece - t_c
            w = _FOUR_PI / T
            sg = (1.0 if sp < T / 2 else -1.0) * (1.0 if (sp >= 0 and sp < T) else 0.0)
            sn, cs = sincos(w * s)
            sA = sg * A
            u = sA * cs
            u1 = sA * T * _INV_FOUR_PI * sn  # sA / w * sn as XLA rewrites it (w = 4 pi / T)
            u2 = sA / (w * w) * (1 - cs)
            fb = lmf * (P1 * (qa1 + u2 - x1) + D1 * (u1 - w1))
            v1 = u + fb
        return v0, v1

    @nj
    def fmax(a, b):  # jnp.maximum: NaN propagates
        if a != a or a > b:
            return a
        return b

    @numba.njit(parallel=True, fastmath=False, error_model="numpy")
    def hybrid(
        q0,
        qd0,
        qa0,
        qa1,
        q2d,
        P0,
        P1,
        D0,
        D1,
        dt,
        n_steps,
        c00,
        c11,
        c22,
        c01,
        c02,
        c12,
        N,
        eta1,
        eta2,
        e1,
        e2,
        tol_q,
        tol_v,
        stop_q,
        stop_v,
        margin,
        A_max,
        lmf,
        out_q,
        out_qd,
        out_f,
        out_i,
    ):
        h2 = dt / 2
        h6 = dt * _SIXTH
        tq2 = tol_q / 2
        tv2 = tol_v / 2
        end_tol = 1e-6 * dt
        two_dt = 2 * dt
        for i in numba.prange(q0.shape[0]):
            x0, x1, x2 = q0[i, 0], q0[i, 1], q0[i, 2]
            w0, w1, w2 = qd0[i, 0], qd0[i, 1], qd0[i, 2]
            mode = STAGE1
            n_cycles = 0
            t_c = math.nan
            T = math.nan
            A = math.nan
            t1 = math.nan
            t_switch = math.nan
            t_conv = math.nan
            max_tau = 0.0
            bad = False
            far0 = math.sqrt((x0 - qa0) * (x0 - qa0) + w0 * w0 / P0) + TURN_DIVERGED
            far1 = math.sqrt((x1 - qa1) * (x1 - qa1) + w1 * w1 / P1) + TURN_DIVERGED
            for k in range(n_steps + 1):
                t = k * dt
                # -- simulation._state_events on the state at t
                if not bad:
                    bad = not (
                        math.isfinite(x0)
                        and math.isfinite(x1)
                        and math.isfinite(x2)
                        and abs(w0) < QD_DIVERGED
                        and abs(w1) < QD_DIVERGED
                        and abs(w2) < QD_DIVERGED
                        and not (
                            mode == STAGE1
                            and n_cycles == 0
                            and (
                                math.sqrt((x0 - qa0) * (x0 - qa0) + w0 * w0 / P0) > far0
                                or math.sqrt((x1 - qa1) * (x1 - qa1) + w1 * w1 / P1) > far1
                            )
                        )
                    )
                sa = abs(x0 - qa0) <= e1 and abs(x1 - qa1) <= e1 and abs(w0) <= e2 and abs(w1) <= e2
                if t1 != t1 and sa and not bad:
                    t1 = t
                inside = (
                    abs(wrap(x0 - qa0)) <= tol_q
                    and abs(wrap(x1 - qa1)) <= tol_q
                    and abs(wrap(x2 - q2d)) <= tol_q
                    and abs(w0) <= tol_v
                    and abs(w1) <= tol_v
                    and abs(w2) <= tol_v
                    and not bad
                )
                if inside:
                    if t_conv != t_conv:
                        t_conv = t
                else:
                    t_conv = math.nan
                if k == n_steps:  # simulation._final: the events of the final state only
                    break
                # -- controllers.mode_events and apply_events (paper profile: settled, approach, adapt off)
                e = wrap(x2 - q2d)
                cycle_end = mode == STEER and (t - t_c >= T - end_tol)
                at_rest = abs(e) <= stop_q and abs(w2) <= stop_v
                drifted = mode == DONE and (abs(e) > tq2 or abs(w2) > tv2)
                switch = mode == STAGE1 and sa and s_b(x2, w2, q2d, margin)
                steer = switch
                to_stage1 = False
                if cycle_end or drifted:
                    sb = s_b(x2, w2, q2d, 0.0)
                    steer = (cycle_end and not at_rest and sb) or (drifted and sb)
                    to_stage1 = (cycle_end and not at_rest and not sb) or (drifted and not sb)
                if steer:  # controllers.start_cycle: eq. 41 on the step grid, eq. 43
                    q20 = wrap(x2)
                    # eq. 41 over 2 dt, (a / v0) / (2 dt) as XLA rewrites it: a / (v0 (2 dt))
                    Tn = (1 - eta1) * wrap(q2d - q20) / (w2 * two_dt)
                    T = two_dt * fmax(1.0, np.rint(Tn))  # jnp.maximum: NaN propagates
                    A = _EIGHT_PI / (N * T) * math.sqrt((eta2 - 1) * w2 / (T * sincos(2 * q20)[0]))
                    if A > A_max:
                        A = A_max
                    t_c = t
                    n_cycles += 1
                    new_mode = STEER
                else:
                    new_mode = mode
                if cycle_end and at_rest:
                    new_mode = DONE
                elif to_stage1:
                    new_mode = STAGE1
                if mode == STAGE1 and new_mode == STEER and t_switch != t_switch:
                    t_switch = t
                mode = new_mode
                # -- one RK4 step of the closed loop in the new mode (simulation._step)
                tm = t + h2
                te = t + dt
                a0, a1 = accel(mode, t, tm, t_c, T, A, x0, x1, w0, w1, qa0, qa1, P0, P1, D0, D1, lmf)
                a2, tau0, tau1 = torques(c00, c11, c22, c01, c02, c12, x1, x2, w0, w1, w2, a0, a1)
                if bad:  # a diverged row is frozen
                    continue
                max_tau = fmax(max_tau, fmax(fmax(abs(tau0), abs(tau1)), 0.0))
                y0, y1, y2 = x0 + h2 * w0, x1 + h2 * w1, x2 + h2 * w2
                yw0, yw1, yw2 = w0 + h2 * a0, w1 + h2 * a1, w2 + h2 * a2
                b0, b1 = accel(mode, tm, tm, t_c, T, A, y0, y1, yw0, yw1, qa0, qa1, P0, P1, D0, D1, lmf)
                b2 = passive_row(c01, c02, c12, c22, y1, y2, yw0, yw1, yw2, b0, b1)[0]
                z0, z1, z2 = x0 + h2 * yw0, x1 + h2 * yw1, x2 + h2 * yw2
                zw0, zw1, zw2 = w0 + h2 * b0, w1 + h2 * b1, w2 + h2 * b2
                g0, g1 = accel(mode, tm, tm, t_c, T, A, z0, z1, zw0, zw1, qa0, qa1, P0, P1, D0, D1, lmf)
                g2 = passive_row(c01, c02, c12, c22, z1, z2, zw0, zw1, zw2, g0, g1)[0]
                u0, u1, u2 = x0 + dt * zw0, x1 + dt * zw1, x2 + dt * zw2
                uw0, uw1, uw2 = w0 + dt * g0, w1 + dt * g1, w2 + dt * g2
                f0, f1 = accel(mode, te, tm, t_c, T, A, u0, u1, uw0, uw1, qa0, qa1, P0, P1, D0, D1, lmf)
                f2 = passive_row(c01, c02, c12, c22, u1, u2, uw0, uw1, uw2, f0, f1)[0]
                x0 = x0 + h6 * (w0 + 2 * yw0 + 2 * zw0 + uw0)
                x1 = x1 + h6 * (w1 + 2 * yw1 + 2 * zw1 + uw1)
                x2 = x2 + h6 * (w2 + 2 * yw2 + 2 * zw2 + uw2)
                w0 = w0 + h6 * (a0 + 2 * b0 + 2 * g0 + f0)
                w1 = w1 + h6 * (a1 + 2 * b1 + 2 * g1 + f1)
                w2 = w2 + h6 * (a2 + 2 * b2 + 2 * g2 + f2)
            out_q[i, 0], out_q[i, 1], out_q[i, 2] = x0, x1, x2
            out_qd[i, 0], out_qd[i, 1], out_qd[i, 2] = w0, w1, w2
            out_f[i, 0], out_f[i, 1], out_f[i, 2], out_f[i, 3] = t1, t_switch, t_conv, max_tau
            # simulation.metrics' status
            if bad:
                status = 4
            elif t_conv == t_conv:
                status = 0
            elif t_switch != t_switch:
                status = 1
            elif mode == STEER:
                status = 3
            else:
                status = 2
            out_i[i, 0], out_i[i, 1], out_i[i, 2] = n_cycles, mode, status

    return stage1, hybrid


def numba_stage1(q0, qd0, q_d=Q_D, P=P_BENCH, D=D_BENCH, dt=DT_BENCH, n_steps=300, *, trig="libm"):
    """:func:`numpy_stage1` in Numba: ``@njit(parallel=True, fastmath=False)``, ``prange`` over
    trajectories, scalar code inside, the passive row of ``M`` and ``H`` only
    (``qdd_a = v``, ``qdd_p = -(M_pa v + H_p) / M_pp``). Returns the final ``(q, qd)``."""
    stage1, _ = _kernels(trig)
    q0, qd0, q_d = _inputs(q0, qd0, q_d)
    P0, P1, D0, D1 = _gains(P, D)
    c00, c11, c22, c01, c02, c12, _N = aap1_constants()
    out_q, out_qd = np.empty_like(q0), np.empty_like(q0)
    stage1(q0, qd0, q_d[0], q_d[1], P0, P1, D0, D1, float(dt), int(n_steps), c01, c02, c12, c22, out_q, out_qd)
    return out_q, out_qd


def numba_hybrid(q0, qd0, q_d=Q_D, P=P_BENCH, D=D_BENCH, dt=DT_BENCH, n_steps=15000, *, trig="libm", **ctrl) -> dict:
    """The full hybrid closed loop of the ``paper`` profile with :data:`HYBRID_OPTIONS`
    (``ctrl`` overrides, see :func:`hybrid_params`), as :func:`pmlum_jax.simulation.rollout`
    runs it, in Numba (``prange`` over trajectories, scalar code inside).

    Per step, on the state at ``t = k dt``: the events (divergence, t1, the tolerance box),
    then the switching logic of :func:`pmlum_jax.controllers.mode_events` (S_a, S_b with
    margin, a cycle start with T of eq. 41 rounded to an even number of steps and A of eq. 43,
    DONE at a cycle end at rest, the next cycle while S_b holds, else STAGE1; DONE's re-steer
    when the PL drifts more than half the tolerance), then one RK4 step in the new mode with
    u(t) of eq. 33 on the half-cycle of the step's midpoint and the link-m feedback; the
    torques are those of the step's first stage. Returns a dict of NumPy arrays: ``q``, ``qd``
    (B, 3), ``t1``, ``t_switch``, ``t_converged``, ``max_abs_tau``, ``n_cycles``, ``mode``,
    ``status`` (codes of :data:`STATUSES`).
    """
    _, hybrid = _kernels(trig)
    q0, qd0, q_d = _inputs(q0, qd0, q_d)
    P0, P1, D0, D1 = _gains(P, D)
    p = hybrid_params(**ctrl)
    c00, c11, c22, c01, c02, c12, N = aap1_constants()
    B = q0.shape[0]
    out_q, out_qd = np.empty_like(q0), np.empty_like(q0)
    out_f, out_i = np.empty((B, 4)), np.empty((B, 3), np.int64)
    hybrid(
        q0,
        qd0,
        q_d[0],
        q_d[1],
        q_d[2],
        P0,
        P1,
        D0,
        D1,
        float(dt),
        int(n_steps),
        c00,
        c11,
        c22,
        c01,
        c02,
        c12,
        N,
        p["eta1"],
        p["eta2"],
        p["e1"],
        p["e2"],
        p["tol_q"],
        p["tol_v"],
        p["stop_q"],
        p["stop_v"],
        p["sb_margin"],
        p["A_max"],
        p["link_m_feedback"],
        out_q,
        out_qd,
        out_f,
        out_i,
    )
    return dict(
        q=out_q,
        qd=out_qd,
        t1=out_f[:, 0],
        t_switch=out_f[:, 1],
        t_converged=out_f[:, 2],
        max_abs_tau=out_f[:, 3],
        n_cycles=out_i[:, 0],
        mode=out_i[:, 1],
        status=out_i[:, 2],
    )


# ---------------------------------------------------------------------------------------------
# 5. Timing
# ---------------------------------------------------------------------------------------------


def cpu_info() -> dict:
    """CPU model (``lscpu`` 'Model name'), cores, and whether avx2, fma, avx512f are present."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        m = re.search(r"^Model name:\s*(.+)$", out, re.M)
        model = m.group(1).strip() if m else model
        f = re.search(r"^Flags:\s*(.+)$", out, re.M)
        flags = set(f.group(1).split()) if f else flags
    except (OSError, subprocess.CalledProcessError):
        pass
    if not flags and os.path.exists("/proc/cpuinfo"):
        f = re.search(r"^flags\s*:\s*(.+)$", open("/proc/cpuinfo").read(), re.M)
        flags = set(f.group(1).split()) if f else flags
    return dict(cpu=model, cores=os.cpu_count(), **{k: k in flags for k in ("avx2", "fma", "avx512f")})


def _time(fn, repeats):
    runs = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t)
    return float(np.median(runs))


def measure(
    batch: int = 4096, n_steps: int = 1000, repeats: int = 5, *, trig="libm", numpy_steps: int | None = None
) -> dict:
    """Trajectory-steps per second of the baselines (median of ``repeats``; JIT time apart).

    The bench's start states (:func:`start_states`), AAP1, dt = 10 ms, float64.
    ``numpy_steps``: steps of the (slow) NumPy run (default ``n_steps // 10``, at least 10).
    Returns ``{impl: {"run_s", "rate", "jit_s"}, "machine": cpu_info(), "batch", "n_steps",
    "threads"}``; the Numba entries are absent without numba. Indicative only on a shared
    machine.
    """
    q0, qd0 = start_states(batch)
    out = dict(machine=cpu_info(), batch=batch, n_steps=n_steps, load_avg=os.getloadavg())
    ns = numpy_steps or max(10, n_steps // 10)
    for name, fn in (("numpy_stage1", numpy_stage1), ("numpy_hybrid", numpy_hybrid)):
        run_s = _time(lambda fn=fn: fn(q0, qd0, n_steps=ns, trig=trig), repeats)
        out[name] = dict(run_s=run_s, rate=batch * ns / run_s, jit_s=0.0, n_steps=ns)
    if numba is not None:
        out["threads"] = numba.config.NUMBA_NUM_THREADS
        for name, fn in (("numba_stage1", numba_stage1), ("numba_hybrid", numba_hybrid)):
            t = time.perf_counter()
            fn(q0[:2], qd0[:2], n_steps=2, trig=trig)  # compile
            jit_s = time.perf_counter() - t
            run_s = _time(lambda fn=fn: fn(q0, qd0, n_steps=n_steps, trig=trig), repeats)
            out[name] = dict(run_s=run_s, rate=batch * n_steps / run_s, jit_s=jit_s, n_steps=n_steps)
    return out


def main(argv=None):
    """``python -m analysis.baselines [--quick] [--out DIR]``: :func:`measure`, printed as JSON
    and, with ``--out``, written to ``DIR/baselines.json``; ``--quick``: batch 64, 50 steps, one
    repeat (a smoke test; the rates mean nothing)."""
    import json

    from ._common import out_dir, parser

    a = parser(__doc__).parse_args(argv)
    res = measure(64, 50, 1) if a.quick else measure()
    text = json.dumps(res, indent=1, default=str)
    print(text)
    if a.out:
        (out_dir(a) / "baselines.json").write_text(text + "\n")


if __name__ == "__main__":
    main()
