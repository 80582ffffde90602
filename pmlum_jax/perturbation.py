"""Random torque pulses on the joints (docs/options.md), as double_pendulum's benchmark has.

Each joint (the passive one included) gets ``pulses``
Gaussian pulses ``a exp(-(t - t_c)^2 / (2 s^2))``: centre ``t_c`` uniform in
``[0, pulse_window]``, width ``s`` uniform in ``[pulse_width / 2, pulse_width]``, amplitude
``|a|`` uniform in ``[pulse_amp / 2, pulse_amp]`` (per joint: 0 spares a joint) with a random
sign, all drawn per row from the row's key (double_pendulum: 0.05-0.1 s wide, 0.5-0.75 N m). They act on the plant after
the actuators' clipping.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .params import Param, config_type

PULSE_MAX = 8  # most pulses per joint (a static shape)
OPTIONS = (
    Param(
        "pulses",
        0.0,
        "",
        f"Gaussian torque pulses per joint, the passive one included (at most {PULSE_MAX})",
        "int",
        0,
        PULSE_MAX,
    ),
    Param(
        "pulse_amp",
        0.0,
        "N m",
        "largest pulse amplitude per joint; |a| uniform in [pulse_amp/2, pulse_amp]",
        "joints",
        0,
    ),
    Param(
        "pulse_width", 0.1, "s", "largest pulse width s; uniform in [pulse_width/2, pulse_width]", lo=0, lo_open=True
    ),
    Param("pulse_window", 100.0, "s", "pulse centres uniform in [0, pulse_window]", lo=0, lo_open=True),
)
PulseCfg = config_type("PulseCfg", OPTIONS, "Random torque pulses.")


class Pulses(NamedTuple):
    """One row's pulses, shape (n, PULSE_MAX) each; amplitude 0 beyond ``pulses``."""

    t_c: jnp.ndarray
    width: jnp.ndarray
    amp: jnp.ndarray


def draw(cfg: PulseCfg, key, n: int) -> Pulses:
    """The pulses of one row (``key``: the row's pulse stream)."""
    u = jax.random.uniform(key, (4, n, PULSE_MAX), dtype=cfg.pulse_amp.dtype)
    sign = jnp.where(u[3] < 0.5, -1.0, 1.0)
    on = jnp.arange(PULSE_MAX) < cfg.pulses
    amp = jnp.where(on, sign * cfg.pulse_amp[:, None] * (1 + u[2]) / 2, 0.0)
    return Pulses(u[0] * cfg.pulse_window, cfg.pulse_width * (1 + u[1]) / 2, amp)


def torque(p: Pulses, t):
    """The pulses' torque on each joint at time ``t``, shape (n,)."""
    return jnp.sum(p.amp * jnp.exp(-((t - p.t_c) ** 2) / (2 * p.width**2)), axis=-1)
