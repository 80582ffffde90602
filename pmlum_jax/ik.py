"""Inverse kinematics by differential evolution (paper Algorithm 1; docs/method.md §2).

The population is the batch axis: one generation is a handful of vectorised array
operations, and the whole search is a ``lax.while_loop``, so :func:`de_search` can itself be
vmapped over many targets.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .model import Arm, endpoint


class IKResult(NamedTuple):
    """q: joint angles (n,); error: achieved ``|x - x_d| + |y - y_d|``; reachable: bool."""

    q: np.ndarray
    error: float
    reachable: bool


def ik_objective(arm: Arm, q, target):
    """``h(q) = |x(q) - x_d| + |y(q) - y_d|`` (Algorithm 1)."""
    return jnp.sum(jnp.abs(endpoint(arm, q) - target))


@partial(jax.jit, static_argnames=("pop_size", "periodic"))
def de_search(
    arm: Arm,
    target,
    key,
    lower,
    upper,
    pop_size: int = 64,
    generations=4000,
    F=(0.5, 1.0),
    CR=0.9,
    periodic: bool = False,
    stop_below=1e-12,
):
    """DE/rand/1/bin minimising :func:`ik_objective` within ``[lower, upper]``.

    Stops after ``generations`` or once the best cost is below ``stop_below``.
    ``periodic``: the box is one turn of every joint and mutants wrap around it instead of
    being clipped to its faces (unbounded revolute joints).

    The scale factor is dithered, drawn uniformly in ``F = (F_lo, F_hi)`` once per generation,
    which keeps the population from stagnating on the redundant arm's solution manifold.

    Returns ``(best_q, best_error)``. Pure and vmappable over ``target`` and ``key``.
    """
    n = lower.shape[-1]
    k0, kloop = jax.random.split(key)
    pop = lower + (upper - lower) * jax.random.uniform(k0, (pop_size, n), dtype=lower.dtype)
    cost_of = jax.vmap(lambda q: ik_objective(arm, q, target))
    cost = cost_of(pop)

    def generation(state):
        g, pop, cost = state
        kg = jax.random.fold_in(kloop, g)
        ka, kb, kc, kf = jax.random.split(kg, 4)
        f = jax.random.uniform(kf, (), dtype=lower.dtype, minval=F[0], maxval=F[1])
        # three distinct partners per member, all different from the member itself
        r = jax.vmap(lambda k: jax.random.choice(k, pop_size - 1, (3,), replace=False))(jax.random.split(ka, pop_size))
        idx = jnp.arange(pop_size)[:, None]
        r = r + (r >= idx)
        mutant = pop[r[:, 0]] + f * (pop[r[:, 1]] - pop[r[:, 2]])
        if periodic:
            mutant = lower + jnp.mod(mutant - lower, upper - lower)
        else:
            mutant = jnp.clip(mutant, lower, upper)
        cross = jax.random.uniform(kb, (pop_size, n)) < CR
        forced = jax.random.randint(kc, (pop_size,), 0, n)[:, None] == jnp.arange(n)
        trial = jnp.where(cross | forced, mutant, pop)
        trial_cost = cost_of(trial)
        better = trial_cost <= cost
        return g + 1, jnp.where(better[:, None], trial, pop), jnp.where(better, trial_cost, cost)

    def running(state):
        g, _, cost = state
        return (g < generations) & (jnp.min(cost) >= stop_below)

    _, pop, cost = jax.lax.while_loop(running, generation, (0, pop, cost))
    best = jnp.argmin(cost)
    return pop[best], cost[best]


def solve_ik(
    arm: Arm,
    target,
    seed: int = 0,
    bounds=None,
    pop_size: int = 64,
    generations: int = 4000,
    tol: float = 1e-9,
    strict: bool = True,
) -> IKResult:
    """Target angles ``q_d`` reaching the endpoint ``target = (x_d, y_d)`` (Algorithm 1).

    ``bounds``: optional ``(lower, upper)`` joint limits, each of shape (n,); default
    one full turn of every joint, searched periodically. Reproducible by ``seed``. A target outside the annulus
    the arm can reach raises ``ValueError``; so does a search ending above ``tol`` when
    ``strict`` (otherwise the best effort is returned with ``reachable=False``).
    """
    target = np.asarray(target, dtype=float)
    if target.shape != (2,) or not np.all(np.isfinite(target)):
        raise ValueError(f"'target' must be two finite numbers (x_d, y_d), got {target.tolist()}")
    L = np.asarray(arm.L)
    n = L.size
    r, reach = float(np.hypot(*target)), float(L.sum())
    inner = max(0.0, 2 * L.max() - reach)
    if r > reach or r < inner:
        raise ValueError(
            f"'target' {target.tolist()} is outside the workspace: its distance "
            f"{r:.4g} m is not in [{inner:.4g}, {reach:.4g}] m"
        )
    lo, hi = (np.full(n, -np.pi), np.full(n, np.pi)) if bounds is None else (np.asarray(b, dtype=float) for b in bounds)
    if lo.shape != (n,) or hi.shape != (n,) or np.any(lo >= hi):
        raise ValueError(f"'bounds' must be (lower, upper) with {n} entries each and lower < upper")
    q, err = de_search(
        arm,
        jnp.asarray(target),
        jax.random.PRNGKey(seed),
        jnp.asarray(lo),
        jnp.asarray(hi),
        pop_size=pop_size,
        generations=generations,
        periodic=bounds is None,
    )
    q, err = np.asarray(q), float(err)
    if err > tol and strict:
        raise ValueError(
            f"IK did not reach 'target' {target.tolist()}: best error {err:.3g} > "
            f"tol {tol:g} (joint bounds too tight, or raise 'generations')"
        )
    return IKResult(q, err, err <= tol)
