"""The closed loop as a real arm has it: sensor -> estimator -> controller -> actuator -> plant.

The stages' options are declared in their modules (:mod:`~pmlum_jax.plant`,
:mod:`~pmlum_jax.actuator`, :mod:`~pmlum_jax.sensor`, :mod:`~pmlum_jax.estimator`,
:mod:`~pmlum_jax.perturbation`) and here (the control rate), each as a
:class:`~pmlum_jax.params.Param`: keyword, sweep key and axis, CLI flag, accepted range,
unit, doc and the table of docs/options.md. Every option is off by default; a scenario with
every option off has no :class:`Hardware` (``None``, a static choice) and runs today's
continuous loop, bit for bit.

With a :class:`Hardware`, the controller runs every ``control_period`` on the measured,
delayed state (:func:`sense`), its torque held between updates (zero-order hold); with
``control_period = 0`` it is evaluated continuously on the true state, as without one (the
sensor's, the estimator's and the actuator's lag and noise options need updates, so they need
a ``control_period > 0``). Every random draw comes from the row's key and the step count
(a counter-based stream, :func:`jax.random.fold_in`), so a row replays bit for bit alone, in
any batch or chunking.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import actuator, estimator, perturbation, plant, sensor
from .controllers import when
from .errors import UserError
from .params import Param, check_param, config_type, refuse_unknown

OPTIONS = (
    Param(
        "control_period",
        0.0,
        "s",
        "the controller runs every control_period (a multiple of dt) on the measured state, "
        "its torque held between updates; 0 = continuous evaluation on the true state",
        lo=0,
    ),
)
LoopCfg = config_type("LoopCfg", OPTIONS, "The control rate.")
STAGES = {
    "plant": plant.OPTIONS,
    "actuator": actuator.OPTIONS,
    "sensor": sensor.OPTIONS,
    "estimator": estimator.OPTIONS,
    "perturbation": perturbation.OPTIONS,
    "control rate": OPTIONS,
}
HARDWARE = tuple(p for opts in STAGES.values() for p in opts)
BY_NAME = {p.name: p for p in HARDWARE}
# options that act at control updates: they need control_period > 0
SAMPLED = (
    "lag",
    "tau_noise",
    "counts",
    "angle_noise",
    "vel_noise",
    "delay",
    "fd_velocity",
    "observer_bw",
    "predict_delay",
)
NOISE_STREAM = 0x5E15  # the fold_in index of a row's noise stream (axes use 0, 1, 2, ...)
PULSE_INDEX = 2**31 - 1  # the index of the pulses' draw in a row's noise stream (steps use 0, 1, 2, ...)


class Hardware(NamedTuple):
    """One row's uncertainties (a leading batch axis in a sweep): the stages' configs, the
    control period in steps (0: continuous), the row's ``(seed, row)`` (uint32), and
    ``slots``, whose static length (largest delay + 1) is the length of the sensor's delay
    buffer. :func:`prepare` gives, once before a rollout, ``key`` the row's noise key and
    ``drawn`` its pulses."""

    plant: plant.PlantCfg
    actuator: actuator.ActuatorCfg
    sensor: sensor.SensorCfg
    estimator: estimator.EstimatorCfg
    pulses: perturbation.PulseCfg
    period: jnp.ndarray
    seed_row: jnp.ndarray
    slots: jnp.ndarray
    key: jnp.ndarray | None = None
    drawn: perturbation.Pulses | None = None


class HwState(NamedTuple):
    """What the sampled loop carries from step to step: the controller's view of the state
    (held between updates), the delay buffer, the last measured angles, the held torque
    command, the motors' torque, the view's active velocities at the last update (the
    disturbance observer's), the state observer's estimate ``(q, qd)`` at the time of the
    latest reading and the accelerations commanded at the last updates (``a_buf[i]`` ``i + 1``
    updates ago, the one held now first; :mod:`~pmlum_jax.estimator`)."""

    view_q: jnp.ndarray
    view_qd: jnp.ndarray
    buf: tuple
    q_last: jnp.ndarray
    cmd: jnp.ndarray
    tau_act: jnp.ndarray
    qd_prev: jnp.ndarray
    obs: tuple
    a_buf: jnp.ndarray


def is_off(values: dict) -> bool:
    """Every option at its default (off) for every row (``values``: scalars or columns)."""
    return all(np.all(np.asarray(v, float) == float(BY_NAME[k].default)) for k, v in values.items())


def check(values: dict, dt, t_final=None, key=lambda name: f"'{name}'"):
    """The cross-checks of the options (scalars or sweep columns of equal length): the control
    period a whole multiple of dt, the options that act at updates only with a period, the
    delay within the horizon. Raises a one-line :class:`UserError` naming ``key(option)``."""
    period = np.asarray(values.get("control_period", 0.0), float)
    steps = np.round(period / dt)
    bad = np.abs(steps * dt - period) > 1e-9 * np.maximum(period, dt)
    if np.any(bad):
        got = np.broadcast_to(period, bad.shape)[bad].ravel()[0]
        raise UserError(f"{key('control_period')} must be 0 or a whole multiple of dt = {dt:g} s, got {got:g}")
    for name in SAMPLED:
        on = np.asarray(values.get(name, 0.0), float) != 0  # each of them one number per row
        if np.any(on & (period == 0)):
            raise UserError(f"{key(name)} acts at control updates: it needs a control_period > 0 (a multiple of dt)")
    if t_final is not None:
        delay = np.asarray(values.get("delay", 0.0), float)
        late = delay * period >= t_final
        if np.any(late & (delay > 0)):
            raise UserError(
                f"{key('delay')} of {np.max(delay):g} control periods reaches past the horizon, {t_final:g} s"
            )


STIFF = 2.0  # the most friction slope x dt / inertia RK4 is given (its stability limit on the real axis: 2.79)


def check_stiffness(arm, cfg, dt, key=lambda name: f"'{name}'"):
    """Refuse a friction too stiff for RK4 at ``dt``: on joint i, the slope ``b + cf / v_s``
    [N m s/rad] times ``dt`` over a lower bound of the joint's inertia, ``sum_{k>=i} J_k +
    m_i l_i^2``, must stay below :data:`STIFF` (else the step, not the friction, decides the
    motion). ``arm`` and ``cfg`` (the plant's friction) may have a leading batch axis."""
    J, m, l = (np.asarray(x, float) for x in (arm.J, arm.m, arm.l))
    inertia = np.flip(np.cumsum(np.flip(J, -1), -1), -1) + m * l**2
    slope = (
        np.asarray(cfg.viscous, float) + np.asarray(cfg.coulomb, float) / np.asarray(cfg.coulomb_v, float)[..., None]
    )
    ratio = slope * dt / inertia
    if np.any(ratio > STIFF):
        i = np.unravel_index(np.argmax(ratio), ratio.shape)
        j = i[-1]
        raise UserError(
            f"{key('coulomb')} / coulomb_v and {key('viscous')} give joint {j + 1} a friction slope of "
            f"{slope[i]:.3g} N m s/rad, too stiff for RK4 at dt = {dt:g} s (at most "
            f"{STIFF * inertia[i] / dt:.3g} here): raise coulomb_v or lower dt"
        )


def resolve(n: int, given: dict) -> dict:
    """Validated values of every option (the defaults, overridden by ``given``; ``None`` keeps
    the default); per-joint options as arrays of n (joints) or n - 1 (active) entries."""
    refuse_unknown(given, BY_NAME, "uncertainty option")
    out = {}
    for p in HARDWARE:
        v = given.get(p.name)
        out[p.name] = check_param(p, p.default if v is None else v, n - 1)
    return out


def noise_key(seed_row):
    """The noise stream of ``(seed, row)``: ``fold_in(fold_in(PRNGKey(seed), row), NOISE_STREAM)``."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed_row[0]), seed_row[1]), NOISE_STREAM)


def build(values: dict, dt: float, seed_row, slots: int) -> Hardware:
    """The :class:`Hardware` of validated ``values`` (:func:`resolve`; a leading batch axis
    allowed, then ``seed_row`` is one pair per row) with a delay buffer of ``slots`` readings."""

    def cfg(cls, opts):
        return cls(**{p.name: jnp.asarray(values[p.name], float) for p in opts})

    period = np.round(np.asarray(values["control_period"], float) / dt).astype(np.int32)
    return Hardware(
        plant=cfg(plant.PlantCfg, plant.OPTIONS),
        actuator=cfg(actuator.ActuatorCfg, actuator.OPTIONS),
        sensor=cfg(sensor.SensorCfg, sensor.OPTIONS),
        estimator=cfg(estimator.EstimatorCfg, estimator.OPTIONS),
        pulses=cfg(perturbation.PulseCfg, perturbation.OPTIONS),
        period=jnp.asarray(period),
        seed_row=jnp.asarray(np.asarray(seed_row, np.uint32)),
        slots=jnp.zeros(period.shape + (slots,)),
    )


def init_state(hw: Hardware, q0, qd0) -> HwState:
    """The loop's state at t = 0: the view and every slot of the delay buffer hold the
    initial state (the arm was at rest there, or known), nothing is commanded yet."""
    n, D = q0.shape[0], hw.slots.shape[0]
    m = n - 1
    zero = jnp.zeros(m, q0.dtype)
    buf = (jnp.broadcast_to(q0, (D, n)), jnp.broadcast_to(qd0, (D, n)))
    return HwState(q0, qd0, buf, q0, zero, zero, qd0[:m], (q0, qd0), jnp.zeros((D, n), q0.dtype))


def prepare(hw: Hardware, n: int) -> Hardware:
    """``hw`` with its row's noise key and its pulses (drawn from the key, index :data:`PULSE_INDEX`)."""
    key = noise_key(hw.seed_row)
    return hw._replace(key=key, drawn=perturbation.draw(hw.pulses, jax.random.fold_in(key, PULSE_INDEX), n))


def tick(hw: Hardware, k):
    """Whether step ``k`` starts with a control update (always, for a continuous row)."""
    return (hw.period == 0) | (k % jnp.maximum(hw.period, 1) == 0)


def _mix(x):
    """lowbias32 (C. Wellons' integer hash): a bijection of uint32 whose output bits each
    depend on every input bit, the mixing step of :func:`draws`."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def draws(hw: Hardware, k, first: int, count: int, noisy=True):
    """Draws ``first, ..., first + count - 1`` of step ``k``, standard normal (a step's are:
    angles 0..n-1, velocities n..2n-1, torques 2n..3n-2).

    Counter-based: draw ``j`` is the normal quantile of a uniform made by hashing (the row's
    key, ``k``, ``j``), so it depends on nothing else (not on the batch, not on the draws
    before). A hash of two rounds is about 10x cheaper per step than JAX's threefry on a
    CPU, and its 24-bit uniforms reach 5.3 standard deviations, enough for sensor noise.
    ``noisy`` False promises that no row of the batch has noise: then zeros (the same result).
    """

    def draw():
        key = hw.key  # a legacy uint32 key (noise_key)
        j = jnp.arange(first, first + count, dtype=jnp.uint32)
        h = _mix(_mix(key[0] ^ jnp.asarray(k).astype(jnp.uint32)) ^ key[1] ^ (j * jnp.uint32(0x9E3779B9)))
        u = ((h >> 8).astype(jnp.float32) + 0.5) / 2**24  # in (0, 1)
        return jax.scipy.special.ndtri(u).astype(hw.slots.dtype)

    return when(noisy, draw, jnp.zeros(count, hw.slots.dtype))


def noisy(hw: Hardware):
    """Whether some row of a batch ``hw`` has angle, velocity and torque noise (three
    batch-level flags of :func:`draws`)."""
    return tuple(jnp.any(a != 0) for a in (hw.sensor.angle_noise, hw.sensor.vel_noise, hw.actuator.tau_noise))


def sense(hw: Hardware, h: HwState, q, qd, k, dt, noise=True, remedies=(True, True), barrier=None) -> HwState:
    """The sensor and the estimator at step ``k`` from the true state ``(q, qd)``: at an
    update, the view becomes the estimate of ``delay`` updates before (with ``observer_bw``
    the state observer's, with ``predict_delay`` carried forward to now); else it is held.
    ``noise``: the flags of :func:`draws` for the angles and the velocities; ``remedies``:
    whether some row of the batch has the observer, the prediction (batch-level flags of
    :func:`~pmlum_jax.controllers.when`); ``barrier``: a fusion barrier the reading passes
    (the batched step's; the result is the same)."""
    barrier = barrier or (lambda x: x)
    n = q.shape[0]
    noise = (True, True) if noise is True else noise
    xi_q, xi_v = draws(hw, k, 0, n, noise[0]), draws(hw, k, n, n, noise[1])
    q_m, qd_m = barrier(sensor.measure(hw.sensor, q, qd, xi_q, xi_v))
    cfg, delay, period = hw.estimator, hw.sensor.delay, jnp.maximum(hw.period, 1) * dt
    est = estimator.estimate(cfg, q_m, qd_m, h.q_last, hw.period * dt)
    buf, reading = sensor.delayed(h.buf, est, delay)
    lag = h.a_buf[jnp.asarray(delay).astype(jnp.int32)]  # held over the period up to the reading
    obs = when(remedies[0], lambda: estimator.observe(cfg, h.obs, lag, reading[0], period), h.obs)
    view = jax.tree.map(lambda a, b: jnp.where(cfg.observer_bw > 0, a, b), obs, reading)
    ahead = when(remedies[1], lambda: estimator.predict(view, h.a_buf, delay, period), view)
    view_q, view_qd = (jnp.where(cfg.predict_delay > 0, a, b) for a, b in zip(ahead, view))
    now = tick(hw, k)
    new = h._replace(view_q=view_q, view_qd=view_qd, buf=buf, q_last=q_m, obs=obs)
    return barrier(jax.tree.map(lambda a, b: jnp.where(now, a, b), new, h))


def option_tables() -> str:
    """The tables of docs/options.md: one per stage, from the declarations."""
    from .params import option_table

    def fmt(v):
        return ("on" if v else "off") if isinstance(v, bool) else f"{v:g}"

    def axes(p):
        return f"`{p.name}`" + (f", `{p.name}_i`" if p.per_joint else "")

    out = ["## Controller", "", '`profile = "robust"` sets the robust column.', "", option_table()]
    for stage, options in STAGES.items():
        out += ["", f"## {stage[0].upper()}{stage[1:]}", ""]
        out += ["| option (sweep key) | sweep axes | flag | unit | default | accepted | what it does |"]
        out += ["|---|---|---|---|---|---|---|"]
        for p in options:
            cells = (f"`{p.name}`", axes(p), f"`{p.flag}`", p.unit or "-", fmt(p.default), p.accepted(), p.doc)
            out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)
