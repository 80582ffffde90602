"""Planar AmP manipulator: kinematics and dynamics (paper eqs. 1-4, 6-13; docs/method.md §1, §4).

Joint ``i`` (0-based here, 1-based in the paper) carries link ``i``; joints ``0..n-2`` are
active, joint ``n-1`` is passive. Angles are relative and measured from the y axis; the
absolute angle of link ``i`` is ``theta_i = q_0 + ... + q_i``.

The mass matrix has the closed form ``Ma_ij = c_ij cos(theta_i - theta_j)`` in absolute
angles and is mapped to relative angles by ``M = S^T Ma S`` (``S`` lower-triangular ones).
Only the orientations relative to link 0 enter, so ``2 (n - 1)`` trigonometric calls serve an
evaluation; everything is unrolled over the static link count ``n`` into scalar expressions,
which stay elementwise under ``vmap``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .trig import from_parts, sincos, sincos_parts


class _ArmFields(NamedTuple):
    m: jnp.ndarray
    L: jnp.ndarray
    l: jnp.ndarray
    J: jnp.ndarray


class Arm(_ArmFields):
    """Link parameters of an n-link arm, one entry per link (a pytree of arrays).

    m: masses [kg]; L: lengths [m]; l: joint-to-centre-of-mass distances [m];
    J: moments of inertia about the centre of mass [kg m^2]. Each has shape (n,), or
    (batch, n) in a sweep. Concrete values are validated (``ValueError`` naming the field);
    traced values inside ``jit``/``vmap`` pass through unchecked.
    """

    __slots__ = ()

    def __new__(cls, m, L, l, J):
        fields = {"m": m, "L": L, "l": l, "J": J}
        if all(_is_concrete(v) for v in fields.values()):
            _validate_arm(fields)
            fields = {
                k: jnp.asarray(np.asarray(v, dtype=float)) if isinstance(v, (list, tuple, int, float)) else v
                for k, v in fields.items()
            }
        return super().__new__(cls, **fields)


def _is_concrete(v):
    return isinstance(v, (list, tuple, int, float, np.ndarray)) or (
        isinstance(v, jax.Array) and not isinstance(v, jax.core.Tracer)
    )


def _validate_arm(fields):
    arrs = {}
    for name, v in fields.items():
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"arm field '{name}' must be numbers, got {v!r}") from None
        if a.ndim < 1:
            raise ValueError(f"arm field '{name}' must be an array with one value per link, got {a!r}")
        if not np.all(np.isfinite(a)) or np.any(a <= 0):
            raise ValueError(f"arm field '{name}' must be finite and > 0 for every link, got {a.tolist()}")
        arrs[name] = a
    n = arrs["m"].shape[-1]
    for name, a in arrs.items():
        if a.shape != arrs["m"].shape:
            raise ValueError(
                f"arm field '{name}' has shape {a.shape}, expected {arrs['m'].shape} (one value per link, like 'm')"
            )
    if n < 2:
        raise ValueError(f"arm must have at least 2 links (m active + 1 passive), got {n}")
    if np.any(arrs["l"] > arrs["L"]):
        raise ValueError(
            f"arm field 'l' must satisfy l <= L for every link, got l={arrs['l'].tolist()} L={arrs['L'].tolist()}"
        )


# Tables 1-4 of the paper, one row (m, L, l, J) per link (docs/method.md §5).
PRESETS = {
    "AAP1": [(0.7, 0.7, 0.35, 0.0286), (0.6, 0.6, 0.3, 0.0180), (0.5, 0.5, 0.25, 0.0104)],
    "AAP2": [(1.258, 0.34, 0.17, 0.0121), (5.686, 0.29, 0.145, 0.0398), (2.162, 0.52, 0.26, 0.0487)],
    "AAAP1": [(0.6, 0.6, 0.30, 0.0180), (0.8, 0.8, 0.40, 0.0427), (1.0, 1.0, 0.50, 0.0833), (1.0, 1.0, 0.50, 0.0833)],
    "AAAP2": [(0.5, 0.6, 0.25, 0.0104), (0.6, 0.6, 0.30, 0.0180), (0.6, 0.6, 0.30, 0.0180), (0.8, 0.8, 0.40, 0.0427)],
}


def preset(name: str) -> Arm:
    """The arm of one of the paper's Tables 1-4: ``AAP1``, ``AAP2``, ``AAAP1``, ``AAAP2``."""
    key = str(name).upper()
    if key not in PRESETS:
        raise ValueError(f"unknown preset '{name}'; accepted: {', '.join(PRESETS)}")
    rows = np.array(PRESETS[key])
    return Arm(*rows.T)


def scale_arm(arm: Arm, m=1.0, L=1.0, l=1.0, J=1.0) -> Arm:
    """The arm with each field multiplied by a factor (a model error of ``factor - 1``)."""
    return Arm(arm.m * m, arm.L * L, arm.l * l, arm.J * J)


def _suffix_sums(xs):
    """``[sum(xs[i:]) for i in range(len(xs))]`` for a list of arrays."""
    out, acc = [], None
    for x in reversed(xs):
        acc = x if acc is None else acc + x
        out.append(acc)
    return out[::-1]


def coefficient_terms(arm: Arm):
    """``c[i][j]`` (nested lists) with ``Ma_ij = c_ij cos(theta_i - theta_j)``, the
    absolute-angle mass matrix: ``c_ii = m_i l_i^2 + J_i + L_i^2 sum_{k>i} m_k`` and
    ``c_ij = L_i (m_j l_j + L_j sum_{k>j} m_k)`` for ``i < j``.
    """
    n = arm.m.shape[0]
    m, L, l, J = ([a[i] for i in range(n)] for a in arm)
    outer = _suffix_sums(m[1:]) + [jnp.zeros_like(m[0])]  # sum_{k>i} m_k
    w = [m[j] * l[j] + L[j] * outer[j] for j in range(n)]
    return [
        [m[i] * l[i] ** 2 + J[i] + L[i] ** 2 * outer[i] if i == j else L[min(i, j)] * w[max(i, j)] for j in range(n)]
        for i in range(n)
    ]


def relative_trig(q, parts=None):
    """``(sin phi_j, cos phi_j)`` lists of the orientations ``phi_j = theta_j - theta_0``.

    Only these enter the dynamics (it is invariant to a rotation of the whole arm), so
    ``2 (n - 1)`` trigonometric calls suffice; shared by every model evaluated at ``q``.
    ``parts``: :func:`~pmlum_jax.trig.sincos_parts` of ``q[1:]`` when already computed.
    """
    n = q.shape[0]
    parts = [sincos_parts(q[j]) for j in range(1, n)] if parts is None else parts
    sq, cq = zip(*(from_parts(*p) for p in parts))
    sp, cp = [jnp.zeros_like(q[0]), sq[0]], [jnp.ones_like(q[0]), cq[0]]
    for j in range(2, n):  # angle addition: phi_j = phi_{j-1} + q_j
        sp, cp = (sp + [sp[-1] * cq[j - 1] + cp[-1] * sq[j - 1]], cp + [cp[-1] * cq[j - 1] - sp[-1] * sq[j - 1]])
    return sp, cp


def mass_bias_terms(arm: Arm, q, qd, trig=None, coef=None):
    """``M`` (nested lists) and ``H`` (list) of scalars: the unrolled form used in the hot path.

    ``trig``: :func:`relative_trig` of ``q``, ``coef``: :func:`coefficient_terms` of ``arm``,
    when already computed. ``M = S^T Ma S`` and ``H = S^T Ha`` are suffix sums of the
    absolute-angle forms.
    """
    n = q.shape[0]
    sp, cp = relative_trig(q) if trig is None else trig
    c = coefficient_terms(arm) if coef is None else coef
    thd2 = [x**2 for x in _prefix_sums([qd[i] for i in range(n)])]
    Ma = [[c[i][i] if i == j else c[i][j] * (cp[i] * cp[j] + sp[i] * sp[j]) for j in range(n)] for i in range(n)]
    Ha = [sum(c[i][j] * (sp[i] * cp[j] - cp[i] * sp[j]) * thd2[j] for j in range(n) if j != i) for i in range(n)]
    R = [_suffix_sums(row) for row in Ma]  # R[i][l] = sum_{j >= l} Ma[i][j]
    M = [_suffix_sums([R[i][col] for i in range(n)]) for col in range(n)]  # M[col][k], symmetric
    return M, _suffix_sums(Ha)


def _prefix_sums(xs):
    out, acc = [], None
    for x in xs:
        acc = x if acc is None else acc + x
        out.append(acc)
    return out


def mass_and_bias(arm: Arm, q, qd):
    """``(M(q), H(q, qd))`` as arrays of shapes (n, n) and (n,)."""
    M, H = mass_bias_terms(arm, q, qd)
    return jnp.stack([jnp.stack(row) for row in M]), jnp.stack(H)


def mass_matrix(arm: Arm, q):
    """Joint-space mass matrix ``M(q)`` (paper eq. 1), shape (n, n)."""
    return mass_and_bias(arm, q, jnp.zeros_like(q))[0]


def bias_forces(arm: Arm, q, qd):
    """Coriolis and centrifugal forces ``H(q, qd) = Mdot qd - 1/2 d/dq(qd^T M qd)``, shape (n,)."""
    return mass_and_bias(arm, q, qd)[1]


def coefficients(arm: Arm) -> jnp.ndarray:
    """:func:`coefficient_terms` as an array, shape (n, n)."""
    return jnp.stack([jnp.stack(row) for row in coefficient_terms(arm)])


def mass_bias_array(c, q, qd):
    """``M(q)``, ``H(q, qd)`` (eq. 1) in array form from :func:`coefficients` ``c``.

    The same equations as :func:`mass_bias_terms` (``M = S^T Ma S``, ``H = S^T Ha`` with
    ``Ha_i = sum_j c_ij sin(theta_i - theta_j) thetadot_j^2``), written with a few array
    operations: under ``jax.grad`` through a long rollout (tuning) it compiles in seconds,
    where the unrolled scalar form, fastest in the batched forward pass, takes minutes.
    ``c`` depends on the arm only and is computed once outside the time loop.
    """
    th, thd = jnp.cumsum(q), jnp.cumsum(qd)
    s, co = jnp.sin(th), jnp.cos(th)
    cos_d = co[:, None] * co[None, :] + s[:, None] * s[None, :]
    sin_d = s[:, None] * co[None, :] - co[:, None] * s[None, :]
    Ma = c * cos_d
    Ha = (c * sin_d) @ thd**2
    S = jnp.tril(jnp.ones_like(c))
    return S.T @ Ma @ S, S.T @ Ha


def solve_terms(M, b):
    """``M^{-1} b`` for a small SPD matrix (nested lists / list) by an unrolled LDL^T.

    Unrolled over the static size so that, under ``vmap``, it is a handful of fused
    elementwise operations instead of a batched LAPACK call. Returns a list.
    """
    n = len(b)
    Lf = [[None] * n for _ in range(n)]
    d = [None] * n
    for j in range(n):
        d[j] = M[j][j] - sum(Lf[j][k] ** 2 * d[k] for k in range(j))
        for i in range(j + 1, n):
            Lf[i][j] = (M[i][j] - sum(Lf[i][k] * Lf[j][k] * d[k] for k in range(j))) / d[j]
    y = [None] * n
    for i in range(n):
        y[i] = b[i] - sum(Lf[i][k] * y[k] for k in range(i))
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = y[i] / d[i] - sum(Lf[k][i] * x[k] for k in range(i + 1, n))
    return x


def solve_spd(M, b):
    """``M^{-1} b`` for an SPD array ``M`` (n, n) and ``b`` (n,), via :func:`solve_terms`."""
    n = M.shape[-1]
    return jnp.stack(solve_terms([[M[i, j] for j in range(n)] for i in range(n)], [b[i] for i in range(n)]))


def forward_dynamics(arm: Arm, q, qd, tau):
    """Joint accelerations ``qdd = M^{-1} (tau - H)`` (paper eqs. 1-3), shape (n,)."""
    M, H = mass_bias_terms(arm, q, qd)
    return jnp.stack(solve_terms(M, [tau[i] - H[i] for i in range(len(H))]))


def kinetic_energy(arm: Arm, q, qd):
    """``1/2 qd^T M(q) qd``, conserved when ``tau = 0`` (no gravity, no friction)."""
    return 0.5 * qd @ mass_matrix(arm, q) @ qd


def endpoint(arm: Arm, q):
    """Endpoint ``(x, y) = sum_i L_i (sin theta_i, cos theta_i)`` (paper eq. 4), shape (2,).

    Unrolled, with :func:`~pmlum_jax.trig.sincos`: elementwise operations only, which round
    alike whatever the batch (a ``dot`` and XLA's ``sin`` do not).
    """
    n = q.shape[0]
    s, c = zip(*(sincos(th) for th in _prefix_sums([q[i] for i in range(n)])))
    return jnp.stack([sum(arm.L[i] * s[i] for i in range(n)), sum(arm.L[i] * c[i] for i in range(n))])


class PVP(NamedTuple):
    """Planar virtual Pendubot of links m, m+1 (paper eqs. 6-13; docs/method.md §4)."""

    b1: jnp.ndarray
    b2: jnp.ndarray
    b3: jnp.ndarray
    N: jnp.ndarray


def pvp_params(arm: Arm) -> PVP:
    """``b1, b2, b3, N`` of the last two links (links ``m`` and ``m+1``)."""
    m, L, l, J = arm
    b1 = m[-2] * l[-2] ** 2 + m[-1] * L[-2] ** 2 + J[-2]
    b2 = m[-1] * l[-1] ** 2 + J[-1]
    b3 = m[-1] * L[-2] * l[-1]
    return PVP(b1, b2, b3, b3 / b2)


def pvp_mass_and_bias(p: PVP, qt, qtd):
    """Closed-form Pendubot ``M~(qt)`` and ``H~(qt, qtd)`` (paper eq. 6)."""
    c2, s2 = jnp.cos(qt[1]), jnp.sin(qt[1])
    M = jnp.array([[p.b1 + p.b2 + 2 * p.b3 * c2, p.b2 + p.b3 * c2], [p.b2 + p.b3 * c2, p.b2]])
    H = jnp.array([-p.b3 * (2 * qtd[0] * qtd[1] + qtd[1] ** 2) * s2, p.b3 * qtd[0] ** 2 * s2])
    return M, H
