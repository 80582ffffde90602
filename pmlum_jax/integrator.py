"""Fixed-step classical Runge-Kutta (RK4) integration as pure functions."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def rk4_step(f, t, x, dt, *args, k1=None, inputs=None):
    """One RK4 step of ``x' = f(t, x, *args)``; ``x`` is any pytree.

    ``k1``: ``f(t, x, *args)`` when the caller has already evaluated it. ``inputs``: an
    input known at the stage times, ``(u(t), u(t + dt/2), u(t + dt))``; then ``f`` is
    called as ``f(t, x, u, *args)`` (a caller computes it once per time, not per stage).
    """

    def axpy(a, y, k):
        return jax.tree.map(lambda yi, ki: yi + a * ki, y, k)

    u0, u_mid, u1 = (None,) * 3 if inputs is None else inputs

    def g(s, y, u):
        return f(s, y, *args) if inputs is None else f(s, y, u, *args)

    k1 = g(t, x, u0) if k1 is None else k1
    k2 = g(t + dt / 2, axpy(dt / 2, x, k1), u_mid)
    k3 = g(t + dt / 2, axpy(dt / 2, x, k2), u_mid)
    k4 = g(t + dt, axpy(dt, x, k3), u1)
    return jax.tree.map(lambda xi, a, b, c, d: xi + dt / 6 * (a + 2 * b + 2 * c + d), x, k1, k2, k3, k4)


def odeint(f, x0, dt, n_steps: int, *args):
    """Integrate ``x' = f(t, x, *args)`` from ``t = 0`` for ``n_steps`` (static) steps.

    Returns the states at ``t = dt, 2 dt, ..., n_steps dt`` stacked on a leading axis.
    """

    def body(x, k):
        x = rk4_step(f, k * dt, x, dt, *args)
        return x, x

    return jax.lax.scan(body, x0, jnp.arange(n_steps))[1]
