"""The sensors: encoder quantization, Gaussian noise and a measurement delay (docs/options.md).

At each control update the encoders read the angles rounded to whole counts, plus Gaussian
noise; velocities are read with noise of their own (or estimated from the angles,
:mod:`pmlum_jax.estimator`). The controller receives the reading of ``delay`` updates
before (:func:`delayed`): a buffer of the last readings travels in the scan carry; its length
(the largest delay of a sweep, plus one) is a static shape.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .params import Param, config_type

OPTIONS = (
    Param("counts", 0.0, "1/rev", "encoder counts per revolution on every joint; 0 = exact angles", lo=1, off=0.0),
    Param("angle_noise", 0.0, "rad", "std of Gaussian noise on each measured angle", lo=0),
    Param("vel_noise", 0.0, "rad/s", "std of Gaussian noise on each measured velocity", lo=0),
    Param("delay", 0.0, "periods", "measurement delay, in control periods", "int", 0),
)
SensorCfg = config_type("SensorCfg", OPTIONS, "The joint sensors.")


def quantize(q, counts):
    """``q`` rounded to the nearest of ``counts`` steps per revolution (``counts`` 0: ``q``)."""
    step = 2 * jnp.pi / jnp.where(counts > 0, counts, 1.0)
    return jnp.where(counts > 0, jnp.round(q / step) * step, q)


def measure(cfg: SensorCfg, q, qd, xi_q, xi_v):
    """One reading ``(q_m, qd_m)``: quantized angles plus noise, velocities plus noise."""
    return quantize(q, cfg.counts) + cfg.angle_noise * xi_q, qd + cfg.vel_noise * xi_v


def delayed(buf, reading, delay):
    """``(buf, out)``: the buffer with ``reading`` pushed in front, and the reading of
    ``delay`` pushes before (``buf``: a pytree of arrays with a leading axis of slots)."""
    buf = jax.tree.map(lambda b, r: jnp.concatenate([r[None], b[:-1]]), buf, reading)
    idx = jnp.asarray(delay).astype(jnp.int32)
    return buf, jax.tree.map(lambda b: b[idx], buf)
