"""The one random-number scheme of the package: one key per row, replayable.

Row ``r`` of a stream draws its ``j``-th value from ``fold_in(fold_in(PRNGKey(seed), r), j)``,
so a row can be re-drawn alone and gives the same values whatever the number of rows (sweep
rows use ``PRNGKey(seed)``; tuning draws its training and held-out conditions from two
streams of one seed).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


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
                lo, hi = (low - mean) / std, (high - mean) / std
                vals.append(mean + std * jax.random.truncated_normal(k, lo, hi))
        return jnp.stack(vals)

    return np.asarray(jax.vmap(one)(jnp.asarray(rows)))
