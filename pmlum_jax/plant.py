"""The plant beyond the paper's rigid, frictionless arm: joint friction (docs/options.md).

The paper's model (eq. 1) has no dissipation; its conclusion names the dissipation term as
what comes next. Each joint, the passive one included, gets viscous friction ``b qd`` and
Coulomb friction ``cf tanh(qd / coulomb_v)``: the sign function regularised over a stated
velocity scale, as double_pendulum regularises it with ``atan(100 qd)``. Below about
``coulomb_v`` the friction is viscous-like (slope ``cf / coulomb_v``), so a link coasts to a
stop instead of sticking; :func:`accel` is the plant the closed loop integrates.
"""

from __future__ import annotations

import jax.numpy as jnp

from .model import mass_bias_terms, solve_terms
from .params import Param, config_type

OPTIONS = (
    Param("viscous", 0.0, "N m s/rad", "viscous friction b qd per joint, the passive one included", "joints", 0),
    Param("coulomb", 0.0, "N m", "Coulomb friction per joint: coulomb tanh(qd / coulomb_v)", "joints", 0),
    Param(
        "coulomb_v",
        0.01,
        "rad/s",
        "velocity scale of the Coulomb friction's tanh (it reaches 76 % of its level there)",
        lo=0,
        lo_open=True,
    ),
)
PlantCfg = config_type("PlantCfg", OPTIONS, "Joint friction of the plant (per joint: viscous, coulomb).")


def friction(cfg: PlantCfg, qd):
    """Friction torque on each joint, opposing ``qd``: ``b qd + cf tanh(qd / v_s)``, shape (n,)."""
    return cfg.viscous * qd + cfg.coulomb * jnp.tanh(qd / cfg.coulomb_v)


def accel(arm, cfg: PlantCfg, q, qd, tau, coef=None):
    """Joint accelerations ``M^{-1} (tau - H - friction)`` of the plant (eq. 1 with friction);
    ``tau`` (n,) is every torque on the joints; ``coef``: the arm's hoisted coefficients."""
    M, H = mass_bias_terms(arm, q, qd, coef=coef)
    f = friction(cfg, qd)
    return jnp.stack(solve_terms(M, [tau[i] - H[i] - f[i] for i in range(len(H))]))
