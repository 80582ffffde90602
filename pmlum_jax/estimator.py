"""What the controller takes for the state, from the sensors' readings (docs/options.md).

By default the readings themselves. With ``fd_velocity`` the velocities are the finite
differences of the measured angles over a control period, as an encoder-only arm has them.
Two remedies (docs/method.md §7.7): ``observer_bw``, a model-based alpha-beta observer of the
angles, and ``predict_delay``, the delayed estimate carried forward over the delay with the
accelerations the controller commanded since.
"""

from __future__ import annotations

import jax.numpy as jnp

from .params import Param, config_type

OPTIONS = (
    Param(
        "fd_velocity",
        False,
        "",
        "velocities by finite differences of the measured angles over a control period",
        "switch",
    ),
    Param(
        "observer_bw",
        0.0,
        "rad/s",
        "bandwidth of an observer of every joint that predicts with the commanded accelerations "
        "(the PFL's, the passive joint's included) and corrects with the measured angles; its "
        "velocities replace the readings; 0 = off (§7.7)",
        lo=0,
    ),
    Param(
        "predict_delay",
        False,
        "",
        "carry the delayed estimate forward over the delay with the accelerations commanded since (§7.7)",
        "switch",
    ),
)
EstimatorCfg = config_type("EstimatorCfg", OPTIONS, "The state estimate the controller uses.")


def estimate(cfg: EstimatorCfg, q_m, qd_m, q_last, period):
    """``(q, qd)`` for the controller from a reading; ``q_last``: the previous update's
    measured angles, ``period`` the control period [s]."""
    fd = (q_m - q_last) / jnp.where(period > 0, period, 1.0)
    return q_m, jnp.where(cfg.fd_velocity > 0, fd, qd_m)


def coast(q, qd, a, h):
    """The state ``h`` later under the constant acceleration ``a``."""
    return q + h * qd + (h * h / 2) * a, qd + h * a


def observe(cfg: EstimatorCfg, x, a, y, h):
    """The observer's estimate ``x = (q, qd)`` one period ``h`` on: predicted with the
    acceleration ``a`` held over it (:func:`coast`), corrected by the angle reading ``y``.
    The gains ``alpha = 1 - r^2``, ``beta = (1 - r)^2`` with ``r = exp(-observer_bw h)``
    put both poles of the error's recursion at ``r`` (critically damped)."""
    q, qd = coast(*x, a, h)
    r = jnp.exp(-cfg.observer_bw * h)
    e = y - q
    return q + (1 - r * r) * e, qd + ((1 - r) ** 2 / h) * e


def predict(x, a_buf, delay, h):
    """``x`` (the estimate at the reading's time) carried forward over ``delay`` periods with
    the accelerations commanded since: ``a_buf[i]`` is the one of ``i + 1`` updates ago."""
    q, qd = x
    for i in reversed(range(a_buf.shape[0] - 1)):  # a_buf[delay - 1], ..., a_buf[0]
        nq, nqd = coast(q, qd, a_buf[i], h)
        q, qd = jnp.where(i < delay, nq, q), jnp.where(i < delay, nqd, qd)
    return q, qd
