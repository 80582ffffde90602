"""Gradient-based tuning of the stage-1 gains (and optionally eta1, eta2) with optax.

The hybrid rollout of :mod:`pmlum_jax.simulation` has discrete events (S_a, S_b, the switch,
cycle ends, the period rounded to steps) and is not usefully differentiable. The tuner
therefore minimises a smooth surrogate, computed by a jitted, vmapped rollout over a batch
of training conditions, and the result is judged with the real hybrid controller
(:func:`compare`).

Loss (mean over the training batch; every term is a pure function of the parameters):

(a) stage-1 settling, ``J_1 = int_0^H1 t sum_{i<=m} (e_i^2 + w_v qd_i^2) dt`` with
    ``e_i = q_i - q_id``: the active links under eq. 16 (PD through the controller's nominal
    model, the m x m system of eq. 16 solved by collocated PFL) on the full n-link plant,
    which may carry a model error and a constant disturbance torque. RK4 with a fixed step
    count in ``lax.scan``; the integrals are extra ODE states. The weight ``t`` (ITSE)
    penalises slow tails, i.e. a late S_a (eq. 21), without its non-differentiable
    threshold; ``w_v`` asks for the links to be at rest as well, which S_a also needs. With
    an exact model the loop is ``e'' + D e' + P e = 0``: scaling its speed by ``k``
    (``P -> k^2 P``, ``D -> k D``) divides the angle part by ``k^2`` and leaves the velocity
    part unchanged, so the velocity part shapes the damping ratio and the angle part pulls
    towards faster gains.
(b) effort, ``w_tau int_0^H1 sum tau^2 dt`` of the same stage-1 rollout (commanded active
    torques). Without it (a) is minimised by unbounded gains; under the same scaling the
    effort grows like ``k^3``, so (a) + (b) has a finite optimum. The default weight makes
    (b) under 1 % of the loss at the paper's gains.
(c) stage 2, ``w_pl [e_K^2 + (tau_v v_K)^2 + w_exit sum_k (past_k^2 + (tau_v away_k)^2)]
    / (e_0^2 + (tau_v v_0)^2)``: from an ideal PVP start (active links at ``q_d`` and at
    rest, the PL at a sampled state ``(q_0, v_0)`` inside S_b, eq. 45, with the margin) run
    ``K`` steering cycles of the eq. 33 input, with ``T`` (eq. 41) and ``A`` (eq. 43)
    recomputed at the start of every cycle from the measured PL state, on the same plant
    (controller as in stage 2 of the real rollout, :func:`controllers.active_accel`, with
    link-m feedback if enabled); ``e_K = wrap(q_K - q2d)`` and ``v_K`` are the PL state at
    the end. ``tau_v`` (10 s) converts velocity to the angle it drifts in that time: the real
    controller declares the PL done within tol_q, tol_v, but with no friction a residual
    velocity carries it out of tol_q and the controller drops back to stage 1, so a PL that
    is merely slow is not at rest. Exits from S_b end steering in the real controller
    (Algorithm 2) but not here (see below), so the cycle ends ``k`` add ``past_k``, how far
    the PL has passed q2d, and ``away_k``, its speed away from q2d (both ``relu``: zero
    inside S_b, continuous). Normalised by the start so every sample counts alike. ``K = 8``
    by default: with 3 cycles a small eta1 looks best (fast early progress) although its
    period shrinks cycle by cycle and the real controller then fails. (c) is what drives
    eta1, eta2; it reaches P, D only through link-m feedback and the held links under
    model error or disturbance.

Smooth or straight-through treatment of the discrete events:

* S_a is never tested: (a) integrates over a fixed horizon ``H1`` instead.
* No rounding of ``T`` to steps: every cycle is integrated with a fixed number ``n_sub``
  (even) of RK4 substeps of ``T / n_sub``, so the step is data and the final state is a
  smooth function of ``T``; the jumps of ``u`` at ``T/2`` fall on a substep boundary and
  every substep sees one smooth piece (its midpoint selects it, as in the real rollout).
* The S_b test at each cycle start is a hard gate, treated as locally constant (its
  derivative is zero, each branch is exact): a PL that has left S_b coasts for one more
  period (A = 0) instead of going back to stage 1. ``T`` is capped at ``T_max``.

Parameters are kept valid by construction: ``P, D = softplus(raw)`` (> 0) and
``eta = sigmoid(raw)`` (in (0, 1)); ``raw`` is what Adam updates.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from . import controllers as C
from .cases import disturbance_vector, paper_case
from .draws import row_draws
from .integrator import rk4_step
from .model import Arm, coefficients, mass_bias_array, pvp_params, scale_arm, solve_spd
from .simulation import (
    STATUSES,
    control_params,
    make_scenario,
    n_steps_for,
    rollout_batch,
)
from .stats import outcome_summary


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Static settings of the surrogate loss (hashable: part of the jit cache key).

    horizon, dt: stage-1 horizon H1 and RK4 step [s]. w_v: velocity weight in (a) [s^2].
    w_tau: effort weight (b) [1/(N^2 m^2 s)]. K, n_sub: steering cycles and RK4 substeps per
    cycle in (c). w_pl: weight of (c); w_exit: weight of the S_b exits within (c). tau_v:
    velocity time scale of (c) [s]. T_max: cap on the period [s].
    """

    horizon: float = 20.0
    dt: float = 0.02
    w_v: float = 1.0
    w_tau: float = 1.0
    K: int = 8
    n_sub: int = 32
    w_pl: float = 10.0
    w_exit: float = 1.0
    tau_v: float = 10.0
    T_max: float = 20.0

    def __post_init__(self):
        if self.n_sub < 2 or self.n_sub % 2:
            raise ValueError(f"'n_sub' must be even and >= 2, got {self.n_sub}")
        if self.K < 1:
            raise ValueError(f"'K' must be >= 1, got {self.K}")
        for name in ("horizon", "dt", "tau_v", "T_max"):
            if not getattr(self, name) > 0:
                raise ValueError(f"'{name}' must be > 0, got {getattr(self, name)}")
        for name in ("w_v", "w_tau", "w_pl", "w_exit"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"'{name}' must be >= 0, got {getattr(self, name)}")


class Problem(NamedTuple):
    """What the controller knows: nominal arm, target angles, base :class:`ControlParams`
    (its P, D, eta1, eta2 are replaced by the tuned ones)."""

    arm: Arm
    q_d: jnp.ndarray
    cp: C.ControlParams


class Conditions(NamedTuple):
    """A batch of training conditions (leading axis B on every leaf).

    q0, qd0: stage-1 initial state (B, n). plant: the true arm (B, n) per field. dist:
    constant disturbance torque (B, n). pl_q, pl_v: PL start of the stage-2 term, in S_b (B,).
    """

    q0: jnp.ndarray
    qd0: jnp.ndarray
    plant: Arm
    dist: jnp.ndarray
    pl_q: jnp.ndarray
    pl_v: jnp.ndarray


# --- parametrisation -------------------------------------------------------------------


def softplus_inv(y):
    """Inverse of ``softplus`` for ``y > 0``."""
    y = np.asarray(y, float)
    return y + np.log(-np.expm1(-y))


def logit(p):
    p = np.asarray(p, float)
    return np.log(p) - np.log1p(-p)


def init_raw(P, D, m: int, *, shared: bool, eta=None):
    """Raw parameters from gains (and ``eta = (eta1, eta2)`` if it is tuned)."""
    k = 1 if shared else m
    P = np.broadcast_to(np.asarray(P, float).ravel()[:k] if shared else P, (k,))
    D = np.broadcast_to(np.asarray(D, float).ravel()[:k] if shared else D, (k,))
    raw = {"P": jnp.asarray(softplus_inv(P)), "D": jnp.asarray(softplus_inv(D))}
    if eta is not None:
        raw["eta"] = jnp.asarray(logit(eta))
    return raw


def constrain(raw: dict, m: int) -> dict:
    """``P, D = softplus(raw)`` broadcast to (m,); ``eta1, eta2 = sigmoid(raw)`` if present."""
    out = {
        "P": jnp.broadcast_to(jax.nn.softplus(raw["P"]), (m,)),
        "D": jnp.broadcast_to(jax.nn.softplus(raw["D"]), (m,)),
    }
    if "eta" in raw:
        eta = jax.nn.sigmoid(raw["eta"])
        out["eta1"], out["eta2"] = eta[0], eta[1]
    return out


def _with_params(cp: C.ControlParams, params: dict) -> C.ControlParams:
    return cp._replace(**{k: v for k, v in params.items() if k in cp._fields})


# --- the two differentiable rollouts -----------------------------------------------------


def _field(t, x, c_ctrl, c_plant, dist, cp, st, q_d, t_mid, w_v, stage1):
    """Closed loop with running costs: ``(qd, qdd, t |e|^2_w, |tau|^2)``.

    Active accelerations by eq. 16 (stage 1) or :func:`controllers.active_accel` (steering),
    realised with the controller's model ``c_ctrl``; the plant ``c_plant`` gets the torques
    plus the disturbance.
    """
    q, qd = x[0], x[1]
    v = C.stage1_accel(cp, q, qd, q_d) if stage1 else C.active_accel(cp, st, t, q, qd, q_d, t_mid)
    tau_a, _ = C.pfl(*mass_bias_array(c_ctrl, q, qd), v)  # eq. 16 / eq. 22; tau_p = 0
    tau = jnp.stack(tau_a + [jnp.zeros_like(tau_a[0])])
    M, H = mass_bias_array(c_plant, q, qd)
    qdd = solve_spd(M, tau + dist - H)
    e = q[:-1] - q_d[:-1]
    return qd, qdd, t * (jnp.sum(e**2) + w_v * jnp.sum(qd[:-1] ** 2)), jnp.sum(tau**2)


def stage1_cost(cfg: LossConfig, prob: Problem, cp, q0, qd0, plant, dist):
    """``(J_1, effort)`` of eq. 16 over ``[0, H1]`` (RK4, fixed step count)."""
    n_steps = n_steps_for(cfg.horizon, cfg.dt)
    dt = jnp.asarray(cfg.horizon / n_steps)
    c_ctrl, c_plant = coefficients(prob.arm), coefficients(plant)
    zero = jnp.zeros_like(dt)

    def body(x, k):
        t = k * dt
        return rk4_step(_field, t, x, dt, c_ctrl, c_plant, dist, cp, None, prob.q_d, None, cfg.w_v, True), None

    x, _ = jax.lax.scan(jax.checkpoint(body), (q0, qd0, zero, zero), jnp.arange(n_steps))
    return x[2], x[3]


def stage2_cost(cfg: LossConfig, prob: Problem, cp, plant, dist, pl_q, pl_v):
    """Normalised PL error after K cycles from an ideal PVP start (eqs. 33, 41, 43), plus the
    squared S_b exits at the cycle ends (see the module docstring)."""
    q_d = prob.q_d
    q2d = q_d[-1]
    N = pvp_params(prob.arm).N  # the controller's model, as in the real controller
    c_ctrl, c_plant = coefficients(prob.arm), coefficients(plant)
    n = q_d.shape[0]
    q0 = q_d.at[-1].set(pl_q)
    qd0 = jnp.zeros(n).at[-1].set(pl_v)

    toward = jnp.sign(C.wrap(q2d - pl_q))  # the direction S_b asks the PL to move in (eq. 45)

    def cycle(carry, _):
        q, qd, T_prev, exits = carry
        q20, v0 = C.wrap(q[-1]), qd[-1]
        valid = C.s_b(q20, v0, q2d)  # Algorithm 2: another cycle only while S_b holds
        # safe substitutes keep both branches finite, so the gate's zero derivative stays 0
        q20s, v0s = jnp.where(valid, q20, pl_q), jnp.where(valid, v0, pl_v)
        T = jnp.minimum(C.steering_period(cp, q20s, v0s, q2d), cfg.T_max)
        A = C.steering_amplitude(cp, N, T, q20s, v0s)
        T = jnp.where(valid, T, T_prev)
        A = jnp.where(valid, A, 0.0)
        st = C.SteerState(
            jnp.asarray(C.STEER), jnp.zeros(()), T, A, jnp.asarray(1), jnp.asarray(0), v0s, jnp.zeros(()), jnp.ones(())
        )
        h = T / cfg.n_sub

        def sub(x, k):
            t = k * h
            return rk4_step(_field, t, x, h, c_ctrl, c_plant, dist, cp, st, q_d, t + h / 2, cfg.w_v, False), None

        x, _ = jax.lax.scan(jax.checkpoint(sub), (q, qd, jnp.zeros(()), jnp.zeros(())), jnp.arange(cfg.n_sub))
        # past the target or moving away: the real controller would leave S_b and stop steering
        past = jax.nn.relu(toward * C.wrap(x[0][-1] - q2d))
        away = jax.nn.relu(-toward * x[1][-1])
        return (x[0], x[1], T, exits + past**2 + (cfg.tau_v * away) ** 2), None

    T0 = jnp.minimum(C.steering_period(cp, pl_q, pl_v, q2d), cfg.T_max)
    (q, qd, _, exits), _ = jax.lax.scan(cycle, (q0, qd0, T0, jnp.zeros(())), None, length=cfg.K)
    err = C.wrap(q[-1] - q2d) ** 2 + (cfg.tau_v * qd[-1]) ** 2
    err0 = C.wrap(pl_q - q2d) ** 2 + (cfg.tau_v * pl_v) ** 2
    return (err + cfg.w_exit * exits) / err0


def loss_terms(raw: dict, cfg: LossConfig, prob: Problem, cond: Conditions) -> dict:
    """Batch means of the three terms (a) ``itse``, (b) ``effort``, (c) ``pl`` and ``total``."""
    m = prob.q_d.shape[0] - 1
    cp = _with_params(prob.cp, constrain(raw, m))

    def one(q0, qd0, plant, dist, pl_q, pl_v):
        j1, eff = stage1_cost(cfg, prob, cp, q0, qd0, plant, dist)
        return j1, eff, stage2_cost(cfg, prob, cp, plant, dist, pl_q, pl_v)

    j1, eff, j2 = jax.vmap(one)(*cond)
    terms = dict(itse=jnp.mean(j1), effort=jnp.mean(eff), pl=jnp.mean(j2))
    terms["total"] = terms["itse"] + cfg.w_tau * terms["effort"] + cfg.w_pl * terms["pl"]
    return terms


def loss(raw: dict, cfg: LossConfig, prob: Problem, cond: Conditions):
    """The scalar training loss ``J_1 + w_tau effort + w_pl J_pl`` (batch mean)."""
    return loss_terms(raw, cfg, prob, cond)["total"]


@partial(jax.jit, static_argnames=("cfg",))
def loss_and_grad(raw, cfg: LossConfig, prob: Problem, cond: Conditions):
    """``((total, terms), d total / d raw)``, jitted."""

    def f(r):
        t = loss_terms(r, cfg, prob, cond)
        return t["total"], t

    return jax.value_and_grad(f, has_aux=True)(raw)


# --- training conditions ------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Sampling:
    """How training and held-out conditions are drawn around a paper case.

    q0_std: std of the initial angles around the case's q0 [rad] (every joint). pl_vel:
    PL initial velocity added uniformly in [-pl_vel, pl_vel] [rad/s]. dist_max: disturbance
    level uniform in [0, dist_max] on ``dist_joints`` (None: the case's level, 0 for A and B).
    model_error: every plant parameter (m, L, l, J of every link) scaled by ``1 + e`` with
    ``e`` uniform in [-model_error, model_error] per condition: the meaning of a sweep's
    ``model_error`` axis; the controller keeps the nominal model.
    pl_speed: |v0| range of the stage-2 PL starts [rad/s]; pl_frac: range of the fraction of
    the edge-to-target distance the PL start lies from q2d (capped at 1 - sb_margin).
    """

    q0_std: float = 0.1
    pl_vel: float = 0.01
    dist_max: float | None = None
    dist_joints: str = "all"
    model_error: float = 0.02
    pl_speed: tuple = (0.01, 0.1)
    pl_frac: tuple = (0.1, 1.0)


def draw_conditions(case: dict, n: int, seed: int, stream: int, s: Sampling, sb_margin: float) -> Conditions:
    """``n`` conditions drawn around a :func:`paper_case` dict.

    Condition ``i`` comes from :func:`pmlum_jax.draws.row_draws` with the key
    ``fold_in(PRNGKey(seed), stream)`` (stream 0: training, 1: held out), so it is replayable.
    """
    arm, q_d = case["arm"], np.asarray(case["q_d"])
    q0c, qd0c = np.asarray(case["q0"]), np.asarray(case["qd0"])
    nj = len(q0c)
    if s.model_error < 0 or s.model_error >= 1:
        raise ValueError(f"'model_error' must be in [0, 1), got {s.model_error}")
    level = float(np.max(np.abs(case["dist"]))) if s.dist_max is None else float(s.dist_max)
    lo, hi = s.pl_frac[0], min(s.pl_frac[1], 1 - sb_margin)
    if not 0 < lo < hi:
        raise ValueError(f"'pl_frac' range ({lo}, {hi}) is empty with sb_margin={sb_margin}")
    uniform = [(-s.pl_vel, s.pl_vel), (-s.model_error, s.model_error), (0.0, level), (lo, hi), s.pl_speed]
    specs = [("normal", -np.inf, np.inf, 0.0, s.q0_std)] * nj + [("uniform", a, b, 0.0, 1.0) for a, b in uniform]
    x = row_draws(jax.random.fold_in(jax.random.PRNGKey(seed), stream), np.arange(n), specs)
    q0 = q0c + x[:, :nj]
    qd0 = np.tile(qd0c, (n, 1))
    qd0[:, -1] += x[:, nj]
    e = (1 + x[:, nj + 1])[:, None]
    plant = scale_arm(Arm(*(np.tile(np.asarray(a), (n, 1)) for a in arm)), e, e, e, e)
    dist = x[:, nj + 2 : nj + 3] * disturbance_vector(nj, 1.0, s.dist_joints)
    # PL starts inside S_b (eq. 45) with the margin: between q2d and the entry edge, moving to q2d
    q2d = float(C.wrap(q_d[-1]))
    edge = np.pi / 2 if q2d >= 0 else -np.pi / 2
    frac = x[:, nj + 3] * (1 - 1e-9)
    pl_q = q2d + frac * (edge - q2d)
    pl_v = np.sign(q2d - pl_q) * x[:, nj + 4]
    if not np.all(np.asarray(C.s_b(jnp.asarray(pl_q), jnp.asarray(pl_v), q2d, sb_margin))):
        raise ValueError("sampled PL starts are not all in S_b; check 'pl_speed' and 'pl_frac'")
    f = jnp.asarray
    return Conditions(f(q0), f(qd0), Arm(*(f(a) for a in plant)), f(dist), f(pl_q), f(pl_v))


# --- training -------------------------------------------------------------------------------


@dataclasses.dataclass
class TuneResult:
    """Tuned parameters, loss history and what is needed to evaluate them.

    params: ``P``, ``D`` (lists, one per active link) and, if tuned, ``eta1``, ``eta2``.
    history: total loss per iteration (before each update), terms: the three terms per
    iteration, path: the parameters per iteration (before each update), initial: the
    parameters tuning started from. final_loss, final_terms: the loss and its terms at
    ``params`` (after the last update: what ``tuned.toml`` holds), evaluated once more.
    """

    params: dict
    initial: dict
    history: np.ndarray
    terms: dict
    path: dict
    preset: str
    case: str
    shared: bool
    tune_eta: bool
    seed: int
    cfg: LossConfig
    sampling: Sampling
    options: dict
    comparison: object = None  # a pandas DataFrame once :func:`compare` ran
    final_loss: float = math.nan
    final_terms: dict | None = None

    def toml(self) -> str:
        """The ``[base]`` table that ``pmlum simulate --params`` reads."""

        def num(x):
            return repr(float(x))

        def vec(v):
            return num(v[0]) if self.shared else "[" + ", ".join(num(x) for x in v) + "]"

        lines = [
            f"# pmlum tune --preset {self.preset} --case {self.case} (seed {self.seed}); "
            f"tuned with sb_margin = {self.options['sb_margin']}, link_m_feedback = "
            f"{str(self.options['link_m_feedback']).lower()} (not set here)",
            "[base]",
            f"P = {vec(self.params['P'])}",
            f"D = {vec(self.params['D'])}",
        ]
        if self.tune_eta:
            lines += [f"eta1 = {num(self.params['eta1'])}", f"eta2 = {num(self.params['eta2'])}"]
        return "\n".join(lines) + "\n"

    def write_toml(self, path):
        Path(path).write_text(self.toml())

    def plot_loss(self, path):
        """``loss.png``: total loss and weighted terms (log scale), and the parameters, per iteration."""
        from .plots import plt

        fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4.4), gridspec_kw=dict(width_ratios=[3, 2]))
        # iteration k: the parameters before update k; the last point (k = iters) is the
        # parameters after the final update, those written to tuned.toml, and their loss
        last = math.isfinite(self.final_loss) and self.final_terms is not None
        hist = np.append(self.history, self.final_loss) if last else np.asarray(self.history)
        terms = {k: np.append(v, self.final_terms[k]) if last else np.asarray(v) for k, v in self.terms.items()}
        it = np.arange(len(hist))
        for k, v in self.path.items():
            v = np.asarray(v)
            if last:
                v = np.concatenate([v, np.asarray(self.params[k], float).reshape((1,) + v.shape[1:])])
            cols = [v] if v.ndim == 1 else ([v[:, 0]] if self.shared else list(v.T))
            for i, y in enumerate(cols):
                (line,) = bx.plot(
                    it, y, ls="--" if k.startswith("eta") else "-", label=k if len(cols) == 1 else f"{k}{i + 1}"
                )
                if last:
                    bx.plot(it[-1], y[-1], "o", color=line.get_color(), ms=5)
        bx.set_xlabel("Adam iteration")
        bx.set_ylabel("parameter value")
        bx.set_title("parameters")
        bx.grid(True, alpha=0.3)
        if last:
            bx.plot([], [], "ko", ms=5, label="tuned.toml")
        bx.legend(fontsize=8)
        ax.semilogy(it, hist, "k", lw=2, label="total")
        ax.semilogy(it, terms["itse"], label="(a) stage-1 ITSE")
        ax.semilogy(it, self.cfg.w_tau * terms["effort"], label="(b) w_tau * effort")
        ax.semilogy(it, self.cfg.w_pl * terms["pl"], label="(c) w_pl * PL error after K cycles")
        if last:
            ax.semilogy(it[-1], hist[-1], "ko", ms=6, label=f"tuned.toml: {hist[-1]:.4g}")
        ax.set_xlabel("Adam iteration (last point: after the final update)")
        ax.set_ylabel("training loss (batch mean)")
        ax.set_title(
            f"pmlum tune {self.preset} case {self.case}: "
            f"{'shared' if self.shared else 'per-joint'} gains"
            f"{' + eta' if self.tune_eta else ''}, batch {self.options['batch']}"
        )
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)

    def write(self, out):
        """Write ``tuned.toml``, ``loss.png`` and, if compared, ``comparison.csv``/``.md``."""
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        self.write_toml(out / "tuned.toml")
        self.plot_loss(out / "loss.png")
        written = ["tuned.toml", "loss.png"]
        if self.comparison is not None:
            self.comparison.to_csv(out / "comparison.csv", index=False)
            (out / "comparison.md").write_text(comparison_markdown(self) + "\n")
            written += ["comparison.csv", "comparison.md"]
        return [out / w for w in written]


def setup(preset="AAP1", case="A", *, sb_margin=0.3, link_m_feedback=True, eta=(0.5, 0.5)):
    """The paper case dict and the :class:`Problem` of the controller's nominal model."""
    c = paper_case(preset, case)
    m = len(c["q0"]) - 1
    cp = control_params(
        m, P=c["P"], D=c["D"], eta1=eta[0], eta2=eta[1], sb_margin=sb_margin, link_m_feedback=link_m_feedback
    )
    return c, Problem(c["arm"], jnp.asarray(c["q_d"]), cp)


def tune(
    preset="AAP1",
    case="A",
    *,
    iters=150,
    batch=16,
    seed=0,
    shared=True,
    tune_eta=False,
    lr=0.5,
    lr_eta=0.05,
    cfg: LossConfig | None = None,
    sampling: Sampling | None = None,
    sb_margin=0.3,
    link_m_feedback=True,
    eta=(0.5, 0.5),
    init=None,
    progress=True,
) -> TuneResult:
    """Adam on the raw parameters from the paper's gains (or ``init = (P, D)``).

    Training conditions: ``batch`` draws of :func:`draw_conditions` from ``seed``. ``lr`` is
    the step size on the raw gains, ``lr_eta`` on the raw eta (smaller: term (c) is rugged,
    its S_b gates flip, and a large step in eta jumps across them).
    """
    import optax
    from tqdm import tqdm

    cfg = cfg or LossConfig()
    sampling = sampling or Sampling()
    if iters < 1 or batch < 1:
        raise ValueError(f"'iters' and 'batch' must be >= 1, got {iters}, {batch}")
    c, prob = setup(preset, case, sb_margin=sb_margin, link_m_feedback=link_m_feedback, eta=eta)
    m = len(c["q0"]) - 1
    cond = draw_conditions(c, batch, seed, 0, sampling, sb_margin)
    P0, D0 = (c["P"], c["D"]) if init is None else init
    raw = init_raw(P0, D0, m, shared=shared, eta=eta if tune_eta else None)
    initial = _to_python(constrain(raw, m))
    opt = optax.multi_transform(
        {"gain": optax.adam(lr), "eta": optax.adam(lr_eta)}, {k: "eta" if k == "eta" else "gain" for k in raw}
    )
    state = opt.init(raw)

    @jax.jit
    def update(raw, state, g):
        upd, state = opt.update(g, state, raw)
        return optax.apply_updates(raw, upd), state

    def step(raw, state):  # two jitted calls: loss_and_grad's compile is shared with other callers
        (val, terms), g = loss_and_grad(raw, cfg, prob, cond)
        return *update(raw, state, g), val, terms

    hist, terms_hist = [], {k: [] for k in ("itse", "effort", "pl")}
    path = {k: [] for k in initial}
    bar = tqdm(range(iters), desc=f"tune {preset} {case}", disable=not progress, leave=False)
    for _ in bar:  # optimiser iterations (time is scanned inside the step)
        for k, v in constrain(raw, m).items():
            path[k].append(np.asarray(v))
        raw, state, val, terms = step(raw, state)
        hist.append(float(val))
        for k in terms_hist:
            terms_hist[k].append(float(terms[k]))
        bar.set_postfix(loss=f"{hist[-1]:.4g}")
    (final_val, final_terms), _ = loss_and_grad(raw, cfg, prob, cond)  # the loss of what is returned
    hist_all = hist + [float(final_val)]
    if not np.all(np.isfinite(hist_all)):
        raise ValueError("tuning diverged (non-finite loss); try a smaller --lr")
    return TuneResult(
        params=_to_python(constrain(raw, m)),
        initial=initial,
        history=np.asarray(hist),
        terms={k: np.asarray(v) for k, v in terms_hist.items()},
        path={k: np.asarray(v) for k, v in path.items()},
        preset=c["meta"]["preset"],
        case=c["meta"]["case"],
        shared=shared,
        tune_eta=tune_eta,
        seed=seed,
        cfg=cfg,
        sampling=sampling,
        options=dict(
            sb_margin=sb_margin,
            link_m_feedback=link_m_feedback,
            eta=tuple(eta),
            batch=batch,
            iters=iters,
            lr=lr,
            lr_eta=lr_eta,
        ),
        final_loss=float(final_val),
        final_terms={k: float(final_terms[k]) for k in terms_hist},
    )


def _to_python(p: dict) -> dict:
    return {k: ([float(x) for x in np.asarray(v)] if np.ndim(v) else float(v)) for k, v in p.items()}


# --- comparison with the real hybrid controller -------------------------------------------


def _scenarios(c: dict, cond: Conditions, P, D, eta, opts, dt):
    """Batched real-controller :class:`Scenario` of the conditions (PL starts not used).

    One scenario is built (and validated) by :func:`make_scenario`; its leaves are broadcast
    to the batch and the per-condition inputs (q0, qd0, plant, disturbance) put in.
    """
    B = cond.q0.shape[0]
    one = make_scenario(
        c["arm"],
        np.asarray(c["q0"]),
        c["q_d"],
        arm_plant=c["arm"],
        P=P,
        D=D,
        eta1=eta[0],
        eta2=eta[1],
        sb_margin=opts["sb_margin"],
        link_m_feedback=opts["link_m_feedback"],
        dt=dt,
    )
    batch = jax.tree.map(lambda x: jnp.broadcast_to(x, (B,) + jnp.shape(x)), one)
    return batch._replace(q0=cond.q0, qd0=cond.qd0, arm=cond.plant, dist=cond.dist)


def evaluate(c, cond, settings, opts, t_final, dt) -> list[dict]:
    """Metrics of the real hybrid rollout for each ``(P, D, eta)`` in ``settings``, one batch."""
    per = [_scenarios(c, cond, P, D, eta, opts, dt) for P, D, eta in settings]
    batch = jax.tree.map(lambda *x: jnp.concatenate(x), *per)
    met = jax.tree.map(np.asarray, rollout_batch(batch, n_steps_for(t_final, dt)))
    B = cond.q0.shape[0]
    return [jax.tree.map(lambda x, i=i: x[i * B : (i + 1) * B], met) for i in range(len(settings))]


def summarise(met: dict) -> dict:
    """Success rate and the metrics of the comparison table for one setting
    (:func:`pmlum_jax.stats.outcome_summary` of the rollout's metrics)."""
    df = pd.DataFrame({k: np.asarray(met[k]) for k in ("t1", "t_converged", "final_endpoint_error", "max_abs_tau")})
    df["status"] = np.asarray(STATUSES)[np.asarray(met["status"])]
    o = outcome_summary(df)
    counts = {s: o[f"status_{s}"] for s in STATUSES}
    lo, hi = o["success_95ci"]
    return dict(
        n=o["n"],
        success_rate=o["success_rate"],
        success_95ci=f"[{lo:.2f}, {hi:.2f}]",
        t_converged_median=o["t_converged_p50"],
        t_converged_p95=o["t_converged_p95"],
        t1_median=o["t1_median"],
        t1_reached=o["t1_reached"],
        endpoint_error_median=o["final_endpoint_error_p50"],
        max_abs_tau=o["max_abs_tau"],
        statuses=", ".join(f"{k} {v}" for k, v in counts.items() if v),
    )


def paired_vs(ok, ok_ref) -> dict:
    """Paired comparison on the same conditions: successes only this setting has, only the
    reference has, and the exact two-sided McNemar p-value (binomial test on the discordant pairs)."""
    from scipy.stats import binomtest

    gain, loss_ = int(np.sum(ok & ~ok_ref)), int(np.sum(~ok & ok_ref))
    p = binomtest(gain, gain + loss_, 0.5).pvalue if gain + loss_ else 1.0
    return dict(only_this=gain, only_paper=loss_, mcnemar_p=float(p))


def grid_search(c, cond, opts, *, n=4, t_final=300.0, dt=0.01, P_range=(0.5, 8.0), D_range=(0.7, 3.5)):
    """Best shared (P, D) on a log-spaced ``n x n`` grid around the paper's gains.

    Evaluated with the real hybrid rollout on the training conditions; best by success rate,
    then lowest median t_converged; if nothing converges, lowest median stage-1 t1 (among
    the points where most rows reach S_a at all).
    Returns ``(P, D, table)``.
    """
    Ps = float(np.ravel(c["P"])[0]) * np.geomspace(*P_range, n)
    Ds = float(np.ravel(c["D"])[0]) * np.geomspace(*D_range, n)
    grid = [(P, D) for P in Ps for D in Ds]
    mets = evaluate(c, cond, [(P, D, opts["eta"]) for P, D in grid], opts, t_final, dt)
    rows = [dict(P=P, D=D, **summarise(mt)) for (P, D), mt in zip(grid, mets)]
    converging = any(r["success_rate"] > 0 for r in rows)

    def key(r):  # the most converged rows, then the fastest; if none converge: S_a reached, then t1
        if converging:
            return (-r["success_rate"], np.nan_to_num(r["t_converged_median"], nan=np.inf))
        return (-r["t1_reached"], np.nan_to_num(r["t1_median"], nan=np.inf), r["endpoint_error_median"])

    best = min(rows, key=key)
    return best["P"], best["D"], rows


def compare(res: TuneResult, *, n_eval=64, t_final=300.0, dt=0.01, grid_n=4, eval_seed=None):
    """Paper gains vs best grid point vs tuned gains on held-out conditions (real rollout).

    Held-out conditions are drawn with the same :class:`Sampling` from a fresh seed
    (``[eval_seed or seed, 1]``); the grid is searched on the training conditions. Stores
    the table (a DataFrame) in ``res.comparison`` and returns it.
    """
    import pandas as pd

    c, _ = setup(res.preset, res.case)
    opts = res.options
    m = len(c["q0"]) - 1
    train = draw_conditions(c, opts["batch"], res.seed, 0, res.sampling, opts["sb_margin"])
    seed_eval = res.seed if eval_seed is None else eval_seed
    held = draw_conditions(c, n_eval, seed_eval, 1, res.sampling, opts["sb_margin"])
    Pg, Dg, grid_rows = grid_search(c, train, opts, n=grid_n, t_final=t_final, dt=dt)
    eta_t = (res.params["eta1"], res.params["eta2"]) if res.tune_eta else opts["eta"]
    settings = [
        ("paper", np.full(m, c["P"]), np.full(m, c["D"]), opts["eta"]),
        (f"grid best ({grid_n}x{grid_n})", np.full(m, Pg), np.full(m, Dg), opts["eta"]),
        ("tuned", np.asarray(res.params["P"]), np.asarray(res.params["D"]), eta_t),
    ]
    mets = evaluate(c, held, [s[1:] for s in settings], opts, t_final, dt)
    ok_paper = mets[0]["status"] == 0
    rows = []
    for (name, P, D, eta), mt in zip(settings, mets):
        ok = mt["status"] == 0
        rows.append(
            dict(
                gains=name,
                P=" ".join(f"{x:.3g}" for x in P),
                D=" ".join(f"{x:.3g}" for x in D),
                eta1=float(eta[0]),
                eta2=float(eta[1]),
                **summarise(mt),
                **paired_vs(ok, ok_paper),
            )
        )
    df = pd.DataFrame(rows)
    df.attrs.update(n_eval=n_eval, t_final=t_final, dt=dt, grid=grid_rows, eval_seed=seed_eval)
    res.comparison = df
    return df


def comparison_markdown(res: TuneResult) -> str:
    """The comparison table with a caption stating the conditions and options."""
    df = res.comparison
    a, s, o = df.attrs, res.sampling, res.options
    g = math.isqrt(len(a["grid"]))
    dist = "the case's level" if s.dist_max is None else f"U(0, {s.dist_max}) N m"
    cap = (
        f"**{res.preset} case {res.case}: stage-1 gains on {a['n_eval']} held-out conditions "
        f"(seed [{a['eval_seed']}, 1])**, each row simulated with the real hybrid controller "
        f"(`rollout_batch`, dt = {a['dt']} s, {a['t_final']} s) with sb_margin = {o['sb_margin']} "
        f"and link_m_feedback = {o['link_m_feedback']}, e1 = e2 = 1e-4, tol 1e-3. Conditions: "
        f"q0 = paper q0 + N(0, {s.q0_std}^2) rad, PL velocity + U(-{s.pl_vel}, {s.pl_vel}) rad/s, "
        f"disturbance {dist} on {s.dist_joints} joints, every plant parameter scaled by 1 + "
        f"U(-{s.model_error}, {s.model_error}) (one draw per condition). t_converged median / p95 are "
        f"over the converged rows only; "
        f"t1 median over the rows that reached S_a (fraction in t1_reached); max_abs_tau is the "
        f"largest over all rows; only_this / only_paper count the held-out conditions that this "
        f"setting / the paper's gains bring to convergence and the other does not (mcnemar_p: exact "
        f"two-sided McNemar test on them). Grid: {g}x{g} shared (P, D), chosen on the "
        f"{o['batch']} training conditions."
    )
    return cap + "\n\n" + df.to_markdown(index=False, floatfmt=".4g")
