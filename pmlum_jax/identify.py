"""Online identification of the arm's inertia coefficients (docs/method.md §7.10).

The dynamics of eq. 1 depend on the arm only through the coefficients ``c_ij`` of the
absolute-angle mass matrix ``Ma_ij = c_ij cos(theta_i - theta_j)`` (§1; n (n + 1) / 2 numbers,
the arm's base parameters in the plane without gravity), and each link's momentum balance
is linear in them. With ``w = theta'`` and ``Q_i = tau_i - tau_{i+1}`` the generalised force
of ``theta_i`` (``tau_{n+1} = 0``, ``tau_n = 0`` for the passive joint),

    d/dt sum_j c_ij cos(theta_i - theta_j) w_j = sum_{j != i} c_ij sin(theta_j - theta_i) w_i w_j + Q_i.

Integrated over a window of :data:`WINDOW` steps (the velocity terms by the trapezoid rule, the
torque held at its value at each step's start), this is one linear equation per link in the
``c_ij``. Least squares over every window so far (no forgetting: the coefficients are
constants of the arm), recursively in square-root information form and starting from the
controller's model, estimates them; the controller's model becomes the estimate: the PFL of
eqs. 16/22, the passive row of the settled PL state (§7.5) and the PVP's
``N = b3 / b2 = c_{m-1,m} / c_mm`` (eq. 10) all follow it. Lengths are kinematics (eq. 4) and
stay the model's.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from .model import _prefix_sums, relative_trig

WINDOW = 10  # steps per equation (a static choice: the estimate is updated every WINDOW steps)
PRIOR = 1.0  # prior standard deviation of each coefficient, relative to its model value
NOISE = 2e-5  # standard deviation of one step's active equation (N m s): the torque held at its start
PASSIVE_WEIGHT = 1e3  # the passive equation (no torque, so no quadrature of it) counts this much more
SETTLED = 0.02  # an estimate is used once it moved less than this (relative) over the last window ...
BOX = 3.0  # ... and every coefficient lies within a factor BOX of the model's


class Window(NamedTuple):
    """The current window's running integrals of the velocity terms (one per pair i < j) and
    of the generalised forces (one per link)."""

    sin_int: jnp.ndarray
    force_int: jnp.ndarray


class Start(NamedTuple):
    """What the window's equations take from its start state: ``cos(theta_i - theta_j) w_j``
    (n x n) and the velocity terms (one per pair i < j), from the previous window's end."""

    moment: jnp.ndarray
    velocity: jnp.ndarray


class Identification(NamedTuple):
    """The model's coefficients, the latest estimate and its square-root information pair
    ``S estimate = z`` (in units of the equations' noise, :data:`NOISE`), the current
    window's :class:`Start` and its :class:`Window` (apart: it changes at every step, the
    rest once per window)."""

    model: jnp.ndarray
    estimate: jnp.ndarray
    S: jnp.ndarray
    z: jnp.ndarray
    start: Start
    window: Window


def _pairs(n, strict=False):
    return [(i, j) for i in range(n) for j in range(i + strict, n)]


def init(coef, q, qd):
    """``(theta, Identification)`` at the state ``(q, qd)``: the model's coefficients
    ``c_ij`` (i <= j, row by row) of :func:`~pmlum_jax.model.coefficient_terms` ``coef``
    and their prior, each with the standard deviation :data:`PRIOR` of its value."""
    n = len(coef)
    theta = jnp.stack([coef[i][j] for i, j in _pairs(n)])
    S = jnp.diag(NOISE / (PRIOR * theta))
    return theta, Identification(theta, theta, S, S @ theta, _start(q, qd), _window(q))


def _window(q):
    return Window(jnp.zeros((len(_pairs(q.shape[0], True)),), q.dtype), jnp.zeros_like(q))


def index(n, i, j):
    """Where ``c_ij`` lies in an estimate (the layout of :func:`init`)."""
    i, j = min(i, j), max(i, j)
    return i * n - i * (i - 1) // 2 + j - i


def coefficients(theta, n):
    """The nested lists ``c[i][j]`` of an estimate ``theta``."""
    return [[theta[index(n, i, j)] for j in range(n)] for i in range(n)]


def _velocity_terms(trig, w):
    """``sin(theta_j - theta_i) w_i w_j`` for each pair i < j (an array), from the orientations
    ``trig`` (:func:`~pmlum_jax.model.relative_trig`) and the absolute velocities ``w``."""
    sp, cp = trig
    return jnp.stack([(sp[j] * cp[i] - cp[j] * sp[i]) * w[i] * w[j] for i, j in _pairs(len(w), True)])


def _start(q, qd):
    """The :class:`Start` of a window at ``(q, qd)``; ``cos`` is evaluated for the pairs
    i <= j only (it is symmetric)."""
    n = qd.shape[0]
    sp, cp = trig = relative_trig(q)
    w = _prefix_sums([qd[i] for i in range(n)])
    cos = {(i, j): cp[i] * cp[j] + sp[i] * sp[j] for i, j in _pairs(n)}
    moment = [[cos[(min(i, j), max(i, j))] * w[j] for j in range(n)] for i in range(n)]
    return Start(jnp.stack([jnp.stack(row) for row in moment]), _velocity_terms(trig, w))


def accumulate(win: Window, trig, qd, tau, h) -> Window:
    """The window's integrals after a step of length ``h`` from the state with orientations
    ``trig`` (:func:`~pmlum_jax.model.relative_trig` of its angles) and velocities ``qd``,
    with the joint torques ``tau`` (n,) applied from its start (the rectangle rule for both;
    :func:`absorb` turns the velocity terms' sum into the trapezoid rule)."""
    n = qd.shape[0]
    force = jnp.stack([tau[i] - (tau[i + 1] if i + 1 < n else 0.0) for i in range(n)])
    return Window(
        win.sin_int + h * _velocity_terms(trig, _prefix_sums([qd[i] for i in range(n)])), win.force_int + h * force
    )


def absorb(ident: Identification, q, qd, h, barrier=None):
    """``(usable, Identification)`` at the end ``(q, qd)`` of a window (steps of length ``h``):
    each link's equation over it, weighted by its noise, added to the least squares (Givens
    rotations keep S triangular, the square-root information filter), the estimate by back
    substitution, and a new window from here. ``usable``: the estimate settled (it moved by
    at most :data:`SETTLED` over the window) and plausible (within a factor :data:`BOX` of the
    model): a few windows determine some directions of the estimate only, and a PFL on such
    a model can throw the arm. ``barrier``: a function each rotation's results
    pass through (the batched step's fusion barrier: XLA would recompute the whole chain of
    rotations in every output; the result is the same)."""
    barrier = barrier or (lambda x: x)
    n, win, start = q.shape[0], ident.window, ident.start
    end = _start(q, qd)
    # the trapezoid rule from the rectangle sums: + h/2 (last - first)
    sin_int = win.sin_int + h / 2 * (end.velocity - start.velocity)
    pair = {p: k for k, p in enumerate(_pairs(n, True))}
    k = ident.S.shape[0]
    S, z = [[ident.S[i, j] for j in range(k)] for i in range(k)], [ident.z[i] for i in range(k)]
    for i in range(n):
        phi = []
        for a, b in _pairs(n):
            if i not in (a, b):
                phi.append(jnp.zeros_like(h))
                continue
            j = b if a == i else a
            moved = end.moment[i, j] - start.moment[i, j]
            # sin(theta_j - theta_i) w_i w_j, integrated: +the pair's integral for i < j, - for i > j
            phi.append(moved if i == j else moved - (1 if i < j else -1) * sin_int[pair[(min(i, j), max(i, j))]])
        wt = (PASSIVE_WEIGHT if i == n - 1 else 1.0) / NOISE
        phi, y = [x * wt for x in phi], win.force_int[i] * wt
        for r in range(k):  # Givens rotations: S stays upper triangular
            norm = jnp.sqrt(S[r][r] ** 2 + phi[r] ** 2)
            c, s = S[r][r] / norm, phi[r] / norm
            S[r], phi = [c * u + s * v for u, v in zip(S[r], phi)], [c * v - s * u for u, v in zip(S[r], phi)]
            z[r], y = c * z[r] + s * y, c * y - s * z[r]
            S[r], phi, z[r], y = barrier((S[r], phi, z[r], y))
    theta = [None] * k
    for r in reversed(range(k)):  # back substitution of S theta = z
        theta[r] = (z[r] - sum(S[r][j] * theta[j] for j in range(r + 1, k))) / S[r][r]
    S, theta = jnp.stack([jnp.stack(row) for row in S]), jnp.stack(theta)
    settled = jnp.all(jnp.abs(theta - ident.estimate) <= SETTLED * jnp.abs(theta))
    plausible = jnp.all((theta >= ident.model / BOX) & (theta <= ident.model * BOX))
    return settled & plausible, Identification(ident.model, theta, S, jnp.stack(z), end, _window(q))
