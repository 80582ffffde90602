"""Tuning of any continuous controller option on a sweep's conditions, judged by the real closed loop.

What is tuned. Any option of :data:`pmlum_jax.params.CONTROL` that is a number (not a switch,
not the success tolerances ``tol_q``, ``tol_v``, which define success rather than the
controller): ``eta1``, ``e1``, ``approach_v``, ... and the gains, shared (``P``: one value for
every active link) or per link (``P_1``, ``D_2``, as the sweep axes name them). Each is searched
within an interval inside its declared range (:class:`Knob`: the declaration's bounds where
both are finite, else ``[x0 / 4, 4 x0]`` around the starting value ``x0``; ``--range`` sets
another), starting from the sweep's ``[base]`` (its profile, ``robust`` in the shipped Monte
Carlo file). The search runs in a normalised space ``z`` in R^k: ``x = lo + (hi - lo)
sigmoid(z)``, or the same on ``log x`` for a positive option without an upper bound, so every
candidate lies inside the interval.

The conditions. The rows of a sweep definition (:func:`pmlum_jax.sweep.load_definition`):
training, validation and held-out rows are drawn from the same axes with three seeds (the
file's seed + 1, + 2, + 3), so the distribution is whatever the file sweeps.

The objective. The real hybrid closed loop (:func:`pmlum_jax.simulation.rollout_batch`, the
file's dt and horizon), no stand-in. Each row scores (:func:`row_scores`, lower is better)::

    converged:      t_converged / t_final                              (in [0, 1])
    not converged:  w_fail + grade   (grade: timeout 0, steering_failed 0.25,
                                      not_switched 0.5, diverged 1)
    plus            w_tau * max(0, max_abs_tau / tau_max - 1)

so converge-and-hold comes first (a failure costs at least ``w_fail`` = 3, three times the
slowest success), then ``t_converged``; torque above the user's bound ``tau_max`` [N m] costs
in proportion (default bound: the starting point's p95 of ``max_abs_tau`` on the validation
rows). A candidate's objective on its rows (:class:`Risk`, ``--objective``) is the mean score
(``mean``, the default), the mean of the worst ``ceil(alpha n)`` scores (``cvar:ALPHA``, the
conditional value at risk of EPOpt, Rajeswaran et al. 2017) or the largest per-level mean over
the levels of a grid axis (``worst:AXIS``). Every method only ranks candidates by it (ES's
gradient estimate is of its Gaussian smoothing), so any of them serves every method.

Risk and distribution shift (:func:`conditions`). The training rows may come from another
sweep file (``--train-file``) or from the file with random axes drawn wider (``--widen``);
validation and held-out rows stay the file's. Every run also judges the defaults and each
result on shifted rows (``--shift``, ``--shift-file``; by default :func:`default_shift`), side
by side with the held-out rows (:func:`ood_table`), and estimates each result's simulation
optimization bias (Muratore et al., SPOTA, 2018; :func:`bias_table`).

The estimator. The score is piecewise constant or jumps across events (the switch, cycle
starts, the hold), so the pathwise derivative of the rollout says nothing useful. The tuner
minimises the Gaussian smoothing ``F_s(z) = E_eps f(z + s eps)``, whose gradient is
``E[f(z + s eps) eps] / s``: antithetic evolution strategies with common random numbers
(:func:`es_gradient`): each iteration draws ``R`` training rows and ``P`` directions and runs
the ``2 P`` candidates ``z +- s eps_j`` on the same ``R`` rows, all in one ``rollout_batch``
call of a fixed shape (one compile for the whole run), and Adam (optax) takes the step. The
baselines run through the same driver (:func:`run_method`) at the same budget: CMA-ES (the
``cma`` package, population ``2 P`` on the same rows) and random search (``2 P`` candidates
uniform in the interval per iteration, the best by its score kept). Every ``check_every``
iterations the current parameters (ES: the mean; CMA-ES: its mean; random: its best) are
scored on the validation rows; the output is the best checked point. Held-out rows are
never seen by a method (:func:`compare`).

Where it runs. In this process, or on a Dask cluster (``--executor dask``, ``--scheduler
ADDRESS``): each candidate of an iteration, on the iteration's rows, is a task
(:class:`DaskRollouts`), and the validation and held-out rows run in tasks of that size. A
row's metrics do not depend on the batch it runs in, so the result equals the local run's bit
for bit, and a worker lost mid-iteration costs only the time to run its tasks again.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import pickle
import time
from pathlib import Path

import jax
import numpy as np
import pandas as pd

from .errors import UserError
from .io import folder_lock
from .params import BY_NAME, CONTROL, check_values
from .simulation import STATUSES, rollout_batch

EXCLUDED = ("tol_q", "tol_v")  # define success: tuning them would move the goal, not the controller
TUNABLE = tuple(p.name for p in CONTROL if p.kind != "switch" and p.name not in EXCLUDED)
GRADE = {"converged": 0.0, "timeout": 0.0, "steering_failed": 0.25, "not_switched": 0.5, "diverged": 1.0}
METHODS = ("es", "cma", "random")
LOCK_NAME = ".tune.lock"  # in an --out folder: held (an OS file lock) while a tuning run writes there
LABELS = {"defaults": "defaults", "es": "ES (antithetic, Adam)", "cma": "CMA-ES", "random": "random search"}


# --- what is tuned -------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Knob:
    """One tuned coordinate: option ``param`` (all active links when a gain and ``link`` is
    None, else link ``link``, 0-based), searched in ``[lo, hi]`` (on ``log x`` if ``log``)
    from ``start``."""

    name: str
    param: str
    link: int | None
    lo: float
    hi: float
    log: bool
    start: float

    @property
    def unit(self) -> str:
        return BY_NAME[self.param].unit

    def x(self, z):
        """Value of the normalised coordinate ``z`` (any real, any shape), inside ``(lo, hi)``."""
        u = 1 / (1 + np.exp(-np.asarray(z, float)))
        if self.log:
            return np.exp(math.log(self.lo) + (math.log(self.hi) - math.log(self.lo)) * u)
        return self.lo + (self.hi - self.lo) * u

    def z(self, x):
        """Inverse of :meth:`x` for ``lo < x < hi``."""
        x = np.asarray(x, float)
        u = (np.log(x) - math.log(self.lo)) / (math.log(self.hi) - math.log(self.lo)) if self.log else None
        u = (x - self.lo) / (self.hi - self.lo) if u is None else u
        return np.log(u) - np.log1p(-u)


@dataclasses.dataclass(frozen=True)
class Space:
    """The tuned coordinates; ``z`` rows of shape (k,) map to parameter rows by :meth:`x`."""

    knobs: tuple

    @property
    def names(self) -> list[str]:
        return [k.name for k in self.knobs]

    @property
    def z0(self) -> np.ndarray:
        return np.array([float(k.z(k.start)) for k in self.knobs])

    def x(self, Z) -> np.ndarray:
        Z = np.atleast_2d(Z)
        return np.stack([k.x(Z[:, j]) for j, k in enumerate(self.knobs)], axis=1)

    def values(self, z) -> dict:
        """``{name: value}`` of one point ``z``, in 6 significant digits (the start exactly),
        as ``tuned.toml`` writes them and :func:`compare` runs them."""
        out = {}
        for k, v in zip(self.knobs, self.x(z)[0]):
            r = float(f"{v:.6g}")
            if not k.lo < r < k.hi:  # rounding (or z far out) must not reach an interval's end, perhaps excluded
                r = float(np.clip(v, np.nextafter(k.lo, k.hi), np.nextafter(k.hi, k.lo)))
            out[k.name] = k.start if abs(v - k.start) <= 1e-9 * abs(k.start) else r
        return out


def _knob_target(name: str, m: int):
    """``(param, link)`` of a tuned name: ``eta1``, ``P`` (shared) or ``P_2`` (link 2)."""
    if name in BY_NAME:
        return name, None
    if name[:2] in ("P_", "D_") and name[2:].isdigit() and 1 <= int(name[2:]) <= m:
        return name[0], int(name[2:]) - 1
    return None, None


def make_space(d, names, ranges=None, pool=None) -> Space:
    """The :class:`Space` of ``names`` on sweep definition ``d`` (refusals: :class:`UserError`).

    ``ranges``: ``{name: (lo, hi)}``, each inside the declared range. ``pool``: a
    :class:`Pool` of ``d`` whose first rows give the starting values (median over rows and,
    for a shared gain, links).
    """
    ranges = dict(ranges or {})
    names = list(names)
    if not names:
        raise UserError("'--tune' needs at least one option to tune")
    if len(set(names)) != len(names):
        raise UserError(f"'--tune' names an option twice: {', '.join(names)}")
    for name in ranges:
        if name not in names:
            raise UserError(f"'--range' {name}: not among the tuned options ({', '.join(names)})")
    pool = pool if pool is not None else Pool.draw(d, 1, d.seed)
    m = int(np.asarray(pool.batch.q0).shape[1]) - 1
    gains = any(_knob_target(n, m)[0] in ("P", "D") for n in names)
    for axis in ("profile", "preset", "case") if gains else ("profile",):
        if axis in d.axes:  # each value of the axis sets the controller's values: no one start
            raise UserError(f"'--tune': {d.source} sweeps '{axis}' as an axis; tune on one {axis} at a time")
    for name in names:
        param, link = _knob_target(name, m)
        if link is not None and param in names:
            raise UserError(f"'--tune' names both {param} (shared) and {name} (link {link + 1}): choose one")
    knobs = []
    for name in names:
        param, link = _knob_target(name, m)
        if param is None or BY_NAME[param].kind == "switch" or param in EXCLUDED:
            why = (
                "a switch (true/false), not a continuous option"
                if param is not None and BY_NAME[param].kind == "switch"
                else "a success tolerance: it defines success, not the controller"
                if param in EXCLUDED
                else "not a controller option"
            )
            raise UserError(f"'--tune' {name}: {why}; tunable: {', '.join(TUNABLE)}, P_i, D_i (i = 1..{m})")
        axes = [a for a in d.axes if a == name or a == param or (a[:2] == param + "_" and link is None)]
        if axes:
            raise UserError(f"'--tune' {name}: {d.source} sweeps it as an axis ({', '.join(axes)}); remove the axis")
        p = BY_NAME[param]
        col = np.asarray(getattr(pool.batch.ctrl, param), float)
        start = float(np.median(col if link is None else col[:, link]))
        if name in ranges:
            lo, hi = (float(v) for v in ranges[name])
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise UserError(f"'--range' {name}={lo:g}:{hi:g}: needs finite lo < hi")
            try:  # each end an accepted value: an option declared > 0 takes no 0
                check_values(param, [lo, hi])
            except UserError:
                raise UserError(
                    f"'--range' {name}={lo:g}:{hi:g} is outside the declared range: {param} {p.accepted()}"
                ) from None
        elif p.lo is not None and p.hi is not None:
            lo, hi = float(p.lo), float(p.hi)
        elif math.isfinite(start) and start > 0:
            lo, hi = start / 4, start * 4
        else:
            raise UserError(f"'--tune' {name}: starts at {start:g}; give its interval with --range {name}=LO:HI")
        log = p.hi is None and lo > 0
        if not lo < start < hi:
            raise UserError(f"'--tune' {name}: the start {start:g} lies outside its interval [{lo:g}, {hi:g}]")
        knobs.append(Knob(name, param, link, lo, hi, log, start))
    return Space(tuple(knobs))


def parse_range(text: str, flag: str = "--range", example: str = "eta1=0.3:0.9"):
    """``'eta1=0.3:0.9'`` -> ``('eta1', (0.3, 0.9))``; a refusal names ``flag``."""
    try:
        name, rest = text.split("=", 1)
        lo, hi = rest.split(":")
        return name.strip(), (float(lo), float(hi))
    except ValueError:
        raise UserError(f"'{flag}' takes NAME=LO:HI, e.g. {example}, got {text!r}") from None


def parse_ranges(texts, flag: str = "--range", example: str = "eta1=0.3:0.9") -> dict:
    """``{name: (lo, hi)}`` of repeated ``flag`` values (:func:`parse_range`), each name once."""
    out = {}
    for text in texts or ():
        name, r = parse_range(text, flag, example)
        if name in out:
            raise UserError(f"'{flag}' names {name} twice")
        out[name] = r
    return out


# --- the conditions ------------------------------------------------------------------------


def reseeded(d, seed: int, n_rows: int):
    """Definition ``d`` with seed ``seed`` and enough draws per grid point for ``n_rows`` rows."""
    n_grid = max(1, len(d.rows) // d.run.samples)
    samples = -(-int(n_rows) // n_grid)
    return dataclasses.replace(d, seed=int(seed), run=dataclasses.replace(d.run, samples=samples), _bases={})


def accepted_bounds(axis: str):
    """``(lo, hi, lo_open, hi_open, words)``: the values sweep axis ``axis`` accepts (its
    declaration's range; a relative model error > -1; else any finite value)."""
    from .loop import BY_NAME as HW_BY_NAME
    from .sweep.definition import hw_option

    param = axis[0] if axis[:2] in ("P_", "D_") and axis[2:].isdigit() else axis
    p = BY_NAME.get(param) or HW_BY_NAME.get(hw_option(axis) or "")
    if p is not None and p.kind != "switch":
        lo, hi = -math.inf if p.lo is None else float(p.lo), math.inf if p.hi is None else float(p.hi)
        return lo, hi, p.lo_open, p.hi_open, p.accepted()
    if axis.startswith("model_error"):
        return -1.0, math.inf, True, False, "> -1"
    if axis == "dist_t0":
        return 0.0, math.inf, False, False, ">= 0"
    return -math.inf, math.inf, False, False, "finite"


def _replaced(d, axes: dict, source: str):
    """Definition ``d`` with the axes ``axes`` (tables of :meth:`Axis.to_dict`) in place of its
    own, named ``source`` (in its messages too), validated as a file is."""
    from .sweep import load_definition

    raw = d.to_dict()
    raw.update(source=source, axes={**raw["axes"], **axes})
    return load_definition(raw)


def _axis_text(ax: dict) -> str:
    if ax["kind"] == "uniform":
        return f"uniform in [{ax['low']:.6g}, {ax['high']:.6g})"
    return f"normal (mean {ax['mean']:.6g}, std {ax['std']:.6g}) in [{ax['low']:.6g}, {ax['high']:.6g}]"


def ranged(d, ranges: dict, flag: str):
    """``d`` with each random axis of ``ranges`` (``{axis: (lo, hi)}``) drawn uniform in
    ``[lo, hi)`` instead (a normal axis too); the refusals name ``flag``."""
    axes = {}
    for axis, (lo, hi) in ranges.items():
        if axis not in d.random_axes:
            raise UserError(
                f"'{flag}' {axis}: not a random axis of {d.source}; its random axes: {', '.join(d.random_axes)}"
            )
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise UserError(f"'{flag}' {axis}={lo:g}:{hi:g}: needs finite LO < HI")
        a_lo, a_hi, lo_open, hi_open, words = accepted_bounds(axis)
        if lo < a_lo or (lo_open and lo == a_lo) or hi > a_hi or (hi_open and hi == a_hi):
            raise UserError(f"'{flag}' {axis}={lo:g}:{hi:g}: outside the values {axis} accepts ({words})")
        axes[axis] = dict(kind="uniform", low=float(lo), high=float(hi))
    text = ", ".join(f"{a} {_axis_text(ax)}" for a, ax in axes.items())
    try:
        return _replaced(d, axes, f"{d.source} with {flag} {text}")
    except UserError as e:
        raise UserError(f"'{flag}' {text}: {e}") from None


def default_shift(d) -> dict:
    """The default shift of ``d``: each random axis at twice its half-width around its centre
    (uniform: ``[c - 2 h, c + 2 h]``; normal: twice its std and its bounds' distances from the
    mean), clipped to the values the axis accepts (:func:`accepted_bounds`). Returns the axes'
    tables (:meth:`Axis.to_dict`)."""
    out = {}
    for name in d.random_axes:
        ax = d.axes[name]
        c = (ax.low + ax.high) / 2 if ax.kind == "uniform" else ax.mean
        a_lo, a_hi, lo_open, hi_open, _ = accepted_bounds(name)
        lo, hi = (float(f"{x:.12g}") for x in (c - 2 * (c - ax.low), c + 2 * (ax.high - c)))  # 0.6, not 0.59999..
        lo = max(lo, np.nextafter(a_lo, math.inf) if lo_open else a_lo)
        hi = min(hi, np.nextafter(a_hi, -math.inf) if hi_open else a_hi)
        if ax.kind == "uniform":
            out[name] = dict(kind="uniform", low=float(lo), high=float(hi))
        else:
            out[name] = dict(kind="normal", mean=ax.mean, std=2 * ax.std, low=float(lo), high=float(hi))
    return out


def _same_run(other, d, flag: str):
    """``other`` (a definition) when its rows run ``d``'s step and horizon, else a refusal."""
    if (other.run.dt, other.run.t_final) != (d.run.dt, d.run.t_final):
        raise UserError(
            f"'{flag}' {other.source}: runs dt = {other.run.dt:g} s, t_final = {other.run.t_final:g} s; "
            f"{d.source} runs dt = {d.run.dt:g} s, t_final = {d.run.t_final:g} s: use the same [run] dt and t_final"
        )
    return other


def conditions(d, names, ranges=None, objective: str = "mean", train=None, widen=None, shift=None, shift_file=None):
    """The run's :class:`Risk` and the definitions of its training and shifted rows, checked
    (one-line refusals naming the flag): training rows from ``train`` (a sweep file; default
    ``d``) with the random axes of ``widen`` (``{axis: (lo, hi)}``) replaced; shifted rows from
    ``shift_file`` (default ``d``) with the axes of ``shift`` replaced, or, with neither,
    :func:`default_shift` of ``d``. The tuned ``names`` (with ``ranges``) must be tunable on
    each (:func:`make_space`). Returns ``(risk, train_d, shift_d)``."""
    from .sweep import load_definition

    train_d = d if train is None else _same_run(load_definition(train), d, "--train-file")
    if widen:
        train_d = ranged(train_d, widen, "--widen")
    shift_d = d if shift_file is None else _same_run(load_definition(shift_file), d, "--shift-file")
    if shift:
        shift_d = ranged(shift_d, shift, "--shift")
    elif shift_file is None:
        axes = default_shift(d)
        text = ", ".join(f"{a} {_axis_text(ax)}" for a, ax in axes.items())
        try:
            shift_d = _replaced(d, axes, f"{d.source} shifted (twice each random axis's half-width): {text}")
        except UserError as e:
            raise UserError(f"the default shift ({text}) gives invalid rows: {e}; name one with --shift") from None
    pool = Pool.draw(d, 1, d.seed + 1)
    for other, flag in ((train_d, "--train-file"), (shift_d, "--shift-file")):
        if other is not d:  # the same arm's links, and the tuned options no axes there
            m, m_other = (np.asarray(x.batch.q0).shape[1] for x in (pool, Pool.draw(other, 1, other.seed + 1)))
            if m_other != m:
                raise UserError(f"'{flag}' {other.source}: has {m_other} joints, {d.source} {m}; use one link count")
            make_space(other, names, ranges, pool)
    return parse_objective(objective, d, *([train_d] if train_d is not d else [])), train_d, shift_d


@dataclasses.dataclass
class Pool:
    """Rows of a sweep and their stacked scenario (NumPy leaves, one row per trajectory)."""

    definition: object
    rows: pd.DataFrame
    batch: object

    @classmethod
    def draw(cls, d, n_rows: int, seed: int) -> Pool:
        """The first ``n_rows`` rows of ``d`` drawn with ``seed`` (all of them if ``n_rows`` is 0)."""
        from .sweep.rows import rows_scenario

        dd = reseeded(d, seed, n_rows) if n_rows else d
        rows = dd.rows.iloc[: n_rows or None].reset_index(drop=True)
        if "preset" in rows and rows["preset"].nunique() > 1:
            raise UserError(f"{d.source}: tuning needs one link count; the preset axis mixes them")
        batch, _ = rows_scenario(dd, rows)
        return cls(dd, rows, jax.tree.map(np.asarray, batch))

    def __len__(self) -> int:
        return len(self.rows)

    def levels(self, axis: str) -> np.ndarray:
        """Each row's level of grid axis ``axis``, as integer codes."""
        return pd.factorize(self.rows[axis])[0]


def draw_pools(d, train_d, shift_d, s, held_out_rows: int) -> dict:
    """The rows of a tuning run (:class:`Pool`): ``train`` from ``train_d`` (seed + 1),
    ``valid`` and ``held`` from ``d`` (+ 2, + 3), ``shifted`` from ``shift_d`` (+ 4), and
    ``fresh``, rows of the training distribution no method saw: ``held`` when ``train_d`` is
    ``d``, else drawn from ``train_d`` (+ 5)."""
    pools = dict(
        train=Pool.draw(train_d, s.train_rows, train_d.seed + 1),
        valid=Pool.draw(d, s.check_rows, d.seed + 2),
        held=Pool.draw(d, held_out_rows, d.seed + 3),
        shifted=Pool.draw(shift_d, held_out_rows, shift_d.seed + 4),
    )
    pools["fresh"] = pools["held"] if train_d is d else Pool.draw(train_d, held_out_rows, train_d.seed + 5)
    return pools


# --- the objective -------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Risk:
    """How the row scores of one candidate become its objective (lower is better): ``mean``;
    ``cvar`` at ``alpha``, the mean of the worst ``ceil(alpha n)`` of its ``n`` scores; ``worst``
    level of grid axis ``axis``, the largest of the per-level mean scores."""

    kind: str = "mean"
    alpha: float = 1.0
    axis: str | None = None

    def __str__(self) -> str:
        return {"mean": "mean", "cvar": f"cvar:{self.alpha:g}", "worst": f"worst:{self.axis}"}[self.kind]

    def __call__(self, scores, levels=None):
        """The objective of scores ``(..., n)`` (one value per row of the last axis), shape
        ``(...)``; ``levels`` (n,): each row's level of ``axis`` (any labels), for ``worst``."""
        s = np.asarray(scores, float)
        if self.kind == "mean":
            return s.mean(axis=-1)
        if self.kind == "cvar":
            k = max(1, math.ceil(round(self.alpha * s.shape[-1], 9)))  # 0.1 * 30 is 3.0000000000000004
            return np.sort(s, axis=-1)[..., -k:].mean(axis=-1)
        levels = np.asarray(levels)
        return np.max([s[..., levels == v].mean(axis=-1) for v in np.unique(levels)], axis=0)


def parse_objective(text: str, *definitions) -> Risk:
    """``mean``, ``cvar:ALPHA`` (0 < ALPHA <= 1) or ``worst:AXIS``, AXIS a grid axis of every one
    of ``definitions`` (the judged sweep first, then the training one, if another)."""
    grid = [a for a, ax in definitions[0].axes.items() if ax.kind == "grid"]
    accepted = "mean, cvar:ALPHA (0 < ALPHA <= 1), worst:AXIS (AXIS a grid axis of the sweep file: " + (
        f"{', '.join(grid)})" if grid else "it has none)"
    )
    kind, _, arg = str(text).partition(":")
    if kind == "mean" and not arg:
        return Risk()
    if kind == "cvar":
        try:
            alpha = float(arg)
        except ValueError:
            alpha = math.nan
        if 0 < alpha <= 1:
            return Risk("cvar", alpha)
    if kind == "worst":
        for d in definitions:
            if d.axes.get(arg) is None or d.axes[arg].kind != "grid":
                raise UserError(f"'--objective' {text}: {arg!r} is not a grid axis of {d.source}; accepted: {accepted}")
        return Risk("worst", axis=arg)
    raise UserError(f"'--objective' must be one of {accepted}, got {text!r}")


@dataclasses.dataclass(frozen=True)
class Objective:
    """Per-row score settings (see the module docstring): horizon ``t_final`` [s], torque
    bound ``tau_max`` [N m] and its weight ``w_tau``, the cost ``w_fail`` of a failure; and
    ``risk``, how a candidate's row scores become its objective."""

    t_final: float
    tau_max: float | None
    w_tau: float = 1.0
    w_fail: float = 3.0
    risk: Risk = Risk()

    def of(self, met: dict, pool: Pool, idx=None):
        """The objective of metrics ``met`` of rows ``idx`` of ``pool`` (all rows if None);
        ``met``'s arrays may have a leading candidate axis: ``(C, len(idx))``."""
        levels = None if self.risk.axis is None else pool.levels(self.risk.axis)
        return self.risk(row_scores(met, self), levels if idx is None or levels is None else levels[idx])


def row_scores(met: dict, obj: Objective) -> np.ndarray:
    """The score of every row of ``met`` (metrics of :func:`rollout_batch`); lower is better."""
    status = np.asarray(met["status"])
    ok = status == 0
    grade = np.array([GRADE[s] for s in STATUSES])[status]
    t = np.where(ok, np.asarray(met["t_converged"], float) / obj.t_final, obj.w_fail + grade)
    tau = np.asarray(met["max_abs_tau"], float)
    excess = obj.w_tau * np.maximum(0.0, tau / obj.tau_max - 1.0)
    return t + np.where(np.isfinite(excess), excess, obj.w_fail)  # a diverged row's NaN or inf: a failure's cost


# --- running candidates --------------------------------------------------------------------


def rollout_numpy(scn, n_steps: int) -> dict:
    """The metrics of :func:`rollout_batch` as NumPy arrays: what one call, or one Dask task, returns."""
    return {k: np.asarray(a) for k, a in rollout_batch(scn, n_steps).items()}


def local_rollouts(scenarios, n_steps: int) -> list:
    """The metrics of each stacked scenario, one call after another in this process."""
    return [rollout_numpy(scn, n_steps) for scn in scenarios]


@dataclasses.dataclass(frozen=True)
class DaskRollouts:
    """The stacked scenarios as tasks of a Dask ``client``, each cut into tasks of ``rows``
    rows (an iteration's candidate on its rows), gathered in order. A row's metrics do not
    depend on the batch it runs in, so they equal :func:`local_rollouts`' bit for bit; a task
    whose worker is lost runs again elsewhere with the same result."""

    client: object
    rows: int

    def __call__(self, scenarios, n_steps: int) -> list:
        from .cluster import dask_map

        cut = [(scn, s) for scn in scenarios for s in range(0, len(scn.q0), self.rows)]
        parts = [jax.tree.map(lambda a, s=s: a[s : s + self.rows], scn) for scn, s in cut]
        return dask_map(self.client, rollout_numpy, parts, n_steps=n_steps)


@contextlib.contextmanager
def rollouts_on(executor: str, scheduler=None, rows: int = 1):
    """The rollouts of an :class:`Evaluator` on ``executor``: ``local`` (:func:`local_rollouts`)
    or ``dask`` (:class:`DaskRollouts` of ``rows`` rows per task on the client of
    :func:`~pmlum_jax.cluster.dask_client`, closed at the end)."""
    if executor == "local":
        yield local_rollouts
        return
    from .cluster import dask_client

    client, cluster = dask_client(scheduler)
    try:
        yield DaskRollouts(client, int(rows))
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


class Evaluator:
    """Runs (row, parameter) pairs through :func:`rollout_batch` in calls of one fixed shape
    (``batch`` rows, the last call padded), so one compile serves a whole study. ``rollouts``
    runs a run's calls: :func:`local_rollouts` (default) or :class:`DaskRollouts`."""

    def __init__(self, space: Space, batch: int, n_steps: int, rollouts=local_rollouts):
        self.space, self.batch, self.n_steps = space, int(batch), int(n_steps)
        self.execute = rollouts
        self.rollouts = 0  # rows run, padding excluded
        self.seconds = 0.0

    def scenario(self, pool: Pool, idx, X=None):
        """The stacked scenario of rows ``idx`` of ``pool`` with parameters ``X`` (len(idx), k)
        written into their controller leaves (``None``: the rows' own values)."""
        scn = jax.tree.map(lambda a: a[idx], pool.batch)
        if X is None:
            return scn
        ctrl = scn.ctrl._asdict()
        for j, k in enumerate(self.space.knobs):
            a = np.array(ctrl[k.param], float)
            if a.ndim == 2 and k.link is None:
                a[:] = X[:, j, None]
            elif a.ndim == 2:
                a[:, k.link] = X[:, j]
            else:
                a = np.asarray(X[:, j], float)
            ctrl[k.param] = a.astype(np.asarray(ctrl[k.param]).dtype)
        return scn._replace(ctrl=type(scn.ctrl)(**ctrl))

    def run(self, pool: Pool, idx, X=None) -> dict:
        """Metrics (NumPy) of rows ``idx`` with parameters ``X`` (rows of parameter values)."""
        idx = np.asarray(idx)
        calls = []
        t0 = time.perf_counter()
        for s in range(0, len(idx), self.batch):
            part = idx[s : s + self.batch]
            n = len(part)
            pad = np.concatenate([np.arange(n), np.full(self.batch - n, n - 1)])
            Xp = None if X is None else np.asarray(X)[s : s + self.batch][pad]
            calls.append(self.scenario(pool, part[pad], Xp))
        out = self.execute(calls, self.n_steps)
        self.rollouts += len(idx)
        self.seconds += time.perf_counter() - t0
        return {k: np.concatenate([o[k] for o in out])[: len(idx)] for k in out[0]}

    def candidates(self, pool: Pool, idx, Z, obj: Objective) -> np.ndarray:
        """Objective of each candidate ``Z[c]`` (normalised points) on the same rows ``idx``
        (common random numbers); one batch when ``len(Z) * len(idx) == batch``."""
        Z = np.atleast_2d(Z)
        X = np.repeat(self.space.x(Z), len(idx), axis=0)
        met = self.run(pool, np.tile(idx, len(Z)), X)
        return obj.of({k: a.reshape(len(Z), len(idx), *a.shape[1:]) for k, a in met.items()}, pool, idx)


# --- the estimator and the methods ---------------------------------------------------------


def es_gradient(f_plus, f_minus, eps, sigma: float) -> np.ndarray:
    """Antithetic estimate of the gradient of ``F_s(z) = E f(z + s eps)``:
    ``sum_j (f(z + s eps_j) - f(z - s eps_j)) eps_j / (2 s P)``; ``eps`` (P, k)."""
    return ((np.asarray(f_plus) - np.asarray(f_minus))[:, None] * eps).sum(0) / (2 * sigma * len(eps))


class ES:
    """Antithetic ES on the smoothed objective, Adam (optax) on the normalised parameters."""

    name = "es"

    def __init__(self, z0, pairs: int, sigma: float, lr: float):
        import optax

        self.z, self.pairs, self.sigma, self.lr = np.asarray(z0, float), int(pairs), float(sigma), float(lr)
        self.opt = optax.adam(self.lr)
        self.state = jax.tree.map(np.asarray, self.opt.init(self.z))

    def ask(self, rng):
        self.eps = rng.standard_normal((self.pairs, self.z.size))
        return np.concatenate([self.z + self.sigma * self.eps, self.z - self.sigma * self.eps])

    def tell(self, F):
        import optax

        g = es_gradient(F[: self.pairs], F[self.pairs :], self.eps, self.sigma)
        upd, state = self.opt.update(g, self.state, self.z)
        self.z = np.asarray(optax.apply_updates(self.z, upd))
        self.state = jax.tree.map(np.asarray, state)
        return float(np.mean(F))  # the smoothed objective at the mean, estimated on this minibatch

    def center(self):
        return self.z

    def __getstate__(self):  # a checkpoint: the optimiser is rebuilt from lr
        return {k: v for k, v in self.__dict__.items() if k != "opt"}

    def __setstate__(self, s):
        import optax

        self.__dict__.update(s)
        self.opt = optax.adam(self.lr)


class CMA:
    """CMA-ES (the ``cma`` package) in the normalised space, population ``2 P``."""

    name = "cma"

    def __init__(self, z0, popsize: int, sigma0: float, seed: int):
        import cma

        self.es = cma.CMAEvolutionStrategy(
            list(np.asarray(z0, float)), sigma0, {"popsize": popsize, "seed": seed + 1, "verbose": -9}
        )

    def ask(self, rng):
        self.X = self.es.ask()
        return np.asarray(self.X)

    def tell(self, F):
        self.es.tell(self.X, [float(v) for v in F])
        return float(np.mean(F))

    def center(self):
        return np.asarray(self.es.mean, float)


class Random:
    """Random search: candidates uniform in each interval (log-uniform on a log coordinate),
    the best by its score on its iteration's rows kept."""

    name = "random"

    def __init__(self, z0, n: int):
        self.n, self.best, self.best_f = int(n), np.asarray(z0, float), math.inf

    def ask(self, rng):
        u = rng.uniform(1e-6, 1 - 1e-6, (self.n, self.best.size))
        return np.log(u) - np.log1p(-u)

    def tell(self, F):
        return float(np.min(F))  # the best candidate kept is updated by run_method

    def center(self):
        return self.best


@dataclasses.dataclass(frozen=True)
class Settings:
    """Sizes of a tuning run: ``iters`` iterations, ``rows`` training rows per iteration
    (drawn in turn from ``train_rows``), ``pairs`` perturbation pairs (``2 pairs`` candidates
    per iteration; batch ``2 pairs rows``), ES step ``sigma`` and Adam ``lr`` in the
    normalised space, a validation check of ``check_rows`` rows every ``check_every``
    iterations, ``seed``."""

    iters: int = 100
    train_rows: int = 1000
    rows: int = 64
    pairs: int = 4
    sigma: float = 0.3
    lr: float = 0.1
    check_every: int = 10
    check_rows: int = 512
    seed: int = 0

    @property
    def batch(self) -> int:
        return 2 * self.pairs * self.rows

    def check(self):
        for name in ("iters", "train_rows", "rows", "pairs", "check_every", "check_rows"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise UserError(f"'--{name.replace('_', '-')}' must be an integer >= 1, got {v}")
        if self.rows > self.train_rows:  # an iteration's rows would repeat training rows
            raise UserError(
                f"'--rows' (training rows per iteration, {self.rows}) must be at most '--train-rows' "
                f"(the training rows they are drawn from, {self.train_rows})"
            )
        for name in ("sigma", "lr"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise UserError(f"'--{name}' must be a finite number > 0, got {v:g}")
        if self.seed < 0:
            raise UserError(f"'--seed' must be >= 0, got {self.seed}")


def make_method(name: str, space: Space, s: Settings):
    if name == "es":
        return ES(space.z0, s.pairs, s.sigma, s.lr)
    if name == "cma":
        return CMA(space.z0, 2 * s.pairs, s.sigma, s.seed)
    if name == "random":
        return Random(space.z0, 2 * s.pairs)
    raise UserError(f"'--method' must be one of {', '.join(METHODS + ('all',))}, got {name!r}")


@dataclasses.dataclass
class Trace:
    """What a run did: per iteration its objective (``objective``) and normalised point
    (``path``, the parameters then); the validation checks ``(iteration, objective, z)``;
    the best checked point; rollouts used and wall time."""

    method: str
    objective: list = dataclasses.field(default_factory=list)
    path: list = dataclasses.field(default_factory=list)
    checks: list = dataclasses.field(default_factory=list)
    best_z: np.ndarray | None = None
    best_f: float = math.inf
    rollouts: int = 0
    seconds: float = 0.0
    done: bool = False
    tau_max: float | None = None

    @property
    def iterations(self) -> int:
        return len(self.objective)


def _rows_of(it: int, n_rows: int, pool_size: int, seed: int) -> np.ndarray:
    """Training rows of iteration ``it``: consecutive slices of a fresh permutation per epoch."""
    pos = it * n_rows + np.arange(n_rows)
    epochs = pos // pool_size
    perms = {e: np.random.default_rng([seed, 7, int(e)]).permutation(pool_size) for e in np.unique(epochs)}
    return np.array([perms[e][p] for e, p in zip(epochs, pos % pool_size)])


def run_method(
    name: str,
    space: Space,
    train: Pool,
    valid: Pool,
    ev: Evaluator,
    obj: Objective,
    s: Settings,
    *,
    checkpoint: Path | None = None,
    progress: bool = True,
    on_interrupt=None,
) -> Trace:
    """Run method ``name`` (``es``, ``cma`` or ``random``) for ``s.iters`` iterations.

    ``obj.tau_max`` None: the torque bound is the start's p95 of ``max_abs_tau`` on the
    validation rows, measured by the first check. A ``checkpoint``
    file is written after every iteration and resumed from when it exists (same run).
    ``on_interrupt(trace)`` is called on Ctrl-C before it propagates.
    """
    from tqdm.auto import tqdm

    method, trace = make_method(name, space, s), Trace(name)
    if checkpoint is not None and Path(checkpoint).exists():
        with open(checkpoint, "rb") as f:
            method, trace = pickle.load(f)
        if trace.done:  # a finished run: its wall time and rollouts stay as they were
            return trace

    def check(z, it):
        nonlocal obj
        met = ev.run(valid, np.arange(len(valid)), np.repeat(space.x(z), len(valid), axis=0))
        if obj.tau_max is None:
            obj = dataclasses.replace(obj, tau_max=float(np.quantile(met["max_abs_tau"], 0.95)))
        trace.tau_max = obj.tau_max
        f = float(obj.of(met, valid))
        trace.checks.append((it, f, np.array(z)))
        if f < trace.best_f:
            trace.best_f, trace.best_z = f, np.array(z)

    if trace.tau_max is not None:
        obj = dataclasses.replace(obj, tau_max=trace.tau_max)
    rollouts0, t0 = ev.rollouts - trace.rollouts, time.perf_counter() - trace.seconds

    def save():
        trace.rollouts, trace.seconds = ev.rollouts - rollouts0, time.perf_counter() - t0
        if checkpoint is not None:
            tmp = Path(checkpoint).with_name(f".{Path(checkpoint).name}.{os.getpid()}.tmp")
            with open(tmp, "wb") as f:
                pickle.dump((method, trace), f)
            os.replace(tmp, checkpoint)

    bar = tqdm(
        total=s.iters, initial=trace.iterations, desc=f"tune {name}", unit="it", disable=not progress, leave=False
    )

    def due(it):  # the iterations after which the validation rows are run
        return it == 0 or it % s.check_every == 0 or it == s.iters

    try:
        if due(trace.iterations) and (not trace.checks or trace.checks[-1][0] != trace.iterations):
            check(method.center(), trace.iterations)  # the start, or a check an interrupt cut short
            save()
        while trace.iterations < s.iters:
            it = trace.iterations
            rng = np.random.default_rng([s.seed, METHODS.index(name), it])
            Z = method.ask(rng)
            F = ev.candidates(train, _rows_of(it, s.rows, len(train), s.seed), Z, obj)
            center = np.array(method.center())
            if name == "random" and F.min() < method.best_f:
                method.best_f, method.best = float(F.min()), np.array(Z[int(np.argmin(F))])
            f_mean = method.tell(F)
            trace.path.append(center)
            trace.objective.append(f_mean)
            save()  # before the check: a resumed run runs a check that did not finish
            if due(it + 1):
                check(method.center(), it + 1)
                save()
            bar.update(1)
            bar.set_postfix(objective=f"{trace.objective[-1]:.4f}", best=f"{trace.best_f:.4f}")
    except KeyboardInterrupt:
        bar.close()
        save()
        if on_interrupt is not None:
            on_interrupt(trace)
        raise
    bar.close()
    trace.done = True
    save()
    return trace


# --- judging on held-out rows --------------------------------------------------------------


def summary(met: dict, ref: dict | None = None) -> dict:
    """Held-out success (Wilson 95 % interval), t_converged median and p95 (converged rows),
    p95 of max_abs_tau, statuses; against ``ref`` (the defaults on the same rows): exact
    McNemar on success and Wilcoxon signed-rank on t_converged of the rows both converge."""
    from scipy.stats import binomtest, wilcoxon

    from .stats import wilson_interval

    st = np.asarray(met["status"])
    ok = st == 0
    n, k = len(ok), int(ok.sum())
    lo, hi = wilson_interval(k, n)
    tc = np.asarray(met["t_converged"], float)
    out = dict(
        n=n,
        converged=k,
        success=k / n,
        ci_lo=lo,
        ci_hi=hi,
        t_conv_median=float(np.median(tc[ok])) if k else math.nan,
        t_conv_p95=float(np.quantile(tc[ok], 0.95)) if k else math.nan,
        tau_p95=float(np.quantile(np.asarray(met["max_abs_tau"], float), 0.95)),
        statuses=", ".join(f"{s} {int((st == i).sum())}" for i, s in enumerate(STATUSES) if (st == i).any()),
    )
    if ref is not None:
        ok0 = np.asarray(ref["status"]) == 0
        gain, loss = int(np.sum(ok & ~ok0)), int(np.sum(~ok & ok0))
        both = ok & ok0
        t0 = np.asarray(ref["t_converged"], float)
        diff = tc[both] - t0[both]
        out.update(
            only_this=gain,
            only_defaults=loss,
            mcnemar_p=float(binomtest(gain, gain + loss, 0.5).pvalue) if gain + loss else 1.0,
            both=int(both.sum()),
            t_ratio=float(np.median(tc[both]) / np.median(t0[both])) if both.any() else math.nan,
            wilcoxon_p=float(wilcoxon(diff).pvalue) if np.any(diff != 0) else 1.0,
        )
    return out


def run_at(ev: Evaluator, pool: Pool, z) -> dict:
    """Metrics of every row of ``pool`` at point ``z`` with the values of :meth:`Space.values`
    (those ``tuned.toml`` holds); ``z`` None: the rows' own parameters, i.e. the defaults."""
    X = None if z is None else np.repeat([list(ev.space.values(z).values())], len(pool), axis=0)
    return ev.run(pool, np.arange(len(pool)), X)


def compare(ev: Evaluator, held: Pool, settings: dict) -> tuple[pd.DataFrame, dict]:
    """Each setting (``{label: z or None}``, :func:`run_at`; the defaults, None, first) on
    every row of ``held``; returns the table and the metrics."""
    mets, rows = {}, []
    ref = None
    for label, z in settings.items():
        mets[label] = met = run_at(ev, held, z)
        rows.append(dict(setting=label, **summary(met, ref)))
        ref = met if ref is None else ref
    return pd.DataFrame(rows), mets


def _objective(obj: Objective, met: dict, pool: Pool) -> float:
    """``obj`` on every row of ``pool``; NaN where the rows lack the grid axis of a ``worst`` objective."""
    return math.nan if obj.risk.axis not in (None, *pool.rows.columns) else float(obj.of(met, pool))


def ood_table(ev: Evaluator, obj: Objective, pools: dict, settings: dict, held: tuple) -> pd.DataFrame:
    """Each setting on the held-out rows (``held``: :func:`compare`'s table and metrics there)
    and on the shifted rows, side by side: success (Wilson 95 % interval) and objective on
    both, and on the shifted rows the exact McNemar test against the defaults."""
    table, mets = held
    s_table, s_mets = compare(ev, pools["shifted"], settings)
    out = pd.DataFrame(dict(setting=table["setting"]))
    for where, tab, m, pool in (("held", table, mets, pools["held"]), ("shifted", s_table, s_mets, pools["shifted"])):
        for col in ("n", "success", "ci_lo", "ci_hi"):
            out[f"{where}_{col}"] = tab[col].to_numpy()
        out[f"{where}_objective"] = [_objective(obj, m[label], pool) for label in settings]
    for col in ("only_this", "only_defaults", "mcnemar_p", "statuses"):
        out[f"shifted_{col}"] = s_table[col].to_numpy()
    return out


def bias_table(ev: Evaluator, obj: Objective, pools: dict, traces: list, fresh_mets: dict, n_boot: int = 1000):
    """The simulation optimization bias (Muratore et al., SPOTA) of each method's result: its
    objective on fresh rows of its training distribution (``pools["fresh"]``; their metrics in
    ``fresh_mets`` where already run) minus that on its own training rows (> 0: it looks better
    on the rows it was tuned on than it is), with a percentile bootstrap 95 % interval
    (``n_boot`` resamples of both row sets, seed 0)."""
    train, fresh = pools["train"], pools["fresh"]
    levels = [None if obj.risk.axis is None else p.levels(obj.risk.axis) for p in (train, fresh)]
    rng = np.random.default_rng(0)
    rows = []
    for tr in traces:
        scores = [
            row_scores(run_at(ev, train, tr.best_z), obj),
            row_scores(fresh_mets.get(tr.method) or run_at(ev, fresh, tr.best_z), obj),
        ]
        j_train, j_fresh = (float(obj.risk(sc, lv)) for sc, lv in zip(scores, levels))
        boot = []
        for _ in range(n_boot):
            j = []
            for sc, lv in zip(scores, levels):
                i = rng.integers(0, len(sc), len(sc))
                j.append(obj.risk(sc[i], None if lv is None else lv[i]))
            boot.append(j[1] - j[0])
        lo, hi = np.quantile(boot, [0.025, 0.975])
        rows.append(
            dict(
                method=tr.method,
                objective=str(obj.risk),
                train_rows=len(train),
                fresh_rows=len(fresh),
                train_objective=j_train,
                fresh_objective=j_fresh,
                bias=j_fresh - j_train,
                bias_ci_lo=float(lo),
                bias_ci_hi=float(hi),
            )
        )
    return pd.DataFrame(rows)


# --- output --------------------------------------------------------------------------------


def ood_text(pools: dict, ood: pd.DataFrame, bias: pd.DataFrame) -> str:
    """``ood.md`` (and what ``pmlum tune`` prints): where the held-out and shifted rows come
    from, :func:`ood_table` and :func:`bias_table`."""
    held, shifted, train, fresh = (pools[k] for k in ("held", "shifted", "train", "fresh"))
    return "\n".join(
        [
            f"Held-out rows: {len(held)} of {held.definition.source}; shifted rows: {len(shifted)} of "
            f"{shifted.definition.source}. Success (Wilson 95 % interval) and objective ({bias['objective'][0]}, "
            "lower is better) on each; on the shifted rows, rows gained and lost against the defaults (exact McNemar).",
            "",
            ood.to_markdown(index=False, floatfmt=".4g"),
            "",
            f"Simulation optimization bias (SPOTA): each result's objective on {len(fresh)} fresh rows of its "
            f"training distribution ({train.definition.source}) minus that on its {len(train)} training rows "
            "(> 0: it looks better on the rows it was tuned on than it is; bootstrap 95 % interval).",
            "",
            bias.to_markdown(index=False, floatfmt=".4g"),
        ]
    )


def base_values(space: Space, z, pool: Pool) -> dict:
    """The ``[base]`` entries of point ``z``: scalars, and every link's gain where one is tuned."""
    out = {}
    vals = space.values(z)
    for k in space.knobs:
        v = vals[k.name]
        if k.link is None:
            out[k.param] = v
        else:
            col = np.asarray(getattr(pool.batch.ctrl, k.param), float)
            cur = out.get(k.param) or [float(np.median(col[:, i])) for i in range(col.shape[1])]
            cur[k.link] = v
            out[k.param] = cur
    return out


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if math.isnan(float(v)):
        raise ValueError("a tuned value is NaN")  # TOML's nan would not be read back as a parameter
    return repr(float(v)) if math.isfinite(float(v)) else ("inf" if v > 0 else "-inf")


def tuned_toml(values: dict, profile: str, info: dict) -> str:
    """A parameter file: ``[tuning]`` (what produced it) and ``[base]`` (the profile and the
    tuned values), read by ``pmlum simulate --params``, ``pmlum sweep --params`` and usable
    as a sweep's ``[base]``."""
    lines = ["# Written by pmlum tune; use with --params, or copy [base] into a sweep file.", "", "[tuning]"]
    lines += [f"{k} = {_toml_value(v)}" for k, v in info.items() if v is not None]
    lines += ["", "[base]", f'profile = "{profile}"']
    lines += [f"{k} = {_toml_value(v)}" for k, v in values.items()]
    return "\n".join(lines) + "\n"


def fingerprint(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def run_key(d, space: Space, s: Settings, **more) -> dict:
    """What a tuning run's result depends on: the sweep definition, the knobs, the settings and
    ``more``; its :func:`fingerprint` names the run's folder contents and checkpoints."""
    return dict(
        definition=d.hash, knobs=[dataclasses.asdict(k) for k in space.knobs], settings=dataclasses.asdict(s), **more
    )


def history_frame(space: Space, trace: Trace) -> pd.DataFrame:
    """One row per iteration: objective and the parameters then (values, not z)."""
    X = space.x(np.array(trace.path)) if trace.path else np.zeros((0, len(space.knobs)))
    df = pd.DataFrame(X, columns=space.names)
    df.insert(0, "objective", trace.objective)
    df.insert(0, "iteration", np.arange(len(df)))
    df.insert(0, "method", trace.method)
    return df


def checks_frame(space: Space, trace: Trace) -> pd.DataFrame:
    rows = [dict(method=trace.method, iteration=it, validation=f, **space.values(z)) for it, f, z in trace.checks]
    return pd.DataFrame(rows, columns=["method", "iteration", "validation", *space.names])


def chosen_checks(checks: pd.DataFrame) -> pd.DataFrame:
    """Each method's chosen check (its output): the lowest finite validation objective, the
    first of equals (as :func:`run_method` keeps it); one row per method, from :func:`checks_frame` rows."""
    ok = checks[np.isfinite(checks["validation"].to_numpy(float))].reset_index(drop=True)
    return ok.loc[ok.groupby("method", sort=False)["validation"].idxmin()].reset_index(drop=True)


def plot_progress(space: Space, history: pd.DataFrame, checks: pd.DataFrame, title=""):
    """Objective per iteration (training minibatch, and validation checks) and the
    parameters' paths, one panel per tuned option with its unit; each method's chosen check
    is marked at its iteration. Drawn from the tables alone (:func:`history_frame`,
    :func:`checks_frame` rows, as ``history.csv`` and ``checks.csv`` hold them). Returns the Figure."""
    from matplotlib.ticker import MaxNLocator

    from .plots import log_ticks, plt

    methods = list(dict.fromkeys(history["method"]))
    methods += [m for m in dict.fromkeys(checks["method"]) if m not in methods]
    best = chosen_checks(checks).set_index("method")
    k = len(space.knobs)
    cols = min(4, k)
    rows_p = -(-k // cols)
    fig = plt.figure(figsize=(4.0 * max(cols, 2), 3.4 + 2.6 * rows_p), layout="constrained")
    gs = fig.add_gridspec(1 + rows_p, max(cols, 2), height_ratios=[1.3] + [1] * rows_p)
    ax = fig.add_subplot(gs[0, :])
    ring = dict(ls="", marker="o", ms=11, mfc="none", mec="k", mew=1.3)
    shown = []
    for i, m in enumerate(methods):
        h, c = history[history["method"] == m], checks[checks["method"] == m]
        label = f"{LABELS[m]}: training minibatch"
        ax.plot(h["iteration"] + 1, h["objective"], color=f"C{i}", lw=0.8, alpha=0.6, label=label)
        if len(c):
            ax.plot(
                c["iteration"],
                c["validation"],
                "o-",
                color=f"C{i}",
                lw=1.8,
                ms=4,
                label=f"{LABELS[m]}: validation rows",
            )
        if m in best.index:
            ax.plot(best.loc[m, "iteration"], best.loc[m, "validation"], **ring)
        shown += [*h["objective"], *c["validation"]]
    ax.plot([], [], **ring, label="chosen check: the method's output")
    shown = np.asarray(shown, float)
    shown = shown[np.isfinite(shown)]
    if len(shown) and shown.min() > 0 and shown.max() > 3 * shown.min():  # random search's minibatch best
        ax.set_yscale("log")
        ax.set_ylim(0.9 * shown.min(), 1.1 * shown.max())
        log_ticks(ax.yaxis)
    ax.set_xlabel("iteration")
    ax.set_ylabel("objective (mean row score,\nlower is better)")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.005, 1.0))  # beside the curves, not on them
    if title:
        ax.set_title(title, fontsize=10)
    for j, kn in enumerate(space.knobs):
        bx = fig.add_subplot(gs[1 + j // cols, j % cols])
        for i, m in enumerate(methods):
            h, c = history[history["method"] == m], checks[checks["method"] == m]
            end = c[c["iteration"] == len(h)]  # the check after the last iteration: where the path ends
            it, x = (pd.concat([h[col], end[col]]) for col in ("iteration", kn.name))
            bx.plot(it, x, color=f"C{i}", lw=1.2)
            if m in best.index:
                bx.plot(best.loc[m, "iteration"], best.loc[m, kn.name], "o", color=f"C{i}", ms=5, mec="k", mew=0.6)
        bx.axhline(kn.start, color="0.5", ls=":", lw=1)
        if kn.log:
            bx.set_yscale("log")
            log_ticks(bx.yaxis)
        bx.set_ylabel(f"{kn.name} [{kn.unit}]" if kn.unit else f"{kn.name} [-]")
        bx.set_xlabel("iteration")
        bx.xaxis.set_major_locator(MaxNLocator(integer=True))
        bx.grid(alpha=0.3)
    return fig


# --- one call: what pmlum tune runs --------------------------------------------------------


def tune(
    definition,
    names,
    *,
    ranges=None,
    methods=("es",),
    settings: Settings | None = None,
    held_out_rows: int = 1024,
    tau_max: float | None = None,
    w_tau: float = 1.0,
    w_fail: float = 3.0,
    objective: str = "mean",
    train=None,
    widen=None,
    shift=None,
    shift_file=None,
    out=None,
    progress: bool = True,
    command: str = "",
    executor: str | None = None,
    scheduler: str | None = None,
) -> dict:
    """Tune ``names`` on sweep ``definition`` with ``methods`` and compare on held-out rows,
    in distribution and shifted.

    ``objective``: ``mean``, ``cvar:ALPHA`` or ``worst:AXIS`` (:func:`parse_objective`);
    ``train``, ``widen``, ``shift``, ``shift_file``: the training and shifted rows
    (:func:`conditions`). Returns ``dict(space, traces, table, ood, bias, metrics, values,
    chosen, paths, ...)``. With ``out``: writes ``tuned.toml`` (the result of the method with
    the lowest validation objective, ``chosen``; its ``[tuning]`` table names it),
    ``tuned_<method>.toml`` for each, ``comparison.csv``/``.md``, ``ood.csv``/``.md`` (held-out
    and shifted rows side by side, and the bias estimate), ``bias.csv``, ``history.csv``,
    ``checks.csv``, ``progress.png`` and a checkpoint per method (a second call with the same
    arguments resumes from it); a folder another tuning run is writing to is refused at once
    (:data:`LOCK_NAME`). Ctrl-C writes the best parameters so far to ``tuned.toml``, marked
    interrupted, and re-raises.
    ``executor``, ``scheduler``: where the rollouts run (:func:`~pmlum_jax.cluster.executor_of`;
    on Dask each candidate of an iteration is a task, :class:`DaskRollouts`), with the local
    run's result bit for bit.
    """
    from .cluster import executor_of
    from .sweep import load_definition

    executor = executor_of(executor, scheduler)
    s = settings or Settings()
    s.check()
    d = load_definition(definition)
    if not d.random_axes:
        raise UserError(f"{d.source}: has no random axes (uniform or normal): no rows to hold out")
    if tau_max is not None and not (math.isfinite(tau_max) and tau_max > 0):
        raise UserError(f"'--tau-max' must be a finite torque > 0 N m, got {tau_max:g}")
    if not (math.isfinite(w_tau) and w_tau >= 0) or not (math.isfinite(w_fail) and w_fail >= 1):
        raise UserError(f"'--w-tau' must be >= 0 and '--w-fail' >= 1, got {w_tau:g}, {w_fail:g}")
    if int(held_out_rows) < 1:
        raise UserError(f"'--held-out-rows' must be an integer >= 1, got {held_out_rows}")
    for m in methods:
        if m not in METHODS:
            raise UserError(f"'--method' must be one of {', '.join(METHODS + ('all',))}, got {m!r}")
    risk, train_d, shift_d = conditions(d, names, ranges, objective, train, widen, shift, shift_file)
    pools = draw_pools(d, train_d, shift_d, s, held_out_rows)
    space = make_space(d, names, ranges, pools["train"] if train_d is d else pools["valid"])
    more = {} if risk.kind == "mean" else dict(objective=str(risk))  # a mean run keeps its fingerprint
    more.update({} if train_d is d else dict(training=train_d.hash))
    key = run_key(d, space, s, held_out_rows=held_out_rows, tau_max=tau_max, w_tau=w_tau, w_fail=w_fail, **more)
    fp = fingerprint(key)
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
    # one run at a time writes a folder and its checkpoints
    lock = contextlib.nullcontext() if out is None else folder_lock(out, LOCK_NAME, "tuning run")
    with lock, rollouts_on(executor, scheduler, s.rows) as rollouts:
        ev = Evaluator(space, s.batch, d.run.n_steps, rollouts)
        if out is not None:
            stamp = out / "run.json"
            if stamp.exists() and _stamp_fingerprint(stamp) != fp:
                raise UserError(f"{out} holds another tuning run (other file or settings); use another --out")
            judged = dict(shift=dict(source=shift_d.source, hash=shift_d.hash))  # not in the fingerprint: judged after
            stamp.write_text(
                json.dumps(dict(fingerprint=fp, command=command, **key, **judged), indent=2, default=str) + "\n"
            )
        obj = Objective(d.run.t_final, tau_max, w_tau, w_fail, risk)
        return _tune_run(d, space, pools, ev, s, methods, obj, out, progress, command)


def best(traces: list) -> Trace:
    """The trace with the lowest validation objective (the first of equals)."""
    return min(traces, key=lambda tr: tr.best_f)


def _stamp_fingerprint(stamp: Path) -> str | None:
    """The fingerprint a folder's ``run.json`` records; a one-line :class:`UserError` naming it
    when it is not JSON."""
    try:
        return dict(json.loads(stamp.read_text())).get("fingerprint")
    except (ValueError, TypeError) as e:
        raise UserError(f"{stamp} is not valid JSON ({e}); use another --out") from None


def _tune_run(d, space, pools, ev, s, methods, obj, out, progress, command) -> dict:
    """:func:`tune` once its inputs are checked (and ``out``, if any, is locked); ``obj``'s
    ``tau_max`` None: the first method measures it, the others use it."""
    train, valid, held = pools["train"], pools["valid"], pools["held"]
    profile = d.base.get("profile", "paper")

    def info(method, trace, status):
        return dict(
            sweep=str(d.source),
            name=d.name,
            profile=profile,
            method=method,
            status=status,
            iterations=trace.iterations,
            rollouts=trace.rollouts,
            tau_max=trace.tau_max,
            objective=str(obj.risk),
            training=None if train.definition.source == d.source else train.definition.source,
            validation_objective=trace.best_f if math.isfinite(trace.best_f) else None,
            command=command or None,
        )

    def write_toml(method, trace, status, path):
        z = trace.best_z if trace.best_z is not None else space.z0
        path.write_text(tuned_toml(base_values(space, z, train), profile, info(method, trace, status)))

    traces = []
    for m in methods:
        ckpt = None if out is None else out / f"checkpoint_{m}.pkl"

        def stop(trace, m=m):  # tuned.toml: the best finished method's, else this one's best so far
            if out is not None:
                chosen = (best(traces).method, best(traces), "complete") if traces else (m, trace, "interrupted")
                write_toml(*chosen, out / "tuned.toml")

        tr = run_method(m, space, train, valid, ev, obj, s, checkpoint=ckpt, progress=progress, on_interrupt=stop)
        obj = dataclasses.replace(obj, tau_max=traces[0].tau_max if traces else tr.tau_max)
        traces.append(tr)
    settings_z = {"defaults": None} | {tr.method: tr.best_z for tr in traces}
    table, mets = compare(ev, held, settings_z)
    ood = ood_table(ev, obj, pools, settings_z, (table, mets))
    bias = bias_table(ev, obj, pools, traces, mets if pools["fresh"] is held else {})
    table.insert(1, "rollouts", [0] + [tr.rollouts for tr in traces])
    table.insert(2, "wall_s", [math.nan] + [tr.seconds for tr in traces])
    values = {tr.method: base_values(space, tr.best_z, train) for tr in traces}
    chosen = best(traces)
    paths = {}
    if out is not None:
        for tr in traces:
            write_toml(tr.method, tr, "complete", out / f"tuned_{tr.method}.toml")
        write_toml(chosen.method, chosen, "complete", out / "tuned.toml")
        table.to_csv(out / "comparison.csv", index=False)
        (out / "comparison.md").write_text(table.to_markdown(index=False, floatfmt=".4g") + "\n")
        ood.to_csv(out / "ood.csv", index=False)
        bias.to_csv(out / "bias.csv", index=False)
        (out / "ood.md").write_text(ood_text(pools, ood, bias) + "\n")
        history = pd.concat([history_frame(space, tr) for tr in traces])
        checks = pd.concat([checks_frame(space, tr) for tr in traces])
        history.to_csv(out / "history.csv", index=False)
        checks.to_csv(out / "checks.csv", index=False)
        from .plots import plt

        fig = plot_progress(space, history, checks, title=f"pmlum tune {d.name}")
        fig.savefig(out / "progress.png", dpi=110)
        plt.close(fig)
        paths = {p.name: p for p in out.iterdir() if not p.name.startswith(("checkpoint", "."))}
    return dict(
        space=space,
        traces=traces,
        table=table,
        ood=ood,
        bias=bias,
        metrics=mets,
        values=values,
        chosen=chosen.method,
        paths=paths,
        definition=d,
        pools=pools,
        evaluator=ev,
    )
