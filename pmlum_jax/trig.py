"""``sincos``: sine and cosine from one range reduction, in plain multiply-adds.

XLA on CPU fuses elementwise work aggressively and, when one intermediate feeds several
output fusions, recomputes it in each of them. Its float64 ``sin``/``cos`` cost about
5-12 ns an element, and in the RK4 step each one is recomputed several times, which made
the transcendental calls most of the step time. This version (Cody-Waite reduction by
pi/2 in three parts, the fdlibm kernel polynomials on [-pi/4, pi/4]) is a few dozen fused
multiply-adds, accurate to 2 ulp for |x| < 1e6, so recomputation costs little.
"""

from __future__ import annotations

import jax.numpy as jnp

_TWO_OVER_PI = 6.36619772367581382433e-01
_PIO2 = (1.57079632673412561417e00, 6.07710050630396597660e-11, 2.02226624871116645580e-21)
_S = (
    -1.66666666666666324348e-01,
    8.33333333332248946124e-03,
    -1.98412698298579493134e-04,
    2.75573137070700676789e-06,
    -2.50507602534068634195e-08,
    1.58969099521155010221e-10,
)
_C = (
    4.16666666666666019037e-02,
    -1.38888888888741095749e-03,
    2.48015872894767294178e-05,
    -2.75573143513906633035e-07,
    2.08757232129817482790e-09,
    -1.13596475577881948265e-11,
)


def _poly(z, coeffs):
    acc = coeffs[-1]
    for c in reversed(coeffs[:-1]):
        acc = c + z * acc
    return acc


def sincos_parts(x, barrier=None):
    """The work of :func:`sincos` before its quadrant selection: the kernel polynomials ``s``
    and ``c`` on the reduced angle, and the quadrant ``k mod 4``. A caller that computes these
    once (into buffers) keeps XLA from repeating them in the fusion of each output.
    ``barrier``: a function the reduced angle passes through before the two polynomials that
    share it (a fusion barrier; the result is the same)."""
    k = jnp.round(x * _TWO_OVER_PI)
    r = ((x - k * _PIO2[0]) - k * _PIO2[1]) - k * _PIO2[2]
    if barrier is not None:
        k, r = barrier((k, r))
    z = r * r
    s = r + r * z * _poly(z, _S)
    c = 1.0 - 0.5 * z + z * z * _poly(z, _C)
    quadrant = k - 4.0 * jnp.floor(k * 0.25)  # k mod 4, exact for integer-valued k
    return s, c, quadrant


def from_parts(s, c, quadrant):
    """``(sin x, cos x)`` from :func:`sincos_parts` of ``x``."""
    swap = (quadrant == 1) | (quadrant == 3)
    sin, cos = jnp.where(swap, c, s), jnp.where(swap, s, c)
    return jnp.where(quadrant >= 2, -sin, sin), jnp.where((quadrant == 1) | (quadrant == 2), -cos, cos)


def sincos(x):
    """``(sin x, cos x)`` elementwise; same dtype as ``x``."""
    return from_parts(*sincos_parts(x))
