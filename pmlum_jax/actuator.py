"""The actuators between the controller and the plant: noise, saturation and lag (docs/options.md).

At each control update the controller's torque gets Gaussian noise and is clipped to the
motors' limits (:func:`command`); the motors follow that command with a first-order lag
(double_pendulum's "torque responsiveness"), solved exactly over a step (:func:`lagged`), so
the plant sees a torque that is continuous in time and never beyond the limit.
"""

from __future__ import annotations

import jax.numpy as jnp

from .params import Param, config_type

OPTIONS = (
    Param(
        "tau_max",
        float("inf"),
        "N m",
        "torque limit per active joint (saturation)",
        "gains",
        0,
        lo_open=True,
        allow_inf=True,
    ),
    Param("lag", 0.0, "s", "time constant of the motors' first-order lag; 0 = none", lo=0),
    Param("tau_noise", 0.0, "N m", "std of Gaussian noise added to the torque at each control update", lo=0),
)
ActuatorCfg = config_type("ActuatorCfg", OPTIONS, "The active joints' motors.")


def command(cfg: ActuatorCfg, tau, xi):
    """The torque the motors are told to apply: ``tau + tau_noise xi``, clipped to ``tau_max``."""
    return jnp.clip(tau + cfg.tau_noise * xi, -cfg.tau_max, cfg.tau_max)


def lagged(cfg: ActuatorCfg, tau0, cmd, s):
    """Motor torque ``s`` seconds after it was ``tau0`` under a constant command ``cmd``:
    the exact solution ``cmd + (tau0 - cmd) exp(-s / lag)`` of ``lag tau' = cmd - tau``
    (``cmd`` itself without a lag). A convex combination: it stays within the limit."""
    decay = jnp.exp(-s / jnp.where(cfg.lag > 0, cfg.lag, 1.0))
    return jnp.where(cfg.lag > 0, cmd + (tau0 - cmd) * decay, cmd)
