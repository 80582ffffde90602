"""The one random-number scheme of the package: one key per row, replayable.

Row ``r`` of a stream draws its ``j``-th value from ``fold_in(fold_in(PRNGKey(seed), r), j)``,
so a row can be re-drawn alone and gives the same values whatever the number of rows (sweep
rows use ``PRNGKey(seed)``; tuning draws its training and held-out conditions from two
streams of one seed).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import log_ndtr, ndtri

MAX_STD = 1e6  # a truncated normal's nearer bound may lie at most this many std from its mean
_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)
_NEWTON_STEPS = 6


def row_draws(key, rows, specs) -> np.ndarray:
    """Values of shape (len(rows), len(specs)); ``specs`` are ``(kind, low, high, mean, std)``
    with kind ``uniform`` (in [low, high)) or ``normal`` (mean, std, truncated to [low, high])."""
    specs = tuple(specs)

    def one(row):
        k_row = jax.random.fold_in(key, row)
        vals = []
        for j, (kind, low, high, mean, std) in enumerate(specs):
            k = jax.random.fold_in(k_row, j)
            if kind == "uniform":
                vals.append(jax.random.uniform(k, (), minval=low, maxval=high))
            else:
                vals.append(mean + std * truncated_normal(k, (low - mean) / std, (high - mean) / std))
        return jnp.stack(vals)

    return np.asarray(jax.vmap(one)(jnp.asarray(rows)))


def truncated_normal(key, lo: float, hi: float):
    """A standard normal draw truncated to ``[lo, hi]`` (Python floats, ``lo < hi``, infinite
    allowed). An interval holding the mean: :func:`jax.random.truncated_normal` (its erf-based
    inverse is accurate there). An interval on one side, mirrored to the lower tail: the
    inverse CDF in logs (:func:`lower_tail`), exact out to :data:`MAX_STD` std, where the
    erf-based one returns a bound (e.g. ``lo``, not ``hi``, for ``[-500, -400]``)."""
    if lo <= 0 <= hi:
        return jax.random.truncated_normal(key, lo, hi)
    u = 1 - jax.random.uniform(key, ())  # in (0, 1]
    return lower_tail(u, lo, hi) if hi < 0 else -lower_tail(u, -hi, -lo)


def lower_tail(u, a: float, b: float):
    """The ``u``-quantile (``u`` in (0, 1]) of a standard normal truncated to ``[a, b]``, ``b < 0``:
    the ``x`` with ``log Phi(x) = log(Phi(a) + u (Phi(b) - Phi(a)))``, from ``ndtri`` (or the
    tail's asymptote where ``Phi`` underflows) refined by Newton steps on ``log_ndtr``."""
    a, b = jnp.asarray(a, float), jnp.asarray(b, float)
    la, lb = log_ndtr(a), log_ndtr(b)
    target = lb + jnp.log(u + (1 - u) * jnp.exp(la - lb))
    representable = target > -700.0  # exp(target) is a normal float64
    x = jnp.where(
        representable,
        ndtri(jnp.exp(jnp.maximum(target, -700.0))),
        -jnp.sqrt(-2 * target - jnp.log(-2 * target) - 2 * _LOG_SQRT_2PI),
    )
    for _ in range(_NEWTON_STEPS):  # log Phi is concave: Newton converges from either side
        lx = log_ndtr(x)
        x = x - (lx - target) * jnp.exp(lx + 0.5 * x * x + _LOG_SQRT_2PI)
    return jnp.clip(x, a, b)
