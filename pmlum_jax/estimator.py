"""What the controller takes for the state, from the sensors' readings (docs/options.md).

By default the readings themselves. With ``fd_velocity`` the velocities are the finite
differences of the measured angles over a control period, as an encoder-only arm has them.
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
)
EstimatorCfg = config_type("EstimatorCfg", OPTIONS, "The state estimate the controller uses.")


def estimate(cfg: EstimatorCfg, q_m, qd_m, q_last, period):
    """``(q, qd)`` for the controller from a reading; ``q_last``: the previous update's
    measured angles, ``period`` the control period [s]."""
    fd = (q_m - q_last) / jnp.where(period > 0, period, 1.0)
    return q_m, jnp.where(cfg.fd_velocity > 0, fd, qd_m)
