"""The closed loop of the two-stage controller, as a pure ``lax.scan`` over a batch.

A :class:`Scenario` holds everything a trajectory depends on as arrays, so a batch of
scenarios (a leading axis on every leaf) is a whole sweep for one compiled function. The
number of links (array shapes) and the number of steps are static and trigger a recompile
when changed. Metrics are accumulated in the scan carry, so a rollout without ``record``
stores nothing per step and its memory is flat in the horizon.

Each step works on the whole batch (:func:`_step`): the per-trajectory physics and control
are ``vmap``-ed, the mode update is computed only on the rows that have an event that step
(:func:`_on_event_lanes`), and work no row of the batch needs is skipped (:class:`Flags`).
Neither changes a row's arithmetic: a row gives the same bits alone (:func:`rollout`, a batch
of one), in any batch (:func:`rollout_batch`) and under ``jax.vmap`` of :func:`rollout`.
"""

from __future__ import annotations

from functools import partial, reduce
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import actuator, identify, loop, perturbation, plant
from . import controllers as C
from .errors import UserError
from .integrator import rk4_step
from .model import (
    Arm,
    coefficient_terms,
    endpoint,
    mass_and_bias,
    mass_bias_terms,
    relative_trig,
    solve_terms,
)
from .params import BY_NAME as CONTROL_NAMES
from .params import refuse_unknown, resolve
from .trig import sincos_parts

STATUSES = ("converged", "not_switched", "steering_failed", "timeout", "diverged")
QD_DIVERGED = 1e3  # |qd| [rad/s] beyond which a trajectory is declared diverged
TURN_DIVERGED = 2 * np.pi  # [rad] how far an active joint's reach (_reach) may grow before its first cycle


class Scenario(NamedTuple):
    """Inputs of one trajectory.

    arm: the plant. arm_ctrl: the controller's (nominal) model, or None when the controller
    knows the plant exactly (a static choice: then one evaluation of M and H serves both,
    about half the work per step). q0, qd0, q_d: initial angles,
    velocities and target angles, shape (n,). ctrl: :class:`ControlParams`. dist: constant
    disturbance torque per joint, shape (n,), applied from ``dist_t0`` on. dt: step [s].
    steer_start: 1 starts directly in stage 2 (the ideal PVP start) when S_b holds at t = 0.
    hw: the sensors, actuators, friction and pulses (:class:`~pmlum_jax.loop.Hardware`), or
    None (a static choice) for today's ideal, continuous loop.
    """

    arm: Arm
    arm_ctrl: Arm | None
    q0: jnp.ndarray
    qd0: jnp.ndarray
    q_d: jnp.ndarray
    ctrl: C.ControlParams
    dist: jnp.ndarray
    dist_t0: jnp.ndarray
    dt: jnp.ndarray
    steer_start: jnp.ndarray
    hw: loop.Hardware | None = None


class Carry(NamedTuple):
    q: jnp.ndarray
    qd: jnp.ndarray
    steer: C.SteerState
    t1: jnp.ndarray
    t_switch: jnp.ndarray
    t_first_entry: jnp.ndarray  # first entry into the tolerance box
    t_converged: jnp.ndarray  # start of the current stay in the box (NaN outside it)
    max_abs_tau: jnp.ndarray
    A_first: jnp.ndarray
    T_first: jnp.ndarray
    pl_cycle1: jnp.ndarray  # PL (angle, velocity) at the end of the first cycle
    diverged: jnp.ndarray
    d_hat: jnp.ndarray  # disturbance-observer estimate on the active joints (m,), N m, for the next step
    ident: identify.Identification  # the online identification's state (identify; its estimate is steer.coef)
    Mp_prev: jnp.ndarray  # the passive row of the controller's M at the previous step start (n,)
    hw: loop.HwState | None = None  # the sampled loop's state (scn.hw given)


def materialize(tree, token):
    """``tree`` unchanged, but computed once into buffers: a conditional that XLA keeps.

    XLA on CPU fuses every output with its whole dependency cone, recomputing shared
    intermediates in each output fusion; a control-flow boundary stops fusion, so what passes
    through it is computed once. ``token`` is 1 at run time but unknown to the compiler, so
    the conditional is not simplified away. ``token`` None: no barrier (small batches, where
    the extra kernels would cost more than they save).
    """
    if token is None:
        return tree
    return jax.lax.cond(token > 0, lambda x: x, lambda x: jax.tree.map(lambda a: a + a, x), tree)


class Flags(NamedTuple):
    """Batch-level facts of one step, each True if it holds for any trajectory of the batch
    (a device's shard, or a tile of it): work that no trajectory needs is skipped by a
    ``lax.cond``, whose branches give every trajectory the same result, so a row does not
    depend on its batch."""

    steering: jnp.ndarray  # some trajectory is in a cycle (u of eq. 33 is needed)
    disturbed: jnp.ndarray  # some trajectory has a disturbance or an observer estimate
    observing: jnp.ndarray  # some trajectory runs the disturbance observer (dob_tau > 0)
    identifying: object = False  # some trajectory identifies its inertia coefficients (identify) ...
    absorbing: object = False  # ... and this step ends an identification window (identify.WINDOW)
    # with a Hardware (scn.hw; else all False):
    continuous: object = False  # some trajectory evaluates its controller continuously (control_period 0)
    sampled: object = False  # some trajectory has a control update at this step
    rubbing: object = False  # some trajectory has joint friction
    pulsing: object = False  # some trajectory has torque pulses
    noisy: object = False  # some trajectory has torque noise
    lagging: object = False  # some trajectory's motors lag


def _dynamics(t, x, plan, scn: Scenario, st: C.SteerState, d_hat, token, flags: Flags, coef, hold=None, full=True):
    """Closed loop at one state: ``(qdd, tau_a, v, M_ctrl)``.

    ``v`` are the commanded active accelerations, ``tau_a`` the PFL torques that realise them
    on the controller's model minus the observer's estimate ``d_hat`` (§7.3), ``M_ctrl`` the
    controller's mass matrix (nested lists). ``full`` False: only ``qdd`` will be used (the
    RK4 stages after the first), so with the exact model only the passive row of ``M`` and
    ``H`` is computed, and all of ``M`` only in the branch that adds a disturbance.
    ``coef``: :func:`_coefficients` of the scenario; ``plan``: the cycle's input at ``t``
    (:func:`controllers.cycle_input`). With a :class:`~pmlum_jax.loop.Hardware`, ``hold`` is
    ``(cmd, tau_act, t0, pulses)``: the motors' torque is the command held since ``t0``
    (:func:`~pmlum_jax.actuator.lagged`), or for a continuous row the controller's, clipped;
    the plant adds its friction and the pulses.
    """
    q, qd = x
    barrier = partial(materialize, token=token)
    if scn.hw is not None:
        return _hw_dynamics(t, x, plan, scn, st, d_hat, barrier, flags, coef, hold)
    v = C.active_accel(scn.ctrl, st, q, qd, scn.q_d, plan, flags.steering)
    d = jnp.where(t >= scn.dist_t0, scn.dist, 0.0)
    n = q.shape[0]
    # the kernel polynomials once (after their shared range reduction, once), then the
    # orientations once: XLA would repeat each in the fusion of every output that needs it
    # (a sine and a cosine each, every M and H entry)
    v, parts = barrier((v, [sincos_parts(q[j], barrier) for j in range(1, n)]))
    trig = barrier(relative_trig(q, parts))
    M, H = mass_bias_terms(scn.arm, q, qd, trig, coef[0])
    if scn.arm_ctrl is None:
        # Exact model: one evaluation of M and H serves controller and plant. The PFL torque
        # gives the active joints exactly v; the disturbance less its estimate adds M^-1 (d - d_hat),
        # exactly 0 without either (then skipped).
        if full:
            M, H = barrier((M, H))
        else:
            M[-1], H[-1] = barrier((M[-1], H[-1]))
        M_ctrl = M
        tau_a, qdd_p = C.pfl(M, H, v)
        tau_a = [tau_a[i] - d_hat[i] for i in range(n - 1)]
        r = [d[i] - d_hat[i] for i in range(n - 1)] + [d[-1]]
        # the later stages have the passive row of M: the rest of it is computed for the solve only
        M_all = (lambda: M) if full else (lambda: mass_bias_terms(scn.arm, q, qd, trig, coef[0])[0][:-1] + [M[-1]])
        extra = C.when(flags.disturbed, lambda: barrier(solve_terms(M_all(), r)), [jnp.zeros_like(qdd_p)] * n)
        qdd = jnp.stack([v[i] + extra[i] for i in range(n - 1)] + [qdd_p + extra[-1]])
    else:
        M, H = barrier((M, H))
        M_ctrl, H_ctrl = barrier(mass_bias_terms(scn.arm_ctrl, q, qd, trig, coef[1]))
        tau_a, _ = C.pfl(M_ctrl, H_ctrl, v)
        tau_a = [tau_a[i] - d_hat[i] for i in range(n - 1)]
        rhs = barrier([tau_a[i] + d[i] - H[i] for i in range(n - 1)] + [d[-1] - H[-1]])
        qdd = jnp.stack(solve_terms(M, rhs))
    return barrier(qdd), tau_a, v, M_ctrl, trig


def _terms(arm, q, qd, coef, barrier):
    """``(trig, M, H)`` of ``arm`` at a state, each through the fusion ``barrier`` (the
    kernel polynomials, the orientations, then M and H), as :func:`_dynamics` computes them."""
    parts = barrier([sincos_parts(q[j], barrier) for j in range(1, q.shape[0])])
    trig = barrier(relative_trig(q, parts))
    return (trig, *barrier(mass_bias_terms(arm, q, qd, trig, coef)))


def _hw_dynamics(t, x, plan, scn: Scenario, st: C.SteerState, d_hat, barrier, flags: Flags, coef, hold):
    """:func:`_dynamics` of the loop with a :class:`~pmlum_jax.loop.Hardware`: the plant under
    the motors' torque (the held command through the lag, or for a continuous row the law at
    this state, clipped), its friction and the pulses; ``hold`` is ``(cmd, tau_act, t0,
    pulses)``. ``v`` and ``M_ctrl`` are the law's where a row of the batch is continuous
    (else zeros and the plant's M, unused)."""
    q, qd = x
    hw, n = scn.hw, q.shape[0]
    cmd, tau_act, t0, pulses = hold
    trig, M, H = _terms(scn.arm, q, qd, coef[0], barrier)

    def law():
        v = C.active_accel(scn.ctrl, st, q, qd, scn.q_d, plan, flags.steering)
        Mc, Hc = (M, H) if scn.arm_ctrl is None else barrier(mass_bias_terms(scn.arm_ctrl, q, qd, trig, coef[1]))
        tau = jnp.stack(C.pfl(Mc, Hc, v)[0]) - d_hat
        return jnp.clip(tau, -hw.actuator.tau_max, hw.actuator.tau_max), jnp.stack(v), Mc

    held = C.when(flags.lagging, lambda: actuator.lagged(hw.actuator, tau_act, cmd, t - t0), cmd)
    live, v, M_ctrl = barrier(C.when(flags.continuous, law, (held, jnp.zeros_like(held), M)))
    tau = jnp.where(hw.period == 0, live, held)
    zero = jnp.zeros_like(qd)
    f = C.when(flags.rubbing, lambda: plant.friction(hw.plant, qd), zero)
    p = C.when(flags.pulsing, lambda: perturbation.torque(pulses, t), zero)
    d = jnp.where(t >= scn.dist_t0, scn.dist, 0.0)
    rhs = barrier([tau[i] + d[i] - H[i] + p[i] - f[i] for i in range(n - 1)] + [d[-1] - H[-1] + p[-1] - f[-1]])
    qdd = jnp.stack(solve_terms(M, rhs))
    return barrier(qdd), [tau[i] for i in range(n - 1)], [v[i] for i in range(n - 1)], M_ctrl, trig


def _coefficients(scn: Scenario):
    """:func:`~pmlum_jax.model.coefficient_terms` of the plant and of the controller's model
    (None with the exact model); both None without :data:`HOIST_COEFFICIENTS`."""
    if not HOIST_COEFFICIENTS:
        return None, None
    return coefficient_terms(scn.arm), None if scn.arm_ctrl is None else coefficient_terms(scn.arm_ctrl)


def _model_coef(scn: Scenario, coef):
    """The controller's coefficients in ``coef`` (:func:`_coefficients`): the plant's with
    the exact model, else the model's (computed here if not hoisted)."""
    if scn.arm_ctrl is None:
        return coef[0]
    return coefficient_terms(scn.arm_ctrl) if coef[1] is None else coef[1]


def _vector_field(t, x, *args):
    return x[1], _dynamics(t, x, *args, full=False)[0]


def controller_arm(scn: Scenario) -> Arm:
    """The model the controller uses: ``arm_ctrl``, or the plant itself when it is None."""
    return scn.arm if scn.arm_ctrl is None else scn.arm_ctrl


def _reach(scn: Scenario, q, qd):
    """How far from its target eq. 16 can take each active joint from the state ``(q, qd)``,
    ``sqrt(e^2 + qd^2 / P)``, shape (m,): on its linear loop ``(P e^2 + e'^2)' = -2 D e'^2``,
    so the reach never grows (docs/method.md §3)."""
    e, v = q[:-1] - scn.q_d[:-1], qd[:-1]
    return jnp.sqrt(e * e + v * v / scn.ctrl.P)


def _is_bad(scn: Scenario, c: "Carry"):
    """Diverged: flagged before, a non-finite state, ``|qd| >= QD_DIVERGED``, or, while
    eq. 16 alone has acted (stage 1 before any cycle), an active joint whose :func:`_reach`
    has grown by more than ``TURN_DIVERGED`` since the start (the loop has lost it)."""
    st = c.steer
    held = (st.mode == C.STAGE1) & (st.n_cycles == 0) & (st.n_approach == 0)
    lost = held & ~C.every(_reach(scn, c.q, c.qd) <= _reach(scn, scn.q0, scn.qd0) + TURN_DIVERGED)
    return c.diverged | lost | ~(C.every(jnp.isfinite(c.q)) & C.every(jnp.abs(c.qd) < QD_DIVERGED))


def _at_target(scn: Scenario, q, qd):
    """Every joint within ``tol_q`` of its target (angles wrapped) and slower than ``tol_v``."""
    cp = scn.ctrl
    return C.every(jnp.abs(C.wrap(q - scn.q_d)) <= cp.tol_q) & C.every(jnp.abs(qd) <= cp.tol_v)


def _first(t_old, cond, t):
    return jnp.where(jnp.isnan(t_old) & cond, t, t_old)


def _state_events(scn: Scenario, c: "Carry", t, barrier=None) -> "Carry":
    """``c`` with the events of its state at time ``t``: divergence, t1, entry into and
    exit from the tolerance box (``t_converged`` is the start of the current stay).
    ``barrier``: a function the tests that several of them share pass through (the batched
    step's fusion barrier; the result is the same)."""
    bad = _is_bad(scn, c)
    inside = _at_target(scn, c.q, c.qd) & ~bad
    if barrier is not None:
        bad, inside = barrier((bad, inside))
    return c._replace(
        diverged=bad,
        t1=_first(c.t1, C.s_a(scn.ctrl, c.q, c.qd, scn.q_d) & ~bad, t),
        t_first_entry=_first(c.t_first_entry, inside, t),
        t_converged=jnp.where(inside, _first(c.t_converged, inside, t), jnp.nan),
    )


def _init(scn: Scenario) -> Carry:
    nan = jnp.full_like(scn.dt, jnp.nan)
    zero_i = jnp.zeros((), jnp.int32)
    coef, ident = identify.init(coefficient_terms(controller_arm(scn)), scn.q0, scn.qd0)
    st = C.SteerState(zero_i, nan, nan, nan, zero_i, zero_i, nan, nan, jnp.ones_like(scn.dt), coef)
    q20, v0, q2d = scn.q0[-1], scn.qd0[-1], scn.q_d[-1]
    steer = (scn.steer_start > 0) & C.s_b(q20, v0, q2d)
    # Rows that do not start steering get a start inside S_b (near q2d, moving towards it) in
    # the unselected branch, so that its period and amplitude stay finite: otherwise their
    # inf and NaN (v0 = 0, say) reach the gradients through the select. Selected values are as before.
    one = jnp.ones_like(v0)  # typed: Python constants would make the select float64
    side = jnp.where(jnp.sin(2 * q2d) > 0, -one, one)
    safe = 0.01 * side
    started = C.start_cycle(
        controller_arm(scn),
        scn.ctrl,
        st,
        jnp.zeros_like(scn.dt),
        jnp.where(steer, q20, q2d - safe),
        jnp.where(steer, v0, safe),
        q2d,
        scn.dt,
    )
    st = C.SteerState(*(jnp.where(steer, a, b) for a, b in zip(started, st)))
    t_sw = jnp.where(steer, 0.0, nan)
    m = scn.q0.shape[0] - 1
    return Carry(
        scn.q0,
        scn.qd0,
        st,
        nan,
        t_sw,
        nan,
        nan,
        jnp.zeros_like(scn.dt),
        st.A,
        st.T,
        jnp.full(2, nan, scn.dt.dtype),
        jnp.zeros((), bool),
        jnp.zeros(m, scn.dt.dtype),
        ident,
        mass_and_bias(controller_arm(scn), scn.q0, scn.qd0)[0][-1],
        None if scn.hw is None else loop.init_state(scn.hw, scn.q0, scn.qd0),
    )


# Trace-time settings of the batch-level step (a re-trace, e.g. after jax.clear_caches(), applies
# a change); they change the work done, never a result. EVENT_LANES: per tile, the rows whose
# mode update is computed apart (:func:`_on_event_lanes`; 0: every row, every step). BATCH_FLAGS
# False: no work is skipped by the :class:`Flags` (every row does all of it, as alone in a batch
# that needs everything).
# DEVICE_ROWS: on CPU, the most rows a device advances at once; a larger share runs as equal
# tiles one after the other (:func:`_run_tiles`), as XLA's step slows down once its buffers
# outgrow the caches (0: the whole share at once; GPUs always take their whole share,
# :func:`device_rows`).
EVENT_LANES = 16
BATCH_FLAGS = True
DEVICE_ROWS = 512
# APPROACH_LANES: per tile, the rows on which the approach test (controllers.approach_push) is
# computed apart, those that ask for it, as the mode update's are (0: on every row of a batch
# where some row has approach on). LANE_BARRIERS: the gathered lanes of _on_event_lanes pass
# fusion barriers (False: none, and XLA computes the update on every lane again, in the gathers
# that put the lanes back).
# HOIST_COEFFICIENTS: the mass-matrix coefficients of the arms (model.coefficient_terms) are
# computed once per rollout, outside the loop (False: in every evaluation of M and H, by
# model.mass_bias_terms).
APPROACH_LANES = 16
LANE_BARRIERS = True
HOIST_COEFFICIENTS = True


def _any(x):
    """The batch-level flag "``x`` holds for some row", or True without :data:`BATCH_FLAGS`."""
    return jnp.any(x) if BATCH_FLAGS else True


def _on_event_lanes(f, mask, keep, *args, token=None, lanes=None):
    """``vmap(f)(*args)`` for a function that gives ``keep`` wherever ``mask`` is False,
    computed on the ``mask`` lanes only.

    At most :data:`EVENT_LANES` of them are gathered, updated and put back; with none
    nothing is computed, with more every lane is (a ``lax.switch``; a batch no larger than
    that capacity, a single run say, is computed whole or not at all). A row's bits are the
    same either way: the same arithmetic runs on it. Gathers only, no scatter or sort: XLA
    on CPU then compiles a whole rollout loop as one function (:mod:`pmlum_jax.host`).
    ``lanes``: the capacity (default :data:`EVENT_LANES`).
    ``token``: that of :func:`materialize`; the lane indices and the updated lanes pass its
    barrier, else XLA fuses ``f`` into the gathers that put the lanes back and computes it
    on every lane (and the binary search of the indices into every gather).
    """
    B = mask.shape[0]
    K = min(EVENT_LANES if lanes is None else lanes, B)
    if K == 0:
        return jax.vmap(f)(*args)
    count = jnp.sum(mask)
    if K == B:  # the lanes would be the whole batch (a single run): no gathers, one copy of f
        return jax.lax.cond(count > 0, lambda: jax.vmap(f)(*args), lambda: keep)

    def few():
        rank = jnp.cumsum(mask, dtype=jnp.int32)  # event lane b is the rank[b]-th one
        idx = jnp.searchsorted(rank, jnp.arange(1, K + 1, dtype=jnp.int32), method="scan_unrolled")  # B: none
        barrier = partial(materialize, token=token if LANE_BARRIERS else None)
        rank, idx = barrier((rank, idx))
        out = barrier(jax.vmap(f)(*jax.tree.map(lambda a: jnp.take(a, idx, axis=0, mode="clip"), args)))
        back = lambda k, o: jnp.where(  # noqa: E731
            mask.reshape((B,) + (1,) * (k.ndim - 1)), jnp.take(o, rank - 1, axis=0, mode="clip"), k
        )
        return jax.tree.map(back, keep, out)

    return jax.lax.switch((count > 0).astype(jnp.int32) + (count > K), [lambda: keep, few, lambda: jax.vmap(f)(*args)])


def _observe(scn: Scenario, st: C.SteerState, d_hat, M_ctrl, qd_a0, v0, new: Carry):
    """The observer's estimate after a step run in mode ``st`` from active velocities
    ``qd_a0`` with commanded accelerations ``v0`` (and the controller's mass matrix
    ``M_ctrl``) to the state of ``new``: it compares the change of velocity with what the
    law asked for (:func:`controllers.observer_update`). It learns only on a step run with
    the links held (STAGE1, DONE), where the law is eq. 16 on every active link: the
    steering input is not evaluated at the step end (the result is the same)."""
    m = qd_a0.shape[0]
    v_end = C.active_accel(scn.ctrl, st, new.q, new.qd, scn.q_d)
    S = C.schur_active(M_ctrl)
    return C.observer_update(scn.ctrl, st, d_hat, S, qd_a0, new.qd[:m], jnp.stack(v0), jnp.stack(v_end), scn.dt)


def _identify(scn: Scenario, st: C.SteerState, old: Carry, new: Carry, trig, tau, flags: Flags, barrier):
    """``(coef, ident)`` after the step from ``old`` (its orientations ``trig``, as the
    dynamics computed them) to ``new`` under the applied torques ``tau``: the step added to
    the identification's window and, at a window's end, the estimate updated
    (:mod:`~pmlum_jax.identify`) and used where ``identify`` is on and the controller sees
    the true state and knows the torque it applies (a continuous row: a sampled one keeps
    its model, docs/method.md §7.10). Only the window passes the per-step conditional:
    carrying the rest through it would copy it at every step. With the exact model
    (``arm_ctrl`` None) there is nothing to identify: :func:`_run` switches it off."""
    cp = scn.ctrl

    def accumulate():  # the passive joint's friction the controller assumes (pl_coulomb, §7.8) as its torque
        friction = cp.pl_coulomb * jnp.tanh(old.qd[-1] / cp.pl_coulomb_v)
        return identify.accumulate(old.ident.window, trig, old.qd, tau.at[-1].set(-friction), scn.dt)

    win = C.when(flags.identifying, accumulate, old.ident.window)
    ident = old.ident._replace(window=win)
    usable, ident = C.when(
        flags.absorbing, lambda: identify.absorb(ident, new.q, new.qd, scn.dt, barrier), (jnp.zeros((), bool), ident)
    )
    on = usable & (cp.identify > 0)
    if scn.hw is not None:
        on = on & (scn.hw.period == 0)
    return jnp.where(on, ident.estimate, st.coef), ident


def _controller_coef(scn: Scenario, st: C.SteerState, coef, flags: Flags):
    """``coef`` (plant, controller) with the controller's coefficients those identified in
    ``st`` where ``identify`` is on (§7.10); unchanged with the exact model."""
    if scn.arm_ctrl is None:
        return coef
    model = _model_coef(scn, coef)
    n = len(model)

    def identified():
        c = identify.coefficients(st.coef, n)
        return [[jnp.where(scn.ctrl.identify > 0, c[i][j], model[i][j]) for j in range(n)] for i in range(n)]

    return coef[0], C.when(flags.identifying, identified, model)


def _step(scn: Scenario, coef, record: bool, token, c: Carry, k):
    """One step of the whole batch (a leading axis on every leaf of ``scn`` and ``c``).

    Events and metrics on the state at ``t = k dt``, the mode update (computed on the few
    trajectories with an event, :func:`_on_event_lanes`), then one RK4 step (:func:`_advance`).
    Work that no trajectory of the batch needs is skipped (:class:`Flags`).
    """
    t = k * scn.dt
    cp, arm = scn.ctrl, controller_arm(scn)
    barrier = partial(materialize, token=token)
    q_c, qd_c = c.q, c.qd  # what the controller sees: the true state, or the sensors' (scn.hw)
    if scn.hw is not None:
        est = scn.hw.estimator
        remedies = (_any(est.observer_bw > 0), _any(est.predict_delay > 0))
        sense = partial(loop.sense, noise=tuple(map(_any, loop.noisy(scn.hw)[:2])), remedies=remedies, barrier=barrier)
        c = c._replace(hw=jax.vmap(sense, (0, 0, 0, 0, None, 0))(scn.hw, c.hw, c.q, c.qd, k, scn.dt))
        q_c, qd_c = c.hw.view_q, c.hw.view_qd
    ev = jax.vmap(partial(_state_events, barrier=barrier))(scn, c, t)
    approaching = False if APPROACH_LANES else _any(cp.approach > 0)
    events = jax.vmap(partial(C.mode_events, barrier=barrier), (0,) * 9 + (None,))(
        arm, cp, c.steer, t, q_c, qd_c, scn.q_d, scn.dt, c.Mp_prev, approaching
    )
    if scn.hw is not None:  # the controller decides at its updates only
        now = jax.vmap(loop.tick, (0, None))(scn.hw, k)
        events = C.only_where(events, now)
    if APPROACH_LANES:  # the approach test on the rows that ask for it only
        no_push = (jnp.zeros_like(events.ask), jnp.zeros_like(events.v))
        push, dv = _on_event_lanes(
            partial(C.approach_push, barrier=barrier),
            events.ask,
            no_push,
            cp,
            events.q2,
            events.v,
            scn.q_d[:, -1],
            events.sb,
            events.a_f,
            token=token,
            lanes=APPROACH_LANES,
        )
        events = C.decide_approach(events, push, dv)
    st = _on_event_lanes(
        C.apply_events, C.any_event(events), c.steer, arm, cp, c.steer, t, scn.q_d[:, -1], scn.dt, events, token=token
    )
    flags = Flags(
        steering=_any(C.cycling(st.mode)),
        disturbed=_any(scn.dist != 0) | _any(c.d_hat != 0),
        observing=_any(cp.dob_tau > 0),
        identifying=_any(cp.identify > 0),
        absorbing=_any(cp.identify > 0) & ((k + 1) % identify.WINDOW == 0),
    )
    if scn.hw is not None:
        hw = scn.hw
        flags = flags._replace(
            continuous=_any(hw.period == 0),
            sampled=_any(now & (hw.period > 0)),
            rubbing=_any(hw.plant.viscous != 0) | _any(hw.plant.coulomb != 0),
            pulsing=_any((hw.pulses.pulses > 0) & jnp.any(hw.pulses.pulse_amp != 0, axis=-1)),
            noisy=_any(loop.noisy(hw)[2]),
            lagging=_any(hw.actuator.lag > 0),
        )
    return jax.vmap(partial(_advance, record=record, token=token), (0, 0, 0, 0, None, None, 0))(
        scn, c, ev, st, k, flags, coef
    )


def _advance(scn: Scenario, c: Carry, ev: Carry, st: C.SteerState, k, flags: Flags, coef, *, record, token):
    """One trajectory: metrics of the step and one RK4 step in the new mode ``st``.

    Everything but the new ``(q, qd)`` depends only on the state at the start of the step:
    XLA on CPU recomputes a shared subexpression in every output fusion that needs it, so
    keeping the RK4 graph out of the event and metric outputs roughly halves the step cost.
    """
    dt = scn.dt
    t = k * dt
    m = scn.q0.shape[0] - 1
    finish = _book(scn, c, ev, st, t)
    coef = _controller_coef(scn, st, coef, flags)
    # the cycle's input at the three stage times, once (every stage selects the half-cycle by the midpoint)
    t_mid = t + dt / 2
    zero = jnp.zeros_like(t)
    barrier = partial(materialize, token=token)
    plans = C.when(
        flags.steering,
        lambda: barrier(C.cycle_input(st, (t, t_mid, t + dt), t_mid, barrier, scn.ctrl.saw_Tf)),
        ((zero, zero, zero),) * 3,
    )
    hold = None
    if scn.hw is not None:  # the sampled controller's update, on its view of the state
        h, d_sampled, Mp_sampled = _update(scn, c, st, plans[0], k, coef, flags, barrier)
        hold = (h.cmd, c.hw.tau_act, t, scn.hw.drawn)
    # the first RK4 stage is the state at the step start: it also gives the applied torque
    qdd, tau_a, v, M_ctrl, trig = _dynamics(t, (c.q, c.qd), plans[0], scn, st, c.d_hat, token, flags, coef, hold)
    tau = jnp.stack(tau_a + [jnp.zeros_like(tau_a[0])])
    q, qd = rk4_step(
        _vector_field, t, (c.q, c.qd), dt, scn, st, c.d_hat, token, flags, coef, hold, k1=(c.qd, qdd), inputs=plans
    )
    new = finish((q, qd), tau_a, M_ctrl[-1])
    observing = flags.observing if scn.hw is None else flags.observing & flags.continuous
    new = new._replace(d_hat=C.when(observing, lambda: _observe(scn, st, c.d_hat, M_ctrl, c.qd[:m], v, new), c.d_hat))
    coef_id, ident = _identify(scn, st, c, new, trig, tau, flags, barrier)
    new = new._replace(steer=new.steer._replace(coef=coef_id), ident=ident)
    if scn.hw is not None:  # a sampled row keeps what its update decided
        sampled = scn.hw.period > 0
        new = new._replace(
            d_hat=jnp.where(sampled, d_sampled, new.d_hat),
            Mp_prev=jnp.where(sampled, Mp_sampled, new.Mp_prev),
            hw=h._replace(
                tau_act=C.when(flags.lagging, lambda: actuator.lagged(scn.hw.actuator, h.tau_act, h.cmd, dt), h.cmd)
            ),
        )
    out = (new.q, new.qd, tau, st.mode, st.n_cycles + st.n_approach) if record else None
    return new, out


def _update(scn: Scenario, c: Carry, st: C.SteerState, plan, k, coef, flags: Flags, barrier):
    """A sampled row's control update at step ``k`` (its result held where it has none):
    the observer learns from its view's change over the period (§7.3, with the held
    accelerations), then the law (eq. 16 or the cycle's input, PFL on the controller's
    model at the view, less the estimate) through the actuators' noise and limit.
    Returns the loop state with the new command and the accelerations it asks for (pushed
    into ``a_buf``), the estimate and the M row of the view."""
    hw, h, cp = scn.hw, c.hw, scn.ctrl
    m = scn.q0.shape[0] - 1
    now = loop.tick(hw, k) & (hw.period > 0)

    def update():
        _, M, H = _terms(controller_arm(scn), h.view_q, h.view_qd, _model_coef(scn, coef), barrier)
        v = C.active_accel(cp, st, h.view_q, h.view_qd, scn.q_d, plan)
        period = jnp.maximum(hw.period, 1) * scn.dt
        S = C.schur_active(M)
        held = h.a_buf[0, :m]  # the active accelerations held since the last update
        observed = C.observer_update(cp, st, c.d_hat, S, h.qd_prev, h.view_qd[:m], held, held, period)
        d_hat = jnp.where(k > 0, observed, c.d_hat)  # kept only at an update (below)
        xi = loop.draws(hw, k, 2 * m + 2, m, flags.noisy)
        tau_a, qdd_p = C.pfl(M, H, v)
        cmd = actuator.command(hw.actuator, jnp.stack(tau_a) - d_hat, xi)
        return cmd, jnp.stack(v + [qdd_p]), d_hat, jnp.stack(M[-1])

    cmd, a, d_hat, Mp = C.when(flags.sampled, update, (h.cmd, h.a_buf[0], c.d_hat, c.Mp_prev))

    a_buf = jnp.concatenate([a[None], h.a_buf[:-1]])
    keep = {"cmd": cmd, "qd_prev": h.view_qd[:m], "a_buf": a_buf}
    h = h._replace(**{f: jnp.where(now, x, getattr(h, f)) for f, x in keep.items()})
    return h, jnp.where(now, d_hat, c.d_hat), jnp.where(now, Mp, c.Mp_prev)


def _book(scn: Scenario, c: Carry, ev: Carry, st: C.SteerState, t):
    """The step's metrics from ``c`` in mode ``st`` on top of ``ev`` (those of the state at
    its start): ``finish(x, tau_a, Mp)`` gives the carry after the step to the state ``x``
    with the applied active torques ``tau_a`` and the passive row ``Mp`` of the controller's
    M (lists). What needs only the step's start is computed (traced) here, first."""
    dt = scn.dt
    bad = ev.diverged
    switched = (c.steer.mode == C.STAGE1) & (st.mode == C.STEER)
    # End of the first cycle: the PL coasts (u = 0) for the part of the step past T.
    late = t - c.steer.t_c - c.steer.T
    first_end = (c.steer.mode == C.STEER) & (c.steer.n_cycles == 1) & (late >= -1e-6 * dt)
    pl_end = jnp.stack([c.q[-1] - c.qd[-1] * late, c.qd[-1]])

    def finish(x, tau_a, Mp) -> Carry:
        return ev._replace(
            q=jnp.where(bad, c.q, x[0]),
            qd=jnp.where(bad, c.qd, x[1]),
            steer=st,  # a diverged row is frozen
            t_switch=_first(c.t_switch, switched, t),
            max_abs_tau=jnp.maximum(
                c.max_abs_tau, jnp.where(bad, 0.0, reduce(jnp.maximum, [jnp.abs(a) for a in tau_a]))
            ),
            A_first=jnp.where(jnp.isnan(c.A_first) & switched, st.A, c.A_first),
            T_first=jnp.where(jnp.isnan(c.T_first) & switched, st.T, c.T_first),
            pl_cycle1=jnp.where(jnp.isnan(c.pl_cycle1[0]) & first_end, pl_end, c.pl_cycle1),
            Mp_prev=jnp.stack(Mp),
        )

    return finish


def _final(scn: Scenario, c: Carry, n_steps: int) -> Carry:
    """Apply the event checks of :func:`_step` to the final state (at ``t = n_steps dt``)."""
    return _state_events(scn, c, n_steps * scn.dt)


def metrics(scn: Scenario, c: Carry) -> dict:
    """Per-trajectory metrics from the final carry (all arrays; vmappable).

    status: converged (every joint inside the tolerance box at every step from
    ``t_converged`` to the horizon), not_switched (never reached S_1), timeout (still
    steering at the end), steering_failed (switched, but not in the box at the end and not
    steering), diverged (a non-finite state, ``|qd| >= 1e3`` rad/s, or, in stage 1 before
    any cycle, an active joint whose reach under eq. 16 has grown by a turn (:func:`_is_bad`):
    a loop that pumps energy in, which a coarse dt may hold below 1e3 rad/s, docs/method.md
    §3; the row is frozen at its state when flagged).
    ``t_converged`` is the start of the final, uninterrupted stay in the box (NaN unless
    converged); ``t_first_entry`` the first entry, which may be followed by an exit.
    """
    err = C.wrap(c.q - scn.q_d)
    target_xy = endpoint(controller_arm(scn), scn.q_d)
    dx, dy = endpoint(scn.arm, c.q) - target_xy
    ep_err = jnp.sqrt(dx * dx + dy * dy)
    status = jnp.select(
        [c.diverged, ~jnp.isnan(c.t_converged), jnp.isnan(c.t_switch), c.steer.mode == C.STEER], [4, 0, 1, 3], default=2
    )
    return dict(
        t1=c.t1,
        t_switch=c.t_switch,
        n_cycles=c.steer.n_cycles,
        n_approach=c.steer.n_approach,
        t_first_entry=c.t_first_entry,
        t_converged=c.t_converged,
        final_q_error=jnp.abs(err),
        final_endpoint_error=ep_err,
        max_abs_tau=c.max_abs_tau,
        A_first=c.A_first,
        T_first=c.T_first,
        q_pl_cycle1=c.pl_cycle1[0],
        v_pl_cycle1=c.pl_cycle1[1],
        status=status,
    )


def _run(scn: Scenario, n_steps: int, record: bool, token):
    """:func:`rollout` of a batch (leading axis on every leaf): one ``lax.scan`` of :func:`_step`."""
    coef = jax.vmap(_coefficients)(scn)  # once per row, outside the loop
    if scn.arm_ctrl is None:  # the exact model: nothing to identify (§7.10), the model's N and b2 as they are
        scn = scn._replace(ctrl=scn.ctrl._replace(identify=jnp.zeros_like(scn.ctrl.identify)))
    if scn.hw is not None:  # the pulses too
        scn = scn._replace(hw=jax.vmap(partial(loop.prepare, n=scn.q0.shape[-1]))(scn.hw))
    c, traj = jax.lax.scan(partial(_step, scn, coef, record, token), jax.vmap(_init)(scn), jnp.arange(n_steps))
    met = jax.vmap(lambda s, c: metrics(s, _final(s, c, n_steps)))(scn, c)
    return met, (jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), traj) if record else None)


def _pad_rows(tree, pad: int):
    """``tree`` with its last row repeated ``pad`` more times (leading axis of every leaf)."""
    return jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]), tree) if pad else tree


def device_rows(platform: str) -> int:
    """The most rows a device of ``platform`` advances at once (0: all of its share)."""
    return DEVICE_ROWS if platform == "cpu" else 0


def tiling(batch: int, rows: int) -> tuple[int, int]:
    """``(tiles, rows per tile)`` of :func:`_run_tiles`: the fewest equal tiles of at most
    ``rows`` rows (``rows`` 0: one tile)."""
    n = max(1, -(-batch // rows)) if rows else 1
    return n, -(-batch // n)


def _run_tiles(scn: Scenario, n_steps: int, record: bool, token, rows: int):
    """:func:`_run` of a batch in the tiles of :func:`tiling`, one after the other (a
    ``lax.map``; the last row repeated to fill them)."""
    B = jax.tree.leaves(scn)[0].shape[0]
    n, size = tiling(B, rows)
    if n == 1:
        return _run(scn, n_steps, record, token)
    tiles = jax.tree.map(lambda x: x.reshape((n, size) + x.shape[1:]), _pad_rows(scn, n * size - B))
    out = jax.lax.map(lambda tile: _run(tile, n_steps, record, token), tiles)
    return jax.tree.map(lambda x: x.reshape((n * size,) + x.shape[2:])[:B], out)


@partial(jax.jit, static_argnames=("n_steps", "record"))
def rollout(scn: Scenario, n_steps: int, record: bool = False, token=None):
    """Run ``n_steps`` steps of the hybrid closed loop; returns ``(metrics, trajectory)``.

    ``trajectory`` is ``None`` unless ``record``; else ``(q, qd, tau, mode, cycle)`` per
    step: the state after the step, and the torque, mode and number of cycles (steering and
    approach) started so far, applied during it. ``token``: a run-time
    int32 1 that switches on the fusion barriers of :func:`materialize` (``None``: none; the
    arithmetic, and so the result, is the same either way). Batch with
    :func:`rollout_batch`: a single trajectory runs as a batch of one, on the same code.
    """
    return jax.tree.map(lambda x: x[0], _run(jax.tree.map(lambda x: x[None], scn), n_steps, record, token))


def rollout_batch(scn: Scenario, n_steps: int, record: bool = False, devices=None):
    """:func:`rollout` of a batch (leading axis on every leaf), on every device.

    The batch is padded to a multiple of the device count (repeating its last row), split
    across ``devices`` (default ``jax.devices()``: every core with pmlum_jax's host settings,
    or every GPU; each device runs its share alone, ``shard_map``, a CPU in tiles of at most
    :data:`DEVICE_ROWS` rows) and the results are returned unpadded; a row's result does not
    depend on the batch it runs in. Without ``record`` only the metrics are returned and
    nothing is stored per step. The vector field's intermediates pass fusion barriers
    (:func:`materialize`), whose token is given here as a run-time argument so that the
    compiler cannot fold it.
    """
    devices = tuple(jax.devices() if devices is None else devices)
    B = jax.tree.leaves(scn)[0].shape[0]
    pad = (-B) % len(devices)
    scn = _pad_rows(scn, pad)
    out = _rollout_batch(scn, n_steps, record, jnp.ones((), jnp.int32), jax.sharding.Mesh(np.array(devices), ("rows",)))
    return jax.tree.map(lambda x: x[:B], out) if pad else out


@partial(jax.jit, static_argnames=("n_steps", "record", "mesh"))
def _rollout_batch(scn, n_steps, record, token, mesh):
    rows, every = jax.sharding.PartitionSpec("rows"), jax.sharding.PartitionSpec()
    tile = device_rows(mesh.devices.flat[0].platform)
    # check_vma off: the batch-level flags (Flags) are per device (per tile), which is what is meant
    run = jax.shard_map(
        lambda s, tok: _run_tiles(s, n_steps, record, tok, tile),
        mesh=mesh,
        in_specs=(rows, every),
        out_specs=rows,
        check_vma=False,
    )
    met, traj = run(scn, token)
    return (met, traj) if record else met


def stack(scenarios):
    """Stack identically shaped pytrees (e.g. scenarios) along a new leading batch axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *scenarios)


def n_steps_for(t_final: float, dt: float) -> int:
    """Static step count of a horizon; refuses one that is not a whole number of steps."""
    t_final, dt = float(t_final), float(dt)
    if not (np.isfinite(dt) and dt > 0):
        raise UserError(f"'dt' must be a finite number > 0 s, got {dt:g}")
    if not (np.isfinite(t_final) and t_final >= dt):
        raise UserError(f"'t_final' must be finite and >= dt = {dt:g} s, got {t_final:g}")
    n = int(round(t_final / dt))
    if abs(n * dt - t_final) > 1e-9 * max(t_final, 1.0):
        lo, hi = int(t_final // dt), int(t_final // dt) + 1
        raise UserError(
            f"'t_final' = {t_final:g} s is not a whole number of steps of dt = {dt:g} s; "
            f"use {lo * dt:.10g} or {hi * dt:.10g}"
        )
    return n


def _vector(name, value, n):
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise UserError(f"'{name}' must be numbers, got {value!r}") from None
    if a.size == 1:  # one value for every entry
        a = np.full(n, float(a.ravel()[0]))
    if a.shape != (n,):
        raise UserError(f"'{name}' must have {n} entries (one per joint), got {a.size}")
    if not np.all(np.isfinite(a)):
        raise UserError(f"'{name}' must be finite, got {a.tolist()}")
    return a


def _scalar(name, value, *, positive=False):
    """A finite number, ``> 0`` if ``positive`` else ``>= 0``."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise UserError(f"'{name}' must be a number, got {value!r}") from None
    if not np.isfinite(v) or (v <= 0 if positive else v < 0):
        raise UserError(f"'{name}' must be a finite number {'>' if positive else '>='} 0, got {v:g}")
    return v


def control_params(m: int, profile: str = "paper", **given) -> C.ControlParams:
    """Validated :class:`ControlParams` for ``m`` active links.

    ``profile``: ``paper`` (the literal method, the default) or ``robust`` (every remedy on,
    docs/method.md §7.4); ``given``: any parameter of :data:`pmlum_jax.params.CONTROL`,
    overriding the profile (``None`` keeps the profile's value). Raises :class:`UserError`
    naming the field and the accepted values.
    """
    return C.ControlParams(**{k: jnp.asarray(v) for k, v in resolve(m, profile, **given).items()})


def make_scenario(
    arm: Arm,
    q0,
    q_d,
    *,
    qd0=None,
    arm_plant: Arm | None = None,
    dist=0.0,
    dist_t0=0.0,
    dt=1e-3,
    steer_start=False,
    dtype=None,
    profile="paper",
    noise_seed=0,
    hardware=None,
    hw_slots=None,
    **options,
) -> Scenario:
    """Validated :class:`Scenario`; ``profile`` and the controller options as in
    :func:`control_params`, the uncertainties (:data:`pmlum_jax.loop.HARDWARE`: friction,
    sensors, actuators, control period, pulses) by name too.

    ``arm`` is the controller's model and, unless ``arm_plant`` is given, the plant too.
    ``dtype`` (e.g. ``jnp.float32``) casts every floating leaf; the default is float64.
    ``noise_seed``: the seed of the noise stream (that of row 0 of a sweep of this seed).
    ``hardware``: True builds a :class:`~pmlum_jax.loop.Hardware` even with every
    uncertainty off (None: only when one is on); ``hw_slots``: its delay buffer's length
    (default: the delay + 1). Raises :class:`UserError` (a ``ValueError``) naming the offending field.
    """
    n = int(arm.m.shape[-1])
    refuse_unknown(options, [*CONTROL_NAMES, *loop.BY_NAME], "option")
    ctrl = {k: v for k, v in options.items() if k not in loop.BY_NAME}
    values = loop.resolve(n, {k: v for k, v in options.items() if k in loop.BY_NAME})
    dt = _scalar("dt", dt, positive=True)
    loop.check(values, dt)
    hw = None
    if hardware or not loop.is_off(values):
        slots = int(values["delay"]) + 1 if hw_slots is None else int(hw_slots)
        hw = loop.build(values, dt, (int(noise_seed), 0), slots)
        loop.check_stiffness(arm if arm_plant is None else arm_plant, hw.plant, dt)
    plant = arm if arm_plant is None else arm_plant
    if int(plant.m.shape[-1]) != n:
        raise UserError(f"'arm_plant' has {plant.m.shape[-1]} links, expected {n}")
    scn = Scenario(
        arm=plant,
        arm_ctrl=None if arm_plant is None else arm,
        q0=jnp.asarray(_vector("q0", q0, n)),
        qd0=jnp.asarray(_vector("qd0", 0.0 if qd0 is None else qd0, n)),
        q_d=jnp.asarray(_vector("q_d", q_d, n)),
        ctrl=control_params(n - 1, profile, **ctrl),
        dist=jnp.asarray(_vector("dist", dist, n)),
        dist_t0=jnp.asarray(_scalar("dist_t0", dist_t0)),
        dt=jnp.asarray(dt),
        steer_start=jnp.asarray(float(bool(steer_start))),
        hw=hw,
    )
    return cast(scn, dtype) if dtype is not None else scn


def cast(tree, dtype):
    """Cast every floating-point leaf of a pytree to ``dtype``."""
    return jax.tree.map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


class SimResult(NamedTuple):
    """Metrics (Python scalars, ``final_q_error`` a list, ``status`` a string) and trajectory."""

    metrics: dict
    trajectory: dict  # t, q, qd, tau, endpoint, mode as NumPy arrays


def simulate(scn: Scenario, t_final: float) -> SimResult:
    """Run one scenario for ``t_final`` seconds, recording the trajectory."""
    n_steps = n_steps_for(t_final, scn.dt)
    if scn.hw is not None:
        loop.check(
            {"control_period": np.asarray(scn.hw.period) * float(scn.dt), "delay": scn.hw.sensor.delay},
            float(scn.dt),
            float(t_final),
        )
    met, (q, qd, tau, mode, cycle) = rollout(scn, n_steps, True)
    q0 = np.asarray(scn.q0)[None]
    q_all = np.concatenate([q0, np.asarray(q)])
    traj = dict(
        t=np.arange(n_steps + 1) * float(scn.dt),
        q=q_all,
        qd=np.concatenate([np.asarray(scn.qd0)[None], np.asarray(qd)]),
        tau=np.concatenate([np.asarray(tau), np.asarray(tau)[-1:]]),
        mode=np.concatenate([np.asarray(mode), np.asarray(mode)[-1:]]),
        cycle=np.concatenate([np.asarray(cycle), np.asarray(cycle)[-1:]]),
        endpoint=np.asarray(jax.vmap(endpoint, (None, 0))(scn.arm, jnp.asarray(q_all))),
    )
    return SimResult(metrics_to_python(met), traj)


def metrics_to_python(met: dict) -> dict:
    """Metrics of one trajectory as plain Python values (the keys of ``summary.json``)."""
    out = {}
    for k, v in met.items():
        v = np.asarray(v)
        if k == "status":
            out[k] = STATUSES[int(v)]
        elif k == "n_cycles":
            out[k] = int(v)
        elif v.ndim:
            out[k] = [float(x) for x in v]
        else:
            out[k] = float(v)
    return out
